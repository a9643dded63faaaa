"""Detection confidence: a calibrated estimate of P(the box holds the object at IoU ≥ 0.5) for one detection,
a logistic model over what the detector knew (``DETECTION_EVIDENCE``), fitted on synthetic scenes by
``model_export.calibrate_detection`` and stored as the manifest's ``detection_confidence`` block. A model
without one answers ``confidence`` None and ranks detections by their proposal score."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# proposal: the cell head's window mean; pose_confidence: the pose engine's confidence at the proposal (0 when
# uncalibrated); score: its best template score; rank: the proposal's place among its object's in the frame
DETECTION_EVIDENCE = ("proposal", "pose_confidence", "score", "rank")


@dataclass(frozen=True)
class DetectionCalibrator:
    """P = sigmoid(weights · (x − mean) / scale + bias) over ``DETECTION_EVIDENCE``."""

    mean: np.ndarray
    scale: np.ndarray
    weights: np.ndarray
    bias: float

    def __post_init__(self) -> None:
        n = len(DETECTION_EVIDENCE)
        if not (self.mean.shape == self.scale.shape == self.weights.shape == (n,)) or not np.all(self.scale > 0):
            raise ValueError(f"a detection calibration has {n} means, positive scales and weights")

    @classmethod
    def from_manifest(cls, block: dict | None) -> DetectionCalibrator | None:
        if not block:
            return None
        if tuple(block.get("features", ())) != DETECTION_EVIDENCE:
            raise ValueError(f"detection_confidence features must be {list(DETECTION_EVIDENCE)}")
        return cls(np.asarray(block["mean"], np.float64), np.asarray(block["scale"], np.float64),
                   np.asarray(block["weights"], np.float64), float(block["bias"]))

    def to_manifest(self) -> dict:
        return {"features": list(DETECTION_EVIDENCE), "mean": self.mean.tolist(), "scale": self.scale.tolist(),
                "weights": self.weights.tolist(), "bias": self.bias}

    def probability(self, evidence: np.ndarray) -> np.ndarray:
        """(..., len(DETECTION_EVIDENCE)) → (...) probabilities."""
        z = (np.asarray(evidence, np.float64) - self.mean) / self.scale
        return 1.0 / (1.0 + np.exp(-(z @ self.weights + self.bias)))
