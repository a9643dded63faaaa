"""Pose-evaluation metrics as pure numpy functions (method-spec §4), symmetry-aware.

Frames: rotations are object→camera ``R_m2c`` (3, 3); a *view direction* is the unit vector from the
object origin to the camera, in the object frame: ``-R_m2c.T @ t / |t|`` for a posed object, and
``-R_m2c[2, :]`` for a template (its camera looks along +z at an origin on the optical axis).

Symmetries follow BOP ``models_info.json``: ``symmetries_discrete`` are 4×4 row-major model-frame
transforms ``S`` such that pose ``R @ S`` looks identical to ``R``; ``symmetries_continuous`` are
``{"axis": [3], "offset": [3]}`` rotations about an axis by any angle (discretised here). Only the
rotation part matters for these metrics. Unlike the paper's code, a symmetric object is never
counted correct by default: its error is the minimum over the equivalent ground-truth poses.

Accuracy rule: a query is correct at threshold ``T`` when ``error < T`` and the predicted object is
the right one (class-and-pose accuracy). Percentages are 0-100.
"""

from __future__ import annotations

import numpy as np

# nearest_rotation lives with the engine's geometry (refinement uses it too) and is re-exported here:
# ground truth from annotation tools is not exactly orthonormal (LM-O's is not), and the
# geodesic angle's arccos turns a cosine off by 0.005 into ~6°, so GT rotations are projected first.
from service.engine.geometry.rotations import geodesic_deg, nearest_rotation  # noqa: F401

DEFAULT_THRESHOLD_DEG = 15.0


def axis_angle_rotation(axis: np.ndarray, angle_deg: float | np.ndarray) -> np.ndarray:
    """Rotation(s) by ``angle_deg`` about unit ``axis`` (3,): (3, 3), or (N, 3, 3) for (N,) angles."""
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis)
    a = np.deg2rad(np.asarray(angle_deg, dtype=np.float64))
    kx = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    sin, cos = np.sin(a)[..., None, None], np.cos(a)[..., None, None]
    return np.eye(3) + sin * kx + (1 - cos) * (kx @ kx)


def symmetry_rotations(model_info: dict | None, continuous_step_deg: float = 1.0) -> np.ndarray:
    """Model-frame rotations S (incl. identity) under which the object looks the same.

    Args:
        model_info: one object's ``models_info.json`` entry (None or no symmetry keys: identity only).
        continuous_step_deg: sampling step for ``symmetries_continuous`` (360 / step rotations per axis).

    Returns:
        (S, 3, 3) float64: every discrete symmetry (and identity) combined with every sampled continuous
        one, ``R_cont @ R_disc`` as in the BOP toolkit.
    """
    info = model_info or {}
    discrete = [np.eye(3)]
    for flat in info.get("symmetries_discrete", []):
        transform = np.asarray(flat, dtype=np.float64).reshape(4, 4)
        discrete.append(transform[:3, :3])
    continuous = [np.eye(3)[None]]
    for sym in info.get("symmetries_continuous", []):
        steps = int(round(360.0 / continuous_step_deg))
        continuous.append(axis_angle_rotation(sym["axis"], np.arange(1, steps) * (360.0 / steps)))
    continuous_all = np.concatenate(continuous)
    return np.einsum("cij,djk->cdik", continuous_all, np.stack(discrete)).reshape(-1, 3, 3)


def rotation_error_deg(R_pred: np.ndarray, R_gt: np.ndarray, symmetries: np.ndarray | None = None) -> float:
    """Full 3-DoF geodesic error (degrees) between (3, 3) rotations, minimised over ``R_gt @ S``.

    Args:
        symmetries: (S, 3, 3) from :func:`symmetry_rotations`; None means no symmetry.
    """
    R_gt = np.asarray(R_gt, dtype=np.float64)
    candidates = R_gt[None] if symmetries is None else R_gt @ symmetries
    return float(np.min(geodesic_deg(np.asarray(R_pred, dtype=np.float64)[None], candidates)))


def pose_view_direction(R_m2c: np.ndarray, t_m2c_mm: np.ndarray) -> np.ndarray:
    """(3,) unit vector from the object origin to the camera, object frame: ``-R.T @ t / |t|``."""
    R = np.asarray(R_m2c, dtype=np.float64)
    t = np.asarray(t_m2c_mm, dtype=np.float64).reshape(3)
    v = -R.T @ t
    return v / np.linalg.norm(v)


