"""Render-and-compare refinement of a pose: render the object where the pose puts it, pair the render's pixels
with the image's, solve the pose again from those pairs, and repeat.

Each pass:

1. ``pose_crop``: a square crop of the image around the object's silhouette at the current pose, and the
   pinhole camera of that crop (the image's K scaled and shifted: the pose is the same in both cameras);
2. the object rendered at the current pose through that crop's camera (the caller's ``render``: RGB, depth);
3. ``flow_pairs``: dense optical flow (OpenCV's DIS, Kroeger et al., ECCV 2016) from the render, laid over
   the crop's own background, to the crop; each sampled object pixel of the render is lifted to the object frame
   with its depth and paired with where the flow puts it in the crop;
4. a RANSAC PnP started from the current pose (``correspondence.pnp_pose``) on those pairs.

The passes stop when a pass moves the pose by less than ``RefinementConfig.converge_deg`` and
``converge_mm``, or after ``passes``. The answer is kept only where it renders at least as close to the image
as the starting pose (``agreement``); otherwise, and wherever a render cannot work (the object behind the camera
or out of the frame, a degenerate pose, too few pairs), ``refine_pose`` returns the starting pose with the
reason. A tracker can start it from a previous frame's pose: a start that is already close converges in one
pass.

Every function here is numpy and OpenCV; the caller owns the renderer (``render`` is a callable), so this module
holds no GL state.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np

from service.config import Settings
from service.engine.geometry.rotations import geodesic_deg
from service.engine.pose.correspondence import MIN_PAIRS, pnp_pose

# (R_m2c, t_m2c_mm, K, size) → (rgb (size, size, 3) uint8, depth (size, size) float mm, 0 where empty)
RenderFn = Callable[[np.ndarray, np.ndarray, np.ndarray, int], tuple[np.ndarray, np.ndarray]]

_DEFAULTS = Settings.model_fields  # each default is the setting's (render_refine_*)
MIN_DEPTH_MM = 1.0  # a model point nearer the camera than this: the pose cannot be rendered
MIN_SILHOUETTE_PX = 4.0  # a silhouette smaller than this on the image: nothing to compare
MAX_SILHOUETTE_SCALE = 8.0  # a silhouette box more than this many times the image: a degenerate pose


@dataclass(frozen=True)
class RefinementConfig:
    """What one refinement reads (the first five: ``Settings``' ``render_refine_*`` fields, whose defaults are theirs).

    Attributes:
        passes: render-and-compare passes at most.
        size: side in pixels of the pose-aligned crop and of its render.
        margin: the crop's side over the longer side of the silhouette's box.
        pixel_step: every ``pixel_step``-th render pixel in each direction is paired.
        inlier_px: the PnP's inlier radius, in crop pixels.
        converge_deg, converge_mm: a pass that moves the pose less than both ends the passes.
        max_turn_deg: a refined rotation further than this from the starting one is refused.
        max_depth_change: a refined depth that differs from the starting one by more than this fraction of it is
            refused.
    """

    passes: int = _DEFAULTS["render_refine_passes"].default
    size: int = _DEFAULTS["render_refine_size"].default
    margin: float = _DEFAULTS["render_refine_margin"].default
    pixel_step: int = _DEFAULTS["render_refine_pixel_step"].default
    inlier_px: float = _DEFAULTS["render_refine_inlier_px"].default
    converge_deg: float = 0.05
    converge_mm: float = 0.2
    max_turn_deg: float = 20.0
    max_depth_change: float = 0.3


@dataclass(frozen=True)
class CropCamera:
    """A square crop of the image and its pinhole camera: ``affine`` (2, 3) maps image pixels to crop pixels,
    ``K`` (3, 3) is the crop's intrinsics, ``size`` its side in pixels."""

    affine: np.ndarray
    K: np.ndarray
    size: int


@dataclass(frozen=True)
class Refined:
    """A refinement's outcome.

    Attributes:
        R_m2c, t_m2c_mm: the refined pose, or the starting one where ``refined`` is False.
        refined: whether the pose is the refinement's.
        reason: why the starting pose was kept (None when refined): "behind_camera", "out_of_frame",
            "degenerate_pose", "too_few_pairs", "not_better", "moved_too_far".
        passes: passes run.
        inliers, pairs: the last solve's PnP inliers among its pairs.
        agreement_before, agreement_after: ``agreement`` of the starting and the refined pose with the image
            (NaN where not computed).
    """

    R_m2c: np.ndarray
    t_m2c_mm: np.ndarray
    refined: bool
    reason: str | None
    passes: int
    inliers: int = 0
    pairs: int = 0
    agreement_before: float = float("nan")
    agreement_after: float = float("nan")


def project(K: np.ndarray, points_camera: np.ndarray) -> np.ndarray:
    """(N, 3) camera-frame points → (N, 2) pixels."""
    return points_camera[:, :2] / points_camera[:, 2:3] * K[[0, 1], [0, 1]] + K[:2, 2]


def pose_problem(K: np.ndarray, R_m2c: np.ndarray, t_m2c_mm: np.ndarray, points: np.ndarray,
                 image_size: tuple[int, int]) -> str | None:
    """Why the pose cannot be rendered and compared on an image of ``image_size`` (height, width), or None.

    "degenerate_pose": a rotation that is not one, a non-finite translation, or a silhouette far larger than the
    image; "behind_camera": a model point at or behind the camera plane; "out_of_frame": a silhouette box that
    misses the image or is under ``MIN_SILHOUETTE_PX``."""
    R, t = np.asarray(R_m2c, np.float64), np.asarray(t_m2c_mm, np.float64)
    if R.shape != (3, 3) or t.shape != (3,) or not (np.isfinite(R).all() and np.isfinite(t).all()):
        return "degenerate_pose"
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-3) or np.linalg.det(R) < 0:
        return "degenerate_pose"
    camera = points @ R.T + t
    if camera[:, 2].min() < MIN_DEPTH_MM:
        return "behind_camera"
    uv = project(K, camera)
    (u0, v0), (u1, v1) = uv.min(axis=0), uv.max(axis=0)
    height, width = image_size
    if max(u1 - u0, v1 - v0) > MAX_SILHOUETTE_SCALE * max(height, width):
        return "degenerate_pose"
    if u1 < 0 or v1 < 0 or u0 > width or v0 > height or max(u1 - u0, v1 - v0) < MIN_SILHOUETTE_PX:
        return "out_of_frame"
    return None


