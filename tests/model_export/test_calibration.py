"""Calibration metrics (AUROC, ECE, risk–coverage) and the logistic fit behind the confidence."""

from __future__ import annotations

import itertools
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from model_export import calibrate
from model_export.calibrate import Samples, fit_calibrator, held_out_probabilities
from model_export.evaluate import background_box
from model_export.metrics import (
    auroc,
    expected_calibration_error,
    kept_at_threshold,
    reliability_bins,
    risk_coverage,
)
from service.engine.logistic import fit_logistic
from service.engine.pose.confidence import EVIDENCE


def test_auroc_is_the_share_of_right_wrong_pairs_ranked_right_with_ties_half():
    rng = np.random.default_rng(0)
    scores = rng.integers(0, 5, 40).astype(float)  # many ties
    labels = rng.random(40) < 0.4
    pairs = [(1.0 if a > b else 0.5 if a == b else 0.0)
             for a, b in itertools.product(scores[labels], scores[~labels])]
    assert auroc(scores, labels) == pytest.approx(np.mean(pairs))
    assert auroc(np.arange(4.0), np.array([0, 0, 1, 1], bool)) == 1.0
    assert np.isnan(auroc(np.arange(3.0), np.ones(3, bool)))


def test_ece_is_zero_when_each_bin_matches_its_rate_and_measures_the_gap_otherwise():
    probabilities = np.array([0.25] * 4 + [0.75] * 4)
    labels = np.array([1, 0, 0, 0, 1, 1, 1, 0], bool)
    assert expected_calibration_error(probabilities, labels) == pytest.approx(0.0)
    assert expected_calibration_error(np.full(4, 0.9), np.array([1, 1, 0, 0], bool)) == pytest.approx(0.4)
    bins = reliability_bins(probabilities, labels, bins=4)
    assert [b["count"] for b in bins] == [0, 4, 0, 4] and bins[1]["accuracy"] == 0.25


def test_risk_coverage_keeps_the_most_confident_first():
    coverage, accuracy = risk_coverage(np.array([0.9, 0.1, 0.8, 0.2]), np.array([1, 0, 0, 1], bool))
    assert coverage.tolist() == [0.25, 0.5, 0.75, 1.0]
    assert accuracy.tolist() == pytest.approx([1.0, 0.5, 2 / 3, 0.5])
    kept = kept_at_threshold(np.array([0.9, 0.1, 0.8, 0.2]), np.array([1, 0, 0, 1], bool), 0.5)
    assert kept == {"threshold": 0.5, "coverage": 50.0, "kept_accuracy": 50.0}


def test_logistic_fit_recovers_the_generating_model():
    rng = np.random.default_rng(1)
    x = rng.normal(size=(20_000, 2))
    true_w, true_b = np.array([1.5, -0.7]), 0.3
    y = rng.random(len(x)) < 1 / (1 + np.exp(-(x @ true_w + true_b)))
    w, b = fit_logistic(x, y.astype(float), l2=0.0)
    assert w == pytest.approx(true_w, abs=0.08) and b == pytest.approx(true_b, abs=0.06)


def synthetic_samples(rng, objects=4, per_object=300) -> Samples:
    """Evidence whose pose gap decides rightness through a known logistic law."""
    evidence = rng.normal(0.3, 0.1, size=(objects * per_object, len(EVIDENCE)))
    gap = evidence[:, EVIDENCE.index("pose_gap")]
    right = rng.random(len(gap)) < 1 / (1 + np.exp(-(gap - 0.3) * 30))
    group = np.repeat([f"o{i}" for i in range(objects)], per_object)
    return Samples(evidence, right, group, np.full(len(gap), "bbox"))


def test_a_fitted_calibrator_is_calibrated_and_ranks_on_held_out_objects():
    samples = synthetic_samples(np.random.default_rng(2))
    held_out = held_out_probabilities(samples, ("score", "pose_gap"))
    assert auroc(held_out, samples.right) > 0.85
    assert expected_calibration_error(held_out, samples.right) < 0.05
    calibrator = fit_calibrator(samples, ("score", "pose_gap"))
    assert abs(calibrator.weights[1]) > 5 * abs(calibrator.weights[0])  # the evidence that matters weighs


def test_background_box_overlaps_no_object_and_gives_up_when_none_fits():
    rng = np.random.default_rng(3)
    occupied = np.array([[100, 100, 200, 150], [0, 0, 50, 50]], float)
    for _ in range(50):
        x, y, w, h = background_box((640, 480), occupied, (80, 60), rng)
        assert x >= 0 and x + w <= 640 and y >= 0 and y + h <= 480 and (w, h) == (80, 60)
        for ox, oy, ow, oh in occupied:
            assert x + w <= ox or ox + ow <= x or y + h <= oy or oy + oh <= y
    assert background_box((100, 100), np.array([[0, 0, 100, 100]], float), (10, 10), rng) is None


