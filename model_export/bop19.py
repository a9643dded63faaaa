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
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from model_export import bop, pose_error
from model_export.evaluate import (
    EvalConfig,
    LazyRenderWorker,
    _clean,
    dataset_mesh_source,
    engine_settings,
    engine_settings_record,
    jitter_box,
    select_evenly,
    serve_dataset_banks,
    template_spec,
)
from service.engine.render.templates import TemplateSpec
from service.errors import InvalidInput, PosebankError

logger = logging.getLogger(__name__)

PROTOCOL = "bop19"
TARGETS_FILE = "test_targets_bop19.json"
CSV_HEADER = "scene_id,im_id,obj_id,score,R,t,time"
DEFAULT_METHOD = "posebank"
MIN_VISIB = 0.1  # BOP19: the GT instances at least 10 % visible are the targets (test_targets_bop19.json)
SPLIT = "test"

TargetKey = tuple[int, int, int]  # (scene_id, im_id, obj_id)
ImageKey = tuple[int, int]  # (scene_id, im_id)


# ------------------------------------------------------------------------------------------ inputs
@dataclass(frozen=True)
class ObjectModel:
    """What the BOP errors need of one object: every mesh vertex (mm), the diameter, the symmetry set."""

    obj_id: int
    points_mm: np.ndarray
    diameter_mm: float
    symmetries: list
    symmetric: bool


def models_dir(dataset: Path) -> Path:
    """``models_eval/`` when the dataset has it (BOP evaluates with those resampled meshes), else ``models/``."""
    evaluation = Path(dataset) / "models_eval"
    return evaluation if evaluation.is_dir() else Path(dataset) / "models"


def load_object_models(dataset: Path, obj_ids: Iterable[int]) -> dict[int, ObjectModel]:
    """The vertices (all of them, as ``bop_toolkit``'s ``load_ply`` points), diameter and symmetry transformations
    of each object, from :func:`models_dir` (its ``models_info.json`` if it has one, else ``models/``')."""
    import trimesh

    folder = models_dir(dataset)
    info_path = folder / "models_info.json"
    infos = ({int(k): v for k, v in json.loads(info_path.read_text()).items()} if info_path.is_file()
             else bop.load_models_info(dataset))
    out = {}
    for obj_id in obj_ids:
        mesh_path = folder / f"obj_{obj_id:06d}.ply"
        if not mesh_path.is_file():
            raise InvalidInput(f"no mesh for object {obj_id}: {mesh_path} is missing")
        if obj_id not in infos:
            raise InvalidInput(f"object {obj_id} is not in {folder}/models_info.json")
        info = infos[obj_id]
        vertices = np.asarray(trimesh.load_mesh(mesh_path, process=False).vertices, np.float64)
        out[obj_id] = ObjectModel(obj_id, vertices, float(info["diameter"]), pose_error.symmetry_transformations(info),
                                  pose_error.is_symmetric(info))
    return out


def load_targets(dataset: Path, objects: Sequence[int] | None = None, limit: int | None = None) -> list[dict]:
    """The BOP19 targets ``{scene_id, im_id, obj_id, inst_count}`` of the listed objects (None: all), at most
    ``limit`` of them spread evenly over the file's order (``evaluate.select_evenly``)."""
    path = Path(dataset) / TARGETS_FILE
    if not path.is_file():
        raise InvalidInput(f"{path} is missing: the bop19 protocol needs the dataset's BOP19 targets")
    wanted = None if objects is None else {int(o) for o in objects}
    targets = [{key: int(t[key]) for key in ("scene_id", "im_id", "obj_id", "inst_count")}
               for t in json.loads(path.read_text()) if wanted is None or int(t["obj_id"]) in wanted]
    return select_evenly(targets, limit)


