"""Where the object sits in a query crop, from patch correspondences with a matched template.

A template was cut with the object centred and sized by its silhouette box; a detector's box is off by a
few percent, so the query shows the object shifted and scaled, and the patch-aligned score of method-spec §4
drops for every template. Once a template has matched, its masked descriptors are compared with every query
location (one cosine matrix), and the similarity warp (scale, shift) that maps the template grid onto the
query grid best is found by scoring each warp of a small grid with the paper's own thresholded score, the
cosines read bilinearly at the warped positions. The warp is then turned into the square of the source image
that would show the object the way the template does (``aligned_square``), so that the query can be cropped
again there and matched afresh.

Unlike taking the best score over many re-crops (which compares scores of different templates under
different crops, and picks wrong crops as often as right ones), every warp here is scored against the same
template's descriptors on the same query features: only the geometry varies.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from service.engine.checks import check_shape
from service.engine.match.kernels import warped_template_scores


@dataclass(frozen=True)
class Warp:
    """Template grid → query grid: ``u_query = scale · (u_template − c) + c + shift``, u = (row, col) in grid
    cells (cell centres at +0.5), c the grid centre. ``score``: the template's thresholded masked score under
    the warp; ``identity_score``: the same at scale 1, shift 0 (the un-aligned crop)."""

    scale: float
    shift: np.ndarray  # (2,) (rows, cols) in cells
    score: float
    identity_score: float


@dataclass(frozen=True)
class WarpGrid:
    """The coarse warps searched: ``scales`` (S,) and every whole-cell shift within ±``reach`` cells,
    ``shifts`` (T, 2) (rows, cols), T = (2·reach + 1)², rows major. Read-only arrays (grids are shared)."""

    scales: np.ndarray
    reach: int
    shifts: np.ndarray


@functools.lru_cache(maxsize=16)
def warp_grid(max_shift_cells: float, max_scale: float, scale_steps: int = 5) -> WarpGrid:
    """Scales spaced evenly in log from 1/max_scale to max_scale (1 included for an odd count), and whole-cell
    shifts within ±``max_shift_cells``. Cached: the engine asks for its settings' grid at every query."""
    if max_scale < 1 or scale_steps < 1 or max_shift_cells < 0:
        raise ValueError("need max_scale >= 1, max_shift_cells >= 0 and at least one scale step")
    scales = np.exp(np.linspace(-np.log(max_scale), np.log(max_scale), scale_steps))
    reach = int(np.floor(max_shift_cells))
    axis = np.arange(-reach, reach + 1, dtype=np.float64)
    shifts = np.stack(np.meshgrid(axis, axis, indexing="ij"), axis=-1).reshape(-1, 2)
    scales.flags.writeable = shifts.flags.writeable = False
    return WarpGrid(scales, reach, shifts)


def warped_scores(cosine: np.ndarray, cells: np.ndarray, scales: np.ndarray, shifts: np.ndarray,
                  threshold: float, starts: np.ndarray | None = None) -> np.ndarray:
    """The thresholded masked score of templates under every warp (a compiled loop,
    ``kernels.warped_template_scores``).

    Args:
        cosine: (M, H, W) cosine of each masked template descriptor with every query location; the templates'
            descriptors one after the other, template k's from row ``starts[k]`` on.
        cells: (M, 2) int (row, col) of each masked descriptor on its template's grid.
        scales: (S,). shifts: (T, 2) (rows, cols) in cells.
        threshold: τ of the score; cosines at or below it count 0, as do locations warped off the grid (so a
            warp cannot gain by pushing the poorly matching part of the template outside). Each cosine is read
            bilinearly at ``scale · (cell + 0.5 − c) + c − 0.5 + shift``, c the grid centre.
        starts: (K,) first row of each template (None: one template, rows 0..M).

    Returns:
        (S, T) scores for one template (``starts`` None), else (K, S, T): each the mean over its locations
        (0 for a template with no location).
    """
    check_shape(cosine, ("M", "H", "W"), "cosine")
    check_shape(cells, (cosine.shape[0], 2), "cells")
    one = starts is None
    starts = np.zeros(1, np.int64) if one else np.asarray(starts, np.int64)
    out = np.empty((len(starts), len(scales), len(shifts)))
    warped_template_scores(np.ascontiguousarray(cosine, np.float32), np.ascontiguousarray(cells, np.int64),
                           np.array(scales, np.float64), np.array(shifts, np.float64),  # copies: grids are read-only
                           np.float32(threshold), np.ascontiguousarray(starts), out)
    return out[0] if one else out


