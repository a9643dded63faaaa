"""``posebank eval --protocol bop19``: the BOP Challenge 2019 6D localization yardstick, without depth.

The engine is run on every target of the dataset's ``test_targets_bop19.json`` ``{scene_id, im_id, obj_id,
inst_count}`` with the object's identity given (``object_ids=[obj_id]``, as the 6D localization task tells the
method which objects are in the image), from one box per instance:

* ``--box visib`` / ``obj`` (default of the CLI: ``obj``): the GT ``bbox_visib`` / ``bbox_obj`` of each GT instance
  that is a target (the ``inst_count`` most visible of its object: those with ``visib_fract >= 0.1``), optionally
  jittered like a detector (``--jitter``, seeded);
* ``--detections FILE`` (BOP default detections, a JSON list of ``{scene_id, image_id, category_id, bbox, score,
  time}``): the ``inst_count`` best-scored detections of the target's object in that image.

Every answer becomes a row of a BOP results CSV (``METHOD_DATASET-test.csv``, next to the report), scored the
way ``bop_toolkit``'s ``eval_bop19_pose.py`` scores one (:func:`score_results`, also usable on a CSV from elsewhere
with :func:`score_csv`): per (image, object) the ``inst_count`` best-scored estimates are kept and greedily matched
to the ``inst_count`` most visible GT instances at each threshold (:func:`model_export.pose_error.match_poses`),
and the recall pools every target of every object. Reported: AR_MSSD (0.05..0.50 x diameter), AR_MSPD (5..50 px x
width / 640), their mean (BOP's AR without VSD, which needs depth), ADD(-S) < 0.1 d recall, per object and overall;
the engine's time per image and per target, and the share of each answer ``pose_source``.

The metrics use every vertex of the dataset's meshes (``models_eval/`` when present, as BOP; else ``models/``) and
``models_info.json`` for diameters and symmetries.
"""

from __future__ import annotations

import hashlib
import json
import logging
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from model_export import bop, pose_error
from model_export.bop_files import (  # noqa: F401  (the protocol's inputs and CSV, named here too)
    CSV_HEADER,
    DEFAULT_METHOD,
    MIN_VISIB,
    SPLIT,
    TARGETS_FILE,
    ImageKey,
    ObjectModel,
    ResultRow,
    TargetKey,
    dataset_name,
    detection_boxes,
    detection_times,
    gt_boxes,
    image_width,
    load_detections,
    load_ground_truth,
    load_object_models,
    load_targets,
    models_dir,
    read_results_csv,
    results_filename,
    valid_ground_truth,
    write_results_csv,
)
from model_export.eval_report import pyplot, save_figure
from model_export.evaluate import (
    EvalConfig,
    LazyRenderWorker,
    _clean,
    dataset_mesh_source,
    engine_settings,
    engine_settings_record,
    serve_dataset_banks,
    template_spec,
)
from service.engine.render.templates import TemplateSpec
from service.errors import InvalidInput, PosebankError

logger = logging.getLogger(__name__)

PROTOCOL = "bop19"


