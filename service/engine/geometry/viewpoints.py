"""Viewpoint sets on an icosphere, as in the paper's template sets (method-spec §5).

"Level L" follows the paper's numbering: level 2 has 642 vertices (trimesh ``icosphere(subdivisions=L+1)``),
re-oriented so that one vertex sits on the object +z pole. Then level 2 has 40 vertices on the equator
and 301 strictly above it, the paper's LM/O-LM test set.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np

from service.engine.geometry.rotations import look_at_R_m2c, rot_z_deg, rotation_between
from service.errors import InvalidInput
from service.viewsets import HEMISPHERES, MAX_LEVEL, parse_views

__all__ = ["HEMISPHERES", "MAX_LEVEL", "parse_views"]  # the grammar lives in service.viewsets; re-exported here
_EQUATOR_EPS = 1e-6


@lru_cache(maxsize=16)
def _icosphere_vertices(level: int) -> np.ndarray:
    import trimesh

    vertices = trimesh.creation.icosphere(subdivisions=level + 1, radius=1.0).vertices
    # trimesh's icosahedron has no vertex on a pole; rotate its first vertex onto +z (the paper's
    # Blender ico-sphere has one there, which gives the 301-above / 40-on-equator split).
    R = rotation_between(vertices[0], np.array([0.0, 0.0, 1.0]))
    vertices = vertices @ R.T
    vertices /= np.linalg.norm(vertices, axis=1, keepdims=True)
    vertices[np.abs(vertices[:, 2]) < _EQUATOR_EPS, 2] = 0.0
    return vertices


def view_directions(level: int, hemisphere: str = "upper") -> np.ndarray:
    """Unit vectors from the object origin to each camera, in the object frame.

    Args:
        level: icosphere level (paper numbering; 2 → 642 vertices).
        hemisphere: ``"upper"`` keeps vertices with z > 0 (301 at level 2); ``"full"`` keeps all (642).

    Returns:
        (N, 3) float64, sorted by decreasing z then azimuth (a stable order for template indices).
    """
    if hemisphere not in HEMISPHERES:
        raise InvalidInput(f"hemisphere must be one of {HEMISPHERES}, got {hemisphere!r}")
    dirs = _icosphere_vertices(level)
    if hemisphere == "upper":
        dirs = dirs[dirs[:, 2] > 0]
    order = np.lexsort((np.round(np.arctan2(dirs[:, 1], dirs[:, 0]), 9), -np.round(dirs[:, 2], 9)))
    return dirs[order].copy()


def view_rotations(view_dirs: np.ndarray) -> np.ndarray:
    """(N, 3) camera directions → (N, 3, 3) object→camera rotations with object +z up in the image."""
    return look_at_R_m2c(view_dirs)


_INPLANE_STOP_DEG = 360.0 - 1e-9  # angles stop short of 360, which is 0 again


def _checked_step(step_deg: float) -> float:
    if not 0 < step_deg <= 360:
        raise InvalidInput(f"in-plane step must be in (0, 360] degrees, got {step_deg}")
    return float(step_deg)


def inplane_count(step_deg: float) -> int:
    """len(inplane_angles(step_deg)), computed without making the angles: a request's step of 1e-9° must be
    refused by the template limit, not allocated (capped at 2⁶², past any limit)."""
    ratio = _INPLANE_STOP_DEG / _checked_step(step_deg)  # inf for a subnormal step
    return math.ceil(ratio) if ratio < 2.0**62 else 2**62  # as np.arange counts


def inplane_angles(step_deg: float) -> np.ndarray:
    """In-plane image rotations 0, step, 2·step, … < 360 (degrees); a step of 360 means none."""
    return np.arange(0.0, _INPLANE_STOP_DEG, _checked_step(step_deg))


def count_templates(views: str, inplane_step_deg: float) -> int:
    """Templates a viewpoint set and in-plane step make (views × in-plane copies), without rendering any."""
    hemisphere, level = parse_views(views)
    return len(view_directions(level, hemisphere)) * inplane_count(inplane_step_deg)


def template_rotations(view_R_m2c: np.ndarray, angles_deg: np.ndarray) -> np.ndarray:
    """Poses of views × in-plane copies, view-major: index = view * len(angles) + k.

    An image rotated counter-clockwise by ``a`` shows ``rot_z_deg(-a) @ R_view``.

    Returns:
        (N * K, 3, 3) float64.
    """
    Rz = rot_z_deg(-np.asarray(angles_deg, dtype=np.float64))  # (K, 3, 3)
    return np.einsum("kij,njl->nkil", Rz, view_R_m2c).reshape(-1, 3, 3)
