"""/pose's ``refine`` field: the render-and-compare refinement runs on the registered mesh where asked, says what
it did in each candidate's ``refinement`` and in ``timing_ms``, and is skipped (saying why) without K."""

from __future__ import annotations

import base64

import numpy as np
import pytest
from service_helpers import assert_error, png_bytes

K_FLAT = [500.0, 0.0, 160.0, 0.0, 500.0, 120.0, 0.0, 0.0, 1.0]


def _frame() -> bytes:
    image = np.full((240, 320, 3), 60, np.uint8)
    image[100:160, 140:220] = 170
    return png_bytes(image)


def _post(client, **fields):
    return client.post("/pose", files={"image": ("full.png", _frame())},
                       data={"bbox": "140,100,80,60", "min_confidence": "0", **fields})


def test_refinement_is_off_unless_asked_and_the_answer_says_nothing_of_it(served):
    client, _ = served
    body = _post(client, K=",".join(map(str, K_FLAT))).json()
    assert body["refinement"] is None and body["candidates"][0]["refinement"] is None
    assert "refine" not in body["timing_ms"]


def test_refine_true_with_K_renders_the_mesh_and_reports_what_it_did(served):
    client, _ = served
    response = _post(client, K=",".join(map(str, K_FLAT)), refine="true", top_k="2")
    assert response.status_code == 200, response.text
    body = response.json()
    first = body["candidates"][0]
    refinement = first["refinement"]
    assert refinement["status"] in ("refined", "kept")
    assert refinement["passes"] >= 1
    assert refinement["coarse_pose_source"] in ("correspondences", "templates")
    if refinement["status"] == "refined":
        assert first["pose_source"] == "refined" and refinement["reason"] is None
        assert refinement["agreement"] >= refinement["agreement_before"]
    else:
        assert first["pose_source"] == refinement["coarse_pose_source"] and refinement["reason"]
    # one hypothesis by default (render_refine_hypotheses): the second candidate is not refined
    assert body["candidates"][1]["refinement"]["status"] == "skipped"
    assert body["timing_ms"]["refine"] > 0
    assert body["refinement"] == refinement  # the answer is candidates[0] (min_confidence 0)
    R = np.array(first["rotation"]["matrix"])
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-6) and first["translation_mm"][2] > 0


def test_refine_without_K_is_skipped_and_says_why(served):
    client, _ = served
    body = _post(client, refine="true").json()
    assert body["candidates"][0]["refinement"] == {
        "status": "skipped", "reason": "no_intrinsics", "coarse_pose_source": None, "passes": None,
        "inliers": None, "pairs": None, "agreement": None, "agreement_before": None}
    assert body["candidates"][0]["pose_source"] != "refined"


def test_refine_in_a_json_body(served):
    client, _ = served
    response = client.post("/pose", json={"image_base64": base64.b64encode(_frame()).decode(),
                                          "bbox": [140, 100, 80, 60], "K": K_FLAT, "refine": True,
                                          "min_confidence": 0})
    assert response.status_code == 200, response.text
    assert response.json()["candidates"][0]["refinement"]["status"] in ("refined", "kept")


@pytest.mark.parametrize("value", ["maybe", "2"])
def test_a_refine_that_is_not_a_flag_is_422(served, value):
    client, _ = served
    assert_error(_post(client, refine=value), 422, "invalid_input")


def test_a_json_refine_that_is_not_a_boolean_is_422(served):
    client, _ = served
    response = client.post("/pose", json={"image_base64": base64.b64encode(_frame()).decode(), "refine": "yes"})
    assert_error(response, 422, "invalid_input")
