"""confidence: the evidence read from the scored templates, and the calibrator's logistic model."""

from __future__ import annotations

import numpy as np
import pytest

from service.engine.geometry.rotations import geodesic_deg
from service.engine.pose.confidence import EVIDENCE, Calibrator, match_evidence


def rotation_z(deg: float) -> np.ndarray:
    a = np.deg2rad(deg)
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])


def evidence_of(values: np.ndarray) -> dict[str, float]:
    return dict(zip(EVIDENCE, values.tolist()))


def test_gaps_read_the_best_other_object_and_the_best_other_pose():
    # object 0: the candidate at 0°, a neighbour at 10° (same pose), a rival at 90° (another pose);
    # object 1: its best template.
    scores = np.array([0.60, 0.58, 0.45, 0.50], np.float32)
    objects = np.array([0, 0, 0, 1])
    rotations = np.stack([rotation_z(0), rotation_z(10), rotation_z(90), rotation_z(0)])
    coverage = np.array([0.4, 0.4, 0.3, 0.5])
    e = evidence_of(match_evidence(0, scores, objects, rotations, coverage, shift_cells=1.5, scale=1.25,
                                   align_gain=0.05))
    assert e["score"] == pytest.approx(0.60)
    assert e["object_gap"] == pytest.approx(0.10)  # 0.60 − object 1's 0.50
    assert e["pose_gap"] == pytest.approx(0.15)  # 0.60 − the 90° template's 0.45; the 10° one is the same pose
    assert e["agreement"] == pytest.approx(2 / 3)  # itself and the 10° template, of object 0's three
    assert e["coverage"] == pytest.approx(0.4)
    assert e["shift_cells"] == 1.5 and e["log_scale"] == pytest.approx(np.log(1.25))
    assert e["median_gap"] == pytest.approx(0.02, abs=1e-6)  # 0.60 − the median of object 0's 0.60, 0.58, 0.45
    assert e["align_gain"] == pytest.approx(0.05)


def test_a_lone_object_and_a_lone_pose_count_their_gap_from_zero():
    scores = np.array([0.5, 0.49], np.float32)
    e = evidence_of(match_evidence(1, scores, np.array([0, 0]), np.stack([rotation_z(0), rotation_z(5)]),
                                   np.array([0.3, 0.3])))
    assert e["object_gap"] == pytest.approx(0.49) and e["pose_gap"] == pytest.approx(0.49)
    assert e["agreement"] == 1.0 and e["shift_cells"] == 0.0 and e["log_scale"] == 0.0 and e["align_gain"] == 0.0
    assert e["without_k"] == 0.0
    assert evidence_of(match_evidence(1, scores, np.array([0, 0]), np.stack([rotation_z(0), rotation_z(5)]),
                                      np.array([0.3, 0.3]), without_k=True))["without_k"] == 1.0


def test_a_worse_candidate_has_a_negative_gap():
    scores = np.array([0.7, 0.4], np.float32)
    rotations = np.stack([rotation_z(0), rotation_z(180)])
    e = evidence_of(match_evidence(1, scores, np.array([0, 0]), rotations, np.ones(2)))
    assert geodesic_deg(rotations[0], rotations[1]) > 30
    assert e["pose_gap"] == pytest.approx(-0.3)


def test_calibrator_is_a_logistic_model_of_the_named_evidence():
    calibrator = Calibrator(("score", "pose_gap"), np.array([0.5, 0.1]), np.array([0.1, 0.05]),
                            np.array([2.0, 1.0]), -0.5)
    evidence = np.zeros(len(EVIDENCE))
    evidence[EVIDENCE.index("score")], evidence[EVIDENCE.index("pose_gap")] = 0.6, 0.2
    expected = 1 / (1 + np.exp(-(2.0 * 1.0 + 1.0 * 2.0 - 0.5)))
    assert calibrator.probability(evidence) == pytest.approx(expected)
    assert calibrator.probability(np.stack([evidence, evidence])).shape == (2,)
    again = Calibrator.from_manifest(calibrator.to_manifest())
    assert again is not None and again.probability(evidence) == pytest.approx(expected)
    assert Calibrator.from_manifest(None) is None


def test_a_calibrator_with_a_hidden_layer_reads_the_evidence_through_it():
    hidden_w, hidden_b = np.array([[1.0, -2.0], [0.5, 1.0]]), np.array([0.1, -0.2])
    calibrator = Calibrator(("score", "pose_gap"), np.array([0.5, 0.1]), np.array([0.1, 0.05]),
                            np.array([2.0, -1.0]), 0.3, hidden_w, hidden_b)
    evidence = np.zeros(len(EVIDENCE))
    evidence[EVIDENCE.index("score")], evidence[EVIDENCE.index("pose_gap")] = 0.6, 0.2
    hidden = np.tanh(np.array([1.0, 2.0]) @ hidden_w + hidden_b)
    expected = 1 / (1 + np.exp(-(hidden @ np.array([2.0, -1.0]) + 0.3)))
    assert calibrator.probability(evidence) == pytest.approx(expected)
    assert calibrator.probability(np.stack([evidence] * 3)).shape == (3,)
    block = calibrator.to_manifest()
    assert block["hidden"] == {"weights": hidden_w.tolist(), "bias": hidden_b.tolist()}
    again = Calibrator.from_manifest(block)
    assert again is not None and again.probability(evidence) == pytest.approx(expected)
    assert "hidden" not in Calibrator(("score",), np.zeros(1), np.ones(1), np.ones(1), 0.0).to_manifest()


def test_calibrator_refuses_unknown_evidence_and_bad_shapes():
    with pytest.raises(ValueError, match="unknown evidence"):
        Calibrator(("luck",), np.zeros(1), np.ones(1), np.ones(1), 0.0)
    with pytest.raises(ValueError):
        Calibrator(("score",), np.zeros(2), np.ones(2), np.ones(2), 0.0)
    with pytest.raises(ValueError):
        Calibrator(("score",), np.zeros(1), np.zeros(1), np.ones(1), 0.0)
    with pytest.raises(ValueError, match="both"):
        Calibrator(("score",), np.zeros(1), np.ones(1), np.ones(3), 0.0, np.ones((1, 3)))
    with pytest.raises(ValueError, match="units"):
        Calibrator(("score",), np.zeros(1), np.ones(1), np.ones(3), 0.0, np.ones((2, 3)), np.zeros(3))
    with pytest.raises(ValueError, match="units"):
        Calibrator(("score",), np.zeros(1), np.ones(1), np.ones(1), 0.0, np.ones((1, 3)), np.zeros(3))
