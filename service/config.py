"""Service settings, read from the environment by pydantic-settings.

Nothing here is built at import time: ``create_app(settings)`` takes a
``Settings`` (tests pass their own), and ``get_settings()`` is the cached
default that ``python -m service`` and ``uvicorn service.app:app`` use.
"""

from __future__ import annotations

import ipaddress
import math
import os
from collections import Counter
from functools import lru_cache
from pathlib import Path
from typing import Annotated, Any

from pydantic import Field, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

PLACEHOLDER_KEYS = frozenset({"changethis", "changeme", "secret", "password", "apikey", "api_key"})
MIN_API_KEY_LENGTH = 16
MIN_API_KEY_BITS = 32
"""Least entropy an API_KEY may show, estimated as its length times the Shannon entropy of
its characters: 'aaaaaaaaaaaaaaaa' shows 0 bits, 'abababababababab' 16, 16 random hex digits
about 50 (the lowest of 20,000 drawn: 33), `openssl rand -hex 24` about 190. A floor against
keys typed by hand, not a measure of a random key's strength."""


CGROUP_ROOT = Path("/sys/fs/cgroup")
"""Where the container's cgroup files are (a test points it elsewhere)."""
MAX_POOL_THREADS = 64
"""POOL_THREADS' upper bound, and so the cap on its default."""
LAUNCHER_ENV = "SERVICE_LAUNCHED_BY"
"""Set by ``python -m service`` for the processes it starts: they run with every setting
(``service.app`` warns at start-up when it is missing)."""
LOOPBACK_NAMES = frozenset({"localhost", "localhost.localdomain", "ip6-localhost"})


def cgroup_cpus(root: Path | None = None) -> float | None:
    """The CPU quota of this process's cgroup in CPUs (e.g. ``docker run --cpus 2``), or None.

    A container sees all of the host's cores (affinity included) but may only
    use its quota: cgroup v2's ``cpu.max`` ("200000 100000" = 2 CPUs, "max" =
    none), else cgroup v1's ``cpu.cfs_quota_us`` / ``cpu.cfs_period_us``.
    """
    root = CGROUP_ROOT if root is None else root
    try:
        quota, _, period = (root / "cpu.max").read_text().strip().partition(" ")
        if quota == "max":
            return None
        return int(quota) / int(period or 100_000)
    except (OSError, ValueError):
        pass
    for sub in ("cpu", "cpu,cpuacct", "."):
        try:
            quota_us = int((root / sub / "cpu.cfs_quota_us").read_text())
            period_us = int((root / sub / "cpu.cfs_period_us").read_text())
        except (OSError, ValueError):
            continue
        return quota_us / period_us if quota_us > 0 and period_us > 0 else None
    return None


def _cores() -> int:
    """Cores this process may run on: the affinity mask, capped by the cgroup's CPU quota."""
    try:
        cores = max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not on Linux
        cores = max(1, os.cpu_count() or 1)
    quota = cgroup_cpus()
    if quota is not None:
        cores = min(cores, max(1, int(quota)))  # a fraction of a CPU still runs one thread
    return cores


def is_loopback(host: str) -> bool:
    """Whether binding ``host`` keeps the service on this machine (127.0.0.0/8, ::1, localhost)."""
    name = host.strip().strip("[]").lower()
    if name in LOOPBACK_NAMES:
        return True
    try:
        return ipaddress.ip_address(name).is_loopback
    except ValueError:
        return False  # any other host name may resolve to a public interface


def key_bits(key: str) -> float:
    """``len(key)`` x the Shannon entropy (bits) of its character frequencies."""
    counts = Counter(key)
    n = len(key)
    return max(0.0, -sum(c * math.log2(c / n) for c in counts.values()))


