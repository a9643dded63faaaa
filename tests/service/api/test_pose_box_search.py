"""/pose box_search: the request field that turns the box search off for one request, and boxes_tried."""

from __future__ import annotations

import base64

from service_helpers import assert_error, png_bytes, sample_image
from test_pose_confidence import model_copy, ready_box

BOX = "32,24,64,48"  # the grey rectangle of sample_image()


def pose(client, **data):
    return client.post("/pose", files={"image": ("frame.png", png_bytes(sample_image()))}, data={"bbox": BOX, **data})


def test_box_search_false_tries_the_given_box_only(app_factory, tmp_path):
    # Without a calibration every answer is unsure, so the search tries every factor of search_scales, then
    # the box moved by each search_shifts fraction in four directions.
    client = app_factory(model=model_copy(tmp_path, None), search_scales=[1.0, 1.2, 0.85], search_shifts=[0.08])
    ready_box(client)
    searched = pose(client)
    assert searched.status_code == 200, searched.text
    assert searched.json()["boxes_tried"] == 7
    for value in ("false", "0", "No", " off "):
        answer = pose(client, box_search=value)
        assert answer.status_code == 200, answer.text
        assert answer.json()["boxes_tried"] == 1, value
    assert pose(client, box_search="true").json()["boxes_tried"] == 7
    image = base64.b64encode(png_bytes(sample_image())).decode()
    as_json = client.post("/pose", json={"image_base64": image, "bbox": BOX, "box_search": False})
    assert as_json.status_code == 200, as_json.text
    assert as_json.json()["boxes_tried"] == 1


def test_a_confident_first_answer_ends_the_search(app_factory, tmp_path):
    # confidence = 1 for every answer: the first box is confident enough, nothing more is cropped.
    always_sure = {"features": ["score"], "mean": [0.0], "scale": [1.0], "weights": [0.0], "bias": 50.0}
    client = app_factory(model=model_copy(tmp_path, always_sure), search_scales=[1.0, 1.2, 0.85])
    ready_box(client)
    body = pose(client).json()
    assert body["confidence"] > 0.99 and body["boxes_tried"] == 1


def test_bad_box_search_values_are_refused(app_factory, tmp_path):
    client = app_factory(model=model_copy(tmp_path, None))
    ready_box(client)
    assert "box_search must be true or false" in assert_error(pose(client, box_search="maybe"), 422,
                                                              "invalid_input")["message"]
    image = base64.b64encode(png_bytes(sample_image())).decode()
    assert_error(client.post("/pose", json={"image_base64": image, "box_search": "false"}), 422, "invalid_input")
    assert_error(client.post("/pose", json={"image_base64": image, "box_search": 0}), 422, "invalid_input")
