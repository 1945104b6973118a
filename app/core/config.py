"""Service settings: one pydantic-settings class, environment prefix ``STEREOTWIN_``.

Every setting can be given as an environment variable (``STEREOTWIN_DATA_DIR``,
``STEREOTWIN_LEASE_SECONDS``, ...) or in a ``.env`` file in the working directory.
The defaults run the service on one machine: a SQLite file and artefact files in
``./data``. Outside ``environment=development`` the class refuses to start without an
API token, so a deployment never ends up open by accident.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path
from typing import Literal

from pydantic import Field, SecretStr, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict


class Settings(BaseSettings):
    """All knobs of the API and the worker (environment prefix ``STEREOTWIN_``)."""

    model_config = SettingsConfigDict(
        env_prefix="STEREOTWIN_", env_file=".env", extra="ignore", frozen=True
    )

    environment: Literal["development", "production"] = "development"
    data_dir: Path = Field(Path("data"), description="Artefacts, checkpoints and the default SQLite file.")
    database_url: str | None = Field(
        None, description="SQLAlchemy URL; default: sqlite:///<data_dir>/stereotwin.db."
    )
    max_upload_bytes: int = Field(512 * 1024 * 1024, gt=0, description="Largest accepted upload.")
    max_image_pixels: int = Field(
        8192 * 8192, gt=0, description="Largest accepted width x height of an image (intake default)."
    )
    api_token: SecretStr | None = Field(
        None, description="Bearer token required on /api/v1 when set."
    )
    lease_seconds: float = Field(30.0, gt=0, description="A running job whose lease is not renewed for this long goes back to the queue.")
    heartbeat_seconds: float = Field(5.0, gt=0, description="How often a worker renews its lease.")
    worker_parallelism: int = Field(1, ge=1, le=64, description="Jobs one worker process runs at once.")
    max_attempts: int = Field(3, ge=1, description="Claims of a job before it is failed for good.")
    retry_backoff_seconds: float = Field(5.0, ge=0, description="Delay before retry n is base * 2**(n-1).")
    retry_backoff_max_seconds: float = Field(300.0, ge=0)
    poll_seconds: float = Field(0.5, gt=0, description="Idle worker's pause between claims.")
    enable_test_jobs: bool = Field(
        False,
        description="Expose the built-in 'noop' job kind (POST /api/v1/jobs/noop), for tests and the bench only.",
    )
    host: str = "127.0.0.1"
    port: int = Field(8000, ge=1, le=65535)
    log_level: str = "info"

    @model_validator(mode="after")
    def _check(self) -> "Settings":
        if self.heartbeat_seconds * 2 > self.lease_seconds:
            raise ValueError(
                f"heartbeat_seconds ({self.heartbeat_seconds}) must be at most half of "
                f"lease_seconds ({self.lease_seconds}), or a busy worker loses its lease"
            )
        if self.environment != "development" and self.api_token is None:
            raise ValueError(
                "STEREOTWIN_API_TOKEN must be set outside development "
                "(set STEREOTWIN_ENVIRONMENT=development for an open local service)"
            )
        return self

    @property
    def resolved_database_url(self) -> str:
        """The database URL, defaulting to a SQLite file in the data directory."""
        if self.database_url:
            return self.database_url
        return f"sqlite:///{(self.data_dir / 'stereotwin.db').resolve()}"

    @property
    def artefact_dir(self) -> Path:
        return self.data_dir / "artefacts"

    @property
    def checkpoint_dir(self) -> Path:
        return self.data_dir / "checkpoints"

    @property
    def tmp_dir(self) -> Path:
        return self.data_dir / "tmp"


@lru_cache
def get_settings() -> Settings:
    """The process-wide settings, read once from the environment."""
    return Settings()
