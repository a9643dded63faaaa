"""geometry: rotation conventions (vs cv2 image rotation), quaternions, look-at, ray alignment, translation."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from service.engine.checks import ShapeError
from service.engine.geometry.rotations import (
    geodesic_deg,
    look_at_R_m2c,
    quat_to_rotmat,
    ray_alignment_rotation,
    refine_rotation,
    rot_z_deg,
    rotation_between,
    rotmat_to_quat,
    translation_from_boxes,
    weighted_rotation_mean,
)


def random_rotations(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    q, r = np.linalg.qr(rng.normal(size=(n, 3, 3)))
    q = q * np.sign(np.diagonal(r, axis1=1, axis2=2))[:, None, :]
    q[np.linalg.det(q) < 0] *= -1
    return q


def axis_angle(axis, angle_deg: float) -> np.ndarray:
    """Rodrigues, independent of the module under test."""
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    a = np.deg2rad(angle_deg)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(a) * k + (1 - np.cos(a)) * k @ k


def project(K, R, t, points) -> np.ndarray:
    cam = points @ np.asarray(R).T + t
    uvw = cam @ np.asarray(K).T
    return uvw[:, :2] / uvw[:, 2:3]


def assert_rotation(R, atol=1e-9):
    R = np.asarray(R)
    eye = np.broadcast_to(np.eye(3), R.shape)
    np.testing.assert_allclose(R @ np.swapaxes(R, -1, -2), eye, atol=atol)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=atol)


# --------------------------------------------------------------------------------------------- rot_z_deg


def test_rot_z_deg_shapes_and_values():
    np.testing.assert_allclose(rot_z_deg(0.0), np.eye(3), atol=1e-15)
    R = rot_z_deg(90.0)
    assert R.shape == (3, 3)
    # positive angle turns +x towards +y (clockwise as displayed, y down)
    np.testing.assert_allclose(R @ [1.0, 0, 0], [0, 1.0, 0], atol=1e-12)
    batch = rot_z_deg(np.array([0.0, 30.0, -45.0, 180.0]))
    assert batch.shape == (4, 3, 3)
    assert_rotation(batch)
    np.testing.assert_allclose(batch[1], axis_angle([0, 0, 1], 30.0), atol=1e-12)


def _blob_image(shape, uv, sigma=2.0) -> np.ndarray:
    ys, xs = np.mgrid[: shape[0], : shape[1]].astype(np.float64)
    return np.exp(-((xs - uv[0]) ** 2 + (ys - uv[1]) ** 2) / (2 * sigma**2)).astype(np.float32)


def _centroid(image: np.ndarray) -> np.ndarray:
    ys, xs = np.mgrid[: image.shape[0], : image.shape[1]]
    w = image.astype(np.float64)
    return np.array([(xs * w).sum() / w.sum(), (ys * w).sum() / w.sum()])


@pytest.mark.parametrize("angle", [30.0, -50.0, 90.0, 135.0])
def test_rot_z_sign_matches_cv2_image_rotation(angle):
    """An image rotated by cv2.getRotationMatrix2D(+a) shows the pose rot_z_deg(-a) @ R."""
    width, height = 160, 120
    K = np.array([[200.0, 0, 80.0], [0, 200.0, 60.0], [0, 0, 1]])
    R = axis_angle([0.3, -0.5, 0.8], 40.0)
    t = np.array([0.0, 0.0, 500.0])  # on the optical axis: rotating the camera about z leaves it fixed
    points = np.array([[60.0, 0, 0], [0, 45.0, 0], [-30.0, -40.0, 25.0], [20.0, 30.0, -40.0]])
    uv = project(K, R, t, points)
    M = cv2.getRotationMatrix2D((K[0, 2], K[1, 2]), angle, 1.0)
    expected = project(K, rot_z_deg(-angle) @ R, t, points)
    wrong = project(K, rot_z_deg(angle) @ R, t, points)
    for p in range(len(points)):
        rotated = cv2.warpAffine(_blob_image((height, width), uv[p]), M, (width, height), flags=cv2.INTER_LINEAR)
        found = _centroid(rotated)
        np.testing.assert_allclose(found, expected[p], atol=0.3)
        assert np.linalg.norm(found - wrong[p]) > 5.0


# ------------------------------------------------------------------------------------------- quaternions


def test_quaternion_round_trip_random_rotations():
    R = random_rotations(200, seed=1)
    q = rotmat_to_quat(R)
    assert q.shape == (200, 4)
    assert np.all(q[:, 0] >= 0)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(quat_to_rotmat(q), R, atol=1e-10)


def test_quaternion_round_trip_from_random_quaternions():
    rng = np.random.default_rng(2)
    q = rng.normal(size=(200, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 0] < 0] *= -1
    R = quat_to_rotmat(q)
    assert_rotation(R, atol=1e-10)
    np.testing.assert_allclose(rotmat_to_quat(R), q, atol=1e-10)


def test_quaternion_shapes():
    R = random_rotations(6, seed=3).reshape(2, 3, 3, 3)
    assert rotmat_to_quat(R).shape == (2, 3, 4)
    assert rotmat_to_quat(np.eye(3)).shape == (4,)
    assert quat_to_rotmat(np.array([1.0, 0, 0, 0])).shape == (3, 3)
    # unnormalised input is normalised
    np.testing.assert_allclose(quat_to_rotmat(np.array([2.0, 0, 0, 0])), np.eye(3), atol=1e-15)


S = np.sqrt(0.5)


@pytest.mark.parametrize(
    "axis, angle, quat",
    [
        ([1, 0, 0], 0.0, [1, 0, 0, 0]),
        ([0, 0, 1], 90.0, [S, 0, 0, S]),
        ([1, 0, 0], -90.0, [S, -S, 0, 0]),
        ([0, 1, 0], 120.0, [0.5, 0, np.sqrt(0.75), 0]),
        # 180°: trace = -1, each branch of the trace switch in turn
        ([1, 0, 0], 180.0, [0, 1, 0, 0]),
        ([0, 1, 0], 180.0, [0, 0, 1, 0]),
        ([0, 0, 1], 180.0, [0, 0, 0, 1]),
        ([1, 1, 0], 180.0, [0, S, S, 0]),
        ([0, 1, 1], 180.0, [0, 0, S, S]),
        # near-180° (w small but positive) around each axis
        ([1, 0, 0], 179.0, [np.cos(np.deg2rad(89.5)), np.sin(np.deg2rad(89.5)), 0, 0]),
        ([0, 1, 0], -179.0, [np.cos(np.deg2rad(89.5)), 0, -np.sin(np.deg2rad(89.5)), 0]),
        ([0, 0, 1], 179.0, [np.cos(np.deg2rad(89.5)), 0, 0, np.sin(np.deg2rad(89.5))]),
    ],
)
def test_quaternion_known_cases(axis, angle, quat):
    R = axis_angle(axis, angle)
    q = rotmat_to_quat(R)
    assert q[0] >= 0
    if abs(quat[0]) < 1e-12:  # w = 0: q and -q are the same rotation
        assert min(np.abs(q - quat).max(), np.abs(q + quat).max()) < 1e-9
    else:
        np.testing.assert_allclose(q, quat, atol=1e-9)
    np.testing.assert_allclose(quat_to_rotmat(np.asarray(quat, float)), R, atol=1e-9)


def test_quaternion_w_nonnegative_for_every_trace_branch():
    # rotations whose largest diagonal entry is each of R00, R11, R22 with negative trace, w of either sign
    Rs = [axis_angle(a, ang) for a in ([1, 0.1, 0.2], [0.1, 1, -0.2], [0.2, -0.1, 1]) for ang in (150, -150, 200)]
    q = rotmat_to_quat(np.stack(Rs))
    assert np.all(q[:, 0] >= 0)
    np.testing.assert_allclose(quat_to_rotmat(q), np.stack(Rs), atol=1e-10)


# --------------------------------------------------------------------------------------------- look-at


def _look_at_dirs() -> np.ndarray:
    rng = np.random.default_rng(4)
    dirs = rng.normal(size=(50, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    return dirs


def test_look_at_orthonormal_and_z_towards_origin():
    dirs = np.concatenate([_look_at_dirs(), [[0, 0, 1.0], [0, 0, -1.0], [1.0, 0, 0], [0, -1.0, 0]]])
    R = look_at_R_m2c(dirs)
    assert R.shape == (len(dirs), 3, 3)
    assert_rotation(R, atol=1e-9)
    # camera z axis (in the object frame: row 2) points from the camera at +d to the origin
    np.testing.assert_allclose(R[:, 2], -dirs, atol=1e-12)
    np.testing.assert_allclose(np.einsum("nij,nj->ni", R, -dirs), np.tile([0, 0, 1.0], (len(dirs), 1)), atol=1e-12)


def test_look_at_accepts_non_unit_directions():
    d = np.array([[0.0, 3.0, 4.0]])
    np.testing.assert_allclose(look_at_R_m2c(d), look_at_R_m2c(d / 5.0), atol=1e-12)


def test_look_at_object_z_projects_upward():
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    dirs = _look_at_dirs()
    dirs = dirs[np.abs(dirs[:, 2]) < 0.95]
    R = look_at_R_m2c(dirs)
    for Ri in R:
        t = np.array([0, 0, 400.0])  # camera at 400 · d looking at the origin
        uv = project(K, Ri, t, np.array([[0, 0, 0.0], [0, 0, 30.0]]))
        np.testing.assert_allclose(uv[0], [320, 240], atol=1e-9)
        delta = uv[1] - uv[0]
        assert delta[1] < 0, "object +z must appear upward (negative image y)"
        assert abs(delta[0]) < 1e-6, "object +z must appear straight up"


@pytest.mark.parametrize("pole", [1.0, -1.0])
def test_look_at_poles_are_finite_and_use_object_y_as_up(pole):
    R = look_at_R_m2c(np.array([[0.0, 0.0, pole]]))[0]
    assert np.all(np.isfinite(R))
    assert_rotation(R)
    np.testing.assert_allclose(R[2], [0, 0, -pole], atol=1e-12)
    # object +y appears straight up in the image
    y_img = R @ np.array([0, 1.0, 0])
    assert y_img[1] < -0.99 and abs(y_img[0]) < 1e-9


def test_look_at_near_pole_is_continuous_enough():
    # just off the pole the rule is still "+z up", and the matrix is a valid rotation
    d = np.array([[1e-4, 0, 1.0]])
    R = look_at_R_m2c(d / np.linalg.norm(d))[0]
    assert_rotation(R, atol=1e-7)
    z_img = R @ np.array([0, 0, 1.0])
    assert z_img[1] < 0 and abs(z_img[0]) < 1e-9


def test_look_at_rejects_bad_shape():
    with pytest.raises(ShapeError):
        look_at_R_m2c(np.array([0, 0, 1.0]))


# ------------------------------------------------------------------------------------ rotation_between


def test_rotation_between_random_pairs():
    rng = np.random.default_rng(5)
    for _ in range(50):
        a, b = rng.normal(size=3), rng.normal(size=3)
        R = rotation_between(a, b)
        assert_rotation(R, atol=1e-9)
        np.testing.assert_allclose(R @ (a / np.linalg.norm(a)), b / np.linalg.norm(b), atol=1e-9)
        # smallest rotation: its angle is the angle between the directions
        angle = np.rad2deg(np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1, 1)))
        np.testing.assert_allclose(geodesic_deg(R, np.eye(3)), angle, atol=1e-6)
        # and the rotation axis is perpendicular to both
        axis = np.cross(a, b)
        np.testing.assert_allclose(R @ axis, axis, atol=1e-9)


@pytest.mark.parametrize("a", [[1.0, 0, 0], [0, 1.0, 0], [0, 0, 2.0], [1.0, 2.0, 3.0]])
def test_rotation_between_parallel_and_antiparallel(a):
    a = np.asarray(a)
    np.testing.assert_allclose(rotation_between(a, 3 * a), np.eye(3), atol=1e-12)
    R = rotation_between(a, -a)
    assert_rotation(R, atol=1e-9)
    np.testing.assert_allclose(R @ a, -a, atol=1e-9)
    np.testing.assert_allclose(geodesic_deg(R, np.eye(3)), 180.0, atol=1e-6)


# ----------------------------------------------------------------------------- ray_alignment_rotation


def test_ray_alignment_maps_ray_onto_optical_axis():
    K = np.array([[600.0, 0, 330.0], [0, 580.0, 250.0], [0, 0, 1]])
    rng = np.random.default_rng(6)
    for uv in rng.uniform([0, 0], [640, 480], size=(20, 2)):
        R = ray_alignment_rotation(K, uv)
        assert_rotation(R, atol=1e-9)
        ray = np.linalg.inv(K) @ np.array([uv[0], uv[1], 1.0])
        np.testing.assert_allclose(R @ (ray / np.linalg.norm(ray)), [0, 0, 1.0], atol=1e-9)


def test_ray_alignment_identity_at_principal_point():
    K = np.array([[600.0, 0, 330.0], [0, 580.0, 250.0], [0, 0, 1]])
    np.testing.assert_allclose(ray_alignment_rotation(K, np.array([330.0, 250.0])), np.eye(3), atol=1e-12)


def test_ray_alignment_rejects_bad_K():
    with pytest.raises(ShapeError):
        ray_alignment_rotation(np.eye(4), np.array([1.0, 2.0]))


# ------------------------------------------------------------------------------------------ geodesic


def test_geodesic_deg_known_and_broadcast():
    np.testing.assert_allclose(geodesic_deg(np.eye(3), np.eye(3)), 0.0, atol=1e-6)
    np.testing.assert_allclose(geodesic_deg(rot_z_deg(30.0), np.eye(3)), 30.0, atol=1e-9)
    np.testing.assert_allclose(geodesic_deg(axis_angle([1, 1, 0], 180.0), np.eye(3)), 180.0, atol=1e-6)
    R = random_rotations(10, seed=7)
    delta = axis_angle([0.2, 0.5, -0.3], 17.0)
    np.testing.assert_allclose(geodesic_deg(R @ delta, R), 17.0, atol=1e-8)
    np.testing.assert_allclose(geodesic_deg(delta @ R, R), 17.0, atol=1e-8)
    np.testing.assert_allclose(geodesic_deg(R, R[0]).shape, (10,))
    np.testing.assert_allclose(geodesic_deg(R, R[3])[3], 0.0, atol=1e-5)
    np.testing.assert_allclose(geodesic_deg(R[:4], R[4:8]), geodesic_deg(R[4:8], R[:4]), atol=1e-9)
    # exactly identical rotations with rounding that pushes the cosine above 1 still give 0, not NaN
    assert np.all(np.isfinite(geodesic_deg(R, R)))


# ----------------------------------------------------------------------------- translation_from_boxes


def _sphere_points(radius: float, offset=(0.0, 0.0, 0.0), n: int = 4000) -> np.ndarray:
    rng = np.random.default_rng(8)
    p = rng.normal(size=(n, 3))
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    # add the extreme points along the axes so the bounding box is tight
    p = np.concatenate([p, np.eye(3), -np.eye(3)])
    return p * radius + np.asarray(offset)


def _bbox(uv: np.ndarray) -> np.ndarray:
    lo, hi = uv.min(axis=0), uv.max(axis=0)
    return np.array([lo[0], lo[1], hi[0] - lo[0], hi[1] - lo[1]])


@pytest.mark.parametrize("offset", [(0.0, 0.0, 0.0), (15.0, -10.0, 5.0)])
@pytest.mark.parametrize(
    "K_query, t_query",
    [
        (np.array([[572.4, 0, 325.3], [0, 573.6, 242.0], [0, 0, 1]]), np.array([40.0, -30.0, 800.0])),
        (np.array([[1075.0, 0, 640.0], [0, 1075.0, 360.0], [0, 0, 1]]), np.array([-120.0, 60.0, 1400.0])),
        (np.array([[300.0, 0, 160.0], [0, 310.0, 120.0], [0, 0, 1]]), np.array([0.0, 0.0, 450.0])),
    ],
)
def test_translation_from_boxes_recovers_t(K_query, t_query, offset):
    """An object (sphere, origin possibly off its centre) seen by a template camera and a different query camera."""
    radius = 50.0
    points = _sphere_points(radius, offset)
    R = np.eye(3)
    # template: object origin on the optical axis at a known distance, own focal length
    f_template, distance_template = 400.0, 600.0
    K_template = np.array([[f_template, 0, 128.0], [0, f_template, 128.0], [0, 0, 1]])
    t_template = np.array([0.0, 0.0, distance_template])
    box_template = _bbox(project(K_template, R, t_template, points))
    origin_template = project(K_template, R, t_template, np.zeros((1, 3)))[0]
    centre_offset = box_template[:2] + box_template[2:] / 2 - origin_template
    # query
    box_query = _bbox(project(K_query, R, t_query, points))
    t = translation_from_boxes(K_query, box_query, box_template, f_template, distance_template, centre_offset)
    assert t.shape == (3,)
    assert np.linalg.norm(t - t_query) < 0.02 * t_query[2], (t, t_query)


def test_translation_from_boxes_rejects_bad_K():
    with pytest.raises(ShapeError):
        translation_from_boxes(np.eye(2), [0, 0, 10, 10], [0, 0, 10, 10], 100.0, 500.0, [0.0, 0.0])


def _axis_angle(axis, deg: float) -> np.ndarray:
    return cv2.Rodrigues(np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis) * np.deg2rad(deg))[0]


def test_weighted_rotation_mean_interpolates_and_stays_a_rotation():
    a, b = _axis_angle([0, 0, 1], 0.0), _axis_angle([0, 0, 1], 20.0)
    np.testing.assert_allclose(weighted_rotation_mean(np.stack([a, b]), np.array([1.0, 1.0])),
                               _axis_angle([0, 0, 1], 10.0), atol=1e-9)
    np.testing.assert_allclose(weighted_rotation_mean(np.stack([a, b]), np.array([0.0, 2.0])), b, atol=1e-9)
    rng = np.random.default_rng(0)
    base = _axis_angle(rng.normal(size=3), 70.0)
    R = np.stack([base @ _axis_angle(rng.normal(size=3), 15.0) for _ in range(6)])
    mean = weighted_rotation_mean(R, rng.uniform(0.1, 1.0, 6))
    np.testing.assert_allclose(mean @ mean.T, np.eye(3), atol=1e-9)
    assert np.linalg.det(mean) == pytest.approx(1.0)
    assert float(geodesic_deg(mean, base)) < 15.0


def test_refine_rotation_weights_near_candidates_by_score_and_ignores_far_ones():
    truth = _axis_angle([1, 2, 3], 40.0)
    # The best template 8 deg off on one side, a neighbour 12 deg off on the other, a symmetric flip far away.
    best, neighbour = truth @ _axis_angle([0, 0, 1], -8.0), truth @ _axis_angle([0, 0, 1], 12.0)
    flip = truth @ _axis_angle([1, 0, 0], 180.0)
    R = np.stack([best, neighbour, flip])
    refined = refine_rotation(R, np.array([0.50, 0.49, 0.50]), anchor=0, temperature=0.02, radius_deg=50.0)
    assert float(geodesic_deg(refined, truth)) < 8.0 - 3.0   # pulled towards the truth between the two
    assert float(geodesic_deg(refined, flip)) > 150.0          # the flip took no part
    # A cold temperature or a radius smaller than the spacing leaves the anchor's pose.
    np.testing.assert_allclose(refine_rotation(R, np.array([0.5, 0.3, 0.5]), 0, 0.001, 50.0), best, atol=1e-6)
    np.testing.assert_allclose(refine_rotation(R, np.array([0.5, 0.5, 0.5]), 0, 0.02, 5.0), best, atol=1e-9)
    with pytest.raises(ShapeError):
        refine_rotation(R[0], np.array([1.0]), 0, 0.02, 50.0)
