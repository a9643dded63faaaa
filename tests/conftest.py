"""Shared fixtures: tiny deterministic ONNX feature models (single graph and a two-graph chain)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

TINY_INPUT_SIZE = 32
TINY_GRID = (4, 4)
TINY_DIM = 4
TINY_NORMALIZATION = {"mean": [0.485, 0.456, 0.406], "std": [0.229, 0.224, 0.225]}


def _tiny_weights() -> dict[str, np.ndarray]:
    rng = np.random.default_rng(1234)
    return {
        # 8×8 stride-8 patchify conv: (B, 3, 32, 32) → (B, 4, 4, 4)
        "conv_w": rng.normal(size=(TINY_DIM, 3, 8, 8)).astype(np.float32) / 8,
        "conv_b": rng.normal(size=(TINY_DIM,)).astype(np.float32),
        # 1×1 conv mixing the channels (second graph of the chain)
        "mix_w": rng.normal(size=(TINY_DIM, TINY_DIM, 1, 1)).astype(np.float32),
        "mix_b": rng.normal(size=(TINY_DIM,)).astype(np.float32),
    }


def _save_graph(path: Path, nodes, inputs, outputs, initializers) -> None:
    import onnx
    from onnx import helper

    graph = helper.make_graph(nodes, path.stem, inputs, outputs, initializer=initializers)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)], producer_name="posebank-tests")
    model.ir_version = 8
    onnx.checker.check_model(model)
    onnx.save(model, str(path))


def _conv_graph(path: Path, input_name: str, output_name: str, in_ch: int, w: np.ndarray, b: np.ndarray,
                in_hw, out_hw, kernel: int) -> None:
    from onnx import TensorProto, helper, numpy_helper

    node = helper.make_node("Conv", [input_name, "w", "b"], [output_name], kernel_shape=[kernel, kernel],
                            strides=[kernel, kernel])
    x = helper.make_tensor_value_info(input_name, TensorProto.FLOAT, ["B", in_ch, *in_hw])
    y = helper.make_tensor_value_info(output_name, TensorProto.FLOAT, ["B", TINY_DIM, *out_hw])
    _save_graph(path, [node], [x], [y], [numpy_helper.from_array(w, "w"), numpy_helper.from_array(b, "b")])


def _write_manifest(model_dir: Path, name: str, graph_key: str, graph_value, files: list[Path]) -> None:
    from service.inference.onnx_model import hash_files

    manifest = {
        "format_version": 1,
        "name": name,
        graph_key: graph_value,
        "input_name": "image",
        "output_name": "descriptors",
        "input_size": TINY_INPUT_SIZE,
        "normalization": TINY_NORMALIZATION,
        "grid": list(TINY_GRID),
        "descriptor_dim": TINY_DIM,
        "hash": hash_files(files),
        "opset": 17,
    }
    (model_dir / "manifest.json").write_text(json.dumps(manifest, indent=2))


@pytest.fixture(scope="session")
def tiny_model_dir(tmp_path_factory) -> Path:
    """A fused single-graph model: "image" (B, 3, 32, 32) → Conv 8×8/8 → "descriptors" (B, 4, 4, 4)."""
    model_dir = tmp_path_factory.mktemp("tiny_model")
    w = _tiny_weights()
    _conv_graph(model_dir / "model.onnx", "image", "descriptors", 3, w["conv_w"], w["conv_b"],
                (TINY_INPUT_SIZE, TINY_INPUT_SIZE), TINY_GRID, 8)
    _write_manifest(model_dir, "tiny", "onnx", "model.onnx", [model_dir / "model.onnx"])
    return model_dir


@pytest.fixture(scope="session")
def tiny_chained_model_dir(tmp_path_factory) -> Path:
    """Two chained graphs: a.onnx "image" → "feat" (Conv 8×8/8), b.onnx "feat" → "descriptors" (Conv 1×1)."""
    model_dir = tmp_path_factory.mktemp("tiny_chained_model")
    w = _tiny_weights()
    _conv_graph(model_dir / "a.onnx", "image", "feat", 3, w["conv_w"], w["conv_b"],
                (TINY_INPUT_SIZE, TINY_INPUT_SIZE), TINY_GRID, 8)
    _conv_graph(model_dir / "b.onnx", "feat", "descriptors", TINY_DIM, w["mix_w"], w["mix_b"], TINY_GRID, TINY_GRID, 1)
    _write_manifest(model_dir, "tiny-chained", "graphs", ["a.onnx", "b.onnx"],
                    [model_dir / "a.onnx", model_dir / "b.onnx"])
    return model_dir
