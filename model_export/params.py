"""``posebank params``: trainable parameter counts of the VA / NA / CWA aggregators for one backbone.

The counts depend only on the backbone's layer channels, D and (for CWA) the context MLP, not on the grid;
``--grid`` is accepted so the printed configuration matches an export command line.
"""

from __future__ import annotations

import argparse

from model_export.aggregators import build_aggregator, count_parameters
from model_export.backbones import BACKBONES, build_backbone


def parameter_counts(layer_channels: list[int], descriptor_dim: int = 16, grid: int = 14,
                     context_hidden: int = 0) -> dict[str, int]:
    """{"va": n, "na": n, "cwa": n} trainable parameters for these backbone layer channels."""
    counts = {}
    for kind in ("va", "na", "cwa"):
        extra = {"context_hidden": context_hidden} if kind == "cwa" else {}
        counts[kind] = count_parameters(build_aggregator(kind, layer_channels, grid=grid,
                                                         descriptor_dim=descriptor_dim, seed=0, **extra))
    return counts


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--backbone", default="effnet-lite0", choices=BACKBONES)
    parser.add_argument("--input-size", type=int, default=None)
    parser.add_argument("--grid", type=int, default=14)
    parser.add_argument("--dim", type=int, default=16, help="descriptor channels D")
    parser.add_argument("--context-hidden", type=int, default=0, help="hidden width of the CWA weighting MLP")
    parser.add_argument("--weights-dir", default=None, help="local weights folder for sd15 / dinov2")


def main(args: argparse.Namespace) -> int:
    try:
        backbone = build_backbone(args.backbone, input_size=args.input_size, weights_dir=args.weights_dir)
    except (FileNotFoundError, ValueError) as exc:
        print(f"posebank params: {exc}")
        return 2
    counts = parameter_counts(backbone.layer_channels, args.dim, args.grid, args.context_hidden)
    frozen = sum(p.numel() for p in backbone.parameters())
    print(f"backbone {backbone.name} @ {backbone.input_size} px: {len(backbone.layer_channels)} layers, "
          f"channels {backbone.layer_channels}, {frozen:,} frozen parameters")
    print(f"grid {args.grid}x{args.grid}, D = {args.dim}")
    for kind, count in counts.items():
        print(f"  {kind:4s} {count:>12,d} trainable parameters")
    return 0
