"""Where a run's replay buffer lives between sessions: outside the work tree, keyed by run id.

A 1e6-transition buffer is ~400 MB, too big to commit and too costly to lose: a
resumed run with an empty buffer relearns from scratch what the old episodes
taught the critic. So it is saved under the user's cache (``trainer.files.cache_root``:
``$DAVENPORT_CACHE``, else ``$XDG_CACHE_HOME/davenport-hrl``, else
``~/.cache/davenport-hrl``), in ``replay/<run_id>/``, beside a small JSON that
says which run and which env step it belongs to. ``--resume`` on the same
machine finds it; on another machine, or when the counters disagree with the
resume state, the run continues with an empty buffer and says so.
"""

from __future__ import annotations

import json
import logging
import secrets
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from trainer.files import cache_root

log = logging.getLogger("trainer")

BUFFER_FILE = "replay.npz"
INFO_FILE = "replay.json"


def new_run_id(task: str, seed: int) -> str:
    """Unique per fresh start, readable in a directory listing."""
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    return f"{task}-s{seed}-{stamp}-{secrets.token_hex(3)}"


@dataclass(frozen=True)
class BufferMismatch:
    """Why a stored buffer was not used; the caller logs it and starts empty."""

    reason: str


class BufferStore:
    """The replay buffer of one run, saved and found by its run id."""

    def __init__(self, run_id: str, root: Path | None = None) -> None:
        if not run_id or "/" in run_id or run_id.startswith("."):
            raise ValueError(f"bad run id {run_id!r}")
        self.run_id = run_id
        self.dir = (root or cache_root()) / "replay" / run_id

    @property
    def path(self) -> Path:
        return self.dir / BUFFER_FILE

    def save(self, arrays: dict[str, np.ndarray], env_steps: int) -> None:
        """Write the arrays, then the info naming them: a reader never pairs new info
        with an old or half-written buffer."""
        self.dir.mkdir(parents=True, exist_ok=True)
        tmp = self.dir / f".{BUFFER_FILE}.tmp.npz"
        np.savez(tmp, allow_pickle=False, **arrays)
        (self.dir / INFO_FILE).unlink(missing_ok=True)
        tmp.replace(self.path)
        info = {"run_id": self.run_id, "env_steps": int(env_steps),
                "n_stored": int(arrays["n_stored"][0]), "episodes": int(arrays["o"].shape[0])}
        tmp_info = self.dir / f".{INFO_FILE}.tmp"
        tmp_info.write_text(json.dumps(info, indent=2) + "\n")
        tmp_info.replace(self.dir / INFO_FILE)

    def load(self, env_steps: int, n_stored: int) -> dict[str, np.ndarray] | BufferMismatch:
        """The stored arrays if they belong to this run at exactly this point, else why not."""
        info_path = self.dir / INFO_FILE
        if not self.path.is_file() or not info_path.is_file():
            return BufferMismatch(f"no replay buffer for run {self.run_id} at {self.dir}")
        info = json.loads(info_path.read_text())
        if info.get("run_id") != self.run_id:
            return BufferMismatch(f"{self.dir} holds run {info.get('run_id')!r}, "
                                  f"not {self.run_id!r}")
        if (info.get("env_steps"), info.get("n_stored")) != (env_steps, n_stored):
            return BufferMismatch(
                f"buffer at {self.dir} was saved at env step {info.get('env_steps')} "
                f"({info.get('n_stored')} episodes stored), the resume state is at {env_steps} "
                f"({n_stored}); it belongs to another save of this run")
        with np.load(self.path, allow_pickle=False) as data:
            return {k: data[k] for k in data.files}

    def delete(self) -> None:
        shutil.rmtree(self.dir, ignore_errors=True)
