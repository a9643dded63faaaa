"""Many objects on one box: memory, start-up, match time and recall against exhaustive scoring, at 10 / 100 /
1,000 objects of the default template set, with and without the cross-object first stage.

The objects are the real LM-O banks given (``--banks``: the four eval-cached ones of the default set) and
synthetic copies of them, written as format-2 bank files under ``--work-dir`` (reused across runs): copy k of
a bank has every descriptor moved by its own rotation of the descriptor space, a signed permutation of a
random share (``--spread``) of the axes (the basis moved with it), so it keeps the bank's structure, scores
like a similar but different object, and is a plausible distractor. The queries are real: crops of LM-O test
images of the real banks' objects (the ``posebank eval --protocol bbox`` crops), embedded by the model.

For each object count the process loads the banks as ``posebank serve`` does at start-up (memory-mapped,
``PoseEngine.add_banks`` in batches) and reports, per query on one thread: the cascade over every object
(the first stage off) and the cascade behind the first stage, each as p50 / p90 time, and the share of
queries whose answer is the exhaustive best template (every template scored exactly) and the share whose
object is. Memory is the process's resident set split in anonymous memory (what the engine holds) and
file-backed pages (the page cache of the mapped rows, which the kernel may drop), plus the first stage's index (vectors, keys, list centres).

With ``--variants``, each first-stage / probe setting (and, optionally, the objects the probe keeps, the read-ahead
advice, the probe's screen and the few objects' 8-bit coarse stage) is also timed behind the first stage, in two passes over the queries: the first reads from disk the rows that no earlier pass
read (the banks do not fit in RAM at 1,000 objects), the second finds them in the page cache.

Usage: python benchmarks/bench_many_objects.py [--counts 10 100 1000] [--queries 100] [--banks NPZ ...]
    [--work-dir /tmp/posebank-many-objects] [--exhaustive-queries N] [--variants 16:256:8 64:4096:8:3 ...]
"""

from __future__ import annotations

import argparse
import gc
import math
import time
from pathlib import Path

import numpy as np
from bench_cold_rows import drop_from_cache  # this folder: on the path when run as a script

import model_export.evaluate as ev
from model_export import bop
from service.config import Settings
from service.engine.geometry.crop import square_crop
from service.engine.match.bank import CompactBank, load_bank, save_bank
from service.engine.match.matching import MaskedDescriptors, PreparedBank, score_templates, top_matches
from service.inference.onnx_model import FeatureModel
from service.pipeline import PoseEngine
from service.runtime import PRELOAD_BATCH

DATASET = Path(__file__).resolve().parents[2] / "shared" / "data" / "lmo_bop"


def memory_mb() -> dict[str, float]:
    """The process's resident set: anonymous and file-backed, MB."""
    fields = {}
    for line in Path("/proc/self/status").read_text().splitlines():
        key, _, value = line.partition(":")
        if key in ("VmRSS", "RssAnon", "RssFile"):
            fields[key] = int(value.split()[0]) / 1024
    return fields


def signed_permutation(rng: np.random.Generator, dim: int, moved: float) -> tuple[np.ndarray, np.ndarray]:
    """A rotation of R^dim that is a signed permutation: ``round(moved · dim / 2)`` random pairs of axes
    swapped, one axis of each pair negated (so that a swap does not leave symmetric values alike).
    Returns (order, signs): x ↦ x[order] · signs."""
    order = np.arange(dim)
    signs = np.ones(dim, np.int8)
    axes = rng.permutation(dim)[:2 * max(1, round(moved * dim / 2))].reshape(-1, 2)
    order[axes[:, 0]], order[axes[:, 1]] = axes[:, 1], axes[:, 0]
    signs[axes[:, 0]] = -1
    return order, signs


