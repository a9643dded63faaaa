"""FeatureModel: loading single and chained graphs, embedding, preprocessing, errors, and no torch import."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest

from service.engine.checks import ShapeError
from service.errors import ModelError
from service.inference.onnx_model import FeatureModel, hash_files

REPO_ROOT = Path(__file__).resolve().parents[3]


def images(n: int, size: int = 32, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, size=(n, size, size, 3), dtype=np.uint8)


def copy_model(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def edit_manifest(model_dir: Path, **changes) -> None:
    path = model_dir / "manifest.json"
    manifest = json.loads(path.read_text())
    for key, value in changes.items():
        if value is None:
            manifest.pop(key, None)
        else:
            manifest[key] = value
    path.write_text(json.dumps(manifest))


def ort_reference(model_dir: Path, files: list[str], x: np.ndarray) -> np.ndarray:
    """Run the graphs directly with onnxruntime, feeding outputs by name, then L2-normalise per location."""
    feeds = {"image": x}
    for name in files:
        session = ort.InferenceSession(str(model_dir / name), providers=["CPUExecutionProvider"])
        outs = [o.name for o in session.get_outputs()]
        feeds.update(zip(outs, session.run(outs, {i.name: feeds[i.name] for i in session.get_inputs()})))
    raw = feeds["descriptors"].transpose(0, 2, 3, 1).astype(np.float64)
    return raw / np.linalg.norm(raw, axis=-1, keepdims=True)


# -------------------------------------------------------------------------------------------- loading


def test_load_single(tiny_model_dir):
    model = FeatureModel.load(tiny_model_dir)
    assert model.name == "tiny"
    assert model.input_size == 32 and model.grid == (4, 4) and model.descriptor_dim == 4
    assert model.hash == hash_files([tiny_model_dir / "model.onnx"])
    assert len(model.sessions) == 1


def test_load_chained(tiny_chained_model_dir):
    model = FeatureModel.load(tiny_chained_model_dir)
    assert model.name == "tiny-chained"
    assert len(model.sessions) == 2
    assert model.hash == hash_files([tiny_chained_model_dir / "a.onnx", tiny_chained_model_dir / "b.onnx"])


@pytest.mark.parametrize("which, files", [("single", ["model.onnx"]), ("chained", ["a.onnx", "b.onnx"])])
def test_embed_matches_direct_onnxruntime(which, files, tiny_model_dir, tiny_chained_model_dir):
    model_dir = tiny_model_dir if which == "single" else tiny_chained_model_dir
    model = FeatureModel.load(model_dir)
    batch = images(3, seed=1)
    out = model.embed(batch)
    expected = ort_reference(model_dir, files, model.preprocess(batch))
    np.testing.assert_allclose(out, expected, atol=1e-5)


def test_chained_differs_from_single(tiny_model_dir, tiny_chained_model_dir):
    batch = images(2, seed=2)
    a = FeatureModel.load(tiny_model_dir).embed(batch)
    b = FeatureModel.load(tiny_chained_model_dir).embed(batch)
    assert np.abs(a - b).max() > 1e-2  # the second graph really ran


# ---------------------------------------------------------------------------------------------- embed


@pytest.mark.parametrize("fixture", ["tiny_model_dir", "tiny_chained_model_dir"])
def test_embed_shapes_and_unit_norm(fixture, request):
    model = FeatureModel.load(request.getfixturevalue(fixture))
    out = model.embed(images(5))
    assert out.shape == (5, 4, 4, 4) and out.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(out, axis=-1), 1.0, atol=1e-5)


def test_embed_empty(tiny_model_dir):
    out = FeatureModel.load(tiny_model_dir).embed(np.zeros((0, 32, 32, 3), np.uint8))
    assert out.shape == (0, 4, 4, 4) and out.dtype == np.float32


@pytest.mark.parametrize("fixture", ["tiny_model_dir", "tiny_chained_model_dir"])
def test_embed_batch_size_independent(fixture, request):
    model = FeatureModel.load(request.getfixturevalue(fixture))
    batch = images(5, seed=3)
    full = model.embed(batch, batch_size=5)
    np.testing.assert_allclose(model.embed(batch, batch_size=2), full, atol=1e-6)
    np.testing.assert_allclose(model.embed(batch, batch_size=1), full, atol=1e-6)
    np.testing.assert_allclose(model.embed(batch[3:4]), full[3:4], atol=1e-6)


def test_embed_rejects_wrong_size(tiny_model_dir):
    model = FeatureModel.load(tiny_model_dir)
    with pytest.raises(ShapeError):
        model.embed(images(2, size=30))
    with pytest.raises(ShapeError):
        model.embed(np.zeros((2, 32, 32), np.uint8))


def test_preprocess_normalisation(tiny_model_dir):
    model = FeatureModel.load(tiny_model_dir)
    batch = images(2, seed=4)
    x = model.preprocess(batch)
    assert x.shape == (2, 3, 32, 32) and x.dtype == np.float32
    mean = np.array([0.485, 0.456, 0.406])
    std = np.array([0.229, 0.224, 0.225])
    expected = ((batch / 255.0 - mean) / std).transpose(0, 3, 1, 2)
    np.testing.assert_allclose(x, expected, atol=1e-5)
    # bit for bit the float32 formula the bank rows of earlier releases were embedded with, laid out as ORT reads it
    norm = model.manifest["normalization"]
    mean32 = np.asarray(norm["mean"], np.float32).reshape(1, 3, 1, 1)
    std32 = np.asarray(norm["std"], np.float32).reshape(1, 3, 1, 1)
    np.testing.assert_array_equal(x, (batch.astype(np.float32).transpose(0, 3, 1, 2) / 255.0 - mean32) / std32)
    assert x.flags["C_CONTIGUOUS"]
    # channel order is RGB: a pure red image is high in channel 0 only
    red = np.zeros((1, 32, 32, 3), np.uint8)
    red[..., 0] = 255
    y = model.preprocess(red)
    np.testing.assert_allclose(y[0, :, 0, 0], (np.array([1.0, 0, 0]) - mean) / std, atol=1e-5)


# --------------------------------------------------------------------------------------------- errors


def test_missing_folder(tmp_path):
    with pytest.raises(ModelError) as info:
        FeatureModel.load(tmp_path / "nowhere")
    assert "nowhere" in str(info.value) and "manifest.json" in str(info.value)


def test_missing_manifest(tmp_path, tiny_model_dir):
    model_dir = copy_model(tiny_model_dir, tmp_path / "m")
    (model_dir / "manifest.json").unlink()
    with pytest.raises(ModelError, match="manifest.json is missing"):
        FeatureModel.load(model_dir)


def test_bad_json(tmp_path, tiny_model_dir):
    model_dir = copy_model(tiny_model_dir, tmp_path / "m")
    (model_dir / "manifest.json").write_text('{"input_size": 32,')
    with pytest.raises(ModelError, match="not valid JSON"):
        FeatureModel.load(model_dir)


@pytest.mark.parametrize("key", ["input_size", "normalization", "grid", "descriptor_dim", "hash"])
def test_missing_required_key(tmp_path, tiny_model_dir, key):
    model_dir = copy_model(tiny_model_dir, tmp_path / "m")
    edit_manifest(model_dir, **{key: None})
    with pytest.raises(ModelError, match=key):
        FeatureModel.load(model_dir)


def test_no_graph_named(tmp_path, tiny_model_dir):
    model_dir = copy_model(tiny_model_dir, tmp_path / "m")
    edit_manifest(model_dir, onnx=None)
    with pytest.raises(ModelError, match="no ONNX graph"):
        FeatureModel.load(model_dir)


def test_missing_graph_file(tmp_path, tiny_model_dir):
    model_dir = copy_model(tiny_model_dir, tmp_path / "m")
    (model_dir / "model.onnx").unlink()
    with pytest.raises(ModelError) as info:
        FeatureModel.load(model_dir)
    assert "model.onnx" in str(info.value) and "missing" in str(info.value)


def test_missing_graph_in_chain(tmp_path, tiny_chained_model_dir):
    model_dir = copy_model(tiny_chained_model_dir, tmp_path / "m")
    (model_dir / "b.onnx").unlink()
    with pytest.raises(ModelError, match="b.onnx"):
        FeatureModel.load(model_dir)


def test_graph_outside_the_folder_is_refused(tmp_path, tiny_model_dir):
    model_dir = copy_model(tiny_model_dir, tmp_path / "m")
    shutil.copy(model_dir / "model.onnx", tmp_path / "outside.onnx")
    edit_manifest(model_dir, onnx="../outside.onnx")
    with pytest.raises(ModelError, match="outside.onnx"):
        FeatureModel.load(model_dir)


@pytest.mark.parametrize("fixture, graph", [("tiny_model_dir", "model.onnx"), ("tiny_chained_model_dir", "b.onnx")])
def test_tampered_graph(tmp_path, request, fixture, graph):
    import onnx
    from onnx import numpy_helper

    model_dir = copy_model(request.getfixturevalue(fixture), tmp_path / "m")
    proto = onnx.load(str(model_dir / graph))
    weights = proto.graph.initializer[0]
    weights.CopyFrom(numpy_helper.from_array(numpy_helper.to_array(weights) * 2 + 1, weights.name))
    onnx.save(proto, str(model_dir / graph))  # still a valid graph, different weights
    with pytest.raises(ModelError) as info:
        FeatureModel.load(model_dir)
    message = str(info.value)
    assert "hash" in message and "modified" in message
    # verify_hash=False skips the check (the graph itself is loadable)
    assert len(FeatureModel.load(model_dir, verify_hash=False).sessions) == len(json.loads(
        (model_dir / "manifest.json").read_text()).get("graphs") or [1])


def test_not_an_onnx_graph(tmp_path, tiny_model_dir):
    model_dir = copy_model(tiny_model_dir, tmp_path / "m")
    (model_dir / "model.onnx").write_bytes(b"not a protobuf at all" * 10)
    edit_manifest(model_dir, hash=hash_files([model_dir / "model.onnx"]))
    with pytest.raises(ModelError, match="cannot load"):
        FeatureModel.load(model_dir)


# ------------------------------------------------------------------------------------------- no torch


def test_runtime_modules_do_not_import_torch():
    """Every module of the service package, the app factory included, imports without torch or model_export."""
    code = (
        "import importlib, pkgutil, sys\n"
        "import service, service.app\n"
        "service.app.create_app\n"
        "for m in pkgutil.walk_packages(service.__path__, 'service.'):\n"
        "    importlib.import_module(m.name)\n"
        "bad = sorted(k for k in sys.modules if k == 'torch' or k.startswith('torch.') or k == 'model_export'"
        " or k.startswith('model_export.'))\n"
        "assert not bad, bad\n"
        "print('ok')\n"
    )
    result = subprocess.run([sys.executable, "-c", code], cwd=REPO_ROOT, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "ok"
