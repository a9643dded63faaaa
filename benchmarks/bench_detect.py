"""/detect's time against the number of served objects: the four LM-O dev banks of the default set (from the eval
cache) plus synthetic copies of them (``bench_many_objects.synthetic_copy``: every descriptor moved by a signed
permutation of a share of the axes, so each copy scores like a similar but different object), and real LM-O
frames (640×480) searched for every served object, one thread.

Prints, per object count, ``PoseEngine.detect``'s p50 / p90 per frame and its stages (the cell heads are fitted
in a background thread when the objects change; here all of them are fitted first, and timed apart). With more
objects than ``detect_objects_verified`` only that many objects' proposals are verified. ``--absent NPZ ...`` serves
banks of objects that are not in LM-O's frames (e.g. ``cache/synthetic/bank-*.npz``, which
``model_export.synthetic_eval`` and the calibrations build) first, as the issue's "4 other meshes": their detections
are all false alarms, and the share of frames whose best one scores below 0.5 is printed. Usage::

    python benchmarks/bench_detect.py [--counts 8 10 50 100] [--frames 10] [--banks NPZ ...] [--absent NPZ ...]
        [--work-dir /tmp/posebank-many-objects]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from bench_many_objects import bank_paths  # this folder: on the path when run as a script

from model_export import bop
from service.config import Settings
from service.engine.match.bank import load_bank
from service.inference.onnx_model import FeatureModel
from service.pipeline import PoseEngine

REPO = Path(__file__).resolve().parents[1]
LMO = REPO.parent / "shared" / "data" / "lmo_bop"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--counts", type=int, nargs="+", default=[8, 10, 50, 100])
    parser.add_argument("--frames", type=int, default=10)
    parser.add_argument("--banks", type=Path, nargs="+", default=None,
                        help="real banks (default: the eval cache's default-set banks of the model)")
    parser.add_argument("--absent", type=Path, nargs="*", default=[],
                        help="banks of objects absent from LM-O, served with the real ones (their copies are not)")
    parser.add_argument("--work-dir", type=Path, default=Path("/tmp/posebank-many-objects"))
    parser.add_argument("--spread", type=float, nargs=2, default=(0.2, 0.6))
    args = parser.parse_args()
    settings = Settings()
    model = FeatureModel.load(settings.model, intra_threads=settings.ort_intra_threads)
    sources = args.banks or sorted((REPO / "cache" / "banks" / model.hash[:16]).glob("obj_*.npz"))
    sources = [p for p in sources if load_bank(p, model.hash).meta.get("spec", {}).get("views") == settings.views]
    if not sources:
        raise SystemExit("no real banks: run posebank eval --protocol bbox once, or pass --banks")
    args.work_dir.mkdir(parents=True, exist_ok=True)
    instances = bop.load_instances(LMO, None, 0.0)
    frames = sorted({(i.scene_id, i.frame_id): i for i in instances}.values(), key=lambda i: i.frame_id)
    frames = frames[::max(1, len(frames) // args.frames)][:args.frames]
    images = [(bop.read_rgb(i.rgb_path), i.K) for i in frames]
    print(f"model {model.name}; {len(sources)} real banks; {len(images)} LM-O frames {images[0][0].shape[1]}×"
          f"{images[0][0].shape[0]}; {settings.detect_proposals_per_object} proposals per object, object sides "
          f"{settings.detect_object_sides}")
    print("| objects | heads fitted s | p50 s | p90 s | proposals ms p50 | verify ms p50 | detections p50 "
          "| objects verified | absent objects' best false detection < 0.5 |")
    print("|---|---|---|---|---|---|---|---|---|")
    for count in args.counts:
        engine = PoseEngine(model, settings)
        paths = bank_paths(sources, count, args.work_dir, tuple(args.spread), model.hash)
        served = [(f"o{k:05d}", p.stem, load_bank(p, model.hash)) for k, p in enumerate(paths)]
        served += [(f"absent{k}", p.stem, load_bank(p, model.hash)) for k, p in enumerate(args.absent)]
        engine.add_banks(served)
        absent = {f"absent{k}" for k in range(len(args.absent))}
        below: list[bool] = []
        verified: list[int] = []
        started = time.perf_counter()
        engine.detector.heads(engine, engine.object_ids)  # every head, before the frames are timed
        first = time.perf_counter() - started
        seconds, proposals, verify, found = [], [], [], []
        for image, K in images:
            started = time.perf_counter()
            result = engine.detect(image, K=K, max_detections=100)
            seconds.append(time.perf_counter() - started)
            proposals.append(result.timing_ms["proposals"])
            verify.append(result.timing_ms["verify"])
            found.append(len(result.detections))
            verified.append(result.objects_verified)
            scores = [d.rank_key for d in result.detections if d.object_id in absent]
            if absent:
                below.append(max(scores, default=0.0) < 0.5)
        share = f"{np.mean(below):.2f} of {len(below)}" if below else "–"
        print(f"| {count + len(args.absent)} | {first:.2f} | {np.percentile(seconds, 50):.2f} | {np.percentile(seconds, 90):.2f} | "
              f"{np.percentile(proposals, 50):.0f} | {np.percentile(verify, 50):.0f} | {np.median(found):.0f} | "
              f"{np.median(verified):.0f} | {share} |",
              flush=True)


if __name__ == "__main__":
    main()
