"""``posebank eval``: score a feature model on a BOP dataset through the service's own engine (no torch).

Every listed object's mesh goes through the path the service uses (``load_mesh`` →
``PoseEngine.build_bank`` → ``add_bank``); banks are cached per (model hash, object, mesh bytes, spec) under
``--cache-dir`` (the engine's code is not part of the key: pass ``--rebuild-banks`` after changing how
templates are rendered or cropped). Each GT instance (``visib_fract >= --min-visib``) becomes one query, and the class is
predicted among all listed objects (top-1 template over every bank).

Protocols:
    * ``bbox`` (ours, realistic): the query is the full image with ``bbox_obj`` (optionally jittered like a
      detector) and K, so the engine crops it and returns R in the camera frame (off-axis corrected).
      Templates: the engine's default spec (full sphere with in-plane copies) unless ``--views`` /
      ``--inplane-step`` say otherwise. Error: full 3-DoF geodesic angle to GT ``cam_R_m2c``.
    * ``paper`` (method-spec §4-§5): the query is the paper's GT-pose crop (a 200 mm square at the object,
      ``crop.gt_pose_crop``), matched with ``bbox=None`` and no K against ``upper-2`` templates (301 views,
      no in-plane copies, ``metric_crop_mm=200``). Error: viewpoint angle between the predicted template's
      view direction and the GT's. The engine runs with ``crop_margin=1.0`` here, so the GT-pose crop is
      the model input as is (the templates' metric crops have no margin either).
    * ``bop19`` (the BOP Challenge's yardstick, ``model_export/bop19.py``): every ``test_targets_bop19.json``
      target with its object given, from GT ``--box`` boxes (``--jitter``) or a ``--detections`` file; writes a BOP
      results CSV next to ``--out`` and reports AR_MSSD, AR_MSPD, their mean and ADD(-S) < 0.1 d.

``bbox`` and ``paper`` report class-and-pose Acc15 (error < 15° and right class; symmetry-aware from
models_info, never "symmetric = correct"), per object and overall, class accuracy, pose Acc15 given the class, median error
(right-class queries), an accuracy-vs-threshold curve and timings. Writes ``--out`` (JSON), prints a
markdown table and writes a PNG plot next to the JSON when matplotlib is installed.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from model_export import bop, pose_error
from model_export.metrics import (
    DEFAULT_THRESHOLD_DEG,
    accuracy_curve,
    auroc,
    confusion_matrix,
    expected_calibration_error,
    kept_at_threshold,
    oracle_rotation_error_deg,
    oracle_viewpoint_error_deg,
    pose_view_direction,
    reliability_bins,
    risk_coverage,
    rotation_error_deg,
    summarise,
    symmetry_rotations,
    template_view_direction,
    viewpoint_error_deg,
)
from service.config import Settings
from service.engine.geometry.crop import gt_pose_crop
from service.engine.geometry.rotations import ray_alignment_rotation
from service.engine.match.bank import BANK_FORMAT_VERSION, CompactBank, TemplateBank, load_bank, save_bank
from service.engine.render.renderer import RENDERER_VERSION
from service.engine.render.templates import TemplateSpec
from service.errors import BankMismatch, InvalidInput, PosebankError

logger = logging.getLogger(__name__)

PROTOCOLS = ("bbox", "paper")
CLI_PROTOCOLS = PROTOCOLS + ("bop19",)  # bop19 runs through model_export/bop19.py, not evaluate()
PAPER_BOX_MM = 200.0
PAPER_VIEWS = "upper-2"
PAPER_INPLANE_STEP_DEG = 360.0
CURVE_THRESHOLDS_DEG = np.arange(5.0, 45.0 + 1e-9, 1.0)
# Published unseen-object O-LM class-and-pose Acc15 (method-spec §7): DFP (CWA) and template-pose.
PUBLISHED_OLM_UNSEEN = {"dfp_cwa": 85.9, "template_pose": 76.3}
DEFAULT_CACHE_DIR = Path("cache/banks")


# ------------------------------------------------------------------------------------------ setup
def template_spec(protocol: str, settings: Settings, views: str | None = None,
                  inplane_step_deg: float | None = None) -> TemplateSpec:
    """The template set of a protocol: ``bbox`` (and ``bop19``) = the engine's defaults, ``paper`` = upper-2, no
    in-plane, 200 mm crop."""
    if protocol in ("bbox", "bop19"):
        return TemplateSpec(views=views or settings.views,
                            inplane_step_deg=inplane_step_deg or settings.inplane_step_deg,
                            render_size=settings.render_size, crop_margin=settings.crop_margin)
    if protocol == "paper":
        return TemplateSpec(views=views or PAPER_VIEWS, inplane_step_deg=inplane_step_deg or PAPER_INPLANE_STEP_DEG,
                            render_size=settings.render_size, metric_crop_mm=PAPER_BOX_MM)
    raise InvalidInput(f"protocol must be one of {PROTOCOLS}, got {protocol!r}")


def engine_settings(protocol: str, shortlist: int | None = None, overrides: dict | None = None) -> Settings:
    """Service settings (``POSEBANK_*`` env honoured, then ``overrides``); the paper protocol feeds its crop with no
    extra margin, no box search and the templates' rotation, not one solved from correspondences (its
    ground-truth-pose crop has the templates' metric size and alignment by construction: the solve only adds
    noise there, on LM-O and on ``synthetic_eval --paper``: docs/experiments.md)."""
    chosen: dict = {}
    if protocol == "paper":
        chosen["crop_margin"] = 1.0
        chosen["search_scales"] = [1.0]
        chosen["search_shifts"] = []
        chosen["correspondence_without_k"] = False
    if shortlist is not None:
        chosen["shortlist"] = shortlist
    return Settings(**{**chosen, **(overrides or {})})


def dataset_mesh_source(dataset_dir: Path):
    """The engine's ``mesh_source`` for a BOP dataset's objects (ids as the banks are served: str(obj_id)):
    the mesh its bank was rendered from, which the render-and-compare refinement renders."""
    from service.engine.render.mesh import load_mesh

    def mesh_of(object_id: str):
        return load_mesh(bop.mesh_path(dataset_dir, int(object_id)), units="mm", name=f"obj_{int(object_id):06d}")
    return mesh_of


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
        "correspondence_rematch", "correspondence_rematch_templates", "render_refine_passes",
        "render_refine_hypotheses", "render_refine_size", "render_refine_margin", "render_refine_pixel_step",
        "render_refine_inlier_px")}


def file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def bank_cache_path(cache_dir: Path, model_hash: str, obj_id: int, mesh_sha256: str, spec: TemplateSpec) -> Path:
    """``cache_dir/<model hash[:16]>/obj_<id>-<key>.npz``, key = hash of (model, mesh bytes, spec, bank format,
    renderer version)."""
    key = json.dumps({"model": model_hash, "mesh": mesh_sha256, "spec": spec.to_dict(),
                      "bank_format": BANK_FORMAT_VERSION, "renderer": RENDERER_VERSION}, sort_keys=True)
    digest = hashlib.sha256(key.encode()).hexdigest()[:16]
    return cache_dir / model_hash[:16] / f"obj_{obj_id:06d}-{digest}.npz"


def load_or_build_bank(engine, dataset_dir: Path, obj_id: int, spec: TemplateSpec, cache_dir: Path | None,
                       worker_factory, rebuild: bool = False) -> tuple[TemplateBank | CompactBank, dict]:
    """One object's bank from the cache, or built the service's way (``load_mesh`` → ``build_bank``) and cached.

    Returns:
        (bank, info) with info = {templates, cached, load_s | build_s, render_s, embed_s, path}.
    """
    from service.engine.render.mesh import load_mesh

    path_mesh = bop.mesh_path(dataset_dir, obj_id)
    spec = TemplateSpec(**{**spec.to_dict(), "crop_size": engine.model.input_size})  # what build_bank uses
    cache_path = None
    if cache_dir is not None:
        cache_path = bank_cache_path(cache_dir, engine.model.hash, obj_id, file_sha256(path_mesh), spec)
        if cache_path.is_file() and not rebuild:
            started = time.perf_counter()
            try:
                bank = load_bank(cache_path, expected_model_hash=engine.model.hash)
            except (BankMismatch, InvalidInput) as exc:
                logger.warning("ignoring cached bank %s: %s", cache_path, exc)
            else:
                return bank, {"templates": len(bank), "cached": True, "path": str(cache_path),
                              "load_s": round(time.perf_counter() - started, 3),
                              "build_s": bank.meta.get("build_s"), "render_s": bank.meta.get("render_s"),
                              "embed_s": bank.meta.get("embed_s")}
    started = time.perf_counter()
    mesh = load_mesh(path_mesh, units="mm", name=f"obj_{obj_id:06d}")
    bank, _ = engine.build_bank(mesh, spec, worker_factory())
    build_s = round(time.perf_counter() - started, 3)
    bank.meta["build_s"] = build_s
    bank.meta["object"] = {"dataset": str(dataset_dir), "obj_id": obj_id}
    if cache_path is not None:
        save_bank(cache_path, bank)
    logger.info("object %d: %d templates built in %.1fs", obj_id, len(bank), build_s)
    return bank, {"templates": len(bank), "cached": False, "path": None if cache_path is None else str(cache_path),
                  "build_s": build_s, "render_s": bank.meta.get("render_s"), "embed_s": bank.meta.get("embed_s")}


def serve_dataset_banks(engine, dataset: Path, objects: list[int], spec: TemplateSpec, config: EvalConfig,
                        workers: LazyRenderWorker) -> dict[str, dict]:
    """Each object's bank from the cache or built (``load_or_build_bank``), served by ``engine`` under its id;
    ``workers`` is closed after. Returns each object's ``load_or_build_bank`` info."""
    banks: dict[str, dict] = {}
    try:
        for obj_id in objects:
            bank, info = load_or_build_bank(engine, dataset, obj_id, spec, config.cache_dir, workers,
                                            config.rebuild_banks)
            engine.add_bank(str(obj_id), f"obj_{obj_id:06d}", bank)
            banks[str(obj_id)] = info
    finally:
        workers.close()
    return banks


