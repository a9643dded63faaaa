"""``posebank export``: a frozen backbone + an aggregator → a model directory of two chained ONNX graphs.

Layout of ``models/<name>/``::

    backbone.onnx      input "image" (B, 3, S, S) float32 → outputs "feat0" .. "feat{L-1}"
    [backbone.onnx.data  external tensors, only for graphs over ~1.8 GB (sd15)]
    aggregator.onnx    inputs "feat0" .. (those it uses) → output "descriptors" (B, D, H, W)
    manifest.json      see docs/architecture.md; "graphs" lists the chain in order

Why two graphs: the frozen backbone file is a pure function of (backbone, input size, the layers the
aggregator reads, opset, torch version), so it stays byte-identical across retrainings and git stores it
once; only the small aggregator changes. Outputs no aggregator input reads are pruned with the nodes that
only they need (the 'none' aggregator skips the stride-32 stages).
The serving engine runs the chain with ONNX Runtime alone, feeding each graph's inputs by name from the
previous graphs' outputs. The image normalisation is NOT in the graph: the manifest gives mean/std.
"""

from __future__ import annotations

import argparse
import contextlib
import datetime as _dt
import json
import logging
import sys
import tempfile
import warnings
from pathlib import Path
from typing import Any

import torch
from torch import nn

from model_export.aggregators import AGGREGATORS, build_aggregator, default_layer_for_none
from model_export.backbones import BACKBONES, Backbone, build_backbone
from service.inference.onnx_model import describe_model_dir, hash_files

log = logging.getLogger(__name__)

MANIFEST_FORMAT_VERSION = 1
OPSET = 17
INPUT_NAME = "image"
OUTPUT_NAME = "descriptors"
BACKBONE_FILE = "backbone.onnx"
AGGREGATOR_FILE = "aggregator.onnx"
# Protobuf cannot serialise a message over 2 GiB; keep a margin for the graph itself.
EXTERNAL_DATA_THRESHOLD_BYTES = 1_800_000_000


def feature_names(count: int) -> list[str]:
    """The chain's intermediate tensor names: feat0 .. feat{count-1}."""
    return [f"feat{i}" for i in range(count)]


class _BackboneGraph(nn.Module):
    """Tuple-returning wrapper so the exporter names each map."""

    def __init__(self, backbone: Backbone):
        super().__init__()
        self.backbone = backbone

    def forward(self, image):
        return tuple(self.backbone(image))


def _parameter_bytes(module: nn.Module) -> int:
    return sum(t.numel() * t.element_size() for t in list(module.parameters()) + list(module.buffers()))


def _export_graph(module: nn.Module, args: tuple, out_path: Path, input_names: list[str], output_names: list[str],
                  opset: int, external_data: bool) -> list[str]:
    """torch → ONNX (TorchScript exporter, eval mode, dynamic batch axis). Returns the external data file
    names written next to out_path (empty when the graph is self-contained)."""
    import onnx

    dynamic_axes = {name: {0: "batch"} for name in input_names + output_names}
    with tempfile.TemporaryDirectory(dir=out_path.parent, prefix=".export-") as tmp:
        tmp_path = Path(tmp) / out_path.name
        with torch.no_grad(), warnings.catch_warnings():
            # Shape checks in our forwards become trace-time constants (intended: sizes are fixed per model),
            # and the TorchScript exporter is deprecated but is the one that needs no onnxscript.
            warnings.simplefilter("ignore", torch.jit.TracerWarning)
            warnings.simplefilter("ignore", DeprecationWarning)
            warnings.filterwarnings("ignore", message=".*legacy TorchScript-based ONNX export.*")
            warnings.filterwarnings("ignore", message="Constant folding - Only steps=1")  # harmless, see ORT
            torch.onnx.export(module, args, str(tmp_path), input_names=input_names, output_names=output_names,
                              dynamic_axes=dynamic_axes, opset_version=opset, do_constant_folding=True,
                              dynamo=False, training=torch.onnx.TrainingMode.EVAL)
        # Re-save through onnx: one predictable layout whatever the exporter chose for big graphs.
        model = onnx.load(str(tmp_path), load_external_data=True)
        model.doc_string = ""
        for stale in out_path.parent.glob(out_path.name + ".data"):
            stale.unlink()
        if external_data:
            data_name = out_path.name + ".data"
            onnx.save_model(model, str(out_path), save_as_external_data=True, all_tensors_to_one_file=True,
                            location=data_name, size_threshold=1024)
            return [data_name]
        onnx.save_model(model, str(out_path))
        return []


