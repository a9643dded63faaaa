"""``posebank eval --protocol bop19 --detect``: run the engine's own detector (``PoseEngine.detect``) on every
target image, score its boxes as BOP scores 2D detection (``detection_metrics``), and hand them on as a BOP
default-detections list, so that the 6D targets are answered from them as from any detector's file.

Also measured: false alarms, i.e. on each (image, object) where the object is absent (no instance at least
``MIN_VISIB`` visible), the best confidence of that object's detections (none counts as 0)."""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence

import numpy as np

from model_export import bop
from model_export.bop_files import ImageKey
from model_export.detection_metrics import GroundTruthBox, ScoredBox, detection_scores

logger = logging.getLogger(__name__)

MAX_DETECTIONS = 100  # per image, as BOP's 2D detection task allows
MIN_VISIB = 0.1  # ground truth below this is ignored
FALSE_ALARM_CONFIDENCE = 0.5


def run_detector(engine, ground_truth: dict[ImageKey, list[bop.BopInstance]], objects: Sequence[int],
                 ) -> tuple[list[dict], dict[ImageKey, float]]:
    """The detections of ``objects`` in every image of ``ground_truth``, in the BOP default-detections format
    (``score`` = the calibrated confidence, else the proposal score; ``time`` = the image's seconds), and the
    seconds per image."""
    detections: list[dict] = []
    seconds: dict[ImageKey, float] = {}
    object_ids = [str(o) for o in objects]
    for number, (key, instances) in enumerate(sorted(ground_truth.items())):
        image = bop.read_rgb(instances[0].rgb_path)
        started = time.perf_counter()
        result = engine.detect(image, K=instances[0].K, object_ids=object_ids, max_detections=MAX_DETECTIONS,
                               min_confidence=0.0)
        seconds[key] = time.perf_counter() - started
        for d in result.detections:
            detections.append({"scene_id": key[0], "image_id": key[1], "category_id": int(d.object_id),
                               "bbox": [round(float(v), 2) for v in d.bbox], "score": round(float(d.rank_key), 6),
                               "time": round(seconds[key], 4)})
        if (number + 1) % 50 == 0:
            logger.info("detect: %d/%d images", number + 1, len(ground_truth))
    return detections, seconds


def score_detections(detections: Sequence[dict], ground_truth: dict[ImageKey, list[bop.BopInstance]],
                     objects: Sequence[int]) -> dict:
    """AP (IoU 0.50:0.95), AP50, AP75 and recall at IoU 0.5 per object against the visible boxes, their mean over
    objects, and the false alarms (the module docstring)."""
    per_object = {}
    false_alarms: list[float] = []
    for obj_id in objects:
        truth = {key: [GroundTruthBox(np.asarray(i.bbox_visib, np.float64), i.visib_fract < MIN_VISIB)
                       for i in insts if i.obj_id == obj_id] for key, insts in ground_truth.items()}
        found = [ScoredBox((d["scene_id"], d["image_id"]), np.asarray(d["bbox"], np.float64), d["score"])
                 for d in detections if d["category_id"] == obj_id]
        per_object[str(obj_id)] = detection_scores(found, truth)
        for key, boxes in truth.items():
            if not any(not g.ignore for g in boxes):
                scores = [d.score for d in found if d.image == key]
                false_alarms.append(max(scores, default=0.0))
    def mean(name: str) -> float:
        values = [s[name] for s in per_object.values() if np.isfinite(s[name])]
        return float(np.mean(values)) if values else float("nan")
    alarms = np.array(false_alarms)
    return {
        "ap": mean("ap"), "ap50": mean("ap50"), "ap75": mean("ap75"), "recall50": mean("recall50"),
        "per_object": per_object,
        "absent_frames": int(len(alarms)),
        "absent_frames_below_0_5": float((alarms < FALSE_ALARM_CONFIDENCE).mean()) if len(alarms) else None,
        "note": "COCO AP over IoU 0.50:0.95 (101-point), per object then averaged; GT = bbox_visib, instances "
                "below a tenth visible ignored; absent_frames: (image, object) pairs without a counted instance, "
                "absent_frames_below_0_5 the share whose best detection of that object scores below 0.5",
    }