# ------------------------------------------------------------------------------------------ running the engine
def run_targets(engine, ground_truth: dict[ImageKey, list[bop.BopInstance]], targets: Sequence[dict],
                boxes: dict[TargetKey, list[dict]], extra_seconds: dict[ImageKey, float] | None = None,
                ) -> tuple[list[ResultRow], list[dict]]:
    """Run ``engine.estimate(image, bbox=box, K=K, object_ids=[str(obj_id)], top_k=1)`` for each box of each
    target, image by image.

    Each answer is one :class:`ResultRow`: ``score`` = the answer's confidence when it has one, else its score;
    ``time`` = the seconds of every estimate of the image (plus ``extra_seconds`` of that image, e.g. the
    detector's), the same on each of its rows. An answer without a translation (no K) or a box the engine
    refuses gives no row: its target then counts as missed.

    Returns:
        (rows, per-target records ``{scene_id, im_id, obj_id, boxes, engine_ms, pose_sources, failures}``).
    """
    by_image: dict[ImageKey, list[dict]] = {}
    for t in targets:
        by_image.setdefault((t["scene_id"], t["im_id"]), []).append(t)
    rows: list[ResultRow] = []
    records: list[dict] = []
    for number, (image_key, image_targets) in enumerate(by_image.items()):
        first = ground_truth[image_key][0]
        image = bop.read_rgb(first.rgb_path)
        K = first.K
        image_rows: list[ResultRow] = []
        seconds = 0.0
        for t in image_targets:
            record = {"scene_id": t["scene_id"], "im_id": t["im_id"], "obj_id": t["obj_id"],
                      "inst_count": t["inst_count"], "boxes": 0, "engine_ms": 0.0, "pose_sources": [], "failures": []}
            for candidate in boxes.get((t["scene_id"], t["im_id"], t["obj_id"]), []):
                record["boxes"] += 1
                started = time.perf_counter()
                try:
                    estimate = engine.estimate(image, bbox=candidate["box"], K=K, object_ids=[str(t["obj_id"])],
                                               top_k=1)
                except PosebankError as exc:
                    record["failures"].append(exc.message)
                    continue
                finally:
                    elapsed = time.perf_counter() - started
                    seconds += elapsed
                    record["engine_ms"] += 1e3 * elapsed
                best = estimate.best
                record["pose_sources"].append(str(getattr(best, "pose_source", "unknown")))
                if best.translation_mm is None:
                    record["failures"].append("no translation")
                    continue
                confidence = getattr(best, "confidence", None)
                image_rows.append(ResultRow(t["scene_id"], t["im_id"], t["obj_id"],
                                            float(best.score if confidence is None else confidence),
                                            np.asarray(best.R_m2c, np.float64).reshape(3, 3),
                                            np.asarray(best.translation_mm, np.float64).reshape(3)))
            records.append(record)
        image_seconds = seconds + (extra_seconds or {}).get(image_key, 0.0)
        for row in image_rows:
            row.time = image_seconds
        rows += image_rows
        for record in records[len(records) - len(image_targets):]:
            record["image_ms"] = 1e3 * seconds
        if (number + 1) % 50 == 0:
            logger.info("bop19: %d/%d images, %d rows", number + 1, len(by_image), len(rows))
    return rows, records


# ------------------------------------------------------------------------------------------ scoring
@dataclass
class TargetErrors:
    """The errors of one (image, object): its kept estimates x its GT instances of that object (inf where an error
    is not computed: an invalid GT, or centres a diameter apart for MSSD/ADD as in ``eval_calc_errors.py``)."""

    scene_id: int
    im_id: int
    obj_id: int
    inst_count: int
    gt_keys: list[str]
    gt_valid: np.ndarray
    scores: np.ndarray
    mssd_mm: np.ndarray
    mspd_px: np.ndarray
    add_mm: np.ndarray
    diameter_mm: float
    image_width: int


