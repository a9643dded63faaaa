"""Cell heads: per object, a logistic model of "this descriptor cell shows the object" over one descriptor
cell, fitted when the detector first needs it (pure numpy).

The positives are the object's own template cells (its bank's masked rows). The negatives are cells of real
background images (the model's ``detector_background.npy``, which ``model_export.detector_background`` writes; a
model without one gets procedural clutter instead) and the template cells of the other served objects, which in
a cluttered scene are the likeliest look-alikes. The head learns which directions of the descriptor tell the
object apart, which the template scores, made to compare poses of one object, do not."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from service.engine.logistic import fit_standardised

logger = logging.getLogger(__name__)

BACKGROUND_FILE = "detector_background.npy"  # (N, D) int8 unit rows × 127, in the model's folder
POSITIVES = 12_000  # template cells of the object a head is fitted on, at most
OTHER_CELLS = 36_000  # template cells of the other served objects, at most, spread evenly over them
OTHER_OBJECTS = 32  # other objects whose cells a head sees, at most (the first by id)
PROCEDURAL_IMAGES = 96
L2 = 1e-3


def unit_rows(x: np.ndarray) -> np.ndarray:
    """Rows of ``x`` as float32 unit vectors (zero rows stay zero)."""
    x = np.asarray(x, np.float32)
    norms = np.linalg.norm(x, axis=-1, keepdims=True)
    return x / np.where(norms > 0, norms, 1.0)


@dataclass(frozen=True)
class CellHead:
    """P(object) = sigmoid(cell · weights + bias) for unit descriptor cells; ``weights`` (D,) and a float bias,
    or (D, K) and (K,) for K heads stacked (``stack_heads``)."""

    weights: np.ndarray
    bias: float | np.ndarray

    def probability(self, cells: np.ndarray) -> np.ndarray:
        """(..., D) unit cells → (...) probabilities, (..., K) for K stacked heads."""
        return 1.0 / (1.0 + np.exp(-(cells @ self.weights + self.bias)))


def stack_heads(heads: list[CellHead]) -> CellHead:
    """Several heads as one whose probability has a last axis of one channel per head (one matrix product)."""
    dim = heads[0].weights.shape[0] if heads else 0
    weights = np.stack([h.weights for h in heads], axis=1) if heads else np.zeros((dim, 0), np.float32)
    return CellHead(weights, np.array([h.bias for h in heads], np.float32))


def fit_cell_head(positives: np.ndarray, negatives: np.ndarray, l2: float = L2) -> CellHead:
    """A head separating (P, D) ``positives`` from (N, D) ``negatives`` (unit rows), the standardisation folded
    into its weights."""
    if len(positives) == 0 or len(negatives) == 0:
        raise ValueError("a cell head needs positive and negative cells")
    x = np.concatenate([positives, negatives]).astype(np.float64)
    y = np.r_[np.ones(len(positives)), np.zeros(len(negatives))]
    mean, scale, weights, bias = fit_standardised(x, y, l2)
    return CellHead((weights / scale).astype(np.float32), float(bias - (mean / scale) @ weights))


def sample_rows(codes: np.ndarray, count: int, seed: int) -> np.ndarray:
    """``count`` rows (all if fewer) of (K, D) int8 ``codes`` drawn without replacement by ``seed``, as unit
    rows."""
    if len(codes) > count:
        codes = codes[np.sort(np.random.default_rng(seed).choice(len(codes), count, replace=False))]
    return unit_rows(codes)


def load_background_cells(model_dir: Path) -> np.ndarray | None:
    """The model's background cells as unit rows, or None when its folder has none."""
    path = Path(model_dir) / BACKGROUND_FILE
    if not path.is_file():
        return None
    return unit_rows(np.load(path, allow_pickle=False))


def procedural_backgrounds(count: int, size: int, seed: int = 0) -> np.ndarray:
    """(count, size, size, 3) uint8 random clutter: smooth colour fields under filled rectangles, ellipses and
    lines, with noise; the negatives of a model that ships no background cells."""
    rng = np.random.default_rng(seed)
    images = np.empty((count, size, size, 3), np.uint8)
    for i in range(count):
        coarse = rng.uniform(0, 255, (int(rng.integers(2, 12)),) * 2 + (3,)).astype(np.float32)
        image = cv2.resize(coarse, (size, size), interpolation=cv2.INTER_CUBIC) * rng.uniform(0.2, 1.0)
        for _ in range(int(rng.integers(3, 15))):
            colour = rng.uniform(0, 255, 3).tolist()
            p = tuple(int(v) for v in rng.integers(0, size, 2))
            q = tuple(int(v) for v in rng.integers(0, size, 2))
            kind = rng.integers(3)
            if kind == 0:
                cv2.rectangle(image, p, q, colour, -1)
            elif kind == 1:
                axes = tuple(int(v) for v in rng.integers(2, max(3, size // 3), 2))
                cv2.ellipse(image, p, axes, float(rng.uniform(0, 180)), 0, 360, colour, -1)
            else:
                cv2.line(image, p, q, colour, int(rng.integers(1, 8)))
        image += rng.normal(0, rng.uniform(0, 12), image.shape).astype(np.float32)
        images[i] = np.clip(image * rng.uniform(0.3, 1.2), 0, 255).astype(np.uint8)
    return images
