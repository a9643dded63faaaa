"""An int8 copy of a feature model: the backbone graph statically quantised, the aggregator kept in float32.

The backbone is most of a query's feature time, and ONNX Runtime's int8 convolutions run faster than float32
ones on x86 (EfficientNet-Lite was designed for int8: ReLU6, no squeeze-excitation; ``benchmarks/bench_models.py
--models models/default,models/effnet-lite2-va --pairs ''`` times the int8 default against its float32 source).
The quantisation is static QDQ with per-channel int8 weights and uint8 activations; the activation ranges
are calibrated on synthetic training renders (queries and their templates, the same recipe as ``posebank
train``'s data, never evaluation images). The aggregator stays float32: its output is what the matcher compares.

The weights are quantised to 7 bits (``reduce_range``: every weight code in [-64, 64]). On x86 CPUs without
VNNI, ONNX Runtime's u8s8 kernels multiply uint8 activations by int8 weights with ``vpmaddubsw``, which adds
two products into a saturating int16: with 8-bit weights 2 · 255 · 127 overflows it and the features then
depend on the instruction set. With 7-bit weights the largest pair, 2 · 255 · 64 = 32,640, fits, so AVX2,
AVX-512 and VNNI kernels compute the same sums. ``int8_saturation_problems`` checks that property on a
graph. 7-bit weights cost most in the first layers (the stem's 27 inputs per output, then a depthwise 3×3 at
full resolution), so the graph's first ``FLOAT_LEADING_CONVS`` convolutions stay float32 (chosen on the
per-location feature cosines against the float32 model; ``tests/model_export/test_int8_portability.py`` checks
the features, ``docs/results.md`` has the LM-O accuracy). Usage:

    posebank quantize MODEL_DIR --out MODEL_DIR-int8 [--calibration-images 96]

The result is an ordinary model folder (new hashes; ``quantization`` in its manifest), so banks built with the
float32 model are refused and rebuilt, as for any other model change.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import logging
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np

from service.errors import PosebankError
from service.inference.onnx_model import FeatureModel, describe_model_dir, hash_files

log = logging.getLogger(__name__)

DEFAULT_CALIBRATION_IMAGES = 96
FLOAT_LEADING_CONVS = 2  # stem + first depthwise conv: most of the 7-bit loss, little of the int8 gain
WEIGHT_CODE_LIMIT = 64  # |code| of a 7-bit weight; 2 · 255 · 64 = 32,640 fits vpmaddubsw's int16 pair sums
INT16_MAX = 32767
UINT8_MAX = 255


def leading_convs(graph_path: str | Path, count: int) -> list[str]:
    """Names of the first ``count`` Conv nodes of ``graph_path`` in graph order (topological in ONNX)."""
    import onnx

    names = [node.name for node in onnx.load(str(graph_path)).graph.node if node.op_type == "Conv"]
    return names[:count]


def int8_saturation_problems(graph_path: str | Path) -> list[str]:
    """Why ``graph_path``'s integer arithmetic could saturate a 16-bit pair sum on x86 without VNNI ([] = it cannot).

    Checks every quantised weight (an int8 initializer read by a ``DequantizeLinear``, ``QLinearConv`` or
    ``QLinearMatMul``) lies in [-64, 64], and every activation is quantised to uint8 (≤ 255), so no two
    adjacent activation × weight products can add up past 32,767.
    """
    import onnx
    from onnx import TensorProto, numpy_helper

    model = onnx.load(str(graph_path))
    initialisers = {init.name: init for init in model.graph.initializer}
    problems = []
    weight_inputs = {"DequantizeLinear": [0], "QLinearConv": [3], "QLinearMatMul": [3]}
    for node in model.graph.node:
        if node.op_type == "QuantizeLinear" and len(node.input) > 2 and node.input[2] in initialisers:
            zero_point = initialisers[node.input[2]]
            if zero_point.data_type != TensorProto.UINT8:
                problems.append(f"{node.name or node.output[0]}: activations quantised to "
                                f"{TensorProto.DataType.Name(zero_point.data_type)}, not UINT8")
        for index in weight_inputs.get(node.op_type, []):
            if index >= len(node.input) or node.input[index] not in initialisers:
                continue
            weight = initialisers[node.input[index]]
            if weight.data_type != TensorProto.INT8:
                continue
            codes = numpy_helper.to_array(weight).astype(np.int32)
            largest = int(np.abs(codes).max(initial=0))
            if 2 * UINT8_MAX * largest > INT16_MAX:
                problems.append(f"{weight.name}: weight codes up to |{largest}| (limit {WEIGHT_CODE_LIMIT})")
    return problems


def calibration_batches(model: FeatureModel, images: np.ndarray, batch_size: int = 8):
    """ONNX Runtime calibration reader over (N, S, S, 3) uint8 RGB crops, normalised as the model expects."""
    from onnxruntime.quantization import CalibrationDataReader

    input_name = model.manifest.get("input_name", "image")

    class Reader(CalibrationDataReader):
        def __init__(self):
            self._starts = iter(range(0, len(images), batch_size))

        def get_next(self):
            start = next(self._starts, None)
            if start is None:
                return None
            return {input_name: model.preprocess(images[start : start + batch_size])}

    return Reader()


def quantize_model(model_dir: str | Path, out_dir: str | Path, images: np.ndarray | None = None,
                   name: str | None = None, calibration_images: int = DEFAULT_CALIBRATION_IMAGES,
                   seed: int = 0) -> Path:
    """Write ``out_dir``: ``model_dir`` with its backbone graph quantised to int8 (static QDQ). Returns out_dir.

    images: (N, S, S, 3) uint8 RGB calibration crops at the model's input size; None renders
    ``calibration_images`` of them (``calibration_crops`` with ``seed``) once the model has been checked.
    """
    import onnxruntime
    from onnxruntime.quantization import QuantFormat, QuantType, quantize_static
    from onnxruntime.quantization.shape_inference import quant_pre_process

    model_dir, out_dir = Path(model_dir), Path(out_dir)
    model = FeatureModel.load(model_dir)
    manifest = model.manifest
    if manifest.get("quantization"):
        raise ValueError(f"{model_dir} is already quantised ({manifest['quantization']['format']})")
    graphs = manifest.get("graphs") or []
    if len(graphs) != 2 or any(io.get("external_data") for io in manifest["graph_io"]):
        raise ValueError(f"{model_dir}: only two-graph models without external data can be quantised "
                         f"(a backbone graph over ~1.8 GB, e.g. sd15, is out of scope)")
    if out_dir.resolve() == model_dir.resolve():
        raise ValueError("--out must differ from the model folder")
    if images is None:
        from model_export.data import calibration_crops

        images = calibration_crops(calibration_images, model.input_size, seed=seed)
        calibration_note = f"calibration_crops(seed={seed}): synthetic training renders"
    else:
        calibration_note = "crops given by the caller"
    if len(images) == 0:
        raise ValueError("quantisation needs at least one calibration image")
    backbone_file, aggregator_file = graphs
    out_dir.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        prepared = Path(tmp) / "prepared.onnx"
        quant_pre_process(str(model_dir / backbone_file), str(prepared))  # shape inference + folding first
        float_nodes = leading_convs(prepared, FLOAT_LEADING_CONVS)
        staged = Path(tmp) / backbone_file
        quantize_static(str(prepared), str(staged), calibration_batches(model, images),
                        quant_format=QuantFormat.QDQ, per_channel=True, activation_type=QuantType.QUInt8,
                        weight_type=QuantType.QInt8, reduce_range=True,
                        nodes_to_exclude=float_nodes)
        problems = int8_saturation_problems(staged)
        if problems:  # reduce_range promises this; a future onnxruntime that changed it must not ship silently
            raise ValueError("quantised graph could saturate int16 sums on CPUs without VNNI: "
                             + "; ".join(problems[:3]))
        shutil.move(str(staged), out_dir / backbone_file)
    shutil.copyfile(model_dir / aggregator_file, out_dir / aggregator_file)
    files = [out_dir / f for f in manifest["files"]]
    quantized = {
        **manifest,
        "name": name or out_dir.name,
        "hash": hash_files(files),
        "backbone_hash": hash_files([out_dir / backbone_file]),
        "quantization": {"format": "int8 static QDQ (per-channel 7-bit weights in int8, uint8 activations)",
                         "weight_code_limit": WEIGHT_CODE_LIMIT, "float_nodes": float_nodes,
                         "graphs": [backbone_file], "from_model": manifest["hash"],
                         "calibration_images": int(len(images)), "calibration": calibration_note,
                         "onnxruntime": onnxruntime.__version__},
        "created": _dt.datetime.now(_dt.UTC).replace(microsecond=0).isoformat(),
    }
    tmp_manifest = out_dir / "manifest.json.tmp"
    tmp_manifest.write_text(json.dumps(quantized, indent=2) + "\n")
    tmp_manifest.replace(out_dir / "manifest.json")
    log.info("quantised %s to %s, hash %s", model_dir, out_dir, quantized["hash"][:12])
    return out_dir


# --------------------------------------------------------------------------------------------------- CLI
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("model", type=Path, help="a model folder (ONNX + manifest.json)")
    parser.add_argument("--out", type=Path, required=True, help="model folder to write, e.g. models/NAME-int8")
    parser.add_argument("--calibration-images", type=int, default=DEFAULT_CALIBRATION_IMAGES,
                        help="synthetic training renders (half queries, half templates) that set the ranges")
    parser.add_argument("--seed", type=int, default=0, help="which training objects and poses are rendered")
    parser.add_argument("--name", default=None, help="manifest name (default: the output folder's name)")


def main(args: argparse.Namespace) -> int:
    if args.calibration_images < 1:
        print("posebank quantize: --calibration-images must be >= 1", file=sys.stderr)
        return 2
    try:
        out = quantize_model(args.model, args.out, name=args.name, calibration_images=args.calibration_images,
                             seed=args.seed)
    except (FileNotFoundError, ValueError, PosebankError) as exc:
        print(f"posebank quantize: {exc}", file=sys.stderr)
        return 2
    print(describe_model_dir(out))
    return 0