def target_errors(rows: Sequence[ResultRow], ground_truth: dict[ImageKey, list[bop.BopInstance]],
                  targets: Sequence[dict], models: dict[int, ObjectModel], dataset: Path) -> list[TargetErrors]:
    """The MSSD, MSPD and ADD(-S) of each target's estimates w.r.t. its object's GT instances in the image.

    As ``eval_calc_errors.py`` with ``n_top = -1``: the ``inst_count`` best-scored estimates of each (image,
    object) are kept (the rest ignored); errors against every valid GT instance of that object.
    """
    estimates: dict[TargetKey, list[ResultRow]] = {}
    for row in rows:
        estimates.setdefault((row.scene_id, row.im_id, row.obj_id), []).append(row)
    targets_by_image: dict[ImageKey, list[dict]] = {}
    for t in targets:
        targets_by_image.setdefault((t["scene_id"], t["im_id"]), []).append(t)
    width_cache: dict = {}
    out = []
    for image_key, image_targets in targets_by_image.items():
        instances = ground_truth[image_key]
        valid = valid_ground_truth(instances, image_targets)
        for t in image_targets:
            model = models[t["obj_id"]]
            gts = [i for i in instances if i.obj_id == t["obj_id"]]
            kept = sorted(estimates.get((t["scene_id"], t["im_id"], t["obj_id"]), []), key=lambda r: r.score,
                          reverse=True)[:t["inst_count"]]
            shape = (len(kept), len(gts))
            mssd_mm, mspd_px, add_mm = np.full(shape, np.inf), np.full(shape, np.inf), np.full(shape, np.inf)
            for e, row in enumerate(kept):
                for g, gt in enumerate(gts):
                    if not valid[gt.instance_index]:
                        continue
                    mspd_px[e, g] = pose_error.mspd(row.R, row.t, gt.R_m2c, gt.t_m2c_mm, gt.K, model.points_mm,
                                                    model.symmetries)
                    if np.linalg.norm(row.t - gt.t_m2c_mm) < model.diameter_mm:  # spheres overlap
                        mssd_mm[e, g] = pose_error.mssd(row.R, row.t, gt.R_m2c, gt.t_m2c_mm, model.points_mm,
                                                        model.symmetries)
                        add_mm[e, g] = pose_error.add_or_adi(row.R, row.t, gt.R_m2c, gt.t_m2c_mm, model.points_mm,
                                                             model.symmetric)
            out.append(TargetErrors(
                t["scene_id"], t["im_id"], t["obj_id"], t["inst_count"], [g.key for g in gts],
                np.array([valid[g.instance_index] for g in gts], bool), np.array([r.score for r in kept], np.float64),
                mssd_mm, mspd_px, add_mm, model.diameter_mm, image_width(dataset, gts[0] if gts else instances[0],
                                                                         width_cache)))
    return out


def _groups(errors: Sequence[TargetErrors], metric: str) -> list[pose_error.MatchGroup]:
    groups = []
    for e in errors:
        if metric == "mssd":
            normalised = pose_error.mssd_normalised(e.mssd_mm, e.diameter_mm)
        elif metric == "mspd":
            normalised = pose_error.mspd_normalised(e.mspd_px, e.image_width)
        else:
            normalised = pose_error.mssd_normalised(e.add_mm, e.diameter_mm)
        groups.append(pose_error.MatchGroup(e.obj_id, normalised, e.scores, e.gt_valid))
    return groups


def summarise_errors(errors: Sequence[TargetErrors]) -> dict:
    """AR_MSSD, AR_MSPD, their mean and ADD(-S) < 0.1 d recall of pooled (image, object) errors, with the recall
    at each threshold; fractions 0-1 (None without targets)."""
    ar_mssd, curve_mssd = pose_error.matched_average_recall(_groups(errors, "mssd"), pose_error.MSSD_THRESHOLDS)
    ar_mspd, curve_mspd = pose_error.matched_average_recall(_groups(errors, "mspd"), pose_error.MSPD_THRESHOLDS)
    add_recall, _ = pose_error.matched_average_recall(_groups(errors, "add"), np.array([pose_error.ADD_THRESHOLD]))
    n_targets = int(sum(e.gt_valid.sum() for e in errors))
    if n_targets == 0:
        return {"n_targets": 0, "ar_mssd": None, "ar_mspd": None, "ar_mean": None, "add_s_recall_01d": None,
                "recall_mssd": None, "recall_mspd": None}
    return {"n_targets": n_targets, "ar_mssd": ar_mssd, "ar_mspd": ar_mspd, "ar_mean": (ar_mssd + ar_mspd) / 2,
            "add_s_recall_01d": add_recall, "recall_mssd": curve_mssd.tolist(), "recall_mspd": curve_mspd.tolist()}


