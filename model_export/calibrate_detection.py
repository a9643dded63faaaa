"""Fit the detection confidence (``service/engine/detect/confidence.py``): P(a detection's box holds its object at
IoU ≥ 0.5), from /detect's evidence on synthetic scenes, never LM-O.

The scenes are ``model_export.calibrate``'s: groups of objects (the validation split's, then training-split
groups), each group registered alone like one deployment, and full query images of each object rendered on a
random background with occluders (``synthetic_eval.prepare``). Every query image goes through
``PoseEngine.detect`` with K; a detection is right when it names the image's object and its box overlaps the
object's visible box at IoU ≥ 0.5. The other objects of the group are absent from the image, so their
detections are the false alarms a registered object that is not in view gives. Prints AUROC and ECE, in
sample and with each group held out (fitted on the others); ``--write`` stores the fit on every sample as the
manifest's ``detection_confidence`` block. Usage::

    python -m model_export.calibrate_detection --queries 40 [--training-groups 1] [--write]
        [--samples-out FILE | --samples-in FILE]
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

import numpy as np

from model_export.calibrate import default_model_and_spec, object_groups, write_manifest_block
from model_export.metrics import auroc, expected_calibration_error
from model_export.synthetic_eval import DEFAULT_CACHE, prepare
from service.config import Settings
from service.engine.detect.boxes import box_iou
from service.engine.detect.confidence import DETECTION_EVIDENCE, DetectionCalibrator
from service.engine.logistic import fit_standardised

logger = logging.getLogger(__name__)
RIGHT_IOU = 0.5
L2 = 1e-3


def collect(engine, queries: dict) -> tuple[np.ndarray, np.ndarray]:
    """(evidence (N, len(DETECTION_EVIDENCE)), right (N,)) of every detection in every query image."""
    evidence, right = [], []
    for object_id, q in queries.items():
        for image, box in zip(q.images, q.boxes_visib):
            for d in engine.detect(image, K=q.K, max_detections=100, min_confidence=0.0).detections:
                evidence.append(d.evidence)
                right.append(d.object_id == object_id and float(box_iou(d.bbox[None], box)[0]) >= RIGHT_IOU)
        logger.info("detection calibration: %s done, %d detections so far", object_id, len(right))
    return np.array(evidence, np.float64).reshape(-1, len(DETECTION_EVIDENCE)), np.array(right, bool)


def fit(evidence: np.ndarray, right: np.ndarray) -> DetectionCalibrator:
    return DetectionCalibrator(*fit_standardised(evidence, right.astype(np.float64), L2))


def summary(probabilities: np.ndarray, right: np.ndarray) -> dict:
    return {"n": int(len(right)), "right_share": float(right.mean()), "auroc": auroc(probabilities, right),
            "ece": expected_calibration_error(probabilities, right),
            "share_above_0_5": float((probabilities >= 0.5).mean()),
            "precision_above_0_5": float(right[probabilities >= 0.5].mean()) if (probabilities >= 0.5).any() else None}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, default=Settings().model)
    parser.add_argument("--queries", type=int, default=40, help="query images per object")
    parser.add_argument("--training-groups", type=int, default=1)
    parser.add_argument("--cache-dir", type=Path, default=DEFAULT_CACHE)
    parser.add_argument("--write", action="store_true", help="store the fit on every sample in the manifest")
    parser.add_argument("--samples-out", type=Path, default=None, help="save the collected evidence (.npz)")
    parser.add_argument("--samples-in", type=Path, default=None, help="fit on saved evidence instead of collecting")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    from service.pipeline import PoseEngine

    settings, model, spec = default_model_and_spec(args.model)
    groups = object_groups(args.training_groups)
    parts = []
    if args.samples_in:
        with np.load(args.samples_in) as saved:
            parts = [(saved[f"evidence_{i}"], saved[f"right_{i}"]) for i in range(int(saved["groups"]))]
    for group in groups if not parts else []:
        engine = PoseEngine(model, settings)
        queries = prepare(engine, args.queries, args.cache_dir, spec, backend=settings.render_backend, sources=group)
        parts.append(collect(engine, queries))
    if args.samples_out:
        np.savez(args.samples_out, groups=len(parts), **{f"evidence_{i}": e for i, (e, _) in enumerate(parts)},
                 **{f"right_{i}": r for i, (_, r) in enumerate(parts)})
    evidence = np.concatenate([e for e, _ in parts])
    right = np.concatenate([r for _, r in parts])
    calibrator = fit(evidence, right)
    report = {"in_sample": summary(calibrator.probability(evidence), right), "held_out_groups": []}
    if len(parts) > 1:
        held = []
        for i, (e, r) in enumerate(parts):
            rest = [p for j, p in enumerate(parts) if j != i]
            other = fit(np.concatenate([p[0] for p in rest]), np.concatenate([p[1] for p in rest]))
            held.append((other.probability(e), r))
        report["held_out_groups"] = summary(np.concatenate([p for p, _ in held]), np.concatenate([r for _, r in held]))
    print(json.dumps(report, indent=1))
    if args.write:
        provenance = {"queries_per_object": args.queries, "objects": [[s.name for s in g] for g in groups],
                      "detections": int(len(right)), "summary": report}
        write_manifest_block(args.model, calibrator, provenance, block="detection_confidence")
        print(f"wrote detection_confidence to {args.model / 'manifest.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
