"""Shared fixtures for the model_export tests: built backbones, exported model folders."""

from __future__ import annotations

import warnings
from pathlib import Path

import pytest
from export_helpers import DEMO_IMAGES, REPO_ROOT, OrtChain, assert_close, normalise, real_crops  # noqa: F401

_BACKBONES: dict[str, object] = {}


@pytest.fixture(scope="session")
def get_backbone():
    """Build each backbone once per session."""
    from model_export.backbones import build_backbone

    def get(name: str):
        if name not in _BACKBONES:
            _BACKBONES[name] = build_backbone(name)
        return _BACKBONES[name]

    return get


@pytest.fixture(scope="session")
def exported(tmp_path_factory, get_backbone):
    """exported(backbone, aggregator) → Path of a model folder exported once per session (seeded init)."""
    from model_export.export import export_model

    cache: dict[tuple[str, str], Path] = {}

    def get(backbone_name: str, aggregator_kind: str) -> Path:
        key = (backbone_name, aggregator_kind)
        if key not in cache:
            out = tmp_path_factory.mktemp(f"{backbone_name}-{aggregator_kind}")
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                # sd15-tiny goes through the external-data path that the real sd15 (3.4 GB) needs.
                cache[key] = export_model(backbone_name, aggregator_kind, out, backbone=get_backbone(backbone_name),
                                          external_data=backbone_name == "sd15-tiny")
        return cache[key]

    return get