def expected_identity(config: EvalConfig) -> dict:
    """What a report of ``config`` must say about itself to be reused instead of rerun (no model loaded).

    Keys: protocol, model hash, spec, dataset (resolved), objects, min_visib, limit, jitter, seed and the
    engine's matching settings; compare with :func:`report_identity`.
    """
    manifest = json.loads((Path(config.model_dir) / "manifest.json").read_text())
    settings = engine_settings(config.protocol, config.shortlist)
    spec = template_spec(config.protocol, settings, config.views, config.inplane_step_deg)
    spec = TemplateSpec(**{**spec.to_dict(), "crop_size": int(manifest["input_size"])})
    models_info = bop.load_models_info(config.dataset)
    return {
        "protocol": config.protocol,
        "model_hash": manifest["hash"],
        "spec": spec.to_dict(),
        "dataset": str(Path(config.dataset).resolve()),
        "objects": sorted(config.objects or models_info),
        "min_visib": config.min_visib,
        "limit": config.limit,
        "jitter": config.jitter if config.protocol == "bbox" else None,
        "box": config.box if config.protocol == "bbox" else None,
        "without_k": config.without_k if config.protocol == "bbox" else None,
        "class_from": str(config.class_from) if config.class_from else None,
        "seed": config.seed,
        "engine_settings": engine_settings_record(settings),
    }