def pose_crop(K: np.ndarray, R_m2c: np.ndarray, t_m2c_mm: np.ndarray, points: np.ndarray, size: int,
              margin: float) -> CropCamera:
    """The square crop around ``points``' silhouette box at the pose (side ``margin`` × its longer side, centred
    on it), resized to ``size``, and that crop's camera: K_crop = A · K with A the crop's scale and shift, so a
    point projects to the same place through either (the crop is a similarity of the image, without rotation).
    The pose must pass ``pose_problem``."""
    uv = project(K, points @ np.asarray(R_m2c, np.float64).T + np.asarray(t_m2c_mm, np.float64))
    low, high = uv.min(axis=0), uv.max(axis=0)
    side = margin * float((high - low).max())
    scale = size / side
    x0, y0 = (low + high) / 2 - side / 2
    affine = np.array([[scale, 0.0, -x0 * scale], [0.0, scale, -y0 * scale]])
    K_crop = np.array([[K[0, 0] * scale, K[0, 1] * scale, (K[0, 2] - x0) * scale],
                       [0.0, K[1, 1] * scale, (K[1, 2] - y0) * scale], [0.0, 0.0, 1.0]])
    return CropCamera(affine, K_crop, int(size))


def crop_image(image: np.ndarray, camera: CropCamera) -> np.ndarray:
    """The crop ``camera`` sees of ``image`` (H, W, 3) uint8: bilinear, zero outside the image."""
    return cv2.warpAffine(image, camera.affine, (camera.size, camera.size), flags=cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_CONSTANT, borderValue=0)


_FLOW = threading.local()  # one DIS instance per thread: concurrent /pose requests must not share its state


def _dis_flow():
    flow = getattr(_FLOW, "dis", None)
    if flow is None:
        flow = _FLOW.dis = cv2.DISOpticalFlow.create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
        flow.setFinestScale(0)  # full resolution: the coarser default stops short of the depth
    return flow


def flow_pairs(render_rgb: np.ndarray, render_depth: np.ndarray, crop: np.ndarray, K_crop: np.ndarray,
               R_m2c: np.ndarray, t_m2c_mm: np.ndarray, pixel_step: int) -> tuple[np.ndarray, np.ndarray]:
    """Object-frame points of the render's object pixels and where the optical flow from the render to the crop
    puts them: ((P, 3) mm, (P, 2) crop pixels).

    The render is laid over the crop's own pixels first, so that outside the object both images agree and the
    flow there is zero; the flow is computed on grey levels. Pixels the flow moves out of the crop are dropped.
    """
    mask = render_depth > 0
    composite = np.where(mask[..., None], render_rgb, crop).astype(np.uint8)
    flow = _dis_flow().calc(cv2.cvtColor(composite, cv2.COLOR_RGB2GRAY), cv2.cvtColor(crop, cv2.COLOR_RGB2GRAY),
                            None)
    ys, xs = np.nonzero(mask[::pixel_step, ::pixel_step])
    ys, xs = ys * pixel_step, xs * pixel_step
    depth = render_depth[ys, xs].astype(np.float64)
    # pixel centres: the render's pixel (x, y) covers [x, x + 1)
    u, v = xs + 0.5, ys + 0.5
    camera = np.stack([(u - K_crop[0, 2]) / K_crop[0, 0] * depth, (v - K_crop[1, 2]) / K_crop[1, 1] * depth, depth],
                      axis=1)
    points = (camera - np.asarray(t_m2c_mm, np.float64)) @ np.asarray(R_m2c, np.float64)
    pixels = np.stack([u + flow[ys, xs, 0], v + flow[ys, xs, 1]], axis=1).astype(np.float64)
    size = crop.shape[0]
    inside = (pixels >= 0).all(axis=1) & (pixels < size).all(axis=1)
    return points[inside], pixels[inside]