def score_results(rows: Sequence[ResultRow], dataset: Path, targets: Sequence[dict],
                  models: dict[int, ObjectModel] | None = None,
                  ground_truth: dict[ImageKey, list[bop.BopInstance]] | None = None) -> dict:
    """Score estimates against the dataset's ground truth the BOP19 way (see the module docstring).

    Returns:
        {ar_mssd, ar_mspd, ar_mean, add_s_recall_01d, n_targets, n_estimates_kept, recall_mssd, recall_mspd,
        thresholds, per_object: {obj: the same}, targets: per-(image, object) errors}.
    """
    objects = sorted({t["obj_id"] for t in targets})
    models = models if models is not None else load_object_models(dataset, objects)
    ground_truth = ground_truth if ground_truth is not None else load_ground_truth(dataset, targets)
    errors = target_errors(rows, ground_truth, targets, models, dataset)
    out = summarise_errors(errors)
    out["n_estimates_kept"] = int(sum(len(e.scores) for e in errors))
    out["per_object"] = {str(o): summarise_errors([e for e in errors if e.obj_id == o]) for o in objects}
    out["thresholds"] = {"mssd_fraction_of_diameter": pose_error.MSSD_THRESHOLDS.tolist(),
                         "mspd_px_at_640": pose_error.MSPD_THRESHOLDS.tolist(), "add_fraction_of_diameter":
                         pose_error.ADD_THRESHOLD}
    out["targets"] = [{"scene_id": e.scene_id, "im_id": e.im_id, "obj_id": e.obj_id, "inst_count": e.inst_count,
                       "estimates": len(e.scores), "scores": e.scores.tolist(),
                       "mssd_mm": _best_per_valid_gt(e.mssd_mm, e.gt_valid),
                       "mspd_px": _best_per_valid_gt(e.mspd_px, e.gt_valid),
                       "add_s_mm": _best_per_valid_gt(e.add_mm, e.gt_valid)} for e in errors]
    return out


def _best_per_valid_gt(errors: np.ndarray, valid: np.ndarray) -> list:
    """The lowest error of any kept estimate to each valid GT instance (None when there is no estimate)."""
    if errors.shape[0] == 0:
        return [None] * int(valid.sum())
    return [float(v) if np.isfinite(v) else None for v in errors[:, valid].min(axis=0)]


def score_csv(csv_path: Path, dataset: Path, objects: Sequence[int] | None = None, limit: int | None = None) -> dict:
    """Score a BOP19 results CSV (ours or another method's) against ``dataset``'s ground truth and BOP19 targets
    (those of ``objects``, ``limit`` of them spread evenly), as :func:`score_results`."""
    rows = read_results_csv(csv_path)
    targets = load_targets(dataset, objects, limit)
    if not targets:
        raise InvalidInput(f"no BOP19 target of objects {objects} in {dataset}")
    out = score_results(rows, dataset, targets)
    out.update(protocol=PROTOCOL, csv=str(csv_path), dataset=str(Path(dataset).resolve()),
               objects=sorted({t["obj_id"] for t in targets}), n_rows=len(rows))
    return _clean(out)


# ------------------------------------------------------------------------------------------ the protocol
def _percentiles(values: Sequence[float]) -> dict:
    if not len(values):
        return {"p50": None, "p90": None, "mean": None}
    array = np.asarray(values, np.float64)
    return {"p50": float(np.percentile(array, 50)), "p90": float(np.percentile(array, 90)), "mean": float(array.mean())}


