"""A PCA-initialised VA, NA or CWA: project the backbone's stride-16 layer onto its top-D directions.

Fitted on the cached backbone features of the synthetic training renders (``posebank train`` builds the
cache; never real or evaluation images). The directions are the eigenvectors of the uncentred second
moment of the per-location features (112-d for effnet-lite0), which best preserve the dot products (and so
the cosines) that matching uses. The stride-16 layer's direct 3×3 conv (VA: its projection; NA/CWA: its shortcut) gets them
as its centre tap; the other layers start at zero (``start_as_projection``). Usage:
    python -m model_export.pca_init --data cache/data-XXXX --dim 32 --out runs/pca/pca32.pt [--export models/NAME]
        [--aggregator va|na|cwa] [--grid 14|28] [--layers 0,1,2]
The backbone, and by default the grid, are the ones the cache was built with (its ``meta.json``).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from model_export.aggregators import build_aggregator, start_as_projection
from model_export.backbones import build_backbone
from model_export.checkpoint import checkpoint_config, save_checkpoint
from model_export.export import export_model
from model_export.train import parse_layers

STRIDE16_LAYER = 2


def principal_directions(features: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, C, H, W) features → eigenvalues (C,) descending and eigenvectors (C, C) as columns."""
    vectors = features.transpose(0, 2, 3, 1).reshape(-1, features.shape[1]).astype(np.float64)
    values, vecs = np.linalg.eigh(vectors.T @ vectors / len(vectors))
    return values[::-1], vecs[:, ::-1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, required=True, help="a feature cache folder made by posebank train")
    parser.add_argument("--dim", type=int, default=32)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--export", type=Path, default=None)
    parser.add_argument("--aggregator", choices=("va", "na", "cwa"), default="va",
                        help="the aggregator to initialise (NA/CWA: their shortcuts; their branches start at zero)")
    parser.add_argument("--grid", type=int, default=None,
                        help="descriptor grid side (default: the cache's; the directions do not depend on it)")
    parser.add_argument("--layers", type=parse_layers, default=None, metavar="L[,L...]",
                        help="backbone layers the aggregator reads (default all; must include 2), as train --layers")
    args = parser.parse_args()
    templates = np.load(args.data / f"train_template_l{STRIDE16_LAYER}.npy", mmap_mode="r")[::2]
    queries = np.load(args.data / f"train_query_l{STRIDE16_LAYER}.npy", mmap_mode="r")[::2]
    values, vecs = principal_directions(np.concatenate([templates, queries]).astype(np.float32))
    energy = float(values[: args.dim].sum() / values.sum())
    meta = json.loads((args.data / "meta.json").read_text())
    backbone_name = meta["backbone"]
    backbone = build_backbone(backbone_name)
    grid = meta["config"]["grid"] if args.grid is None else args.grid
    layers = {} if args.layers is None else {"layers": list(args.layers)}
    aggregator = build_aggregator(args.aggregator, backbone.layer_channels, grid=grid, descriptor_dim=args.dim, seed=0,
                                  **layers)
    start_as_projection(aggregator, STRIDE16_LAYER, torch.from_numpy(np.ascontiguousarray(vecs[:, : args.dim].T)))
    extra = {"init": f"PCA of the stride-16 layer, top {args.dim} directions ({energy:.1%} of the second moment), "
                     f"from {args.data.name} (synthetic training renders)"}
    save_checkpoint(args.out, aggregator, checkpoint_config(backbone, aggregator), extra=extra)
    print(f"wrote {args.out}: {extra['init']}")
    if args.export:
        export_model(backbone_name, args.aggregator, args.export, weights=args.out, descriptor_dim=args.dim,
                     backbone=backbone, name=args.export.name)
        print(f"exported {args.export}")


if __name__ == "__main__":
    main()
