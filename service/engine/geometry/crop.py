"""Crops: one function for queries and templates, plus the paper's GT-pose crop for evaluation only.

Boxes are ``[x, y, w, h]`` in pixels, origin top-left. A crop is a square of side ``margin · max(w, h)``
centred on the box; parts outside the image are zero-padded (never clipped, which would distort it).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import ArrayLike

from service.engine.checks import check_shape
from service.errors import InvalidBBox, InvalidInput


@dataclass(frozen=True)
class CropBox:
    """Integer square region of the source image that became the crop.

    Attributes:
        x0, y0: top-left corner in source pixels (may be negative: padded).
        side: side length in source pixels.
        size: side length of the output crop in pixels.
    """

    x0: int
    y0: int
    side: int
    size: int

    @property
    def centre(self) -> np.ndarray:
        """(2,) centre (u, v) of the square in source pixels."""
        return np.array([self.x0 + self.side / 2, self.y0 + self.side / 2])


MAX_BBOX_SCALE = 4.0  # a box may hang over the image border (the crop pads) but not dwarf the image


def validate_box(box: ArrayLike, image_shape: tuple[int, ...] | None = None) -> np.ndarray:
    """The rules of a box [x, y, w, h]: 4 finite numbers, w and h >= 1 pixel, and, when the image's shape is
    given, overlapping the image and at most ``MAX_BBOX_SCALE`` times its size. Returns (4,) float64; raises
    InvalidBBox. Every box a request or a caller gives goes through here (the request parser and
    ``PoseEngine.estimate`` call it)."""
    box = np.asarray(box, dtype=np.float64).reshape(-1)
    if box.shape != (4,) or not np.all(np.isfinite(box)):
        raise InvalidBBox(f"bbox must be 4 finite numbers [x, y, w, h], got {box.tolist()}")
    if box[2] < 1 or box[3] < 1:
        raise InvalidBBox(f"bbox width and height must be at least 1 pixel, got w={box[2]:g}, h={box[3]:g}")
    if image_shape is not None:
        height, width = image_shape[:2]
        if box[2] > MAX_BBOX_SCALE * width or box[3] > MAX_BBOX_SCALE * height:
            raise InvalidBBox(f"bbox {box[2]:g}×{box[3]:g} is far larger than the {width}×{height} image "
                              f"(at most {MAX_BBOX_SCALE:g}× its width and height)")
        if box[0] >= width or box[1] >= height or box[0] + box[2] <= 0 or box[1] + box[3] <= 0:
            raise InvalidBBox(f"bbox {box.tolist()} lies entirely outside the {width}×{height} image")
    return box


def scaled_box(box: np.ndarray, scale: float) -> np.ndarray:
    """[x, y, w, h] scaled by ``scale`` about its centre (at least 1 pixel a side)."""
    x, y, w, h = np.asarray(box, dtype=np.float64)
    w_new, h_new = max(1.0, w * scale), max(1.0, h * scale)
    return np.array([x + (w - w_new) / 2, y + (h - h_new) / 2, w_new, h_new])


def search_boxes(box: np.ndarray, scales: list[float], shifts: list[float]) -> list[np.ndarray]:
    """The box search's crop sources, in the order they are tried: ``box`` scaled by each factor of ``scales``
    about its centre, then moved by each fraction of ``shifts`` of its width left and right and of its height
    up and down (four boxes a fraction)."""
    box = np.asarray(box, dtype=np.float64)
    boxes = [scaled_box(box, scale) for scale in scales]
    for fraction in shifts:
        for dx, dy in ((-1, 0), (1, 0), (0, -1), (0, 1)):
            boxes.append(box + np.array([dx * fraction * box[2], dy * fraction * box[3], 0.0, 0.0]))
    return boxes


def square_box(box: np.ndarray, margin: float) -> CropBox:
    """The integer square region around ``box`` (side = margin · max(w, h)), output size unset (0)."""
    box = np.asarray(box, dtype=np.float64)
    side = max(1, int(round(margin * max(box[2], box[3]))))
    cx, cy = box[0] + box[2] / 2, box[1] + box[3] / 2
    return CropBox(x0=int(round(cx - side / 2)), y0=int(round(cy - side / 2)), side=side, size=0)


def square_crop(image: np.ndarray, box: np.ndarray, size: int, margin: float = 1.1) -> tuple[np.ndarray, CropBox]:
    """Square crop around ``box`` resized to ``size`` × ``size``; outside the image is zero.

    Only the part of the square inside the image is resized, straight to where it lands in the output, and
    the rest of the output stays zero, so the working memory is the image plus the crop whatever the box's
    size or the image's shape. A square wholly inside the image gives exactly ``cv2.resize`` of that region;
    where it overlaps an image edge, the inside part's output rectangle is rounded to whole output pixels.

    Args:
        image: (H, W, 3) uint8 RGB or (H, W) bool/uint8 mask.
        box: (4,) [x, y, w, h] in pixels (``validate_box`` checks it; its rules against the image are the
            caller's, as a crop may pad any amount).
        size: output side in pixels.
        margin: square side as a multiple of max(w, h).

    Returns:
        The crop ((size, size, 3) uint8, or (size, size) of the input dtype for a mask; bool masks are
        resized by area and thresholded at 0.5) and the CropBox it came from.
    """
    region = square_box(validate_box(box), margin)
    height, width = image.shape[:2]
    is_bool = image.dtype == bool
    crop = np.zeros((size, size) + image.shape[2:], dtype=np.uint8 if is_bool else image.dtype)
    sx0, sy0 = max(region.x0, 0), max(region.y0, 0)
    sx1, sy1 = min(region.x0 + region.side, width), min(region.y0 + region.side, height)
    scale = size / region.side

    def out(coordinate: int, origin: int) -> int:  # source pixel edge → output pixel edge
        return int(round((coordinate - origin) * scale))

    ox0, oy0, ox1, oy1 = out(sx0, region.x0), out(sy0, region.y0), out(sx1, region.x0), out(sy1, region.y0)
    if sx1 > sx0 and sy1 > sy0 and ox1 > ox0 and oy1 > oy0:
        inside = image[sy0:sy1, sx0:sx1]
        if is_bool:
            inside = inside.view(np.uint8) * np.uint8(255)
        interpolation = cv2.INTER_AREA if region.side > size else cv2.INTER_LINEAR
        resized = cv2.resize(inside, (ox1 - ox0, oy1 - oy0), interpolation=interpolation)
        crop[oy0:oy1, ox0:ox1] = resized.reshape(crop[oy0:oy1, ox0:ox1].shape)
    if is_bool:
        crop = crop >= 128
    return crop, CropBox(region.x0, region.y0, region.side, size)


def mask_bbox(mask: np.ndarray) -> np.ndarray:
    """(H, W) bool → (4,) [x, y, w, h] of its True pixels; raises InvalidInput when empty."""
    ys, xs = np.nonzero(mask)
    if xs.size == 0:
        raise InvalidInput("mask is empty")
    return np.array([xs.min(), ys.min(), xs.max() - xs.min() + 1, ys.max() - ys.min() + 1], dtype=np.float64)


def mask_to_grid(mask: np.ndarray, grid: tuple[int, int], min_coverage: float = 0.25) -> np.ndarray:
    """The matching mask: cells of the descriptor grid covered by at least ``min_coverage`` of the mask.

    Args:
        mask: (S, S) or (N, S, S) bool crop masks.
        grid: (H, W) descriptor grid.

    Returns:
        (H, W) or (N, H, W) bool.
    """
    masks = np.asarray(mask)
    single = masks.ndim == 2
    masks = masks[None] if single else masks
    height, width = grid
    coverage = np.stack(
        [cv2.resize(m.astype(np.float32), (width, height), interpolation=cv2.INTER_AREA) for m in masks]
    )
    out = coverage >= min_coverage
    return out[0] if single else out


def gt_pose_crop(
    image: np.ndarray,
    K: np.ndarray,
    R_m2c: np.ndarray,
    t_m2c_mm: np.ndarray,
    size: int,
    box_mm: float = 200.0,
    interpolation: int = cv2.INTER_LINEAR,
) -> np.ndarray:
    """The paper's GT-pose crop (Wohlhart & Lepetit; method-spec §5) — evaluation of the paper protocol only.

    A ``box_mm`` square centred on the object origin, facing the camera, with its "up" along the object's
    +z axis as seen by the camera, is projected with K and perspective-warped to ``size`` × ``size``. The
    ground truth thus fixes translation, scale and in-plane rotation of the crop.

    Args:
        image: (H, W, 3) uint8 or (H, W) mask.
        K: (3, 3) intrinsics.
        R_m2c: (3, 3) ground-truth rotation. t_m2c_mm: (3,) ground-truth translation in mm.
    """
    check_shape(K, (3, 3), "K")
    check_shape(R_m2c, (3, 3), "R_m2c")
    origin = np.asarray(t_m2c_mm, dtype=np.float64).reshape(3)
    up = np.asarray(R_m2c, dtype=np.float64) @ np.array([0.0, 0.0, 1.0])
    right = np.cross(origin, up)
    up = np.cross(right, origin)  # make "up" perpendicular to the line of sight
    up *= (box_mm / 2) / np.linalg.norm(up)
    right *= (box_mm / 2) / np.linalg.norm(right)
    # image y grows downwards, so the corner "origin + up" is at the top.
    corners = np.stack([origin + up - right, origin + up + right, origin - up + right, origin - up - right])
    projected = (np.asarray(K, dtype=np.float64) @ corners.T).T
    src = (projected[:, :2] / projected[:, 2:3]).astype(np.float32)
    dst = np.array([[0, 0], [size, 0], [size, size], [0, size]], dtype=np.float32)
    H = cv2.getPerspectiveTransform(src, dst)
    src_image = image.astype(np.uint8) * 255 if image.dtype == bool else image
    out = cv2.warpPerspective(src_image, H, (size, size), flags=interpolation, borderMode=cv2.BORDER_CONSTANT)
    return out >= 128 if image.dtype == bool else out