def synthetic_copy(source: CompactBank, order: np.ndarray, signs: np.ndarray, copy: int) -> CompactBank:
    """``source`` with every masked row rotated by the signed permutation (``order``, ``signs``) and the
    basis with it, so its pre-stages project the same descriptors. A signed permutation keeps int8 codes
    exact, so a copy costs no re-quantisation (which is why it is one, not a general rotation)."""
    masked = source.prepared.masked
    moved = MaskedDescriptors(np.ascontiguousarray(masked.codes[:, order] * signs), masked.scales, masked.locations,
                              masked.offsets, masked.dense_shape)
    basis = source.prepared.basis[order] * signs[:, None]  # (x[order]·signs) @ basis' = x @ basis
    prepared = PreparedBank(moved, basis, source.prepared.fine_codes, source.prepared.fine_scales,
                            source.prepared.coarse_basis, source.prepared.coarse, source.prepared.coarse_chain)
    meta = dict(source.meta, name=f"{source.meta.get('name', 'copy')} copy {copy}")
    return CompactBank(prepared, source.grid, source.R_m2c, source.view_index, source.inplane_deg, source.boxes,
                       meta)


def bank_paths(sources: list[Path], count: int, work_dir: Path, spread: tuple[float, float], model_hash: str,
               ) -> list[Path]:
    """The real banks and synthetic copies of them, ``count`` in all (copies written once, reused)."""
    paths = list(sources[:count])
    missing = [k for k in range(len(paths), count) if not (work_dir / f"copy-{k:05d}.npz").is_file()]
    cosines = []
    loaded: dict[int, CompactBank] = {}
    started = time.perf_counter()
    for k in missing:
        source = k % len(sources)
        if source not in loaded:
            loaded[source] = load_bank(sources[source], model_hash)
        rng = np.random.default_rng(k)
        order, signs = signed_permutation(rng, loaded[source].prepared.masked.dense_shape[1], rng.uniform(*spread))
        copy = synthetic_copy(loaded[source], order, signs, k)
        save_bank(work_dir / f"copy-{k:05d}.npz", copy)
        sample = slice(0, 2_000)  # how far a copy's descriptors moved: cosine to the source's, per row
        a, b = (m.codes[sample].astype(np.float32) * m.scales[sample, None]
                for m in (loaded[source].prepared.masked, copy.prepared.masked))
        cosines.append(float(np.mean(np.sum(a * b, axis=1))))
    if missing:
        print(f"wrote {len(missing)} synthetic banks to {work_dir} in {time.perf_counter() - started:.0f} s; "
              f"cosine of a copy's descriptor to its source's: mean {np.mean(cosines):.2f} "
              f"(copies {np.min(cosines):.2f}-{np.max(cosines):.2f})")
    return paths + [work_dir / f"copy-{k:05d}.npz" for k in range(len(paths), count)]


def real_queries(model: FeatureModel, settings: Settings, obj_ids: list[int], limit: int):
    """LM-O test crops of these objects (the bbox protocol's), embedded: (Q, H, W, D), and their object ids."""
    instances = ev.select_evenly(bop.load_instances(DATASET, obj_ids, 0.5), limit)
    crops = [square_crop(bop.read_rgb(i.rgb_path), i.bbox_obj, model.input_size, settings.crop_margin)[0]
             for i in instances]
    return model.embed(np.stack(crops)), [str(i.obj_id) for i in instances]