def _repeats_a_unit(key: str) -> bool:
    """'abcabcabcabc...': the key is a shorter string repeated."""
    n = len(key)
    return any(n % size == 0 and key[:size] * (n // size) == key for size in range(1, n // 2 + 1))


def host_name(header: str) -> str:
    """The name of a Host header: '[::1]:8000' -> '::1', 'LocalHost.:80' -> 'localhost'."""
    value = header.strip()
    if value.startswith("["):
        value = value[1:value.find("]")] if "]" in value else value[1:]
    elif value.count(":") == 1:
        value = value.partition(":")[0]
    return value.rstrip(".").lower()


def _names(value: Any) -> Any:
    """``ALLOWED_HOSTS=a.example,b.example`` (or a list) -> ['a.example', 'b.example']."""
    if not isinstance(value, str):
        return value
    return [name.strip() for name in value.split(",") if name.strip()]


def _primitive_choice(value: Any) -> Any:
    """``PRIMITIVES=z=rotate-z-v2,x=rotate-x`` (or a mapping) -> {"z": "rotate-z-v2", ...}."""
    if not isinstance(value, str):
        return value
    out: dict[str, str] = {}
    for item in filter(None, (part.strip() for part in value.split(","))):
        axis, sep, name = item.partition("=")
        if not sep or not axis.strip() or not name.strip():
            raise ValueError(f"PRIMITIVES entry {item!r} is not AXIS=MODEL (e.g. z=rotate-z-v2)")
        out[axis.strip()] = name.strip()
    return out


class Settings(BaseSettings):
    """Every knob of the service; each field is an environment variable of the same name."""

    # hide_input_in_errors: a refused setting may be API_KEY, which must not reach a log.
    model_config = SettingsConfigDict(case_sensitive=False, extra="ignore", frozen=True,
                                      hide_input_in_errors=True)

    models_dir: Path = Field(Path("models"), description="Directory of model subdirectories.")
    host: str = Field("127.0.0.1", description="Interface uvicorn binds (0.0.0.0 in the image).")
    port: int = Field(8000, ge=1, le=65535)
    workers: int = Field(1, ge=1, le=64, description="uvicorn worker processes.")
    api_key: str | None = Field(
        None, description="When set, every endpoint but /healthz and /readyz needs Bearer auth."
    )
    allow_no_auth: bool = Field(
        False, description="Serve without API_KEY on a non-loopback HOST (refused otherwise).")
    pool_threads: int = Field(
        1, ge=1, le=MAX_POOL_THREADS,
        description="Threads per worker process that run episodes and videos (one env set "
                    "each); default: the cores this process may use (its CPU quota in a "
                    "container), divided by WORKERS, at most 64.",
    )
    act_threads: int = Field(
        1, ge=1, le=MAX_POOL_THREADS,
        description="Threads per worker process for /act only, so inference never waits "
                    "behind episodes or videos.",
    )
    video_concurrency: int = Field(
        1, ge=1, le=MAX_POOL_THREADS,
        description="Videos rendering or queued at once per worker process; more get 503.",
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
    body_timeout_s: float = Field(
        10.0, gt=0, le=600, description="A request body not received within this gets 408.")
    limit_concurrency: int | None = Field(
        256, ge=1, le=100_000,
        description="Requests in flight per worker process beyond which the service answers "
                    "503 + Retry-After at once (/healthz excepted); idle connections do not "
                    "count.",
    )
    timeout_keep_alive: int = Field(
        5, ge=1, le=600, description="Seconds uvicorn keeps an idle keep-alive connection.")
    graceful_shutdown_s: int = Field(
        8, ge=1, le=3600,
        description="On SIGTERM, seconds in-flight requests get to finish (docker stop waits "
                    "10 s before SIGKILL).",
    )
    header_timeout_s: float = Field(
        10.0, gt=0, le=600,
        description="A connection must send a complete request head (request line and "
                    "headers) within this many seconds of opening, or of the first byte of "
                    "its next request, or it is closed (python -m service).")
    allowed_hosts: Annotated[list[str], NoDecode] = Field(
        default_factory=list,
        description="Host names the service answers to (comma-separated; '*': any), against "
                    "DNS rebinding. Default: without API_KEY (and without ALLOW_NO_AUTH), "
                    "loopback names only (localhost, 127.0.0.0/8, ::1); else any.")
    docs: bool = Field(
        False, description="Serve /docs and /redoc (Swagger UI and ReDoc, whose scripts "
                           "the browser loads from a CDN); off by default.")
    primitives: Annotated[dict[str, str], NoDecode] = Field(
        default_factory=dict,
        description="AXIS=MODEL pairs, e.g. 'z=rotate-z-v2', choosing the folder that chains "
                    "an axis when several claim it.",
    )
    video_max_size: int = Field(480, ge=32, le=1024, description="Largest GIF side in pixels.")
    video_max_frames: int = Field(150, ge=2, le=2000, description="Most GIF frames.")
    torch_threads: int = Field(
        1, ge=1, le=64,
        description="Intra-op threads per inference call; the pool gives the parallelism.",
    )
    log_level: str = Field("info", description="Python logging level name.")
    metrics_public: bool = Field(
        False, description="Serve /metrics without the key even when API_KEY is set (for a "
                           "scraper that cannot send a bearer token); the rest stays closed.")
    metrics_dir: Path | None = Field(
        None, description="With WORKERS > 1, the directory the workers share their metrics "
                          "through; its *.db files are deleted at start-up. Default: a fresh "
                          "temporary directory per start.")

    @model_validator(mode="before")
    @classmethod
    def _share_cores(cls, data: Any) -> Any:
        """Default POOL_THREADS so that WORKERS x POOL_THREADS fills the cores, no more."""
        if isinstance(data, dict) and data.get("pool_threads") is None:
            try:
                workers = max(1, int(data.get("workers") or 1))
            except (TypeError, ValueError):
                return data  # the field's own validation reports the bad WORKERS
            data = {**data, "pool_threads": min(MAX_POOL_THREADS, max(1, _cores() // workers))}
        return data

    @field_validator("primitives", mode="before")
    @classmethod
    def _parse_primitives(cls, value: Any) -> Any:
        return _primitive_choice(value)

    @field_validator("allowed_hosts", mode="before")
    @classmethod
    def _parse_hosts(cls, value: Any) -> Any:
        return _names(value)

    @property
    def loopback_only(self) -> bool:
        """No key and no ALLOW_NO_AUTH: only this machine may use the service, whatever
        address it was bound to (``RequestGuard`` checks each request's peer)."""
        return self.api_key is None and not self.allow_no_auth

    def host_allowed(self, header: str) -> bool:
        """Whether a request's Host header names this service (``ALLOWED_HOSTS``)."""
        name = host_name(header)
        if self.allowed_hosts:
            return "*" in self.allowed_hosts or name in {host_name(h) for h in self.allowed_hosts}
        return is_loopback(name) if self.loopback_only else True

    @model_validator(mode="after")
    def _refuse_open_bind(self) -> Settings:
        """A service reachable from other machines must have a key, or say it needs none."""
        if not is_loopback(self.host) and self.api_key is None and not self.allow_no_auth:
            raise ValueError(
                f"HOST={self.host} serves other machines but API_KEY is not set: set API_KEY "
                "(>= 16 characters), or ALLOW_NO_AUTH=1 if an open service is intended")
        return self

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
        if not (value.isascii() and value.isprintable()) or any(c.isspace() for c in value):
            # A header carries bytes; a non-ASCII key could never be sent the way it is
            # compared, so nobody could authenticate.
            raise ValueError("API_KEY must be printable ASCII without spaces")
        bits = key_bits(value)
        if bits < MIN_API_KEY_BITS or _repeats_a_unit(value):
            # The message gives the estimate, never the key.
            raise ValueError(f"API_KEY has little entropy (about {bits:.0f} bits from its "
                             f"characters; at least {MIN_API_KEY_BITS}, and not a repeated "
                             "string): use a random one, e.g. `openssl rand -hex 24`")
        return value


@lru_cache
def get_settings() -> Settings:
    """Settings from the environment, read once per process."""
    return Settings()
