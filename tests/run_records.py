"""What a training run produced that an equal run must reproduce bit for bit.

Shared by the tests that compare runs: the same seeds on another backend
(``test_train_ray.py``) or interrupted and resumed (``test_train_smoke.py``), and by
the tests that stop a training process as a session's end does.
"""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from process_groups import kill_group

from trainer.cli import main
from trainer.her.buffer_store import BufferMismatch, BufferStore

ROW_KEYS = ("epoch", "env_steps", "test_success", "test_angle_error", "train_success",
            "critic_loss", "actor_loss", "buffer_episodes")
"""progress.csv's columns that do not depend on the machine's speed."""


def run_record(out: Path, *args: str) -> dict[str, Any]:
    """Run the CLI into ``out``; its buffer, progress rows, RNG states and candidate policy."""
    assert main(["train", "--out", str(out), *args]) == 0
    state = json.loads((out / "resume" / "state.json").read_text())
    buffer = BufferStore(state["run_id"]).load(state["env_steps"], state["buffer_n_stored"])
    assert not isinstance(buffer, BufferMismatch), buffer
    with (out / "progress.csv").open() as f:
        rows = [{k: r[k] for k in ROW_KEYS} for r in csv.DictReader(f)]
    return {"buffer": buffer, "rows": rows, "rng": state["rng"],
            "worker_rng": state["worker_rng"],
            "policy": (out / "candidate" / "policy.safetensors").read_bytes()}


def assert_same_run(got: dict[str, Any], want: dict[str, Any], n_stored: int = 8) -> None:
    assert sorted(got["buffer"]) == sorted(want["buffer"])
    for key, array in want["buffer"].items():
        assert got["buffer"][key].dtype == array.dtype, key
        assert np.array_equal(got["buffer"][key], array), f"buffer {key!r} differs"
    assert int(got["buffer"]["n_stored"][0]) == n_stored  # 2 epochs x 2 cycles x 2 episodes
    assert got["rows"] == want["rows"]
    assert got["worker_rng"] == want["worker_rng"] and got["rng"] == want["rng"]
    assert got["policy"] == want["policy"]


def start_training(out: Path, *args: str, first_epoch_within: float) -> subprocess.Popen:
    """Start ``trainer train`` in a process group of its own and return once its first
    epoch is on disk: a session's end signals the whole group, so the tests that mimic
    it must not share a group with pytest."""
    cmd = [sys.executable, "-m", "trainer", "train", "--out", str(out), *args]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            env={**os.environ, "PYTHONWARNINGS": "ignore"},
                            start_new_session=True)
    deadline = time.monotonic() + first_epoch_within
    while not (out / "progress.csv").exists():
        if proc.poll() is not None or time.monotonic() > deadline:
            kill_group(proc.pid)  # its env workers too
            raise AssertionError(proc.stdout.read().decode(errors="replace"))
        time.sleep(0.2)
    return proc
