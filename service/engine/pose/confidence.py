"""Confidence: a calibrated estimate of P(right object and rotation error < 15°) for one answer.

The engine knows more at answer time than the best score: how far the best template is ahead of the best
template of *another object* and of the same object at *another pose*, whether the other good templates
agree with its pose, how much of the crop the template covers, how far the alignment pass had to move
the crop, how many of its patch pairs the pose from correspondences kept, and whether the query came with K
(without, the engine answers from another path). ``match_evidence`` reads these
from the exact-scored templates and the pose's solve (pure numpy, no I/O); a logistic model over them
(``Calibrator``, linear or through one small hidden layer), fitted on synthetic renders by
``model_export.calibrate`` and stored in the model's manifest, turns them into a probability. A model without a
calibration answers ``confidence`` None.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

EVIDENCE = ("score", "object_gap", "pose_gap", "agreement", "coverage", "shift_cells", "log_scale", "median_gap",
            "align_gain", "log_object_gap", "log_pose_gap", "log_pair_inliers", "pair_inlier_share", "without_k")
GAP_FLOOR = 1e-3  # the log gaps read a gap below this (a tie, or a worse candidate) as this
OTHER_POSE_DEG = 30.0  # a template this far from the candidate's pose is "another pose"
AGREE_DEG = 20.0  # the good templates within this angle of the candidate's pose agree with it
AGREE_POOL = 10  # how many of the object's best templates vote on agreement


def match_evidence(candidate: int, scores: np.ndarray, objects: np.ndarray, rotations: np.ndarray,
                   coverage: np.ndarray, shift_cells: float = 0.0, scale: float = 1.0,
                   align_gain: float = 0.0, pair_inliers: int = 0, pairs: int = 0,
                   without_k: bool = False) -> np.ndarray:
    """The evidence vector (``EVIDENCE`` order) for scored template ``candidate``.

    Args:
        candidate: position of the candidate in the arrays below.
        scores: (M,) exact scores of every template the cascade scored for this query.
        objects: (M,) object slot of each.
        rotations: (M, 3, 3) each template's crop-frame rotation.
        coverage: (M,) share of the grid each template's mask covers.
        shift_cells, scale: the alignment warp applied before these scores (0 and 1 without one).
        align_gain: how much the alignment raised the best score (0 without a re-crop).
        pair_inliers, pairs: the pose from correspondences' inliers among its cell pairs (0 and 0 where it was
            not solved): geometric agreement, which no score measures.
        without_k: the query came without intrinsics, so the engine answered in the crop's frame and solved the
            pairs in a virtual camera: the same evidence then means a different chance of being right.

    ``median_gap`` is the candidate's lead over the median template of its object the cascade scored: the
    object's own score level for this query, which differs from object to object. The log gaps let a
    linear model weigh the first hundredths of a lead more than the next.
    """
    score = float(scores[candidate])
    same = objects == objects[candidate]
    others = scores[~same]
    object_gap = score - (float(others.max()) if len(others) else 0.0)
    # cos of the angle between the candidate's pose and each same-object template's: (trace(R_a R_bᵀ) − 1) / 2
    cosines = ((rotations[same] * rotations[candidate]).sum(axis=(1, 2)) - 1.0) / 2.0
    same_scores = scores[same]
    other_pose = same_scores[cosines < _COS_OTHER_POSE]
    pose_gap = score - (float(other_pose.max()) if len(other_pose) else 0.0)
    order = np.argsort(-same_scores, kind="stable")
    pool = order[:AGREE_POOL]
    agreement = float(np.count_nonzero(cosines[pool] >= _COS_AGREE)) / len(pool)
    middle = same_scores[order[[(len(order) - 1) // 2, len(order) // 2]]]
    median_gap = score - float(middle.mean())
    return np.array([score, object_gap, pose_gap, agreement, float(coverage[candidate]), float(shift_cells),
                     abs(float(np.log(scale))), median_gap, float(align_gain), np.log(max(object_gap, GAP_FLOOR)),
                     np.log(max(pose_gap, GAP_FLOOR)), float(np.log1p(pair_inliers)),
                     pair_inliers / pairs if pairs else 0.0, float(without_k)], np.float64)


_COS_OTHER_POSE = float(np.cos(np.deg2rad(OTHER_POSE_DEG)))
_COS_AGREE = float(np.cos(np.deg2rad(AGREE_DEG)))


@dataclass(frozen=True)
class Calibrator:
    """Logistic model over standardised evidence, optionally through one hidden tanh layer:

    - without one: P = sigmoid(w · z + bias), z = (x − mean) / scale;
    - with ``hidden_weights`` (n, H) and ``hidden_bias`` (H,): P = sigmoid(w · tanh(z @ hidden_weights +
      hidden_bias) + bias), ``weights`` then one per hidden unit. The hidden layer lets the evidence combine
      (a large pose gap means more with many pair inliers than with few), which a linear model cannot.

    ``features`` names the evidence used, in order (a subset of ``EVIDENCE``)."""

    features: tuple[str, ...]
    mean: np.ndarray
    scale: np.ndarray
    weights: np.ndarray
    bias: float
    hidden_weights: np.ndarray | None = None
    hidden_bias: np.ndarray | None = None
    _columns: np.ndarray = field(init=False, repr=False, compare=False)  # EVIDENCE positions of ``features``

    def __post_init__(self) -> None:
        unknown = set(self.features) - set(EVIDENCE)
        if unknown:
            raise ValueError(f"unknown evidence {sorted(unknown)}; known: {EVIDENCE}")
        n = len(self.features)
        if not (self.mean.shape == self.scale.shape == (n,)) or not np.all(self.scale > 0):
            raise ValueError("calibration mean and scale must be one value per feature, the scale positive")
        if self.hidden_weights is None and self.hidden_bias is None:
            if self.weights.shape != (n,):
                raise ValueError("a linear calibration has one weight per feature")
        elif self.hidden_weights is None or self.hidden_bias is None:
            raise ValueError("a hidden layer needs both its weights and its bias")
        elif not (self.hidden_weights.ndim == 2 and self.hidden_weights.shape[0] == n
                  and self.hidden_bias.shape == self.weights.shape == self.hidden_weights.shape[1:]):
            raise ValueError("a hidden layer's weights are (features, units), its bias and the output weights "
                             "one per unit")
        # found once, not at every answer
        object.__setattr__(self, "_columns", np.array([EVIDENCE.index(name) for name in self.features], np.intp))

    @classmethod
    def from_manifest(cls, block: dict | None) -> Calibrator | None:
        """The manifest's ``confidence`` block, or None when the model has none."""
        if not block:
            return None
        hidden = block.get("hidden")
        return cls(tuple(block["features"]), np.asarray(block["mean"], np.float64),
                   np.asarray(block["scale"], np.float64), np.asarray(block["weights"], np.float64),
                   float(block["bias"]),
                   None if hidden is None else np.asarray(hidden["weights"], np.float64),
                   None if hidden is None else np.asarray(hidden["bias"], np.float64))

    def to_manifest(self) -> dict:
        block = {"features": list(self.features), "mean": self.mean.tolist(), "scale": self.scale.tolist(),
                 "weights": self.weights.tolist(), "bias": self.bias}
        if self.hidden_weights is not None and self.hidden_bias is not None:
            block["hidden"] = {"weights": self.hidden_weights.tolist(), "bias": self.hidden_bias.tolist()}
        return block

    def probability(self, evidence: np.ndarray) -> np.ndarray:
        """P(right) for (..., len(EVIDENCE)) evidence vectors."""
        x = (np.asarray(evidence, np.float64)[..., self._columns] - self.mean) / self.scale
        if self.hidden_weights is not None:
            x = np.tanh(x @ self.hidden_weights + self.hidden_bias)
        return 1.0 / (1.0 + np.exp(-(x @ self.weights + self.bias)))