def _file_sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def evaluate_bop19(config: EvalConfig, worker=None, engine=None) -> tuple[dict, list[ResultRow]]:
    """Run the BOP19 protocol of ``config`` (dataset, model, objects, box / jitter / detections, limit, seed, bank
    cache, shortlist); returns (report, results rows).

    ``engine``: an engine to use as is (its banks already added; tests); None loads ``config.model_dir`` and
    builds or loads the objects' banks the way ``evaluate.evaluate`` does, with the bbox protocol's templates.
    """
    started = time.perf_counter()
    dataset = Path(config.dataset)
    if config.without_k:
        raise InvalidInput("the bop19 protocol needs K (its errors need a translation): drop --without-k")
    method = config.method or DEFAULT_METHOD
    csv_name = results_filename(method, dataset_name(dataset))  # fail on a bad name before any work
    models_info = bop.load_models_info(dataset)
    objects = sorted(config.objects or models_info)
    missing = [o for o in objects if o not in models_info]
    if missing:
        raise InvalidInput(f"objects {missing} are not in {dataset}/models/models_info.json")
    targets = load_targets(dataset, objects, config.limit)
    if not targets:
        raise InvalidInput(f"no BOP19 target of objects {objects} in {dataset}/{TARGETS_FILE}")
    ground_truth = load_ground_truth(dataset, targets)
    models = load_object_models(dataset, objects)

    settings = engine_settings(PROTOCOL, config.shortlist)
    spec = template_spec(PROTOCOL, settings, config.views, config.inplane_step_deg)
    banks: dict[str, dict] = {}
    model_record: dict = {"name": getattr(getattr(engine, "model", None), "name", None)}
    settings_record = None
    if engine is None:
        from service.inference.onnx_model import FeatureModel
        from service.pipeline import PoseEngine

        model = FeatureModel.load(config.model_dir, intra_threads=settings.ort_intra_threads,
                                  inter_threads=settings.ort_inter_threads)
        engine = PoseEngine(model, settings, mesh_source=dataset_mesh_source(dataset))
        spec = TemplateSpec(**{**spec.to_dict(), "crop_size": model.input_size})
        banks = serve_dataset_banks(engine, dataset, objects, spec, config,
                                    LazyRenderWorker(settings.render_backend, worker))
        manifest = model.manifest
        model_record = {"name": model.name, "hash": model.hash, "dir": str(config.model_dir),
                        "backbone": manifest.get("backbone"), "aggregator": manifest.get("aggregator"),
                        "trained": manifest.get("trained")}
        settings_record = engine_settings_record(settings)
    banks_s = time.perf_counter() - started

    detection_report = None
    if config.detect and config.detections is not None:
        raise InvalidInput("--detect and --detections both give the boxes: pass one")
    if config.detect:
        from model_export.bop_detect import run_detector, score_detections

        detections, detect_seconds = run_detector(engine, ground_truth, objects)
        detection_report = score_detections(detections, ground_truth, objects)
        detection_report["per_image_ms"] = _percentiles([1e3 * v for v in detect_seconds.values()])
        detection_report["detections"] = detections
        boxes = detection_boxes(detections, targets)
        extra_seconds = {key: float(v) for key, v in detect_seconds.items()}
    elif config.detections is not None:
        detections = load_detections(config.detections)
        boxes = detection_boxes(detections, targets)
        extra_seconds = detection_times(detections)
    else:
        boxes = gt_boxes(ground_truth, targets, config.box, config.jitter, np.random.default_rng(config.seed))
        extra_seconds = {}
    query_started = time.perf_counter()
    rows, records = run_targets(engine, ground_truth, targets, boxes, extra_seconds)
    queries_s = time.perf_counter() - query_started
    scoring_started = time.perf_counter()
    scores = score_results(rows, dataset, targets, models, ground_truth)
    scoring_s = time.perf_counter() - scoring_started

    sources = Counter(s for r in records for s in r["pose_sources"])
    answers = sum(sources.values())
    image_ms: dict[ImageKey, float] = {}
    for r in records:
        image_ms[(r["scene_id"], r["im_id"])] = r["image_ms"]
    per_target = [r["engine_ms"] for r in records if r["boxes"]]
    report = {
        "protocol": PROTOCOL,
        "method": method,
        "csv_name": csv_name,
        "dataset": str(dataset.resolve()),
        "objects": objects,
        "limit": config.limit,
        "box": None if config.detections is not None or config.detect else config.box,
        "jitter": None if config.detections is not None or config.detect else config.jitter,
        "detections": None if config.detections is None else str(config.detections),
        "detections_sha256": None if config.detections is None else _file_sha256(config.detections),
        "seed": config.seed,
        "min_visib": MIN_VISIB,
        "gt_instances": "the inst_count most visible GT instances of each target's object (bop_toolkit's "
                        "visib_gt_min = -1): scored, and given a box without --detections",
        "models_dir": models_dir(dataset).name,
        "metrics_note": ("BOP19 6D localization without VSD (no depth): AR_MSSD over 0.05..0.50 x diameter, AR_MSPD "
                         "over 5..50 px x width/640, ar_mean = their mean; ADD(-S) < 0.1 d (ADI for symmetric "
                         "objects); the inst_count best-scored estimates per (image, object), greedily matched to "
                         "the inst_count most visible GT instances; a target without an estimate counts as wrong; "
                         "fractions 0-1; the dataset figure pools all targets"),
        "n_targets": scores["n_targets"],
        "n_target_entries": len(targets),
        "n_estimates": len(rows),
        "n_estimates_kept": scores["n_estimates_kept"],
        "targets_without_estimate": sum(1 for t in scores["targets"] if t["estimates"] == 0),
        "ar_mssd": scores["ar_mssd"],
        "ar_mspd": scores["ar_mspd"],
        "ar_mean": scores["ar_mean"],
        "add_s_recall_01d": scores["add_s_recall_01d"],
        "recall_mssd": scores["recall_mssd"],
        "recall_mspd": scores["recall_mspd"],
        "thresholds": scores["thresholds"],
        "per_object": scores["per_object"],
        "pose_source_share": {k: v / answers for k, v in sorted(sources.items())} if answers else {},
        "failures": sum(len(r["failures"]) for r in records),
        "model": model_record,
        "spec": spec.to_dict(),
        "engine_settings": settings_record,
        "banks": banks,
        "timing": {
            "per_image_engine_ms": _percentiles(list(image_ms.values())),
            "per_target_engine_ms": _percentiles(per_target),
            "images": len(image_ms),
            "banks_s": round(banks_s, 2),
            "queries_s": round(queries_s, 2),
            "scoring_s": round(scoring_s, 2),
            "csv_time_note": ("the CSV's time is the seconds of all engine.estimate calls of an image"
                              + (" plus the detector's time for it" if config.detections is not None or config.detect else "")
                              + "; image decoding excluded"),
        },
    }
    if config.keep_queries:
        ran = {(r["scene_id"], r["im_id"], r["obj_id"]): r for r in records}
        report["targets"] = [{**t, **{k: ran[(t["scene_id"], t["im_id"], t["obj_id"])][k]
                                      for k in ("boxes", "engine_ms", "pose_sources", "failures")}}
                             for t in scores["targets"]]
    if detection_report is not None:
        report["detection"] = detection_report
    report.update(config.extra)
    report["total_s"] = round(time.perf_counter() - started, 2)
    return _clean(report), rows


