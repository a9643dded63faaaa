"""POST /pose through the app: both body forms, the output contract, and every bad-input class."""

from __future__ import annotations

import base64
import io
import json

import numpy as np
import pytest
from PIL import Image
from service_helpers import AUTH, assert_error, png_bytes, png_header_only, sample_image

K_FLAT = [500.0, 0.0, 64.0, 0.0, 500.0, 48.0, 0.0, 0.0, 1.0]


def assert_rotation(rotation: dict) -> None:
    R = np.array(rotation["matrix"])
    assert R.shape == (3, 3)
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-5) and np.isclose(np.linalg.det(R), 1.0, atol=1e-5)
    q = np.array(rotation["quaternion"])
    assert q.shape == (4,) and np.isclose(np.linalg.norm(q), 1.0, atol=1e-5) and q[0] >= 0


def test_multipart_crop(served):
    client, info = served
    response = client.post("/pose", files={"image": ("crop.png", png_bytes(sample_image()))})
    assert response.status_code == 200, response.text
    body = response.json()
    assert body["object_id"] == info["id"] and body["object_name"] == "box"
    assert_rotation(body["rotation"])
    assert body["rotation"]["frame"] == "crop" and body["translation_mm"] is None
    # no K: the rotation solved in the crop's virtual camera where enough pairs agree, else the templates'
    assert body["pose_source"] in ("correspondences", "templates")
    assert 0 <= body["template_index"] < info["template_count"]
    assert len(body["candidates"]) == 1 and body["candidates"][0]["template_index"] == body["template_index"]
    assert body["model"]["name"] and len(body["model"]["hash"]) == 64
    assert {"decode", "features", "match", "total"} <= set(body["timing_ms"])


def test_full_image_bbox_and_K_give_camera_frame_and_translation(served):
    client, _ = served
    image = np.zeros((240, 320, 3), np.uint8)
    image[100:160, 140:220] = 170
    response = client.post("/pose", files={"image": ("full.png", png_bytes(image))},
                           data={"bbox": "140,100,80,60", "K": ",".join(map(str, K_FLAT)), "top_k": "3"})
    assert response.status_code == 200, response.text
    body = response.json()
    assert body["rotation"]["frame"] == "camera"
    t = body["translation_mm"]
    assert len(t) == 3 and t[2] > 0
    assert body["pose_source"] in ("correspondences", "templates")
    assert body["pose_source"] == body["candidates"][0]["pose_source"]
    assert len(body["candidates"]) == 3
    scores = [c["score"] for c in body["candidates"]]
    assert scores == sorted(scores, reverse=True) and body["score"] == scores[0]
    for candidate in body["candidates"]:
        assert_rotation(candidate["rotation"])


def test_json_body_matches_multipart(served):
    client, _ = served
    image = png_bytes(sample_image())
    multipart = client.post("/pose", files={"image": ("c.png", image)}, data={"bbox": "30,20,64,48"}).json()
    K3 = [K_FLAT[:3], K_FLAT[3:6], K_FLAT[6:]]
    as_json = client.post("/pose", json={"image_base64": base64.b64encode(image).decode(),
                                         "bbox": [30, 20, 64, 48], "top_k": 1})
    assert as_json.status_code == 200, as_json.text
    assert as_json.json()["template_index"] == multipart["template_index"]
    assert np.allclose(as_json.json()["rotation"]["matrix"], multipart["rotation"]["matrix"])
    with_K = client.post("/pose", json={"image_base64": base64.b64encode(image).decode(),
                                        "bbox": [30, 20, 64, 48], "K": K3})
    assert with_K.status_code == 200 and with_K.json()["translation_mm"] is not None


def test_mask_and_object_ids_filter(served):
    client, info = served
    mask = np.zeros((96, 128), np.uint8)
    mask[24:72, 32:96] = 255
    response = client.post("/pose", files={"image": ("c.png", png_bytes(sample_image())),
                                           "mask": ("m.png", png_bytes(mask))},
                           data={"object_ids": info["id"]})
    assert response.status_code == 200, response.text
    assert response.json()["object_id"] == info["id"]


def _objects(client):
    return client.get("/objects", headers=AUTH).json()


def _jpeg(array):
    buffer = io.BytesIO()
    Image.fromarray(array).save(buffer, format="JPEG")
    return buffer.getvalue()


GOOD = png_bytes(sample_image())
TRUNCATED = png_bytes(np.random.default_rng(1).integers(0, 255, (96, 128, 3), dtype=np.uint8))[:3000]

