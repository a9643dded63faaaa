"""Trainable aggregators: a list of backbone maps → one local descriptor map (B, D, H, W).

Every aggregator first resizes each input layer bilinearly (align_corners=False) to the grid (H, W), then:

- ``va`` (vanilla aggregation, paper Arch. a): a 3×3 conv C_l→D per layer, summed.
- ``na`` (nonlinear aggregation, Arch. b): per layer a bottleneck 1×1 C→C/2, ReLU, 3×3 →D, ReLU, 1×1 D→D
  plus a projection shortcut 3×3 C→D, summed over layers. Only the LAST 1×1 of the bottleneck is zero-
  initialised (ControlNet-style, as the paper text says). The paper's code zeroes all three convs, which
  leaves the branch dead forever (method-spec §2); we deliberately do not copy that.
- ``cwa`` (context-aware weighted aggregation, Arch. c): NA's extractors; each layer's D-map is average-
  pooled, the L vectors concatenated, an MLP gives L logits (Linear(L·D→L) with weight 0 and bias 1, as the
  paper code, so the weights start uniform), softmax over layers, per-image weighted sum.
- VA, NA and CWA read every backbone layer unless given ``layers`` (a subset, e.g. up to stride 16 so the
  exported backbone stops there).
- ``none``: no parameters; one backbone layer resized to the grid (the untrained baseline), D = its channels.
- ``tail``: the backbone's own later blocks on one cached layer, initialised with their pretrained weights and
  fine-tuned (:class:`BackboneTailAggregator`); D = the last block's channels.

Construct with :func:`build_aggregator`; ``aggregator.constructor_args`` holds every argument needed to
rebuild it (it goes into checkpoints and the model manifest).
"""

from __future__ import annotations

import copy
from typing import cast

import torch
import torch.nn.functional as F
from torch import nn

AGGREGATORS = ("va", "na", "cwa", "none", "tail")


def _resize(feature_map: torch.Tensor, grid: tuple[int, int]) -> torch.Tensor:
    """(B, C, h, w) → (B, C, H, W), bilinear, align_corners=False."""
    if tuple(feature_map.shape[-2:]) == tuple(grid):
        return feature_map
    return F.interpolate(feature_map, size=tuple(grid), mode="bilinear", align_corners=False)


class Aggregator(nn.Module):
    """Base: remembers its constructor arguments and checks the number and channels of input layers."""

    kind: str

    def __init__(self, layer_channels: list[int], grid: tuple[int, int] | list[int] | int, descriptor_dim: int):
        super().__init__()
        shape = (grid, grid) if isinstance(grid, int) else tuple(int(g) for g in grid)
        if len(shape) != 2 or min(shape) <= 0:
            raise ValueError(f"grid must be one or two positive ints, got {grid}")
        if not layer_channels:
            raise ValueError("an aggregator needs at least one input layer")
        self.layer_channels = [int(c) for c in layer_channels]
        self.grid: tuple[int, int] = (shape[0], shape[1])
        self.descriptor_dim = int(descriptor_dim)

    @property
    def constructor_args(self) -> dict:
        """JSON-able keyword arguments of :func:`build_aggregator` that rebuild this module."""
        return {"layer_channels": list(self.layer_channels), "grid": list(self.grid),
                "descriptor_dim": self.descriptor_dim}

    def _check_inputs(self, maps) -> None:
        if len(maps) != len(self.layer_channels):
            raise ValueError(f"{self.kind}: expected {len(self.layer_channels)} layers, got {len(maps)}")
        for index, (feature_map, channels) in enumerate(zip(maps, self.layer_channels)):
            if feature_map.dim() != 4 or feature_map.shape[1] != channels:
                raise ValueError(f"{self.kind}: layer {index} should be (B, {channels}, h, w), "
                                 f"got {tuple(feature_map.shape)}")


