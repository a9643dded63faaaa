"""Matching time per query vs number of templates (synthetic unit descriptors, 14x14xD grid, LM-O-like masks).

Prints ms/query for 1, 10 and 100 objects with 301 templates, the default template set (views x in-plane
copies) and 301 views x the default in-plane copies: the per-object cascade (service settings) and
exhaustive exact scoring. Usage:
    python benchmarks/bench_matching.py [--objects 1 10 100] [--repeats 30] [--masks blob|random]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from service.config import Settings
from service.engine.geometry.viewpoints import count_templates
from service.engine.match import matching
from service.engine.match.matching import BankIndex, l2_normalise, match, prepare_bank


def synthetic_masks(rng, templates: int, kind: str = "blob") -> np.ndarray:
    """(templates, 14, 14) template masks. ``blob``: an ellipse near the centre, 42 % of the grid on average
    like the LM-O banks' masks (the exact stage reads only masked locations, so coverage sets its cost);
    ``random``: each location on with probability 0.6."""
    if kind == "random":
        return rng.random((templates, 14, 14)) > 0.4
    rows, cols = np.mgrid[0:14, 0:14]
    half_h, half_w = (rng.uniform(3.4, 6.9, templates)[:, None, None] for _ in range(2))
    centre_y, centre_x = (6.5 + rng.uniform(-1, 1, templates)[:, None, None] for _ in range(2))
    return ((rows - centre_y) / half_h) ** 2 + ((cols - centre_x) / half_w) ** 2 <= 1


def synthetic_index(objects: int, templates: int, dim: int, rng, int8_coarse: bool = True,
                    threads: int = 2, mask_kind: str = "blob") -> BankIndex:
    entries = []
    for o in range(objects):
        desc = l2_normalise(rng.standard_normal((templates, 14, 14, dim)).astype(np.float32))
        masks = synthetic_masks(rng, templates, mask_kind)
        entries.append((f"obj{o}", f"obj{o}", prepare_bank(desc, masks)))
    return BankIndex.build(entries, int8_coarse=int8_coarse, threads=threads)


def time_match(index: BankIndex, settings: Settings, repeats: int, rng, exhaustive: bool = False) -> float:
    dim = index.dense_shape[1]
    queries = [l2_normalise(rng.standard_normal((14, 14, dim)).astype(np.float32)) for _ in range(repeats)]
    stages = dict(shortlist=0 if exhaustive else settings.shortlist, exact_per_object=settings.exact_per_object,
                  exact_objects=settings.exact_objects, probe=settings.exact_probe)
    match(queries[0], index, 5, **stages)
    times = []
    for q in queries:
        start = time.perf_counter()
        match(q, index, 5, **stages)
        times.append(time.perf_counter() - start)
    # The median: this shared machine has stalls of several ms that a mean over 60 queries picks up.
    return float(np.median(times)) * 1e3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--objects", type=int, nargs="+", default=[1, 10, 100])
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--max-templates", type=int, default=120_000, help="skip configs above this (RAM)")
    parser.add_argument("--dim", type=int, default=None, help="descriptor dim (default: the default model's)")
    parser.add_argument("--float32-coarse", action="store_true", help="coarse stage in numpy float32, not 8-bit ORT")
    parser.add_argument("--shortlist", type=int, default=None, help="templates per object kept by the coarse stage")
    parser.add_argument("--masks", choices=["blob", "random"], default="blob",
                        help="synthetic template masks: LM-O-like ellipses (42 %% of the grid) or random 60 %%")
    parser.add_argument("--coarse-rank", type=int, default=None, help="coarse stage directions (default: the engine's)")
    parser.add_argument("--sets", nargs="+", default=["301", "default", "301xcopies"],
                        help="templates per object: 301, default (the default set), 301xcopies, or a number")
    args = parser.parse_args()
    settings = Settings()
    if args.float32_coarse:
        settings.coarse_int8 = False
    if args.shortlist is not None:
        settings.shortlist = args.shortlist
    if args.coarse_rank is not None:
        matching.COARSE_RANK = args.coarse_rank
    dim = args.dim or json.loads((settings.model / "manifest.json").read_text())["descriptor_dim"]
    rng = np.random.default_rng(0)
    copies = int(round(360 / settings.inplane_step_deg))
    default_set = count_templates(settings.views, settings.inplane_step_deg)
    print(f"14x14x{dim} descriptors, shortlist={settings.shortlist}/object, "
          f"exact={settings.exact_per_object}/object on {settings.exact_objects} objects, "
          f"in-plane copies={copies}, default set {settings.views} = {default_set}, "
          f"pooled vectors {matching.FINE_STAGE}, coarse rank {matching.COARSE_RANK} in "
          f"{'8-bit ORT' if settings.coarse_int8 else 'float32 numpy'}, {args.masks} masks")
    print("| objects | templates/object | total templates | cascade ms/query (median) | exhaustive ms/query (median) |")
    print("|---|---|---|---|---|")
    named = {"301": 301, "default": default_set, "301xcopies": 301 * copies}
    for per_object in [named.get(s) or int(s) for s in args.sets]:
        for objects in args.objects:
            total = objects * per_object
            if total > args.max_templates:
                print(f"| {objects} | {per_object} | {total} | skipped (RAM) | |")
                continue
            index = synthetic_index(objects, per_object, dim, rng, settings.coarse_int8, settings.ort_intra_threads,
                                    args.masks)
            cascade = time_match(index, settings, args.repeats, rng)
            exhaustive = (time_match(index, settings, max(3, args.repeats // 10), rng, exhaustive=True)
                          if total <= 60_000 else float("nan"))
            print(f"| {objects} | {per_object} | {total} | {cascade:.2f} | {exhaustive:.1f} |")
            del index


if __name__ == "__main__":
    main()
