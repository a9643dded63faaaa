"""``posebank train``: train an aggregator (VA / NA / CWA) on cached synthetic data (:mod:`model_export.data`).

Loss (method-spec §3): InfoNCE with temperature τ over in-batch pairs. For queries q_i and positive templates
t_j with grid masks M_j, ``S[i, j] = mean over M_j of cos(q_i(p), t_j(p))`` (no threshold in training),
logits ``S / τ`` with the positives on the diagonal. Adam with L2 weight decay and a linear warm-up, then a
constant rate (as the paper). Every epoch writes a checkpoint. Model selection uses the synthetic
validation objects only, never LM-O: the epoch with the lowest validation InfoNCE loss (held-out objects,
positives from their full template bank) becomes ``best.pt``; on a shared 2-core machine the retrieval
metrics below are too slow to run every epoch (``--eval-every`` turns them on). The best checkpoint, and the
untrained baselines (the 'none' single-layer features and the seeded initialisation), are then measured by
retrieval: ``acc15`` = fraction of validation queries whose best template over ALL validation objects'
templates, by the paper's thresholded score (0.2), is the right object within 15° (geodesic, in-plane
included). ``acc15`` is what compares trained models with each other and with the baselines.

The shipped default is made by ``scripts/build_default_model.sh``: ``python -m model_export.pca_init`` for an
identity start, then a VA on effnet-lite2's layers 0, 1, 2 with 120-d descriptors::

    posebank train --backbone effnet-lite2 --aggregator va --layers 0,1,2 --dim 120 \\
        --init runs/default-model/pca120-l012.pt --lr 1e-4 --epochs 6 --objects 64 --val-objects 4 \\
        --queries-per-object 40 --anchor-weight 10 --objects-per-batch 1 \\
        --out runs/default-model/train --export models/effnet-lite2-va

and ``posebank quantize models/effnet-lite2-va --out models/default`` (the script is the recipe; the argument
defaults here are not it). Training is seeded, but the float reduction order, hence the last bits of the
weights, depends on the thread count: pass the same ``--threads`` to reproduce a model bit for bit.
"""

from __future__ import annotations

import argparse
import copy
import json
import logging
import shutil
import sys
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from model_export.aggregators import build_aggregator, count_parameters, default_layer_for_none
from model_export.checkpoint import load_checkpoint, read_checkpoint, save_checkpoint
from model_export.data import (
    QUERY_APPEARANCES,
    QUERY_LIGHTS,
    DataConfig,
    Dataset,
    SplitArrays,
    build_dataset,
    load_dataset,
)

log = logging.getLogger(__name__)

TRAINABLE = ("va", "na", "cwa", "tail")
MATCH_THRESHOLD = 0.2  # the paper's test-time cosine threshold (method-spec §4); training uses none
SELECTION_METRIC = "loss"  # validation InfoNCE, lower is better
LOG_FORMAT_VERSION = 1


# ------------------------------------------------------------------------------------------------ scores
def _flat_normalised(descriptors: torch.Tensor) -> torch.Tensor:
    """(B, D, H, W) → (B, P, D) L2-normalised along D (eps 1e-6, as the paper's cosine)."""
    return F.normalize(descriptors.flatten(2), dim=1, eps=1e-6).transpose(1, 2)


def masked_similarity(query: torch.Tensor, template: torch.Tensor, template_mask: torch.Tensor) -> torch.Tensor:
    """S[i, j] = (1/|M_j|) Σ_{p∈M_j} cos(q_i(p), t_j(p)) for (B, D, H, W) queries / templates and (B, H, W)
    bool template masks. Returns (B_q, B_t)."""
    q = _flat_normalised(query)
    mask = template_mask.flatten(1).to(q.dtype)
    t = _flat_normalised(template) * mask[:, :, None]
    return torch.einsum("ipd,jpd->ij", q, t) / mask.sum(1).clamp(min=1.0)[None, :]


def info_nce(similarity: torch.Tensor, temperature: float = 0.1, targets: torch.Tensor | None = None) -> torch.Tensor:
    """Cross-entropy over rows of S/τ with the diagonal as positives, or with ``targets`` (rows of
    probabilities over the batch's templates) when given."""
    return F.cross_entropy(similarity / temperature, torch.arange(len(similarity)) if targets is None else targets)