def agreement(render_rgb: np.ndarray, render_depth: np.ndarray, crop: np.ndarray) -> float:
    """How well a render explains the crop: the zero-mean normalised cross-correlation of their grey-level
    gradients (Sobel, both directions) over the render's silhouette dilated by a few pixels, the render laid over
    the crop's own background (as ``flow_pairs`` lays it), so that its outline contrasts with what surrounds the
    object in the image and an outline in the wrong place costs as much as wrong shading. In [-1, 1]; NaN for an empty silhouette."""
    mask = (render_depth > 0).astype(np.uint8)
    if not mask.any():
        return float("nan")
    region = cv2.dilate(mask, np.ones((7, 7), np.uint8)).astype(bool)
    composite = np.where(mask[..., None].astype(bool), render_rgb, crop).astype(np.uint8)
    first = _gradients(composite)[region]
    second = _gradients(crop)[region]
    first, second = first - first.mean(axis=0), second - second.mean(axis=0)
    denominator = float(np.sqrt((first ** 2).sum() * (second ** 2).sum()))
    return float((first * second).sum() / denominator) if denominator > 0 else float("nan")


def _gradients(rgb: np.ndarray) -> np.ndarray:
    grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float32)
    return np.stack([cv2.Sobel(grey, cv2.CV_32F, 1, 0, ksize=3), cv2.Sobel(grey, cv2.CV_32F, 0, 1, ksize=3)], axis=-1)


def refine_pose(image: np.ndarray, K: np.ndarray, R_m2c: np.ndarray, t_m2c_mm: np.ndarray, points: np.ndarray,
                render: RenderFn, config: RefinementConfig) -> Refined:
    """Refine (R_m2c, t_m2c_mm) of the object whose model points (N, 3) mm are ``points`` in ``image`` (H, W, 3)
    uint8 RGB with intrinsics ``K``, by render-and-compare passes (module docstring).

    Returns the refined pose, or the starting one with the reason it was kept; never raises for a pose that
    cannot be rendered.
    """
    R_start, t_start = np.asarray(R_m2c, np.float64), np.asarray(t_m2c_mm, np.float64).reshape(3)
    K = np.asarray(K, np.float64)
    points = np.asarray(points, np.float64)
    image_size = image.shape[:2]

    def kept(reason: str, passes: int, **extra) -> Refined:
        return Refined(R_start, t_start, False, reason, passes, **extra)

    problem = pose_problem(K, R_start, t_start, points, image_size)
    if problem is not None:
        return kept(problem, 0)
    R, t = R_start, t_start
    start_agreement = float("nan")
    inliers = pairs = passes = 0
    for passes in range(1, config.passes + 1):
        camera = pose_crop(K, R, t, points, config.size, config.margin)
        crop = crop_image(image, camera)
        rgb, depth = render(R, t, camera.K, config.size)
        if passes == 1:
            start_agreement = agreement(rgb, depth, crop)
        object_points, pixels = flow_pairs(rgb, depth, crop, camera.K, R, t, config.pixel_step)
        solved = pnp_pose(object_points, pixels, camera.K, R, t, config.inlier_px) \
            if len(object_points) >= MIN_PAIRS else None
        if solved is None:
            if passes == 1:
                return kept("too_few_pairs", passes, agreement_before=start_agreement)
            break
        moved_deg, moved_mm = geodesic_deg(solved.R_m2c, R), float(np.linalg.norm(solved.t_m2c_mm - t))
        R, t, inliers, pairs = solved.R_m2c, solved.t_m2c_mm, solved.inliers, solved.pairs
        if pose_problem(K, R, t, points, image_size) is not None:
            return kept("degenerate_pose", passes, agreement_before=start_agreement)
        if moved_deg < config.converge_deg and moved_mm < config.converge_mm:
            break
    if (geodesic_deg(R, R_start) > config.max_turn_deg
            or abs(t[2] - t_start[2]) > config.max_depth_change * t_start[2]):
        return kept("moved_too_far", passes, inliers=inliers, pairs=pairs, agreement_before=start_agreement)
    # Both poses judged in the refined pose's crop, so that they are compared on the same pixels.
    camera = pose_crop(K, R, t, points, config.size, config.margin)
    crop = crop_image(image, camera)
    end_agreement = agreement(*render(R, t, camera.K, config.size), crop)
    before = agreement(*render(R_start, t_start, camera.K, config.size), crop)
    if not end_agreement >= before:  # NaN compares False: kept
        return kept("not_better", passes, inliers=inliers, pairs=pairs, agreement_before=before,
                    agreement_after=end_agreement)
    return Refined(R, t, True, None, passes, inliers, pairs, before, end_agreement)