def load_ground_truth(dataset: Path, targets: Sequence[dict]) -> dict[ImageKey, list[bop.BopInstance]]:
    """Every GT instance (any object, any visibility) of each target image, in ``scene_gt`` order, with the
    rotations as the files write them (the BOP toolkit scores against those, not their SO(3) projection)."""
    images = {(t["scene_id"], t["im_id"]) for t in targets}
    out: dict[ImageKey, list[bop.BopInstance]] = {key: [] for key in images}
    for inst in bop.load_instances(dataset, None, 0.0, split=SPLIT, orthonormalise=False):
        if (inst.scene_id, inst.frame_id) in out:
            out[(inst.scene_id, inst.frame_id)].append(inst)
    missing = [key for key, insts in out.items() if not insts]
    if missing:
        raise InvalidInput(f"no ground truth for target images {missing[:3]} in {dataset}/{SPLIT}")
    return out


def valid_ground_truth(instances: Sequence[bop.BopInstance], targets: Sequence[dict]) -> dict[int, bool]:
    """Which GT instances of one image are targets, by ``instance_index``: for each target object, its
    ``inst_count`` most visible instances (``eval_calc_scores.py`` with ``visib_gt_min = -1``, BOP19's setting)."""
    to_add = {t["obj_id"]: t["inst_count"] for t in targets}
    valid = {}
    for inst in sorted(instances, key=lambda i: i.visib_fract, reverse=True):  # stable: file order on ties
        if to_add.get(inst.obj_id, 0) > 0:
            valid[inst.instance_index] = True
            to_add[inst.obj_id] -= 1
        else:
            valid[inst.instance_index] = False
    return valid


def image_width(dataset: Path, instance: bop.BopInstance, cache: dict | None = None) -> int:
    """The image's width in pixels: the dataset's ``camera.json`` ``width`` when given, else the image file's."""
    cache = {} if cache is None else cache
    if "camera" not in cache:
        camera = Path(dataset) / "camera.json"
        cache["camera"] = json.loads(camera.read_text()).get("width") if camera.is_file() else None
    if cache["camera"]:
        return int(cache["camera"])
    if instance.rgb_path not in cache:
        cache[instance.rgb_path] = int(bop.read_rgb(instance.rgb_path).shape[1])
    return cache[instance.rgb_path]


def load_detections(path: Path) -> list[dict]:
    """A BOP default-detections file (JSON list of ``{scene_id, image_id, category_id, bbox, score, time}``)."""
    data = json.loads(Path(path).read_text())
    if not isinstance(data, list):
        raise InvalidInput(f"{path}: a BOP detections file is a JSON list, got {type(data).__name__}")
    try:
        return [{"scene_id": int(d["scene_id"]), "image_id": int(d["image_id"]), "category_id": int(d["category_id"]),
                 "bbox": [float(v) for v in d["bbox"]], "score": float(d["score"]),
                 "time": float(d.get("time", -1.0))} for d in data]
    except (KeyError, TypeError, ValueError) as exc:
        raise InvalidInput(f"{path}: not in the BOP detections format ({exc})") from None


def detection_boxes(detections: Sequence[dict], targets: Sequence[dict]) -> dict[TargetKey, list[dict]]:
    """For each target, the ``inst_count`` best-scored detections of its object (``category_id``) in its image,
    best first (ties in file order), each ``{"box": (4,), "score"}``; a target without one gets an empty list."""
    by_target: dict[TargetKey, list[dict]] = {}
    for det in detections:
        by_target.setdefault((det["scene_id"], det["image_id"], det["category_id"]), []).append(det)
    out = {}
    for t in targets:
        key = (t["scene_id"], t["im_id"], t["obj_id"])
        chosen = sorted(by_target.get(key, []), key=lambda d: d["score"], reverse=True)[:t["inst_count"]]
        out[key] = [{"box": np.asarray(d["bbox"], np.float64), "score": d["score"]} for d in chosen]
    return out


def detection_times(detections: Sequence[dict]) -> dict[ImageKey, float]:
    """Seconds the detector took per image (the files repeat one ``time`` on each of an image's detections);
    images whose time is missing or negative are left out."""
    out: dict[ImageKey, float] = {}
    for det in detections:
        if det["time"] >= 0:
            key = (det["scene_id"], det["image_id"])
            out[key] = max(out.get(key, 0.0), det["time"])
    return out