REFINE_ROUNDS = 2  # halvings of the shift step (1 → 0.5 → 0.25 cell) and of the scale step around the best


def best_warp(query: np.ndarray, templates: list[tuple[np.ndarray, np.ndarray]], grid: WarpGrid,
              threshold: float) -> tuple[int, Warp]:
    """The template and warp that score best on ``query``: every template under every warp of the coarse grid
    (``warp_grid``) in one pass, then ``REFINE_ROUNDS`` local searches of the 3 × 3 × 3 warps around the best
    one's, at half the step each.

    Args:
        query: (H, W, D) L2-normalised query descriptors.
        templates: one (values, locations) per template: (M, D) masked descriptors (L2-normalised, any float
            dtype) and (M,) their flat locations on the H·W grid.
        grid: the coarse warps (``warp_grid``).

    Returns:
        (index of the best template in ``templates``, its warp).
    """
    if not templates:
        raise ValueError("no template to align")
    height, width, dim = query.shape
    flat_query = query.reshape(-1, dim)
    values = np.concatenate([np.asarray(v, np.float32) for v, _ in templates])
    locations = np.concatenate([np.asarray(loc, np.int64) for _, loc in templates])
    sizes = np.array([len(loc) for _, loc in templates])
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    cosine = (values @ flat_query.T).reshape(-1, height, width)
    cells = np.stack([locations // width, locations % width], axis=1)
    scales, shifts = grid.scales, grid.shifts
    scores = warped_scores(cosine, cells, scales, shifts, threshold, starts)
    scores[sizes == 0] = -np.inf
    k, s, t = np.unravel_index(int(np.argmax(scores)), scores.shape)
    rows = slice(starts[k], starts[k] + sizes[k])
    cosine, cells = cosine[rows], cells[rows]
    identity = warped_scores(cosine, cells, np.ones(1), np.zeros((1, 2)), threshold)[0, 0]
    scale, shift, score = float(scales[s]), shifts[t].astype(np.float64), float(scores[k, s, t])
    shift_step = 1.0
    scale_step = float(np.log(scales[1] / scales[0])) if len(scales) > 1 else 0.0
    steps = np.array([-1.0, 0.0, 1.0])
    for _ in range(REFINE_ROUNDS):
        shift_step, scale_step = shift_step / 2, scale_step / 2
        local_scales = scale * np.exp(steps * scale_step)
        local_shifts = shift + np.stack(np.meshgrid(steps, steps, indexing="ij"), axis=-1).reshape(-1, 2) * shift_step
        local = warped_scores(cosine, cells, local_scales, local_shifts, threshold)
        s, t = np.unravel_index(int(np.argmax(local)), local.shape)
        if local[s, t] > score:
            scale, shift, score = float(local_scales[s]), local_shifts[t], float(local[s, t])
    return int(k), Warp(scale, shift, score, float(identity))


def aligned_square(crop_x0: float, crop_y0: float, crop_side: float, grid: tuple[int, int], warp: Warp
                   ) -> np.ndarray:
    """The square [x, y, side, side] of the source image that shows the object as the template does.

    The query crop covered ``crop_side`` source pixels from (crop_x0, crop_y0) with ``grid`` cells; the template's
    grid centre lands at the warped centre, and its side spans ``scale`` crop sides.
    """
    height, width = grid
    cell_x, cell_y = crop_side / width, crop_side / height
    centre_x = crop_x0 + (width / 2 + warp.shift[1]) * cell_x
    centre_y = crop_y0 + (height / 2 + warp.shift[0]) * cell_y
    side = warp.scale * crop_side
    return np.array([centre_x - side / 2, centre_y - side / 2, side, side])
