"""Read a BOP-format dataset (read-only): object meshes, ``models_info.json`` and test ground truth.

Layout (https://github.com/thodan/bop_toolkit/blob/master/docs/bop_datasets_format.md)::

    DIR/models/models_info.json, DIR/models/obj_000005.ply
    DIR/<split>/<scene:06d>/rgb/<frame:06d>.png
    DIR/<split>/<scene:06d>/scene_gt.json       {frame: [{cam_R_m2c (9, row-major), cam_t_m2c (mm), obj_id}, ...]}
    DIR/<split>/<scene:06d>/scene_gt_info.json  {frame: [{bbox_obj, bbox_visib, visib_fract, ...}, ...]} (same order)
    DIR/<split>/<scene:06d>/scene_camera.json   {frame: {cam_K (9, row-major), depth_scale, ...}}

Conventions (BOP = posebank): ``X_cam = R_m2c @ X_model + t_m2c_mm``, OpenCV camera axes, boxes
``[x, y, w, h]`` in pixels (``bbox_obj`` is the full projected silhouette, not clipped to the image).
Nothing here writes to the dataset folder.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from model_export.metrics import nearest_rotation
from service.errors import InvalidInput


@dataclass(frozen=True)
class BopInstance:
    """One annotated object instance in one test image.

    Attributes:
        scene_id, frame_id: BOP scene and image ids; ``instance_index`` is the position in scene_gt[frame].
        obj_id: BOP object id.
        R_m2c: (3, 3) float64 ground-truth object→camera rotation, projected onto SO(3) (the files' matrices
            are not quite orthonormal, which would bias geodesic errors by degrees), unless loaded
            with ``orthonormalise=False``.
        t_m2c_mm: (3,) float64 ground-truth translation in mm.
        K: (3, 3) float64 intrinsics of the full image.
        bbox_obj: (4,) float64 [x, y, w, h] full-silhouette box (may extend past the image).
        bbox_visib: (4,) float64 box of the visible part.
        visib_fract: visible fraction of the silhouette, 0..1.
        rgb_path: the image file.
    """

    scene_id: int
    frame_id: int
    instance_index: int
    obj_id: int
    R_m2c: np.ndarray
    t_m2c_mm: np.ndarray
    K: np.ndarray
    bbox_obj: np.ndarray
    bbox_visib: np.ndarray
    visib_fract: float
    rgb_path: Path

    @property
    def key(self) -> str:
        """``"scene/frame/instance"``, unique in a split."""
        return f"{self.scene_id}/{self.frame_id}/{self.instance_index}"


def load_models_info(dataset_dir: str | Path) -> dict[int, dict]:
    """``models/models_info.json`` keyed by int object id (diameter, extents, optional symmetries)."""
    path = Path(dataset_dir) / "models" / "models_info.json"
    if not path.is_file():
        raise InvalidInput(f"{path} is missing: is {dataset_dir} a BOP dataset folder?")
    return {int(k): v for k, v in json.loads(path.read_text()).items()}


def mesh_path(dataset_dir: str | Path, obj_id: int) -> Path:
    """Path of object ``obj_id``'s mesh (``models/obj_{id:06d}.ply``), which must exist."""
    path = Path(dataset_dir) / "models" / f"obj_{obj_id:06d}.ply"
    if not path.is_file():
        raise InvalidInput(f"no mesh for object {obj_id}: {path} is missing")
    return path


def _read_json(path: Path) -> dict:
    if not path.is_file():
        raise InvalidInput(f"{path} is missing")
    return json.loads(path.read_text())


def _rgb_path(scene_dir: Path, frame_id: int) -> Path:
    for ext in (".png", ".jpg"):
        path = scene_dir / "rgb" / f"{frame_id:06d}{ext}"
        if path.is_file():
            return path
    raise InvalidInput(f"no rgb image for frame {frame_id} in {scene_dir / 'rgb'}")


def load_instances(dataset_dir: str | Path, obj_ids: list[int] | None = None, min_visib: float = 0.0,
                   split: str = "test", orthonormalise: bool = True) -> list[BopInstance]:
    """Every GT instance of the listed objects with ``visib_fract >= min_visib``, sorted by scene, frame, index.

    Args:
        dataset_dir: BOP dataset root.
        obj_ids: objects to keep (None: all annotated).
        min_visib: visibility filter on ``scene_gt_info.visib_fract`` (BOP'19 uses 0.1).
        split: folder under the root holding the scenes.
        orthonormalise: project the files' rotations onto SO(3) (see :class:`BopInstance`); False keeps them as
            written, as the BOP toolkit scores against them (``bop19``).
    """
    split_dir = Path(dataset_dir) / split
    if not split_dir.is_dir():
        raise InvalidInput(f"{split_dir} is missing: is {dataset_dir} a BOP dataset folder?")
    wanted = None if obj_ids is None else set(int(i) for i in obj_ids)
    instances: list[BopInstance] = []
    for scene_dir in sorted(p for p in split_dir.iterdir() if p.is_dir()):
        scene_id = int(scene_dir.name)
        scene_gt = _read_json(scene_dir / "scene_gt.json")
        scene_info = _read_json(scene_dir / "scene_gt_info.json")
        scene_camera = _read_json(scene_dir / "scene_camera.json")
        for frame_key in sorted(scene_gt, key=int):
            gts, infos = scene_gt[frame_key], scene_info.get(frame_key)
            if infos is None or len(infos) != len(gts):
                raise InvalidInput(f"{scene_dir}: scene_gt_info[{frame_key}] does not match scene_gt")
            K = np.asarray(scene_camera[frame_key]["cam_K"], dtype=np.float64).reshape(3, 3)
            frame_id = int(frame_key)
            for index, (gt, info) in enumerate(zip(gts, infos)):
                obj_id = int(gt["obj_id"])
                if wanted is not None and obj_id not in wanted:
                    continue
                if float(info["visib_fract"]) < min_visib:
                    continue
                R_file = np.asarray(gt["cam_R_m2c"], dtype=np.float64).reshape(3, 3)
                instances.append(BopInstance(
                    scene_id=scene_id,
                    frame_id=frame_id,
                    instance_index=index,
                    obj_id=obj_id,
                    R_m2c=(nearest_rotation(R_file) if orthonormalise else R_file),
                    t_m2c_mm=np.asarray(gt["cam_t_m2c"], dtype=np.float64).reshape(3),
                    K=K,
                    bbox_obj=np.asarray(info["bbox_obj"], dtype=np.float64),
                    bbox_visib=np.asarray(info["bbox_visib"], dtype=np.float64),
                    visib_fract=float(info["visib_fract"]),
                    rgb_path=_rgb_path(scene_dir, frame_id),
                ))
    return instances


def read_rgb(path: str | Path) -> np.ndarray:
    """An image file → (H, W, 3) uint8 RGB."""
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise InvalidInput(f"cannot read image {path}")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