def gt_boxes(ground_truth: dict[ImageKey, list[bop.BopInstance]], targets: Sequence[dict], box: str = "visib",
             jitter: float = 0.0, rng: np.random.Generator | None = None) -> dict[TargetKey, list[dict]]:
    """For each target, one box per GT instance that is a target: ``bbox_visib`` (``box="visib"``) or ``bbox_obj``
    (``"obj"``) of the ``inst_count`` most visible instances of its object (:func:`valid_ground_truth`, the ones
    the scoring counts), jittered with ``evaluate.jitter_box`` (drawn in target order, then ``scene_gt`` order).

    On BOP19 targets these are the instances at least 10 % visible, except where the targets file and
    ``scene_gt_info`` disagree (an instance cut by the image border that one visibility computation puts above
    10 % and the other below): it is then still a target, and gets its box.
    """
    if box not in ("visib", "obj"):
        raise InvalidInput(f"box must be visib or obj, got {box!r}")
    rng = np.random.default_rng(0) if rng is None else rng
    by_image: dict[ImageKey, list[dict]] = {}
    for t in targets:
        by_image.setdefault((t["scene_id"], t["im_id"]), []).append(t)
    valid = {key: valid_ground_truth(ground_truth[key], image_targets) for key, image_targets in by_image.items()}
    out = {}
    for t in targets:
        key = (t["scene_id"], t["im_id"])
        instances = [i for i in ground_truth[key] if i.obj_id == t["obj_id"] and valid[key][i.instance_index]]
        out[(t["scene_id"], t["im_id"], t["obj_id"])] = [
            {"box": jitter_box(i.bbox_visib if box == "visib" else i.bbox_obj, jitter, rng), "score": None}
            for i in instances]
    return out


# ------------------------------------------------------------------------------------------ results CSV
@dataclass
class ResultRow:
    """One estimate of a BOP results CSV: ``R`` (3, 3) object to camera, ``t`` (3,) mm, ``time`` seconds of the
    whole image (-1: unknown)."""

    scene_id: int
    im_id: int
    obj_id: int
    score: float
    R: np.ndarray
    t: np.ndarray
    time: float = -1.0


def results_filename(method: str, dataset_name: str, split: str = SPLIT) -> str:
    """``METHOD_DATASET-SPLIT.csv``; BOP parses the name at ``_`` and ``-``, so neither name may hold ``_``."""
    if not method or "_" in method:
        raise InvalidInput(f"the method name must be non-empty and have no underscore, got {method!r}")
    if not dataset_name or "_" in dataset_name or "-" in dataset_name:
        raise InvalidInput(f"the dataset name must be non-empty and have no '_' or '-', got {dataset_name!r}")
    return f"{method}_{dataset_name}-{split}.csv"


def dataset_name(dataset: Path) -> str:
    """The BOP name of a dataset folder: its name up to the first ``_`` or ``-``, lower case (``lmo_bop`` -> ``lmo``)."""
    return Path(dataset).resolve().name.split("_")[0].split("-")[0].lower()


def _number(value: float) -> str:
    return repr(float(value))  # shortest text that reads back to the same float


def write_results_csv(path: Path, rows: Sequence[ResultRow]) -> Path:
    """The rows as a BOP19 results CSV (header ``scene_id,im_id,obj_id,score,R,t,time``; R row-major, 9 numbers, and
    t, 3 numbers in mm, space-separated). Raises when an image's rows disagree on ``time`` (BOP requires one)."""
    times: dict[ImageKey, float] = {}
    for row in rows:
        key = (row.scene_id, row.im_id)
        if abs(times.setdefault(key, row.time) - row.time) > 1e-9:
            raise InvalidInput(f"image {key}: its rows have different times ({times[key]} and {row.time})")
    lines = [CSV_HEADER]
    for row in rows:
        lines.append(",".join([str(int(row.scene_id)), str(int(row.im_id)), str(int(row.obj_id)), _number(row.score),
                               " ".join(_number(v) for v in np.asarray(row.R, np.float64).reshape(9)),
                               " ".join(_number(v) for v in np.asarray(row.t, np.float64).reshape(3)),
                               _number(row.time)]))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")
    return path


