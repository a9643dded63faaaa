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
import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from model_export import bop, pose_error
from model_export.eval_banks import (  # noqa: F401  (named here too: the protocols and tests use them)
    LazyRenderWorker,
    bank_cache_path,
    dataset_mesh_source,
    file_sha256,
    load_or_build_bank,
    serve_dataset_banks,
)
from model_export.eval_report import (  # noqa: F401  (named here too: the protocols and tests use them)
    ADD_RECALL_FRACTION,
    CURVE_THRESHOLDS_DEG,
    PUBLISHED_OLM_UNSEEN,
    RISK_COVERAGE_POINTS,
    _clean,
    _report,
    confidence_summary,
    engine_settings_record,
    markdown_table,
    run_fields,
    translation_summary,
    write_confidence_plot,
    write_plot,
)
from model_export.metrics import (
    DEFAULT_THRESHOLD_DEG,
    oracle_rotation_error_deg,
    oracle_viewpoint_error_deg,
    pose_view_direction,
    rotation_error_deg,
    symmetry_rotations,
    template_view_direction,
    viewpoint_error_deg,
)
from service.config import Settings
from service.engine.geometry.crop import gt_pose_crop
from service.engine.geometry.rotations import ray_alignment_rotation
from service.engine.render.templates import TemplateSpec
from service.errors import InvalidInput, PosebankError

logger = logging.getLogger(__name__)

PROTOCOLS = ("bbox", "paper")
CLI_PROTOCOLS = PROTOCOLS + ("bop19",)  # bop19 runs through model_export/bop19.py, not evaluate()
PAPER_BOX_MM = 200.0
PAPER_VIEWS = "upper-2"
PAPER_INPLANE_STEP_DEG = 360.0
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
        **run_fields(config),
        "objects": sorted(config.objects or models_info),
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
    detect: bool = False  # bop19: boxes from the engine's own detector (PoseEngine.detect), scored as 2D detection
    extra: dict = field(default_factory=dict)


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
            record[key] = round(float(record[key]), 4)  # type: ignore[arg-type]
    return record


BOX_KINDS = ("obj", "visib")  # BOP bbox_obj (the amodal silhouette box) or bbox_visib (what a detector aims at)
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

        mesh: Any = trimesh.load(bop.mesh_path(dataset, obj_id), process=False)
        vertices = np.asarray(mesh.vertices, np.float64)
        chosen = np.random.default_rng(obj_id).choice(len(vertices), min(count, len(vertices)), replace=False)
        symmetric = bool(info.get("symmetries_discrete") or info.get("symmetries_continuous"))
        return cls(vertices[np.sort(chosen)], float(info["diameter"]), symmetric)

    def add(self, R_est: np.ndarray, t_est: np.ndarray, R_gt: np.ndarray, t_gt: np.ndarray) -> float:
        """ADD (mean distance of corresponding model points) or, for a symmetric object, ADD-S (for each GT-posed
        point, the distance to the closest estimated one, averaged, as the BOP toolkit), in mm
        (``pose_error.add_or_adi``)."""
        return pose_error.add_or_adi(R_est, t_est, R_gt, t_gt, self.points_mm, self.symmetric)










# ------------------------------------------------------------------------------------------ output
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
    parser.add_argument("--detect", action="store_true",
                        help="bop19: boxes from the engine's own detector; also reports 2D detection AP and recall "
                             "and writes its detections in the BOP default-detections format")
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
                      method=args.method, detect=args.detect)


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