def report_identity(report: dict) -> dict:
    """The fields of a written report that :func:`expected_identity` predicts."""
    return {
        "protocol": report.get("protocol"),
        "model_hash": report.get("model", {}).get("hash"),
        "spec": report.get("spec"),
        "dataset": str(Path(report.get("dataset", "")).resolve()),
        "objects": report.get("objects"),
        "min_visib": report.get("min_visib"),
        "limit": report.get("limit"),
        "jitter": report.get("jitter"),
        "box": report.get("box", "obj" if report.get("protocol") == "bbox" else None),
        "without_k": report.get("without_k", False if report.get("protocol") == "bbox" else None),
        "class_from": report.get("class_from"),
        "seed": report.get("seed"),
        "engine_settings": report.get("engine_settings"),
    }


def select_evenly(items: list, limit: int | None) -> list:
    """At most ``limit`` items spread evenly over the list (deterministic; all when limit is None or larger)."""
    if limit is None or limit >= len(items):
        return list(items)
    if limit < 1:
        raise InvalidInput(f"limit must be >= 1, got {limit}")
    picks = np.unique(np.linspace(0, len(items) - 1, limit).round().astype(int))
    return [items[i] for i in picks]


def jitter_box(box: np.ndarray, jitter: float, rng: np.random.Generator) -> np.ndarray:
    """Detector-like noise on [x, y, w, h]: centre shift up to ``jitter``·(w, h), each side scaled by 1 ± ``jitter``."""
    box = np.asarray(box, dtype=np.float64)
    if jitter <= 0:
        return box.copy()
    x, y, w, h = box
    cx = x + w / 2 + rng.uniform(-jitter, jitter) * w
    cy = y + h / 2 + rng.uniform(-jitter, jitter) * h
    w_new = max(1.0, w * (1 + rng.uniform(-jitter, jitter)))
    h_new = max(1.0, h * (1 + rng.uniform(-jitter, jitter)))
    return np.array([cx - w_new / 2, cy - h_new / 2, w_new, h_new])