# ------------------------------------------------------------------------------------------ output
def _fmt(value, digits: int = 3) -> str:
    return "–" if value is None else f"{value:.{digits}f}"


def markdown_table(report: dict) -> str:
    """Per-object and overall BOP19 figures of one report as a markdown table, then timing and pose sources."""
    boxes = (f"detections `{Path(report['detections']).name}`" if report.get("detections") else
             "the engine's own detector" if report.get("detection") else
             f"GT box `{report.get('box')}`, jitter {report.get('jitter') or 0:g}")
    lines = [f"**{report['model'].get('name')}**, protocol `bop19` ({boxes}), {report['n_targets']} targets, "
             f"{report['n_estimates']} estimates, method `{report['method']}`",
             "",
             "| object | n targets | AR_MSSD | AR_MSPD | AR mean | ADD(-S) < 0.1 d |",
             "|---|---|---|---|---|---|"]
    for obj_id, s in report["per_object"].items():
        lines.append(f"| {obj_id} | {s['n_targets']} | {_fmt(s['ar_mssd'])} | {_fmt(s['ar_mspd'])} | "
                     f"{_fmt(s['ar_mean'])} | {_fmt(s['add_s_recall_01d'])} |")
    lines.append(f"| **all** | {report['n_targets']} | {_fmt(report['ar_mssd'])} | {_fmt(report['ar_mspd'])} | "
                 f"**{_fmt(report['ar_mean'])}** | {_fmt(report['add_s_recall_01d'])} |")
    timing = report["timing"]
    image, target = timing["per_image_engine_ms"], timing["per_target_engine_ms"]
    lines += ["", f"engine ms per image p50 {_fmt(image['p50'], 1)} / p90 {_fmt(image['p90'], 1)}; per target p50 "
                  f"{_fmt(target['p50'], 1)} / p90 {_fmt(target['p90'], 1)} ({timing['images']} images); banks "
                  f"{timing['banks_s']:.1f} s, queries {timing['queries_s']:.1f} s",
              "pose source: " + (", ".join(f"{k} {100 * v:.1f} %" for k, v in report["pose_source_share"].items())
                                 or "–")]
    detection = report.get("detection")
    if detection:
        lines += ["", "| object | 2D AP | AP50 | AP75 | recall @ IoU 0.5 | GT boxes |", "|---|---|---|---|---|---|"]
        for obj_id, s in detection["per_object"].items():
            lines.append(f"| {obj_id} | {_fmt(s['ap'])} | {_fmt(s['ap50'])} | {_fmt(s['ap75'])} | "
                         f"{_fmt(s['recall50'])} | {s['positives']} |")
        lines.append(f"| **mean** | **{_fmt(detection['ap'])}** | {_fmt(detection['ap50'])} | "
                     f"{_fmt(detection['ap75'])} | {_fmt(detection['recall50'])} | |")
        per_image = detection["per_image_ms"]
        lines += ["", f"detector ms per image p50 {_fmt(per_image['p50'], 1)} / p90 {_fmt(per_image['p90'], 1)}; "
                      f"absent (image, object) pairs {detection['absent_frames']}, best false detection below 0.5 "
                      f"on {_fmt(detection['absent_frames_below_0_5'])}"]
    return "\n".join(lines)


