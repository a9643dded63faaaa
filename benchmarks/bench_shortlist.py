"""How often the matching cascade picks the template that exhaustive exact scoring picks, on real crops.

For every GT instance of a BOP dataset (bbox protocol crops, the service's default template set) it
scores all templates exactly once, then for each (shortlist, exact_per_object, exact_objects) setting
reports how often the cascade's best template equals the exhaustive best, its class accuracy and its time
per query (``match`` alone, the features excluded). Accuracy in degrees is ``posebank eval``'s job; this isolates the
shortlist. Banks come from (and go to) ``posebank eval``'s cache. Usage:
    python benchmarks/bench_shortlist.py --dataset ../shared/data/lmo_bop --objects 1,5,6,8 \\
        --model models/default [--limit 300] [--settings 256:32 128:16 512:64]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from model_export import bop
from model_export import evaluate as ev
from service.engine.geometry.crop import square_crop
from service.engine.match import matching
from service.inference.onnx_model import FeatureModel
from service.pipeline import PoseEngine


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", type=Path, required=True)
    parser.add_argument("--objects", default="1,5,6,8")
    parser.add_argument("--model", type=Path, default=Path("models/default"))
    parser.add_argument("--min-visib", type=float, default=0.5)
    parser.add_argument("--limit", type=int, default=None)
    parser.add_argument("--coarse-rank", type=int, default=None, help="coarse stage directions (default: the engine's)")
    parser.add_argument("--fine", default=None, help="pooled vectors CELLSxDIM, e.g. 7x32 (default: the engine's)")
    parser.add_argument("--settings", nargs="+", default=["128:32:2", "128:24:2", "96:32:2", "256:32:2", "128:32:8"],
                        help="shortlist:exact_per_object[:exact_objects] (exact_objects default 8)")
    parser.add_argument("--float32-coarse", action="store_true", help="coarse stage in numpy float32, not 8-bit ORT")
    args = parser.parse_args()
    if args.fine:
        cells, dim = (int(v) for v in args.fine.lower().split("x"))
        matching.FINE_STAGE = matching.StageShape(cells, dim)
    if args.coarse_rank is not None:
        matching.COARSE_RANK = args.coarse_rank
    objects = ev.parse_objects(args.objects)
    settings = ev.engine_settings("bbox")
    if args.float32_coarse:
        settings.coarse_int8 = False
    model = FeatureModel.load(args.model, intra_threads=settings.ort_intra_threads)
    engine = PoseEngine(model, settings)
    spec = ev.template_spec("bbox", settings)
    workers = ev.LazyRenderWorker(settings.render_backend)
    try:
        for obj_id in objects:
            bank, _ = ev.load_or_build_bank(engine, args.dataset, obj_id, spec, ev.DEFAULT_CACHE_DIR, workers)
            engine.add_bank(str(obj_id), f"obj_{obj_id:06d}", bank)
    finally:
        workers.close()
    index = engine.index
    instances = ev.select_evenly(bop.load_instances(args.dataset, objects, args.min_visib), args.limit)
    crops = [square_crop(bop.read_rgb(i.rgb_path), i.bbox_obj, model.input_size, settings.crop_margin)[0]
             for i in instances]
    queries = model.embed(np.stack(crops))
    truth = np.array([str(i.obj_id) for i in instances])
    owner = np.array([index.objects[s].object_id for s in index.template_object])
    dim = queries.shape[-1]
    started = time.perf_counter()
    every_row = np.arange(len(index))
    exact = np.stack([index.exact_scores(q.reshape(-1, dim), every_row, settings.match_threshold)
                      for q in queries])
    exhaustive_ms = (time.perf_counter() - started) / len(queries) * 1e3
    best = exact.argmax(axis=1)
    print(f"pooled vectors {matching.FINE_STAGE}, coarse rank {matching.COARSE_RANK} "
          f"({'8-bit' if index.coarse_gemv is not None else 'float32'}), probe {matching.PROBE}")
    print(f"{model.name}: {len(queries)} queries, {len(index)} templates ({len(objects)} objects); "
          f"exhaustive class accuracy {np.mean(owner[best] == truth) * 100:.1f} %, {exhaustive_ms:.0f} ms/query")
    print(f"index arrays: {index.nbytes / 1e6:.0f} MB ({index.nbytes / len(index) / 1e3:.1f} kB per template)")
    print("| shortlist/object | exact/object | exact objects | same template as exhaustive | class accuracy | ms/query |")
    print("|---|---|---|---|---|---|")
    for setting in args.settings:
        shortlist, exact_per_object, exact_objects = (int(v) for v in (setting.split(":") + ["8"])[:3])
        picked = []
        started = time.perf_counter()
        for query in queries:
            picked.append(matching.match(query, index, 1, None, settings.match_threshold, shortlist,
                                         exact_per_object, exact_objects)[0].row)
        ms = (time.perf_counter() - started) / len(queries) * 1e3
        picked = np.array(picked)
        print(f"| {shortlist} | {exact_per_object} | {exact_objects} | {np.mean(picked == best) * 100:.1f} % | "
              f"{np.mean(owner[picked] == truth) * 100:.1f} % | {ms:.2f} |")

if __name__ == "__main__":
    main()
