"""/pose confidence and rejection: every candidate's confidence, min_confidence (request and setting), the
explicit "no match" answer, and a model without a calibration."""

from __future__ import annotations

import base64
import json
import math
import shutil
from pathlib import Path

import pytest
from service_helpers import REPO_ROOT, assert_error, box_ply, png_bytes, register, sample_image, wait_status

from service.engine.pose.confidence import EVIDENCE

DEFAULT_MODEL = REPO_ROOT / "models" / "default"


def model_copy(tmp_path: Path, confidence: dict | None) -> Path:
    """models/default with its manifest's confidence block replaced (None: removed); graphs unchanged."""
    folder = tmp_path / ("calibrated" if confidence else "uncalibrated")
    shutil.copytree(DEFAULT_MODEL, folder)
    manifest = json.loads((folder / "manifest.json").read_text())
    manifest.pop("confidence", None)
    if confidence:
        manifest["confidence"] = confidence
    (folder / "manifest.json").write_text(json.dumps(manifest))
    return folder


# confidence = sigmoid(10 · (score − 0.3)): a known function of the answer's score
BY_SCORE = {"features": ["score"], "mean": [0.3], "scale": [0.1], "weights": [1.0], "bias": 0.0}


def ready_box(client) -> dict:
    info = wait_status(client, register(client, box_ply(), "box")["id"])
    assert info["status"] == "ready", info
    return info


def pose(client, **data):
    return client.post("/pose", files={"image": ("crop.png", png_bytes(sample_image()))}, data=data)


def test_every_candidate_has_its_calibrated_confidence(app_factory, tmp_path):
    client = app_factory(model=model_copy(tmp_path, BY_SCORE), min_confidence=0.0)
    info = ready_box(client)
    body = pose(client, top_k="3").json()
    assert body["object_id"] == info["id"] and body["min_confidence"] == 0.0
    for candidate in body["candidates"]:
        expected = 1 / (1 + math.exp(-(candidate["score"] - 0.3) / 0.1))
        assert candidate["confidence"] == pytest.approx(expected, abs=1e-4)
    assert body["confidence"] == body["candidates"][0]["confidence"]
    assert "confidence" in body["timing_ms"]


def test_below_min_confidence_the_answer_is_null_and_the_candidates_stay(app_factory, tmp_path):
    client = app_factory(model=model_copy(tmp_path, BY_SCORE), min_confidence=0.0)
    ready_box(client)
    answered = pose(client).json()
    confidence = answered["confidence"]
    assert 0.0 < confidence < 1.0
    refused = pose(client, min_confidence=str(min(1.0, confidence + 1e-3)))
    assert refused.status_code == 200, refused.text
    body = refused.json()
    answer_fields = ("object_id", "object_name", "score", "confidence", "rotation", "translation_mm", "pose_source",
                     "template_index")
    assert all(body[field] is None for field in answer_fields), body
    assert body["min_confidence"] == pytest.approx(min(1.0, confidence + 1e-3))
    assert body["candidates"][0]["template_index"] == answered["template_index"]
    kept = pose(client, min_confidence=str(confidence - 1e-3)).json()
    assert kept["object_id"] == answered["object_id"]
    image = base64.b64encode(png_bytes(sample_image())).decode()
    as_json = client.post("/pose", json={"image_base64": image, "min_confidence": 1.0}).json()
    assert as_json["object_id"] is None and as_json["min_confidence"] == 1.0


def test_the_setting_is_the_default_threshold(app_factory, tmp_path):
    client = app_factory(model=model_copy(tmp_path, BY_SCORE), min_confidence=1.0)
    ready_box(client)
    body = pose(client).json()
    assert body["min_confidence"] == 1.0 and body["object_id"] is None
    assert pose(client, min_confidence="0").json()["object_id"] is not None


def test_a_model_without_calibration_answers_without_confidence_and_refuses_a_threshold(app_factory, tmp_path):
    client = app_factory(model=model_copy(tmp_path, None), min_confidence=0.9)
    info = ready_box(client)
    body = pose(client).json()
    assert body["object_id"] == info["id"] and body["confidence"] is None and body["min_confidence"] == 0.0
    assert body["candidates"][0]["confidence"] is None
    error = assert_error(pose(client, min_confidence="0.5"), 422, "invalid_input")
    assert "calibration" in error["message"]
    assert pose(client, min_confidence="0").status_code == 200


@pytest.mark.parametrize("value", ["abc", "1.5", "-0.1", "nan"])
def test_bad_min_confidence_is_a_422(served, value):
    client, _ = served
    assert_error(pose(client, min_confidence=value), 422, "invalid_input")


def test_json_min_confidence_out_of_range_is_a_422(served):
    client, _ = served
    image = base64.b64encode(png_bytes(sample_image())).decode()
    assert_error(client.post("/pose", json={"image_base64": image, "min_confidence": 2}), 422)
    assert_error(client.post("/pose", json={"image_base64": image, "min_confidence": "0.5"}), 422)


def test_the_default_model_evidence_names_are_known():
    manifest = json.loads((DEFAULT_MODEL / "manifest.json").read_text())
    block = manifest.get("confidence")
    assert block is not None, "models/default has no confidence calibration (python -m model_export.calibrate --write)"
    assert set(block["features"]) <= set(EVIDENCE)
