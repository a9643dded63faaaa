"""A ``posebank eval`` report: assembled from the queries' records (accuracy, confidence, translation, the
settings that change answers), and written as a markdown table and the accuracy and confidence plots."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from model_export.metrics import (
    DEFAULT_THRESHOLD_DEG,
    accuracy_curve,
    auroc,
    confusion_matrix,
    expected_calibration_error,
    kept_at_threshold,
    reliability_bins,
    risk_coverage,
    summarise,
)

if TYPE_CHECKING:
    from model_export.evaluate import EvalConfig, ObjectShape
    from service.config import Settings
    from service.engine.render.templates import TemplateSpec

import logging
from pathlib import Path

logger = logging.getLogger(__name__)

CURVE_THRESHOLDS_DEG = np.arange(5.0, 45.0 + 1e-9, 1.0)
# Published unseen-object O-LM class-and-pose Acc15 (method-spec §7): DFP (CWA) and template-pose.
PUBLISHED_OLM_UNSEEN = {"dfp_cwa": 85.9, "template_pose": 76.3}


def engine_settings_record(settings: Settings) -> dict:
    """The engine settings that change answers, as a report records them."""
    return {key: getattr(settings, key) for key in (
        "crop_margin", "match_threshold", "shortlist", "exact_per_object", "exact_objects", "exact_probe",
        "coarse_int8", "refine_candidates", "refine_temperature", "refine_radius_deg", "align_passes",
        "align_max_shift_cells", "align_max_scale", "align_templates", "search_scales", "search_shifts",
        "search_keeps", "search_align_passes", "search_below_confidence",
        "min_confidence", "pose_from", "correspondence_min_cosine", "correspondence_inlier_cells", "correspondence_templates",
        "correspondence_depth_correction", "correspondence_max_turn_deg", "correspondence_prior_deg",
        "correspondence_ransac", "correspondence_without_k",
        "correspondence_rematch", "correspondence_rematch_templates", "render_refine", "render_refine_passes",
        "render_refine_hypotheses", "render_refine_size", "render_refine_margin", "render_refine_pixel_step",
        "render_refine_inlier_px")}


RISK_COVERAGE_POINTS = 50  # points of the risk–coverage curve a report keeps


def confidence_summary(records: list[dict], background: list[dict], threshold: float) -> dict:
    """How well the answers' confidence separates right from wrong (AUROC; the raw score's too, for
    comparison), its calibration (ECE, reliability bins), what the threshold keeps, the risk–coverage curve, and
    how many background boxes it accepts. Empty when the model has no calibration."""
    if not records or records[0].get("confidence") is None:
        return {"available": False}
    confidence = np.array([r["confidence"] for r in records], np.float64)
    right = np.array([r["pred_obj"] == r["obj_id"] and r["error_deg"] < DEFAULT_THRESHOLD_DEG for r in records])
    coverage, kept_accuracy = risk_coverage(confidence, right)
    points = np.unique(np.linspace(0, len(coverage) - 1, RISK_COVERAGE_POINTS).round().astype(int))
    out = {
        "available": True,
        "right_rule": f"right object and error < {DEFAULT_THRESHOLD_DEG:g} deg (the report's own error)",
        "auroc": round(auroc(confidence, right), 3),
        "auroc_of_score": round(auroc(np.array([r["score"] for r in records]), right), 3),
        "ece": round(expected_calibration_error(confidence, right), 3),
        "mean_confidence": round(float(confidence.mean()), 3),
        "right_share": round(float(right.mean()), 3),
        "at_threshold": kept_at_threshold(confidence, right, threshold),
        "reliability": reliability_bins(confidence, right),
        "risk_coverage": {"coverage": np.round(coverage[points], 4).tolist(),
                          "kept_accuracy": np.round(kept_accuracy[points], 4).tolist()},
    }
    if background:
        accepted = np.array([b["confidence"] >= threshold for b in background])
        out["background"] = {"boxes": len(background), "accepted_pct": round(100 * float(accepted.mean()), 1),
                             "threshold": threshold, "answers": background}
    return out


ADD_RECALL_FRACTION = 0.1  # ADD(-S) below this fraction of the diameter counts as correct (BOP's ADD-0.1d)


def translation_summary(records: list[dict], objects: list[int], shapes: dict[int, ObjectShape]) -> dict:
    """Median translation error (mm and % of the diameter, right-class answers) and ADD(-S) recall at 0.1 d
    (class-and-pose: a wrong class counts as a miss), overall and per object."""

    def summary(rows: list[dict]) -> dict:
        right = [r for r in rows if r["pred_obj"] == r["obj_id"] and "translation_error_mm" in r]
        if not rows or not right:
            return {"n": len(rows), "median_mm": None, "median_pct_diameter": None, "add_recall_01d": None}
        pct = [100 * r["translation_error_mm"] / shapes[r["obj_id"]].diameter_mm for r in right]
        hits = [r for r in right if r.get("add_mm", np.inf) < ADD_RECALL_FRACTION * shapes[r["obj_id"]].diameter_mm]
        from_pairs = [r for r in rows if r.get("pose_source") == "correspondences"]
        return {"n": len(rows), "median_mm": float(np.median([r["translation_error_mm"] for r in right])),
                "median_pct_diameter": float(np.median(pct)), "add_recall_01d": 100.0 * len(hits) / len(rows),
                "from_correspondences_pct": 100.0 * len(from_pairs) / len(rows)}

    out = summary(records)
    out["per_object"] = {str(o): summary([r for r in records if r["obj_id"] == o]) for o in objects}
    out["note"] = ("the engine's pose (setting pose_from: from the best templates' patch correspondences where "
                   "enough pairs agree, else from the box: template distance scaled by the box, off-axis corrected "
                   "with K); median over right-class answers; ADD-S for objects with symmetries")
    return out


def _nan_to_none(value):
    if isinstance(value, float) and not np.isfinite(value):
        return None
    return value


def _clean(obj):
    """JSON-safe copy: NaN → null, numpy scalars → Python."""
    if isinstance(obj, dict):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float):
        return _nan_to_none(round(obj, 4))
    return obj


def _report(config: EvalConfig, model, spec: TemplateSpec, settings: Settings, objects: list[int], banks: dict,
            records: list[dict], banks_s: float, query_s: float) -> dict:
    errors = np.array([r["error_deg"] for r in records])
    pred = np.array([r["pred_obj"] for r in records])
    gt = np.array([r["obj_id"] for r in records])
    threshold = config.threshold_deg
    overall = summarise(errors, pred, gt, threshold)
    per_object = {}
    for obj_id in objects:
        sel = gt == obj_id
        per_object[str(obj_id)] = summarise(errors[sel], pred[sel], gt[sel], threshold)
    engine_ms = np.array([r["engine_ms"] for r in records])
    prep_ms = np.array([r["prep_ms"] for r in records])
    stages = sorted({k for r in records for k in r["engine_timing_ms"]})
    oracle = np.array([r["oracle_error_deg"] for r in records])
    template_errors = np.array([r.get("template_error_deg", np.inf) for r in records])  # inf: wrong class
    curve = accuracy_curve(errors, pred == gt, CURVE_THRESHOLDS_DEG)
    curves_per_object = {str(o): accuracy_curve(errors[gt == o], pred[gt == o] == o, CURVE_THRESHOLDS_DEG).tolist()
                         for o in objects}
    manifest = model.manifest
    report = {
        "protocol": config.protocol,
        "error": ("full 3-DoF geodesic angle between predicted and GT R_m2c (camera frame, K given)"
                  if config.protocol == "bbox" else
                  "viewpoint angle between the predicted pose's and the GT's view directions"),
        "threshold_deg": threshold,
        "accuracy_rule": "class-and-pose: error < threshold AND predicted object == GT object; symmetry-aware "
                         "(min over models_info symmetries, continuous ones every 1 deg); percentages 0-100",
        "n_queries": overall["n"],
        "acc15": overall["acc"],
        "acc15_per_object": {o: s["acc"] for o, s in per_object.items()},
        "class_accuracy": overall["class_accuracy"],
        "class_accuracy_per_object": {o: s["class_accuracy"] for o, s in per_object.items()},
        "pose_acc15_given_class": overall["pose_acc_given_class"],
        "median_error_deg": overall["median_error_deg"],
        "median_error_note": "over queries whose class is right",
        "median_error_all_deg": overall["median_error_all_deg"],
        "per_object": per_object,
        "oracle_acc15": float(100.0 * np.mean(oracle < threshold)),
        "oracle_acc15_per_object": {str(o): float(100.0 * np.mean(oracle[gt == o] < threshold)) for o in objects},
        "oracle_note": "share of queries whose best template of the right object is within the threshold: "
                       "the cap the template grid puts on template_acc15 (a perfect matcher's score); the "
                       "refined answer (acc15) can exceed it",
        "template_acc15": float(100.0 * np.mean(template_errors < threshold)),
        "template_acc15_note": "class-and-pose Acc15 of the best template's own pose, before pose refinement",
        "confusion": {"labels": objects, "rows_true_cols_pred": confusion_matrix(pred, gt, objects).tolist()},
        "accuracy_curve": {"thresholds_deg": CURVE_THRESHOLDS_DEG.tolist(), "acc": curve.tolist(),
                           "per_object": curves_per_object},
        "model": {"name": model.name, "hash": model.hash, "dir": str(config.model_dir),
                  "backbone": manifest.get("backbone"), "aggregator": manifest.get("aggregator"),
                  "trained": manifest.get("trained")},
        **run_fields(config),
        "objects": objects,
        "spec": spec.to_dict(),
        "templates_per_object": {o: b["templates"] for o, b in banks.items()},
        "engine_settings": engine_settings_record(settings),
        "banks": banks,
        "timing": {
            "banks_s": round(banks_s, 2),
            "queries_s": round(query_s, 2),
            "per_query_ms_mean": float(np.mean(engine_ms + prep_ms)),
            "per_query_ms_median": float(np.median(engine_ms + prep_ms)),
            "engine_ms_mean": float(np.mean(engine_ms)),
            "engine_stage_ms_mean": {s: float(np.mean([r["engine_timing_ms"].get(s, 0.0) for r in records]))
                                     for s in stages},
            "note": "per query = protocol crop prep + engine.estimate; image decoding excluded",
        },
    }
    if config.protocol == "bbox":
        view_errors = np.array([r["viewpoint_error_deg"] for r in records])
        report["viewpoint_acc15"] = summarise(view_errors, pred, gt, threshold)["acc"]
        report["viewpoint_acc15_note"] = "secondary: in-plane ignored, both poses seen along the GT line of sight"
    else:
        report["published_olm_unseen_acc15"] = PUBLISHED_OLM_UNSEEN
        report["protocol_differences"] = (
            "paper: original O-LM frames, no visibility filter, class among the split's unseen objects (2-4); "
            f"here: BOP LM-O scene 2, visib_fract >= {config.min_visib}, class among objects {objects}")
    if config.keep_queries:
        report["queries"] = [{k: v for k, v in r.items() if k != "engine_timing_ms"} for r in records]
    report.update(config.extra)
    return _clean(report)


def pyplot():
    """matplotlib's pyplot on the Agg backend (files only), or None where matplotlib is not installed."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    return plt


