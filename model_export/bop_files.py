"""The BOP files the BOP19 yardstick reads and writes: the targets, the ground truth of the target images, the
meshes' vertices, a default-detections file, and a results CSV (formats: ../shared/docs/bop-yardstick.md and
bop_toolkit's docs/bop_datasets_format.md). ``bop19.py`` runs and scores the protocol over them."""

from __future__ import annotations

import json
import logging
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from model_export import bop, pose_error
from model_export.evaluate import jitter_box, select_evenly
from service.errors import InvalidInput

logger = logging.getLogger(__name__)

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