def background_box(image_size: tuple[int, int], occupied: np.ndarray, size: tuple[float, float],
                   rng: np.random.Generator, tries: int = 50) -> np.ndarray | None:
    """A [x, y, w, h] box of ``size`` (w, h) inside an image of ``image_size`` (width, height) that overlaps
    none of the ``occupied`` (K, 4) boxes; None when ``tries`` random placements all overlap one."""
    width, height = image_size
    w, h = min(size[0], width), min(size[1], height)
    occupied = np.asarray(occupied, np.float64).reshape(-1, 4)
    for _ in range(tries):
        x, y = rng.uniform(0, width - w), rng.uniform(0, height - h)
        apart = ((x + w <= occupied[:, 0]) | (occupied[:, 0] + occupied[:, 2] <= x)
                 | (y + h <= occupied[:, 1]) | (occupied[:, 1] + occupied[:, 3] <= y))
        if apart.all():
            return np.array([x, y, w, h])
    return None


# ------------------------------------------------------------------------------------------ evaluation
@dataclass
class EvalConfig:
    """What ``evaluate`` runs; see ``add_arguments`` for the meaning of each field."""

    dataset: Path
    model_dir: Path
    protocol: str = "bbox"
    objects: list[int] | None = None
    min_visib: float = 0.5
    limit: int | None = None
    jitter: float = 0.0
    box: str = "obj"
    without_k: bool = False  # bbox protocol: the engine is not given K (a client posting a crop or a box without it)
    views: str | None = None
    inplane_step_deg: float | None = None
    seed: int = 0
    cache_dir: Path | None = DEFAULT_CACHE_DIR
    rebuild_banks: bool = False
    shortlist: int | None = None
    threshold_deg: float = DEFAULT_THRESHOLD_DEG
    keep_queries: bool = True
    class_from: Path | None = None
    background_per_frame: int = 1
    detections: Path | None = None  # bop19: boxes from a BOP default-detections file instead of the GT
    method: str = "posebank"  # bop19: METHOD of the results CSV's name
    extra: dict = field(default_factory=dict)


class LazyRenderWorker:
    """Creates one RenderWorker on first use (a fully cached run never starts a GL context)."""

    def __init__(self, backend: str, worker=None):
        self.backend = backend
        self.worker = worker
        self.owned = False

    def __call__(self):
        if self.worker is None:
            from service.engine.render.renderer import RenderWorker

            self.worker = RenderWorker(backend=self.backend)
            self.owned = True
        return self.worker

    def close(self) -> None:
        if self.owned and self.worker is not None:
            self.worker.close()


