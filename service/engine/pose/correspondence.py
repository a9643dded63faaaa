"""Pose from patch correspondences with a matched template: translation (and optionally rotation) that do not
read the box.

The idea is FoundPose's (Örnek et al., ECCV 2024): a template's patches are lifted to 3D with the depth its
render had, matched to the query's patches by descriptor, and the pose is solved from those 2D–3D pairs. Here:

- at registration, ``cell_depths`` reads each template crop's grid cells' depth from the render, and
  ``lift_cells`` turns each cell centre into the object-frame point it shows (``TemplateBank.points``);
- at query time, ``cell_correspondences`` pairs each masked template cell with the query cell whose descriptor
  is its mutual nearest neighbour (sub-cell position from the cosines next to it, less the lean the template's
  own cosines give it: ``template_lean``), and
- ``translation_given_rotation`` solves the translation with the rotation the templates gave (linear: two
  equations per pair; the best of every pair-of-pairs hypothesis by inlier count, then least squares on its
  inliers), or ``pnp_pose`` solves rotation and translation together (a RANSAC PnP started from the
  templates' pose).

A detector's box is the visible part of the object and a few percent off; the box-based translation
(``geometry.translation_from_boxes``) reads its size for the depth and so inherits both errors. The pairs read
where the object's own patches are.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from service.engine.checks import check_shape
from service.engine.match.kernels import (
    guided_pnp_ransac,
    mutual_cell_pairs,
    outline_lean,
    reprojection_normal_equations,
)

MIN_PAIRS = 6  # fewer mutual pairs than this: no correspondence estimate (the caller keeps the box's)
MAX_HYPOTHESES = 2048  # pair-of-pairs hypotheses tried; all of them when there are fewer
GUIDED_HYPOTHESES = 400  # the guided RANSAC's most three-pair hypotheses (fewer where the inliers are many)


def cell_depths(depth: np.ndarray, x0: float, y0: float, side: float, grid: tuple[int, int],
                samples: int = 4) -> np.ndarray:
    """Mean depth of the object pixels in each grid cell of a square crop of ``depth``.

    Each cell is read at ``samples`` × ``samples`` evenly spaced points (nearest pixel, so no background is
    blended into an edge cell's depth), and the object points among them (depth > 0) are averaged.

    Args:
        depth: (H, W) float depth in mm, 0 for background (a render, rotated like the template crop).
        x0, y0, side: the crop's square in ``depth``'s pixels (``crop.CropBox``; may hang over the edge).
        grid: (rows, cols) of the descriptor grid.

    Returns:
        (rows, cols) float32 depth; NaN where no sample hit the object.
    """
    rows, cols = grid
    height, width = depth.shape
    fractions = (np.arange(samples) + 0.5) / samples
    ys = y0 + (np.arange(rows)[:, None] + fractions[None, :]) * side / rows  # (rows, samples)
    xs = x0 + (np.arange(cols)[:, None] + fractions[None, :]) * side / cols
    yi, xi = np.floor(ys).astype(np.int64), np.floor(xs).astype(np.int64)
    inside = ((yi >= 0) & (yi < height))[:, :, None, None] & ((xi >= 0) & (xi < width))[None, None, :, :]
    values = depth[np.clip(yi, 0, height - 1)[:, :, None, None], np.clip(xi, 0, width - 1)[None, None, :, :]]
    values = np.where(inside, values, 0).astype(np.float64)  # (rows, samples, cols, samples)
    hit = values > 0
    count = hit.sum(axis=(1, 3))
    total = np.where(hit, values, 0).sum(axis=(1, 3))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, total / count, np.nan).astype(np.float32)


def lift_cells(depths: np.ndarray, crop_squares: np.ndarray, K: np.ndarray, R_m2c: np.ndarray,
               distance_mm: float) -> np.ndarray:
    """Object-frame point of each template cell centre, from its depth.

    A template is a render with the object origin at ``distance_mm`` on the optical axis, rolled about the
    principal point for its in-plane angle: the rolled image is the view of a camera with the same K and
    translation and the template's rotation.

    Args:
        depths: (N, rows, cols) cell depths in mm (``cell_depths``), NaN where none.
        crop_squares: (N, 3) each template crop's square (x0, y0, side) in its (rolled) render's pixels.
        K: (3, 3) the render's intrinsics. R_m2c: (N, 3, 3) each template's rotation.

    Returns:
        (N, rows, cols, 3) float32 points in mm in the object frame; NaN where the depth is.
    """
    n, rows, cols = depths.shape
    check_shape(crop_squares, (n, 3), "crop_squares")
    check_shape(R_m2c, (n, 3, 3), "R_m2c")
    x0, y0, side = (crop_squares[:, i, None, None] for i in range(3))
    u = x0 + (np.arange(cols)[None, None, :] + 0.5) * side / cols
    v = y0 + (np.arange(rows)[None, :, None] + 0.5) * side / rows
    u, v = np.broadcast_arrays(u, v)
    camera = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1)
    camera = camera * depths[..., None]
    camera[..., 2] -= distance_mm
    # X_object = Rᵀ (X_camera − t): row vectors times R
    return np.einsum("nhwi,nij->nhwj", camera, R_m2c).astype(np.float32)


def template_lean(rows: np.ndarray, locations: np.ndarray, grid: tuple[int, int]) -> np.ndarray:
    """The sub-cell offset each masked template cell would get matched against the template itself: (M, 2)
    (row, col) offsets in cells.

    A cell's cosine map against an exact copy of its template peaks at 1 on itself, with its cosines with its
    masked 4-neighbours beside it and about 0 outside the mask (the background is unlike the object). At the
    outline the map is so higher on the object's side, and the parabola puts the peak inwards although nothing
    moved; ``cell_correspondences`` subtracts this lean from a query's offsets, so that what is left is how
    far the query's content moved.

    Args:
        rows: (M, D) unit descriptors of the template's masked cells. locations: (M,) their flat grid indices.
        grid: (rows, cols).
    """
    out = np.empty((len(locations), 2), np.float64)
    outline_lean(np.ascontiguousarray(rows, np.float32), np.ascontiguousarray(locations, np.int64), int(grid[0]),
                 int(grid[1]), out)
    return out


@dataclass(frozen=True)
class CellPairs:
    """Template cells paired with query positions: ``template_rows`` (K,) indices into the template's masked
    rows, ``query_cells`` (K, 2) (row, col) positions on the query grid in cells (cell centres at +0.5), with
    their sub-cell offsets, and ``query_centres`` (K, 2) the centres of the same cells, without them.

    The offsets sharpen each position, but they lean inwards at the object's outline: there the cosine with the
    query's object side is higher than with its background side, whatever the true position
    (``template_lean``, subtracted where given, removes most of it). So the pairs' spread is biased small by
    them, and the centres' is not (``pnp_pose``'s ``spread_pixels``)."""

    template_rows: np.ndarray
    query_cells: np.ndarray
    query_centres: np.ndarray


def cell_correspondences(template_rows: np.ndarray, query: np.ndarray, grid: tuple[int, int],
                         min_cosine: float, lean: np.ndarray | None = None) -> CellPairs:
    """Mutual nearest neighbours between a template's masked descriptors and every query location.

    Args:
        template_rows: (M, D) unit descriptors of the template's masked cells.
        query: (H·W, D) unit query descriptors. grid: (H, W).
        min_cosine: pairs below this cosine are dropped.
        lean: optional (M, 2) sub-cell offsets the template cells give against the template itself
            (``template_lean``): subtracted from the query's, within the matched cell.
    """
    height, width = grid
    check_shape(query, (height * width, template_rows.shape[1]), "query")
    if lean is None:
        lean = np.zeros((len(template_rows), 2))
    check_shape(lean, (len(template_rows), 2), "lean")
    cosine = np.asarray(template_rows, np.float32) @ np.asarray(query, np.float32).T  # (M, H·W)
    count = len(template_rows)
    rows, cells, centres = np.empty(count, np.int64), np.empty((count, 2)), np.empty((count, 2))
    kept = mutual_cell_pairs(cosine, height, width, np.float32(min_cosine), np.ascontiguousarray(lean, np.float64),
                             rows, cells, centres)
    return CellPairs(rows[:kept], cells[:kept], centres[:kept])


def grid_to_image(cells: np.ndarray, x0: float, y0: float, side: float, grid: tuple[int, int]) -> np.ndarray:
    """(K, 2) (row, col) grid positions in cells → (K, 2) (u, v) pixels of the image the crop square
    (x0, y0, side) was cut from."""
    return np.stack([x0 + cells[:, 1] * side / grid[1], y0 + cells[:, 0] * side / grid[0]], axis=1)


def _project(K: np.ndarray, points_camera: np.ndarray) -> np.ndarray:
    """(..., 3) camera points → (..., 2) pixels."""
    z = points_camera[..., 2:3]
    with np.errstate(invalid="ignore", divide="ignore"):
        return points_camera[..., :2] / z * K[[0, 1], [0, 1]] + K[:2, 2]


@dataclass(frozen=True)
class CorrespondencePose:
    """A pose from 2D–3D pairs: R_m2c (3, 3), t_m2c_mm (3,), how many pairs were inliers of how many."""

    R_m2c: np.ndarray
    t_m2c_mm: np.ndarray
    inliers: int
    pairs: int


def translation_given_rotation(points: np.ndarray, pixels: np.ndarray, K: np.ndarray, R_m2c: np.ndarray,
                               inlier_px: float, min_pairs: int = MIN_PAIRS) -> CorrespondencePose | None:
    """The translation that projects ``points`` (rotated by ``R_m2c``) onto ``pixels``, robustly.

    With the rotation fixed, each pair gives two equations linear in t (from u = fx·(Y_x + t_x)/(Y_z + t_z) + cx,
    Y = R·X): t_x − x·t_z = x·Y_z − Y_x and t_y − y·t_z = y·Y_z − Y_y with x, y the pixel's normalised coordinates.
    Every pair of pairs (four equations, three unknowns) gives a hypothesis — all of them when there are at
    most ``MAX_HYPOTHESES``, else that many drawn with a fixed seed, so an answer is reproducible. The one with
    the most pairs reprojecting within ``inlier_px`` wins, and is solved again by least squares on its inliers.

    Args:
        points: (K, 3) object-frame points in mm. pixels: (K, 2) (u, v) image pixels. K: (3, 3) intrinsics.
        R_m2c: (3, 3) the rotation. inlier_px: reprojection error in pixels that counts as an inlier.

    Returns:
        The pose (R_m2c as given), or None with fewer than ``min_pairs`` pairs, fewer than ``min_pairs`` inliers
        or an answer behind the camera.
    """
    check_shape(points, ("K", 3), "points")
    check_shape(pixels, (len(points), 2), "pixels")
    k = len(points)
    if k < max(min_pairs, 2):
        return None
    rotated = points.astype(np.float64) @ R_m2c.T  # (K, 3)
    x = (pixels[:, 0] - K[0, 2]) / K[0, 0]
    y = (pixels[:, 1] - K[1, 2]) / K[1, 1]
    # A (2K, 3), b (2K,): rows 2i (u) and 2i+1 (v)
    A = np.zeros((k, 2, 3))
    A[:, 0, 0], A[:, 0, 2] = 1.0, -x
    A[:, 1, 1], A[:, 1, 2] = 1.0, -y
    b = np.stack([x * rotated[:, 2] - rotated[:, 0], y * rotated[:, 2] - rotated[:, 1]], axis=1)
    first, second = np.triu_indices(k, 1)
    if len(first) > MAX_HYPOTHESES:
        chosen = np.random.default_rng(0).choice(len(first), MAX_HYPOTHESES, replace=False)
        first, second = first[chosen], second[chosen]
    A_pairs = np.concatenate([A[first], A[second]], axis=1)  # (P, 4, 3)
    b_pairs = np.concatenate([b[first], b[second]], axis=1)  # (P, 4)
    normal = np.einsum("pki,pkj->pij", A_pairs, A_pairs)
    rhs = np.einsum("pki,pk->pi", A_pairs, b_pairs)
    solvable = np.abs(np.linalg.det(normal)) > 1e-12
    if not solvable.any():
        return None
    t = np.linalg.solve(normal[solvable], rhs[solvable][..., None])[..., 0]  # (P', 3)
    projected = _project(K, rotated[None] + t[:, None, :])  # (P', K, 2)
    error = np.linalg.norm(projected - pixels[None], axis=-1)
    in_front = (rotated[None, :, 2] + t[:, None, 2]) > 0
    inliers = (error < inlier_px) & in_front
    counts = inliers.sum(axis=1)
    best = int(counts.argmax())
    if counts[best] < min_pairs:
        return None
    chosen_pairs = inliers[best]
    A_in, b_in = A[chosen_pairs].reshape(-1, 3), b[chosen_pairs].reshape(-1)
    t_final = np.linalg.lstsq(A_in, b_in, rcond=None)[0]
    if t_final[2] <= 0:
        return None
    return CorrespondencePose(np.asarray(R_m2c, np.float64), t_final, int(counts[best]), k)


def spread_depth_correction(points: np.ndarray, pixels: np.ndarray, K: np.ndarray, R: np.ndarray,
                            t: np.ndarray) -> np.ndarray:
    """``t`` scaled so that the pairs' projected spread equals their observed spread (reduced major axis).

    A pair's 3D point is a whole template cell, so it carries an error of up to a cell as well as its pixel;
    least squares on errors in both (reprojection error only models the pixel's) shrinks the fitted
    magnification by var(true) / (var(true) + var(error)) — regression dilution — and places the object too
    far away, by a few per cent at this grid. Matching the two spreads instead treats both errors alike. The
    scale keeps the origin's projection, so only the depth moves.
    """
    camera = points @ R.T + t
    projected = _project(K, camera)
    observed_spread = np.linalg.norm(pixels - pixels.mean(axis=0))
    projected_spread = np.linalg.norm(projected - projected.mean(axis=0))
    if not projected_spread > 0 or not observed_spread > 0:
        return t
    return t * (projected_spread / observed_spread)


def _checked_pairs(points: np.ndarray, pixels: np.ndarray, spread_pixels: np.ndarray | None, min_pairs: int,
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """The PnPs' pairs as float64 (points, pixels, spread pixels) after their shape checks; None with too few."""
    check_shape(points, ("K", 3), "points")
    check_shape(pixels, (len(points), 2), "pixels")
    spread_at = np.asarray(pixels if spread_pixels is None else spread_pixels, np.float64)
    check_shape(spread_at, (len(points), 2), "spread_pixels")
    if len(points) < max(min_pairs, 4):
        return None
    return np.ascontiguousarray(points, np.float64), np.ascontiguousarray(pixels, np.float64), spread_at


def pnp_pose(points: np.ndarray, pixels: np.ndarray, K: np.ndarray, R_guess: np.ndarray, t_guess: np.ndarray,
             inlier_px: float, min_pairs: int = MIN_PAIRS, correct_depth: bool = False,
             prior_deg: float = 0.0, spread_pixels: np.ndarray | None = None,
             ransac: str = "guided") -> CorrespondencePose | None:
    """Rotation and translation from the pairs: a RANSAC PnP started from the guess (``ransac``: "guided",
    ``kernels.guided_pnp_ransac``, hypotheses of three pairs solved by Gauss–Newton from the guess and the best
    one solved again on its inliers; or "opencv", OpenCV's iterative solves of five pairs), then
    a Levenberg–Marquardt refinement on its inliers, then, with ``prior_deg`` > 0, ``rotation_prior_refine``
    towards ``R_guess`` on them, and, with ``correct_depth``, ``spread_depth_correction`` to the inliers'
    ``spread_pixels`` (K, 2) (default: ``pixels``; ``CellPairs.query_centres`` for cell pairs, whose sub-cell
    positions are biased inwards). None with fewer than ``min_pairs`` pairs or inliers."""
    checked = _checked_pairs(points, pixels, spread_pixels, min_pairs)
    if checked is None:
        return None
    object_points, image_points, spread_at = checked
    if ransac == "guided":
        K = np.asarray(K, np.float64)
        R_found, t_found = np.empty((3, 3)), np.empty(3)
        inlier_mask = np.empty(len(object_points), np.bool_)
        found = guided_pnp_ransac(object_points, image_points, K[0, 0], K[1, 1], K[0, 2], K[1, 2],
                                  np.ascontiguousarray(R_guess, np.float64), np.asarray(t_guess, np.float64).copy(),
                                  float(inlier_px), GUIDED_HYPOTHESES, 0.99, 0, R_found, t_found, inlier_mask)
        if found < min_pairs:
            return None
        return _refined_on(np.flatnonzero(inlier_mask), object_points, image_points, spread_at, K,
                           cv2.Rodrigues(R_found)[0], t_found.reshape(3, 1), R_guess, inlier_px, correct_depth,
                           prior_deg)
    rvec, _ = cv2.Rodrigues(np.asarray(R_guess, np.float64))
    tvec = np.asarray(t_guess, np.float64).reshape(3, 1).copy()
    ok, rvec_found, tvec_found, inliers = cv2.solvePnPRansac(
        object_points, image_points, np.asarray(K, np.float64), None, rvec, tvec, useExtrinsicGuess=True,
        iterationsCount=100, reprojectionError=float(inlier_px), confidence=0.99, flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok or inliers is None or len(inliers) < min_pairs:
        return None
    return _refined_on(inliers[:, 0], object_points, image_points, spread_at, K, rvec_found, tvec_found, R_guess,
                       inlier_px, correct_depth, prior_deg)


def pnp_refine(points: np.ndarray, pixels: np.ndarray, K: np.ndarray, R_start: np.ndarray, t_start: np.ndarray,
               inlier_px: float, min_pairs: int = MIN_PAIRS, correct_depth: bool = False, prior_deg: float = 0.0,
               spread_pixels: np.ndarray | None = None) -> CorrespondencePose | None:
    """``pnp_pose`` without its RANSAC, for pairs whose pose is nearly known already: the inliers are the pairs
    that (R_start, t_start) reprojects within ``inlier_px``, then the same refinements (the prior towards
    ``R_start``). None with fewer than ``min_pairs`` pairs or inliers."""
    checked = _checked_pairs(points, pixels, spread_pixels, min_pairs)
    if checked is None:
        return None
    object_points, image_points, spread_at = checked
    in_camera = object_points @ np.asarray(R_start, np.float64).T + np.asarray(t_start, np.float64)
    errors = np.linalg.norm(_project(K, in_camera) - image_points, axis=1)
    chosen = np.flatnonzero((errors < inlier_px) & (in_camera[:, 2] > 0))  # a point behind the camera fits nothing
    if len(chosen) < min_pairs:
        return None
    rvec, _ = cv2.Rodrigues(np.asarray(R_start, np.float64))
    tvec = np.asarray(t_start, np.float64).reshape(3, 1).copy()
    return _refined_on(chosen, object_points, image_points, spread_at, K, rvec, tvec, R_start, inlier_px,
                       correct_depth, prior_deg)


def _refined_on(chosen: np.ndarray, object_points: np.ndarray, image_points: np.ndarray, spread_at: np.ndarray,
                K: np.ndarray, rvec: np.ndarray, tvec: np.ndarray, R_prior: np.ndarray, inlier_px: float,
                correct_depth: bool, prior_deg: float) -> CorrespondencePose | None:
    """The refinements ``pnp_pose`` and ``pnp_refine`` share, on the ``chosen`` inliers from (rvec, tvec)."""
    rvec_refined, tvec_refined = cv2.solvePnPRefineLM(object_points[chosen], image_points[chosen],
                                                      np.asarray(K, np.float64), None, rvec, tvec)
    R, _ = cv2.Rodrigues(rvec_refined)
    t = np.asarray(tvec_refined, np.float64).reshape(3)
    if prior_deg > 0 and t[2] > 0:
        # the noise floor: a tenth of the inlier radius, so that pairs fitting almost exactly still leave the
        # prior a say instead of an infinite weight on themselves
        R, t = rotation_prior_refine(object_points[chosen], image_points[chosen], np.asarray(K, np.float64), R, t,
                                     np.asarray(R_prior, np.float64), prior_deg, min_sigma_px=inlier_px / 10)
    if t[2] <= 0:
        return None
    if correct_depth:
        t = spread_depth_correction(object_points[chosen], spread_at[chosen], K, np.asarray(R, np.float64), t)
    return CorrespondencePose(np.asarray(R, np.float64), t, len(chosen), len(object_points))


def rotation_prior_refine(points: np.ndarray, pixels: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray,
                          R_prior: np.ndarray, prior_deg: float, min_sigma_px: float,
                          iterations: int = 5) -> tuple[np.ndarray, np.ndarray]:
    """The pose that best explains the pairs *and* stays near ``R_prior``: Gauss–Newton on the pairs'
    reprojection errors over their own noise plus the rotation's distance to the prior over ``prior_deg``
    (a maximum a posteriori estimate with an isotropic Gaussian prior on the rotation, none on the translation).

    The pairs' noise is their RMS reprojection error at the start (``R``, ``t``), per coordinate, at least
    ``min_sigma_px``: noisy pairs, or pairs spread over few pixels (a small or distant object), then constrain
    the rotation less and the prior more. Started from and returned as (R (3, 3), t (3,)); the rotation update
    is a left perturbation (camera frame)."""
    X = np.asarray(points, np.float64)
    uv = np.asarray(pixels, np.float64)
    R, t = np.asarray(R, np.float64).copy(), np.asarray(t, np.float64).copy()
    fx, fy = K[0, 0], K[1, 1]
    residual = (_project(K, X @ R.T + t) - uv).ravel()
    sigma_px = max(float(np.sqrt(np.mean(residual ** 2))), min_sigma_px)
    if not np.isfinite(sigma_px):  # a pair at the camera's depth plane: nothing to refine against
        return R, t
    sigma_prior = np.deg2rad(prior_deg)
    X, uv = np.ascontiguousarray(X), np.ascontiguousarray(uv)
    normal, gradient = np.empty((6, 6)), np.empty(6)
    for _ in range(iterations):
        if not reprojection_normal_equations(X, uv, np.ascontiguousarray(R), t, float(fx), float(fy), float(K[0, 2]),
                                             float(K[1, 2]), sigma_px, normal, gradient):
            break  # a point not in front of the camera
        # the prior's residual is the rotation vector from the prior; to first order its derivative is the identity
        prior_residual = cv2.Rodrigues(R @ R_prior.T)[0].ravel() / sigma_prior
        normal[:3, :3] += np.eye(3) / sigma_prior ** 2
        gradient[:3] += prior_residual / sigma_prior
        try:
            step = -np.linalg.solve(normal, gradient)
        except np.linalg.LinAlgError:  # degenerate pairs (e.g. all on one pixel): keep the pose reached
            break
        if not np.isfinite(step).all():
            break
        R = cv2.Rodrigues(step[:3])[0] @ R
        t = t + step[3:]
        if np.abs(step[:3]).max() < 1e-5 and np.abs(step[3:]).max() < 1e-2:  # radians, mm: converged
            break
    return R, t