def pose_soft_targets(query_R: np.ndarray, template_R: np.ndarray, objects: np.ndarray,
                      sigma_deg: float) -> torch.Tensor:
    """(B, B) target rows ∝ exp(−½ (d_ij / σ)²) over the batch's templates of the query's own object, d_ij the
    geodesic distance (deg) between query i's pose and template j's; template j is query j's positive, so both
    are of ``objects[j]``.

    With one object per batch, another query's positive can lie a few degrees from this query's pose; hard
    InfoNCE pushes it away like any far pose. Soft targets count it as nearly right, so scores fall off
    smoothly with pose distance, which is what the refinement between the best templates averages over."""
    distance = _geodesic_deg(query_R[:, None], template_R[None, :])
    weights = np.exp(-0.5 * (distance / sigma_deg) ** 2) * (objects[:, None] == objects[None, :])
    np.fill_diagonal(weights, np.maximum(np.diag(weights), 1e-12))  # the own positive always counts
    return torch.from_numpy(weights / weights.sum(axis=1, keepdims=True)).float()


def thresholded_scores(query: torch.Tensor, templates: torch.Tensor, masks: torch.Tensor,
                       threshold: float = MATCH_THRESHOLD, chunk: int = 8) -> torch.Tensor:
    """The paper's test score of every query against every template: mean over M_n of cos·[cos > thr].
    query (Nq, P, D), templates (M, P, D), both L2-normalised; masks (M, P) bool → (Nq, M)."""
    masks_f = masks.to(templates.dtype)
    counts = masks_f.sum(1).clamp(min=1.0)
    out = []
    for start in range(0, len(query), chunk):
        cos = torch.einsum("qpd,mpd->qmp", query[start : start + chunk], templates)
        kept = torch.where(cos > threshold, cos, torch.zeros((), dtype=cos.dtype)) * masks_f[None]
        out.append(kept.sum(-1) / counts[None])
    return torch.cat(out)


def _geodesic_deg(R_a: np.ndarray, R_b: np.ndarray) -> np.ndarray:
    from service.engine.geometry.rotations import geodesic_deg

    return geodesic_deg(R_a, R_b)


def retrieval_metrics(query_desc: torch.Tensor, template_desc: torch.Tensor, split: SplitArrays) -> dict:
    """Top-1 template retrieval on a split with a full template bank per object.

    acc15: right object AND within 15° (over all objects' templates: class and pose, as LM-O's metric);
    pose_acc15 / pose_acc30 / median_error_deg: within the query's own object's templates; oracle_acc15:
    queries whose nearest template is within 15° at all (the bank's ceiling)."""
    masks = torch.from_numpy(np.asarray(split.template_mask)).flatten(1)
    scores = thresholded_scores(query_desc, template_desc, masks)
    best = scores.argmax(1).numpy()
    own = torch.from_numpy(split.query_object[:, None] == split.template_object[None, :])
    best_own = torch.where(own, scores, torch.full_like(scores, -1e9)).argmax(1).numpy()
    error_any = _geodesic_deg(split.template_R[best], split.query_R)
    error_own = _geodesic_deg(split.template_R[best_own], split.query_R)
    right_object = split.template_object[best] == split.query_object
    return {
        "acc15": float(np.mean(right_object & (error_any <= 15.0))),
        "object_acc": float(np.mean(right_object)),
        "pose_acc15": float(np.mean(error_own <= 15.0)),
        "pose_acc30": float(np.mean(error_own <= 30.0)),
        "median_error_deg": float(np.median(error_own)),
        "oracle_acc15": float(np.mean(split.positive_error_deg <= 15.0)),
        "queries": int(len(split)),
        "templates": int(len(split.template_R)),
    }


# ------------------------------------------------------------------------------------------------ batches
def _maps(features: list[np.ndarray], index: np.ndarray) -> list[torch.Tensor]:
    return [torch.from_numpy(np.asarray(f[index], dtype=np.float32)) for f in features]


def embed(aggregator, features: list[np.ndarray], index: np.ndarray | None = None, batch_size: int = 256,
          ) -> torch.Tensor:
    """Aggregator descriptors (N, P, D), L2-normalised, of the cached feature rows ``index`` (all if None)."""
    count = len(features[0]) if index is None else len(index)
    rows = np.arange(count) if index is None else np.asarray(index)
    out = []
    with torch.no_grad():
        for start in range(0, count, batch_size):
            out.append(_flat_normalised(aggregator(*_maps(features, rows[start : start + batch_size]))))
    return torch.cat(out)