def template_view_direction(R_m2c: np.ndarray) -> np.ndarray:
    """(3,) view direction of a template (origin on the optical axis): ``-R[2, :]``, the reversed camera z axis."""
    return -np.asarray(R_m2c, dtype=np.float64)[2, :].copy()


def angle_between_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle in degrees between unit vectors (..., 3) (broadcast)."""
    cos = np.sum(np.asarray(a, dtype=np.float64) * np.asarray(b, dtype=np.float64), axis=-1)
    return np.rad2deg(np.arccos(np.clip(cos, -1.0, 1.0)))


def viewpoint_error_deg(view_pred: np.ndarray, view_gt: np.ndarray, symmetries: np.ndarray | None = None) -> float:
    """Angle (degrees) between two object-frame view directions (3,), minimised over symmetries.

    The pose ``R_gt @ S`` sees the object from ``S.T @ view_gt``, so the candidates are ``S.T @ view_gt``.
    """
    view_gt = np.asarray(view_gt, dtype=np.float64)
    candidates = view_gt[None] if symmetries is None else np.einsum("sji,j->si", symmetries, view_gt)
    return float(np.min(angle_between_deg(np.asarray(view_pred, dtype=np.float64)[None], candidates)))


def oracle_rotation_error_deg(R_templates: np.ndarray, R_gt: np.ndarray, symmetries: np.ndarray | None = None) -> float:
    """Smallest :func:`rotation_error_deg` over (N, 3, 3) template poses: the best a template grid allows."""
    R_gt = np.asarray(R_gt, dtype=np.float64)
    candidates = R_gt[None] if symmetries is None else R_gt @ symmetries  # (S, 3, 3)
    # trace(A @ B.T) = sum(A * B): an (N, S) cosine table without (N, S, 3, 3) intermediates
    cos = (np.einsum("nij,sij->ns", np.asarray(R_templates, dtype=np.float64), candidates) - 1) / 2
    return float(np.rad2deg(np.arccos(np.clip(cos.max(), -1.0, 1.0))))


def oracle_viewpoint_error_deg(views_templates: np.ndarray, view_gt: np.ndarray,
                               symmetries: np.ndarray | None = None) -> float:
    """Smallest :func:`viewpoint_error_deg` over (N, 3) template view directions."""
    view_gt = np.asarray(view_gt, dtype=np.float64)
    candidates = view_gt[None] if symmetries is None else np.einsum("sji,j->si", symmetries, view_gt)  # (S, 3)
    return float(angle_between_deg(np.asarray(views_templates, dtype=np.float64)[:, None], candidates[None]).min())


def class_and_pose_accuracy(errors_deg: np.ndarray, class_correct: np.ndarray,
                            threshold_deg: float = DEFAULT_THRESHOLD_DEG) -> float:
    """Percent of queries with ``error < threshold`` AND the right class; (N,) inputs; NaN for N = 0."""
    errors_deg = np.asarray(errors_deg, dtype=np.float64)
    class_correct = np.asarray(class_correct, dtype=bool)
    if errors_deg.size == 0:
        return float("nan")
    return float(100.0 * np.mean((errors_deg < threshold_deg) & class_correct))


def accuracy_curve(errors_deg: np.ndarray, class_correct: np.ndarray, thresholds_deg: np.ndarray) -> np.ndarray:
    """Class-and-pose accuracy (percent) at each threshold: (T,)."""
    return np.array([class_and_pose_accuracy(errors_deg, class_correct, t) for t in thresholds_deg])


def summarise(errors_deg: np.ndarray, pred_obj: np.ndarray, gt_obj: np.ndarray,
              threshold_deg: float = DEFAULT_THRESHOLD_DEG) -> dict:
    """Scores of a set of queries.

    Args:
        errors_deg: (N,) pose error of each query's top prediction w.r.t. its GT (whatever object it predicted).
        pred_obj, gt_obj: (N,) predicted and true object ids.

    Returns:
        ``n``; ``acc`` (class-and-pose accuracy, %); ``class_accuracy`` (%); ``pose_acc_given_class``
        (% of right-class queries with error < threshold); ``median_error_deg`` (over right-class
        queries; NaN when none); ``median_error_all_deg`` (over all queries). NaN where undefined.
    """
    errors_deg = np.asarray(errors_deg, dtype=np.float64)
    correct = np.asarray(pred_obj) == np.asarray(gt_obj)
    n = int(errors_deg.size)
    nan = float("nan")
    right = errors_deg[correct]
    return {
        "n": n,
        "acc": class_and_pose_accuracy(errors_deg, correct, threshold_deg),
        "class_accuracy": float(100.0 * correct.mean()) if n else nan,
        "pose_acc_given_class": float(100.0 * np.mean(right < threshold_deg)) if right.size else nan,
        "median_error_deg": float(np.median(right)) if right.size else nan,
        "median_error_all_deg": float(np.median(errors_deg)) if n else nan,
    }


def confusion_matrix(pred_obj: np.ndarray, gt_obj: np.ndarray, labels: list[int]) -> np.ndarray:
    """(L, L) int counts: row = true object, column = predicted object, in ``labels`` order."""
    position = {label: i for i, label in enumerate(labels)}
    out = np.zeros((len(labels), len(labels)), dtype=np.int64)
    for p, g in zip(pred_obj, gt_obj):
        out[position[int(g)], position[int(p)]] += 1
    return out


# ---------------------------------------------------------------- confidence (calibration) metrics
def auroc(scores: np.ndarray, labels: np.ndarray) -> float:
    """Area under the ROC curve of ``scores`` for boolean ``labels`` (ties count half); NaN without both
    classes."""
    scores, labels = np.asarray(scores, np.float64), np.asarray(labels, bool)
    positives, negatives = int(labels.sum()), int((~labels).sum())
    if positives == 0 or negatives == 0:
        return float("nan")
    order = np.argsort(scores, kind="stable")
    ranks = np.empty(len(scores))
    sorted_scores = scores[order]
    # average ranks over ties (1-based)
    _, first, counts = np.unique(sorted_scores, return_index=True, return_counts=True)
    mean_rank = first + (counts + 1) / 2.0
    ranks[order] = np.repeat(mean_rank, counts)
    return float((ranks[labels].sum() - positives * (positives + 1) / 2.0) / (positives * negatives))


def reliability_bins(probabilities: np.ndarray, labels: np.ndarray, bins: int = 10) -> list[dict]:
    """Equal-width bins of predicted probability: each bin's count, mean prediction and observed rate."""
    probabilities, labels = np.asarray(probabilities, np.float64), np.asarray(labels, bool)
    which = np.clip((probabilities * bins).astype(int), 0, bins - 1)
    out = []
    for b in range(bins):
        inside = which == b
        count = int(inside.sum())
        out.append({"low": b / bins, "high": (b + 1) / bins, "count": count,
                    "mean_confidence": float(probabilities[inside].mean()) if count else None,
                    "accuracy": float(labels[inside].mean()) if count else None})
    return out


