"""Settings: environment prefix, defaults, refused unsafe combinations."""

import pytest
from pydantic import ValidationError

from app.core.config import Settings


def test_environment_prefix_and_default_database(monkeypatch, tmp_path):
    monkeypatch.setenv("STEREOTWIN_DATA_DIR", str(tmp_path))
    monkeypatch.setenv("STEREOTWIN_LEASE_SECONDS", "12")
    s = Settings()
    assert s.lease_seconds == 12.0
    assert s.resolved_database_url == f"sqlite:///{(tmp_path / 'stereotwin.db').resolve()}"
    assert Settings(database_url="postgresql+psycopg://u@h/db").resolved_database_url.startswith("postgresql")


def test_heartbeat_must_fit_twice_in_the_lease():
    with pytest.raises(ValidationError, match="heartbeat"):
        Settings(lease_seconds=10, heartbeat_seconds=6)


def test_production_requires_a_token():
    with pytest.raises(ValidationError, match="API_TOKEN"):
        Settings(environment="production")
    assert Settings(environment="production", api_token="t" * 16).api_token.get_secret_value() == "t" * 16