def read_results_csv(path: Path) -> list[ResultRow]:
    """A BOP19 results CSV back into rows (as ``bop_toolkit``'s ``load_bop_results``: an optional header line, 7
    comma-separated fields a line); raises when an image's rows differ in ``time`` by more than 1 ms, as
    ``check_consistent_timings`` does."""
    rows = []
    for number, line in enumerate(Path(path).read_text().splitlines(), start=1):
        if not line.strip() or (number == 1 and CSV_HEADER in line):
            continue
        fields = line.split(",")
        if len(fields) != 7:
            raise InvalidInput(f"{path}:{number}: a line has 7 comma-separated fields, this one {len(fields)}")
        try:
            R = np.array([float(v) for v in fields[4].split()], np.float64)
            t = np.array([float(v) for v in fields[5].split()], np.float64)
            if R.size != 9 or t.size != 3:
                raise ValueError(f"R has {R.size} numbers and t {t.size} (9 and 3 expected)")
            rows.append(ResultRow(int(fields[0]), int(fields[1]), int(fields[2]), float(fields[3]), R.reshape(3, 3),
                                  t, float(fields[6])))
        except ValueError as exc:
            raise InvalidInput(f"{path}:{number}: {exc}") from None
    times: dict[ImageKey, float] = {}
    for row in rows:
        if row.time < 0:
            continue
        key = (row.scene_id, row.im_id)
        if abs(times.setdefault(key, row.time) - row.time) > 0.001:
            raise InvalidInput(f"{path}: the rows of scene {key[0]} image {key[1]} have different times")
    return rows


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

    if config.detections is not None:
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
        "box": None if config.detections is not None else config.box,
        "jitter": None if config.detections is not None else config.jitter,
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
                              + (" plus the detector's time for it" if config.detections is not None else "")
                              + "; image decoding excluded"),
        },
    }
    if config.keep_queries:
        ran = {(r["scene_id"], r["im_id"], r["obj_id"]): r for r in records}
        report["targets"] = [{**t, **{k: ran[(t["scene_id"], t["im_id"], t["obj_id"])][k]
                                      for k in ("boxes", "engine_ms", "pose_sources", "failures")}}
                             for t in scores["targets"]]
    report.update(config.extra)
    report["total_s"] = round(time.perf_counter() - started, 2)
    return _clean(report), rows


# ------------------------------------------------------------------------------------------ output
def _fmt(value, digits: int = 3) -> str:
    return "–" if value is None else f"{value:.{digits}f}"


def markdown_table(report: dict) -> str:
    """Per-object and overall BOP19 figures of one report as a markdown table, then timing and pose sources."""
    boxes = (f"detections `{Path(report['detections']).name}`" if report.get("detections") else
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
    return "\n".join(lines)


def write_plot(report: dict, path: Path) -> bool:
    """Recall vs threshold, MSSD (fraction of the diameter) and MSPD (px at 640 wide), overall and per object, to a
    PNG; False when matplotlib is missing."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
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
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return True


def write_outputs(report: dict, rows: Sequence[ResultRow], out: Path, plot: Path | None = None,
                  ) -> tuple[Path, Path | None]:
    """The results CSV next to ``out`` (``report["csv_name"]``), then the JSON report (with the CSV's path and
    sha256) and the plot (``plot`` or ``out`` with ``.png``); returns (CSV path, plot path or None)."""
    out = Path(out)
    csv_path = write_results_csv(out.parent / report["csv_name"], rows)
    report["csv"] = str(csv_path)
    report["csv_sha256"] = _file_sha256(csv_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=1))
    plot_path = plot or out.with_suffix(".png")
    return csv_path, (plot_path if write_plot(report, plot_path) else None)
