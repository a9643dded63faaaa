"""Compiled loops for the two matching stages that read scattered rows: the fine pooled score and the exact
masked score (``matching.py`` holds what they compute and why), and for a template's sub-cell lean
(``correspondence.template_lean``), which a PnP reads for each of its templates.

numpy has no segment-wise dot product, so in numpy these stages gather every row they read into a new array
first (the exact stage also a copy of the query row each masked row meets), then multiply and reduce in
further passes. Here each row is read once, where it lies, and reduced at once. ``add_rows_at``
helps re-derive the pre-stages' pooled vectors from a bank's int8 rows when it is loaded.

The signatures are compiled when this module is first imported, so no query pays for compilation: about
1 s the first time, then loaded from numba's cache (next to this file, else in ``NUMBA_CACHE_DIR`` or the
user's cache folder). Where none of those is writable they are compiled at every start instead.
"""

from __future__ import annotations

import numba
import numpy as np

# reassoc lets LLVM split each dot product over several SIMD accumulators; contract fuses multiply-adds.
# The sums then differ from numpy's in the last bits only (tested against the numpy references).
_FAST = {"reassoc", "contract"}


def _compiled(signatures):
    def compile_(func):
        try:
            return numba.njit(signatures, nogil=True, cache=True, fastmath=_FAST)(func)
        except RuntimeError:  # numba found no writable cache folder (a read-only install without a home)
            return numba.njit(signatures, nogil=True, fastmath=_FAST)(func)
    return compile_


@_compiled([
    "void(int8[:, ::1], float32[::1], int16[::1], int64[::1], float32[:, ::1], int64[::1], float32, float32[::1])",
    "void(int8[:, ::1], float32[::1], int32[::1], int64[::1], float32[:, ::1], int64[::1], float32, float32[::1])",
])
def masked_cosine_scores(codes, scales, locations, offsets, query, templates, threshold, out):
    """out[i] = the mean over template ``templates[i]``'s masked rows of cos · 1[cos > threshold].

    Args:
        codes: (K, D) masked descriptor rows as int8 codes, row k standing for ``codes[k] · scales[k]``
            (unit length), template n's in [offsets[n], offsets[n + 1]). One byte per value halves what a
            query reads against float16, and lets the rows stay in a memory-mapped bank file.
        scales: (K,) float32. locations: (K,) each row's location on the flattened grid, a row of ``query``.
        query: (P, D) L2-normalised query descriptors.
        out: (len(templates),) written; 0 for a template with no masked row.
    """
    dim = codes.shape[1]
    for i in range(templates.shape[0]):
        start = offsets[templates[i]]
        stop = offsets[templates[i] + 1]
        total = 0.0
        for k in range(start, stop):
            location = locations[k]
            dot = np.float32(0.0)
            for d in range(dim):
                dot += np.float32(codes[k, d]) * query[location, d]
            cos = dot * scales[k]
            if cos > threshold:
                total += cos
        out[i] = total / max(stop - start, 1)


@_compiled("void(float32[:, ::1], int64[::1], float32[::1], float32[:, ::1])")
def add_rows_at(values, keys, weights, out):
    """out[keys[k]] += values[k] · weights[k] for every row k (numpy's ``np.add.at``, without its overhead)."""
    width = values.shape[1]
    for k in range(values.shape[0]):
        key = keys[k]
        weight = weights[k]
        for j in range(width):
            out[key, j] += values[k, j] * weight


@_compiled("void(int8[:, ::1], float32[::1], int64[::1], int64[::1], float32[:, ::1], float32[::1])")
def scaled_int8_dots(codes, scales, rows, query_of_row, queries, out):
    """out[i] = scales[r] · (codes[r] · queries[query_of_row[i]]) with r = rows[i]: int8 rows with one scale
    each, each against its own object's query vector, without gathering or widening the rows first."""
    width = codes.shape[1]
    for i in range(rows.shape[0]):
        row = rows[i]
        query = query_of_row[i]
        total = np.float32(0.0)
        for j in range(width):
            total += np.float32(codes[row, j]) * queries[query, j]
        out[i] = total * scales[row]


@_compiled("void(float32[:, ::1], int64[::1], int64, int64, float64[:, ::1])")
def outline_lean(rows, locations, height, width, out):
    """out[m] = the (row, col) vertex offsets of the parabolas through (cosine of masked cell m with its masked
    neighbour before, 1, cosine with the one after) along each grid axis, a neighbour outside the mask counting
    0, each within ±0.5 and 0 where the samples do not curve downwards (``correspondence.template_lean``).

    Args:
        rows: (M, D) unit descriptors of one template's masked cells. locations: (M,) their flat grid indices
            on a ``height`` × ``width`` grid.
    """
    count = locations.shape[0]
    dim = rows.shape[1]
    slot = np.full(height * width, -1, np.int64)
    for m in range(count):
        slot[locations[m]] = m
    for m in range(count):
        row = locations[m] // width
        col = locations[m] % width
        for axis in range(2):
            step_row = 1 if axis == 0 else 0
            step_col = 1 - step_row
            sides = np.zeros(2)
            for side in range(2):
                sign = -1 if side == 0 else 1
                r = row + sign * step_row
                c = col + sign * step_col
                if 0 <= r < height and 0 <= c < width:
                    k = slot[r * width + c]
                    if k >= 0:
                        dot = np.float32(0.0)
                        for d in range(dim):
                            dot += rows[m, d] * rows[k, d]
                        sides[side] = dot
            curvature = sides[0] - 2.0 + sides[1]
            step = 0.0
            if curvature < 0:
                step = min(max(0.5 * (sides[0] - sides[1]) / curvature, -0.5), 0.5)
            out[m, axis] = step