def save_figure(fig, path: Path) -> None:
    """Lay out ``fig``, write it to ``path`` (its folder made) and free it."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


def run_fields(config: EvalConfig) -> dict:
    """What a run's configuration says of its queries, as its report records it and a cached report must match:
    the dataset, the visibility floor and limit, the bbox protocol's box, jitter and K, the class source, the seed."""
    bbox = config.protocol == "bbox"
    return {"dataset": str(Path(config.dataset).resolve()), "min_visib": config.min_visib, "limit": config.limit,
            "jitter": config.jitter if bbox else None, "box": config.box if bbox else None,
            "without_k": config.without_k if bbox else None,
            "class_from": str(config.class_from) if config.class_from else None, "seed": config.seed}


def _fmt(value, digits: int = 1) -> str:
    return "–" if value is None else f"{value:.{digits}f}"


def markdown_table(report: dict) -> str:
    """Per-object and overall results of one report as a markdown table."""
    error_name = "3-DoF error" if report["protocol"] == "bbox" else "viewpoint error"
    if report["protocol"] == "bbox":
        error_name += f", box `{report.get('box') or 'obj'}`, jitter {report.get('jitter') or 0:g}"
        if report.get("without_k"):
            error_name += ", without K"
    lines = [
        f"**{report['model']['name']}**, protocol `{report['protocol']}` ({error_name}), "
        f"{report['n_queries']} queries, templates {report['spec']['views']} × in-plane step "
        f"{report['spec']['inplane_step_deg']:g}° ({'/'.join(str(v) for v in report['templates_per_object'].values())}"
        f" per object)",
        "",
        "| object | n | class acc | class-and-pose Acc15 | pose Acc15 given class | median err given class |",
        "|---|---|---|---|---|---|",
    ]
    for obj_id, s in report["per_object"].items():
        lines.append(f"| {obj_id} | {s['n']} | {_fmt(s['class_accuracy'])} | {_fmt(s['acc'])} | "
                     f"{_fmt(s['pose_acc_given_class'])} | {_fmt(s['median_error_deg'])}° |")
    lines.append(f"| **all** | {report['n_queries']} | {_fmt(report['class_accuracy'])} | **{_fmt(report['acc15'])}** | "
                 f"{_fmt(report['pose_acc15_given_class'])} | {_fmt(report['median_error_deg'])}° |")
    translation = report.get("translation")
    if translation and translation.get("median_mm") is not None:
        lines += ["", f"translation (right class): median {translation['median_mm']:.1f} mm "
                      f"({translation['median_pct_diameter']:.1f} % of the diameter); ADD(-S) < 0.1 d: "
                      f"{translation['add_recall_01d']:.1f} % of all queries; pose from correspondences for "
                      f"{translation.get('from_correspondences_pct', 0.0):.1f} % of them"]
    confidence = report.get("confidence") or {}
    if confidence.get("available"):
        kept = confidence["at_threshold"]
        lines += ["", f"confidence: AUROC {confidence['auroc']:.3f} (raw score {confidence['auroc_of_score']:.3f}), "
                      f"ECE {confidence['ece']:.3f}; at min_confidence {kept['threshold']:g}: keeps "
                      f"{_fmt(kept['coverage'])} % of the queries, {_fmt(kept['kept_accuracy'])} % of them right"
                  + (f"; accepts {confidence['background']['accepted_pct']:.1f} % of "
                     f"{confidence['background']['boxes']} background boxes" if "background" in confidence else "")]
    timing = report["timing"]
    lines += ["", f"per query {timing['per_query_ms_mean']:.1f} ms (mean), banks {timing['banks_s']:.1f} s, "
                  f"queries {timing['queries_s']:.1f} s"]
    return "\n".join(lines)


