"""Aggregator checkpoints: only the trainable aggregator is saved (the backbone is frozen and rebuilt by name).

File format: a ``torch.save`` dict of plain tensors and JSON-able values, loadable with ``weights_only=True``::

    {"format_version": 1,
     "config": {"backbone": "effnet-lite0", "input_size": 224,
                "aggregator": "cwa", "aggregator_args": {...build_aggregator kwargs...}},
     "state_dict": {...aggregator tensors...},
     "extra": {...anything JSON-able: epoch, metrics, training settings...}}

Usage from a training loop::

    config = checkpoint_config(backbone, aggregator)
    save_checkpoint("runs/x/last.pt", aggregator, config, extra={"epoch": 3})
    aggregator, config = load_checkpoint("runs/x/last.pt")   # eval mode; .train() to continue training
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

import torch

from model_export.aggregators import Aggregator, build_aggregator

CHECKPOINT_FORMAT_VERSION = 1
REQUIRED_CONFIG_KEYS = ("backbone", "input_size", "aggregator", "aggregator_args")


def checkpoint_config(backbone, aggregator: Aggregator) -> dict:
    """The config dict for :func:`save_checkpoint` from a built backbone and aggregator."""
    return {"backbone": backbone.name, "input_size": int(backbone.input_size), "aggregator": aggregator.kind,
            "aggregator_args": aggregator.constructor_args}


def _validate_config(config: dict) -> None:
    missing = [key for key in REQUIRED_CONFIG_KEYS if key not in config]
    if missing:
        raise ValueError(f"checkpoint config lacks {missing}; build it with checkpoint_config(backbone, aggregator)")
    json.dumps(config)  # must be JSON-able: it is copied into the model manifest


def save_checkpoint(path: str | Path, aggregator: Aggregator, config: dict, extra: dict | None = None) -> Path:
    """Write the aggregator's weights + config (+ JSON-able extra) atomically; returns the path.

    config: at least backbone, input_size, aggregator (kind), aggregator_args (see :func:`checkpoint_config`);
    its aggregator/aggregator_args must describe ``aggregator``.
    """
    _validate_config(config)
    if config["aggregator"] != aggregator.kind:
        raise ValueError(f"config says aggregator {config['aggregator']!r} but the module is {aggregator.kind!r}")
    extra = dict(extra or {})
    json.dumps(extra)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {"format_version": CHECKPOINT_FORMAT_VERSION, "config": dict(config),
               "state_dict": {k: v.detach().cpu().clone() for k, v in aggregator.state_dict().items()},
               "extra": extra}
    handle, tmp_name = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    os.close(handle)
    try:
        torch.save(payload, tmp_name)
        os.replace(tmp_name, path)
    finally:
        if os.path.exists(tmp_name):
            os.unlink(tmp_name)
    return path


def read_checkpoint(path: str | Path) -> dict:
    """The raw checkpoint dict (format_version, config, state_dict, extra), validated."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {str(path)!r} does not exist")
    payload = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(payload, dict) or payload.get("format_version") != CHECKPOINT_FORMAT_VERSION:
        raise ValueError(f"{str(path)!r} is not a posebank aggregator checkpoint (format {CHECKPOINT_FORMAT_VERSION})")
    _validate_config(payload["config"])
    return payload


def load_checkpoint(path: str | Path) -> tuple[Aggregator, dict]:
    """Rebuild the aggregator from the checkpoint's config and load its weights (strict). Returns
    (aggregator in eval mode, config). ``read_checkpoint(path)["extra"]`` gives the extra dict."""
    payload = read_checkpoint(path)
    return _aggregator_from(payload["config"], payload["state_dict"]), payload["config"]


def _aggregator_from(config: dict, state_dict: dict) -> Aggregator:
    aggregator = build_aggregator(config["aggregator"], seed=None, **config["aggregator_args"])
    aggregator.load_state_dict(state_dict, strict=True)
    return aggregator.eval()


def _check_same(configs: list[dict], keys: tuple[str, ...]) -> None:
    for config in configs[1:]:
        for key in keys:
            if config[key] != configs[0][key]:
                raise ValueError(f"{key} differs: {configs[0][key]!r} vs {config[key]!r}")


def interpolate_state_dicts(start: dict, end: dict, alpha: float) -> dict:
    """``(1 − alpha) · start + alpha · end`` for every tensor (WiSE-FT, Wortsman et al., CVPR 2022).

    Both must come from the same architecture (same keys and shapes). For the VA aggregator, which is linear in
    its weights, this is the same as interpolating the descriptors before their L2 normalisation.
    """
    if not 0.0 <= alpha <= 1.0:
        raise ValueError(f"alpha must be in [0, 1], got {alpha}")
    if start.keys() != end.keys():
        raise ValueError(f"the checkpoints hold different tensors: {sorted(start.keys() ^ end.keys())}")
    mixed = {}
    for key, a in start.items():
        b = end[key]
        if a.shape != b.shape:
            raise ValueError(f"{key}: shapes differ, {tuple(a.shape)} vs {tuple(b.shape)}")
        mixed[key] = a if not a.is_floating_point() else (1.0 - alpha) * a + alpha * b
    return mixed


def interpolate_checkpoints(start_path: str | Path, end_path: str | Path, alpha: float) -> tuple[Aggregator, dict]:
    """The aggregator whose weights are ``interpolate_state_dicts(start, end, alpha)`` (eval mode) and its config.

    Typically ``start`` is the initialisation a run was fine-tuned from (its ``epoch_000.pt``) and ``end`` the
    fine-tuned ``best.pt``; alpha 0 gives the initialisation back, 1 the fine-tuned model."""
    start, end = read_checkpoint(start_path), read_checkpoint(end_path)
    _check_same([start["config"], end["config"]], REQUIRED_CONFIG_KEYS)
    mixed = interpolate_state_dicts(start["state_dict"], end["state_dict"], alpha)
    return _aggregator_from(end["config"], mixed), dict(end["config"])


def concatenate_va_checkpoints(paths: list[str | Path]) -> tuple[Aggregator, dict]:
    """One VA whose descriptor stacks the descriptors of several VA checkpoints (an output-space ensemble).

    VA is a sum of per-layer convolutions, so stacking the output channels of each layer's conv gives exactly
    the concatenated descriptors; their cosine is then the norm-weighted mean of the members' cosines."""
    payloads = [read_checkpoint(path) for path in paths]
    configs = [p["config"] for p in payloads]
    _check_same(configs, ("backbone", "input_size", "aggregator"))
    readers = [{k: v for k, v in c["aggregator_args"].items() if k != "descriptor_dim"} for c in configs]
    if any(r != readers[0] for r in readers):
        raise ValueError("the checkpoints read different backbone layers or grids")
    if configs[0]["aggregator"] != "va":
        raise ValueError(f"only VA checkpoints can be concatenated, not {configs[0]['aggregator']!r}")
    dim = sum(c["aggregator_args"]["descriptor_dim"] for c in configs)
    config = {**configs[0], "aggregator_args": {**configs[0]["aggregator_args"], "descriptor_dim": dim}}
    stacked = {key: torch.cat([p["state_dict"][key] for p in payloads], dim=0) for key in payloads[0]["state_dict"]}
    aggregator = _aggregator_from(config, stacked)
    return aggregator, {**config, "aggregator_args": aggregator.constructor_args}
