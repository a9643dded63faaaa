"""viewpoints: icosphere counts (paper numbering), parsing, in-plane angles, template pose order/convention."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from service.engine.geometry.rotations import rot_z_deg
from service.engine.geometry.viewpoints import (
    count_templates,
    inplane_angles,
    parse_views,
    template_rotations,
    view_directions,
    view_rotations,
)
from service.errors import InvalidInput


@pytest.mark.parametrize(
    "level, hemisphere, count",
    [("2", "upper", 301), ("2", "full", 642), ("3", "upper", 1241), ("1", "full", 162), ("0", "full", 42)],
)
def test_view_counts(level, hemisphere, count):
    dirs = view_directions(int(level), hemisphere)
    assert dirs.shape == (count, 3)
    assert dirs.dtype == np.float64


def test_level2_equator_and_pole():
    full = view_directions(2, "full")
    assert int(np.sum(full[:, 2] == 0.0)) == 40
    upper = view_directions(2, "upper")
    assert np.all(upper[:, 2] > 0)
    # one vertex on each pole
    np.testing.assert_allclose(full[0], [0, 0, 1.0], atol=1e-12)
    np.testing.assert_allclose(full[-1], [0, 0, -1.0], atol=1e-12)
    # full = upper + equator + mirror of upper
    assert len(full) == 2 * len(upper) + 40


@pytest.mark.parametrize("level", [0, 1, 2, 3])
@pytest.mark.parametrize("hemisphere", ["upper", "full"])
def test_view_directions_unit_sorted_unique(level, hemisphere):
    dirs = view_directions(level, hemisphere)
    np.testing.assert_allclose(np.linalg.norm(dirs, axis=1), 1.0, atol=1e-12)
    assert np.all(np.diff(np.round(dirs[:, 2], 9)) <= 0), "sorted by decreasing z"
    assert len(np.unique(np.round(dirs, 6), axis=0)) == len(dirs)


def test_view_directions_is_a_copy():
    a = view_directions(1, "full")
    a[:] = 0
    assert np.all(np.linalg.norm(view_directions(1, "full"), axis=1) > 0.99)


def test_view_directions_rejects_bad_hemisphere():
    with pytest.raises(InvalidInput):
        view_directions(2, "lower")


@pytest.mark.parametrize(
    "spec, expected",
    [("upper-2", ("upper", 2)), ("full-2", ("full", 2)), (" full-0 ", ("full", 0)), ("upper-4", ("upper", 4))],
)
def test_parse_views_accepts(spec, expected):
    assert parse_views(spec) == expected


@pytest.mark.parametrize("spec", ["upper", "upper-", "-2", "side-2", "upper-5", "upper--1", "upper-2-3",
                                  "upper-x", "", "full_2", "upper-2.5"])
def test_parse_views_rejects(spec):
    with pytest.raises(InvalidInput) as info:
        parse_views(spec)
    assert "upper-2" in str(info.value) or "full-2" in str(info.value)


def test_inplane_angles():
    np.testing.assert_allclose(inplane_angles(30.0), np.arange(0, 360, 30.0))
    assert len(inplane_angles(30.0)) == 12
    np.testing.assert_allclose(inplane_angles(360.0), [0.0])
    angles = inplane_angles(7.0)
    assert angles[0] == 0.0 and angles[-1] == 357.0 and len(angles) == 52
    assert len(inplane_angles(120.0)) == 3 and inplane_angles(120.0)[-1] == 240.0


def test_count_templates():
    assert count_templates("full-1", 20.0) == 162 * 18 == 2916  # the default set
    assert count_templates("upper-2", 360.0) == 301
    assert count_templates("full-2", 30.0) == 642 * 12
    with pytest.raises(InvalidInput):
        count_templates("full-9", 20.0)
    with pytest.raises(InvalidInput):
        count_templates("full-1", 0.0)


@pytest.mark.parametrize("step", [0.0, -10.0, 360.5, float("nan"), float("inf")])
def test_inplane_angles_rejects(step):
    with pytest.raises(InvalidInput):
        inplane_angles(step)


def test_view_rotations_look_at_origin_with_z_up():
    dirs = view_directions(1, "upper")
    R = view_rotations(dirs)
    assert R.shape == (len(dirs), 3, 3)
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape), atol=1e-9)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-9)
    np.testing.assert_allclose(R[:, 2], -dirs, atol=1e-12)
    off_pole = np.abs(dirs[:, 2]) < 0.99
    z_img = R[off_pole] @ np.array([0, 0, 1.0])
    assert np.all(z_img[:, 1] < 0) and np.allclose(z_img[:, 0], 0, atol=1e-9)


def test_template_rotations_view_major_order():
    view_R = view_rotations(view_directions(0, "upper"))
    angles = inplane_angles(90.0)
    R = template_rotations(view_R, angles)
    assert R.shape == (len(view_R) * len(angles), 3, 3)
    for v in range(len(view_R)):
        for k, a in enumerate(angles):
            np.testing.assert_allclose(R[v * len(angles) + k], rot_z_deg(-a) @ view_R[v], atol=1e-12)
    # angle 0 is the view itself
    np.testing.assert_allclose(R[:: len(angles)], view_R, atol=1e-12)


def test_template_rotations_match_cv2_rotated_projection():
    """Projecting with the template pose = rotating the view's projection by cv2.getRotationMatrix2D(+a)."""
    K = np.array([[300.0, 0, 64.0], [0, 300.0, 64.0], [0, 0, 1]])  # f = 300 px, principal point (64, 64)
    t = np.array([0, 0, 400.0])
    points = np.array([[30.0, 0, 0], [0, 30.0, 0], [0, 0, 30.0], [10.0, -20.0, 15.0]])
    view_R = view_rotations(view_directions(1, "upper")[[3, 17]])
    angles = np.array([0.0, 25.0, 200.0])
    R = template_rotations(view_R, angles)

    def project(Rm):
        pixels = (points @ Rm.T + t) @ K.T
        return pixels[:, :2] / pixels[:, 2:]

    for v in range(len(view_R)):
        uv = project(view_R[v])
        for k, a in enumerate(angles):
            M = cv2.getRotationMatrix2D((64.0, 64.0), float(a), 1.0)
            rotated = uv @ M[:, :2].T + M[:, 2]
            np.testing.assert_allclose(project(R[v * len(angles) + k]), rotated, atol=1e-9)
