"""Pose metrics: geodesic and viewpoint errors, BOP symmetries (discrete and continuous), accuracy counting."""

from __future__ import annotations

import numpy as np
import pytest

from model_export.metrics import (
    accuracy_curve,
    angle_between_deg,
    axis_angle_rotation,
    class_and_pose_accuracy,
    confusion_matrix,
    nearest_rotation,
    oracle_rotation_error_deg,
    oracle_viewpoint_error_deg,
    pose_view_direction,
    rotation_error_deg,
    summarise,
    symmetry_rotations,
    template_view_direction,
    viewpoint_error_deg,
)
from service.engine.geometry.rotations import look_at_R_m2c, rot_z_deg

X, Y, Z = np.eye(3)


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def test_axis_angle_rotation_is_a_rotation_about_the_axis():
    R = axis_angle_rotation(Z, 90.0)
    np.testing.assert_allclose(R @ X, Y, atol=1e-12)  # right-handed: x → y about +z
    np.testing.assert_allclose(R @ Z, Z, atol=1e-12)
    many = axis_angle_rotation([1.0, 1.0, 0.0], np.array([0.0, 30.0, 200.0]))
    assert many.shape == (3, 3, 3)
    np.testing.assert_allclose(many @ np.swapaxes(many, -1, -2), np.broadcast_to(np.eye(3), (3, 3, 3)), atol=1e-12)


def test_rotation_error_is_the_relative_angle_in_any_frame():
    rng = np.random.default_rng(0)
    R_gt = random_rotation(rng)
    for angle in (0.0, 7.5, 15.0, 90.0, 179.0):
        # a rotation about any axis, applied in the camera frame or in the model frame
        delta = axis_angle_rotation(rng.normal(size=3), angle)
        assert rotation_error_deg(delta @ R_gt, R_gt) == pytest.approx(angle, abs=1e-4)
        assert rotation_error_deg(R_gt @ delta, R_gt) == pytest.approx(angle, abs=1e-4)


def test_an_in_plane_rotation_counts_in_the_3dof_error_but_not_in_the_viewpoint_error():
    R_view = look_at_R_m2c(np.array([[0.3, -0.5, 0.8]]))[0]
    R_rolled = rot_z_deg(40.0) @ R_view
    assert rotation_error_deg(R_rolled, R_view) == pytest.approx(40.0, abs=1e-4)
    assert viewpoint_error_deg(template_view_direction(R_rolled), template_view_direction(R_view)) == \
        pytest.approx(0.0, abs=1e-4)


def test_view_directions_of_a_template_and_of_a_posed_object_agree():
    rng = np.random.default_rng(1)
    view = rng.normal(size=3)
    view /= np.linalg.norm(view)
    R = look_at_R_m2c(view[None])[0]
    np.testing.assert_allclose(template_view_direction(R), view, atol=1e-12)
    # the same camera 500 mm away on its optical axis: X_cam = R X + (0, 0, 500)
    np.testing.assert_allclose(pose_view_direction(R, [0.0, 0.0, 500.0]), view, atol=1e-12)
    # an object off the optical axis is seen along the ray to it, not along the camera's z axis
    t = np.array([200.0, -100.0, 600.0])
    np.testing.assert_allclose(pose_view_direction(R, t), -R.T @ t / np.linalg.norm(t), atol=1e-12)
    assert angle_between_deg(pose_view_direction(R, t), view) > 10


def test_viewpoint_error_is_the_angle_between_directions():
    a = look_at_R_m2c(np.array([[0.0, 0.0, 1.0]]))[0]
    tilted = np.array([[0.0, np.sin(np.deg2rad(20)), np.cos(np.deg2rad(20))]])
    b = look_at_R_m2c(tilted)[0]
    assert viewpoint_error_deg(template_view_direction(a), template_view_direction(b)) == pytest.approx(20.0, abs=1e-4)


def test_no_symmetry_gives_the_identity_only():
    for info in (None, {}, {"diameter": 100.0}):
        S = symmetry_rotations(info)
        assert S.shape == (1, 3, 3)
        np.testing.assert_allclose(S[0], np.eye(3))


