"""The int8 default computes the same features on every x86 CPU (AVX2, AVX-512, VNNI).

ONNX Runtime's u8s8 kernels on CPUs without VNNI add two uint8 × int8 products into a saturating int16
(``vpmaddubsw``). The first test checks the property that makes that impossible for the shipped graph (every
weight code within 7 bits, every activation uint8), so it holds whatever CPU runs the suite. The others check
the consequence: the fused integer kernels of this machine, and those of an emulated AVX2-only CPU (qemu's
Haswell model, which has no AVX-512 and no VNNI), compute the quantised graph's own arithmetic.
"""

from __future__ import annotations

import json
import os
import platform
import shutil
import subprocess
import sys
import sysconfig
import textwrap

import numpy as np
import onnx
import pytest
from export_helpers import REPO_ROOT, OrtChain, normalise, real_crops
from onnx import TensorProto, helper, numpy_helper

from model_export.quantize import WEIGHT_CODE_LIMIT, int8_saturation_problems
from service.engine.match.matching import l2_normalise

DEFAULT_MODEL = REPO_ROOT / "models" / "default"


def location_cosines(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, D, H, W) descriptor grids → (N, H, W) cosine of each location's descriptors."""
    return (l2_normalise(a, axis=1) * l2_normalise(b, axis=1)).sum(axis=1)


def test_the_default_model_cannot_saturate_16_bit_sums():
    manifest = json.loads((DEFAULT_MODEL / "manifest.json").read_text())
    quantized = manifest["quantization"]["graphs"]
    assert quantized == [manifest["graphs"][0]]
    assert manifest["quantization"]["weight_code_limit"] == WEIGHT_CODE_LIMIT == 64
    assert np.iinfo(np.int16).max >= 2 * 255 * WEIGHT_CODE_LIMIT
    for graph in manifest["graphs"]:
        assert int8_saturation_problems(DEFAULT_MODEL / graph) == [], graph
    # the check is not vacuous: the graph has int8 weights, and the float convolutions are the ones named
    model = onnx.load(str(DEFAULT_MODEL / quantized[0]))
    int8_weights = [i for i in model.graph.initializer if i.data_type == TensorProto.INT8]
    assert len(int8_weights) >= 40
    assert max(int(np.abs(numpy_helper.to_array(i).astype(np.int32)).max()) for i in int8_weights) == 64
    float_weights = {i.name for i in model.graph.initializer if i.data_type == TensorProto.FLOAT}
    float_convs = {n.name for n in model.graph.node if n.op_type == "Conv" and n.input[1] in float_weights}
    assert float_convs == set(manifest["quantization"]["float_nodes"]) and len(float_convs) == 2


def _qdq_conv_graph(weight_codes: np.ndarray, activation_zero_point: np.ndarray) -> onnx.ModelProto:
    """x → QuantizeLinear → DequantizeLinear → Conv(DequantizeLinear(weights)) → y."""
    inits = [
        numpy_helper.from_array(np.array(0.1, np.float32), "scale"),
        numpy_helper.from_array(activation_zero_point, "x_zero"),
        numpy_helper.from_array(weight_codes, "w_codes"),
        numpy_helper.from_array(np.array(0.01, np.float32), "w_scale"),
        numpy_helper.from_array(np.array(0, np.int8), "w_zero"),
    ]
    nodes = [
        helper.make_node("QuantizeLinear", ["x", "scale", "x_zero"], ["xq"], name="quant_x"),
        helper.make_node("DequantizeLinear", ["xq", "scale", "x_zero"], ["xd"], name="dequant_x"),
        helper.make_node("DequantizeLinear", ["w_codes", "w_scale", "w_zero"], ["w"], name="dequant_w"),
        helper.make_node("Conv", ["xd", "w"], ["y"], name="conv"),
    ]
    graph = helper.make_graph(nodes, "g", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 2, 4, 4])],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, None)], initializer=inits)
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])


