"""Compare feature models on LM-O with both evaluation protocols in one run; prints and writes a markdown table.

    .venv/bin/python -m model_export.compare_models                       # every known model folder that exists
    .venv/bin/python -m model_export.compare_models models/default models/effnet-lite2-va --limit 100

Rows = model × protocol (``bbox``: our realistic protocol, 3-DoF error; ``paper``: the paper's GT-pose crop,
viewpoint error). Each evaluation goes through ``model_export.evaluate.evaluate`` (the service engine, banks
cached under ``cache/banks``), and its full report is written next to the table as JSON + PNG.
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path
from typing import Any

from model_export.data import SHARED_ROOT
from model_export.evaluate import (
    DEFAULT_CACHE_DIR,
    PROTOCOLS,
    PUBLISHED_OLM_UNSEEN,
    EvalConfig,
    evaluate,
    expected_identity,
    parse_objects,
    report_identity,
    write_outputs,
)

REPO_ROOT = Path(__file__).resolve().parent.parent

# (folder, label) in table order; the first is the baseline every other row is read against.
KNOWN_MODELS = (
    ("models/effnet-lite0-none", "untrained single-layer baseline"),
    ("models/effnet-lite0-va", "VA (trained)"),
    ("models/effnet-lite2-va", "effnet-lite2 VA, float32"),
    ("models/default", "default"),
)


def _fmt(value, digits: int = 1) -> str:
    return "–" if value is None else f"{value:.{digits}f}"


def comparison_table(rows: list[tuple[str, dict]], objects: list[int]) -> str:
    """Markdown table: one row per (label, report)."""
    header = ["model", "protocol", "n", "Acc15", "class acc", "pose Acc15 given class", "median err given class",
              *[f"Acc15 obj {o}" for o in objects], "viewpoint-only Acc15", "templates/obj", "ms/query"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for label, report in rows:
        per_object = report["acc15_per_object"]
        templates = sorted(set(report["templates_per_object"].values()))
        cells = [f"{label} (`{report['model']['name']}`)", report["protocol"], str(report["n_queries"]),
                 f"**{_fmt(report['acc15'])}**", _fmt(report["class_accuracy"]),
                 _fmt(report["pose_acc15_given_class"]), f"{_fmt(report['median_error_deg'])}°",
                 *[_fmt(per_object.get(str(o))) for o in objects], _fmt(report.get("viewpoint_acc15")),
                 "/".join(str(t) for t in templates), _fmt(report["timing"]["per_query_ms_mean"], 0)]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def find_reusable(folders: list[Path]) -> list[tuple[Path, dict]]:
    """Every readable report JSON under ``folders`` (not recursive), with its path."""
    found = []
    for folder in folders:
        for path in sorted(Path(folder).glob("*.json")):
            try:
                report = json.loads(path.read_text())
            except (OSError, json.JSONDecodeError):
                continue
            if isinstance(report, dict) and "protocol" in report and "model" in report:
                found.append((path, report))
    return found


def describe_setting(reports: list[dict], args: argparse.Namespace) -> str:
    specs: dict[str, Any] = {}
    for report in reports:
        spec = report["spec"]
        specs.setdefault(report["protocol"], f"{spec['views']} views × in-plane step {spec['inplane_step_deg']:g}°"
                                             + (f", {spec['metric_crop_mm']:g} mm GT-pose crop"
                                                if spec.get("metric_crop_mm") else ", bbox_obj crops"))
    lines = [f"Dataset `{args.dataset.resolve()}`, objects {','.join(map(str, args.objects))}, visib_fract >= {args.min_visib}"
             + (f", limit {args.limit} queries" if args.limit else "")
             + (f", bbox protocol limited to {args.bbox_limit} queries (spread evenly)" if args.bbox_limit else "") + (f", bbox jitter {args.jitter}" if args.jitter else "")
             + "; class predicted among all listed objects; Acc15 = error < 15° and right class (%)."]
    for protocol, text in specs.items():
        error = ("3-DoF geodesic error (viewpoint-only column: in-plane ignored)" if protocol == "bbox"
                 else "viewpoint error")
        lines.append(f"- `{protocol}`: {text}; {error}.")
    lines.append(f"- Published unseen O-LM class-and-pose Acc15 (paper protocol, other frames/splits): "
                 f"DFP {PUBLISHED_OLM_UNSEEN['dfp_cwa']}, template-pose {PUBLISHED_OLM_UNSEEN['template_pose']}.")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("models", nargs="*", type=Path,
                        help="model folders (default: " + ", ".join(m for m, _ in KNOWN_MODELS) + ", those that exist)")
    parser.add_argument("--dataset", type=Path, default=SHARED_ROOT / "data" / "lmo_bop")
    parser.add_argument("--objects", type=parse_objects, default=[1, 5, 6, 8])
    parser.add_argument("--min-visib", type=float, default=0.5)
    parser.add_argument("--protocols", default=",".join(PROTOCOLS), help="comma-separated (default bbox,paper)")
    parser.add_argument("--limit", type=int, default=None, help="at most N queries per evaluation (spread evenly)")
    parser.add_argument("--bbox-limit", type=int, default=None, help="overrides --limit for the bbox protocol only")
    parser.add_argument("--jitter", type=float, default=0.0, help="bbox protocol box noise")
    parser.add_argument("--views", default=None, help="bbox protocol template views (default: the engine's)")
    parser.add_argument("--inplane-step", type=float, default=None, help="bbox protocol in-plane step")
    parser.add_argument("--cache-dir", type=Path, default=REPO_ROOT / DEFAULT_CACHE_DIR)
    parser.add_argument("--reuse-from", type=Path, action="append", default=[],
                        help="folder of earlier report JSONs (e.g. from posebank eval); a report whose model hash, "
                             "protocol, spec, data selection and matching settings equal this run's is used "
                             "instead of rerunning (repeatable)")
    parser.add_argument("--out", type=Path, default=REPO_ROOT / "runs" / "compare_models.md",
                        help="markdown output; per-run reports go next to it")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")

    labels = {Path(m).name: label for m, label in KNOWN_MODELS}
    if args.models:
        chosen = [(m, labels.get(m.name, m.name)) for m in args.models]
    else:
        chosen = [(REPO_ROOT / m, label) for m, label in KNOWN_MODELS if (REPO_ROOT / m / "manifest.json").is_file()]
    protocols = [p.strip() for p in args.protocols.split(",") if p.strip()]
    unknown = [p for p in protocols if p not in PROTOCOLS]
    if unknown or not chosen:
        parser.error(f"unknown protocols {unknown}" if unknown else "no model folder found")

    rows: list[tuple[str, dict]] = []
    reusable = find_reusable(args.reuse_from)
    worker = None
    try:
        for model_dir, label in chosen:
            for protocol in protocols:
                config = EvalConfig(dataset=args.dataset, model_dir=Path(model_dir), protocol=protocol,
                                    objects=args.objects, min_visib=args.min_visib,
                                    limit=args.bbox_limit if protocol == "bbox" and args.bbox_limit else args.limit,
                                    jitter=args.jitter if protocol == "bbox" else 0.0,
                                    views=args.views if protocol == "bbox" else None,
                                    inplane_step_deg=args.inplane_step if protocol == "bbox" else None,
                                    cache_dir=args.cache_dir)
                wanted = expected_identity(config)
                reused = next(((p, r) for p, r in reusable if report_identity(r) == wanted), None)
                if reused is not None:
                    print(f"{label} / {protocol}: reusing {reused[0]}", flush=True)
                    rows.append((label, reused[1]))
                    continue
                if worker is None:
                    from service.config import Settings
                    from service.engine.render.renderer import RenderWorker

                    worker = RenderWorker(backend=Settings().render_backend)
                report = evaluate(config, worker=worker)
                stem = f"{Path(model_dir).name}-{protocol}"
                write_outputs(report, args.out.parent / f"{args.out.stem}-{stem}.json")
                rows.append((label, report))
                print(f"{label} / {protocol}: Acc15 {report['acc15']:.1f} ({report['n_queries']} queries)", flush=True)
    finally:
        if worker is not None:
            worker.close()

    text = "\n\n".join([describe_setting([r for _, r in rows], args), comparison_table(rows, args.objects)])
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text + "\n")
    print("\n" + text + f"\n\nwrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
