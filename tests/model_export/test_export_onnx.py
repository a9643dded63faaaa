"""ONNX export: ORT-vs-torch parity on real crops, manifest contract, byte-stable backbone, checkpoints, CLI."""

from __future__ import annotations

import json
import warnings

import numpy as np
import onnx
import pytest
import torch
from export_helpers import REPO_ROOT, OrtChain, assert_close, normalise, real_crops

from model_export.aggregators import build_aggregator
from model_export.checkpoint import (
    checkpoint_config,
    concatenate_va_checkpoints,
    interpolate_checkpoints,
    load_checkpoint,
    read_checkpoint,
    save_checkpoint,
)
from model_export.export import export_model, hash_files
from service.engine.match.matching import l2_normalise

PAIRS = [("effnet-lite0", "va"), ("effnet-lite0", "na"), ("effnet-lite0", "cwa"), ("effnet-lite0", "none"),
         ("sd15-tiny", "cwa"), ("dinov2-tiny", "cwa")]


def _torch_reference(backbone, manifest, image: np.ndarray):
    aggregator = build_aggregator(manifest["aggregator"], seed=manifest["seed"], **manifest["aggregator_args"])
    with torch.no_grad():
        maps = backbone(torch.from_numpy(image))
        return [m.numpy() for m in maps], aggregator(*maps).numpy()


@pytest.mark.parametrize("backbone_name,kind", PAIRS)
def test_onnx_runtime_matches_torch_on_real_crops(backbone_name, kind, get_backbone, exported):
    backbone = get_backbone(backbone_name)
    model_dir = exported(backbone_name, kind)
    chain = OrtChain(model_dir)
    manifest = chain.manifest
    for batch in (1, 8):
        image = normalise(real_crops(batch, manifest["input_size"], seed=batch), manifest["normalization"])
        values = chain.run(image)
        maps, descriptors = _torch_reference(backbone, manifest, image)
        read = manifest["graph_io"][1]["inputs"]
        assert manifest["graph_io"][0]["outputs"] == read  # the backbone exposes exactly what is read
        for index, expected in enumerate(maps):
            if f"feat{index}" in read:
                assert_close(values[f"feat{index}"], expected, what=f"{backbone_name} feat{index} batch {batch}")
        assert_close(values["descriptors"], descriptors, what=f"{backbone_name}+{kind} batch {batch}")
        grid = manifest["grid"]
        assert values["descriptors"].shape == (batch, manifest["descriptor_dim"], *grid)


@pytest.mark.parametrize("backbone_name,kind", PAIRS)
def test_manifest_contract(backbone_name, kind, exported, get_backbone):
    model_dir = exported(backbone_name, kind)
    manifest = json.loads((model_dir / "manifest.json").read_text())
    backbone = get_backbone(backbone_name)
    assert manifest["format_version"] == 1
    assert manifest["graphs"] == ["backbone.onnx", "aggregator.onnx"]
    assert manifest["input_name"] == "image" and manifest["output_name"] == "descriptors"
    assert manifest["input_size"] == backbone.input_size
    assert manifest["normalization"] == backbone.normalization
    assert manifest["backbone"] == backbone_name and manifest["aggregator"] == kind
    assert manifest["trained"] is False and manifest["opset"] == 17
    side = round(backbone.input_size / 16)  # default grid: one cell per 16 px (14 at 224 px)
    assert manifest["grid"] == [side, side] and "created" in manifest and "torch" in manifest["versions"]
    expected_dim = 112 if kind == "none" else 16
    assert manifest["descriptor_dim"] == expected_dim
    assert manifest["hash"] == hash_files([model_dir / f for f in manifest["files"]])
    # every file that hashes is present and every graph's inputs are produced upstream
    produced = {manifest["input_name"]}
    for graph_name, io in zip(manifest["graphs"], manifest["graph_io"]):
        model = onnx.load(str(model_dir / graph_name), load_external_data=False)
        assert model.opset_import[0].version == 17
        assert set(io["inputs"]) <= produced, (graph_name, io["inputs"])
        produced |= set(io["outputs"])
        batch_dim = model.graph.input[0].type.tensor_type.shape.dim[0]
        assert batch_dim.dim_param == "batch", "batch axis must be dynamic"
    assert manifest["output_name"] in produced
    if backbone_name == "sd15-tiny":
        assert manifest["files"] == ["backbone.onnx", "backbone.onnx.data", "aggregator.onnx"]


