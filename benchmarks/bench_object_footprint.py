"""What one object costs a replica: its bank's size on disk (what the shared bank store holds) and the memory
the engine keeps to serve it (resident-set growth when it is added, the bank itself dropped).

Builds one mesh's bank with the service's default template set (or --views / --inplane-step-deg), saves it
as the service does, then adds it to one engine ``--copies`` times under different ids and reports the RSS
growth per copy. ``--banks`` skips the build and adds saved banks instead (each ``--copies`` times), e.g. the
ones ``posebank eval`` caches under cache/banks.

Usage: python benchmarks/bench_object_footprint.py [--mesh PATH | --banks NPZ ...] [--copies 3]
"""

from __future__ import annotations

import argparse
import gc
import tempfile
import time
from pathlib import Path

from service.config import Settings
from service.engine.match.bank import load_bank, save_bank
from service.engine.render.mesh import load_mesh
from service.engine.render.renderer import RenderWorker
from service.engine.render.templates import TemplateSpec
from service.inference.onnx_model import FeatureModel
from service.pipeline import PoseEngine
from service.store import previews
from service.store.files import DataLayout

LMO_APE = Path(__file__).resolve().parents[2] / "shared" / "data" / "lmo_bop" / "models" / "obj_000001.ply"


def rss_mb(field: str = "VmRSS") -> float:
    """The process's resident set (``VmRSS``), or its anonymous (``RssAnon``) or file-backed (``RssFile``) part, MB."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(f"{field}:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError(f"no {field} in /proc/self/status")


def folder_bytes(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--mesh", type=Path, default=LMO_APE)
    parser.add_argument("--banks", type=Path, nargs="+", help="saved banks to add instead of building one")
    parser.add_argument("--copies", type=int, default=3)
    parser.add_argument("--views")
    parser.add_argument("--inplane-step-deg", type=float)
    args = parser.parse_args()
    settings = Settings()
    spec = TemplateSpec(views=args.views or settings.views,
                        inplane_step_deg=args.inplane_step_deg or settings.inplane_step_deg,
                        render_size=settings.render_size, crop_margin=settings.crop_margin)
    engine = PoseEngine(FeatureModel.load(settings.model), settings)
    if args.banks:
        print(f"model {engine.model.name}; saved banks: "
              + ", ".join(f"{p.name} {p.stat().st_size / 1e6:.1f} MB" for p in args.banks))
        add_banks(engine, [path for _ in range(args.copies) for path in args.banks])
        return
    worker = RenderWorker(backend=settings.render_backend)
    start = time.perf_counter()
    bank, view_previews = engine.build_bank(load_mesh(args.mesh), spec, worker, keep_previews=True)
    build_s = time.perf_counter() - start
    worker.close()
    with tempfile.TemporaryDirectory() as tmp:
        layout = DataLayout(Path(tmp))
        object_id = "0" * 32
        previews.write_view_previews(layout, object_id, view_previews)
        save_bank(layout.bank_path(object_id), bank)
        bank_bytes = layout.bank_path(object_id).stat().st_size
        preview_bytes = folder_bytes(layout.templates_dir(object_id))
        del bank, view_previews
        gc.collect()
        print(f"model {engine.model.name}, {spec.views} x {spec.inplane_step_deg:g} deg, mesh {args.mesh.name}: "
              f"built in {build_s:.1f} s")
        print(f"disk per object: bank.npz {bank_bytes / 1e6:.1f} MB, view previews {preview_bytes / 1e6:.2f} MB")
        add_banks(engine, [layout.bank_path(object_id)] * args.copies)


def add_banks(engine: PoseEngine, paths: list[Path]) -> None:
    """Load and serve each bank under its own id (memory-mapped where ``POSEBANK_BANK_MMAP``, as the service
    does); a table row per bank: RSS (and its anonymous part: what the engine holds, not the page cache of
    the mapped rows) and load + prepare time."""
    mmap = Settings().bank_mmap
    print(f"bank_mmap {mmap}")
    print("| objects served | templates served | RSS MB | RSS growth MB | anon RSS MB | anon growth MB | "
          "load + prepare s |")
    print("|---|---|---|---|---|---|---|")
    first = before = rss_mb()
    first_anon = before_anon = rss_mb("RssAnon")
    print(f"| 0 | 0 | {before:.1f} | – | {before_anon:.1f} | – | – |")
    for count, path in enumerate(paths, start=1):
        start = time.perf_counter()
        loaded = load_bank(path, engine.model_info["hash"], mmap=mmap)
        engine.add_bank(f"{count:032x}", path.stem, loaded)
        del loaded
        gc.collect()
        seconds = time.perf_counter() - start
        now, anon = rss_mb(), rss_mb("RssAnon")
        print(f"| {count} | {engine.template_count} | {now:.1f} | {now - before:+.1f} | {anon:.1f} | "
              f"{anon - before_anon:+.1f} | {seconds:.2f} |")
        before, before_anon = now, anon
    print(f"mean growth per object: {(before - first) / len(paths):.1f} MB RSS, "
          f"{(before_anon - first_anon) / len(paths):.1f} MB anonymous")


if __name__ == "__main__":
    main()