def anchor_distance(descriptors: torch.Tensor, reference: torch.Tensor) -> torch.Tensor:
    """Mean over images and locations of 1 − cos(descriptor, reference descriptor), both (B, D, H, W)."""
    return 1.0 - (_flat_normalised(descriptors) * _flat_normalised(reference)).sum(-1).mean()


def pair_loss(aggregator, split: SplitArrays, index: np.ndarray, temperature: float, reference=None,
              anchor_weight: float = 0.0, soft_positives_deg: float = 0.0) -> tuple[torch.Tensor, float]:
    """InfoNCE over the pairs ``index`` (one batch) and the in-batch top-1 accuracy.

    ``soft_positives_deg`` σ > 0 replaces the one-hot targets by ``pose_soft_targets`` with that σ.

    With a frozen ``reference`` aggregator, ``anchor_weight`` × ``anchor_distance`` to its descriptors is added:
    training may then move the descriptors only as far as the contrastive gain pays for (the synthetic renders
    teach pose cues real photographs lack, so unanchored training lost LM-O pose accuracy)."""
    templates = split.positive[index]
    maps = [torch.cat([q, t]) for q, t in zip(_maps(split.query_features, index),
                                               _maps(split.template_features, templates))]
    descriptors = aggregator(*maps)
    query, template = descriptors[: len(index)], descriptors[len(index):]
    similarity = masked_similarity(query, template, torch.from_numpy(np.asarray(split.template_mask[templates])))
    accuracy = float((similarity.argmax(1) == torch.arange(len(index))).float().mean())
    targets = None
    if soft_positives_deg > 0:
        targets = pose_soft_targets(split.query_R[index], split.template_R[templates], split.query_object[index],
                                    soft_positives_deg)
    loss = info_nce(similarity, temperature, targets)
    if reference is not None and anchor_weight > 0:
        with torch.no_grad():
            anchored = reference(*maps)
        loss = loss + anchor_weight * anchor_distance(descriptors, anchored)
    return loss, accuracy


def validation_loss(aggregator, split: SplitArrays, batch_size: int, temperature: float) -> float:
    """Mean InfoNCE over fixed consecutive batches of the validation pairs (positives from its full bank)."""
    losses = []
    with torch.no_grad():
        for start in range(0, len(split) - 1, batch_size):
            index = np.arange(start, min(start + batch_size, len(split)))
            if len(index) >= 2:
                losses.append(float(pair_loss(aggregator, split, index, temperature)[0]))
    return float(np.mean(losses)) if losses else float("nan")


def evaluate(aggregator, split: SplitArrays, batch_size: int, temperature: float, retrieval: bool = True) -> dict:
    """Validation loss (always) and, with ``retrieval``, the retrieval metrics over the full bank."""
    aggregator.eval()
    started = time.perf_counter()
    metrics = {"loss": validation_loss(aggregator, split, batch_size, temperature)}
    if retrieval:
        metrics.update(retrieval_metrics(embed(aggregator, split.query_features),
                                         embed(aggregator, split.template_features), split))
    metrics["time_s"] = round(time.perf_counter() - started, 2)
    return metrics