def test_effnet_graph_sizes(exported):
    """The backbone graph stops at the last used block: no 1280-ch head, no classifier (≈12 MB of weights)."""
    model_dir = exported("effnet-lite0", "cwa")
    backbone_mb = (model_dir / "backbone.onnx").stat().st_size / 1e6
    assert 10 < backbone_mb < 13
    assert (model_dir / "aggregator.onnx").stat().st_size < 1e6


def test_backbone_graph_is_byte_identical_across_aggregators_and_exports(exported, get_backbone, tmp_path):
    """The reason for two graphs: git must store the frozen backbone once (per set of layers read)."""
    digests = {json.loads((exported("effnet-lite0", k) / "manifest.json").read_text())["backbone_hash"]
               for k in ("va", "na", "cwa")}
    assert len(digests) == 1
    # 'none' reads only the stride-16 map: its backbone is pruned of the stride-32 stages
    none_dir = exported("effnet-lite0", "none")
    none_manifest = json.loads((none_dir / "manifest.json").read_text())
    assert none_manifest["graph_io"][0]["outputs"] == ["feat2"]
    assert none_manifest["backbone_hash"] not in digests
    full_size = (exported("effnet-lite0", "va") / "backbone.onnx").stat().st_size
    assert (none_dir / "backbone.onnx").stat().st_size < 0.5 * full_size
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        again = export_model("effnet-lite0", "va", tmp_path / "again", seed=5, backbone=get_backbone("effnet-lite0"))
    manifest = json.loads((again / "manifest.json").read_text())
    assert manifest["backbone_hash"] in digests
    assert manifest["hash"] != json.loads((exported("effnet-lite0", "va") / "manifest.json").read_text())["hash"]


def test_checkpoint_round_trip_and_trained_export(tmp_path, get_backbone, exported):
    backbone = get_backbone("dinov2-tiny")
    aggregator = build_aggregator("cwa", backbone.layer_channels, grid=14, seed=3)
    with torch.no_grad():  # pretend training moved every weight
        for parameter in aggregator.parameters():
            parameter.add_(torch.randn_like(parameter) * 0.1)
    path = save_checkpoint(tmp_path / "ckpt" / "last.pt", aggregator, checkpoint_config(backbone, aggregator),
                           extra={"epoch": 4, "loss": 0.5})
    loaded, config = load_checkpoint(path)
    assert config == {"backbone": "dinov2-tiny", "input_size": 224, "aggregator": "cwa",
                      "aggregator_args": aggregator.constructor_args}
    assert read_checkpoint(path)["extra"] == {"epoch": 4, "loss": 0.5}
    assert not loaded.training
    for (name, a), b in zip(aggregator.state_dict().items(), loaded.state_dict().values()):
        assert torch.equal(a, b), name

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        out = export_model("dinov2-tiny", "cwa", tmp_path / "trained", weights=path, backbone=backbone)
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["trained"] is True and manifest["training"] == {"epoch": 4, "loss": 0.5}
    image = normalise(real_crops(2, 224), manifest["normalization"])
    with torch.no_grad():
        expected = aggregator(*backbone(torch.from_numpy(image))).numpy()
    assert_close(OrtChain(out).run(image)["descriptors"], expected, what="trained export")
    untrained = json.loads((exported("dinov2-tiny", "cwa") / "manifest.json").read_text())
    assert manifest["backbone_hash"] == untrained["backbone_hash"] and manifest["hash"] != untrained["hash"]

    with pytest.raises(ValueError, match="trained on backbone"):
        export_model("effnet-lite0", "cwa", tmp_path / "wrong", weights=path)
    with pytest.raises(ValueError, match="holds a 'cwa'"):
        export_model("dinov2-tiny", "va", tmp_path / "wrong", weights=path, backbone=backbone)