def _prune_backbone(path: Path, keep: list[str]) -> None:
    """Drop the backbone outputs the aggregator never reads, and every node only they needed.

    The 'none' aggregator reads one stride-16 map; without this the stride-32 stages would still run on
    every image (measured on effnet-lite0: docs/results.md)."""
    import onnx
    from onnx.utils import Extractor

    model = onnx.load(str(path))
    if [o.name for o in model.graph.output] == keep:
        return
    inputs = [i.name for i in model.graph.input if i.name not in {t.name for t in model.graph.initializer}]
    pruned = Extractor(model).extract_model(inputs, keep)
    pruned.doc_string, pruned.producer_name = model.doc_string, model.producer_name
    pruned.ir_version, pruned.producer_version = model.ir_version, model.producer_version
    del pruned.opset_import[:]
    pruned.opset_import.extend(model.opset_import)
    onnx.checker.check_model(pruned)
    onnx.save_model(pruned, str(path))


def _graph_io(path: Path) -> dict:
    import onnx

    model = onnx.load(str(path), load_external_data=False)
    initializers = {t.name for t in model.graph.initializer}
    return {"file": path.name, "inputs": [i.name for i in model.graph.input if i.name not in initializers],
            "outputs": [o.name for o in model.graph.output]}


def _versions() -> dict:
    import onnx

    import service

    versions = {"torch": torch.__version__, "onnx": onnx.__version__, "posebank": service.__version__}
    for module_name in ("onnxruntime", "diffusers", "transformers", "efficientnet_lite_pytorch"):
        with contextlib.suppress(ImportError, AttributeError):
            versions[module_name] = __import__(module_name).__version__
    return versions


def export_model(backbone_name: str, aggregator_kind: str, out_dir: str | Path, weights: str | Path | None = None,
                 input_size: int | None = None, grid: int | None = None, descriptor_dim: int = 16, seed: int = 0,
                 weights_dir: str | Path | None = None, layer: int | None = None, context_hidden: int = 0,
                 name: str | None = None, opset: int = OPSET, external_data: bool | None = None,
                 backbone: Backbone | None = None) -> Path:
    """Export backbone + aggregator into ``out_dir`` (created; existing model files replaced). Returns out_dir.

    weights: an aggregator checkpoint (:mod:`model_export.checkpoint`); its config overrides aggregator kind,
    grid, descriptor_dim and must agree with backbone_name and input_size. Without it the aggregator is the
    seeded initialisation and the manifest says ``"trained": false``.
    grid: descriptor grid side (default 14 at 224 px, i.e. input_size / 16). layer: the 'none' aggregator's
    backbone layer (default the last stride-16 layer). external_data: None = only for graphs over ~1.8 GB.
    backbone: an already built backbone to reuse (must match backbone_name / input_size).
    """
    out_dir = Path(out_dir)
    training_info = None
    if weights is not None:
        from model_export.checkpoint import load_checkpoint, read_checkpoint

        aggregator, config = load_checkpoint(weights)
        training_info = read_checkpoint(weights).get("extra") or None
        if config["backbone"] != backbone_name:
            raise ValueError(f"checkpoint {str(weights)!r} was trained on backbone {config['backbone']!r}, "
                             f"not {backbone_name!r}")
        if input_size is not None and int(input_size) != int(config["input_size"]):
            raise ValueError(f"checkpoint was trained at input_size {config['input_size']}, not {input_size}")
        if aggregator_kind != config["aggregator"]:
            raise ValueError(f"checkpoint holds a {config['aggregator']!r} aggregator, not {aggregator_kind!r}")
        input_size = int(config["input_size"])
    if backbone is None:
        backbone = build_backbone(backbone_name, input_size=input_size, weights_dir=weights_dir)
    elif backbone.name != backbone_name or (input_size and backbone.input_size != int(input_size)):
        raise ValueError(f"the given backbone is {backbone.name}@{backbone.input_size}, "
                         f"not {backbone_name}@{input_size}")
    size = backbone.input_size
    if weights is None:
        grid = int(grid or max(1, round(size / 16)))
        extra_args: dict[str, Any] = {}
        if aggregator_kind == "none":
            extra_args["layer"] = default_layer_for_none(backbone.layer_strides) if layer is None else layer
        elif aggregator_kind == "cwa":
            extra_args["context_hidden"] = context_hidden
        elif aggregator_kind == "tail":
            descriptor_dim = None  # type: ignore[assignment]  # the blocks' own output channels
        aggregator = build_aggregator(aggregator_kind, backbone.layer_channels, grid=grid,
                                      descriptor_dim=descriptor_dim, seed=seed, **extra_args)
    if list(aggregator.layer_channels) != list(backbone.layer_channels):
        raise ValueError(f"aggregator expects layer channels {aggregator.layer_channels}, backbone "
                         f"{backbone_name} gives {backbone.layer_channels}")
    aggregator.eval()
    backbone.eval()

    out_dir.mkdir(parents=True, exist_ok=True)
    names = feature_names(len(backbone.layer_channels))
    example = torch.zeros(1, 3, size, size)
    with torch.no_grad():
        example_maps = tuple(backbone(example))
    use_external = (_parameter_bytes(backbone) > EXTERNAL_DATA_THRESHOLD_BYTES) if external_data is None \
        else bool(external_data)
    backbone_data = _export_graph(_BackboneGraph(backbone), (example,), out_dir / BACKBONE_FILE, [INPUT_NAME],
                                  names, opset, use_external)
    aggregator_data = _export_graph(aggregator, example_maps, out_dir / AGGREGATOR_FILE, names, [OUTPUT_NAME],
                                    opset, external_data=False)
    used = _graph_io(out_dir / AGGREGATOR_FILE)["inputs"]
    if not use_external:
        _prune_backbone(out_dir / BACKBONE_FILE, [n for n in names if n in used])
    hashed = [out_dir / BACKBONE_FILE] + [out_dir / n for n in backbone_data] + \
             [out_dir / AGGREGATOR_FILE] + [out_dir / n for n in aggregator_data]
    graph_io = [_graph_io(out_dir / BACKBONE_FILE), _graph_io(out_dir / AGGREGATOR_FILE)]
    graph_io[0]["external_data"] = backbone_data
    graph_io[1]["external_data"] = aggregator_data
    grid_hw = list(aggregator.grid)
    manifest: dict[str, Any] = {
        "format_version": MANIFEST_FORMAT_VERSION,
        "name": name or out_dir.name,
        "graphs": [BACKBONE_FILE, AGGREGATOR_FILE],
        "graph_io": graph_io,
        "files": [p.name for p in hashed],
        "input_name": INPUT_NAME, "output_name": OUTPUT_NAME,
        "input_size": size,
        "normalization": backbone.normalization,
        "grid": grid_hw, "descriptor_dim": aggregator.descriptor_dim,
        "backbone": backbone.name,
        "backbone_layers": {"channels": backbone.layer_channels, "strides": backbone.layer_strides},
        "aggregator": aggregator.kind,
        "aggregator_args": aggregator.constructor_args,
        "trained": weights is not None,
        "seed": None if weights is not None else seed,
        "hash": hash_files(hashed),
        "backbone_hash": hash_files(hashed[: 1 + len(backbone_data)]),
        "opset": opset,
        "versions": _versions(),
        "created": _dt.datetime.now(_dt.UTC).replace(microsecond=0).isoformat(),
    }
    if training_info:
        manifest["training"] = training_info
    tmp_manifest = out_dir / "manifest.json.tmp"
    tmp_manifest.write_text(json.dumps(manifest, indent=2) + "\n")
    tmp_manifest.replace(out_dir / "manifest.json")
    log.info("exported %s (%s + %s) to %s, hash %s", manifest["name"], backbone.name, aggregator.kind, out_dir,
             manifest["hash"][:12])
    return out_dir


