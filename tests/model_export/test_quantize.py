"""posebank quantize: an int8 backbone graph that loads, hash-checks and stays close to the float32 model."""

from __future__ import annotations

import argparse
import json
import shutil

import numpy as np
import onnx
import pytest
from export_helpers import REPO_ROOT, real_crops

from model_export.data import calibration_crops
from model_export.quantize import add_arguments, main, quantize_model
from service.errors import ModelError
from service.inference.onnx_model import FeatureModel

FLOAT_MODEL = REPO_ROOT / "models" / "effnet-lite0-none"


@pytest.fixture(scope="module")
def crops():
    return calibration_crops(8, 224, objects=2)


def test_calibration_crops_mix_queries_and_templates(crops):
    assert crops.shape == (8, 224, 224, 3) and crops.dtype == np.uint8
    corners = crops[:, :8, :8].reshape(len(crops), -1).max(axis=1)
    # templates (odd places) are rendered on black; queries have backgrounds, so most of their corners are not
    assert (corners[1::2] == 0).all() and (corners[0::2] > 0).sum() >= 3
    with pytest.raises(ValueError, match="at least one"):
        calibration_crops(0)


def test_quantized_model_loads_and_stays_close_to_the_float_model(crops, tmp_path):
    out = quantize_model(FLOAT_MODEL, tmp_path / "int8", crops)
    manifest = json.loads((out / "manifest.json").read_text())
    source = json.loads((FLOAT_MODEL / "manifest.json").read_text())
    assert manifest["quantization"]["from_model"] == source["hash"]
    assert manifest["quantization"]["calibration_images"] == 8
    assert manifest["hash"] != source["hash"] and manifest["backbone_hash"] != source["backbone_hash"]
    assert (out / "aggregator.onnx").read_bytes() == (FLOAT_MODEL / "aggregator.onnx").read_bytes()
    ops = {node.op_type for node in onnx.load(str(out / "backbone.onnx")).graph.node}
    assert {"QuantizeLinear", "DequantizeLinear"} <= ops
    assert (out / "backbone.onnx").stat().st_size < 0.5 * (FLOAT_MODEL / "backbone.onnx").stat().st_size
    quantized, reference = FeatureModel.load(out), FeatureModel.load(FLOAT_MODEL)  # load() checks the hash
    images = real_crops(4, 224, seed=5)  # real crops, not the calibration renders
    cosines = (quantized.embed(images) * reference.embed(images)).sum(axis=-1)
    assert cosines.mean() > 0.97, cosines.mean()
    assert np.percentile(cosines, 5) > 0.9
    with pytest.raises(ValueError, match="already quantised"):
        quantize_model(out, tmp_path / "again", crops)
    with pytest.raises(ValueError, match="must differ"):
        quantize_model(FLOAT_MODEL, FLOAT_MODEL, crops)
    with pytest.raises(ValueError, match="at least one calibration image"):
        quantize_model(FLOAT_MODEL, tmp_path / "empty", crops[:0])
    (out / "backbone.onnx").write_bytes(b"changed")
    with pytest.raises(ModelError, match="hash"):
        FeatureModel.load(out)


def test_quantize_cli(tmp_path, capsys):
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    copy = tmp_path / "float"
    shutil.copytree(FLOAT_MODEL, copy)
    assert main(parser.parse_args([str(copy), "--out", str(tmp_path / "q"), "--calibration-images", "4"])) == 0
    assert "wrote" in capsys.readouterr().out
    assert json.loads((tmp_path / "q" / "manifest.json").read_text())["name"] == "q"
    assert main(parser.parse_args([str(tmp_path / "missing"), "--out", str(tmp_path / "x")])) == 2
    assert "no feature model" in capsys.readouterr().err
    assert main(parser.parse_args([str(copy), "--out", str(tmp_path / "y"), "--calibration-images", "0"])) == 2
