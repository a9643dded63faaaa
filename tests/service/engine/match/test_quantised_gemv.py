"""8-bit coarse-stage kernel: quantisation round trip, chained ORT MatMulNBits products against numpy."""

from __future__ import annotations

import numpy as np
import pytest

from service.engine.match.quantised_gemv import BLOCK, QuantisedGemv, dequantise_rows, quantise_rows


def test_quantise_round_trip_error_is_at_most_half_a_step():
    rng = np.random.default_rng(0)
    matrix = rng.normal(size=(50, 3 * BLOCK + 5)).astype(np.float32)  # a partial last block
    matrix[3] = 0.0  # an all-zero row must not divide by zero
    quantised = quantise_rows(matrix)
    assert quantised.codes.shape == (50, 4, BLOCK) and quantised.codes.dtype == np.uint8
    restored = dequantise_rows(quantised)
    assert restored.shape == matrix.shape
    step = quantised.scales.reshape(50, 4)
    worst = np.repeat(step, BLOCK, axis=1)[:, : matrix.shape[1]] / 2
    assert np.all(np.abs(restored - matrix) <= worst + 1e-6)
    np.testing.assert_array_equal(restored[3], 0.0)
    # a block's largest magnitude is exact (it defines the scale)
    block0 = np.abs(matrix[:, :BLOCK]).argmax(axis=1)
    np.testing.assert_allclose(restored[np.arange(50), block0], matrix[np.arange(50), block0], rtol=1e-6)


def within_input_rounding(out: np.ndarray, weights: np.ndarray, vector: np.ndarray) -> bool:
    """The kernel also rounds its input vector to int8 per block (step = block max / 127): the error is
    bounded by that step times Σ|w|, far below Σ|w·v|."""
    return bool(np.all(np.abs(out - weights @ vector) <= 0.01 * (np.abs(weights) @ np.abs(vector)) + 1e-5))


def test_gemv_matches_the_dequantised_product():
    rng = np.random.default_rng(1)
    matrices = [rng.normal(size=(n, k)).astype(np.float32) for n, k in ((300, 784), (7, 40), (1, 16))]
    quantised = [quantise_rows(m) for m in matrices]
    gemv = QuantisedGemv([[q] for q in quantised])
    vectors = [rng.normal(size=m.shape[1]).astype(np.float32) for m in matrices]
    for out, q, v in zip(gemv(vectors), quantised, vectors):
        weights = dequantise_rows(q)
        assert out.shape == (q.rows,) and out.dtype == np.float32
        assert within_input_rounding(out, weights, v)
        if q.rows > 10:
            assert np.corrcoef(out, weights @ v)[0, 1] > 0.9999


def test_a_chain_applies_its_matrices_first_to_last():
    rng = np.random.default_rng(2)
    first, second = rng.normal(size=(20, 100)).astype(np.float32), rng.normal(size=(500, 20)).astype(np.float32)
    gemv = QuantisedGemv([[quantise_rows(first), quantise_rows(second)], [quantise_rows(second)]])
    x, h = rng.normal(size=100).astype(np.float32), rng.normal(size=20).astype(np.float32)
    chained, single = gemv([x, h])
    hidden = dequantise_rows(quantise_rows(first)) @ x
    reference = dequantise_rows(quantise_rows(second)) @ hidden
    assert chained.shape == (500,)
    assert np.corrcoef(chained, reference)[0, 1] > 0.999
    assert within_input_rounding(single, dequantise_rows(quantise_rows(second)), h)


def test_gemv_refuses_a_wrong_vector_count_and_a_broken_chain():
    gemv = QuantisedGemv([[quantise_rows(np.ones((4, 8), np.float32))]])
    with pytest.raises(ValueError):
        gemv([])
    with pytest.raises(ValueError, match="takes 5 values"):
        QuantisedGemv([[quantise_rows(np.ones((4, 8), np.float32)), quantise_rows(np.ones((3, 5), np.float32))]])


def test_the_compiled_loop_computes_the_dequantised_product_exactly_up_to_float_sums():
    from service.engine.match.kernels import blockwise_uint8_gemv

    rng = np.random.default_rng(3)
    for rows, cols in ((2_916, 96), (96, 1_568), (5, 3 * BLOCK)):
        quantised = quantise_rows(rng.normal(size=(rows, cols)).astype(np.float32))
        vector = rng.normal(size=cols).astype(np.float32)
        out = np.empty(rows, np.float32)
        blockwise_uint8_gemv(quantised.codes, quantised.scales, vector, out)
        # unlike MatMulNBits it keeps the vector in float32: only the order of the float sums differs
        np.testing.assert_allclose(out, dequantise_rows(quantised).astype(np.float64) @ vector, rtol=1e-4,
                                   atol=1e-4 * np.abs(dequantise_rows(quantised)).sum(axis=1).max())