def epoch_batches(pair_objects: np.ndarray, batch_size: int, objects_per_batch: int,
                  generator: torch.Generator) -> list[np.ndarray]:
    """One epoch's batches of pair indices (each pair once).

    objects_per_batch 0: plain shuffled batches; with many objects the in-batch negatives are then nearly all
    other objects, which the frozen features already tell apart. objects_per_batch K: each batch is K
    groups of batch_size/K pairs of one object each, so most negatives are other poses of the same object,
    which is what the pose has to be read from.
    """
    order = torch.randperm(len(pair_objects), generator=generator).numpy()
    if objects_per_batch <= 0:
        batches = [order[i : i + batch_size] for i in range(0, len(order), batch_size)]
    else:
        group = max(1, batch_size // objects_per_batch)
        chunks = []
        for obj in np.unique(pair_objects):
            rows = order[pair_objects[order] == obj]
            chunks += [rows[i : i + group] for i in range(0, len(rows), group)]
        chunk_order = torch.randperm(len(chunks), generator=generator).numpy()
        chunks = [chunks[i] for i in chunk_order]
        batches = [np.concatenate(chunks[i : i + objects_per_batch]) for i in range(0, len(chunks), objects_per_batch)]
    return [b for b in batches if len(b) >= 2]  # a lone pair has no negative


def learning_rate(step: int, base: float, warmup_steps: int) -> float:
    """Linear warm-up from base/warmup to base over ``warmup_steps``, then constant (the paper's schedule)."""
    if warmup_steps <= 0:
        return base
    return base * min(1.0, (step + 1) / warmup_steps)


# ------------------------------------------------------------------------------------------------ training
def train(dataset: Dataset, kind: str, out_dir: Path, *, backbone_name: str, input_size: int, epochs: int,
          batch_size: int, lr: float, weight_decay: float, warmup_steps: int, temperature: float, seed: int,
          descriptor_dim: int = 16, context_hidden: int = 0, progress: bool = True, extra_info: dict | None = None,
          baselines: tuple[str, ...] = ("none", "init"), eval_every: int = 0, objects_per_batch: int = 0,
          init: Path | None = None, anchor_weight: float = 0.0, soft_positives_deg: float = 0.0,
          layers: tuple[int, ...] | None = None) -> dict:
    """Train one aggregator; writes ``epoch_XXX.pt``, ``best.pt`` and ``train_log.json`` under out_dir and
    returns the log dict.

    init: an aggregator checkpoint of the same kind and shape to start from (e.g. a PCA projection of the
    backbone's stride-16 layer, ``model_export/pca_init.py``); then the initialisation itself (epoch 0) competes in
    model selection, so training can only be kept when it lowers the synthetic validation loss.
    anchor_weight: weight of the distance to the initial aggregator's descriptors (``pair_loss``); 0 = none.
    soft_positives_deg: σ of the pose-soft training targets (``pose_soft_targets``); 0 = one-hot InfoNCE.
    Model selection still uses the one-hot validation InfoNCE alone, so runs stay comparable.
    layers: the backbone layers a VA/NA/CWA reads (default all); the cache keeps every layer either way.
    """
    from tqdm import tqdm

    if kind not in TRAINABLE:
        raise ValueError(f"trainable aggregators are {TRAINABLE}, not {kind!r}")
    out_dir.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(seed)
    np.random.seed(seed)
    train_split, val_split = dataset.train, dataset.val
    layer_channels = [int(s[0]) for s in dataset.meta["layer_shapes"]]
    grid = int(dataset.meta["config"]["grid"])
    extra_args: dict[str, Any] = {"context_hidden": context_hidden} if kind == "cwa" else {}
    if layers is not None:
        if kind == "tail":
            raise ValueError("--layers is for va/na/cwa; the tail reads one layer (--native-layers)")
        extra_args["layers"] = list(layers)
    aggregator = build_aggregator(kind, layer_channels, grid=grid, descriptor_dim=descriptor_dim, seed=seed,
                                  **extra_args)
    if init is not None:
        initial, _ = load_checkpoint(init)
        if initial.kind != kind or initial.constructor_args != aggregator.constructor_args:
            raise ValueError(f"--init {init} is a {initial.kind} {initial.constructor_args}, "
                             f"not a {kind} {aggregator.constructor_args}")
        aggregator.load_state_dict(initial.state_dict())
    config = {"backbone": backbone_name, "input_size": int(input_size), "aggregator": aggregator.kind,
              "aggregator_args": aggregator.constructor_args}
    settings = {"aggregator": kind, "epochs": epochs, "batch_size": batch_size, "lr": lr,
                "weight_decay": weight_decay, "warmup_steps": warmup_steps, "temperature": temperature,
                "seed": seed, "descriptor_dim": descriptor_dim, "context_hidden": context_hidden,
                "objects_per_batch": objects_per_batch, "init": str(init) if init else None,
                "anchor_weight": anchor_weight, "soft_positives_deg": soft_positives_deg,
                "layers": list(layers) if layers is not None else None,
                "trainable_parameters": count_parameters(aggregator), **(extra_info or {})}
    training_log: dict[str, Any] = {"format_version": LOG_FORMAT_VERSION, "settings": settings,
                    "data": {"train_pairs": len(train_split), "val_queries": len(val_split),
                             "val_templates": int(len(val_split.template_R)),
                             "train_objects": train_split.objects, "val_objects": val_split.objects},
                    "selection": "min val InfoNCE loss over epochs (synthetic validation objects only, never LM-O)",
                    "baselines": {}, "steps": [], "epochs": []}
    started = time.perf_counter()
    if "none" in baselines:
        none = build_aggregator("none", layer_channels, grid=grid, seed=None,
                                layer=default_layer_for_none(dataset.meta["layer_strides"]))
        training_log["baselines"]["none"] = evaluate(none, val_split, batch_size, temperature)
    if "init" in baselines:
        training_log["baselines"]["init"] = evaluate(aggregator, val_split, batch_size, temperature)
    else:  # the loss of the initialisation is cheap; keep it so every log shows where training started
        training_log["baselines"]["init"] = evaluate(aggregator, val_split, batch_size, temperature, retrieval=False)
    log.info("untrained on val: %s", training_log["baselines"])

    reference = None
    if anchor_weight > 0:
        reference = copy.deepcopy(aggregator).eval()
        reference.requires_grad_(False)
    optimizer = torch.optim.Adam(aggregator.parameters(), lr=lr, weight_decay=weight_decay)
    generator = torch.Generator().manual_seed(seed)
    best: dict[str, Any] = {"epoch": None, "loss": float("inf")}
    if init is not None:
        shutil.copyfile(save_checkpoint(out_dir / "epoch_000.pt", aggregator, config,
                                        extra={"epoch": 0, "settings": settings, "selection": training_log["selection"]}),
                        out_dir / "best.pt")
        best = {"epoch": 0, "loss": training_log["baselines"]["init"]["loss"], "checkpoint": str(out_dir / "best.pt")}
    step = 0
    for epoch in range(1, epochs + 1):
        aggregator.train()
        epoch_started = time.perf_counter()
        batches = epoch_batches(train_split.query_object, batch_size, objects_per_batch, generator)
        losses, accuracies = [], []
        bar = tqdm(batches, desc=f"{kind} epoch {epoch}/{epochs}", disable=not progress, unit="batch", leave=False)
        for batch in bar:
            rate = learning_rate(step, lr, warmup_steps)
            for group in optimizer.param_groups:
                group["lr"] = rate
            loss, accuracy = pair_loss(aggregator, train_split, batch, temperature, reference, anchor_weight,
                                       soft_positives_deg)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            losses.append(float(loss.detach()))
            accuracies.append(accuracy)
            training_log["steps"].append({"step": step, "epoch": epoch, "loss": round(float(loss.detach()), 5),
                                          "batch_acc": round(accuracy, 4), "lr": rate})
            bar.set_postfix(loss=f"{float(loss.detach()):.3f}")
            step += 1
        train_time = time.perf_counter() - epoch_started
        val = evaluate(aggregator, val_split, batch_size, temperature,
                       retrieval=bool(eval_every) and epoch % eval_every == 0)
        record = {"epoch": epoch, "train_loss": float(np.mean(losses)), "train_batch_acc": float(np.mean(accuracies)),
                  "val": val, "train_time_s": round(train_time, 2),
                  "elapsed_s": round(time.perf_counter() - started, 1)}
        training_log["epochs"].append(record)
        extra = {"epoch": epoch, "train_loss": record["train_loss"], "val": val, "settings": settings,
                 "selection": training_log["selection"]}
        checkpoint = save_checkpoint(out_dir / f"epoch_{epoch:03d}.pt", aggregator, config, extra=extra)
        improved = val["loss"] < best["loss"]
        if improved:
            best = {"epoch": epoch, "loss": val["loss"], "checkpoint": str(out_dir / "best.pt")}
            shutil.copyfile(checkpoint, out_dir / "best.pt")
        log.info("%s epoch %d: train loss %.4f, val loss %.4f%s (%.0f s)", kind, epoch, record["train_loss"],
                 val["loss"], " *" if improved else "", train_time + val["time_s"])
        training_log["best"] = best
        training_log["total_time_s"] = round(time.perf_counter() - started, 1)
        _write_json(out_dir / "train_log.json", training_log)

    # The selected checkpoint's retrieval metrics go into the log and into the checkpoint (hence the manifest).
    best_aggregator, best_config = load_checkpoint(out_dir / "best.pt")
    best["val"] = evaluate(best_aggregator, val_split, batch_size, temperature)
    extra = read_checkpoint(out_dir / "best.pt")["extra"]
    extra["val"] = best["val"]
    extra["baselines"] = {k: {m: v[m] for m in ("acc15", "pose_acc15", "loss") if m in v}
                          for k, v in training_log["baselines"].items()}
    save_checkpoint(out_dir / "best.pt", best_aggregator, best_config, extra=extra)
    training_log["best"] = best
    training_log["total_time_s"] = round(time.perf_counter() - started, 1)
    _write_json(out_dir / "train_log.json", training_log)
    log.info("%s best epoch %d: val %s", kind, best["epoch"], best["val"])
    return training_log


def _write_json(path: Path, payload: dict) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(payload, indent=1) + "\n")
    tmp.replace(path)