def expected_calibration_error(probabilities: np.ndarray, labels: np.ndarray, bins: int = 10) -> float:
    """ECE: the count-weighted mean |observed rate − mean prediction| over equal-width bins (0-1)."""
    total = len(np.asarray(labels))
    if total == 0:
        return float("nan")
    return float(sum(b["count"] / total * abs(b["accuracy"] - b["mean_confidence"])
                     for b in reliability_bins(probabilities, labels, bins) if b["count"]))


def risk_coverage(probabilities: np.ndarray, labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Keeping the answers most confident first: (coverage, accuracy of the kept) after each answer kept."""
    probabilities, labels = np.asarray(probabilities, np.float64), np.asarray(labels, bool)
    order = np.argsort(-probabilities, kind="stable")
    kept = np.arange(1, len(order) + 1)
    return kept / max(len(order), 1), np.cumsum(labels[order]) / kept


def kept_at_threshold(probabilities: np.ndarray, labels: np.ndarray, threshold: float) -> dict:
    """Coverage and accuracy of the answers with probability >= ``threshold`` (percentages 0-100)."""
    probabilities, labels = np.asarray(probabilities, np.float64), np.asarray(labels, bool)
    kept = probabilities >= threshold
    return {"threshold": threshold, "coverage": round(100 * float(kept.mean()), 1) if len(kept) else None,
            "kept_accuracy": round(100 * float(labels[kept].mean()), 1) if kept.any() else None}