def test_a_va_that_stops_at_stride_16_exports_a_pruned_backbone(tmp_path, get_backbone, exported):
    """A VA reading layers 0-2 skips the stride-32 stage in the exported chain, and ORT still matches torch."""
    backbone = get_backbone("effnet-lite0")
    aggregator = build_aggregator("va", backbone.layer_channels, grid=14, descriptor_dim=16, seed=4, layers=[0, 1, 2])
    path = save_checkpoint(tmp_path / "va012.pt", aggregator, checkpoint_config(backbone, aggregator))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        out = export_model("effnet-lite0", "va", tmp_path / "va012", weights=path, backbone=backbone)
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["aggregator_args"]["layers"] == [0, 1, 2]
    assert manifest["graph_io"][0]["outputs"] == ["feat0", "feat1", "feat2"]
    assert (out / "backbone.onnx").stat().st_size < 0.5 * (exported("effnet-lite0", "va") / "backbone.onnx").stat().st_size
    image = normalise(real_crops(2, 224), manifest["normalization"])
    with torch.no_grad():
        expected = aggregator(*backbone(torch.from_numpy(image))).numpy()
    assert_close(OrtChain(out).run(image)["descriptors"], expected, what="stride-16 VA export")


def test_checkpoint_rejects_bad_input(tmp_path):
    aggregator = build_aggregator("va", [8, 16])
    with pytest.raises(ValueError, match="lacks"):
        save_checkpoint(tmp_path / "x.pt", aggregator, {"backbone": "effnet-lite0"})
    with pytest.raises(FileNotFoundError):
        load_checkpoint(tmp_path / "missing.pt")
    torch.save({"something": 1}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="not a posebank aggregator checkpoint"):
        load_checkpoint(tmp_path / "other.pt")


def test_export_cli_end_to_end(tmp_path, capsys):
    from service.cli import main

    out = tmp_path / "cli-model"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        code = main(["export", "--backbone", "dinov2-tiny", "--aggregator", "na", "--out", str(out),
                     "--grid", "7", "--dim", "8", "--seed", "2"])
    assert code == 0
    assert "wrote" in capsys.readouterr().out
    manifest = json.loads((out / "manifest.json").read_text())
    assert (manifest["name"], manifest["grid"], manifest["descriptor_dim"], manifest["seed"]) == \
           ("cli-model", [7, 7], 8, 2)
    image = normalise(real_crops(1, 224), manifest["normalization"])
    assert OrtChain(out).run(image)["descriptors"].shape == (1, 8, 7, 7)


def test_export_cli_reports_missing_weights_folder(tmp_path, capsys):
    from service.cli import main

    code = main(["export", "--backbone", "sd15", "--aggregator", "cwa", "--out", str(tmp_path / "m"),
                 "--weights-dir", str(tmp_path / "no-sd")])
    assert code == 2
    assert "no-sd" in capsys.readouterr().err
    assert not (tmp_path / "m").exists()


def test_committed_models(get_backbone):
    """Every committed model under models/ hash-checks, has a consistent manifest, shares one byte-identical
    backbone graph with every float model reading the same layers of the same backbone, and runs in ORT;
    untrained ones (no checkpoint needed) also match torch, and an int8 one stays close to its committed
    float32 source (same aggregator graph)."""

    folders = sorted(p for p in (REPO_ROOT / "models").iterdir() if (p / "manifest.json").is_file())
    assert {"default", "effnet-lite0-none"} <= {p.name for p in folders}
    manifests = {p: json.loads((p / "manifest.json").read_text()) for p in folders}
    by_hash = {m["hash"]: p for p, m in manifests.items()}
    backbone_by_layers: dict[tuple, bytes] = {}
    image = real_crops(2, 224, seed=9)
    for model_dir, manifest in manifests.items():
        layers = tuple(manifest["graph_io"][1]["inputs"])
        assert tuple(manifest["graph_io"][0]["outputs"]) == layers, model_dir.name  # unread layers pruned
        assert manifest["backbone"] in ("effnet-lite0", "effnet-lite2") and manifest["input_size"] == 224
        assert manifest["grid"] == [14, 14]
        assert manifest["aggregator_args"].get("descriptor_dim", manifest["descriptor_dim"]) == manifest["descriptor_dim"]
        assert manifest["hash"] == hash_files([model_dir / f for f in manifest["files"]]), model_dir.name
        normalised = normalise(image, manifest["normalization"])
        descriptors = OrtChain(model_dir).run(normalised)["descriptors"]
        assert descriptors.shape == (2, manifest["descriptor_dim"], 14, 14)
        assert np.isfinite(descriptors).all() and np.abs(descriptors).max() > 0
        quantization = manifest.get("quantization")
        if quantization:
            source = by_hash[quantization["from_model"]]  # the float32 model it was made from is committed
            assert (model_dir / "aggregator.onnx").read_bytes() == (source / "aggregator.onnx").read_bytes()
            reference = OrtChain(source).run(normalised)["descriptors"]
            cosines = (l2_normalise(descriptors, axis=1) * l2_normalise(reference, axis=1)).sum(axis=1)
            assert cosines.mean() > 0.97, (model_dir.name, cosines.mean())
            continue
        key = (manifest["backbone"], layers)
        backbone_bytes = backbone_by_layers.setdefault(key, (model_dir / "backbone.onnx").read_bytes())
        assert (model_dir / "backbone.onnx").read_bytes() == backbone_bytes, model_dir.name
        if not manifest["trained"]:
            _, expected = _torch_reference(get_backbone(manifest["backbone"]), manifest, normalised)
            assert_close(descriptors, expected, what=model_dir.name)


