"""Aggregators: shapes, CWA weights, live bottleneck branch (unlike the paper code), parameter counts."""

from __future__ import annotations

import pytest
import torch

from model_export.aggregators import (
    build_aggregator,
    count_parameters,
    default_layer_for_none,
    direct_convs,
    start_as_projection,
)
from model_export.params import parameter_counts

EFFNET_CHANNELS = [24, 40, 112, 320]
EFFNET_SIDES = [56, 28, 14, 7]
SD15_CHANNELS = [320, 320, 640, 640] + [1280] * 10 + [640] * 3 + [320] * 3


def _maps(batch=3, seed=0):
    generator = torch.Generator().manual_seed(seed)
    return [torch.randn(batch, c, s, s, generator=generator) for c, s in zip(EFFNET_CHANNELS, EFFNET_SIDES)]


@pytest.mark.parametrize("kind", ["va", "na", "cwa"])
def test_output_shape_and_grid(kind):
    aggregator = build_aggregator(kind, EFFNET_CHANNELS, grid=14, descriptor_dim=16)
    assert aggregator(*_maps()).shape == (3, 16, 14, 14)
    other = build_aggregator(kind, EFFNET_CHANNELS, grid=(10, 12), descriptor_dim=8)
    assert other(*_maps()).shape == (3, 8, 10, 12)


def test_none_aggregator_selects_and_resizes_one_layer():
    layer = default_layer_for_none([4, 8, 16, 32])
    assert layer == 2  # the stride-16, 112-channel layer of effnet-lite0
    aggregator = build_aggregator("none", EFFNET_CHANNELS, grid=14, layer=layer)
    maps = _maps()
    assert aggregator.descriptor_dim == 112 and count_parameters(aggregator) == 0
    assert torch.equal(aggregator(*maps), maps[2])  # already 14×14: untouched
    coarse = build_aggregator("none", EFFNET_CHANNELS, grid=7, layer=0)
    expected = torch.nn.functional.interpolate(maps[0], size=(7, 7), mode="bilinear", align_corners=False)
    assert torch.equal(coarse(*maps), expected)
    with pytest.raises(ValueError, match="layer"):
        build_aggregator("none", EFFNET_CHANNELS)


@pytest.mark.parametrize("kind,scale", [("va", 1.0), ("na", 1.0), ("cwa", 0.25)])
def test_start_as_projection_reproduces_one_projected_layer(kind, scale):
    basis = torch.linalg.qr(torch.randn(112, 112, generator=torch.Generator().manual_seed(1)))[0]  # orthogonal
    aggregator = start_as_projection(build_aggregator(kind, EFFNET_CHANNELS, grid=14, descriptor_dim=112), 2, basis)
    maps = _maps()
    with torch.no_grad():
        out = aggregator(*maps)
    expected = scale * torch.einsum("dc,bchw->bdhw", basis, maps[2])
    assert torch.allclose(out, expected, atol=1e-4)
    cosines = torch.nn.functional.cosine_similarity(out[0], out[1], dim=0)  # the untrained features' cosines
    assert torch.allclose(cosines, torch.nn.functional.cosine_similarity(maps[2][0], maps[2][1], dim=0), atol=1e-4)
    # the zeroed layers are not dead: their direct convs get gradient, so training can bring them in
    aggregator.train()
    aggregator(*_maps()).square().sum().backward()
    for conv in direct_convs(aggregator):
        assert conv.weight.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="basis shape"):
        start_as_projection(build_aggregator(kind, EFFNET_CHANNELS, grid=14, descriptor_dim=16), 2, basis)
    with pytest.raises(ValueError, match="no per-layer convs"):
        start_as_projection(build_aggregator("none", EFFNET_CHANNELS, layer=2), 2, basis)


def test_inputs_are_checked():
    aggregator = build_aggregator("va", EFFNET_CHANNELS)
    with pytest.raises(ValueError, match="expected 4 layers"):
        aggregator(*_maps()[:3])
    with pytest.raises(ValueError, match="layer 1 should be"):
        maps = _maps()
        maps[1] = maps[1][:, :5]
        aggregator(*maps)


def test_seeded_initialisation_is_reproducible_and_leaves_the_global_rng_alone():
    torch.manual_seed(123)
    before = torch.rand(1)
    torch.manual_seed(123)
    a = build_aggregator("cwa", EFFNET_CHANNELS, seed=7)
    after = torch.rand(1)
    b = build_aggregator("cwa", EFFNET_CHANNELS, seed=7)
    c = build_aggregator("cwa", EFFNET_CHANNELS, seed=8)
    assert torch.equal(before, after)
    for (name, pa), pb, _pc in zip(a.state_dict().items(), b.state_dict().values(), c.state_dict().values()):
        assert torch.equal(pa, pb), name
    assert not all(torch.equal(pa, pc) for pa, pc in zip(a.state_dict().values(), c.state_dict().values()))