def _read_layers(layer_channels: list[int], layers) -> list[int]:
    """The backbone layers an aggregator reads: ``None`` = all, else distinct in-range indices, ascending."""
    count = len(layer_channels)
    if layers is None:
        return list(range(count))
    chosen = sorted({int(i) for i in layers})
    if not chosen or len(chosen) != len(list(layers)) or chosen[0] < 0 or chosen[-1] >= count:
        raise ValueError(f"layers must be distinct indices into the backbone's {count} layers, got {list(layers)}")
    return chosen


class LayerSubsetAggregator(Aggregator):
    """Base of VA/NA/CWA: reads the backbone layers ``layers`` (default all), ignores the others.

    Unread layers are still passed in (the cache and the backbone graph give all of them), so export drops
    them from the aggregator graph's inputs and prunes the backbone after the last layer read; reading only
    up to stride 16 skips the backbone's stride-32 stage.
    """

    layers: list[int]

    def __init__(self, layer_channels, grid, descriptor_dim, layers=None):
        super().__init__(layer_channels, grid, descriptor_dim)
        self.layers = _read_layers(self.layer_channels, layers)

    @property
    def constructor_args(self) -> dict:
        args = super().constructor_args
        if len(self.layers) != len(self.layer_channels):  # all layers: the args (and manifests) as before
            args["layers"] = list(self.layers)
        return args

    def _read(self, maps) -> list[torch.Tensor]:
        self._check_inputs(maps)
        return [maps[i] for i in self.layers]


class VanillaAggregator(LayerSubsetAggregator):
    """Sum over the layers read of a 3×3 conv C_l → D (no bias, like the paper's convs). Output (B, D, H, W)."""

    kind = "va"

    def __init__(self, layer_channels, grid=14, descriptor_dim=16, layers=None):
        super().__init__(layer_channels, grid, descriptor_dim, layers)
        self.projections = nn.ModuleList(
            nn.Conv2d(self.layer_channels[i], self.descriptor_dim, 3, padding=1, bias=False) for i in self.layers)

    def forward(self, *maps: torch.Tensor) -> torch.Tensor:
        """maps: L tensors (B, C_l, h_l, w_l) → (B, D, H, W)."""
        out: torch.Tensor | None = None
        for feature_map, projection in zip(self._read(maps), self.projections):
            term = projection(_resize(feature_map, self.grid))
            out = term if out is None else out + term
        assert out is not None  # an aggregator reads at least one layer
        return out