def write_plot(report: dict, path: Path) -> bool:
    """Recall vs threshold, MSSD (fraction of the diameter) and MSPD (px at 640 wide), overall and per object, to a
    PNG; False when matplotlib is missing."""
    plt = pyplot()
    if plt is None:
        return False
    thresholds = report["thresholds"]
    fig, axes = plt.subplots(1, 2, figsize=(10, 4), dpi=100)
    for ax, key, xs, label in ((axes[0], "recall_mssd", thresholds["mssd_fraction_of_diameter"],
                                "MSSD threshold (fraction of the diameter)"),
                               (axes[1], "recall_mspd", thresholds["mspd_px_at_640"],
                                "MSPD threshold (px, image 640 wide)")):
        if report.get(key) is not None:
            ax.plot(xs, report[key], color="black", linewidth=2, marker="o", label="all")
        for obj_id, s in report["per_object"].items():
            if s.get(key) is not None:
                ax.plot(xs, s[key], linewidth=1, marker=".", label=f"obj {obj_id}")
        ax.set_xlabel(label)
        ax.set_ylabel("recall")
        ax.set_ylim(0, 1)
        ax.grid(alpha=0.3)
        ax.legend(loc="lower right", fontsize=8)
    axes[0].set_title(f"AR_MSSD {_fmt(report['ar_mssd'])}")
    axes[1].set_title(f"AR_MSPD {_fmt(report['ar_mspd'])}")
    fig.suptitle(f"{report['model'].get('name')} / bop19 ({report['n_targets']} targets)")
    save_figure(fig, path)
    return True


def write_outputs(report: dict, rows: Sequence[ResultRow], out: Path, plot: Path | None = None,
                  ) -> tuple[Path, Path | None]:
    """The results CSV next to ``out`` (``report["csv_name"]``), then the JSON report (with the CSV's path and
    sha256) and the plot (``plot`` or ``out`` with ``.png``); returns (CSV path, plot path or None)."""
    out = Path(out)
    csv_path = write_results_csv(out.parent / report["csv_name"], rows)
    detection = report.get("detection")
    if detection is not None and "detections" in detection:  # the list goes to its own BOP-format file
        detections_path = out.parent / report["csv_name"].replace("-test.csv", "-test-detections.json")
        detections_path.write_text(json.dumps(detection.pop("detections")))
        detection["file"] = str(detections_path)
    report["csv"] = str(csv_path)
    report["csv_sha256"] = _file_sha256(csv_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=1))
    plot_path = plot or out.with_suffix(".png")
    return csv_path, (plot_path if write_plot(report, plot_path) else None)
