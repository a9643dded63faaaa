"""Rotations, frames and projective geometry as small pure numpy functions.

Conventions: rotations are object→camera (``R_m2c``), row-major 3×3, OpenCV camera axes (x right, y down,
z forward); ``X_cam = R_m2c @ X_model + t_m2c_mm``; quaternions are (w, x, y, z) with w >= 0; angles in
degrees unless a name says otherwise.
"""

from __future__ import annotations

import numpy as np

from service.engine.checks import check_shape
from service.errors import InvalidIntrinsics


def rot_z_deg(angle_deg: float | np.ndarray) -> np.ndarray:
    """Rotation about the camera's optical axis (z).

    Args:
        angle_deg: scalar or (N,) angles in degrees.

    Returns:
        (3, 3) or (N, 3, 3) float64. In image coordinates (y down) a positive angle turns +x towards +y,
        i.e. clockwise as displayed; so an image rotated counter-clockwise by ``a`` (``cv2`` convention)
        shows the pose ``rot_z_deg(-a) @ R``.
    """
    a = np.deg2rad(np.asarray(angle_deg, dtype=np.float64))
    c, s = np.cos(a), np.sin(a)
    zeros, ones = np.zeros_like(a), np.ones_like(a)
    R = np.stack([np.stack([c, -s, zeros], -1), np.stack([s, c, zeros], -1), np.stack([zeros, zeros, ones], -1)], -2)
    return R


_Z_UP = np.array([0.0, 0.0, 1.0])
_Z_UP.flags.writeable = False


def look_at_R_m2c(view_dirs: np.ndarray, up: np.ndarray = _Z_UP) -> np.ndarray:
    """Object→camera rotations for cameras on the unit sphere looking at the object origin.

    Args:
        view_dirs: (N, 3) unit vectors from the object origin to the camera, in the object frame.
        up: (3,) object-frame direction that appears "up" (−y in the image). At the poles, where ``up`` is
            parallel to the viewing direction, the object +y axis is used instead.

    Returns:
        (N, 3, 3) float64 ``R_m2c``: the camera z axis points from the camera to the origin.
    """
    view_dirs = np.asarray(view_dirs, dtype=np.float64)
    check_shape(view_dirs, ("N", 3), "view_dirs")
    z_cam = -view_dirs / np.linalg.norm(view_dirs, axis=1, keepdims=True)
    up_rows = np.broadcast_to(np.asarray(up, dtype=np.float64), z_cam.shape).copy()
    parallel = np.abs(np.einsum("nd,nd->n", z_cam, up_rows)) > 1 - 1e-9
    up_rows[parallel] = np.array([0.0, 1.0, 0.0])
    # OpenCV: image "up" is −y_cam, so y_cam points along −up projected on the image plane.
    x_cam = np.cross(z_cam, up_rows)
    x_cam /= np.linalg.norm(x_cam, axis=1, keepdims=True)
    y_cam = np.cross(z_cam, x_cam)
    # Rows of R_m2c are the camera axes expressed in the object frame.
    return np.stack([x_cam, y_cam, z_cam], axis=1)


def rotmat_to_quat(R: np.ndarray) -> np.ndarray:
    """(…, 3, 3) rotation matrices → (…, 4) unit quaternions (w, x, y, z) with w >= 0."""
    R = np.asarray(R, dtype=np.float64)
    m = R.reshape(-1, 3, 3)
    q = np.empty((m.shape[0], 4))
    for i, r in enumerate(m):  # few matrices per request: clarity beats vectorising the branches
        tr = np.trace(r)
        if tr > 0:
            s = np.sqrt(tr + 1.0) * 2
            q[i] = [0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s]
        elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
            s = np.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2]) * 2
            q[i] = [(r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s]
        elif r[1, 1] > r[2, 2]:
            s = np.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2]) * 2
            q[i] = [(r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s]
        else:
            s = np.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1]) * 2
            q[i] = [(r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s]
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 0] < 0] *= -1
    return q.reshape(R.shape[:-2] + (4,))


def quat_to_rotmat(q: np.ndarray) -> np.ndarray:
    """(…, 4) quaternions (w, x, y, z) → (…, 3, 3) rotation matrices."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Smallest rotation (3, 3) taking direction ``a`` (3,) onto direction ``b`` (3,) (Rodrigues)."""
    a = np.asarray(a, dtype=np.float64) / np.linalg.norm(a)
    b = np.asarray(b, dtype=np.float64) / np.linalg.norm(b)
    v = np.cross(a, b)
    c = float(np.dot(a, b))
    if np.linalg.norm(v) < 1e-12:
        if c > 0:
            return np.eye(3)
        axis = np.cross(a, [1.0, 0.0, 0.0])
        if np.linalg.norm(axis) < 1e-6:
            axis = np.cross(a, [0.0, 1.0, 0.0])
        axis /= np.linalg.norm(axis)
        return 2 * np.outer(axis, axis) - np.eye(3)
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx / (1 + c)