# ------------------------------------------------------------------------------------------------ CLI
def parse_layers(text: str) -> tuple[int, ...]:
    """'1' or '0,1' → (1,) / (0, 1); argparse turns the ValueError into a usage error."""
    return tuple(int(part) for part in text.split(",") if part.strip())


def add_arguments(parser: argparse.ArgumentParser) -> None:
    defaults = DataConfig()
    parser.add_argument("--backbone", default="effnet-lite0", help="frozen backbone (default effnet-lite0)")
    parser.add_argument("--aggregator", required=True, choices=TRAINABLE)
    parser.add_argument("--out", type=Path, required=True, help="run folder for checkpoints and the log, e.g. runs/cwa")
    parser.add_argument("--export", type=Path, default=None, help="export the best checkpoint to this model folder")
    parser.add_argument("--epochs", type=int, default=12)
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--weight-decay", type=float, default=5e-4, help="Adam L2 weight decay (paper: 5e-4)")
    parser.add_argument("--warmup-steps", type=int, default=30, help="linear warm-up steps (paper: 1000 of ~20 epochs)")
    parser.add_argument("--temperature", type=float, default=0.1)
    parser.add_argument("--seed", type=int, default=0, help="model init / batch order seed")
    parser.add_argument("--objects-per-batch", type=int, default=4,
                        help="build each batch from this many objects (batch-size/N pairs each) so negatives are "
                             "mostly other poses of the same object; 0: plain shuffled batches")
    parser.add_argument("--dim", type=int, default=16, help="descriptor channels D")
    parser.add_argument("--context-hidden", type=int, default=0, help="hidden width of the CWA weighting MLP")
    parser.add_argument("--layers", type=parse_layers, default=None, metavar="L[,L...]",
                        help="backbone layers a va/na/cwa reads (default all); e.g. 0,1,2 stops the exported "
                             "backbone at stride 16")
    parser.add_argument("--anchor-weight", type=float, default=0.0,
                        help="weight of the distance to the initial aggregator's descriptors (0 = none)")
    parser.add_argument("--soft-positives", type=float, default=0.0, metavar="DEG",
                        help="pose-soft InfoNCE targets with this sigma in degrees (0 = one-hot)")
    parser.add_argument("--init", type=Path, default=None,
                        help="start from this aggregator checkpoint (same kind/shape), e.g. runs/pca/pca32.pt")
    data = parser.add_argument_group("synthetic data (cached under --cache, keyed by these values)")
    data.add_argument("--objects", type=int, default=defaults.objects, help="objects in total (train + val)")
    data.add_argument("--val-objects", type=int, default=defaults.val_objects)
    data.add_argument("--queries-per-object", type=int, default=defaults.queries_per_object)
    data.add_argument("--val-queries-per-object", type=int, default=defaults.val_queries_per_object)
    data.add_argument("--views", default=defaults.views, help="template viewpoints, e.g. full-1")
    data.add_argument("--inplane-step", type=float, default=defaults.inplane_step_deg,
                      help="in-plane step (deg) of the templates positives come from")
    data.add_argument("--val-inplane-step", type=float, default=defaults.val_inplane_step_deg,
                      help="in-plane step (deg) of the validation template bank")
    data.add_argument("--render-size", type=int, default=defaults.render_size)
    data.add_argument("--grid", type=int, default=defaults.grid,
                      help="descriptor grid side (default 14 = the stride-16 layer's own; 28 keeps the stride-8 "
                           "layer at its resolution)")
    data.add_argument("--native-layers", type=parse_layers, default=(), metavar="L[,L...]",
                      help="backbone layers cached at their own resolution, not resized to the grid (e.g. 1 for "
                           "--aggregator tail on the 14x14 grid: the stride-8 map it starts from)")
    data.add_argument("--data-seed", type=int, default=defaults.seed, help="object choice / rendering seed")
    data.add_argument("--query-appearance", choices=QUERY_APPEARANCES, default=defaults.query_appearance,
                      help="query colours: the template's (same) or perturbed_appearance's per object (perturbed)")
    data.add_argument("--query-lights", choices=QUERY_LIGHTS, default=defaults.query_lights,
                      help="query lighting: the templates' rig (fixed) or a random rig per query")
    data.add_argument("--cache", type=Path, default=Path("cache"), help="feature cache folder (default cache/)")
    parser.add_argument("--eval-every", type=int, default=0,
                        help="also run the (slow) retrieval metrics every N epochs (0: only for the best)")
    parser.add_argument("--baselines", default="none,init",
                        help="untrained baselines to measure by retrieval: comma list of none, init ('' for none)")
    parser.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def data_config(args: argparse.Namespace, input_size: int) -> DataConfig:
    return DataConfig(objects=args.objects, val_objects=args.val_objects, queries_per_object=args.queries_per_object,
                      val_queries_per_object=args.val_queries_per_object, views=args.views,
                      inplane_step_deg=args.inplane_step, val_inplane_step_deg=args.val_inplane_step,
                      render_size=args.render_size, crop_size=input_size, grid=args.grid, seed=args.data_seed,
                      query_lights=args.query_lights, query_appearance=args.query_appearance,
                      native_layers=args.native_layers)