# --------------------------------------------------------------------------------------------------- CLI
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--backbone", default="effnet-lite0", choices=BACKBONES)
    parser.add_argument("--aggregator", default="cwa", choices=AGGREGATORS)
    parser.add_argument("--weights", type=Path, default=None, help="aggregator checkpoint (default: seeded init)")
    parser.add_argument("--out", type=Path, required=True, help="model directory to write, e.g. models/NAME")
    parser.add_argument("--input-size", type=int, default=None, help="square input side (default per backbone)")
    parser.add_argument("--grid", type=int, default=None, help="descriptor grid side (default input_size/16)")
    parser.add_argument("--dim", type=int, default=16, help="descriptor channels D (not for --aggregator none)")
    parser.add_argument("--layer", type=int, default=None, help="backbone layer for --aggregator none")
    parser.add_argument("--context-hidden", type=int, default=0, help="hidden width of the CWA weighting MLP")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--weights-dir", type=Path, default=None, help="local weights folder for sd15 / dinov2")
    parser.add_argument("--name", default=None, help="manifest name (default: the output folder's name)")
    parser.add_argument("--opset", type=int, default=OPSET)


def main(args: argparse.Namespace) -> int:
    try:
        out = export_model(args.backbone, args.aggregator, args.out, weights=args.weights,
                           input_size=args.input_size, grid=args.grid, descriptor_dim=args.dim, seed=args.seed,
                           weights_dir=args.weights_dir, layer=args.layer, context_hidden=args.context_hidden,
                           name=args.name, opset=args.opset)
    except (FileNotFoundError, ValueError) as exc:
        print(f"posebank export: {exc}", file=sys.stderr)
        return 2
    print(describe_model_dir(out))
    return 0