BAD_MULTIPART = {
    "not an image": ({"image": ("x.png", b"definitely not a png")}, {}, 422, "invalid_image"),
    "empty file": ({"image": ("x.png", b"")}, {}, 422, "invalid_image"),
    "truncated": ({"image": ("x.png", TRUNCATED)}, {}, 422, "invalid_image"),
    "gif": ({"image": ("x.gif", b"GIF89a" + b"\0" * 64)}, {}, 422, "invalid_image"),
    "too many pixels (header)": ({"image": ("x.png", png_header_only(10000, 5000))}, {}, 413, "image_too_large"),
    "no image field": ({"mask": ("m.png", GOOD)}, {}, 422, "invalid_image"),
    "image as text": ({}, {"image": "hello"}, 422, "invalid_image"),
    "zero-size bbox": ({"image": ("x.png", GOOD)}, {"bbox": "10,10,0,0"}, 422, "invalid_bbox"),
    "negative bbox": ({"image": ("x.png", GOOD)}, {"bbox": "10,10,-20,20"}, 422, "invalid_bbox"),
    "NaN bbox": ({"image": ("x.png", GOOD)}, {"bbox": "nan,10,20,20"}, 422, "invalid_bbox"),
    "bbox outside": ({"image": ("x.png", GOOD)}, {"bbox": "500,500,20,20"}, 422, "invalid_bbox"),
    "absurd bbox": ({"image": ("x.png", GOOD)}, {"bbox": "0,0,100000,100000"}, 422, "invalid_bbox"),
    "bbox 3 numbers": ({"image": ("x.png", GOOD)}, {"bbox": "1,2,3"}, 422, "invalid_bbox"),
    "bad K": ({"image": ("x.png", GOOD)}, {"K": "1,2,3"}, 422, "invalid_intrinsics"),
    "K negative focal": ({"image": ("x.png", GOOD)}, {"K": "-5,0,1,0,5,1,0,0,1"}, 422, "invalid_intrinsics"),
    "mask wrong size": ({"image": ("x.png", GOOD), "mask": ("m.png", png_bytes(np.ones((5, 5), np.uint8)))},
                        {}, 422, "invalid_mask"),
    "mask jpeg": ({"image": ("x.png", GOOD), "mask": ("m.jpg", _jpeg(sample_image()))}, {}, 422, "invalid_mask"),
    "mask empty file": ({"image": ("x.png", GOOD), "mask": ("m.png", b"")}, {}, 422, "invalid_mask"),
    "mask not an image": ({"image": ("x.png", GOOD), "mask": ("m.png", b"not a png")}, {}, 422, "invalid_mask"),
    "mask truncated": ({"image": ("x.png", GOOD), "mask": ("m.png", png_bytes(np.ones((96, 128), np.uint8))[:60])},
                       {}, 422, "invalid_mask"),
    "top_k 0": ({"image": ("x.png", GOOD)}, {"top_k": "0"}, 422, "invalid_input"),
    "top_k text": ({"image": ("x.png", GOOD)}, {"top_k": "many"}, 422, "invalid_input"),
    "unknown field": ({"image": ("x.png", GOOD)}, {"colour": "red"}, 422, "invalid_input"),
    "unknown object": ({"image": ("x.png", GOOD)}, {"object_ids": "0" * 32}, 404, "object_not_found"),
    "unknown object (junk id)": ({"image": ("x.png", GOOD)}, {"object_ids": "../../etc"}, 404, "object_not_found"),
}


@pytest.mark.parametrize("case", list(BAD_MULTIPART))
def test_bad_multipart_input_is_4xx_and_changes_nothing(served, case):
    client, _ = served
    files, data, status, code = BAD_MULTIPART[case]
    before = _objects(client)
    response = client.post("/pose", files=files or None, data=data or None)
    assert_error(response, status, code)
    assert _objects(client) == before


BAD_JSON = {
    "bad base64": ({"image_base64": "***"}, 422, "invalid_image"),
    "base64 of text": ({"image_base64": base64.b64encode(b"text").decode()}, 422, "invalid_image"),
    "missing image": ({"bbox": [1, 2, 3, 4]}, 422, "invalid_input"),
    "extra key": ({"image_base64": base64.b64encode(GOOD).decode(), "foo": 1}, 422, "invalid_input"),
    "K wrong shape": ({"image_base64": base64.b64encode(GOOD).decode(), "K": [[1, 2], [3, 4]]}, 422,
                      "invalid_intrinsics"),
    "bbox text": ({"image_base64": base64.b64encode(GOOD).decode(), "bbox": "a,b"}, 422, "invalid_bbox"),
    "top_k huge": ({"image_base64": base64.b64encode(GOOD).decode(), "top_k": 10**6}, 422, "invalid_input"),
    # JSON types as openapi.yaml states them: no coercion of "5", true or ["1", ...]
    "top_k true": ({"image_base64": base64.b64encode(GOOD).decode(), "top_k": True}, 422, "invalid_input"),
    "top_k text": ({"image_base64": base64.b64encode(GOOD).decode(), "top_k": "2"}, 422, "invalid_input"),
    "bbox of texts": ({"image_base64": base64.b64encode(GOOD).decode(), "bbox": ["1", "2", "30", "30"]}, 422,
                      "invalid_input"),
    "over-padded base64": ({"image_base64": base64.b64encode(GOOD).decode() + "===="}, 422, "invalid_image"),
    "K nested 1×9": ({"image_base64": base64.b64encode(GOOD).decode(), "K": [K_FLAT]}, 422, "invalid_intrinsics"),
}


