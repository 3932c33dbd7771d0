"""Files the project writes: atomically, as JSON, hashed, with the versions behind them,
and where the user's cache for them is (``cache_root``).

Standard library only, so the evaluation's bookkeeping and the service's helpers need
neither torch nor MuJoCo for it.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from importlib import metadata
from pathlib import Path
from typing import Any

CACHE_ENV = "DAVENPORT_CACHE"


def cache_root() -> Path:
    """The user's cache for what is too big to commit and can be made again (the replay
    buffers, the dev test-set draws): ``$DAVENPORT_CACHE``, else
    ``$XDG_CACHE_HOME/davenport-hrl``, else ``~/.cache/davenport-hrl``."""
    if os.environ.get(CACHE_ENV):
        return Path(os.environ[CACHE_ENV])
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "davenport-hrl"


def versions() -> dict[str, str]:
    """The versions that change results; every checkpoint records them."""
    out = {}
    for pkg in ("mujoco", "gymnasium", "gymnasium-robotics", "torch", "numpy"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = "absent"
    return out


def cpuinfo_field(name: str, cpuinfo: str | Path = "/proc/cpuinfo") -> str | None:
    """The first ``name : value`` of ``/proc/cpuinfo`` (the first core's); None where the
    file or the field is missing (not Linux, a container that hides it)."""
    try:
        text = Path(cpuinfo).read_text()
    except OSError:
        return None
    for line in text.splitlines():
        key, sep, value = line.partition(":")
        if sep and key.strip() == name:
            return value.strip()
    return None


def sha256_file(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write via a temp file and rename, so an interrupted save never leaves half a file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.chmod(tmp, 0o644)  # mkstemp makes 0600: a container's non-root user must read models
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_json(path: Path, data: Any) -> None:
    atomic_write_bytes(path, (json.dumps(data, indent=2, sort_keys=True) + "\n").encode())
