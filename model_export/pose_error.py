"""The BOP Challenge's 6D pose errors and recalls (BOP19 yardstick): MSSD, MSPD, ADD, ADI, AR and pose matching.

Written from the definitions of the BOP Challenge 2019 (bop.felk.cvut.cz/challenges/bop-challenge-2019) and the
reference implementation, the MIT-licensed ``thodan/bop_toolkit`` (``bop_toolkit_lib/pose_error.py``,
``misc.get_symmetry_transformations``, ``pose_matching.match_poses``, ``score.calc_localization_scores`` and
``scripts/eval_calc_errors.py`` / ``eval_calc_scores.py``); the code here is our own, in plain numpy (scipy's KD-tree
for ADI when it is installed).

Conventions: a pose maps model points to the camera, ``X_cam = R @ X + t``, with t in mm (BOP's); K is the
3x3 pinhole intrinsics of the full image. A symmetry is a dict ``{"R": (3, 3), "t": (3,)}`` (mm) applied to the
model before the ground-truth pose: ``X -> R_g (S_R X + S_t) + t_g``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

# BOP19's thresholds of correctness: MSSD in fractions of the object diameter, MSPD in pixels at an image 640 px
# wide (the px thresholds scale with image width / 640); the same floats bop_toolkit's np.arange gives.
MSSD_THRESHOLDS = np.arange(0.05, 0.51, 0.05)
MSPD_THRESHOLDS = np.arange(5, 51, 5).astype(np.float64)
MSPD_REFERENCE_WIDTH = 640.0
ADD_THRESHOLD = 0.1  # ADD(-S) is correct below this fraction of the diameter
MAX_SYM_DISC_STEP = 0.01  # continuous symmetries: largest vertex travel between samples, fraction of the diameter
_SYMMETRY_CHUNK = 64  # symmetries evaluated at once in mssd/mspd (bounds the (S, N, 3) temporary)
_NN_CHUNK = 2048  # query points per block in the numpy nearest-neighbour fallback of adi


# ------------------------------------------------------------------------------------------ symmetries
def axis_rotation(angle: float, axis: np.ndarray) -> np.ndarray:
    """(3, 3) rotation by ``angle`` radians about ``axis`` (normalised here; Rodrigues' formula)."""
    axis = np.asarray(axis, np.float64).reshape(3)
    axis = axis / np.linalg.norm(axis)
    cos, sin = np.cos(angle), np.sin(angle)
    cross = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    return cos * np.eye(3) + (1.0 - cos) * np.outer(axis, axis) + sin * cross


def symmetry_transformations(model_info: dict, max_sym_disc_step: float = MAX_SYM_DISC_STEP) -> list[dict]:
    """The symmetry transformations of one ``models_info.json`` entry, identity first.

    Why: MSSD and MSPD take the minimum over these, so a pose that differs from the truth by a symmetry of the
    object's shape is not an error. As bop_toolkit's ``get_symmetry_transformations``:

    * discrete: the identity, then each 4x4 of ``symmetries_discrete`` (row-major, translation in mm);
    * continuous: each ``{axis, offset}`` of ``symmetries_continuous`` is sampled at ``n = ceil(pi / step)``
      rotations ``2 pi i / n`` about the axis through ``offset`` (``t = offset - R @ offset``): a vertex at most
      half a diameter from the axis then moves at most ``step`` x diameter between samples;
    * with continuous ones, every pair (continuous C after discrete D) is one transformation:
      ``R = C_R D_R``, ``t = C_R D_t + C_t``; without, the discrete list as is.

    Returns:
        list of ``{"R": (3, 3) float64, "t": (3,) float64}``.
    """
    discrete = [{"R": np.eye(3), "t": np.zeros(3)}]
    for sym in model_info.get("symmetries_discrete", []) or []:
        matrix = np.asarray(sym, np.float64).reshape(4, 4)
        discrete.append({"R": matrix[:3, :3].copy(), "t": matrix[:3, 3].copy()})
    continuous = []
    for sym in model_info.get("symmetries_continuous", []) or []:
        offset = np.asarray(sym["offset"], np.float64).reshape(3)
        steps = int(np.ceil(np.pi / max_sym_disc_step))
        for i in range(steps):
            R = axis_rotation(i * 2.0 * np.pi / steps, np.asarray(sym["axis"], np.float64))
            continuous.append({"R": R, "t": offset - R @ offset})
    if not continuous:
        return discrete
    return [{"R": c["R"] @ d["R"], "t": c["R"] @ d["t"] + c["t"]} for d in discrete for c in continuous]


def is_symmetric(model_info: dict) -> bool:
    """Whether a ``models_info.json`` entry lists any symmetry (the choice between ADD and ADI)."""
    return bool(model_info.get("symmetries_discrete") or model_info.get("symmetries_continuous"))


def _stack(syms: Sequence[dict]) -> tuple[np.ndarray, np.ndarray]:
    if not len(syms):
        return np.eye(3)[None], np.zeros((1, 3))
    return (np.stack([np.asarray(s["R"], np.float64).reshape(3, 3) for s in syms]),
            np.stack([np.asarray(s["t"], np.float64).reshape(3) for s in syms]))


# ------------------------------------------------------------------------------------------ geometry
def transform_points(pts: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(N, 3) model points in mm -> (N, 3) camera points, ``R @ x + t``."""
    return np.asarray(pts, np.float64) @ np.asarray(R, np.float64).reshape(3, 3).T + np.asarray(t, np.float64).reshape(3)


def project_points(pts: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(N, 3) model points -> (N, 2) pixel coordinates of ``K (R x + t)`` (pinhole, no distortion)."""
    cam = transform_points(pts, R, t) @ np.asarray(K, np.float64).reshape(3, 3).T
    return cam[:, :2] / cam[:, 2:3]


def _gt_sym_poses(R_g: np.ndarray, t_g: np.ndarray, syms: Sequence[dict]) -> tuple[np.ndarray, np.ndarray]:
    """(S, 3, 3), (S, 3): the ground-truth pose after each symmetry, ``(R_g S_R, R_g S_t + t_g)``."""
    sym_R, sym_t = _stack(syms)
    R_g = np.asarray(R_g, np.float64).reshape(3, 3)
    return R_g @ sym_R, sym_t @ R_g.T + np.asarray(t_g, np.float64).reshape(3)


# ------------------------------------------------------------------------------------------ pose errors
def mssd(R_e: np.ndarray, t_e: np.ndarray, R_g: np.ndarray, t_g: np.ndarray, pts: np.ndarray,
         syms: Sequence[dict]) -> float:
    """Maximum Symmetry-aware Surface Distance (mm): ``min_S max_x |(R_e x + t_e) - (R_g (S x) + t_g)|``.

    Why the maximum: it is what matters for robotic grasping (the worst vertex), and the minimum over the
    symmetries makes indistinguishable poses equal. ``syms`` as :func:`symmetry_transformations` gives them.
    """
    pts = np.asarray(pts, np.float64)
    est = transform_points(pts, R_e, t_e)
    Rs, ts = _gt_sym_poses(R_g, t_g, syms)
    best = np.inf
    for start in range(0, len(Rs), _SYMMETRY_CHUNK):
        gt = np.einsum("sij,nj->sni", Rs[start:start + _SYMMETRY_CHUNK], pts) + ts[start:start + _SYMMETRY_CHUNK, None]
        best = min(best, float(np.linalg.norm(gt - est[None], axis=2).max(axis=1).min()))
    return best


def mspd(R_e: np.ndarray, t_e: np.ndarray, R_g: np.ndarray, t_g: np.ndarray, K: np.ndarray, pts: np.ndarray,
         syms: Sequence[dict]) -> float:
    """Maximum Symmetry-aware Projection Distance (px): ``min_S max_x |proj(R_e x + t_e) - proj(R_g (S x) + t_g)|``.

    Why: what an RGB-only method can be judged on (the error along the line of sight barely changes the image),
    the worst vertex, symmetries forgiven as in :func:`mssd`.
    """
    pts = np.asarray(pts, np.float64)
    K = np.asarray(K, np.float64).reshape(3, 3)
    est = project_points(pts, K, R_e, t_e)
    Rs, ts = _gt_sym_poses(R_g, t_g, syms)
    best = np.inf
    for start in range(0, len(Rs), _SYMMETRY_CHUNK):
        cam = np.einsum("sij,nj->sni", Rs[start:start + _SYMMETRY_CHUNK], pts) + ts[start:start + _SYMMETRY_CHUNK, None]
        pix = cam @ K.T
        gt = pix[..., :2] / pix[..., 2:3]
        best = min(best, float(np.linalg.norm(gt - est[None], axis=2).max(axis=1).min()))
    return best


def add(R_e: np.ndarray, t_e: np.ndarray, R_g: np.ndarray, t_g: np.ndarray, pts: np.ndarray) -> float:
    """ADD, the Average Distance of corresponding model points (mm; Hinterstoisser et al., ACCV'12):
    ``mean_x |(R_e x + t_e) - (R_g x + t_g)|``, for objects without indistinguishable views."""
    return float(np.linalg.norm(transform_points(pts, R_e, t_e) - transform_points(pts, R_g, t_g), axis=1).mean())


def nearest_distances(queries: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(M,) distance of each of ``queries`` (M, 3) to its nearest neighbour among ``points`` (N, 3): scipy's
    KD-tree when installed, else blocks of brute force (``_NN_CHUNK`` queries at a time, bounded memory)."""
    queries, points = np.asarray(queries, np.float64), np.asarray(points, np.float64)
    try:
        from scipy.spatial import cKDTree
    except ImportError:
        cKDTree = None
    if cKDTree is not None:
        return np.asarray(cKDTree(points).query(queries, k=1)[0], np.float64)
    norms = (points ** 2).sum(1)
    out = np.empty(len(queries))
    for start in range(0, len(queries), _NN_CHUNK):
        block = queries[start:start + _NN_CHUNK]
        squared = (block ** 2).sum(1)[:, None] + norms[None, :] - 2.0 * block @ points.T
        out[start:start + _NN_CHUNK] = np.sqrt(np.maximum(squared.min(axis=1), 0.0))
    return out


def adi(R_e: np.ndarray, t_e: np.ndarray, R_g: np.ndarray, t_g: np.ndarray, pts: np.ndarray) -> float:
    """ADI (ADD-S), the average distance to the nearest model point (mm; Hinterstoisser et al., ACCV'12), for
    objects with indistinguishable views: as bop_toolkit, for each vertex in the ground-truth pose, the distance to
    the nearest vertex in the estimated pose, averaged."""
    return float(nearest_distances(transform_points(pts, R_g, t_g), transform_points(pts, R_e, t_e)).mean())


def add_or_adi(R_e: np.ndarray, t_e: np.ndarray, R_g: np.ndarray, t_g: np.ndarray, pts: np.ndarray,
               symmetric: bool) -> float:
    """ADD(-S) (mm): :func:`adi` for an object with any symmetry, else :func:`add`."""
    return adi(R_e, t_e, R_g, t_g, pts) if symmetric else add(R_e, t_e, R_g, t_g, pts)


# ------------------------------------------------------------------------------------------ recall
def recall_curve(errors: np.ndarray, thresholds: np.ndarray) -> np.ndarray:
    """(T,) share of ``errors`` strictly below each threshold (errors already normalised like the thresholds;
    inf or NaN, e.g. a target without an estimate, is wrong at every threshold). Empty errors -> zeros."""
    errors = np.asarray(errors, np.float64).reshape(-1)
    thresholds = np.asarray(thresholds, np.float64).reshape(-1)
    if errors.size == 0:
        return np.zeros(len(thresholds))
    finite = np.where(np.isnan(errors), np.inf, errors)
    return (finite[None, :] < thresholds[:, None]).mean(axis=1)


def average_recall(errors: np.ndarray, thresholds: np.ndarray) -> float:
    """The mean of :func:`recall_curve` over the thresholds (BOP's AR of one error function)."""
    return float(recall_curve(errors, thresholds).mean())


def mssd_normalised(errors_mm: ArrayLike, diameters_mm: ArrayLike) -> np.ndarray:
    """MSSD errors as fractions of each target's object diameter (what :data:`MSSD_THRESHOLDS` compare with)."""
    return np.asarray(errors_mm, np.float64) / np.asarray(diameters_mm, np.float64)


def mspd_normalised(errors_px: ArrayLike, image_widths: ArrayLike) -> np.ndarray:
    """MSPD errors at a 640 px wide image (``e * 640 / width``), so that :data:`MSPD_THRESHOLDS` (5..50 px) scale
    with the image width as BOP's (bop_toolkit scales the error, the same comparison)."""
    return np.asarray(errors_px, np.float64) * MSPD_REFERENCE_WIDTH / np.asarray(image_widths, np.float64)


def ar_mssd(errors_mm: ArrayLike, diameters_mm: ArrayLike) -> float:
    """AR_MSSD of per-target errors (one error per target, inf when missing): mean recall at 0.05..0.50 d."""
    return average_recall(mssd_normalised(errors_mm, diameters_mm), MSSD_THRESHOLDS)


def ar_mspd(errors_px: ArrayLike, image_widths: ArrayLike) -> float:
    """AR_MSPD of per-target errors (one error per target, inf when missing): mean recall at 5..50 px x width/640."""
    return average_recall(mspd_normalised(errors_px, image_widths), MSPD_THRESHOLDS)


# ------------------------------------------------------------------------------------------ pose matching
def match_poses(errors: np.ndarray, scores: np.ndarray, threshold: float, max_estimates: int = 0,
                gt_valid: np.ndarray | None = None) -> np.ndarray:
    """BOP's greedy matching of one (image, object)'s estimates to its ground-truth instances at one threshold.

    As bop_toolkit's ``pose_matching.match_poses``: the estimates in order of decreasing score (a stable sort: ties
    keep their order), only the first ``max_estimates`` (0: all); each takes, among the valid GT instances not
    matched yet, the one with the lowest error strictly below ``threshold`` (the first such on ties), if any.

    Args:
        errors: (n_est, n_gt) errors, normalised like ``threshold`` (inf where not computed).
        scores: (n_est,) the estimates' scores.
        threshold: the threshold of correctness.
        max_estimates: keep at most this many best-scored estimates (0: all).
        gt_valid: (n_gt,) bool, the GT instances that can be matched (None: all).

    Returns:
        (n_gt,) int: the index (into ``errors``' rows) of the estimate matched to each GT instance, -1 for none.
    """
    errors = np.asarray(errors, np.float64).reshape(len(scores), -1)
    n_gt = errors.shape[1]
    valid = np.ones(n_gt, bool) if gt_valid is None else np.asarray(gt_valid, bool).reshape(n_gt)
    order = sorted(range(len(scores)), key=lambda i: float(scores[i]), reverse=True)
    if max_estimates > 0:
        order = order[:max_estimates]
    matched = np.full(n_gt, -1, dtype=np.int64)
    for est in order:
        best_gt, best_error = -1, float(threshold)
        for gt in range(n_gt):
            if valid[gt] and matched[gt] < 0 and errors[est, gt] < best_error:
                best_gt, best_error = gt, float(errors[est, gt])
        if best_gt >= 0:
            matched[best_gt] = est
    return matched


@dataclass
class MatchGroup:
    """One (image, object) of a localization evaluation: its estimates' errors to its GT instances.

    Attributes:
        obj_id: the object.
        errors: (n_est, n_gt) normalised errors of the kept estimates (inf where not computed); n_est may be 0.
        scores: (n_est,) their scores.
        gt_valid: (n_gt,) bool, the GT instances that are targets (each valid one counts once in the recall).
    """

    obj_id: int
    errors: np.ndarray
    scores: np.ndarray
    gt_valid: np.ndarray

    @property
    def n_targets(self) -> int:
        return int(np.count_nonzero(self.gt_valid))


def matched_recalls(groups: Sequence[MatchGroup], thresholds: np.ndarray) -> tuple[np.ndarray, int]:
    """True positives at each threshold over all ``groups`` (pooled, as ``score.calc_localization_scores``), and the
    number of targets: a valid GT instance is a true positive when :func:`match_poses` gives it an estimate.

    Returns:
        ((T,) int true-positive counts, number of targets); recall = counts / targets.
    """
    thresholds = np.asarray(thresholds, np.float64).reshape(-1)
    hits = np.zeros(len(thresholds), np.int64)
    targets = 0
    for group in groups:
        targets += group.n_targets
        if len(group.scores) == 0:
            continue
        for i, threshold in enumerate(thresholds):
            hits[i] += int(np.count_nonzero(match_poses(group.errors, group.scores, threshold, 0, group.gt_valid) >= 0))
    return hits, targets


def matched_average_recall(groups: Sequence[MatchGroup], thresholds: np.ndarray) -> tuple[float, np.ndarray]:
    """(AR, (T,) recall at each threshold) of the pooled ``groups``; (0, zeros) without targets."""
    hits, targets = matched_recalls(groups, thresholds)
    if targets == 0:
        return 0.0, np.zeros(len(hits))
    curve = hits / targets
    return float(curve.mean()), curve
