"""Confidence: a calibrated estimate of P(right object and rotation error < 15°) for one answer.

The engine knows more at answer time than the best score: how far the best template is ahead of the best
template of *another object* and of the same object at *another pose*, whether the other good templates
agree with its pose, how much of the crop the template covers, and how far the alignment pass had to move
the crop. ``match_evidence`` reads these from the exact-scored templates (pure numpy, no I/O); a logistic
model over them (``Calibrator``), fitted on synthetic renders by ``model_export.calibrate`` and stored in the
model's manifest, turns them into a probability. A model without a calibration answers ``confidence`` None.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from service.engine.geometry import geodesic_deg

EVIDENCE = ("score", "object_gap", "pose_gap", "agreement", "coverage", "shift_cells", "log_scale")
OTHER_POSE_DEG = 30.0  # a template this far from the candidate's pose is "another pose"
AGREE_DEG = 20.0  # the good templates within this angle of the candidate's pose agree with it
AGREE_POOL = 10  # how many of the object's best templates vote on agreement


def match_evidence(candidate: int, scores: np.ndarray, objects: np.ndarray, rotations: np.ndarray,
                   coverage: np.ndarray, shift_cells: float = 0.0, scale: float = 1.0) -> np.ndarray:
    """The evidence vector (``EVIDENCE`` order) for scored template ``candidate``.

    Args:
        candidate: position of the candidate in the arrays below.
        scores: (M,) exact scores of every template the cascade scored for this query.
        objects: (M,) object slot of each.
        rotations: (M, 3, 3) each template's crop-frame rotation.
        coverage: (M,) share of the grid each template's mask covers.
        shift_cells, scale: the alignment warp applied before these scores (0 and 1 without one).
    """
    score = float(scores[candidate])
    same = objects == objects[candidate]
    others = scores[~same]
    object_gap = score - (float(others.max()) if len(others) else 0.0)
    angles = geodesic_deg(rotations[same], rotations[candidate][None])
    same_scores = scores[same]
    other_pose = same_scores[angles > OTHER_POSE_DEG]
    pose_gap = score - (float(other_pose.max()) if len(other_pose) else 0.0)
    pool = np.argsort(-same_scores, kind="stable")[:AGREE_POOL]
    agreement = float(np.mean(angles[pool] <= AGREE_DEG))
    return np.array([score, object_gap, pose_gap, agreement, float(coverage[candidate]), float(shift_cells),
                     abs(float(np.log(scale)))], np.float64)


@dataclass(frozen=True)
class Calibrator:
    """Logistic model over standardised evidence: P = sigmoid(w · (x − mean) / scale + bias).

    ``features`` names the evidence used, in order (a subset of ``EVIDENCE``)."""

    features: tuple[str, ...]
    mean: np.ndarray
    scale: np.ndarray
    weights: np.ndarray
    bias: float

    def __post_init__(self) -> None:
        unknown = set(self.features) - set(EVIDENCE)
        if unknown:
            raise ValueError(f"unknown evidence {sorted(unknown)}; known: {EVIDENCE}")
        n = len(self.features)
        if not (self.mean.shape == self.scale.shape == self.weights.shape == (n,)) or not np.all(self.scale > 0):
            raise ValueError("calibration mean, scale and weights must be one positive-scale value per feature")

    @classmethod
    def from_manifest(cls, block: dict | None) -> "Calibrator | None":
        """The manifest's ``confidence`` block, or None when the model has none."""
        if not block:
            return None
        return cls(tuple(block["features"]), np.asarray(block["mean"], np.float64),
                   np.asarray(block["scale"], np.float64), np.asarray(block["weights"], np.float64),
                   float(block["bias"]))

    def to_manifest(self) -> dict:
        return {"features": list(self.features), "mean": self.mean.tolist(), "scale": self.scale.tolist(),
                "weights": self.weights.tolist(), "bias": self.bias}

    def columns(self) -> list[int]:
        return [EVIDENCE.index(name) for name in self.features]

    def probability(self, evidence: np.ndarray) -> np.ndarray:
        """P(right) for (..., len(EVIDENCE)) evidence vectors."""
        x = (np.asarray(evidence, np.float64)[..., self.columns()] - self.mean) / self.scale
        return 1.0 / (1.0 + np.exp(-(x @ self.weights + self.bias)))
