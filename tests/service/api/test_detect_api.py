"""POST /detect through the app: both body forms, the answer's contract, bad input, and /pose without a box."""

from __future__ import annotations

import base64

import numpy as np
from service_helpers import assert_error, png_bytes, png_header_only

K_FLAT = [500.0, 0.0, 160.0, 0.0, 500.0, 120.0, 0.0, 0.0, 1.0]


def frame() -> np.ndarray:
    image = np.full((240, 320, 3), 30, np.uint8)
    image[100:160, 140:220] = 170
    return image


def test_multipart_detections_have_the_pose_fields(served):
    client, info = served
    response = client.post("/detect", files={"image": ("frame.png", png_bytes(frame()))},
                           data={"K": ",".join(map(str, K_FLAT)), "max_detections": "5", "min_confidence": "0"})
    assert response.status_code == 200, response.text
    body = response.json()
    assert body["model"]["name"] and {"proposals", "verify", "total"} <= set(body["timing_ms"])
    assert body["min_confidence"] == 0.0
    assert 1 <= len(body["detections"]) <= 5 and body["proposals"] >= len(body["detections"])
    assert body["objects_searched"] == 1 and body["objects_verified"] == 1
    confidences = [d["confidence"] for d in body["detections"]]
    assert confidences == sorted(confidences, reverse=True) and all(0 <= c <= 1 for c in confidences)
    for d in body["detections"]:
        assert d["object_id"] == info["id"] and d["object_name"] == "box" and 0 <= d["proposal"] <= 1
        x, y, w, h = d["bbox"]
        assert x >= 0 and y >= 0 and w >= 1 and h >= 1 and x + w <= 320 + 1e-6 and y + h <= 240 + 1e-6
        assert d["rotation"]["frame"] == "camera" and len(d["translation_mm"]) == 3
        assert 0 <= d["template_index"] < info["template_count"]


def test_min_confidence_filters_and_defaults_to_the_setting(served):
    client, _ = served
    image = {"image": ("frame.png", png_bytes(frame()))}
    every = client.post("/detect", files=image, data={"min_confidence": "0", "max_detections": "100"}).json()
    default = client.post("/detect", files=image).json()
    assert default["min_confidence"] == 0.5
    assert [d["bbox"] for d in default["detections"]] == [d["bbox"] for d in every["detections"]
                                                          if d["confidence"] >= 0.5][:10]
    assert client.post("/detect", files=image, data={"min_confidence": "1"}).json()["detections"] == []


def test_a_model_without_a_detection_calibration_refuses_a_threshold(served):
    client, _ = served
    detector = client.app.state.runtime.engine.detector
    calibrator, detector.calibrator = detector.calibrator, None
    try:
        image = {"image": ("frame.png", png_bytes(frame()))}
        assert_error(client.post("/detect", files=image, data={"min_confidence": "0.5"}), 422, "invalid_input")
        body = client.post("/detect", files=image).json()
        assert body["min_confidence"] == 0.0 and all(d["confidence"] is None for d in body["detections"])
    finally:
        detector.calibrator = calibrator


def test_json_body_and_object_ids(served):
    client, info = served
    body = {"image_base64": base64.b64encode(png_bytes(frame())).decode(), "object_ids": [info["id"]],
            "max_detections": 1}
    response = client.post("/detect", json=body)
    assert response.status_code == 200, response.text
    detections = response.json()["detections"]
    assert len(detections) == 1 and detections[0]["translation_mm"] is None
    assert detections[0]["rotation"]["frame"] == "crop"


def test_bad_input_gets_the_pose_routes_4xx(served):
    client, _ = served
    image = {"image": ("frame.png", png_bytes(frame()))}
    assert_error(client.post("/detect", files=image, data={"max_detections": "0"}), 422, "invalid_input")
    assert_error(client.post("/detect", files=image, data={"max_detections": "101"}), 422, "invalid_input")
    assert_error(client.post("/detect", files=image, data={"colour": "red"}), 422, "invalid_input")
    assert_error(client.post("/detect", files=image, data={"min_confidence": "1.5"}), 422, "invalid_input")
    assert_error(client.post("/detect", files=image, data={"K": "1,2,3"}), 422, "invalid_intrinsics")
    assert_error(client.post("/detect", files=image, data={"object_ids": "nope"}), 404, "object_not_found")
    assert_error(client.post("/detect", files={"image": ("x.png", b"not an image")}), 422, "invalid_image")
    assert_error(client.post("/detect", json={"image_base64": "!!"}), 422, "invalid_image")
    assert_error(client.post("/detect", json={"image_base64": "AAAA", "max_detections": "3"}), 422, "invalid_input")
    assert_error(client.post("/detect", content=b"x", headers={"content-type": "text/plain"}), 415,
                 "unsupported_media_type")
    assert_error(client.post("/detect", files={"image": ("big.png", png_header_only(20_000, 20_000))}), 413,
                 "image_too_large")


def test_pose_without_bbox_detects_in_a_frame_and_not_in_a_crop(served):
    client, info = served
    crop = np.zeros((96, 128, 3), np.uint8)
    crop[20:76, 30:100] = 170
    response = client.post("/pose", files={"image": ("crop.png", png_bytes(crop))})
    assert response.status_code == 200, response.text
    body = response.json()
    # shorter side below detect_min_frame_side (320): a crop of the object, answered whole as before
    assert body["object_id"] == info["id"] and "detect" not in body["timing_ms"]
    big = np.full((360, 480, 3), 30, np.uint8)
    big[150:240, 210:330] = 170
    response = client.post("/pose", files={"image": ("frame.png", png_bytes(big))})
    assert response.status_code == 200, response.text
    assert "detect" in response.json()["timing_ms"]
