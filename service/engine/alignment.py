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

from dataclasses import dataclass

import numpy as np

from service.engine.checks import check_shape


@dataclass(frozen=True)
class Warp:
    """Template grid → query grid: ``u_query = scale · (u_template − c) + c + shift``, u = (row, col) in grid
    cells (cell centres at +0.5), c the grid centre. ``score``: the template's thresholded masked score under
    the warp; ``identity_score``: the same at scale 1, shift 0 (the un-aligned crop)."""

    scale: float
    shift: np.ndarray  # (2,) (rows, cols) in cells
    score: float
    identity_score: float


def warp_grid(max_shift_cells: float, shift_steps: int, max_scale: float, scale_steps: int
              ) -> tuple[np.ndarray, np.ndarray]:
    """The warps searched: (S,) scales spaced evenly in log from 1/max_scale to max_scale (1 included for an
    odd count) and (T, 2) shifts on a square grid of ``shift_steps`` per axis within ±``max_shift_cells``."""
    if max_scale < 1 or scale_steps < 1 or shift_steps < 1 or max_shift_cells < 0:
        raise ValueError("need max_scale >= 1, max_shift_cells >= 0 and at least one step of each")
    scales = np.exp(np.linspace(-np.log(max_scale), np.log(max_scale), scale_steps))
    axis = np.linspace(-max_shift_cells, max_shift_cells, shift_steps)
    shifts = np.stack(np.meshgrid(axis, axis, indexing="ij"), axis=-1).reshape(-1, 2)
    return scales, shifts


def warped_scores(cosine: np.ndarray, cells: np.ndarray, scales: np.ndarray, shifts: np.ndarray,
                  threshold: float) -> np.ndarray:
    """The thresholded masked score of one template under every warp.

    Args:
        cosine: (M, H, W) cosine of each of the template's M masked descriptors with every query location.
        cells: (M, 2) int (row, col) of each masked descriptor on the template grid.
        scales: (S,). shifts: (T, 2) (rows, cols) in cells.
        threshold: τ of the score; cosines at or below it count 0, as do locations warped off the grid (so a
            warp cannot gain by pushing the poorly matching part of the template outside).

    Returns:
        (S, T) scores, the mean over the M locations.
    """
    check_shape(cosine, ("M", "H", "W"), "cosine")
    check_shape(cells, (cosine.shape[0], 2), "cells")
    m, height, width = cosine.shape
    centre = np.array([height / 2, width / 2])
    offsets = cells + 0.5 - centre                                                    # (M, 2)
    mapped = scales[:, None, None, None] * offsets + centre + shifts[None, :, None, :]  # (S, T, M, 2)
    rows, cols = mapped[..., 0] - 0.5, mapped[..., 1] - 0.5  # continuous index of the cell centres
    row0, col0 = np.floor(rows).astype(np.int64), np.floor(cols).astype(np.int64)
    row_w, col_w = rows - row0, cols - col0
    flat = cosine.reshape(m, -1)
    template = np.arange(m)
    value = np.zeros(rows.shape, np.float64)
    for d_row, w_row in ((0, 1 - row_w), (1, row_w)):
        for d_col, w_col in ((0, 1 - col_w), (1, col_w)):
            r, c = row0 + d_row, col0 + d_col
            inside = (r >= 0) & (r < height) & (c >= 0) & (c < width)
            picked = flat[template, np.where(inside, r * width + c, 0)]  # broadcast over (S, T, M)
            value += np.where(inside, w_row * w_col * picked, 0.0)
    value = np.where(value > threshold, value, 0.0)
    return value.mean(axis=-1) if m else np.zeros(rows.shape[:2])


def best_warp(query: np.ndarray, template_values: np.ndarray, template_locations: np.ndarray,
              scales: np.ndarray, shifts: np.ndarray, threshold: float) -> Warp:
    """The warp of ``warp_grid`` under which one template scores best on ``query``.

    Args:
        query: (H, W, D) L2-normalised query descriptors.
        template_values: (M, D) the template's masked descriptors (L2-normalised, any float dtype).
        template_locations: (M,) their flat locations on the H·W grid.
    """
    height, width, dim = query.shape
    cosine = (template_values.astype(np.float32) @ query.reshape(-1, dim).T).reshape(-1, height, width)
    locations = np.asarray(template_locations, np.int64)
    cells = np.stack([locations // width, locations % width], axis=1)
    scores = warped_scores(cosine, cells, scales, shifts, threshold)
    identity = warped_scores(cosine, cells, np.ones(1), np.zeros((1, 2)), threshold)[0, 0]
    s, t = np.unravel_index(int(np.argmax(scores)), scores.shape)
    return Warp(float(scales[s]), shifts[t].astype(np.float64), float(scores[s, t]), float(identity))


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
