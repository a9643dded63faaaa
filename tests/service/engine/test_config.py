"""EngineConfig: exactly the engine's settings, their defaults and bounds the Settings' own, never the environment."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from service.config import Settings
from service.engine.config import EngineConfig


def test_every_field_is_a_setting_and_the_defaults_are_the_settings_defaults(monkeypatch):
    monkeypatch.setenv("POSEBANK_SHORTLIST", "7")  # the environment reaches Settings(), never the defaults
    defaults = EngineConfig.defaults()
    assert set(EngineConfig.model_fields) <= set(Settings.model_fields)
    assert defaults.shortlist == Settings.model_fields["shortlist"].default != 7
    assert EngineConfig.from_settings(Settings()).shortlist == 7
    for name in EngineConfig.model_fields:
        field = Settings.model_fields[name]
        expected = field.default_factory() if field.default_factory is not None else field.default
        assert getattr(defaults, name) == expected, name


def test_changes_are_held_to_the_settings_bounds_and_the_config_is_frozen():
    config = EngineConfig.defaults()
    assert config.with_changes(shortlist=5).shortlist == 5 and config.shortlist != 5
    with pytest.raises(ValidationError):
        config.with_changes(shortlist=-1)
    with pytest.raises(ValidationError):
        config.shortlist = 3  # type: ignore[misc]
    with pytest.raises(ValidationError):
        EngineConfig(**{**config.model_dump(), "admin_token": "x"})  # only what the engine reads
