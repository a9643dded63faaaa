"""4-bit coarse-stage kernel: packing round trip, ORT MatMulNBits products against numpy."""

from __future__ import annotations

import numpy as np
import pytest

from service.inference.int4_gemv import BLOCK, Int4Gemv, pack_int4_rows, unpack_int4_rows


def test_pack_round_trip_error_is_at_most_half_a_step():
    rng = np.random.default_rng(0)
    matrix = rng.normal(size=(50, 3 * BLOCK + 5)).astype(np.float32)  # a partial last block
    matrix[3] = 0.0  # an all-zero row must not divide by zero
    packed = pack_int4_rows(matrix)
    assert packed.packed.shape == (50, 4, BLOCK // 2) and packed.packed.dtype == np.uint8
    restored = unpack_int4_rows(packed)
    assert restored.shape == matrix.shape
    step = packed.scales.reshape(50, 4)
    worst = np.repeat(step, BLOCK, axis=1)[:, : matrix.shape[1]] / 2
    assert np.all(np.abs(restored - matrix) <= worst + 1e-6)
    np.testing.assert_array_equal(restored[3], 0.0)
    # a block's largest magnitude is exact (it defines the scale)
    block0 = np.abs(matrix[:, :BLOCK]).argmax(axis=1)
    np.testing.assert_allclose(restored[np.arange(50), block0], matrix[np.arange(50), block0], rtol=1e-6)


def test_int4_gemv_matches_the_dequantised_product():
    rng = np.random.default_rng(1)
    matrices = [rng.normal(size=(n, k)).astype(np.float32) for n, k in ((300, 784), (7, 40), (1, 16))]
    packed = [pack_int4_rows(m) for m in matrices]
    gemv = Int4Gemv(packed)
    vectors = [rng.normal(size=m.shape[1]).astype(np.float32) for m in matrices]
    for out, p, v in zip(gemv(vectors), packed, vectors):
        weights = unpack_int4_rows(p)
        reference = weights @ v
        assert out.shape == reference.shape and out.dtype == np.float32
        # the kernel also rounds the vector to int8 per block (step = block max / 127): the error is bounded by
        # that step times Σ|w|, far below Σ|w·v|
        assert np.all(np.abs(out - reference) <= 0.01 * (np.abs(weights) @ np.abs(v)) + 1e-5)
        if len(reference) > 10:
            assert np.corrcoef(out, reference)[0, 1] > 0.999


def test_int4_gemv_needs_one_vector_per_matrix():
    gemv = Int4Gemv([pack_int4_rows(np.ones((4, 8), np.float32))])
    with pytest.raises(ValueError):
        gemv([])
