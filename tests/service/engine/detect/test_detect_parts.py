"""The detector's pure parts: box IoU and NMS, the tiled frame pass, window means and boxes, cell heads, and
the detection calibration's manifest block."""

from __future__ import annotations

import numpy as np
import pytest

from service.engine.detect.boxes import box_iou, clip_box, nms
from service.engine.detect.confidence import DETECTION_EVIDENCE, DetectionCalibrator
from service.engine.detect.frame import frame_scale, stitch, tile_frame, window_boxes, window_means
from service.engine.detect.heads import (
    CellHead,
    fit_cell_head,
    procedural_backgrounds,
    sample_rows,
    stack_heads,
    unit_rows,
)


def test_box_iou_by_hand():
    boxes = np.array([[0, 0, 10, 10], [5, 0, 10, 10], [20, 20, 5, 5], [0, 0, 10, 5]], float)
    # overlap 5×10 = 50, union 150; none; the half box inside: 50 / 100
    assert np.allclose(box_iou(boxes, np.array([0, 0, 10, 10.0])), [1.0, 50 / 150, 0.0, 0.5])
    assert box_iou(np.zeros((0, 4)), np.array([0, 0, 1, 1.0])).shape == (0,)


def test_nms_keeps_the_best_of_each_overlapping_group_in_score_order():
    boxes = np.array([[0, 0, 10, 10], [1, 0, 10, 10], [50, 50, 10, 10], [51, 50, 10, 10], [100, 0, 5, 5]], float)
    scores = np.array([0.5, 0.9, 0.3, 0.8, 0.1])
    assert nms(boxes, scores, 0.5).tolist() == [1, 3, 4]
    assert nms(boxes, scores, 0.5, limit=2).tolist() == [1, 3]
    assert nms(boxes, scores, 0.99).tolist() == [1, 3, 0, 2, 4]  # nothing overlaps that much
    assert nms(np.zeros((0, 4)), np.zeros(0), 0.5).tolist() == []


def test_clip_box_stays_inside_and_at_least_a_pixel():
    assert clip_box(np.array([-5, -5, 20, 20.0]), 10, 8).tolist() == [0, 0, 10, 8]
    x, y, w, h = clip_box(np.array([30, 30, 5, 5.0]), 10, 8)
    assert 0 <= x <= 9 and 0 <= y <= 7 and w >= 1 and h >= 1 and x + w <= 10 and y + h <= 8


def test_a_scale_makes_an_object_fill_the_crop_as_in_the_templates():
    scale = frame_scale(80.0, 224, 14, 1.1, 0.8)
    assert scale.factor * 80.0 * 1.1 == pytest.approx(224)
    assert scale.cell_px * 14 == pytest.approx(80.0 * 1.1)  # 14 cells span the object's square crop
    assert scale.window_cells == round(0.8 * 14 / 1.1)


def test_tiles_stitch_back_into_the_resized_frame():
    rng = np.random.default_rng(0)
    image = rng.integers(0, 255, (50, 70, 3), dtype=np.uint8)
    tiles, rows, cols = tile_frame(image, 1.0, 32)
    assert (rows, cols) == (2, 3) and tiles.shape == (6, 32, 32, 3)
    canvas = stitch(tiles, rows, cols)  # pixels as a "grid" of 32 × 32 cells per tile
    assert canvas.shape == (64, 96, 3)
    assert np.array_equal(canvas[:50, :70], image) and not canvas[50:].any() and not canvas[:, 70:].any()


def test_window_means_equal_the_brute_force_means_and_their_boxes_centre_on_the_windows():
    values = np.random.default_rng(1).random((9, 12))
    means = window_means(values, 4)
    assert means.shape == (6, 9)
    brute = np.array([[values[y:y + 4, x:x + 4].mean() for x in range(9)] for y in range(6)])
    assert np.allclose(means, brute)
    assert window_means(values, 20).shape == (0, 0)
    scale = frame_scale(80.0, 224, 14, 1.1, 0.8)
    boxes = window_boxes(means.shape, scale)
    assert boxes.shape == (54, 4) and np.allclose(boxes[:, 2:], 80.0)
    centre = boxes[9 + 2, :2] + 40.0  # window (row 1, col 2): its centre is (2 + w/2, 1 + w/2) cells
    assert np.allclose(centre, [(2 + scale.window_cells / 2) * scale.cell_px, (1 + scale.window_cells / 2) * scale.cell_px])


def test_a_cell_head_separates_its_objects_cells_from_the_rest():
    rng = np.random.default_rng(2)
    direction = unit_rows(rng.normal(size=(1, 16)))[0]
    positives = unit_rows(direction + 0.3 * rng.normal(size=(400, 16)))
    negatives = unit_rows(-0.5 * direction + rng.normal(size=(800, 16)))
    head = fit_cell_head(positives, negatives)
    assert head.probability(positives).mean() > 0.9 and head.probability(negatives).mean() < 0.1
    assert head.probability(positives.reshape(20, 20, 16)).shape == (20, 20)
    with pytest.raises(ValueError):
        fit_cell_head(positives, negatives[:0])


def test_sampled_rows_are_unit_deterministic_and_capped():
    codes = np.random.default_rng(3).integers(-127, 128, (500, 8)).astype(np.int8)
    a, b = sample_rows(codes, 100, seed=7), sample_rows(codes, 100, seed=7)
    assert a.shape == (100, 8) and np.array_equal(a, b) and np.allclose(np.linalg.norm(a, axis=1), 1.0, atol=1e-5)
    assert sample_rows(codes, 1000, seed=7).shape == (500, 8)


def test_procedural_backgrounds_are_deterministic_clutter():
    a, b = procedural_backgrounds(4, 32, seed=1), procedural_backgrounds(4, 32, seed=1)
    assert a.shape == (4, 32, 32, 3) and a.dtype == np.uint8 and np.array_equal(a, b)
    assert all(image.std() > 5 for image in a)


def test_the_detection_calibration_round_trips_through_the_manifest_and_refuses_bad_blocks():
    n = len(DETECTION_EVIDENCE)
    calibrator = DetectionCalibrator(np.zeros(n), np.ones(n), np.array([2.0, 1.0, 0.0, -1.0]), -0.5)
    again = DetectionCalibrator.from_manifest(calibrator.to_manifest())
    evidence = np.array([[0.9, 0.8, 0.3, 0], [0.1, 0.0, 0.1, 5]])
    assert np.allclose(again.probability(evidence), calibrator.probability(evidence))
    p = calibrator.probability(evidence)
    assert p[0] > 0.5 > p[1]
    assert DetectionCalibrator.from_manifest(None) is None
    with pytest.raises(ValueError):
        DetectionCalibrator.from_manifest({**calibrator.to_manifest(), "features": ["proposal"]})
    with pytest.raises(ValueError):
        DetectionCalibrator(np.zeros(n), np.zeros(n), np.zeros(n), 0.0)  # a scale must be positive


def test_stacked_heads_and_channel_means_equal_one_head_at_a_time():
    rng = np.random.default_rng(4)
    heads = [CellHead(rng.normal(size=8).astype(np.float32), float(rng.normal())) for _ in range(3)]
    cells = unit_rows(rng.normal(size=(7, 9, 8)))
    together = stack_heads(heads).probability(cells)
    assert together.shape == (7, 9, 3)
    for k, head in enumerate(heads):
        assert np.allclose(together[..., k], head.probability(cells), atol=1e-6)
        assert np.allclose(window_means(together, 3)[..., k], window_means(head.probability(cells), 3))