def test_a_fit_from_saved_samples_records_where_they_came_from_not_the_command_flags(tmp_path):
    model = tmp_path / "model"
    shutil.copytree(Path(__file__).resolve().parents[2] / "models" / "effnet-lite0-none", model)
    samples = synthetic_samples(np.random.default_rng(4))
    provenance = {"queries_per_object": 7, "objects": [["a", "b"], ["c"]], "occlusion": "heavy"}
    saved = tmp_path / "samples.npz"
    np.savez(saved, **samples.__dict__, provenance=np.array(json.dumps(provenance)))
    assert calibrate.main(["--model", str(model), "--samples-in", str(saved), "--features", "score,pose_gap",
                           "--queries", "100", "--training-groups", "2", "--hidden-units", "0", "--write"]) == 0
    fitted_on = json.loads((model / "manifest.json").read_text())["confidence"]["fitted_on"]
    assert fitted_on["queries_per_object"] == 7 and fitted_on["objects"] == [["a", "b"], ["c"]]
    assert fitted_on["samples"] == len(samples.right)
    assert fitted_on["data"].endswith("occlusion heavy")


def test_samples_from_several_files_pool_and_are_summarised_per_distance_range(tmp_path, capsys):
    model = tmp_path / "model"
    shutil.copytree(Path(__file__).resolve().parents[2] / "models" / "effnet-lite0-none", model)
    near = synthetic_samples(np.random.default_rng(5))
    old_file = tmp_path / "near.npz"  # saved before samples recorded their distance range
    np.savez(old_file, **{k: v for k, v in near.__dict__.items() if k != "distance"})
    far = synthetic_samples(np.random.default_rng(6))
    far = calibrate.Samples(far.evidence, far.right, far.group, far.kind, np.full(len(far.right), "far"))
    far_file = tmp_path / "far.npz"
    np.savez(far_file, **far.__dict__)
    assert calibrate.main(["--model", str(model), "--samples-in", str(old_file), str(far_file),
                           "--features", "score,pose_gap", "--hidden-units", "0", "--write"]) == 0
    fitted_on = json.loads((model / "manifest.json").read_text())["confidence"]["fitted_on"]
    assert fitted_on["samples"] == len(near.right) + len(far.right)
    assert "camera distance ranges default, far, occlusion default" in fitted_on["data"]
    capsys.readouterr()
    assert calibrate.main(["--model", str(model), "--samples-in", str(far_file), "--current",
                           "--features", "score,pose_gap", "--hidden-units", "0"]) == 0
    printed = capsys.readouterr().out
    assert '"stored_confidence"' in printed and '"leave_one_object_out"' in printed


def test_the_summary_splits_by_distance_range_only_when_there_are_several():
    samples = synthetic_samples(np.random.default_rng(7))
    probabilities = held_out_probabilities(samples, ("score", "pose_gap"))
    assert "by_distance" not in calibrate.summary(probabilities, samples)
    ranges = np.where(np.arange(len(samples.right)) % 2 == 0, "default", "far")
    split = calibrate.Samples(samples.evidence, samples.right, samples.group, samples.kind, ranges)
    by_distance = calibrate.summary(probabilities, split)["by_distance"]
    assert set(by_distance) == {"default", "far"}
    far = ranges == "far"
    assert by_distance["far"]["bbox"]["answers"] == int(far.sum())
    assert by_distance["far"]["bbox"]["ece"] == round(expected_calibration_error(probabilities[far],
                                                                                 samples.right[far]), 3)


def test_an_unknown_distance_range_is_refused():
    with pytest.raises(SystemExit):
        calibrate.main(["--distances", "default,nearby"])


def test_the_hidden_layer_learns_evidence_that_counts_only_together_where_a_linear_model_cannot():
    rng = np.random.default_rng(8)
    samples = synthetic_samples(rng)
    # right when the pose gap and the pair share are both high or both low: no single weight can say so
    evidence = samples.evidence
    gap = (evidence[:, EVIDENCE.index("pose_gap")] - 0.3) / 0.1
    share = (evidence[:, EVIDENCE.index("pair_inlier_share")] - 0.3) / 0.1
    truth = 1 / (1 + np.exp(-3 * gap * share))
    right = rng.random(len(gap)) < truth
    samples = Samples(evidence, right, samples.group, samples.kind)
    features = ("score", "pose_gap", "pair_inlier_share")
    linear = held_out_probabilities(samples, features)
    hidden = held_out_probabilities(samples, features, hidden_units=2)
    assert auroc(linear, right) < 0.6
    # the generating law itself ranks at about 0.85 here; held out, 2 units a net reach 0.73-0.78 over seeds 8-10
    assert auroc(hidden, right) > 0.7 and auroc(truth, right) < 0.9
    calibrator = fit_calibrator(samples, features, hidden_units=2)
    assert calibrator.hidden_weights is not None
    assert calibrator.hidden_weights.shape == (3, 2 * calibrate.HIDDEN_SEEDS)
    # the averaged nets are one layer: its probability is the mean of their logits through the sigmoid
    again = fit_calibrator(samples, features, hidden_units=2)
    assert np.array_equal(again.hidden_weights, calibrator.hidden_weights)  # seeded: the same fit twice