def exhaustive_best_rows(index, queries: np.ndarray, threshold: float) -> np.ndarray:
    """Each query's exhaustive best index row: every template of every object scored exactly (the paper's
    score), one object at a time with its masked rows read once for all queries (grouped by grid location,
    so each group is one matrix product)."""
    count, height, width, dim = queries.shape
    flat = queries.reshape(count, height * width, dim).astype(np.float32)
    best_score = np.full(count, -np.inf, np.float32)
    best_row = np.zeros(count, np.int64)
    for slot, entry in enumerate(index.objects):
        masked = index.masked[slot]
        rows = np.asarray(masked.codes).astype(np.float32) * masked.scales[:, None]
        locations = np.asarray(masked.locations).astype(np.int64)
        order = np.argsort(locations, kind="stable")
        edges = np.searchsorted(locations[order], np.arange(height * width + 1))
        cosines = np.empty((len(locations), count), np.float32)
        for location in range(height * width):
            group = order[edges[location]:edges[location + 1]]
            cosines[group] = rows[group] @ flat[:, location, :].T
        kept = np.where(cosines > threshold, cosines, 0.0)
        offsets = np.asarray(masked.offsets)
        scores = np.add.reduceat(kept, offsets[:-1], axis=0) / np.maximum(np.diff(offsets), 1)[:, None]
        scores[np.diff(offsets) == 0] = 0.0  # reduceat gives an empty template the next row's value
        top = scores.argmax(axis=0)
        better = scores[top, np.arange(count)] > best_score
        best_score[better] = scores[top, np.arange(count)][better]
        best_row[better] = entry.start + top[better]
    return best_row


def timed_matches(engine: PoseEngine, queries: np.ndarray, routed: bool, probe: int | None = None,
                  keep: int | None = None, screen: tuple[int, int] | None | str = "settings",
                  ) -> tuple[list[int], np.ndarray, list[list[str] | None]]:
    """Best index row per query, the seconds each took (route + cascade, as ``PoseEngine`` does), and the
    objects each was routed to (None: every object); ``probe`` / ``keep`` / ``screen``: the cascade's probe depth,
    the objects it keeps and its screen (default: the settings' ``exact_probe``, ``routed_exact_probe`` and the
    ``routed_screen_*`` screen for a routed query, and ``exact_objects``)."""
    s, index = engine.config, engine.index
    rows, seconds, routes = [], [], []
    for query in queries:
        started = time.perf_counter()
        object_ids, default_probe, default_screen = engine.route(query, index) if routed else (
            None, s.exact_probe, None)
        scored = score_templates(query, index, object_ids, s.match_threshold, s.shortlist, s.exact_per_object,
                                 keep or s.exact_objects, probe or default_probe,
                                 default_screen if isinstance(screen, str) else screen)
        best = top_matches(index, scored, 1)[0]
        seconds.append(time.perf_counter() - started)
        rows.append(best.row)
        routes.append(object_ids)
    return rows, np.asarray(seconds), routes


