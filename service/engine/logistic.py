"""Ridge-penalised logistic regression on standardised features (pure numpy): what the detector's cell heads are
fitted with at run time, and what ``model_export``'s calibrations fit offline."""

from __future__ import annotations

import numpy as np


def standardisation(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(mean, scale) of each column of (N, D) ``x``; a constant column gets scale 1."""
    mean, scale = x.mean(axis=0), x.std(axis=0)
    return mean, np.where(scale > 1e-9, scale, 1.0)


def fit_logistic(x: np.ndarray, y: np.ndarray, l2: float, iterations: int = 50) -> tuple[np.ndarray, float]:
    """Ridge-penalised logistic regression by Newton's method: (weights, bias) for standardised ``x``."""
    n, d = x.shape
    design = np.hstack([x, np.ones((n, 1))])
    theta = np.zeros(d + 1)
    penalty = np.diag([l2 * n] * d + [0.0])  # the bias is not penalised
    for _ in range(iterations):
        p = 1.0 / (1.0 + np.exp(-(design @ theta)))
        gradient = design.T @ (p - y) + penalty @ theta
        hessian = (design * (p * (1 - p))[:, None]).T @ design + penalty + 1e-9 * np.eye(d + 1)
        step = np.linalg.solve(hessian, gradient)
        theta -= step
        if np.abs(step).max() < 1e-8:
            break
    return theta[:d], float(theta[d])


def fit_standardised(x: np.ndarray, y: np.ndarray, l2: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """(mean, scale, weights, bias): ``fit_logistic`` on ``x`` standardised by its own columns."""
    mean, scale = standardisation(x)
    weights, bias = fit_logistic((x - mean) / scale, y, l2)
    return mean, scale, weights, bias