def evaluate(config: EvalConfig, worker=None) -> dict:
    """Run one evaluation; returns the report dict (see the module docstring; percentages 0-100).

    Args:
        config: what to run.
        worker: an existing RenderWorker to reuse (one GL backend per process); None creates one if needed.
    """
    from service.inference.onnx_model import FeatureModel
    from service.pipeline import PoseEngine

    if config.protocol not in PROTOCOLS:
        raise InvalidInput(f"protocol must be one of {PROTOCOLS}, got {config.protocol!r}")
    if config.box not in BOX_KINDS:
        raise InvalidInput(f"box must be one of {BOX_KINDS}, got {config.box!r}")
    started = time.perf_counter()
    dataset = Path(config.dataset)
    models_info = bop.load_models_info(dataset)
    objects = sorted(config.objects or models_info)
    missing = [o for o in objects if o not in models_info]
    if missing:
        raise InvalidInput(f"objects {missing} are not in {dataset}/models/models_info.json")
    settings = engine_settings(config.protocol, config.shortlist)
    model = FeatureModel.load(config.model_dir, intra_threads=settings.ort_intra_threads,
                              inter_threads=settings.ort_inter_threads)
    engine = PoseEngine(model, settings, mesh_source=dataset_mesh_source(dataset))
    spec = template_spec(config.protocol, settings, config.views, config.inplane_step_deg)
    spec = TemplateSpec(**{**spec.to_dict(), "crop_size": model.input_size})  # what build_bank uses

    banks = serve_dataset_banks(engine, dataset, objects, spec, config, LazyRenderWorker(settings.render_backend, worker))
    engine_bank_rotations = {str(obj_id): engine.templates(str(obj_id)).R_m2c for obj_id in objects}
    banks_s = time.perf_counter() - started

    instances = select_evenly(bop.load_instances(dataset, objects, config.min_visib), config.limit)
    if not instances:
        raise InvalidInput(f"no GT instance of objects {objects} with visib_fract >= {config.min_visib} in {dataset}")
    symmetries = {o: symmetry_rotations(models_info[o]) for o in objects}
    shapes = {o: ObjectShape.from_bop(dataset, o, models_info[o]) for o in objects} if config.protocol == "bbox" else {}
    template_R = {o: engine_bank_rotations[str(o)] for o in objects}
    given_class = classes_from_report(config.class_from, instances, config.protocol) if config.class_from else {}
    rng = np.random.default_rng(config.seed)
    records = []
    image_cache: dict[Path, np.ndarray] = {}
    query_started = time.perf_counter()
    for number, inst in enumerate(instances):
        if inst.rgb_path not in image_cache:
            image_cache.clear()  # instances are sorted by frame: keep only the current image
            image_cache[inst.rgb_path] = bop.read_rgb(inst.rgb_path)
        image = image_cache[inst.rgb_path]
        records.append(_score_query(engine, inst, image, config, symmetries, rng, template_R[inst.obj_id],
                                    given_class.get(inst.key), shapes.get(inst.obj_id)))
        if (number + 1) % 100 == 0:
            logger.info("%s/%s: %d/%d queries", model.name, config.protocol, number + 1, len(instances))
    query_s = time.perf_counter() - query_started
    background = (background_answers(engine, dataset, instances, config.background_per_frame, rng,
                                     with_k=not config.without_k)
                  if config.protocol == "bbox" and config.background_per_frame > 0 else [])
    report = _report(config, model, spec, settings, objects, banks, records, banks_s, query_s)
    report["confidence"] = _clean(confidence_summary(records, background, settings.min_confidence))
    if shapes:
        report["translation"] = _clean(translation_summary(records, objects, shapes))
    report["total_s"] = round(time.perf_counter() - started, 2)
    return report


def background_answers(engine, dataset: Path, instances: list, per_frame: int,
                       rng: np.random.Generator, with_k: bool = True) -> list[dict]:
    """The engine's answers to ``per_frame`` boxes per query frame that overlap no annotated object (of any
    object, registered or not), each the size of one of the frame's query boxes: what a detector's false
    positive would get (given K, or not, as the queries). Records the confidence and score of each answer."""
    annotated: dict[tuple[int, int], list[np.ndarray]] = {}
    for inst in bop.load_instances(dataset, None, 0.0):
        annotated.setdefault((inst.scene_id, inst.frame_id), []).append(inst.bbox_obj)
    frames: dict[tuple[int, int], list] = {}
    for inst in instances:
        frames.setdefault((inst.scene_id, inst.frame_id), []).append(inst)
    out = []
    for key, frame_instances in frames.items():
        image = bop.read_rgb(frame_instances[0].rgb_path)
        height, width = image.shape[:2]
        for _ in range(per_frame):
            like = frame_instances[int(rng.integers(len(frame_instances)))]
            box = background_box((width, height), np.array(annotated[key]), tuple(like.bbox_obj[2:]), rng)
            if box is None:
                continue
            best = engine.estimate(image, bbox=box, K=like.K if with_k else None).best
            out.append({"frame": list(key), "box": np.round(box, 1).tolist(), "pred_obj": int(best.object_id),
                        "score": round(best.score, 5),
                        "confidence": None if best.confidence is None else round(best.confidence, 4)})
    return out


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


def classes_from_report(path: Path, instances: list, protocol: str) -> dict[str, int]:
    """Query key → the class another report predicted for it (``--class-from``), for every instance here."""
    report = json.loads(Path(path).read_text())
    if report.get("protocol") != protocol or not report.get("queries"):
        raise InvalidInput(f"--class-from {path}: needs a {protocol}-protocol report with per-query records")
    predicted = {q["key"]: int(q["pred_obj"]) for q in report["queries"]}
    missing = [inst.key for inst in instances if inst.key not in predicted]
    if missing:
        raise InvalidInput(f"--class-from {path}: no record for {len(missing)} of these queries (e.g. {missing[0]})")
    return predicted


