"""2D detection metrics as BOP (from 2022) and COCO define them, for ``posebank eval --protocol bop19 --detect``
(pure numpy): per object, AP averaged over IoU 0.50:0.05:0.95 with COCO's 101-point interpolated precision, and
the recall at IoU 0.5; then their mean over objects. Ground-truth boxes surround the visible mask; instances
marked ``ignore`` (below a tenth visible) are neither hits nor misses: a detection matching one is dropped."""

from __future__ import annotations

from collections.abc import Hashable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from service.engine.detect.boxes import box_iou

IOU_THRESHOLDS = tuple(np.round(np.arange(0.50, 0.951, 0.05), 2))
RECALL_POINTS = np.linspace(0.0, 1.0, 101)


@dataclass(frozen=True)
class GroundTruthBox:
    box: np.ndarray  # [x, y, w, h]
    ignore: bool = False


@dataclass(frozen=True)
class ScoredBox:
    image: Hashable
    box: np.ndarray
    score: float


def match_detections(detections: Sequence[ScoredBox], truth: Mapping[Any, list[GroundTruthBox]],
                     threshold: float) -> tuple[np.ndarray, np.ndarray]:
    """COCO's greedy matching at one IoU ``threshold``: detections by descending score (ties in input order),
    each to the unmatched counted box of its image it overlaps most (at least ``threshold``), else to an ignored
    box it overlaps that much (then dropped). Returns (scores, hit) of the detections kept, in that order."""
    order = sorted(range(len(detections)), key=lambda i: -detections[i].score)
    used = {image: np.zeros(len(boxes), bool) for image, boxes in truth.items()}
    scores, hits = [], []
    for i in order:
        det = detections[i]
        boxes = truth.get(det.image, [])
        hit = False
        dropped = False
        if boxes:
            ious = box_iou(np.array([g.box for g in boxes]), det.box)
            ignore = np.array([g.ignore for g in boxes])
            free = (~ignore) & (~used[det.image]) & (ious >= threshold)
            if free.any():
                best = int(np.argmax(np.where(free, ious, -1.0)))
                used[det.image][best] = True
                hit = True
            elif (ignore & (ious >= threshold)).any():
                dropped = True
        if not dropped:
            scores.append(det.score)
            hits.append(hit)
    return np.array(scores, np.float64), np.array(hits, bool)


def average_precision(hits: np.ndarray, positives: int) -> float:
    """COCO's 101-point interpolated AP of detections already in score order (``hits``), out of ``positives``."""
    if positives == 0:
        return float("nan")
    if len(hits) == 0:
        return 0.0
    true_positives = np.cumsum(hits)
    recall = true_positives / positives
    precision = true_positives / np.arange(1, len(hits) + 1)
    envelope = np.maximum.accumulate(precision[::-1])[::-1]
    at = np.searchsorted(recall, RECALL_POINTS, side="left")
    return float(np.where(at < len(envelope), envelope[np.minimum(at, len(envelope) - 1)], 0.0).mean())


def detection_scores(detections: Sequence[ScoredBox], truth: Mapping[Any, list[GroundTruthBox]]) -> dict:
    """One object's ``ap`` (mean over ``IOU_THRESHOLDS``), ``ap50``, ``ap75``, ``recall50`` (share of the counted
    boxes some detection hits at IoU 0.5), and the counts."""
    positives = sum(1 for boxes in truth.values() for g in boxes if not g.ignore)
    per_threshold = {}
    recall50 = float("nan")
    for threshold in IOU_THRESHOLDS:
        _, hits = match_detections(detections, truth, threshold)
        per_threshold[float(threshold)] = average_precision(hits, positives)
        if threshold == 0.5 and positives:
            recall50 = float(hits.sum() / positives)
    return {"ap": float(np.mean(list(per_threshold.values()))), "ap50": per_threshold[0.5],
            "ap75": per_threshold[0.75], "recall50": recall50, "positives": positives,
            "detections": len(detections)}
