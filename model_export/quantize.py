"""An int8 copy of a feature model: the backbone graph statically quantised, the aggregator kept in float32.

The backbone is most of a query's feature time, and this machine's CPUs have AVX-512 VNNI, on which ONNX
Runtime's int8 convolutions run ~1.5× faster than float32 ones (EfficientNet-Lite was designed for int8: ReLU6,
no squeeze-excitation). The quantisation is static QDQ with per-channel int8 weights and uint8 activations; the
activation ranges are calibrated on synthetic training renders (queries and their templates, the same recipe
as ``posebank train``'s data, never evaluation images). The aggregator stays float32: it is ~1 ms, and its output
is what the matcher compares. Usage:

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
        staged = Path(tmp) / backbone_file
        quantize_static(str(prepared), str(staged), calibration_batches(model, images),
                        quant_format=QuantFormat.QDQ, per_channel=True, activation_type=QuantType.QUInt8,
                        weight_type=QuantType.QInt8)
        shutil.move(str(staged), out_dir / backbone_file)
    shutil.copyfile(model_dir / aggregator_file, out_dir / aggregator_file)
    files = [out_dir / f for f in manifest["files"]]
    quantized = {
        **manifest,
        "name": name or out_dir.name,
        "hash": hash_files(files),
        "backbone_hash": hash_files([out_dir / backbone_file]),
        "quantization": {"format": "int8 static QDQ (per-channel int8 weights, uint8 activations)",
                         "graphs": [backbone_file], "from_model": manifest["hash"],
                         "calibration_images": int(len(images)), "calibration": calibration_note,
                         "onnxruntime": onnxruntime.__version__},
        "created": _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat(),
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