def _score_query(engine, inst: bop.BopInstance, image: np.ndarray, config: EvalConfig, symmetries: dict,
                 rng: np.random.Generator, gt_object_R: np.ndarray, given_class: int | None = None,
                 shape: ObjectShape | None = None) -> dict:
    """One GT instance → the engine's top-1 answer and its error (degrees) under the protocol.

    ``given_class``: search only this object's templates (the class another model predicted).

    Also ``oracle_error_deg``: the error of the best template of the right object (what a perfect matcher
    would get from this template grid), with ``gt_object_R`` (N, 3, 3) that object's template poses.
    """
    t0 = time.perf_counter()
    sym = symmetries[inst.obj_id]
    record = {"key": inst.key, "obj_id": inst.obj_id, "visib_fract": round(inst.visib_fract, 4)}
    restrict = None if given_class is None else [str(given_class)]
    if config.protocol == "bbox":
        box = jitter_box(inst.bbox_obj if config.box == "obj" else inst.bbox_visib, config.jitter, rng)
        t1 = time.perf_counter()
        estimate = engine.estimate(image, bbox=box, K=None if config.without_k else inst.K, object_ids=restrict)
        t2 = time.perf_counter()
        best = estimate.best
        R_align = ray_alignment_rotation(inst.K, estimate.crop_centre)  # the crop the engine answered from
        # without K the answer is in the crop's frame (a camera looking through the crop's centre): turned into the
        # camera's, as a client knowing K would turn it (the same angle as against the truth turned into the crop's)
        R_answer = R_align.T @ best.R_m2c if config.without_k else best.R_m2c
        record["boxes_tried"] = estimate.boxes_tried
        record["pose_source"] = best.pose_source
        record["stage_ms"] = estimate.timing_ms
        record["error_deg"] = rotation_error_deg(R_answer, inst.R_m2c, sym)
        # Secondary: viewpoint only (in-plane ignored), both poses seen along the GT line of sight.
        record["viewpoint_error_deg"] = viewpoint_error_deg(pose_view_direction(R_answer, inst.t_m2c_mm),
                                                            pose_view_direction(inst.R_m2c, inst.t_m2c_mm), sym)
        record["oracle_error_deg"] = oracle_rotation_error_deg(R_align.T @ gt_object_R, inst.R_m2c, sym)
        if int(best.object_id) == inst.obj_id:  # the answer's template pose before refinement
            record["template_error_deg"] = rotation_error_deg(R_align.T @ gt_object_R[best.template_index],
                                                              inst.R_m2c, sym)
        if best.translation_mm is not None and shape is not None:
            t_est = np.asarray(best.translation_mm, dtype=np.float64)
            record["translation_error_mm"] = round(float(np.linalg.norm(t_est - inst.t_m2c_mm)), 2)
            record["depth_error_mm"] = round(float(t_est[2] - inst.t_m2c_mm[2]), 2)  # signed: + is too far
            if int(best.object_id) == inst.obj_id:
                record["add_mm"] = round(shape.add(best.R_m2c, t_est, inst.R_m2c, inst.t_m2c_mm), 2)
    else:
        crop = gt_pose_crop(image, inst.K, inst.R_m2c, inst.t_m2c_mm, engine.model.input_size, PAPER_BOX_MM)
        t1 = time.perf_counter()
        estimate = engine.estimate(crop, bbox=None, K=None, object_ids=restrict)
        t2 = time.perf_counter()
        best = estimate.best
        record["pose_source"] = best.pose_source
        view_gt = pose_view_direction(inst.R_m2c, inst.t_m2c_mm)
        record["error_deg"] = viewpoint_error_deg(template_view_direction(best.R_m2c), view_gt, sym)
        record["oracle_error_deg"] = oracle_viewpoint_error_deg(-gt_object_R[:, 2, :], view_gt, sym)
        if int(best.object_id) == inst.obj_id:
            record["template_error_deg"] = viewpoint_error_deg(template_view_direction(gt_object_R[best.template_index]),
                                                               view_gt, sym)
    record.update(pred_obj=int(best.object_id), score=round(best.score, 5), template=best.template_index,
                  confidence=None if best.confidence is None else round(best.confidence, 4),
                  evidence=np.round(best.evidence, 5).tolist(),
                  R_m2c=np.round(best.R_m2c, 4).ravel().tolist(),  # the report keeps 4 decimals
                  prep_ms=round((t1 - t0) * 1e3, 3), engine_ms=round((t2 - t1) * 1e3, 3),
                  engine_timing_ms=estimate.timing_ms)
    for key in ("error_deg", "viewpoint_error_deg", "oracle_error_deg", "template_error_deg"):
        if key in record:
            record[key] = round(float(record[key]), 4)
    return record


