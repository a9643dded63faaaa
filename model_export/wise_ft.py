"""Weight-space ensembling of a fine-tuned aggregator with its initialisation (WiSE-FT).

Wortsman et al., "Robust fine-tuning of zero-shot models" (CVPR 2022): fine-tuning a robust pretrained model
on a narrow distribution raises accuracy there and can lower it under distribution shift; the weights
``(1 − α) · θ_init + α · θ_tuned`` often keep most of the in-distribution gain and recover the robustness.
Our case fits: a VA trained on synthetic renders from the untrained features (identity init, ``--init``) wins
on synthetic validation and not on real photographs. The paper's recommended α = 0.5 is the default here, fixed
before looking at any real image; ``--alphas`` only prints synthetic-validation numbers for a grid.

``--concat`` builds the output-space ensemble instead: one VA whose descriptor is the initialisation's and the
fine-tuned model's stacked (twice the dimension; its cosine is the mean of the two models' cosines).

``--soup runs/OTHER`` averages two fine-tuned runs of the same initialisation instead (a uniform "model soup",
Wortsman et al., ICML 2022: ``best.pt`` of both, α = 0.5), which evens out what one run to the next varies.

Usage:
    python -m model_export.wise_ft runs/NAME --soup runs/OTHER --export models/OUT
    python -m model_export.wise_ft runs/NAME [--alpha 0.5] [--alphas 0 0.25 0.5 0.75 1] [--export models/OUT]
    python -m model_export.wise_ft runs/NAME --concat --export models/OUT

``runs/NAME`` is a ``posebank train --init ...`` run: ``epoch_000.pt`` (the initialisation) and ``best.pt``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from model_export.checkpoint import (
    checkpoint_config,
    concatenate_va_checkpoints,
    interpolate_checkpoints,
    save_checkpoint,
)


def validation_metrics(run: Path, models: list[tuple[str, object]]) -> list[dict]:
    """Synthetic-validation retrieval metrics of each (label, aggregator)."""
    from model_export.data import load_split
    from model_export.train import evaluate

    log = json.loads((run / "train_log.json").read_text())
    data_dir = Path(log["settings"]["data_dir"])
    layers = len(json.loads((data_dir / "meta.json").read_text())["layer_shapes"])
    split = load_split(data_dir, "val", layers)
    rows = []
    for label, aggregator in models:
        metrics = evaluate(aggregator, split, log["settings"]["batch_size"], log["settings"]["temperature"])
        rows.append({"model": label, **metrics})
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path, help="a posebank train run folder trained with --init")
    parser.add_argument("--alpha", type=float, default=0.5, help="weight of the fine-tuned model (WiSE-FT: 0.5)")
    parser.add_argument("--alphas", type=float, nargs="*", default=[],
                        help="print synthetic-validation metrics for these alphas")
    parser.add_argument("--concat", action="store_true",
                        help="export the stacked (init, fine-tuned) descriptors instead of the alpha interpolation")
    parser.add_argument("--soup", type=Path, default=None,
                        help="another fine-tuned run of the same init: interpolate the two best.pt instead")
    parser.add_argument("--export", type=Path, default=None, help="export the alpha model (ONNX + manifest) here")
    args = parser.parse_args()
    members = [args.run / "epoch_000.pt", args.run / "best.pt"]
    if args.soup:
        members = [args.run / "best.pt", args.soup / "best.pt"]
    models: list[tuple[str, object]] = [(f"alpha {alpha:g}", interpolate_checkpoints(members[0], members[1], alpha)[0])
                                        for alpha in args.alphas]
    if args.concat:
        models.append(("concat", concatenate_va_checkpoints(members)[0]))
    if models:
        print("| model | val loss | val Acc15 (%) | val pose Acc15 (%) | val class acc (%) |")
        print("|---|---|---|---|---|")
        for row in validation_metrics(args.run, models):
            print(f"| {row['model']} | {row['loss']:.4f} | {100 * row['acc15']:.1f} | {100 * row['pose_acc15']:.1f} "
                  f"| {100 * row['object_acc']:.1f} |")
    if args.export:
        from model_export.backbones import build_backbone
        from model_export.export import export_model

        members = [str(m) for m in members]
        extra: dict[str, Any]
        if args.concat:
            aggregator, config = concatenate_va_checkpoints(members)
            name, extra = "concat.pt", {"concatenated": members}
        else:
            aggregator, config = interpolate_checkpoints(members[0], members[1], args.alpha)
            kind = "soup" if args.soup else "wise"
            name = f"{kind}_{args.soup.name}_{args.alpha:g}.pt" if args.soup else f"wise_{args.alpha:g}.pt"
            extra = {kind: {"alpha": args.alpha, "start": members[0], "end": members[1]}}
        backbone = build_backbone(config["backbone"])
        weights = save_checkpoint(args.run / name, aggregator, checkpoint_config(backbone, aggregator), extra=extra)
        export_model(config["backbone"], config["aggregator"], args.export, weights=weights,
                     descriptor_dim=aggregator.descriptor_dim, backbone=backbone, name=args.export.name)
        print(f"wrote {weights} and exported {args.export}")


if __name__ == "__main__":
    main()