def test_a_linear_fit_is_still_written_on_request(tmp_path):
    model = tmp_path / "model"
    shutil.copytree(Path(__file__).resolve().parents[2] / "models" / "effnet-lite0-none", model)
    saved = tmp_path / "samples.npz"
    np.savez(saved, **synthetic_samples(np.random.default_rng(9)).__dict__)
    assert calibrate.main(["--model", str(model), "--samples-in", str(saved), "--features", "score,pose_gap",
                           "--hidden-units", "0", "--write"]) == 0
    block = json.loads((model / "manifest.json").read_text())["confidence"]
    assert "hidden" not in block and len(block["weights"]) == 2 and block["fitted_on"]["model"].startswith("linear")
    assert calibrate.main(["--model", str(model), "--samples-in", str(saved), "--features", "score,pose_gap",
                           "--write"]) == 0
    block = json.loads((model / "manifest.json").read_text())["confidence"]
    assert len(block["hidden"]["bias"]) == calibrate.HIDDEN_UNITS * calibrate.HIDDEN_SEEDS
    assert "tanh units" in block["fitted_on"]["model"]


class _Answer:
    def __init__(self, R_m2c):
        self.object_id, self.R_m2c, self.evidence = "thing", R_m2c, np.zeros(len(EVIDENCE))


class _Estimate:
    def __init__(self, best, crop_centre):
        self.best, self.crop_centre, self.boxes_tried = best, crop_centre, 1


class _TruthfulEngine:
    """Answers the query's true rotation: in the camera's frame with K, in the crop's frame without (as the
    engine does), or, with ``frame_blind``, the camera-frame rotation whatever it is given."""

    def __init__(self, queries, frame_blind=False):
        self.queries, self.frame_blind = queries, frame_blind

    def estimate(self, image, bbox, K):
        from service.engine.geometry.rotations import ray_alignment_rotation

        q = self.queries
        i = int(image[0, 0, 0])  # the query's index, written into its image
        centre = np.array([bbox[0] + bbox[2] / 2, bbox[1] + bbox[3] / 2])
        R = q.R_m2c[i] if K is not None or self.frame_blind else ray_alignment_rotation(q.K, centre) @ q.R_m2c[i]
        return _Estimate(_Answer(R), centre)


def test_answers_without_k_are_judged_in_the_crops_frame():
    from model_export.synthetic_eval import SyntheticQueries

    n = 6
    images = np.zeros((n, 256, 256, 3), np.uint8)
    images[:, 0, 0, 0] = np.arange(n)
    # off-centre boxes: the first crop looks 21 degrees off the optical axis, so its frame differs from the camera's
    boxes = np.array([[10 + 30 * i, 20 + 25 * i, 60, 60] for i in range(n)], float)
    turns = [np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
             for a in np.deg2rad(20 * np.arange(n))]
    queries = SyntheticQueries(images, np.array([[300.0, 0, 128], [0, 300.0, 128], [0, 0, 1]]), np.stack(turns),
                               np.tile([0, 0, 500.0], (n, 1)), boxes, boxes)
    truthful = calibrate.collect(_TruthfulEngine(queries), {"thing": queries}, background_per_image=0.0)
    assert list(np.unique(truthful.kind)) == ["bbox", "crop", "detector"] and truthful.right.all()
    blind = calibrate.collect(_TruthfulEngine(queries, frame_blind=True), {"thing": queries},
                              background_per_image=0.0)
    crop = blind.kind == "crop"
    assert blind.right[~crop].all() and not blind.right[crop][0]


def test_the_summary_splits_first_box_and_searched_answers_where_the_samples_record_the_search():
    samples = synthetic_samples(np.random.default_rng(8))
    probabilities = held_out_probabilities(samples, ("score", "pose_gap"))
    assert "by_search" not in calibrate.summary(probabilities, samples)  # not recorded: boxes_tried 0
    tried = np.where(np.arange(len(samples.right)) % 3 == 0, 7, 1)
    recorded = calibrate.Samples(samples.evidence, samples.right, samples.group, samples.kind, samples.distance, tried)
    by_search = calibrate.summary(probabilities, recorded)["by_search"]
    searched = tried > 1
    assert by_search["searched"]["bbox"]["answers"] == int(searched.sum())
    assert by_search["first_box"]["bbox"]["mean_confidence"] == round(100 * float(probabilities[~searched].mean()), 1)
    assert recorded.subset(searched).boxes_tried.tolist() == [7] * int(searched.sum())
