"""The correspondence stage's pure parts: cell depths, lifting cells to 3D, mutual pairs, and the two solvers."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from service.engine.checks import ShapeError
from service.engine.geometry.rotations import geodesic_deg, look_at_R_m2c, rot_z_deg
from service.engine.match.kernels import guided_pnp_ransac
from service.engine.pose.correspondence import (
    cell_correspondences,
    cell_depths,
    grid_to_image,
    lift_cells,
    pnp_pose,
    pnp_refine,
    rotation_prior_refine,
    template_lean,
    translation_given_rotation,
)

K = np.array([[600.0, 0.0, 320.0], [0.0, 610.0, 240.0], [0.0, 0.0, 1.0]])


def random_rotation(rng) -> np.ndarray:
    direction = rng.standard_normal(3)
    return rot_z_deg(rng.uniform(0, 360)) @ look_at_R_m2c((direction / np.linalg.norm(direction))[None])[0]


def project(points: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    camera = points @ R.T + t
    return camera[:, :2] / camera[:, 2:] * K[[0, 1], [0, 1]] + K[:2, 2]


def test_cell_depths_average_object_pixels_only_and_mark_empty_cells():
    depth = np.zeros((100, 100), np.float32)
    depth[:, :50] = 400.0
    depth[:, 50:60] = 500.0  # the cell spanning x 40..60 sees both surfaces
    cells = cell_depths(depth, x0=0, y0=0, side=100, grid=(5, 5))
    assert np.allclose(cells[:, :2], 400.0)
    assert np.allclose(cells[:, 2], 450.0)  # mean of its object samples, background left out
    assert np.isnan(cells[:, 3:]).all()
    # a square hanging over the image edge: its outside cells have no depth, not the edge pixel's
    over = cell_depths(depth, x0=-40, y0=0, side=100, grid=(5, 5))
    assert np.isnan(over[:, :2]).all() and np.allclose(over[:, 2:4], 400.0)


def test_lifted_cells_project_back_onto_their_cell_centres():
    rng = np.random.default_rng(0)
    R = np.stack([random_rotation(rng) for _ in range(3)])
    depths = rng.uniform(900, 1100, size=(3, 4, 4)).astype(np.float32)
    depths[0, 0, 0] = np.nan
    squares = np.array([[100.0, 60.0, 120.0], [90.0, 80.0, 100.0], [0.0, 0.0, 320.0]])
    distance = 1000.0
    points = lift_cells(depths, squares, K, R, distance)
    assert points.shape == (3, 4, 4, 3) and np.isnan(points[0, 0, 0]).all()
    for n in range(3):
        x0, y0, side = squares[n]
        cols, rows = np.meshgrid(np.arange(4), np.arange(4))
        centres = np.stack([x0 + (cols + 0.5) * side / 4, y0 + (rows + 0.5) * side / 4], axis=-1).reshape(-1, 2)
        known = np.isfinite(points[n].reshape(-1, 3)).all(axis=1)
        pixels = project(points[n].reshape(-1, 3)[known], R[n], np.array([0, 0, distance]))
        assert np.allclose(pixels, centres[known], atol=1e-2)
        camera_z = (points[n].reshape(-1, 3)[known] @ R[n].T)[:, 2] + distance
        assert np.allclose(camera_z, depths[n].reshape(-1)[known], rtol=1e-5)


def test_mutual_pairs_follow_a_shifted_query_with_subcell_positions():
    """A query grid showing the template's cells two columns to the right pairs each cell with its shifted
    location; a cell whose descriptor is absent from the query is dropped by the cosine floor."""
    rng = np.random.default_rng(1)
    grid, dim = (6, 6), 64  # random unit vectors in 64 dimensions have cosines of about ±0.13
    template = rng.standard_normal((12, dim)).astype(np.float32)
    template /= np.linalg.norm(template, axis=1, keepdims=True)
    locations = np.array([r * 6 + c for r in range(1, 4) for c in range(0, 4)])
    query = rng.standard_normal((36, dim)).astype(np.float32) * 0.05
    for row, location in zip(template[:-1], locations[:-1]):
        query[location + 2] = row
    query /= np.linalg.norm(query, axis=1, keepdims=True)
    pairs = cell_correspondences(template, query, grid, min_cosine=0.6)
    assert set(pairs.template_rows.tolist()) == set(range(11))
    expected = np.stack(np.divmod(locations[pairs.template_rows] + 2, 6), axis=1) + 0.5
    assert np.abs(pairs.query_cells - expected).max() <= 0.5
    pixels = grid_to_image(pairs.query_cells, 10.0, 20.0, 60.0, grid)
    assert np.allclose(pixels, np.stack([10 + pairs.query_cells[:, 1] * 10, 20 + pairs.query_cells[:, 0] * 10], 1))


def test_subcell_positions_lean_into_the_object_at_its_outline_and_the_centres_do_not():
    """A query grid showing the template exactly: every masked cell pairs with its own cell, so the centres are
    exact. Descriptors vary smoothly over the object (neighbours alike, as a backbone's are) and the background
    is unlike them, so an outline cell's cosine map is higher on its object side: the parabola moves its
    position inwards although the query is not shifted at all."""
    rng = np.random.default_rng(5)
    grid, dim = (8, 8), 64
    base, along_rows, along_cols = (rng.standard_normal(dim) for _ in range(3))
    descriptors = rng.standard_normal((64, dim))  # background: unlike the object and each other
    object_cells = [(r, c) for r in range(2, 6) for c in range(2, 6)]
    for r, c in object_cells:
        descriptors[r * 8 + c] = base + 0.3 * (r * along_rows + c * along_cols)
    descriptors /= np.linalg.norm(descriptors, axis=1, keepdims=True)
    locations = np.array([r * 8 + c for r, c in object_cells])
    pairs = cell_correspondences(descriptors[locations].astype(np.float32), descriptors.astype(np.float32), grid,
                                 min_cosine=0.5)
    assert len(pairs.template_rows) == len(object_cells)
    own = np.stack(np.divmod(locations[pairs.template_rows], 8), axis=1) + 0.5
    assert np.array_equal(pairs.query_centres, own)
    inwards = (4.0 - own) * (pairs.query_cells - pairs.query_centres)  # the object's centre is at (4, 4)
    outline = np.abs(own - 4.0) > 1.0  # per axis: the cell is on the outline along that axis (centre ± 1.5)
    assert outline.sum(axis=0).tolist() == [8, 8]  # 2 outline rows and 2 outline columns of 4 cells
    assert (inwards[outline] > 0.01).all(), inwards[outline]
    assert np.abs(pairs.query_cells - own).max() <= 0.5
    # The template's own lean is most of it: subtracted, the positions come back near the centres.
    lean = template_lean(descriptors[locations], locations, grid)
    debiased = cell_correspondences(descriptors[locations].astype(np.float32), descriptors.astype(np.float32),
                                    grid, min_cosine=0.5, lean=lean)
    assert np.array_equal(debiased.query_centres, pairs.query_centres)
    left = np.abs(debiased.query_cells - debiased.query_centres)
    assert left.max() < 0.5 * np.abs(pairs.query_cells - pairs.query_centres)[outline].min(), left.max()


def _reference_lean(rows: np.ndarray, locations: np.ndarray, grid: tuple[int, int]) -> np.ndarray:
    """template_lean in plain numpy, looked up cell by cell."""
    height, width = grid
    where = {int(location): m for m, location in enumerate(locations)}
    out = np.zeros((len(locations), 2))
    for m, location in enumerate(locations):
        row, col = divmod(int(location), width)
        for axis, (d_row, d_col) in enumerate(((1, 0), (0, 1))):
            sides = []
            for sign in (-1, 1):
                r, c = row + sign * d_row, col + sign * d_col
                k = where.get(r * width + c) if 0 <= r < height and 0 <= c < width else None
                sides.append(float(rows[m] @ rows[k]) if k is not None else 0.0)
            curvature = sides[0] - 2.0 + sides[1]
            out[m, axis] = np.clip(0.5 * (sides[0] - sides[1]) / curvature, -0.5, 0.5) if curvature < 0 else 0.0
    return out


def test_template_lean_matches_a_cell_by_cell_reference_on_random_masks():
    rng = np.random.default_rng(8)
    for grid in ((14, 14), (6, 9)):
        for share in (0.2, 0.5, 0.9):
            locations = np.flatnonzero(rng.random(grid[0] * grid[1]) < share)
            rows = rng.standard_normal((len(locations), 24)).astype(np.float32) + 1.0  # alike: positive cosines
            rows /= np.linalg.norm(rows, axis=1, keepdims=True)
            assert np.allclose(template_lean(rows, locations, grid), _reference_lean(rows, locations, grid),
                               atol=1e-5)
    assert template_lean(np.zeros((0, 24), np.float32), np.zeros(0, np.int64), (14, 14)).shape == (0, 2)


def _reference_pairs(template_rows: np.ndarray, query: np.ndarray, grid: tuple[int, int], min_cosine: float,
                     lean: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """cell_correspondences in plain numpy: mutual argmaxes, then a parabola through each peak and its
    neighbours along each axis, less the lean, within ±0.5 and none at the grid's edge."""
    height, width = grid
    cosine = template_rows @ query.T
    best_query, best_template = cosine.argmax(axis=1), cosine.argmax(axis=0)
    rows = np.arange(len(template_rows))
    rows = rows[(best_template[best_query] == rows) & (cosine[rows, best_query] >= min_cosine)]
    cell_row, cell_col = np.divmod(best_query[rows], width)
    maps = cosine[rows].reshape(-1, height, width)
    offsets = np.zeros((len(rows), 2))
    for k in range(len(rows)):
        for axis, (position, size) in enumerate(((cell_row[k], height), (cell_col[k], width))):
            if not 0 < position < size - 1:
                continue
            step = np.eye(2, dtype=int)[axis]
            before, peak, after = (maps[k, cell_row[k] + sign * step[0], cell_col[k] + sign * step[1]]
                                   for sign in (-1, 0, 1))
            curvature = before - 2 * peak + after
            vertex = np.clip(0.5 * (before - after) / curvature, -0.5, 0.5) if curvature < 0 else 0.0
            offsets[k, axis] = np.clip(vertex - lean[rows[k], axis], -0.5, 0.5)
    centres = np.stack([cell_row + 0.5, cell_col + 0.5], axis=1)
    return rows, centres + offsets, centres


def test_mutual_pairs_match_a_numpy_reference_on_random_cosines_edges_and_ties():
    rng = np.random.default_rng(9)
    for grid, masked, min_cosine in (((14, 14), 120, 0.2), ((6, 9), 30, -1.0), ((14, 14), 196, 0.5)):
        query = rng.standard_normal((grid[0] * grid[1], 16)).astype(np.float32)
        query /= np.linalg.norm(query, axis=1, keepdims=True)
        template = query[rng.choice(len(query), masked, replace=False)] + 0.4 * rng.standard_normal((masked, 16))
        template = (template / np.linalg.norm(template, axis=1, keepdims=True)).astype(np.float32)
        template[1] = template[0]  # a tie: both rows have the same best query cell, the first one wins it
        lean = rng.uniform(-0.3, 0.3, (masked, 2))
        pairs = cell_correspondences(template, query, grid, min_cosine, lean)
        rows, cells, centres = _reference_pairs(template, query, grid, min_cosine, lean)
        assert len(rows) > 10 and 1 not in rows.tolist()
        assert np.array_equal(pairs.template_rows, rows)
        assert np.allclose(pairs.query_cells, cells, atol=1e-6) and np.array_equal(pairs.query_centres, centres)
        assert (pairs.query_cells != pairs.query_centres).any()


def test_template_lean_points_inwards_at_the_outline_and_is_zero_inside():
    """Three cells in a row, alike: the middle one's cosine map is symmetric (no lean); the end ones lean
    towards the middle along the row, by the parabola through (0, 1, cosine with the middle); across the row
    both neighbours are outside the mask, so no lean there."""
    rng = np.random.default_rng(7)
    base = rng.standard_normal(32)
    rows = np.stack([base + 0.3 * rng.standard_normal(32) for _ in range(3)])
    rows /= np.linalg.norm(rows, axis=1, keepdims=True)
    middle_row = rows[0] + rows[2]  # make the middle equally like both ends, so its own map is symmetric
    rows[1] = middle_row / np.linalg.norm(middle_row)
    grid = (5, 5)
    locations = np.array([2 * 5 + 1, 2 * 5 + 2, 2 * 5 + 3])  # row 2, columns 1-3
    lean = template_lean(rows, locations, grid)
    assert np.allclose(lean[:, 0], 0.0)  # across the row
    assert abs(lean[1, 1]) < 1e-6
    cosine = float(rows[0] @ rows[1])
    expected = 0.5 * cosine / (2.0 - cosine)  # vertex of the parabola through (0, 1, cosine)
    assert lean[0, 1] == pytest.approx(expected) and lean[2, 1] == pytest.approx(-expected)
    assert lean[0, 1] > 0.1
    with pytest.raises(ShapeError):
        cell_correspondences(rows.astype(np.float32), np.zeros((25, 32), np.float32), grid, 0.5, lean=lean[:2])


def test_pnp_depth_correction_matches_the_spread_of_the_spread_pixels():
    """Pixels pulled 6 % towards their centroid (as sub-cell positions at an outline are) make the object look
    smaller: the PnP and a correction to their own spread place it too far; the correction to the spread of
    unbiased pixels (the cell centres, in the engine) restores the depth, and the rotation is unchanged."""
    R, t, points, exact = _clean_pairs(np.random.default_rng(6), 100.0, 0.0)
    shrunk = exact.mean(axis=0) + 0.94 * (exact - exact.mean(axis=0))
    own = pnp_pose(points, shrunk, K, R, t, inlier_px=8.0, correct_depth=True)
    unbiased = pnp_pose(points, shrunk, K, R, t, inlier_px=8.0, correct_depth=True, spread_pixels=exact)
    assert own is not None and unbiased is not None
    assert own.t_m2c_mm[2] > 1.04 * t[2]
    assert abs(unbiased.t_m2c_mm[2] - t[2]) < 0.01 * t[2]
    assert np.allclose(unbiased.R_m2c, own.R_m2c)
    with pytest.raises(ShapeError):
        pnp_pose(points, shrunk, K, R, t, inlier_px=8.0, correct_depth=True, spread_pixels=exact[:-1])


@pytest.fixture
def scene():
    """60 points on a 200 mm object at 800 mm, their pixels with 1 px noise, 35 % of them moved far off."""
    rng = np.random.default_rng(2)
    R = random_rotation(rng)
    t = np.array([60.0, -40.0, 800.0])
    points = rng.uniform(-100, 100, size=(60, 3))
    pixels = project(points, R, t) + rng.normal(0, 1.0, size=(60, 2))
    wrong = rng.choice(60, size=21, replace=False)
    pixels[wrong] += rng.uniform(40, 120, size=(21, 2)) * rng.choice([-1, 1], size=(21, 2))
    return R, t, points, pixels, rng


def test_translation_given_rotation_ignores_outliers(scene):
    R, t, points, pixels, _ = scene
    solved = translation_given_rotation(points, pixels, K, R, inlier_px=4.0)
    assert solved is not None and solved.pairs == 60
    assert 35 <= solved.inliers <= 42
    assert np.linalg.norm(solved.t_m2c_mm - t) < 0.01 * t[2]
    assert np.array_equal(solved.R_m2c, R)
    # the plain least squares over every pair is pulled off by the outliers: the consensus is what helps
    A_rows = np.linalg.lstsq(*_linear_system(points, pixels, R), rcond=None)[0]
    assert np.linalg.norm(A_rows - t) > 3 * np.linalg.norm(solved.t_m2c_mm - t)


def _linear_system(points, pixels, R):
    rotated = points @ R.T
    x = (pixels[:, 0] - K[0, 2]) / K[0, 0]
    y = (pixels[:, 1] - K[1, 2]) / K[1, 1]
    A = np.zeros((len(points), 2, 3))
    A[:, 0, 0], A[:, 0, 2], A[:, 1, 1], A[:, 1, 2] = 1.0, -x, 1.0, -y
    b = np.stack([x * rotated[:, 2] - rotated[:, 0], y * rotated[:, 2] - rotated[:, 1]], axis=1)
    return A.reshape(-1, 3), b.reshape(-1)


def test_translation_given_rotation_refuses_too_few_pairs_or_inliers(scene):
    R, t, points, pixels, rng = scene
    assert translation_given_rotation(points[:4], pixels[:4], K, R, inlier_px=4.0, min_pairs=6) is None
    scattered = rng.uniform(0, 640, size=(30, 2))  # no consensus at all
    assert translation_given_rotation(points[:30], scattered, K, R, inlier_px=1.0, min_pairs=12) is None


@pytest.mark.parametrize("ransac", ["opencv", "guided"])
def test_pnp_pose_recovers_rotation_and_translation_from_a_rough_guess(scene, ransac):
    R, t, points, pixels, _ = scene
    R_guess = rot_z_deg(12.0) @ R
    solved = pnp_pose(points, pixels, K, R_guess, t * np.array([1.05, 0.95, 1.1]), inlier_px=4.0, ransac=ransac)
    assert solved is not None
    assert geodesic_deg(solved.R_m2c, R) < 2.0
    assert np.linalg.norm(solved.t_m2c_mm - t) < 0.02 * t[2]
    assert solved.inliers >= 35


def test_pnp_refine_from_a_near_pose_keeps_the_pairs_it_reprojects_close_and_fits_them(scene):
    """Started 2° and a few mm off, the RANSAC-free solve finds the outliers by their reprojection alone (and
    never takes a point behind the camera for an inlier) and lands as close as the RANSAC PnP; started far off,
    too few pairs reproject within the radius: None."""
    R, t, points, pixels, _ = scene
    # one more pair whose point lies behind the camera, where the pinhole would still project it onto its pixel
    behind = R.T @ (-(R @ points[0] + t) - t)
    points, pixels = np.vstack([points, behind]), np.vstack([pixels, project(points[:1], R, t)])
    near = pnp_refine(points, pixels, K, rot_z_deg(2.0) @ R, t + np.array([3.0, -2.0, 8.0]), inlier_px=8.0)
    assert near is not None
    assert geodesic_deg(near.R_m2c, R) < 1.0
    assert np.linalg.norm(near.t_m2c_mm - t) < 0.01 * t[2]
    assert near.inliers == 39 and near.pairs == 61  # the 39 pairs not moved off, not the one behind the camera
    assert pnp_refine(points, pixels, K, rot_z_deg(40.0) @ R, t, inlier_px=8.0) is None
    with pytest.raises(ShapeError):
        pnp_refine(points, pixels[:-1], K, R, t, inlier_px=8.0)


def _clean_pairs(rng, spread_mm: float, noise_px: float):
    """40 points within ``spread_mm`` of the origin of an object at 800 mm, their pixels with ``noise_px`` noise."""
    R = random_rotation(rng)
    t = np.array([30.0, 20.0, 800.0])
    points = rng.uniform(-spread_mm, spread_mm, size=(40, 3))
    return R, t, points, project(points, R, t) + rng.normal(0, noise_px, size=(40, 2))


def test_reprojection_normal_equations_equal_the_numpy_products_and_refuse_points_behind():
    from service.engine.match.kernels import reprojection_normal_equations

    rng = np.random.default_rng(10)
    points = rng.uniform(-40, 40, (30, 3))
    R, t = random_rotation(rng), np.array([10.0, -5.0, 500.0])
    pixels = project(points, R, t) + rng.normal(0, 2, (30, 2))
    normal, gradient = np.empty((6, 6)), np.empty(6)
    assert reprojection_normal_equations(points, pixels, R, t, K[0, 0], K[1, 1], K[0, 2], K[1, 2], 1.5, normal,
                                         gradient)
    # numpy: the rotation columns by central differences of a left perturbation, the translation ones exactly
    residual = ((project(points, R, t) - pixels) / 1.5).ravel()
    jacobian = np.empty((60, 6))
    for j in range(6):
        step = np.zeros(6)
        step[j] = 1e-6
        ahead = project(points, cv2.Rodrigues(step[:3])[0] @ R, t + step[3:])
        behind = project(points, cv2.Rodrigues(-step[:3])[0] @ R, t - step[3:])
        jacobian[:, j] = ((ahead - behind) / 2e-6 / 1.5).ravel()
    assert np.allclose(normal, jacobian.T @ jacobian, rtol=1e-5, atol=1e-6)
    assert np.allclose(gradient, jacobian.T @ residual, rtol=1e-5, atol=1e-6)
    assert not reprojection_normal_equations(points, pixels, R, np.array([0.0, 0.0, -500.0]), K[0, 0], K[1, 1],
                                             K[0, 2], K[1, 2], 1.5, normal, gradient)


def test_rotation_prior_refine_follows_the_pairs_under_a_weak_prior_and_the_prior_under_a_strong_one():
    R, t, points, pixels = _clean_pairs(np.random.default_rng(3), 100.0, 0.5)
    R_prior = rot_z_deg(10.0) @ R
    weak, _ = rotation_prior_refine(points, pixels, K, R, t, R_prior, prior_deg=180.0, min_sigma_px=0.1)
    strong, t_strong = rotation_prior_refine(points, pixels, K, R, t, R_prior, prior_deg=0.01, min_sigma_px=0.1)
    assert geodesic_deg(weak, R) < 0.5
    assert geodesic_deg(strong, R_prior) < 1.0
    assert t_strong[2] > 0


def test_rotation_prior_refine_leans_on_the_prior_more_where_the_pairs_constrain_the_rotation_less():
    # The same 10° disagreement between pairs and prior: pairs spread over a large object pin the rotation,
    # pairs over a small one (or noisy pairs) leave it to the prior.
    rng = np.random.default_rng(4)
    pulls = {}
    for label, spread, noise in (("large", 100.0, 0.5), ("small", 10.0, 0.5), ("noisy", 100.0, 8.0)):
        R, t, points, pixels = _clean_pairs(rng, spread, noise)
        R_prior = rot_z_deg(10.0) @ R
        refined, _ = rotation_prior_refine(points, pixels, K, R, t, R_prior, prior_deg=5.0, min_sigma_px=0.1)
        pulls[label] = geodesic_deg(refined, R)  # how far the prior pulled it from the pairs' rotation
    assert pulls["large"] < 1.0
    assert pulls["small"] > 3 * pulls["large"]
    assert pulls["noisy"] > 3 * pulls["large"]


@pytest.mark.parametrize("ransac", ["opencv", "guided"])
def test_pnp_pose_with_a_prior_stays_between_the_pairs_and_the_guess(scene, ransac):
    R, t, points, pixels, _ = scene
    R_guess = rot_z_deg(12.0) @ R
    free = pnp_pose(points, pixels, K, R_guess, t, inlier_px=4.0, ransac=ransac)
    held = pnp_pose(points, pixels, K, R_guess, t, inlier_px=4.0, prior_deg=0.5, ransac=ransac)
    assert free is not None and held is not None
    assert geodesic_deg(free.R_m2c, R) < 2.0
    assert geodesic_deg(held.R_m2c, R_guess) < geodesic_deg(free.R_m2c, R_guess)
    assert held.inliers == free.inliers


def test_rotation_prior_refine_keeps_the_pose_on_degenerate_pairs():
    # Every pair the same point on the same pixel (a cell matched in each of the pooled templates): the normal
    # equations are singular; the refinement must hand back a pose, not raise.
    R, t = rot_z_deg(5.0), np.array([0.0, 0.0, 500.0])
    points = np.tile([[10.0, -5.0, 3.0]], (8, 1))
    pixels = np.tile(project(points[:1], R, t), (8, 1))
    refined, t_refined = rotation_prior_refine(points, pixels, K, R, t, R, prior_deg=5.0, min_sigma_px=0.1)
    assert np.isfinite(refined).all() and np.isfinite(t_refined).all()
    assert geodesic_deg(refined, R) < 1e-6


def _guided(points, pixels, R_guess, t_guess, inlier_px, max_hypotheses=400, seed=0):
    R_out, t_out, inliers = np.empty((3, 3)), np.empty(3), np.empty(len(points), np.bool_)
    count = guided_pnp_ransac(np.ascontiguousarray(points, np.float64), np.ascontiguousarray(pixels, np.float64),
                              K[0, 0], K[1, 1], K[0, 2], K[1, 2], np.ascontiguousarray(R_guess, np.float64),
                              np.asarray(t_guess, np.float64).copy(), inlier_px, max_hypotheses, 0.99, seed,
                              R_out, t_out, inliers)
    return count, R_out, t_out, inliers


def test_guided_ransac_finds_exactly_the_pairs_that_fit_from_a_guess_30_degrees_off():
    """Exact pixels, 60 % of them moved far off: the three-pair Newton hypotheses started 30° and 10 % of the
    depth away reach the true pose, and the inliers are exactly the pairs not moved (none of the moved ones
    lands within the radius by chance: each is at least 40 px off)."""
    rng = np.random.default_rng(5)
    R, t = random_rotation(rng), np.array([-30.0, 20.0, 700.0])
    points = rng.uniform(-100, 100, size=(50, 3))
    pixels = project(points, R, t)
    moved = rng.choice(50, size=30, replace=False)
    pixels[moved] += rng.uniform(40, 120, size=(30, 2)) * rng.choice([-1, 1], size=(30, 2))
    axis = np.array([1.0, 2.0, -1.0]) / np.sqrt(6.0)
    R_guess = cv2.Rodrigues(axis * np.deg2rad(30.0))[0] @ R
    count, R_found, t_found, inliers = _guided(points, pixels, R_guess, t * [1.0, 1.0, 1.1], inlier_px=2.0)
    expected = np.ones(50, bool)
    expected[moved] = False
    assert count == 20 and np.array_equal(inliers, expected)
    assert geodesic_deg(R_found, R) < 1e-4 and np.linalg.norm(t_found - t) < 1e-3
    # reproducible: the same seed draws the same hypotheses
    again = _guided(points, pixels, R_guess, t * [1.0, 1.0, 1.1], inlier_px=2.0)
    assert np.array_equal(again[1], R_found) and np.array_equal(again[3], inliers)


def test_guided_ransac_keeps_the_guess_where_no_hypothesis_can_be_drawn_or_beats_it():
    rng = np.random.default_rng(6)
    R, t = random_rotation(rng), np.array([0.0, 0.0, 600.0])
    points = rng.uniform(-80, 80, size=(2, 3))  # two pairs: no three-pair hypothesis
    count, R_found, t_found, inliers = _guided(points, project(points, R, t), R, t, inlier_px=1.0)
    assert count == 2 and inliers.all()
    assert np.array_equal(R_found, R) and np.array_equal(t_found, t)
    # no hypotheses allowed: the guess is the answer, its inliers those it reprojects within the radius
    points = rng.uniform(-80, 80, size=(12, 3))
    pixels = project(points, R, t)
    pixels[:4] += 30.0
    count, R_found, _, inliers = _guided(points, pixels, R, t, inlier_px=1.0, max_hypotheses=0)
    assert count == 8 and not inliers[:4].any() and inliers[4:].all() and np.array_equal(R_found, R)