def test_saturation_check_flags_8_bit_weights_and_signed_activations(tmp_path):
    safe = np.full((1, 2, 1, 1), -64, np.int8)
    path = tmp_path / "g.onnx"
    onnx.save(_qdq_conv_graph(safe, np.array(128, np.uint8)), str(path))
    assert int8_saturation_problems(path) == []
    onnx.save(_qdq_conv_graph(np.array([[[[65]], [[0]]]], np.int8), np.array(128, np.uint8)), str(path))
    assert int8_saturation_problems(path) == ["w_codes: weight codes up to |65| (limit 64)"]
    onnx.save(_qdq_conv_graph(safe, np.array(0, np.int8)), str(path))
    (problem,) = int8_saturation_problems(path)
    assert "quant_x" in problem and "INT8" in problem


@pytest.fixture(scope="module")
def default_inputs() -> np.ndarray:
    manifest = json.loads((DEFAULT_MODEL / "manifest.json").read_text())
    return normalise(real_crops(4, 224, seed=5), manifest["normalization"])


@pytest.fixture(scope="module")
def quantised_arithmetic(default_inputs) -> np.ndarray:
    """The default's descriptors computed by float kernels on the dequantised values: no integer kernel."""
    return OrtChain(DEFAULT_MODEL, optimise=False).run(default_inputs)["descriptors"]


def test_integer_kernels_compute_the_quantised_arithmetic(default_inputs, quantised_arithmetic):
    fused = OrtChain(DEFAULT_MODEL).run(default_inputs)["descriptors"]
    cosines = location_cosines(fused, quantised_arithmetic)
    # rounding of the int32 → uint8 requantisation differs from float by a code now and then; a saturated
    # pair sum moves whole locations (0.57 at worst with the 8-bit graph this replaced)
    assert cosines.min() > 0.98 and cosines.mean() > 0.995, (cosines.min(), cosines.mean())


EMULATED_RUN = textwrap.dedent("""
    import site, sys
    site.addsitedir(sys.argv[1])
    sys.path.insert(0, sys.argv[2])
    import numpy as np
    from numpy._core._multiarray_umath import __cpu_features__ as features
    assert features["AVX2"] and not features["AVX512F"] and not features["AVX512_CNL"], "not an AVX2-only CPU"
    from export_helpers import OrtChain
    from pathlib import Path
    inputs = np.load(sys.argv[3])
    np.save(sys.argv[4], OrtChain(Path(sys.argv[5]), threads=1).run(inputs)["descriptors"])
""")


@pytest.mark.slow
def test_an_avx2_only_cpu_computes_the_same_features(tmp_path, default_inputs, quantised_arithmetic):
    """The default under qemu's Haswell CPU model (AVX2, FMA; no AVX-512, no VNNI), emulated instruction by
    instruction: about a minute. scripts/setup.sh installs qemu-user on x86-64 machines."""
    if platform.machine() not in ("x86_64", "AMD64"):
        # the test runs this very interpreter under qemu-x86_64, which needs an x86-64 build of it
        pytest.skip(f"needs an x86-64 Python to run under qemu-x86_64; this host is {platform.machine()}")
    qemu = shutil.which("qemu-x86_64")
    assert qemu, "qemu-x86_64 is missing: scripts/setup.sh installs Debian's qemu-user"
    np.save(tmp_path / "inputs.npy", default_inputs[:2])
    command = [qemu, "-cpu", "Haswell", os.path.realpath(sys.executable), "-c", EMULATED_RUN,
               sysconfig.get_paths()["purelib"], str(REPO_ROOT / "tests" / "model_export"),
               str(tmp_path / "inputs.npy"), str(tmp_path / "out.npy"), str(DEFAULT_MODEL)]
    result = subprocess.run(command, capture_output=True, text=True, timeout=900,
                            env={**os.environ, "PYTHONPATH": str(REPO_ROOT), "OMP_NUM_THREADS": "1"})
    assert result.returncode == 0, result.stderr[-3000:]
    emulated = np.load(tmp_path / "out.npy")
    native = OrtChain(DEFAULT_MODEL).run(default_inputs[:2])["descriptors"]
    to_arithmetic = location_cosines(emulated, quantised_arithmetic[:2])
    assert to_arithmetic.min() > 0.98 and to_arithmetic.mean() > 0.995, (to_arithmetic.min(), to_arithmetic.mean())
    assert location_cosines(emulated, native).min() > 0.98