def routed_share(index, routes: list[list[str] | None], best: np.ndarray) -> float:
    """Percent of the queries whose exhaustive best row's object was among those routed (None: every object)."""
    owner = index.template_object
    return float(np.mean([route is None or index.objects[owner[b]].object_id in route
                          for route, b in zip(routes, best)]) * 100)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--counts", type=int, nargs="+", default=[10, 100, 1000])
    parser.add_argument("--queries", type=int, default=100)
    parser.add_argument("--exhaustive-queries", type=int, default=None,
                        help="queries scored exhaustively for recall (default all; fewer at 1,000 objects)")
    parser.add_argument("--cascade-queries", type=int, default=None,
                        help="queries the cascade over every object answers (default all; it reads every object's "
                             "exact rows at 1,000 objects, seconds per query)")
    parser.add_argument("--banks", type=Path, nargs="+", help="real default-set banks (format 1 or 2)")
    parser.add_argument("--obj-ids", type=int, nargs="+", default=[1, 5, 6, 8], help="the real banks' LM-O ids")
    parser.add_argument("--work-dir", type=Path, default=Path("/tmp/posebank-many-objects"))
    parser.add_argument("--spread", type=float, nargs=2, default=(0.1, 0.5),
                        help="range of the share of descriptor axes a copy moves (drawn per copy)")
    parser.add_argument("--variants", nargs="+", default=[], metavar="OBJECTS:CANDIDATES:PROBE[:KEEP[:READ_AHEAD[:SCREEN:SCREEN_KEEP[:COARSE_8BIT]]]]",
                        help="first-stage and probe settings (objects passed on : nearest templates searched : "
                             "exact_probe [: exact_objects [: read-ahead advice 0 or 1 [: the screen's depth (0: no "
                             "screen) : objects it keeps [: the few objects' coarse stage on 8-bit chains, 0 or 1]]]], "
                             "fixed whatever the number served; absent: the settings') also timed behind the first stage, twice each (the first pass reads the rows "
                             "the variant adds from disk, the second finds them cached)")
    parser.add_argument("--evict", action="store_true",
                        help="drop the bank files from the page cache before the routed pass and each variant's first "
                             "pass, so that every one starts with its rows on disk")
    args = parser.parse_args()
    settings = Settings()
    model = FeatureModel.load(settings.model)
    sources = args.banks or sorted(Path("cache/banks").glob(f"{model.hash[:16]}/obj_*.npz"))
    args.work_dir.mkdir(parents=True, exist_ok=True)
    queries, truth = real_queries(model, settings, args.obj_ids, args.queries)
    print(f"model {model.name}; {len(queries)} LM-O queries of objects {args.obj_ids}; real banks: "
          + ", ".join(p.name for p in sources))
    print(f"settings: route_objects {settings.route_objects} (up to {settings.route_objects_max}, "
          f"{settings.route_share:g} of those served), route_candidates_per_object "
          f"{settings.route_candidates_per_object}, "
          f"shortlist {settings.shortlist}, exact_per_object {settings.exact_per_object}, exact_objects "
          f"{settings.exact_objects}, exact_probe {settings.exact_probe} (routed {settings.routed_exact_probe}, screen "
          f"{settings.routed_screen_probe} of each, {settings.routed_screen_objects} kept), coarse_int8 "
          f"{settings.coarse_int8}, "
          f"bank_mmap {settings.bank_mmap}, bank_read_ahead {settings.bank_read_ahead}; one thread per query")
    print("| objects | templates | start-up s | RSS anon MB | RSS file MB | anon per object MB | bank file MB "
          "(mean) | first stage MB | cascade p50 / p90 ms | best found | routed p50 / p90 ms | best found | "
          "object found |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for count in args.counts:
        paths = bank_paths(sources, count, args.work_dir, tuple(args.spread), model.hash)
        gc.collect()
        engine = PoseEngine(model, settings)
        before = memory_mb()
        started = time.perf_counter()
        pending = []
        for k, path in enumerate(paths):
            pending.append((f"{k:05d}", path.stem, load_bank(path, model.hash, mmap=settings.bank_mmap)))
            if len(pending) == PRELOAD_BATCH:
                engine.add_banks(pending)
                pending = []
        if pending:
            engine.add_banks(pending)
        del pending
        gc.collect()
        startup_s = time.perf_counter() - started
        loaded = memory_mb()
        index = engine.index
        graph_mb = engine.router.nbytes / 1e6
        exhaustive_n = min(args.exhaustive_queries or len(queries), len(queries))
        best = exhaustive_best_rows(index, queries[:exhaustive_n], settings.match_threshold)
        cascade_n = min(args.cascade_queries or len(queries), len(queries))
        cascade_rows, cascade_s, _ = timed_matches(engine, queries[:cascade_n], routed=False)
        if args.evict:
            drop_from_cache(paths, index.masked)
        routed_rows, routed_s, routes = timed_matches(engine, queries, routed=True)
        after = memory_mb()
        owner = index.template_object

        def found(rows: list[int]) -> str:
            n = min(len(rows), exhaustive_n)
            return f"{np.mean(np.asarray(rows[:n]) == best[:n]) * 100:.1f} % ({n})"

        object_found = np.mean([owner[r] == owner[b] for r, b in zip(routed_rows, best)]) * 100
        file_mb = np.mean([p.stat().st_size for p in paths]) / 1e6
        print(f"| {count} | {len(index)} | {startup_s:.1f} | {after['RssAnon']:.0f} | {after['RssFile']:.0f} | "
              f"{(loaded['RssAnon'] - before['RssAnon']) / count:.2f} | {file_mb:.1f} | {graph_mb:.0f} | "
              f"{np.percentile(cascade_s, 50) * 1e3:.1f} / {np.percentile(cascade_s, 90) * 1e3:.1f} | "
              f"{found(cascade_rows)} | {np.percentile(routed_s, 50) * 1e3:.1f} / "
              f"{np.percentile(routed_s, 90) * 1e3:.1f} | {found(routed_rows)} | {object_found:.1f} % |", flush=True)
        print(f"  exhaustive scoring of {len(index)} templates for {exhaustive_n} queries; the cascade over every "
              f"object answered {cascade_n} (counts in brackets); read-ahead {'on' if index.read_ahead else 'off'}"
              f"{', the bank files dropped from the page cache first' if args.evict else ''}")
        # the first stage's own loss, apart from the cascade's choice among the objects it was handed
        print(f"  the exhaustive best's object among the routed objects: {routed_share(index, routes, best):.1f} % "
              f"({len(routes)})", flush=True)
        real_id = {str(obj_id): f"{k:05d}" for k, obj_id in enumerate(args.obj_ids)}
        right = [index.objects[owner[r]].object_id == real_id[t] for r, t in zip(routed_rows, truth)]
        print(f"  class accuracy of the routed answers: {np.mean(right) * 100:.1f} % (a synthetic copy of the right "
              f"object counts as wrong)", flush=True)
        if args.variants and engine.router.fitted:
            print("  | route objects of candidates | probe | objects kept | read-ahead | screen | coarse | best's object "
                  "routed | best found | first pass p50 / p90 ms | second pass p50 / p90 ms |")
            print("  |---|---|---|---|---|---|---|---|---|---|")
        for variant in args.variants if engine.router.fitted else []:
            objects, candidates, probe, *rest = (int(v) for v in variant.split(":"))
            keep = rest[0] if rest else settings.exact_objects
            index.read_ahead = bool(rest[1]) if len(rest) > 1 else index.read_ahead
            screen: tuple[int, int] | None | str = "settings"
            if len(rest) > 3:
                screen = (rest[2], rest[3]) if rest[2] else None
            index.few_coarse_8bit = bool(rest[4]) if len(rest) > 4 else settings.coarse_int8
            shown_screen = (f"{settings.routed_screen_probe} of each, {settings.routed_screen_objects} kept"
                            if settings.routed_screen_probe else "none") if screen == "settings" else (
                "none" if screen is None else f"{screen[0]} of each, {screen[1]} kept")
            # a fixed number of objects, whatever the number served
            router = engine.router
            router.objects = router.objects_max = objects
            router.candidates_per_object = math.ceil(max(candidates, objects) / objects)
            if args.evict:
                drop_from_cache(paths, index.masked)
            rows, first_s, routes = timed_matches(engine, queries, routed=True, probe=probe, keep=keep, screen=screen)
            _, second_s, _ = timed_matches(engine, queries, routed=True, probe=probe, keep=keep, screen=screen)
            print(f"  | {objects} of {candidates} | {probe} | {keep} | {'on' if index.read_ahead else 'off'} | "
                  f"{shown_screen} | {'8-bit' if index.few_coarse_8bit else 'float32'} | "
                  f"{routed_share(index, routes, best):.1f} % | {found(rows)} | "
                  f"{np.percentile(first_s, 50) * 1e3:.1f} / {np.percentile(first_s, 90) * 1e3:.1f} | "
                  f"{np.percentile(second_s, 50) * 1e3:.1f} / {np.percentile(second_s, 90) * 1e3:.1f} |", flush=True)
        del engine, index
        gc.collect()


if __name__ == "__main__":
    main()
