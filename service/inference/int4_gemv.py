"""Matrix–vector products on 4-bit weights with ONNX Runtime's ``MatMulNBits`` (int8 compute).

The matcher's coarse stage reads every template's pooled vector once per query, so it is limited by
memory, not arithmetic: float32 rows cost 4 bytes per value, these cost half a byte plus one scale per
block of 32. ``MatMulNBits`` with ``accuracy_level=4`` runs it with int8 dot products; on this project's
2-core machine, 10 × 2,916 rows × 784 values take 1.3 ms on 2 threads (3.6 ms on one) against ~5.7 ms for
numpy float32, measured inside the matcher's query loop. The products are approximate (blockwise 4-bit weights, int8 inputs);
the coarse stage only ranks candidates for the exact score, which is why that is acceptable
(``scripts/bench_shortlist.py`` measures agreement with exhaustive scoring).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

BLOCK = 32  # values per quantisation block (one scale each)


@dataclass(frozen=True)
class Int4Rows:
    """A (rows, cols) float matrix quantised per row in blocks of ``block`` columns, ``MatMulNBits`` layout.

    Attributes:
        packed: (rows, blocks, block / 2) uint8, two 4-bit codes per byte (low nibble first), code 8 = 0.
        scales: (rows · blocks,) float32; value = (code − 8) · scale.
    """

    packed: np.ndarray
    scales: np.ndarray
    rows: int
    cols: int
    block: int = BLOCK

    @property
    def blocks(self) -> int:
        return self.packed.shape[1]


def pack_int4_rows(matrix: np.ndarray, block: int = BLOCK) -> Int4Rows:
    """Quantise ``matrix`` (rows, cols) to signed 4 bits per value with one absmax scale per row block."""
    rows, cols = matrix.shape
    blocks = -(-cols // block)
    padded = np.zeros((rows, blocks * block), np.float32)
    padded[:, :cols] = matrix
    grouped = padded.reshape(rows, blocks, block)
    scales = np.abs(grouped).max(axis=2, keepdims=True) / 7.0
    scales[scales == 0] = 1.0
    codes = (np.clip(np.round(grouped / scales), -8, 7) + 8).astype(np.uint8)
    packed = codes[..., 0::2] | (codes[..., 1::2] << 4)
    return Int4Rows(np.ascontiguousarray(packed), scales.reshape(-1).astype(np.float32), rows, cols, block)


def unpack_int4_rows(quantised: Int4Rows) -> np.ndarray:
    """The float32 (rows, cols) matrix the codes stand for (for tests and the numpy fallback)."""
    low = (quantised.packed & 0x0F).astype(np.float32) - 8
    high = (quantised.packed >> 4).astype(np.float32) - 8
    codes = np.stack([low, high], axis=-1).reshape(quantised.rows, quantised.blocks, quantised.block)
    values = codes * quantised.scales.reshape(quantised.rows, quantised.blocks, 1)
    return values.reshape(quantised.rows, -1)[:, : quantised.cols]


class Int4Gemv:
    """``y_i = W_i · x_i`` for a fixed list of quantised matrices, all in one ORT session (one call per query).

    Thread-safe (ORT sessions are); ``threads`` intra-op threads without spinning, like the feature model's
    sessions (2 threads: 1.3 ms instead of 3.6 for 10 × 2,916 rows × 784 inside the matcher's loop).
    """

    def __init__(self, matrices: list[Int4Rows], threads: int = 1):
        import onnxruntime as ort
        from onnx import TensorProto, helper, numpy_helper

        nodes, initialisers, inputs, outputs = [], [], [], []
        for i, m in enumerate(matrices):
            initialisers += [numpy_helper.from_array(m.packed, f"codes{i}"), numpy_helper.from_array(m.scales, f"scales{i}")]
            nodes.append(helper.make_node("MatMulNBits", [f"x{i}", f"codes{i}", f"scales{i}"], [f"y{i}"],
                                          domain="com.microsoft", K=m.cols, N=m.rows, bits=4,
                                          block_size=m.block, accuracy_level=4))
            inputs.append(helper.make_tensor_value_info(f"x{i}", TensorProto.FLOAT, [1, m.cols]))
            outputs.append(helper.make_tensor_value_info(f"y{i}", TensorProto.FLOAT, [1, m.rows]))
        graph = helper.make_graph(nodes, "int4_gemv", inputs, outputs, initializer=initialisers)
        model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17),
                                                        helper.make_opsetid("com.microsoft", 1)])
        options = ort.SessionOptions()
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
        options.add_session_config_entry("session.intra_op.allow_spinning", "0")
        self._session = ort.InferenceSession(model.SerializeToString(), options, providers=["CPUExecutionProvider"])
        self._inputs = [f"x{i}" for i in range(len(matrices))]
        self._cols = [m.cols for m in matrices]

    def __call__(self, vectors: list[np.ndarray]) -> list[np.ndarray]:
        """One vector per matrix, in order → one (rows,) float32 product per matrix."""
        if len(vectors) != len(self._inputs):
            raise ValueError(f"{len(vectors)} vectors for {len(self._inputs)} matrices")
        feed = {name: np.asarray(v, np.float32).reshape(1, cols)
                for name, v, cols in zip(self._inputs, vectors, self._cols)}
        return [y[0] for y in self._session.run(None, feed)]