def test_cwa_weights_are_per_image_and_sum_to_one():
    aggregator = build_aggregator("cwa", EFFNET_CHANNELS)
    maps = _maps(batch=4)
    weights = aggregator.layer_weights(*maps)
    assert weights.shape == (4, 4)
    torch.testing.assert_close(weights, torch.full((4, 4), 0.25))  # weight 0, bias 1 → uniform at init
    with torch.no_grad():
        aggregator.context_mlp[-1].weight.normal_(0, 1.0)
    weights = aggregator.layer_weights(*maps)
    torch.testing.assert_close(weights.sum(dim=1), torch.ones(4))
    assert (weights > 0).all()
    assert not torch.allclose(weights[0], weights[1])  # different images, different weights
    # forward is exactly the weighted sum of the per-layer extractors
    extracted = aggregator.layer_descriptors(maps)
    expected = sum(weights[:, i, None, None, None] * extracted[i] for i in range(4))
    torch.testing.assert_close(aggregator(*maps), expected)


def test_cwa_with_hidden_context_layer():
    aggregator = build_aggregator("cwa", EFFNET_CHANNELS, context_hidden=32)
    torch.testing.assert_close(aggregator.layer_weights(*_maps()).sum(dim=1), torch.ones(3))
    assert aggregator.constructor_args["context_hidden"] == 32


def _train_steps(aggregator, steps, optimizer):
    """Run `steps` steps of a toy loss; return the bottleneck grads of the last step as {name: |grad|.sum()}."""
    maps = _maps(batch=2)
    target = torch.randn(2, aggregator.descriptor_dim, *aggregator.grid, generator=torch.Generator().manual_seed(1))
    grads = {}
    for _ in range(steps):
        optimizer.zero_grad()
        loss = (aggregator(*maps) - target).square().mean()
        loss.backward()
        extractor = aggregator.extractors[3]
        grads = {n: getattr(extractor, n).weight.grad.abs().sum().item() for n in ("conv1", "conv2", "conv3")}
        optimizer.step()
    return grads


@pytest.mark.parametrize("kind", ["na", "cwa"])
def test_bottleneck_branch_is_alive(kind):
    """Only conv3 starts at zero: its gradient is non-zero at once, and after one optimiser step has moved it
    off zero, conv1 and conv2 receive non-zero gradients too. (On the very first backward conv1/conv2 grads are
    exactly zero by design: they flow through conv3's zero weights; that is what zero-last init means.)"""
    aggregator = build_aggregator(kind, EFFNET_CHANNELS).train()
    extractor = aggregator.extractors[3]
    assert extractor.conv3.weight.abs().sum() == 0
    assert extractor.conv1.weight.abs().sum() > 0 and extractor.conv2.weight.abs().sum() > 0
    optimizer = torch.optim.SGD(aggregator.parameters(), lr=0.1)
    first = _train_steps(aggregator, 1, optimizer)
    assert first["conv3"] > 0
    assert first["conv1"] == 0 and first["conv2"] == 0
    second = _train_steps(aggregator, 1, optimizer)
    assert second["conv1"] > 0 and second["conv2"] > 0 and second["conv3"] > 0
    assert extractor.conv1.weight.grad.count_nonzero() > 0.5 * extractor.conv1.weight.numel()


def test_paper_all_zero_init_would_keep_the_branch_dead():
    """The contrast that justifies our init: the paper code zeroes conv1..3 (method-spec §2); then no step of
    Adam with L2 weight decay ever moves them."""
    aggregator = build_aggregator("cwa", EFFNET_CHANNELS).train()
    with torch.no_grad():
        for extractor in aggregator.extractors:
            for conv in (extractor.conv1, extractor.conv2, extractor.conv3):
                conv.weight.zero_()
    optimizer = torch.optim.Adam(aggregator.parameters(), lr=1e-3, weight_decay=5e-4)
    grads = _train_steps(aggregator, 3, optimizer)
    assert grads == {"conv1": 0.0, "conv2": 0.0, "conv3": 0.0}
    assert all(e.conv1.weight.abs().sum() == 0 for e in aggregator.extractors)


def test_parameter_counts_match_the_paper_for_sd15_layers():
    """Paper: VA 2.53M, NA 13.28M, CWA 13.29M trainable (method-spec §2 derives 13,285,140 for CWA)."""
    counts = parameter_counts(SD15_CHANNELS, descriptor_dim=16)
    assert counts == {"va": 2_534_400, "na": 13_278_720, "cwa": 13_285_140}