def write_confidence_plot(report: dict, path: Path) -> bool:
    """Reliability diagram and risk–coverage curve of the report's confidence to a PNG; False when there is
    no confidence or no matplotlib."""
    confidence = report.get("confidence") or {}
    if not confidence.get("available"):
        return False
    plt = pyplot()
    if plt is None:
        return False
    fig, (left, right) = plt.subplots(1, 2, figsize=(10, 4), dpi=100)
    bins = [b for b in confidence["reliability"] if b["count"]]
    left.plot([0, 1], [0, 1], color="grey", linestyle=":", linewidth=1)
    left.bar([(b["low"] + b["high"]) / 2 for b in bins], [b["accuracy"] for b in bins], width=0.09,
             color="tab:blue", alpha=0.7, label="observed rate per bin")
    left.plot([b["mean_confidence"] for b in bins], [b["accuracy"] for b in bins], "o-", color="black",
              label="(mean confidence, rate)")
    left.set_xlabel("confidence")
    left.set_ylabel("share right")
    left.set_xlim(0, 1)
    left.set_ylim(0, 1)
    left.set_title(f"reliability (ECE {confidence['ece']:.3f})")
    left.legend(loc="upper left", fontsize=8)
    curve = confidence["risk_coverage"]
    right.plot(curve["coverage"], curve["kept_accuracy"], color="black")
    kept = confidence["at_threshold"]
    if kept["coverage"] is not None and kept["kept_accuracy"] is not None:
        right.plot([kept["coverage"] / 100], [kept["kept_accuracy"] / 100], "o", color="tab:red",
                   label=f"min_confidence {kept['threshold']:g}")
        right.legend(loc="lower left", fontsize=8)
    right.set_xlabel("share of queries kept (most confident first)")
    right.set_ylabel("share of kept answers right")
    right.set_xlim(0, 1)
    right.set_ylim(0, 1)
    right.set_title(f"risk-coverage (AUROC {confidence['auroc']:.3f})")
    for ax in (left, right):
        ax.grid(alpha=0.3)
    fig.suptitle(f"{report['model']['name']} / {report['protocol']} ({report['n_queries']} queries)")
    save_figure(fig, path)
    return True


def write_plot(report: dict, path: Path) -> bool:
    """Accuracy vs threshold (5°-45°), overall and per object, to a PNG; False when matplotlib is missing."""
    plt = pyplot()
    if plt is None:
        return False
    curve = report["accuracy_curve"]
    fig, ax = plt.subplots(figsize=(6, 4), dpi=100)
    ax.plot(curve["thresholds_deg"], curve["acc"], color="black", linewidth=2, label="all")
    for obj_id, acc in curve["per_object"].items():
        ax.plot(curve["thresholds_deg"], acc, linewidth=1, label=f"obj {obj_id}")
    ax.axvline(report["threshold_deg"], color="grey", linestyle=":", linewidth=1)
    ax.set_xlabel("error threshold (deg)")
    ax.set_ylabel("class-and-pose accuracy (%)")
    ax.set_ylim(0, 100)
    ax.set_title(f"{report['model']['name']} / {report['protocol']} ({report['n_queries']} queries)")
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    save_figure(fig, path)
    return True


# ------------------------------------------------------------------------------------------ CLI
