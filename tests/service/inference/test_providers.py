"""ONNX Runtime execution providers by setting: the installed ones kept in order, CPU always last, a missing one
dropped with a start-up warning or refused, and what runs reported by /readyz and /metrics."""

from __future__ import annotations

import logging

import pytest
from fastapi.testclient import TestClient
from service_helpers import make_settings

from service.app import create_app
from service.config import REPO_ROOT, Settings
from service.errors import ModelError
from service.inference.onnx_model import FeatureModel
from service.inference.providers import CPU, resolve_providers

DEFAULT_MODEL = REPO_ROOT / "models" / "default"


def test_installed_providers_are_kept_in_order_and_cpu_comes_last():
    available = ["CUDAExecutionProvider", "OpenVINOExecutionProvider", CPU]
    choice = resolve_providers(["OpenVINOExecutionProvider", "CUDAExecutionProvider"], available)
    assert choice.providers == ["OpenVINOExecutionProvider", "CUDAExecutionProvider", CPU]
    assert choice.missing == [] and choice.message(available) is None
    assert resolve_providers([CPU, "CUDAExecutionProvider"], available).providers == [CPU, "CUDAExecutionProvider"]


def test_a_provider_not_installed_is_dropped_and_named():
    choice = resolve_providers(["CUDAExecutionProvider", CPU], [CPU])
    assert choice.providers == [CPU] and choice.missing == ["CUDAExecutionProvider"]
    message = choice.message([CPU])
    assert "CUDAExecutionProvider" in message and "not installed" in message and CPU in message


def test_a_required_provider_not_installed_refuses_and_an_empty_list_is_refused():
    with pytest.raises(ModelError, match="CUDAExecutionProvider.*not installed.*available: CPUExecutionProvider"):
        resolve_providers(["CUDAExecutionProvider"], [CPU], required=True)
    with pytest.raises(ModelError, match="empty"):
        resolve_providers([], [CPU])


@pytest.mark.parametrize("text, expected", [
    ("CUDAExecutionProvider,CPUExecutionProvider", ["CUDAExecutionProvider", CPU]),
    (" OpenVINOExecutionProvider , CPUExecutionProvider ", ["OpenVINOExecutionProvider", CPU]),
    ('["CUDAExecutionProvider"]', ["CUDAExecutionProvider"]),
])
def test_the_setting_reads_a_comma_or_json_list(monkeypatch, text, expected):
    monkeypatch.setenv("POSEBANK_ORT_PROVIDERS", text)
    assert Settings().ort_providers == expected


def test_the_default_is_cpu(monkeypatch):
    monkeypatch.delenv("POSEBANK_ORT_PROVIDERS", raising=False)
    assert Settings().ort_providers == [CPU]


def test_the_model_runs_on_cpu_when_the_asked_provider_is_missing(caplog):
    with caplog.at_level(logging.WARNING, logger="service.inference.onnx_model"):
        model = FeatureModel.load(DEFAULT_MODEL, providers=["NoSuchExecutionProvider", CPU])
    assert model.providers == [CPU]
    assert any("NoSuchExecutionProvider" in r.getMessage() and "not installed" in r.getMessage()
               for r in caplog.records)
    with pytest.raises(ModelError, match="NoSuchExecutionProvider"):
        FeatureModel.load(DEFAULT_MODEL, providers=["NoSuchExecutionProvider"], providers_required=True)


def test_readyz_and_metrics_report_the_provider_in_use(app_factory):
    client = app_factory(ort_providers=["NoSuchExecutionProvider"])
    ready = client.get("/readyz").json()
    assert ready["ort_providers"] == [CPU]
    metrics = client.get("/metrics").text
    assert f'posebank_ort_provider{{provider="{CPU}"}} 1.0' in metrics
    assert "NoSuchExecutionProvider" not in metrics


def test_a_required_provider_that_is_missing_fails_start_up(tmp_path):
    app = create_app(make_settings(tmp_path / "data", ort_providers=["NoSuchExecutionProvider"],
                                   ort_providers_required=True))
    with pytest.raises(ModelError, match="NoSuchExecutionProvider"), TestClient(app):
        pass