def test_weight_interpolation_mixes_a_linear_aggregator_s_descriptors(tmp_path):
    """WiSE-FT between two VA checkpoints: the ends come back exactly, and because VA is linear in its
    weights the midpoint's descriptors are the mean of the two ends' descriptors."""
    config = {"backbone": "effnet-lite0", "input_size": 224, "aggregator": "va"}
    start, end = (build_aggregator("va", [8, 16], grid=4, descriptor_dim=6, seed=seed) for seed in (1, 2))
    paths = [save_checkpoint(tmp_path / f"{name}.pt", model, {**config, "aggregator_args": model.constructor_args})
             for name, model in (("start", start), ("end", end))]
    maps = (torch.randn(2, 8, 8, 8), torch.randn(2, 16, 4, 4))
    with torch.no_grad():
        ends = [model(*maps) for model in (start, end)]
        for alpha, expected in ((0.0, ends[0]), (1.0, ends[1]), (0.5, (ends[0] + ends[1]) / 2)):
            mixed, mixed_config = interpolate_checkpoints(*paths, alpha)
            assert not mixed.training and mixed_config["aggregator"] == "va"
            torch.testing.assert_close(mixed(*maps), expected, rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="alpha"):
        interpolate_checkpoints(*paths, 1.5)
    other = build_aggregator("va", [8, 16], grid=4, descriptor_dim=5, seed=3)
    other_path = save_checkpoint(tmp_path / "other.pt", other, {**config, "aggregator_args": other.constructor_args})
    with pytest.raises(ValueError, match="aggregator_args differs"):
        interpolate_checkpoints(paths[0], other_path, 0.5)


def test_concatenated_va_checkpoints_stack_the_members_descriptors(tmp_path):
    config = {"backbone": "effnet-lite0", "input_size": 224, "aggregator": "va"}
    members = [build_aggregator("va", [8, 16], grid=4, descriptor_dim=dim, seed=seed) for seed, dim in ((1, 6), (2, 3))]
    paths = [save_checkpoint(tmp_path / f"m{i}.pt", m, {**config, "aggregator_args": m.constructor_args})
             for i, m in enumerate(members)]
    stacked, stacked_config = concatenate_va_checkpoints(paths)
    assert stacked.descriptor_dim == 9 and stacked_config["aggregator_args"]["descriptor_dim"] == 9
    maps = (torch.randn(2, 8, 8, 8), torch.randn(2, 16, 4, 4))
    with torch.no_grad():
        torch.testing.assert_close(stacked(*maps), torch.cat([m(*maps) for m in members], dim=1))
    other = build_aggregator("va", [8, 16], grid=5, descriptor_dim=6, seed=3)
    other_path = save_checkpoint(tmp_path / "other.pt", other, {**config, "aggregator_args": other.constructor_args})
    with pytest.raises(ValueError, match="layers or grids"):
        concatenate_va_checkpoints([paths[0], other_path])
    cwa = build_aggregator("cwa", [8, 16], grid=4, seed=0)
    cwa_path = save_checkpoint(tmp_path / "cwa.pt", cwa, {**config, "aggregator": "cwa",
                                                          "aggregator_args": cwa.constructor_args})
    with pytest.raises(ValueError, match="differs|only VA"):
        concatenate_va_checkpoints([cwa_path, cwa_path])
