"""Chains of matrix–vector products on 8-bit weights with ONNX Runtime's ``MatMulNBits`` (int8 compute).

The matcher's coarse stage reads every template's coarse vector once per query, so it is limited by memory,
not arithmetic: int8 rows cost a byte per value (plus one float32 scale per block of 32) against 4 for
float32. ``MatMulNBits`` with ``accuracy_level=4`` runs the products with int8 dot products; the stage's two
products per object (query → the object's coarse directions → every template) are chained inside one ORT
session, so a query costs one ``run`` for every object. The products are approximate (blockwise 8-bit
weights, int8 inputs); the coarse stage only ranks candidates for the exact score, which is why that is
acceptable. ``benchmarks/bench_matching.py`` times the stages, ``benchmarks/bench_shortlist.py`` measures
agreement with exhaustive scoring.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

BLOCK = 32  # values per quantisation block (one scale each)
ZERO_POINT = 128  # MatMulNBits' default for 8 bits: value = (code − 128) · scale


@dataclass(frozen=True)
class QuantisedRows:
    """A (rows, cols) float matrix quantised to int8 per row in blocks of ``block`` columns, ``MatMulNBits`` layout.

    Attributes:
        codes: (rows, blocks, block) uint8; value = (code − 128) · scale.
        scales: (rows · blocks,) float32.
    """

    codes: np.ndarray
    scales: np.ndarray
    rows: int
    cols: int
    block: int = BLOCK

    @property
    def blocks(self) -> int:
        return self.codes.shape[1]


def quantise_rows(matrix: np.ndarray, block: int = BLOCK) -> QuantisedRows:
    """Quantise ``matrix`` (rows, cols) to signed 8 bits per value with one absmax scale per row block."""
    rows, cols = matrix.shape
    blocks = -(-cols // block)
    padded = np.zeros((rows, blocks * block), np.float32)
    padded[:, :cols] = matrix
    grouped = padded.reshape(rows, blocks, block)
    scales = np.abs(grouped).max(axis=2, keepdims=True) / 127.0
    scales[scales == 0] = 1.0
    codes = (np.clip(np.round(grouped / scales), -127, 127) + ZERO_POINT).astype(np.uint8)
    return QuantisedRows(np.ascontiguousarray(codes), scales.reshape(-1).astype(np.float32), rows, cols, block)


def dequantise_rows(quantised: QuantisedRows) -> np.ndarray:
    """The float32 (rows, cols) matrix the codes stand for (for tests)."""
    values = (quantised.codes.astype(np.float32) - ZERO_POINT) * quantised.scales.reshape(
        quantised.rows, quantised.blocks, 1)
    return values.reshape(quantised.rows, -1)[:, : quantised.cols]


class QuantisedGemv:
    """``y_i = W_i,k ⋯ W_i,2 · W_i,1 · x_i`` for fixed chains of quantised matrices, all in one ORT session.

    Each chain's matrices are applied first to last, so each one's ``cols`` must equal the previous one's
    ``rows``. Thread-safe (ORT sessions are); ``threads`` intra-op threads without spinning, like the
    feature model's sessions.
    """

    def __init__(self, chains: list[list[QuantisedRows]], threads: int = 1):
        import onnxruntime as ort
        from onnx import TensorProto, helper, numpy_helper

        nodes, initialisers, inputs, outputs = [], [], [], []
        for i, chain in enumerate(chains):
            for step, (before, after) in enumerate(zip(chain, chain[1:])):
                if after.cols != before.rows:
                    raise ValueError(f"chain {i}: matrix {step + 1} takes {after.cols} values, "
                                     f"matrix {step} gives {before.rows}")
            value = f"x{i}"
            for step, m in enumerate(chain):
                codes, scales = f"codes{i}_{step}", f"scales{i}_{step}"
                out = f"y{i}" if step == len(chain) - 1 else f"h{i}_{step}"
                initialisers += [numpy_helper.from_array(m.codes, codes), numpy_helper.from_array(m.scales, scales)]
                nodes.append(helper.make_node("MatMulNBits", [value, codes, scales], [out], domain="com.microsoft",
                                              K=m.cols, N=m.rows, bits=8, block_size=m.block, accuracy_level=4))
                value = out
            inputs.append(helper.make_tensor_value_info(f"x{i}", TensorProto.FLOAT, [1, chain[0].cols]))
            outputs.append(helper.make_tensor_value_info(f"y{i}", TensorProto.FLOAT, [1, chain[-1].rows]))
        graph = helper.make_graph(nodes, "quantised_gemv", inputs, outputs, initializer=initialisers)
        model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17),
                                                        helper.make_opsetid("com.microsoft", 1)])
        options = ort.SessionOptions()
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
        options.add_session_config_entry("session.intra_op.allow_spinning", "0")
        self._session = ort.InferenceSession(model.SerializeToString(), options, providers=["CPUExecutionProvider"])
        self._inputs = [f"x{i}" for i in range(len(chains))]
        self._cols = [chain[0].cols for chain in chains]

    def __call__(self, vectors: list[np.ndarray]) -> list[np.ndarray]:
        """One vector per chain, in order → one (rows of its last matrix,) float32 product per chain."""
        if len(vectors) != len(self._inputs):
            raise ValueError(f"{len(vectors)} vectors for {len(self._inputs)} chains")
        feed = {name: np.asarray(v, np.float32).reshape(1, cols)
                for name, v, cols in zip(self._inputs, vectors, self._cols)}
        return [y[0] for y in self._session.run(None, feed)]