def test_discrete_symmetry_makes_the_flipped_pose_correct_and_nothing_else():
    """A 180° flip about the model z axis (BOP 4x4 row-major, with a translation part that must not matter)."""
    flip = np.eye(4)
    flip[:3, :3] = axis_angle_rotation(Z, 180.0)
    flip[:3, 3] = [0.0, 0.0, 5.0]
    info = {"symmetries_discrete": [flip.reshape(-1).tolist()]}
    S = symmetry_rotations(info)
    assert S.shape == (2, 3, 3)
    rng = np.random.default_rng(2)
    R_gt = random_rotation(rng)
    R_flipped = R_gt @ axis_angle_rotation(Z, 180.0)
    assert rotation_error_deg(R_flipped, R_gt) == pytest.approx(180.0, abs=1e-4)  # without symmetry (arccos near -1)
    assert rotation_error_deg(R_flipped, R_gt, S) == pytest.approx(0.0, abs=1e-4)
    # a 10° error on top of the flip stays a 10° error; a 90° turn about z is NOT a symmetry
    assert rotation_error_deg(R_flipped @ axis_angle_rotation(X, 10.0), R_gt, S) == pytest.approx(10.0, abs=1e-4)
    assert rotation_error_deg(R_gt @ axis_angle_rotation(Z, 90.0), R_gt, S) == pytest.approx(90.0, abs=1e-4)
    # viewpoint: the flipped GT sees the object from the mirrored direction (x, y, z) → (-x, -y, z)
    t = np.array([0.0, 0.0, 400.0])
    v_gt = pose_view_direction(R_gt, t)
    v_mirror = axis_angle_rotation(Z, 180.0) @ v_gt
    assert viewpoint_error_deg(v_mirror, v_gt) > 1.0 or abs(v_gt[2]) > 0.999
    assert viewpoint_error_deg(v_mirror, v_gt, S) == pytest.approx(0.0, abs=1e-4)