def test_parameter_counts_effnet_lite0():
    # VA: Σ 9·16·C; NA adds per layer C·C/2 + C/2·16·9 + 16·16; CWA adds Linear(64 → 4).
    va = sum(9 * 16 * c for c in EFFNET_CHANNELS)
    na = va + sum(c * (c // 2) + (c // 2) * 16 * 9 + 256 for c in EFFNET_CHANNELS)
    assert parameter_counts(EFFNET_CHANNELS) == {"va": va, "na": na, "cwa": na + 64 * 4 + 4}
    assert (va, na) == (71_424, 166_720)


def test_params_cli(capsys):
    from service.cli import main

    assert main(["params", "--backbone", "effnet-lite0"]) == 0
    out = capsys.readouterr().out
    assert "cwa" in out and "166,980" in out and "71,424" in out


def test_tail_aggregator_starts_as_the_backbones_own_layer_and_trains(get_backbone, tmp_path):
    from export_helpers import OrtChain, assert_close

    from model_export.checkpoint import checkpoint_config, load_checkpoint, save_checkpoint
    from model_export.export import export_model

    backbone = get_backbone("effnet-lite0")
    image = torch.randn(2, 3, 224, 224, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        maps = backbone(image)
    tail = build_aggregator("tail", backbone.layer_channels, grid=14, descriptor_dim=112)
    assert tail.descriptor_dim == 112 and count_parameters(tail) > 0
    with torch.no_grad():
        assert torch.allclose(tail(*maps), maps[2], atol=1e-5)  # blocks 5-10 on the stride-8 map = stride-16 layer
    # training moves the weights, batch norm keeps its running statistics, the frozen backbone is untouched
    tail.train()
    norms = [m for m in tail.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
    assert norms and not any(m.training for m in norms)
    running = norms[0].running_mean.clone()
    optimiser = torch.optim.SGD(tail.parameters(), lr=0.1)
    tail(*maps).mean().backward()
    optimiser.step()
    assert torch.equal(norms[0].running_mean, running)
    with torch.no_grad():
        moved = tail.eval()(*maps)
        assert not torch.allclose(moved, maps[2], atol=1e-3)
        assert torch.equal(backbone(image)[2], maps[2])
    # a checkpoint rebuilds it, and its ONNX export reads only the stride-8 map and matches torch
    save_checkpoint(tmp_path / "tail.pt", tail, checkpoint_config(backbone, tail))
    loaded, _ = load_checkpoint(tmp_path / "tail.pt")
    with torch.no_grad():
        assert torch.allclose(loaded(*maps), moved, atol=1e-6)
    out = export_model("effnet-lite0", "tail", tmp_path / "model", weights=tmp_path / "tail.pt", backbone=backbone)
    chain = OrtChain(out)
    assert [i.name for i in chain.sessions[-1].get_inputs()] == ["feat1"]
    assert_close(chain.run(image.numpy())["descriptors"], moved.numpy(), rel=1e-4, what="tail ONNX")
    with pytest.raises(ValueError, match="descriptor_dim"):
        build_aggregator("tail", backbone.layer_channels, descriptor_dim=16)
    with pytest.raises(ValueError, match="not the output of block"):
        build_aggregator("tail", backbone.layer_channels, descriptor_dim=None, input_layer=0)


@pytest.mark.parametrize("kind", ["va", "na", "cwa"])
def test_a_layer_subset_reads_only_its_layers(kind):
    full = build_aggregator(kind, EFFNET_CHANNELS, grid=14, descriptor_dim=16)
    assert "layers" not in full.constructor_args  # all layers: the same args (and manifests) as before
    subset = build_aggregator(kind, EFFNET_CHANNELS, grid=14, descriptor_dim=16, layers=[2, 0, 1])
    assert subset.layers == [0, 1, 2] and subset.constructor_args["layers"] == [0, 1, 2]
    assert len(direct_convs(subset)) == 3 and count_parameters(subset) < count_parameters(full)
    maps = _maps()
    changed = list(maps)
    changed[3] = torch.randn_like(maps[3])
    with torch.no_grad():
        out = subset(*maps)
        assert out.shape == (3, 16, 14, 14) and torch.equal(out, subset(*changed))
        assert not torch.equal(full(*maps), full(*changed))  # the full one does read the stride-32 layer
        rebuilt = build_aggregator(kind, seed=None, **subset.constructor_args)
        rebuilt.load_state_dict(subset.state_dict())
        assert torch.equal(rebuilt(*maps), out)
    for bad in ([], [0, 0], [4], [-1]):
        with pytest.raises(ValueError, match="layers must be"):
            build_aggregator(kind, EFFNET_CHANNELS, layers=bad)


def test_start_as_projection_on_a_layer_subset():
    basis = torch.linalg.qr(torch.randn(112, 112, generator=torch.Generator().manual_seed(2)))[0]
    aggregator = build_aggregator("va", EFFNET_CHANNELS, grid=14, descriptor_dim=112, layers=[1, 2])
    start_as_projection(aggregator, 2, basis)
    maps = _maps()
    with torch.no_grad():
        assert torch.allclose(aggregator(*maps), torch.einsum("dc,bchw->bdhw", basis, maps[2]), atol=1e-4)
    with pytest.raises(ValueError, match="does not read backbone layer 3"):
        start_as_projection(aggregator, 3, basis)
