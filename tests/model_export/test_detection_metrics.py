"""COCO/BOP 2D detection AP and recall on hand-worked examples, ignored ground truth included."""

from __future__ import annotations

import numpy as np
import pytest

from model_export.detection_metrics import (
    GroundTruthBox,
    ScoredBox,
    average_precision,
    detection_scores,
    match_detections,
)


def box(*values: float) -> np.ndarray:
    return np.array(values, np.float64)


TRUTH = {"A": [GroundTruthBox(box(100, 100, 20, 20)), GroundTruthBox(box(0, 0, 10, 10))],
         "B": [GroundTruthBox(box(50, 50, 10, 10), ignore=True)]}
DETECTIONS = [ScoredBox("A", box(100, 100, 20, 20), 0.9),  # exact on the first box
              ScoredBox("A", box(300, 300, 10, 10), 0.8),  # on nothing
              ScoredBox("A", box(0, 0, 10, 6.2), 0.7),  # IoU 0.62 with the second box
              ScoredBox("B", box(50, 50, 10, 10), 0.6)]  # on the ignored box: dropped


def test_matching_drops_detections_of_ignored_boxes_and_needs_the_threshold():
    scores, hits = match_detections(DETECTIONS, TRUTH, 0.5)
    assert scores.tolist() == [0.9, 0.8, 0.7] and hits.tolist() == [True, False, True]
    _, hits = match_detections(DETECTIONS, TRUTH, 0.65)
    assert hits.tolist() == [True, False, False]


def test_a_box_is_matched_once_and_a_duplicate_is_a_false_alarm():
    duplicate = [ScoredBox("A", box(100, 100, 20, 20), 0.9), ScoredBox("A", box(101, 100, 20, 20), 0.8)]
    _, hits = match_detections(duplicate, TRUTH, 0.5)
    assert hits.tolist() == [True, False]


def test_ap_by_hand():
    # At IoU 0.50-0.60: hits T F T of 2 boxes → precision envelope 1 up to recall 0.5 (51 of the 101 points), 2/3
    # after (50 points). From 0.65 up: T F F → 1 up to recall 0.5, 0 after.
    ap_low, ap_high = (51 + 50 * 2 / 3) / 101, 51 / 101
    assert average_precision(np.array([True, False, True]), 2) == pytest.approx(ap_low)
    scores = detection_scores(DETECTIONS, TRUTH)
    assert scores["ap50"] == pytest.approx(ap_low) and scores["ap75"] == pytest.approx(ap_high)
    assert scores["ap"] == pytest.approx((3 * ap_low + 7 * ap_high) / 10)  # 3 thresholds of 10 hit the 0.62 box
    assert scores["recall50"] == 1.0 and scores["positives"] == 2 and scores["detections"] == 4


def test_no_detection_scores_zero_and_no_box_is_undefined():
    assert detection_scores([], TRUTH)["ap"] == 0.0 and detection_scores([], TRUTH)["recall50"] == 0.0
    assert np.isnan(average_precision(np.array([True]), 0))