def test_continuous_symmetry_ignores_rotation_about_the_axis_only():
    info = {"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}
    S = symmetry_rotations(info, continuous_step_deg=1.0)
    assert S.shape == (360, 3, 3)
    rng = np.random.default_rng(3)
    R_gt = random_rotation(rng)
    spun = R_gt @ axis_angle_rotation(Z, 123.4)  # any spin about the symmetry axis
    assert rotation_error_deg(spun, R_gt) > 100
    # discretised every 1°: the residual is at most 0.5°
    assert rotation_error_deg(spun, R_gt, S) <= 0.5 + 1e-9
    tilted = R_gt @ axis_angle_rotation(X, 25.0)  # a tilt of the axis is a real error
    assert rotation_error_deg(tilted, R_gt, S) == pytest.approx(25.0, abs=1e-4)
    t = np.array([30.0, 10.0, 500.0])
    assert viewpoint_error_deg(pose_view_direction(spun, t), pose_view_direction(R_gt, t), S) <= 0.5 + 1e-9
    assert viewpoint_error_deg(pose_view_direction(tilted, t), pose_view_direction(R_gt, t), S) > 5


def test_discrete_and_continuous_symmetries_combine():
    flip_x = np.eye(4)
    flip_x[:3, :3] = axis_angle_rotation(X, 180.0)  # a cylinder: spin about z and turn upside down
    info = {"symmetries_discrete": [flip_x.reshape(-1).tolist()],
            "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}
    S = symmetry_rotations(info, continuous_step_deg=2.0)
    assert S.shape == (2 * 180, 3, 3)
    R_gt = random_rotation(np.random.default_rng(4))
    both = R_gt @ axis_angle_rotation(X, 180.0) @ axis_angle_rotation(Z, 60.0)
    assert rotation_error_deg(both, R_gt, S) == pytest.approx(0.0, abs=1e-4)


def test_class_and_pose_accuracy_needs_both_and_is_strict_at_the_threshold():
    errors = np.array([1.0, 14.9, 15.0, 3.0, 40.0])
    right_class = np.array([True, True, True, False, True])
    # correct: #0 and #1; #2 is not below 15; #3 has the wrong class; #4 is too far
    assert class_and_pose_accuracy(errors, right_class) == pytest.approx(40.0)
    assert class_and_pose_accuracy(errors, right_class, threshold_deg=45.0) == pytest.approx(80.0)
    assert np.isnan(class_and_pose_accuracy(np.array([]), np.array([], bool)))
    curve = accuracy_curve(errors, right_class, np.array([5.0, 15.0, 15.1, 45.0]))
    np.testing.assert_allclose(curve, [20.0, 40.0, 60.0, 80.0])


def test_summarise_counts_class_pose_and_medians():
    errors = np.array([5.0, 20.0, 10.0, 100.0])
    pred = np.array([1, 1, 5, 1])
    gt = np.array([1, 1, 1, 5])
    s = summarise(errors, pred, gt)
    assert s["n"] == 4
    assert s["class_accuracy"] == pytest.approx(50.0)
    assert s["acc"] == pytest.approx(25.0)  # only #0
    assert s["pose_acc_given_class"] == pytest.approx(50.0)  # #0 of {#0, #1}
    assert s["median_error_deg"] == pytest.approx(12.5)  # over right-class queries 5 and 20
    assert s["median_error_all_deg"] == pytest.approx(15.0)
    empty = summarise(np.array([]), np.array([]), np.array([]))
    assert empty["n"] == 0 and np.isnan(empty["acc"]) and np.isnan(empty["median_error_deg"])


def test_confusion_matrix_rows_are_truth():
    m = confusion_matrix(np.array([1, 5, 5, 8]), np.array([1, 1, 5, 8]), [1, 5, 8])
    np.testing.assert_array_equal(m, [[1, 1, 0], [0, 1, 0], [0, 0, 1]])


def test_a_non_involutive_symmetry_is_applied_in_the_model_frame_with_the_right_handedness():
    """Only a +90° turn about model z listed: R_gt @ Rz(90) is equivalent, and it sees the object from Rz(90).T @ v."""
    turn = np.eye(4)
    turn[:3, :3] = axis_angle_rotation(Z, 90.0)
    S = symmetry_rotations({"symmetries_discrete": [turn.reshape(-1).tolist()]})
    R_gt = random_rotation(np.random.default_rng(5))
    equivalent = R_gt @ axis_angle_rotation(Z, 90.0)
    assert rotation_error_deg(equivalent, R_gt, S) == pytest.approx(0.0, abs=1e-4)
    assert rotation_error_deg(axis_angle_rotation(Z, 90.0) @ R_gt, R_gt, S) > 1  # camera-frame turn: not a symmetry
    t = np.array([50.0, -20.0, 450.0])
    v_gt = pose_view_direction(R_gt, t)
    v_equivalent = pose_view_direction(equivalent, t)
    np.testing.assert_allclose(v_equivalent, axis_angle_rotation(Z, 90.0).T @ v_gt, atol=1e-12)
    assert viewpoint_error_deg(v_equivalent, v_gt, S) == pytest.approx(0.0, abs=1e-4)
    wrong_way = axis_angle_rotation(Z, 90.0) @ v_gt
    assert viewpoint_error_deg(wrong_way, v_gt, S) > 1 or abs(v_gt[2]) > 0.999


def test_oracle_errors_are_the_best_template_with_symmetries():
    rng = np.random.default_rng(6)
    R_gt = random_rotation(rng)
    templates = np.stack([R_gt @ axis_angle_rotation(X, a) for a in (40.0, 12.0, 90.0)])
    assert oracle_rotation_error_deg(templates, R_gt) == pytest.approx(12.0, abs=1e-4)
    flipped = np.stack([R_gt @ axis_angle_rotation(Z, 180.0) @ axis_angle_rotation(X, 3.0), templates[0]])
    flip = np.eye(4)
    flip[:3, :3] = axis_angle_rotation(Z, 180.0)
    S = symmetry_rotations({"symmetries_discrete": [flip.reshape(-1).tolist()]})
    assert oracle_rotation_error_deg(flipped, R_gt) == pytest.approx(40.0, abs=1e-4)
    assert oracle_rotation_error_deg(flipped, R_gt, S) == pytest.approx(3.0, abs=1e-4)
    views = np.stack([template_view_direction(R) for R in templates])
    v_gt = template_view_direction(R_gt)
    assert oracle_viewpoint_error_deg(views, v_gt) == pytest.approx(
        min(viewpoint_error_deg(v, v_gt) for v in views), abs=1e-9)


def test_nearest_rotation_repairs_a_slightly_skewed_ground_truth():
    rng = np.random.default_rng(7)
    R = random_rotation(rng)
    skewed = R @ (np.eye(3) + np.diag([0.012, -0.004, 0.0]))  # like LM-O's worst GT (1% off)
    # the raw matrix fools the geodesic formula: a 4° error reads as almost none
    assert rotation_error_deg(R @ axis_angle_rotation(X, 4.0), skewed) < 3.0
    repaired = nearest_rotation(skewed)
    np.testing.assert_allclose(repaired @ repaired.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(repaired) == pytest.approx(1.0)
    np.testing.assert_allclose(repaired, R, atol=1e-2)
    assert rotation_error_deg(R @ axis_angle_rotation(X, 4.0), repaired) == pytest.approx(4.0, abs=0.3)