@pytest.mark.parametrize("case", list(BAD_JSON))
def test_bad_json_input_is_4xx(served, case):
    client, _ = served
    body, status, code = BAD_JSON[case]
    assert_error(client.post("/pose", json=body), status, code)


def test_malformed_json_and_wrong_content_type(served):
    client, _ = served
    assert_error(client.post("/pose", content=b"{not json", headers={"Content-Type": "application/json"}),
                 422, "invalid_input")
    assert_error(client.post("/pose", content=b"raw", headers={"Content-Type": "text/plain"}),
                 415, "unsupported_media_type")
    assert_error(client.post("/pose", content=json.dumps([1, 2]).encode(),
                             headers={"Content-Type": "application/json"}), 422, "invalid_input")


@pytest.mark.parametrize("body", [
    b'{"image_base64": "\xb2\xff"}',  # not UTF-8 (json.loads raised UnicodeDecodeError: a 500)
    b"[" * 100_000 + b"]" * 100_000,  # nesting past the recursion limit
    b'{"image_base64": "", "top_k": ' + b"1" * 5000 + b"}",  # an integer over Python's 4,300-digit limit
])
def test_json_body_that_cannot_be_read_is_422(served, body):
    client, _ = served
    response = client.post("/pose", content=body, headers={"Content-Type": "application/json"})
    assert_error(response, 422, "invalid_input")


def test_malformed_multipart_is_a_documented_400(served):
    client, _ = served
    for path, headers in (("/pose", {}), ("/objects", AUTH)):
        response = client.post(path, content=b"--x\r\nnot a part", headers={**headers,
                                                                          "Content-Type": "multipart/form-data"})
        assert_error(response, 400, "bad_request")  # no boundary: openapi.yaml documents the 400


def test_405_allow_lists_every_method_of_the_path(served):
    client, info = served
    for method, path, allow in (("OPTIONS", "/objects", "GET, POST"), ("PUT", f"/objects/{info['id']}", "GET, DELETE"),
                                ("GET", "/pose", "POST"), ("POST", "/healthz", "GET")):
        response = client.request(method, path, headers=AUTH)
        assert_error(response, 405, "method_not_allowed")
        assert response.headers["allow"] == allow, (method, path)


def test_framework_errors_use_the_same_shape(served):
    client, info = served
    assert_error(client.get("/nope"), 404, "not_found")
    assert_error(client.get("/pose"), 405, "method_not_allowed")
    assert_error(client.get(f"/objects/{info['id']}/templates/abc.png", headers=AUTH), 422, "validation_error")


def test_no_object_registered_is_409(app_factory):
    client = app_factory()
    assert_error(client.post("/pose", files={"image": ("x.png", GOOD)}), 409, "no_objects")


def test_upload_over_size_limit_is_413(app_factory):
    client = app_factory(max_upload_bytes=2000)
    big = png_bytes(np.random.default_rng(2).integers(0, 255, (64, 64, 3), dtype=np.uint8))
    assert len(big) > 2000
    assert_error(client.post("/pose", files={"image": ("x.png", big)}), 413, "payload_too_large")
    assert_error(client.post("/pose", json={"image_base64": base64.b64encode(big).decode()}), 413,
                 "payload_too_large")

    def chunked():  # no Content-Length: the streaming counter must catch it
        for _ in range(1000):
            yield b"x" * 1000

    response = client.post("/pose", content=chunked(), headers={"Content-Type": "application/json"})
    assert_error(response, 413, "payload_too_large")


def test_api_key(app_factory):
    client = app_factory(api_key="pose-key")
    assert_error(client.post("/pose", files={"image": ("x.png", GOOD)}), 401, "unauthorized")
    assert_error(client.post("/pose", files={"image": ("x.png", GOOD)}, headers={"X-API-Key": "nope"}), 403,
                 "forbidden")
    # right key: gets past auth (409: nothing registered in this app)
    assert_error(client.post("/pose", files={"image": ("x.png", GOOD)}, headers={"X-API-Key": "pose-key"}),
                 409, "no_objects")