def main(args: argparse.Namespace) -> int:
    from model_export.backbones import DEFAULT_INPUT_SIZE

    torch.set_num_threads(max(1, args.threads))
    if args.backbone not in DEFAULT_INPUT_SIZE:
        print(f"posebank train: unknown backbone {args.backbone!r}", file=sys.stderr)
        return 2
    input_size = DEFAULT_INPUT_SIZE[args.backbone]
    config = data_config(args, input_size)
    if config.val_objects < 1:
        print("posebank train: model selection needs --val-objects >= 1", file=sys.stderr)
        return 2
    started = time.perf_counter()
    data_dir = build_dataset(config, args.cache, args.backbone, progress=not args.no_progress)
    dataset = load_dataset(data_dir)
    data_info = {"data": asdict(config), "data_dir": str(data_dir), "data_build_time_s": dataset.meta["build_time_s"],
                 "backbone": args.backbone}
    training_log = train(dataset, args.aggregator, args.out, backbone_name=args.backbone, input_size=input_size,
                         epochs=args.epochs, batch_size=args.batch_size, lr=args.lr, weight_decay=args.weight_decay,
                         warmup_steps=args.warmup_steps, temperature=args.temperature, seed=args.seed,
                         descriptor_dim=args.dim, context_hidden=args.context_hidden,
                         progress=not args.no_progress, extra_info=data_info, eval_every=args.eval_every,
                         baselines=tuple(b for b in args.baselines.split(",") if b),
                         objects_per_batch=args.objects_per_batch, init=args.init, anchor_weight=args.anchor_weight,
                         soft_positives_deg=args.soft_positives, layers=args.layers)
    best = training_log["best"]
    baseline_text = ", ".join(f"{name} {v['acc15']:.3f}" for name, v in training_log["baselines"].items()
                              if "acc15" in v)
    print(f"best epoch {best['epoch']}: val loss {best['val']['loss']:.4f}, val acc15 {best['val']['acc15']:.3f} "
          f"(untrained: {baseline_text or 'not measured'}); {time.perf_counter() - started:.0f} s in all; "
          f"log {args.out / 'train_log.json'}")
    if args.export is not None:
        from model_export.export import export_model

        out = export_model(args.backbone, args.aggregator, args.export, weights=args.out / "best.pt",
                           name=f"{args.backbone}-{args.aggregator}")
        print(f"exported {args.out / 'best.pt'} to {out}")
    return 0