class BottleneckExtractor(nn.Module):
    """One layer's extractor: conv3(relu(conv2(relu(conv1(x))))) + shortcut(x), all at the grid resolution.

    conv1 1×1 C→C/2, conv2 3×3 C/2→D, conv3 1×1 D→D (zero-initialised), shortcut 3×3 C→D; no biases
    (paper code). With conv3 = 0 the block starts as its shortcut, and conv1/conv2 start receiving gradient
    as soon as the first optimiser step moves conv3 off zero.
    """

    def __init__(self, in_channels: int, descriptor_dim: int):
        super().__init__()
        hidden = max(1, in_channels // 2)
        self.conv1 = nn.Conv2d(in_channels, hidden, 1, bias=False)
        self.conv2 = nn.Conv2d(hidden, descriptor_dim, 3, padding=1, bias=False)
        self.conv3 = nn.Conv2d(descriptor_dim, descriptor_dim, 1, bias=False)
        self.shortcut = nn.Conv2d(in_channels, descriptor_dim, 3, padding=1, bias=False)
        nn.init.zeros_(self.conv3.weight)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, C, H, W) → (B, D, H, W)."""
        branch = self.conv3(F.relu(self.conv2(F.relu(self.conv1(x)))))
        return branch + self.shortcut(x)


class NonlinearAggregator(LayerSubsetAggregator):
    """Sum over the layers read of a :class:`BottleneckExtractor`. Output (B, D, H, W)."""

    kind = "na"

    def __init__(self, layer_channels, grid=14, descriptor_dim=16, layers=None):
        super().__init__(layer_channels, grid, descriptor_dim, layers)
        self.extractors = nn.ModuleList(
            BottleneckExtractor(self.layer_channels[i], self.descriptor_dim) for i in self.layers)

    def layer_descriptors(self, maps) -> list[torch.Tensor]:
        """L maps → one extracted (B, D, H, W) map per layer read."""
        return [extractor(_resize(m, self.grid)) for m, extractor in zip(self._read(maps), self.extractors)]

    def forward(self, *maps: torch.Tensor) -> torch.Tensor:
        """maps: L tensors (B, C_l, h_l, w_l) → (B, D, H, W)."""
        extracted = self.layer_descriptors(maps)
        out = extracted[0]
        for term in extracted[1:]:
            out = out + term
        return out


class ContextWeightedAggregator(NonlinearAggregator):
    """NA extractors fused by per-image softmax weights from pooled context. Output (B, D, H, W).

    context_hidden=0: the paper's fusion, Linear(L·D → L) with weight 0, bias 1 (uniform weights at init).
    context_hidden>0: Linear(L·D → hidden), ReLU, Linear(hidden → L), the last one initialised the same way.
    """

    kind = "cwa"

    def __init__(self, layer_channels, grid=14, descriptor_dim=16, context_hidden: int = 0, layers=None):
        super().__init__(layer_channels, grid, descriptor_dim, layers)
        self.context_hidden = int(context_hidden)
        context_dim = len(self.layers) * self.descriptor_dim
        final = nn.Linear(self.context_hidden or context_dim, len(self.layers))
        nn.init.zeros_(final.weight)
        nn.init.ones_(final.bias)
        if self.context_hidden:
            self.context_mlp = nn.Sequential(nn.Linear(context_dim, self.context_hidden), nn.ReLU(), final)
        else:
            self.context_mlp = nn.Sequential(final)

    @property
    def constructor_args(self) -> dict:
        return {**super().constructor_args, "context_hidden": self.context_hidden}

    def _weights_from(self, extracted: list[torch.Tensor]) -> torch.Tensor:
        pooled = torch.cat([m.mean(dim=(2, 3)) for m in extracted], dim=1)  # (B, L·D)
        return torch.softmax(self.context_mlp(pooled), dim=1)  # (B, L)

    def layer_weights(self, *maps: torch.Tensor) -> torch.Tensor:
        """maps → (B, L) per-image fusion weights; each row sums to 1."""
        return self._weights_from(self.layer_descriptors(maps))

    def forward(self, *maps: torch.Tensor) -> torch.Tensor:
        """maps: L tensors (B, C_l, h_l, w_l) → (B, D, H, W) = Σ_l w_l(image) · extractor_l(map_l)."""
        extracted = self.layer_descriptors(maps)
        weights = self._weights_from(extracted)
        stacked = torch.stack(extracted, dim=1)  # (B, L, D, H, W)
        return (stacked * weights[:, :, None, None, None]).sum(dim=1)


class SingleLayerSelector(Aggregator):
    """No parameters: layer ``layer`` resized to the grid; D = its channel count. Output (B, C_layer, H, W)."""

    kind = "none"

    def __init__(self, layer_channels, grid=14, descriptor_dim=None, layer: int | None = None):
        if layer is None:
            raise ValueError("the 'none' aggregator needs layer=<index into the backbone's layers>")
        if not -len(layer_channels) <= layer < len(layer_channels):
            raise ValueError(f"layer {layer} out of range for {len(layer_channels)} backbone layers")
        layer = layer % len(layer_channels)
        channels = int(layer_channels[layer])
        if descriptor_dim not in (None, channels):
            raise ValueError(f"the 'none' aggregator's descriptor_dim is layer {layer}'s channel count {channels}, "
                             f"not {descriptor_dim}")
        super().__init__(layer_channels, grid, channels)
        self.layer = layer

    @property
    def constructor_args(self) -> dict:
        return {**super().constructor_args, "layer": self.layer}

    def forward(self, *maps: torch.Tensor) -> torch.Tensor:
        """maps: L tensors → (B, C_layer, H, W)."""
        self._check_inputs(maps)
        return _resize(maps[self.layer], self.grid)


class BackboneTailAggregator(Aggregator):
    """The backbone's own blocks ``first_block``..``last_block`` (inclusive), trainable, on one cached layer.

    Fine-tunes the end of a frozen backbone the way template-pose fine-tunes its whole backbone, while the
    feature cache and the engine stay as they are: the cached ``input_layer`` map (the output of block
    ``first_block − 1``) goes through copies of the pretrained blocks, so at the start the output is
    exactly the backbone's own later layer (for effnet-lite0, blocks 5-10 take the 40-ch stride-8 map to the
    112-ch stride-16 one: the untrained baseline's layer). Batch norm keeps its running statistics in
    training, as the frozen backbone does. Output (B, C_last, H, W), resized to the grid.
    """

    kind = "tail"

    def __init__(self, layer_channels, grid=14, descriptor_dim: int | None = None, backbone: str = "effnet-lite0",
                 input_layer: int = 1, first_block: int = 5, last_block: int = 10):
        from model_export.backbones import EfficientNetLiteBackbone, build_backbone

        source = build_backbone(backbone)
        if not isinstance(source, EfficientNetLiteBackbone):
            raise ValueError(f"a tail aggregator continues an EfficientNet-Lite backbone's blocks, not {backbone}")
        if not 0 <= input_layer < len(source.output_blocks) or source.output_blocks[input_layer] != first_block - 1:
            raise ValueError(f"layer {input_layer} of {backbone} is not the output of block {first_block - 1} "
                             f"(its layers end at blocks {source.output_blocks})")
        if not first_block <= last_block < len(source.blocks):
            raise ValueError(f"blocks {first_block}..{last_block} are not within {backbone}'s {len(source.blocks)}")
        blocks = copy.deepcopy(source.blocks[first_block:last_block + 1])
        channels = int(blocks[-1]._block_args.output_filters)
        if descriptor_dim is not None and int(descriptor_dim) != channels:
            raise ValueError(f"blocks {first_block}..{last_block} output {channels} channels; "
                             f"descriptor_dim {descriptor_dim} cannot differ (use --dim {channels})")
        super().__init__(layer_channels, grid, channels)
        self.backbone_name, self.input_layer = backbone, int(input_layer)
        self.first_block, self.last_block = int(first_block), int(last_block)
        self.blocks = blocks
        for parameter in self.blocks.parameters():
            parameter.requires_grad_(True)

    @property
    def constructor_args(self) -> dict:
        return {**super().constructor_args, "backbone": self.backbone_name, "input_layer": self.input_layer,
                "first_block": self.first_block, "last_block": self.last_block}

    def train(self, mode: bool = True):  # noqa: D401 - nn.Module API
        """Train the weights, but keep batch norm on its running statistics (the backbone's own)."""
        super().train(mode)
        for module in self.modules():
            if isinstance(module, nn.modules.batchnorm._BatchNorm):
                module.eval()
        return self

    def forward(self, *maps: torch.Tensor) -> torch.Tensor:
        """maps: L tensors → (B, C_last, H, W)."""
        self._check_inputs(maps)
        x = maps[self.input_layer]
        for block in self.blocks:
            x = block(x)
        return _resize(x, self.grid)


_KINDS = {"va": VanillaAggregator, "na": NonlinearAggregator, "cwa": ContextWeightedAggregator,
          "none": SingleLayerSelector, "tail": BackboneTailAggregator}


def default_layer_for_none(layer_strides: list[int]) -> int:
    """The 'none' baseline's default layer: the last stride-16 layer (112 ch in effnet-lite0, baseline-notes),
    else the layer whose stride is closest to 16."""
    candidates = [i for i, s in enumerate(layer_strides) if s == 16]
    if candidates:
        return candidates[-1]
    return min(range(len(layer_strides)), key=lambda i: (abs(layer_strides[i] - 16), -i))


def build_aggregator(kind: str, layer_channels: list[int], grid=14, descriptor_dim: int | None = 16,
                     seed: int | None = 0, **kwargs) -> Aggregator:
    """Build an aggregator from its constructor args (the manifest's ``aggregator_args``).

    kind: one of :data:`AGGREGATORS`. seed: initialise under ``torch.manual_seed(seed)`` (None: current RNG).
    kwargs: ``layers`` (va/na/cwa: backbone layers read, default all), ``context_hidden`` (cwa),
    ``layer`` (none, required).
    """
    if kind not in _KINDS:
        raise ValueError(f"unknown aggregator {kind!r}; choose one of {', '.join(AGGREGATORS)}")
    generator_state = torch.random.get_rng_state()
    try:
        if seed is not None:
            torch.manual_seed(int(seed))
        module: Aggregator
        if kind == "none":
            module = SingleLayerSelector(layer_channels, grid, descriptor_dim=None, **kwargs)
        elif kind == "tail":
            module = BackboneTailAggregator(layer_channels, grid, descriptor_dim=descriptor_dim, **kwargs)
        else:
            module = _KINDS[kind](layer_channels, grid, 16 if descriptor_dim is None else descriptor_dim, **kwargs)
    finally:
        if seed is not None:
            torch.random.set_rng_state(generator_state)  # do not disturb the caller's RNG stream
    return module.eval()


def direct_convs(aggregator: Aggregator) -> list[nn.Conv2d]:
    """Per layer read, the 3×3 conv that maps it straight to the descriptor: VA's projection, NA/CWA's shortcut."""
    if isinstance(aggregator, VanillaAggregator):
        return [cast(nn.Conv2d, conv) for conv in aggregator.projections]
    if isinstance(aggregator, NonlinearAggregator):
        return [cast(nn.Conv2d, extractor.shortcut) for extractor in aggregator.extractors]
    raise ValueError(f"a {aggregator.kind!r} aggregator has no per-layer convs")


@torch.no_grad()
def start_as_projection(aggregator: Aggregator, layer: int, basis: torch.Tensor) -> Aggregator:
    """Make a VA, NA or CWA start as ``basis`` (D, C_layer) applied to backbone layer ``layer``, in place.

    The layer's direct conv gets ``basis`` as its centre tap and every other layer's direct conv is zeroed.
    NA/CWA's bottleneck branches end in a zero conv, so they add nothing yet; CWA's uniform fusion weights
    scale the result by 1/L, which the cosine ignores. Training then starts from the untrained features (with
    an orthogonal D = C basis, exactly their cosines) and can reach every layer.
    """
    convs = direct_convs(aggregator)
    assert isinstance(aggregator, LayerSubsetAggregator)  # direct_convs refused any other kind
    if layer not in aggregator.layers:
        raise ValueError(f"the aggregator does not read backbone layer {layer} (it reads {aggregator.layers})")
    if tuple(basis.shape) != (aggregator.descriptor_dim, aggregator.layer_channels[layer]):
        raise ValueError(f"basis shape {tuple(basis.shape)} is not (descriptor_dim, channels of layer {layer}) = "
                         f"({aggregator.descriptor_dim}, {aggregator.layer_channels[layer]})")
    for conv in convs:
        conv.weight.zero_()
    target = convs[aggregator.layers.index(layer)]
    centre = target.kernel_size[0] // 2
    target.weight[:, :, centre, centre] = basis.to(target.weight.dtype)
    return aggregator


def count_parameters(module: nn.Module) -> int:
    """Number of trainable scalars."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad)
