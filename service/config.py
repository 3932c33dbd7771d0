"""Service settings, read from the environment by pydantic-settings.

Nothing here is built at import time: ``create_app(settings)`` takes a
``Settings`` (tests pass their own), and ``get_settings()`` is the cached
default that ``python -m service`` and ``uvicorn service.app:app`` use.
"""

from __future__ import annotations

import os
from functools import lru_cache
from pathlib import Path
from typing import Any

from pydantic import Field, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

PLACEHOLDER_KEYS = frozenset({"changethis", "changeme", "secret", "password", "apikey", "api_key"})
MIN_API_KEY_LENGTH = 16


def _cores() -> int:
    """Cores this process may run on (the affinity mask, not the machine's count)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not on Linux
        return max(1, os.cpu_count() or 1)


class Settings(BaseSettings):
    """Every knob of the service; each field is an environment variable of the same name."""

    model_config = SettingsConfigDict(case_sensitive=False, extra="ignore", frozen=True)

    models_dir: Path = Field(Path("models"), description="Directory of model subdirectories.")
    host: str = Field("127.0.0.1", description="Interface uvicorn binds (0.0.0.0 in the image).")
    port: int = Field(8000, ge=1, le=65535)
    workers: int = Field(1, ge=1, le=64, description="uvicorn worker processes.")
    api_key: str | None = Field(
        None, description="When set, every endpoint but /healthz and /readyz needs Bearer auth."
    )
    pool_threads: int = Field(
        1, ge=1, le=64,
        description="Threads per worker process that run simulation and inference (one env "
                    "set each); default: the cores this process may use, divided by WORKERS.",
    )
    queue_size: int = Field(
        8, ge=0, le=10_000,
        description="Jobs that may wait for a pool thread; beyond this the service answers 503.",
    )
    request_deadline_s: float = Field(
        120.0, gt=0, le=3600, description="Wall time after which a job is cut off (504)."
    )
    retry_after_s: int = Field(1, ge=1, le=3600, description="Retry-After sent with a 503.")
    max_batch: int = Field(1024, ge=1, le=100_000, description="Rows per /act call.")
    max_steps_per_stage: int = Field(
        200, ge=1, le=10_000, description="Cap on an episode's steps_per_stage."
    )
    max_body_bytes: int = Field(
        2_000_000, ge=1024, le=1_000_000_000, description="Larger request bodies get 413."
    )
    video_max_size: int = Field(480, ge=32, le=1024, description="Largest GIF side in pixels.")
    video_max_frames: int = Field(150, ge=2, le=2000, description="Most GIF frames.")
    torch_threads: int = Field(
        1, ge=1, le=64,
        description="Intra-op threads per inference call; the pool gives the parallelism.",
    )
    log_level: str = Field("info", description="Python logging level name.")

    @model_validator(mode="before")
    @classmethod
    def _share_cores(cls, data: Any) -> Any:
        """Default POOL_THREADS so that WORKERS x POOL_THREADS fills the cores, no more."""
        if isinstance(data, dict) and data.get("pool_threads") is None:
            try:
                workers = max(1, int(data.get("workers") or 1))
            except (TypeError, ValueError):
                return data  # the field's own validation reports the bad WORKERS
            data = {**data, "pool_threads": max(1, _cores() // workers)}
        return data

    @field_validator("api_key")
    @classmethod
    def _refuse_weak_key(cls, value: str | None) -> str | None:
        """An empty key means none; a placeholder or a short key is refused at start-up."""
        if value is None or value == "":
            return None
        if value.lower() in PLACEHOLDER_KEYS:
            raise ValueError(f"API_KEY is the placeholder {value!r}; set a real secret")
        if len(value) < MIN_API_KEY_LENGTH:
            raise ValueError(f"API_KEY must be at least {MIN_API_KEY_LENGTH} characters")
        return value


@lru_cache
def get_settings() -> Settings:
    """Settings from the environment, read once per process."""
    return Settings()
