"""Template sets: which views to render, how, and how each render becomes model-sized crops.

Every view is rendered once with the object origin on the optical axis, so the principal point is the
image centre; in-plane copies are then exact image rotations about that centre (a camera roll), which is
far cheaper than rendering them. A copy rotated counter-clockwise by ``a`` shows ``rot_z_deg(-a) @ R_view``.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import asdict, dataclass

import cv2
import numpy as np

from service.engine.geometry.crop import mask_bbox, square_crop
from service.engine.geometry.viewpoints import inplane_angles, parse_views, view_directions, view_rotations
from service.engine.pose.correspondence import cell_depths
from service.errors import InvalidInput


@dataclass(frozen=True)
class TemplateSpec:
    """How to make an object's templates.

    Attributes:
        views: viewpoint set, ``"upper-L"`` or ``"full-L"`` (icosphere level L; 2 → 301 / 642 views).
        inplane_step_deg: in-plane copies every this many degrees (360 → none).
        render_size: square render side in pixels (before cropping).
        crop_size: model input size; set from the feature model.
        crop_margin: crop side as a multiple of the silhouette box's longer side (same as queries).
        distance_factor: camera distance as a multiple of the object diameter.
        fill: fraction of the render the object diameter spans, leaving room for rotated copies.
        metric_crop_mm: None for silhouette-box crops (queries come from boxes: the product). A size in mm
            gives the paper's GT-pose crop instead (method-spec §5): a square of that metric size at the
            object's depth, centred on its origin; used by the ``paper`` evaluation protocol only.
    """

    views: str = "full-1"
    inplane_step_deg: float = 20.0
    render_size: int = 320
    crop_size: int = 224
    crop_margin: float = 1.1
    distance_factor: float = 4.0
    fill: float = 0.6
    metric_crop_mm: float | None = None

    def __post_init__(self) -> None:
        parse_views(self.views)
        inplane_angles(self.inplane_step_deg)
        if not 0.1 <= self.fill <= 0.9:
            raise InvalidInput(f"fill must be in [0.1, 0.9], got {self.fill}")
        if self.distance_factor < 1.0:
            raise InvalidInput(f"distance_factor must be >= 1 (camera outside the object), got {self.distance_factor}")

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class RenderSetup:
    """Camera of every view: R_m2c (V, 3, 3), the origin at ``distance_mm`` on the axis, intrinsics K."""

    R_m2c: np.ndarray
    distance_mm: float
    K: np.ndarray
    size: int

    @property
    def focal_px(self) -> float:
        return float(self.K[0, 0])

    @property
    def principal_point(self) -> np.ndarray:
        return self.K[:2, 2].copy()


def render_setup(spec: TemplateSpec, diameter_mm: float) -> RenderSetup:
    """Views and camera for an object of ``diameter_mm``."""
    hemisphere, level = parse_views(spec.views)
    R_views = view_rotations(view_directions(level, hemisphere))
    distance = spec.distance_factor * diameter_mm
    focal = spec.fill * spec.render_size * distance / diameter_mm
    centre = spec.render_size / 2
    K = np.array([[focal, 0.0, centre], [0.0, focal, centre], [0.0, 0.0, 1.0]])
    return RenderSetup(R_views, float(distance), K, spec.render_size)


def rotate_about(image: np.ndarray, centre: np.ndarray, angle_deg: float, nearest: bool = False) -> np.ndarray:
    """Rotate counter-clockwise (as displayed) by ``angle_deg`` about ``centre``; outside stays zero."""
    if angle_deg == 0:
        return image
    M = cv2.getRotationMatrix2D((float(centre[0]), float(centre[1])), float(angle_deg), 1.0)
    flags = cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR
    src = image.view(np.uint8) if image.dtype == bool else image
    out = cv2.warpAffine(src, M, (image.shape[1], image.shape[0]), flags=flags, borderValue=0)
    return out.astype(bool) if image.dtype == bool else out


@dataclass
class ViewCrops:
    """The in-plane copies of one view: crops (K, S, S, 3) uint8, crop masks (K, S, S) bool,
    angles (K,) degrees, silhouette boxes (K, 4) and crop squares (K, 3) (x0, y0, side) in render pixels, and,
    when the render's depth and the descriptor grid were given, each crop's cell depths (K, rows, cols) in mm
    (``correspondence.cell_depths``)."""

    crops: np.ndarray
    masks: np.ndarray
    angles: np.ndarray
    boxes: np.ndarray
    squares: np.ndarray
    depths: np.ndarray | None = None


def inplane_crops(rgb: np.ndarray, mask: np.ndarray, principal_point: np.ndarray, angles_deg: np.ndarray,
                  crop_size: int, crop_margin: float, fixed_side_px: float | None = None,
                  depth: np.ndarray | None = None, grid: tuple[int, int] | None = None) -> ViewCrops:
    """Cut each in-plane copy of one render with the same crop function queries use.

    With ``fixed_side_px`` the crop is that square around the principal point (the GT-pose crop of a
    template, whose origin is on the axis) instead of the silhouette box times the margin. With ``depth`` (the
    render's, mm) and ``grid``, each copy's cell depths are read too.
    """
    crops, masks, boxes, squares, depths = [], [], [], [], []
    for angle in angles_deg:
        rotated_rgb = rotate_about(rgb, principal_point, angle)
        rotated_mask = rotate_about(mask, principal_point, angle, nearest=True)
        box = mask_bbox(rotated_mask)
        crop_box, margin = box, crop_margin
        if fixed_side_px is not None:
            crop_box = np.array([*(principal_point - fixed_side_px / 2), fixed_side_px, fixed_side_px])
            margin = 1.0
        crop, square = square_crop(rotated_rgb, crop_box, crop_size, margin)
        crop_mask, _ = square_crop(rotated_mask, crop_box, crop_size, margin)
        if depth is not None and grid is not None:
            rotated_depth = rotate_about(depth, principal_point, angle, nearest=True)
            depths.append(cell_depths(rotated_depth, square.x0, square.y0, square.side, grid))
        crops.append(crop)
        masks.append(crop_mask)
        boxes.append(box)
        squares.append((square.x0, square.y0, square.side))
    return ViewCrops(np.stack(crops), np.stack(masks), np.asarray(angles_deg, np.float32), np.stack(boxes),
                     np.asarray(squares, np.float64), np.stack(depths) if depths else None)


def iter_template_crops(renders: list, setup: RenderSetup, spec: TemplateSpec,
                        first_view: int = 0, grid: tuple[int, int] | None = None) -> Iterator[tuple[int, ViewCrops]]:
    """Yield (view index, its in-plane crops) for every render; a view with an empty silhouette fails loudly.
    ``renders`` are views ``first_view``, ``first_view + 1``, … of the set (a chunk of it); with the descriptor
    ``grid`` the crops' cell depths are read from the renders' depth as well."""
    angles = inplane_angles(spec.inplane_step_deg)
    fixed_side = None
    if spec.metric_crop_mm is not None:
        fixed_side = setup.focal_px * spec.metric_crop_mm / setup.distance_mm
    for view, render in enumerate(renders, start=first_view):
        if not render.mask.any():
            raise InvalidInput(f"view {view} rendered an empty silhouette; is the mesh degenerate?")
        yield view, inplane_crops(render.rgb, render.mask, setup.principal_point, angles,
                                  spec.crop_size, spec.crop_margin, fixed_side, render.depth, grid)
