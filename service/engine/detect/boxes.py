"""Box arithmetic of the detector: IoU and non-maximum suppression on [x, y, w, h] boxes (pure numpy)."""

from __future__ import annotations

import numpy as np


def box_iou(boxes: np.ndarray, box: np.ndarray) -> np.ndarray:
    """IoU of each of (N, 4) ``boxes`` with one (4,) ``box``, all [x, y, w, h]; 0 where a union is empty."""
    boxes = np.asarray(boxes, np.float64).reshape(-1, 4)
    box = np.asarray(box, np.float64)
    x0 = np.maximum(boxes[:, 0], box[0])
    y0 = np.maximum(boxes[:, 1], box[1])
    x1 = np.minimum(boxes[:, 0] + boxes[:, 2], box[0] + box[2])
    y1 = np.minimum(boxes[:, 1] + boxes[:, 3], box[1] + box[3])
    inter = np.clip(x1 - x0, 0, None) * np.clip(y1 - y0, 0, None)
    union = boxes[:, 2] * boxes[:, 3] + box[2] * box[3] - inter
    return np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0)


def nms(boxes: np.ndarray, scores: np.ndarray, iou_threshold: float, limit: int | None = None) -> np.ndarray:
    """Indices of the boxes greedy non-maximum suppression keeps, best score first: each kept box removes
    the lower-scored ones overlapping it by more than ``iou_threshold``; at most ``limit`` (None: all)."""
    boxes = np.asarray(boxes, np.float64).reshape(-1, 4)
    order = np.argsort(-np.asarray(scores, np.float64), kind="stable")
    keep: list[int] = []
    while order.size and (limit is None or len(keep) < limit):
        best = int(order[0])
        keep.append(best)
        rest = order[1:]
        order = rest[box_iou(boxes[rest], boxes[best]) <= iou_threshold]
    return np.array(keep, np.int64)


def clip_box(box: np.ndarray, width: int, height: int) -> np.ndarray:
    """``box`` cut to the image (at least one pixel a side, inside it)."""
    x0 = float(np.clip(box[0], 0, width - 1))
    y0 = float(np.clip(box[1], 0, height - 1))
    x1 = float(np.clip(box[0] + box[2], x0 + 1, width))
    y1 = float(np.clip(box[1] + box[3], y0 + 1, height))
    return np.array([x0, y0, x1 - x0, y1 - y0])
