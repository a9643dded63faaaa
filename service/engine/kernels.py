"""Compiled loops for the two matching stages that read scattered rows: the fine pooled score and the exact
masked score (``matching.py`` holds what they compute and why).

numpy has no segment-wise dot product, so in numpy these stages gather every row they read into a new array
first (the exact stage also a copy of the query row each masked row meets), then multiply and reduce in
further passes. Here each row is read once, where it lies, and reduced at once.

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


# float16 bits shifted into float32 bits give the value times 2**-112 (the exponent biases differ by 112),
# subnormals included; the query is scaled by 2**112 once instead. numba has no float16 type.
_HALF_TO_SINGLE_SCALE = np.float32(2.0 ** 112)


@_compiled([
    "void(uint16[:, ::1], int16[::1], int64[::1], float32[:, ::1], int64[::1], float32, float32[::1])",
    "void(uint16[:, ::1], int32[::1], int64[::1], float32[:, ::1], int64[::1], float32, float32[::1])",
])
def masked_cosine_scores(half_values, locations, offsets, query, templates, threshold, out):
    """out[i] = the mean over template ``templates[i]``'s masked rows of cos · 1[cos > threshold].

    Args:
        half_values: (K, D) masked descriptor rows as float16 bits (``values.view(np.uint16)``), template
            n's in [offsets[n], offsets[n + 1]). float16 halves the bytes a query reads; the banks are
            float16 already, so the scores equal those of their float32 upcast.
        locations: (K,) each row's location on the flattened grid, a row of ``query``.
        query: (P, D) L2-normalised query descriptors (|values| < 2**16: scaled by 2**112 inside).
        out: (len(templates),) written; 0 for a template with no masked row.
    """
    dim = half_values.shape[1]
    scaled_query = query * _HALF_TO_SINGLE_SCALE
    row_bits = np.empty(dim, np.uint32)  # one row widened at a time, in L1
    row = row_bits.view(np.float32)
    for i in range(templates.shape[0]):
        start = offsets[templates[i]]
        stop = offsets[templates[i] + 1]
        total = 0.0
        for k in range(start, stop):
            for d in range(dim):
                half = np.uint32(half_values[k, d])
                sign = (half & np.uint32(0x8000)) << np.uint32(16)
                row_bits[d] = sign | ((half & np.uint32(0x7FFF)) << np.uint32(13))
            location = locations[k]
            cos = np.float32(0.0)
            for d in range(dim):
                cos += row[d] * scaled_query[location, d]
            if cos > threshold:
                total += cos
        out[i] = total / max(stop - start, 1)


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
