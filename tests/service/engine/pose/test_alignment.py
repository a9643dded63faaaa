"""alignment: the warped score is the paper's score at identity, known shifts and scales are recovered, and
the aligned square is where the warp says."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from service.engine.match.matching import exact_scores, l2_normalise
from service.engine.pose.alignment import Warp, aligned_square, best_warp, warp_grid, warped_scores

H = W = 14
D = 16


def random_query(seed: int = 0, smooth: float = 0.0) -> np.ndarray:
    """(H, W, D) unit descriptors; with ``smooth`` > 0 each channel is a blurred field (so bilinear reads of
    it mean something), otherwise independent per location."""
    rng = np.random.default_rng(seed)
    field = rng.normal(size=(H * 4, W * 4, D)).astype(np.float32)
    if smooth:
        field = cv2.GaussianBlur(field, (0, 0), smooth)
    field = cv2.resize(field, (W, H), interpolation=cv2.INTER_AREA) if smooth else field[:H, :W]
    return l2_normalise(field)


def template_of(query: np.ndarray, locations: np.ndarray, shift: tuple[int, int]) -> np.ndarray:
    """Descriptors a template would hold at ``locations`` if the query showed it shifted by ``shift`` cells."""
    rows, cols = locations // W + shift[0], locations % W + shift[1]
    return query[rows, cols]


def test_identity_warp_is_the_papers_score():
    rng = np.random.default_rng(1)
    query = random_query(1)
    locations = np.sort(rng.choice(H * W, 90, replace=False))
    values = l2_normalise(rng.normal(size=(90, D))).astype(np.float32)
    cosine = (values @ query.reshape(-1, D).T).reshape(-1, H, W)
    cells = np.stack([locations // W, locations % W], axis=1)
    dense = np.zeros((1, H * W, D), np.float32)
    dense[0, locations] = values
    mask = np.zeros((1, H * W), bool)
    mask[0, locations] = True
    expected = exact_scores(query.reshape(-1, D), dense, mask, 0.2)[0]
    got = warped_scores(cosine, cells, np.ones(1), np.zeros((1, 2)), 0.2)[0, 0]
    assert got == pytest.approx(expected, abs=1e-6)


def test_locations_warped_off_the_grid_count_zero():
    query = random_query(2)
    locations = np.arange(H * W)
    cosine = (query.reshape(-1, D) @ query.reshape(-1, D).T).reshape(-1, H, W)  # the query is its own template
    cells = np.stack([locations // W, locations % W], axis=1)
    scores = warped_scores(cosine, cells, np.ones(1), np.array([[0.0, 0.0], [0.0, W / 2]]), 0.2)
    assert scores[0, 0] == pytest.approx(1.0, abs=1e-5)
    assert scores[0, 1] < 0.55  # half the template lands outside and counts nothing


@pytest.mark.parametrize("shift", [(0, 0), (2, -1), (-1, 1), (1, 2)])
def test_integer_shift_is_recovered(shift):
    rng = np.random.default_rng(3)
    query = random_query(3)
    # template cells whose shifted position stays on the grid
    rows, cols = np.meshgrid(np.arange(3, 11), np.arange(3, 11), indexing="ij")
    locations = (rows * W + cols).ravel()
    locations = locations[rng.permutation(len(locations))[:50]]
    values = template_of(query, locations, shift)
    _, warp = best_warp(query, [(values, locations)], warp_grid(2.0, 1.25), threshold=0.2)
    assert warp.scale == pytest.approx(1.0)
    assert warp.shift.tolist() == pytest.approx(list(shift))
    assert warp.score == pytest.approx(1.0, abs=1e-5)
    assert warp.identity_score <= warp.score


def test_scale_and_half_cell_shift_are_found_to_a_refinement_step():
    """A smooth map seen through a known warp: the search lands within its refinement steps of it."""
    query = random_query(4, smooth=6.0)
    scale, shift = 1.1, np.array([0.5, -0.75])
    rows, cols = np.meshgrid(np.arange(2, 12), np.arange(2, 12), indexing="ij")
    locations = (rows * W + cols).ravel()
    # the template's descriptor at cell u is the query's at the warped position (bilinear)
    mapped = scale * (np.stack([rows.ravel(), cols.ravel()], 1) + 0.5 - H / 2) + H / 2 + shift
    map_y, map_x = (mapped[:, 0] - 0.5).astype(np.float32), (mapped[:, 1] - 0.5).astype(np.float32)
    values = np.stack([cv2.remap(query[..., c], map_x[None], map_y[None], cv2.INTER_LINEAR)[0]
                       for c in range(D)], axis=1)
    _, warp = best_warp(query, [(l2_normalise(values), locations)], warp_grid(2.0, 1.25), threshold=0.2)
    assert abs(np.log(warp.scale / scale)) < 0.06
    assert np.abs(warp.shift - shift).max() <= 0.3
    assert warp.score > warp.identity_score


def test_aligned_square():
    identity = Warp(1.0, np.zeros(2), 1.0, 1.0)
    assert aligned_square(10, 20, 140, (H, W), identity).tolist() == pytest.approx([10, 20, 140, 140])
    moved = Warp(1.2, np.array([1.0, -2.0]), 1.0, 1.0)  # one cell down, two left, 20 % larger
    x, y, side, _ = aligned_square(10, 20, 140, (H, W), moved)
    assert side == pytest.approx(168)
    assert x + side / 2 == pytest.approx(10 + 70 - 2 * 10)
    assert y + side / 2 == pytest.approx(20 + 70 + 1 * 10)


def test_warp_grid():
    grid = warp_grid(2.0, 1.25)
    scales, shifts = grid.scales, grid.shifts
    assert len(scales) == 5 and scales[2] == pytest.approx(1.0)
    assert scales[0] == pytest.approx(1 / 1.25) and scales[-1] == pytest.approx(1.25)
    assert len(shifts) == 25 and [0.0, 0.0] in shifts.tolist()
    with pytest.raises(ValueError):
        warp_grid(2.0, 0.9)


def test_the_best_matching_template_is_chosen_and_scored_as_alone():
    rng = np.random.default_rng(6)
    query = random_query(6)
    rows, cols = np.meshgrid(np.arange(3, 11), np.arange(3, 11), indexing="ij")
    locations = (rows * W + cols).ravel()
    noise = [(l2_normalise(rng.normal(size=(n, D))), rng.choice(H * W, n, replace=False)) for n in (40, 70)]
    right = (template_of(query, locations, (1, -1)), locations)
    grid = warp_grid(2.0, 1.25)
    chosen, warp = best_warp(query, [noise[0], right, noise[1]], grid, threshold=0.2)
    alone = best_warp(query, [right], grid, threshold=0.2)[1]
    assert chosen == 1
    assert warp.shift.tolist() == [1.0, -1.0] and warp.score == pytest.approx(alone.score)
    values, locs = noise[0]
    cosine = (values @ query.reshape(-1, D).T).reshape(-1, H, W)
    cells = np.stack([locs // W, locs % W], axis=1)
    both = warped_scores(np.concatenate([cosine, cosine]), np.concatenate([cells, cells]), grid.scales,
                         grid.shifts, 0.2, starts=np.array([0, len(locs)]))
    alone_scores = warped_scores(cosine, cells, grid.scales, grid.shifts, 0.2)
    assert np.allclose(both[0], alone_scores) and np.allclose(both[0], both[1])


def _reference_warped_scores(cosine: np.ndarray, cells: np.ndarray, scales: np.ndarray, shifts: np.ndarray,
                             threshold: float, starts: np.ndarray) -> np.ndarray:
    """``warped_scores`` in numpy, read warp by warp and row by row: each corner off the grid reads 0."""
    m, height, width = cosine.shape
    ends = np.append(starts[1:], m)
    out = np.zeros((len(starts), len(scales), len(shifts)))
    for s, scale in enumerate(scales):
        for t, shift in enumerate(shifts):
            position = scale * (cells + 0.5 - np.array([height, width]) / 2) + np.array([height, width]) / 2 - 0.5
            position = position + shift
            base = np.floor(position).astype(int)
            weight = position - base
            value = np.zeros(m)
            for d_row in (0, 1):
                for d_col in (0, 1):
                    row, col = base[:, 0] + d_row, base[:, 1] + d_col
                    inside = (row >= 0) & (row < height) & (col >= 0) & (col < width)
                    read = np.zeros(m)
                    read[inside] = cosine[np.flatnonzero(inside), row[inside], col[inside]]
                    w_row = weight[:, 0] if d_row else 1 - weight[:, 0]
                    w_col = weight[:, 1] if d_col else 1 - weight[:, 1]
                    value += w_row * w_col * read
            value = np.where(value > threshold, value, 0.0)
            for k, (first, last) in enumerate(zip(starts, ends)):
                out[k, s, t] = value[first:last].mean() if last > first else 0.0
    return out


@pytest.mark.parametrize("max_scale", [1.0, 1.25, 2.0])
def test_warped_scores_equal_a_numpy_reference(max_scale):
    """Three templates (one empty) under the coarse grid and under fractional warps that push cells off every
    edge: the compiled scores are the reference's."""
    rng = np.random.default_rng(7)
    query = random_query(7)
    locations = rng.choice(H * W, 120, replace=False)
    values = l2_normalise(rng.normal(size=(120, D)) + 2 * query.reshape(-1, D)[locations])
    cosine = (values @ query.reshape(-1, D).T).reshape(-1, H, W).astype(np.float32)
    cells = np.stack([locations // W, locations % W], axis=1)
    starts = np.array([0, 50, 50])  # the second template has no row
    grid = warp_grid(2.0, max_scale)
    fractional = np.array([[0.25, -0.5], [-1.75, 2.5], [H - 0.5, 0.0], [0.0, -W + 0.25]])
    for scales, shifts in ((grid.scales, grid.shifts), (np.array([0.7, 1.0, 1.6]), fractional)):
        got = warped_scores(cosine, cells, scales, shifts, 0.2, starts=starts)
        assert got.shape == (3, len(scales), len(shifts))
        assert np.allclose(got, _reference_warped_scores(cosine, cells, scales, shifts, 0.2, starts), atol=1e-6)
        assert np.all(got[1] == 0)