def ray_alignment_rotation(K: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Rotation R_align (3, 3) taking the camera ray through pixel ``uv`` onto the optical axis.

    A crop centred at ``uv`` sees the object as a virtual camera rotated to look along that ray:
    ``R_crop = R_align @ R_cam``, hence ``R_cam = R_align.T @ R_crop`` (baseline-notes lesson 1).

    Args:
        K: (3, 3) intrinsics of the full image.
        uv: (2,) pixel (u, v), origin top-left.
    """
    check_shape(K, (3, 3), "K")
    ray = np.linalg.solve(np.asarray(K, dtype=np.float64), np.array([uv[0], uv[1], 1.0]))
    return rotation_between(ray, np.array([0.0, 0.0, 1.0]))


def geodesic_deg(R_a: np.ndarray, R_b: np.ndarray) -> np.ndarray:
    """Angle in degrees of ``R_a @ R_b.T``; (…, 3, 3) inputs broadcast."""
    R_rel = np.asarray(R_a) @ np.swapaxes(np.asarray(R_b), -1, -2)
    cos = (np.trace(R_rel, axis1=-2, axis2=-1) - 1) / 2
    return np.rad2deg(np.arccos(np.clip(cos, -1.0, 1.0)))


def nearest_rotation(M: np.ndarray) -> np.ndarray:
    """The rotation (3, 3) closest to ``M`` in the Frobenius norm (SVD projection onto SO(3))."""
    U, _, Vt = np.linalg.svd(np.asarray(M, dtype=np.float64))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def weighted_rotation_mean(R: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """The rotation nearest (Frobenius) to the weighted sum of (N, 3, 3) rotations: the chordal L2 mean.

    Good for rotations within a few tens of degrees of each other (what ``refine_rotation`` feeds it)."""
    check_shape(R, ("N", 3, 3), "R")
    return nearest_rotation(np.einsum("n,nij->ij", np.asarray(weights, dtype=np.float64),
                                      np.asarray(R, dtype=np.float64)))


def refine_rotation(R_candidates: np.ndarray, scores: np.ndarray, anchor: int, temperature: float,
                    radius_deg: float) -> np.ndarray:
    """Interpolate between template poses: the score-weighted mean of the candidates within ``radius_deg``
    of candidate ``anchor``, weights ``exp((score − anchor's score) / temperature)``.

    Templates sit on a grid (the default set leaves up to 13.6° to the nearest), and neighbours of the best
    template that score almost as well pull the answer towards the true pose between them. Candidates
    farther than the radius (symmetric flips, other views) are ignored, so the mean stays local.

    Args:
        R_candidates: (N, 3, 3) scored templates' rotations, one object. scores: (N,). anchor: the one refined.
    """
    check_shape(R_candidates, ("N", 3, 3), "R_candidates")
    scores = np.asarray(scores, dtype=np.float64)
    near = geodesic_deg(R_candidates, R_candidates[anchor][None]) <= radius_deg
    near[anchor] = True
    weights = np.exp((scores[near] - scores[anchor]) / temperature)
    return weighted_rotation_mean(R_candidates[near], weights)


def translation_from_boxes(
    K_query: np.ndarray,
    box_query: np.ndarray,
    box_template: np.ndarray,
    f_template: float,
    distance_template_mm: float,
    centre_offset_template_px: np.ndarray,
) -> np.ndarray:
    """Projective-distance translation (method-spec §4, T-LESS/AAE style), in millimetres.

    The object's apparent size is proportional to focal / depth, so the query depth is the template
    depth scaled by the ratio of box sizes (each measured in units of its own focal length). The
    projected object origin sits at the query box centre minus the template's origin-to-box-centre
    offset, scaled to the query box.

    Args:
        K_query: (3, 3) intrinsics of the full query image.
        box_query: (4,) query box [x, y, w, h] in pixels of the full image.
        box_template: (4,) box [x, y, w, h] of the template's silhouette in its render.
        f_template: focal length (px) of the template render.
        distance_template_mm: depth of the object origin in the template render.
        centre_offset_template_px: (2,) template box centre minus the projected origin, in pixels.

    Returns:
        (3,) t_m2c in mm, in the full camera's frame.
    """
    K_query = np.asarray(K_query, dtype=np.float64)
    check_shape(K_query, (3, 3), "K")
    box_query = np.asarray(box_query, dtype=np.float64)
    box_template = np.asarray(box_template, dtype=np.float64)
    f_query = (K_query[0, 0] + K_query[1, 1]) / 2
    size_query = max(box_query[2], box_query[3])
    size_template = max(box_template[2], box_template[3])
    depth = distance_template_mm * (size_template / f_template) * (f_query / size_query)
    scale = size_query / size_template
    centre = box_query[:2] + box_query[2:] / 2 - np.asarray(centre_offset_template_px) * scale
    ray = np.linalg.solve(K_query, np.array([centre[0], centre[1], 1.0]))
    return ray / ray[2] * depth


def check_intrinsics(K: np.ndarray) -> np.ndarray:
    """The rules of a pinhole K: 9 finite numbers as [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0.
    Returns (3, 3) float64; raises InvalidIntrinsics. Every K a request or a caller gives goes through here."""
    K = np.asarray(K, dtype=np.float64)
    if K.size != 9:
        raise InvalidIntrinsics(f"K must be 9 numbers (3×3 row-major); got {K.size}")
    K = K.reshape(3, 3)
    if not np.isfinite(K).all():
        raise InvalidIntrinsics("K must be finite")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise InvalidIntrinsics(f"K focal lengths must be positive, got fx={K[0, 0]}, fy={K[1, 1]}")
    if not np.allclose(K[2], [0.0, 0.0, 1.0]) or abs(K[1, 0]) > 1e-9:
        raise InvalidIntrinsics("K must be upper-triangular with last row [0, 0, 1]")
    return K
