"""Settings: one class, every field documented in docs/service.md, limits consistent."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

import volseg_test_live as live  # noqa: E402  (loaded by tests/service/conftest.py)
from service.settings import Settings, settings_table


def test_every_setting_is_documented():
    doc = (live.REPO / "docs" / "service.md").read_text()
    for name in Settings.model_fields:
        assert f"`VOLSEG_{name.upper()}`" in doc, f"VOLSEG_{name.upper()} missing from docs/service.md"
    for line in settings_table().splitlines()[2:]:
        assert line in doc, f"docs/service.md settings table is stale: {line[:60]}…"


def test_env_and_validation(monkeypatch):
    monkeypatch.setenv("VOLSEG_CORS_ORIGINS", "http://a.example, http://b.example")
    monkeypatch.setenv("VOLSEG_QUEUES", "eigensolve")
    monkeypatch.setenv("VOLSEG_REDIS_URL", "")
    s = Settings()
    assert s.cors_origins == ["http://a.example", "http://b.example"]
    assert s.queues == ["eigensolve"] and s.redis_url is None
    with pytest.raises(ValidationError):
        Settings(queues="render")
    with pytest.raises(ValidationError):
        Settings(visibility_timeout=100)  # shorter than the eigensolve hard limit
    with pytest.raises(ValidationError):
        Settings(density_soft_time_limit=700)  # above the hard limit