BOX_KINDS = ("obj", "visib")  # BOP bbox_obj (the amodal silhouette box) or bbox_visib (what a detector aims at)
ADD_RECALL_FRACTION = 0.1  # ADD(-S) below this fraction of the diameter counts as correct (BOP's ADD-0.1d)
ADD_POINTS = 1000  # model points sampled for ADD(-S)


@dataclass(frozen=True)
class ObjectShape:
    """What the translation metrics need of an object: sampled model points (mm), diameter, symmetry."""

    points_mm: np.ndarray
    diameter_mm: float
    symmetric: bool

    @classmethod
    def from_bop(cls, dataset: Path, obj_id: int, info: dict, count: int = ADD_POINTS) -> ObjectShape:
        import trimesh

        vertices = np.asarray(trimesh.load(bop.mesh_path(dataset, obj_id), process=False).vertices, np.float64)
        chosen = np.random.default_rng(obj_id).choice(len(vertices), min(count, len(vertices)), replace=False)
        symmetric = bool(info.get("symmetries_discrete") or info.get("symmetries_continuous"))
        return cls(vertices[np.sort(chosen)], float(info["diameter"]), symmetric)

    def add(self, R_est: np.ndarray, t_est: np.ndarray, R_gt: np.ndarray, t_gt: np.ndarray) -> float:
        """ADD (mean distance of corresponding model points) or, for a symmetric object, ADD-S (for each GT-posed
        point, the distance to the closest estimated one, averaged, as the BOP toolkit), in mm
        (``pose_error.add_or_adi``)."""
        return pose_error.add_or_adi(R_est, t_est, R_gt, t_gt, self.points_mm, self.symmetric)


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
        "dataset": str(Path(config.dataset).resolve()),
        "objects": objects,
        "min_visib": config.min_visib,
        "limit": config.limit,
        "jitter": config.jitter if config.protocol == "bbox" else None,
        "box": config.box if config.protocol == "bbox" else None,
        "without_k": config.without_k if config.protocol == "bbox" else None,
        "class_from": str(config.class_from) if config.class_from else None,
        "seed": config.seed,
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


# ------------------------------------------------------------------------------------------ output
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
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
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
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return True


