"""The BOP pose errors, recalls and pose matching (model_export/pose_error.py) on hand-worked examples."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from model_export import pose_error as pe

# A planar 4-point model (mm), symmetric under 180° about z: +-10 along x, +-20 along y.
FOUR = np.array([[10.0, 0, 0], [-10.0, 0, 0], [0, 20.0, 0], [0, -20.0, 0]])
I3 = np.eye(3)
T = np.array([0.0, 0.0, 1000.0])


def rot_z(deg: float) -> np.ndarray:
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])


FLIP_Z = [[-1, 0, 0, 0], [0, -1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]  # 180° about z, row-major 4x4


def test_translation_only_error():
    # every point moves by (3, 4, 0): 5 mm each, so ADD = MSSD = 5; ADI: each GT point's nearest estimated point is
    # its own moved copy (5 mm; the next nearest is >= 15 mm away), so ADI = 5 too
    t_e = T + [3.0, 4.0, 0.0]
    syms = pe.symmetry_transformations({})
    assert pe.add(I3, t_e, I3, T, FOUR) == pytest.approx(5.0)
    assert pe.mssd(I3, t_e, I3, T, FOUR, syms) == pytest.approx(5.0)
    assert pe.adi(I3, t_e, I3, T, FOUR) == pytest.approx(5.0)
    assert pe.add(I3, T, I3, T, FOUR) == 0.0


def test_rotation_error_mssd_is_the_worst_point_add_the_mean():
    # 90° about z: (10, 0, 0) -> (0, 10, 0) moves |(-10, 10)| = 14.142 mm; (0, 20, 0) -> (-20, 0, 0) moves 28.284 mm.
    # MSSD = max = 28.284; ADD = mean of (14.142, 14.142, 28.284, 28.284) = 21.213
    syms = pe.symmetry_transformations({})
    assert pe.mssd(rot_z(90), T, I3, T, FOUR, syms) == pytest.approx(np.sqrt(800))
    assert pe.add(rot_z(90), T, I3, T, FOUR) == pytest.approx((2 * np.sqrt(200) + 2 * np.sqrt(800)) / 4)


def test_a_180_degree_discrete_symmetry_makes_mssd_zero():
    # estimate turned 180° about z from the truth: without the symmetry, (0, 20, 0) lands on (0, -20, 0): 40 mm
    none = pe.symmetry_transformations({})
    flip = pe.symmetry_transformations({"symmetries_discrete": [np.ravel(FLIP_Z).tolist()]})
    assert len(none) == 1 and len(flip) == 2
    np.testing.assert_allclose(flip[0]["R"], I3)  # identity first
    assert pe.mssd(rot_z(180), T, I3, T, FOUR, none) == pytest.approx(40.0)
    assert pe.mssd(rot_z(180), T, I3, T, FOUR, flip) == pytest.approx(0.0, abs=1e-9)
    # ADD counts the flip (each point moves 20 or 40 mm: mean 30), ADI does not (the point set maps onto itself)
    assert pe.add(rot_z(180), T, I3, T, FOUR) == pytest.approx(30.0)
    assert pe.adi(rot_z(180), T, I3, T, FOUR) == pytest.approx(0.0, abs=1e-9)
    assert pe.add_or_adi(rot_z(180), T, I3, T, FOUR, symmetric=True) == pytest.approx(0.0, abs=1e-9)
    assert pe.add_or_adi(rot_z(180), T, I3, T, FOUR, symmetric=False) == pytest.approx(30.0)


def test_a_discrete_symmetry_translation_is_in_mm():
    # 180° about the vertical line x = 10 mm, y = 0: x -> 20 - x, y -> -y, i.e. R = diag(-1, -1, 1), t = (20, 0, 0).
    # The model {(0,0,0), (20,0,0), (10,5,0), (10,-5,0)} maps onto itself.
    pts = np.array([[0.0, 0, 0], [20.0, 0, 0], [10.0, 5, 0], [10.0, -5, 0]])
    sym4 = [[-1, 0, 0, 20], [0, -1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]
    syms = pe.symmetry_transformations({"symmetries_discrete": [np.ravel(sym4).tolist()]})
    np.testing.assert_allclose(syms[1]["t"], [20.0, 0, 0])
    R_g = rot_z(30)
    # the estimate is the truth composed with the symmetry: R_g S_R, R_g S_t + t_g
    R_e, t_e = R_g @ syms[1]["R"], R_g @ syms[1]["t"] + T
    assert pe.mssd(R_e, t_e, R_g, T, pts, syms) == pytest.approx(0.0, abs=1e-9)
    # without it: (0,0,0) is where (20,0,0) should be (20 mm), (10,5,0) where (10,-5,0) should be (10 mm): max 20
    assert pe.mssd(R_e, t_e, R_g, T, pts, syms[:1]) == pytest.approx(20.0)


def test_continuous_symmetry_sampling_and_a_cylinder_turned_about_its_axis():
    # bop_toolkit: ceil(pi / 0.01) = ceil(314.16) = 315 rotations about the axis, 2 pi / 315 apart
    cyl = {"diameter": float(np.hypot(100.0, 60.0)), "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}
    syms = pe.symmetry_transformations(cyl)
    assert len(syms) == 315
    np.testing.assert_allclose(syms[0]["R"], I3, atol=1e-12)
    np.testing.assert_allclose(syms[1]["R"], rot_z(360 / 315), atol=1e-12)
    # with a discrete one too: every (discrete, continuous) pair, 2 x 315
    assert len(pe.symmetry_transformations({**cyl, "symmetries_discrete": [np.ravel(FLIP_Z).tolist()]})) == 630
    # a cylinder of radius 50 mm, 60 mm tall (diameter 116.6 mm): 36 rim points at z = +-30
    angles = np.radians(np.arange(0, 360, 10))
    rim = np.stack([50 * np.cos(angles), 50 * np.sin(angles), np.zeros_like(angles)], axis=1)
    pts = np.concatenate([rim + [0, 0, 30], rim - [0, 0, 30]])
    # turned 37° about its axis: without symmetry a rim point moves 2 * 50 * sin(18.5°) = 31.7 mm; with the sampled
    # symmetry the nearest sample is at most half a step (pi / 315 rad) away: at most 50 * pi / 315 = 0.499 mm,
    # under 1 % of the diameter (1.17 mm)
    assert pe.mssd(rot_z(37), T, I3, T, pts, syms[:1]) == pytest.approx(2 * 50 * np.sin(np.radians(18.5)))
    error = pe.mssd(rot_z(37), T, I3, T, pts, syms)
    assert error < 0.5 and error < 0.01 * cyl["diameter"]


def test_continuous_symmetry_about_an_offset_axis():
    # axis z (given unnormalised) through (10, 0, 0): each sample R turns about that line, t = offset - R offset,
    # so (10, 0, 5), a point on the axis, stays where it is under every one of them
    syms = pe.symmetry_transformations({"symmetries_continuous": [{"axis": [0, 0, 2], "offset": [10, 0, 0]}]})
    on_axis = np.array([10.0, 0, 5])
    for s in syms:
        np.testing.assert_allclose(s["R"] @ on_axis + s["t"], on_axis, atol=1e-9)


def test_mspd_with_a_simple_camera():
    # K: f = 100 px, centre (50, 50). The planar model at Z = 1000 mm.
    K = np.array([[100.0, 0, 50], [0, 100.0, 50], [0, 0, 1]])
    syms = pe.symmetry_transformations({})
    # a 10 mm shift along x at Z = 1000: every point moves 100 * 10 / 1000 = 1 px
    assert pe.mspd(I3, T + [10.0, 0, 0], I3, T, K, FOUR, syms) == pytest.approx(1.0)
    # pushed back to Z = 2000 (1000 mm of MSSD): (0, 20, 0) projects 100 * 20 / 2000 = 1 px from the centre instead
    # of 2 px: 1 px; (10, 0, 0) 0.5 px instead of 1: 0.5. MSPD = 1 px
    assert pe.mspd(I3, T * 2, I3, T, K, FOUR, syms) == pytest.approx(1.0)
    assert pe.mssd(I3, T * 2, I3, T, FOUR, syms) == pytest.approx(1000.0)
    np.testing.assert_allclose(pe.project_points(FOUR, K, I3, T), [[51, 50], [49, 50], [50, 52], [50, 48]])
    # the flip of the symmetric model again projects onto itself with the symmetry
    flip = pe.symmetry_transformations({"symmetries_discrete": [np.ravel(FLIP_Z).tolist()]})
    assert pe.mspd(rot_z(180), T, I3, T, K, FOUR, flip) == pytest.approx(0.0, abs=1e-9)
    assert pe.mspd(rot_z(180), T, I3, T, K, FOUR, syms) == pytest.approx(4.0)  # (0,20,0) -> (0,-20,0): 2 + 2 px


def test_nearest_distances_numpy_fallback_matches_the_kd_tree(monkeypatch):
    rng = np.random.default_rng(0)
    points, queries = rng.normal(size=(3000, 3)), rng.normal(size=(2500, 3))
    brute = np.sqrt(((queries[:, None] - points[None]) ** 2).sum(-1)).min(1)
    np.testing.assert_allclose(pe.nearest_distances(queries, points), brute, atol=1e-9)
    monkeypatch.setitem(sys.modules, "scipy.spatial", None)  # import now fails: the chunked numpy path
    np.testing.assert_allclose(pe.nearest_distances(queries, points), brute, atol=1e-6)


def test_adi_goes_from_each_gt_point_to_the_nearest_estimated_one():
    # as bop_toolkit: model {0, 10} mm on x, estimate shifted +10 mm along x: estimated points {10, 20}. From GT 0
    # the nearest estimated point is 10 (10 mm), from GT 10 it is 10 (0 mm): ADI = 5 (ADD would say 10)
    pts = np.array([[0.0, 0, 0], [10.0, 0, 0]])
    assert pe.adi(I3, T + [10.0, 0, 0], I3, T, pts) == pytest.approx(5.0)
    assert pe.add(I3, T + [10.0, 0, 0], I3, T, pts) == pytest.approx(10.0)
    # the direction matters: model {(0,0), (10,0), (20,0), (0,30)} (z = 0), estimate turned 90° about z:
    # {(0,0), (0,10), (0,20), (-30,0)}. From each GT point to the nearest estimated one: 0, 10 (to (0,0)),
    # 20 (to (0,0)), 10 (to (0,20)): ADI = 40 / 4 = 10. (The other way round it would be (0 + 10 + 10 + 30) / 4 = 12.5.)
    pts = np.array([[0.0, 0, 0], [10.0, 0, 0], [20.0, 0, 0], [0, 30.0, 0]])
    assert pe.adi(rot_z(90), T, I3, T, pts) == pytest.approx(10.0)


def test_average_recall_over_the_bop_thresholds():
    np.testing.assert_allclose(pe.MSSD_THRESHOLDS, np.arange(1, 11) * 0.05)
    np.testing.assert_allclose(pe.MSPD_THRESHOLDS, np.arange(1, 11) * 5.0)
    # MSSD errors 3, 12, 26 mm and one missing target, diameter 100 mm: 0.03, 0.12, 0.26, inf.
    # below 0.05, 0.10: 1 of 4; 0.15, 0.20, 0.25: 2; 0.30 ... 0.50 (5 thresholds): 3.
    # AR = (1 + 1 + 2 + 2 + 2 + 3 * 5) / 4 / 10 = 23 / 40 = 0.575
    errors = np.array([3.0, 12.0, 26.0, np.inf])
    np.testing.assert_allclose(pe.recall_curve(errors / 100, pe.MSSD_THRESHOLDS),
                               [.25, .25, .5, .5, .5, .75, .75, .75, .75, .75])
    assert pe.ar_mssd(errors, np.full(4, 100.0)) == pytest.approx(0.575)
    # MSPD at an image 1280 wide: the thresholds double, i.e. errors halve: 8, 30, 120 px -> 4, 15, 60.
    # below 5, 10, 15: 1 of 3 (15 is not below 15); 20 ... 50 (7 thresholds): 2. AR = (3 + 14) / 3 / 10 = 0.5667
    assert pe.ar_mspd(np.array([8.0, 30.0, 120.0]), np.full(3, 1280.0)) == pytest.approx(17 / 30)
    assert pe.ar_mspd(np.array([8.0, 30.0, 120.0]), np.full(3, 640.0)) == pytest.approx(
        (0 + 1 + 1 + 1 + 1 + 1 + 2 + 2 + 2 + 2) / 30)  # at 640 wide: 8 < 10, 30 < 35
    assert pe.average_recall(np.array([np.nan]), pe.MSSD_THRESHOLDS) == 0.0
    assert pe.recall_curve(np.array([]), pe.MSSD_THRESHOLDS).tolist() == [0.0] * 10


def test_pose_matching_is_greedy_by_score_and_keeps_inst_count():
    # two GT instances; estimate A (score 0.9) is 0.01 from GT 0 and 0.02 from GT 1, B (score 0.5) 0.03 from GT 0
    # and not computed (inf) for GT 1. At threshold 0.05: A goes first and takes its lowest, GT 0; B's only candidate
    # is taken: 1 match (an optimal assignment would find 2: greedy by score is BOP's rule)
    errors = np.array([[0.01, 0.02], [0.03, np.inf]])
    matched = pe.match_poses(errors, np.array([0.9, 0.5]), 0.05)
    assert matched.tolist() == [0, -1]
    # B first (higher score): it takes GT 0 (0.03), then A takes GT 1 (0.02): both matched
    assert pe.match_poses(errors, np.array([0.4, 0.5]), 0.05).tolist() == [1, 0]
    # at 0.025 B's 0.03 is too large even though it goes first: A takes GT 0 (its lowest, 0.01)
    assert pe.match_poses(errors, np.array([0.4, 0.5]), 0.025).tolist() == [0, -1]
    # an estimate takes the GT with its lowest error, not the first one below the threshold
    assert pe.match_poses(np.array([[0.04, 0.02]]), np.array([1.0]), 0.05).tolist() == [-1, 0]
    # the errors must be strictly below the threshold
    assert pe.match_poses(errors, np.array([0.9, 0.5]), 0.01).tolist() == [-1, -1]
    # inst_count = 1: only the best-scored estimate is kept (B here), so only GT 0 can be found
    assert pe.match_poses(errors, np.array([0.4, 0.5]), 0.05, max_estimates=1).tolist() == [1, -1]
    # an invalid GT cannot be matched: A then takes GT 1
    assert pe.match_poses(errors, np.array([0.9, 0.5]), 0.05, gt_valid=np.array([False, True])).tolist() == [-1, 0]
    # equal scores keep the given order (a stable sort, as bop_toolkit's sorted(..., reverse=True))
    assert pe.match_poses(np.array([[0.01], [0.001]]), np.array([0.5, 0.5]), 0.05).tolist() == [0]


def test_matched_recall_pools_targets_and_counts_missing_ones():
    # group 1: the two-instance image above (1 match at 0.05, 2 with B first); group 2: a target with no estimate.
    # thresholds 0.015 and 0.05 with A first: at 0.015 A takes GT 0 (0.01): 1; at 0.05: 1 (see above). 3 targets.
    groups = [pe.MatchGroup(1, np.array([[0.01, 0.02], [0.03, np.inf]]), np.array([0.9, 0.5]), np.array([True, True])),
              pe.MatchGroup(2, np.zeros((0, 1)), np.zeros(0), np.array([True]))]
    hits, targets = pe.matched_recalls(groups, np.array([0.015, 0.05]))
    assert hits.tolist() == [1, 1] and targets == 3
    ar, curve = pe.matched_average_recall(groups, np.array([0.015, 0.05]))
    assert curve.tolist() == pytest.approx([1 / 3, 1 / 3]) and ar == pytest.approx(1 / 3)
    # an invalid GT is no target
    hits, targets = pe.matched_recalls([pe.MatchGroup(1, np.array([[0.01, 0.02]]), np.array([1.0]),
                                                      np.array([True, False]))], np.array([0.05]))
    assert hits.tolist() == [1] and targets == 1


def test_is_symmetric():
    assert not pe.is_symmetric({"diameter": 1.0})
    assert not pe.is_symmetric({"symmetries_discrete": []})
    assert pe.is_symmetric({"symmetries_discrete": [np.ravel(FLIP_Z).tolist()]})
    assert pe.is_symmetric({"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]})