def write_plot(report: dict, path: Path) -> bool:
    """Accuracy vs threshold (5°-45°), overall and per object, to a PNG; False when matplotlib is missing."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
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
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return True


# ------------------------------------------------------------------------------------------ CLI
def parse_objects(text: str | None) -> list[int] | None:
    if text is None or text.strip() == "":
        return None
    try:
        return sorted({int(t) for t in text.split(",") if t.strip()})
    except ValueError:
        raise argparse.ArgumentTypeError(f"--objects must be comma-separated ids like 1,5,6,8, got {text!r}") from None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--dataset", type=Path, required=True, help="BOP dataset root (models/, test/)")
    parser.add_argument("--objects", type=parse_objects, default=None, help="object ids, e.g. 1,5,6,8 (default: all)")
    parser.add_argument("--model", type=Path, required=True, help="feature model folder (manifest.json)")
    parser.add_argument("--protocol", choices=CLI_PROTOCOLS, default="bbox",
                        help="bbox: bbox_obj crops, full-sphere templates, 3-DoF error; "
                             "paper: GT-pose crop, upper-2 templates, viewpoint error; "
                             "bop19: the dataset's BOP19 targets, object given, BOP results CSV, AR_MSSD/AR_MSPD")
    parser.add_argument("--min-visib", type=float, default=0.5,
                        help="keep GT instances with visib_fract >= this (bop19: its targets' 0.1, always)")
    parser.add_argument("--limit", type=int, default=None,
                        help="at most N queries (bop19: targets), spread evenly (first pass)")
    parser.add_argument("--jitter", type=float, default=0.0,
                        help="bbox protocol: detector-like box noise, centre shift and size change up to this "
                             "fraction of the box (seeded)")
    parser.add_argument("--box", choices=BOX_KINDS, default="obj",
                        help="bbox protocol: the GT box the crop starts from, BOP bbox_obj (the whole silhouette, "
                             "default) or bbox_visib (its visible part, what a detector reports); the detector "
                             "protocol is --box visib --jitter 0.1")
    parser.add_argument("--without-k", action="store_true",
                        help="bbox protocol: the engine is not given K, as from a client that posts a crop or has no "
                             "intrinsics; the answer (in the crop's frame) is judged turned into the camera's")
    parser.add_argument("--views", default=None, help="template views, upper-L | full-L (default: the protocol's)")
    parser.add_argument("--inplane-step", type=float, default=None,
                        help="in-plane copies every this many degrees (default: the protocol's; 360 = none)")
    parser.add_argument("--shortlist", type=int, default=None,
                        help="engine stage-1 shortlist (default: the service setting; 0 = score every template)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--cache-dir", type=Path, default=DEFAULT_CACHE_DIR, help="bank cache (default cache/banks)")
    parser.add_argument("--no-cache", action="store_true", help="neither read nor write cached banks")
    parser.add_argument("--rebuild-banks", action="store_true", help="rebuild banks even when cached")
    parser.add_argument("--no-queries", action="store_true", help="leave per-query records out of the report")
    parser.add_argument("--plot", type=Path, default=None, help="PNG plot path (default: the report path with .png)")
    parser.add_argument("--class-from", type=Path, default=None, metavar="REPORT",
                        help="take each query's class from this earlier report (another model's predictions, same "
                             "protocol and queries) and estimate only the pose among that object's templates")
    parser.add_argument("--background-per-frame", type=int, default=1,
                        help="bbox protocol: boxes per query frame that overlap no object, to measure how often "
                             "the confidence threshold accepts one (0 = none)")
    parser.add_argument("--detections", type=Path, default=None, metavar="FILE",
                        help="bop19: boxes from this BOP default-detections JSON (the inst_count best-scored of the "
                             "target's object in its image) instead of the GT boxes")
    parser.add_argument("--method", default="posebank",
                        help="bop19: METHOD in the results CSV's name METHOD_DATASET-test.csv (no underscore)")
    parser.add_argument("--out", type=Path, required=True,
                        help="report.json path (bop19: the results CSV is written next to it)")


def config_from_args(args: argparse.Namespace) -> EvalConfig:
    return EvalConfig(dataset=args.dataset, model_dir=args.model, protocol=args.protocol, objects=args.objects,
                      min_visib=args.min_visib, limit=args.limit, jitter=args.jitter, box=args.box,
                      without_k=args.without_k, views=args.views,
                      inplane_step_deg=args.inplane_step, seed=args.seed,
                      cache_dir=None if args.no_cache else args.cache_dir, rebuild_banks=args.rebuild_banks,
                      shortlist=args.shortlist, keep_queries=not args.no_queries, class_from=args.class_from,
                      background_per_frame=args.background_per_frame, detections=args.detections,
                      method=args.method)


def write_outputs(report: dict, out: Path, plot: Path | None = None) -> Path | None:
    """Write the JSON report and its plot; returns the plot path, or None when matplotlib is missing."""
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=1))
    plot_path = plot or out.with_suffix(".png")
    write_confidence_plot(report, plot_path.with_name(plot_path.stem + "-confidence.png"))
    return plot_path if write_plot(report, plot_path) else None


def main(args: argparse.Namespace) -> int:
    if args.protocol == "bop19":
        return _main_bop19(args)
    try:
        report = evaluate(config_from_args(args))
    except PosebankError as exc:
        print(f"posebank eval: {exc.message}")
        return 2
    plot_path = write_outputs(report, args.out, args.plot)
    print(markdown_table(report))
    print(f"\nwrote {args.out}" + (f" and {plot_path}" if plot_path else
                                    " (no plot: matplotlib is not installed; it comes with the train extra)"))
    return 0


def _main_bop19(args: argparse.Namespace) -> int:
    from model_export import bop19

    try:
        report, rows = bop19.evaluate_bop19(config_from_args(args))
    except PosebankError as exc:
        print(f"posebank eval: {exc.message}")
        return 2
    csv_path, plot_path = bop19.write_outputs(report, rows, args.out, args.plot)
    print(bop19.markdown_table(report))
    print(f"\nwrote {args.out}, {csv_path}" + (f" and {plot_path}" if plot_path else
                                               " (no plot: matplotlib is not installed; it comes with the train extra)"))
    return 0
