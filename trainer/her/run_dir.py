"""A training run's directory, and the files in it: what a run writes and what resumes it.

``<out>/`` holds ``progress.csv`` (a row an epoch) and ``curve.png``; ``candidate/`` the
best policy by smoothed test success (``trainer ship`` decides whether it is served);
``snapshots/<env_steps>/`` the policy every ``snapshot_every`` steps; ``lineage/<budget>/``
the snapshots of the runs it started from (``--init-from`` a run of the same task), so
its whole training history stays beside it once the parent is gone; ``resume/`` the
training state (``state.safetensors``: networks, optimisers, normaliser; ``state.json``:
config, counters, every RNG, the run id). The replay buffer is not in the directory: it
goes to the user's cache, keyed by the run id (``trainer.her.buffer_store``).

``RunDir`` owns those paths and formats; ``trainer.her.train.Trainer`` decides what goes
into them and when.
"""

from __future__ import annotations

import csv
import json
import logging
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file as load_torch
from safetensors.torch import save_file as save_torch

from trainer.checkpoint import MANIFEST, save_policy
from trainer.files import write_json
from trainer.her.buffer_store import BufferMismatch, BufferStore

log = logging.getLogger("trainer")

PROGRESS_FIELDS = ["epoch", "env_steps", "wall_s", "test_success", "test_angle_error",
                   "train_success", "critic_loss", "actor_loss", "steps_per_s", "buffer_episodes"]
_INT_FIELDS = ("epoch", "env_steps", "buffer_episodes")
SMOOTH = 3  # epochs averaged to pick the best checkpoint; 10 tests an epoch are noisy
CANDIDATE = "candidate"  # <out>/candidate: the run's best policy, not yet shipped
SNAPSHOTS = "snapshots"  # <out>/snapshots/<env_steps>: the policy every snapshot_every steps
LINEAGE = "lineage"  # <out>/lineage/<budget env steps>: the parent runs' snapshots
RESUME = "resume"  # <out>/resume: the training state
STATE_JSON = "state.json"
STATE_TENSORS = "state.safetensors"
LEGACY_REPLAY = "replay.npz"
"""Where a state saved before run ids existed kept its buffer: ``resume/replay.npz``."""


def read_progress(path: Path) -> list[dict[str, float]]:
    if not path.is_file():
        return []
    with path.open() as f:
        return [{k: float(v) for k, v in row.items()} for row in csv.DictReader(f)]


def plot_curve(progress_csv: Path, out_png: Path, title: str) -> None:
    """Test success against env steps, the paper's Figure 2 view of a run."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = read_progress(progress_csv)
    if not rows:
        return
    steps = np.array([r["env_steps"] for r in rows]) / 1e6
    succ = np.array([r["test_success"] for r in rows])
    fig, ax = plt.subplots(figsize=(6, 3.6), dpi=110)
    ax.plot(steps, succ, color="tab:blue", alpha=0.35, lw=1, label="test success (epoch)")
    if len(succ) >= SMOOTH:
        k = np.convolve(succ, np.ones(SMOOTH) / SMOOTH, mode="valid")
        ax.plot(steps[SMOOTH - 1:], k, color="tab:blue", lw=2, label=f"mean of {SMOOTH}")
    ax.set(xlabel="env steps (millions)", ylabel="success rate", ylim=(-0.02, 1.02), title=title)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right")
    fig.tight_layout()
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png)
    plt.close(fig)


class RunDir:
    """The files of one run directory (``out``); the buffer's store under ``buffer_root``."""

    def __init__(self, out: str | Path, buffer_root: Path | None = None) -> None:
        self.out = Path(out)
        self.state_dir = self.out / RESUME
        self.progress_csv = self.out / "progress.csv"
        self.curve_png = self.out / "curve.png"
        self.buffer_root = buffer_root

    # ------------------------------------------------------------------ progress
    def holds_run(self) -> bool:
        """Whether a run has written here already (a fresh start must not overwrite it)."""
        return self.progress_csv.exists()

    def progress(self) -> list[dict[str, float]]:
        return read_progress(self.progress_csv)

    def append_progress(self, row: dict[str, Any]) -> None:
        new = not self.progress_csv.exists()
        self.out.mkdir(parents=True, exist_ok=True)
        with self.progress_csv.open("a", newline="") as f:
            w = csv.DictWriter(f, fieldnames=PROGRESS_FIELDS)
            if new:
                w.writeheader()
            w.writerow({k: row[k] for k in PROGRESS_FIELDS})

    def truncate_progress(self, epoch: int) -> None:
        """Drop the rows written after ``epoch`` (an interrupted epoch's, past the saved state)."""
        rows = [r for r in self.progress() if r["epoch"] <= epoch]
        if self.progress_csv.exists():
            self.progress_csv.unlink()
            for r in rows:
                self.append_progress(
                    {k: int(r[k]) if k in _INT_FIELDS else r[k] for k in PROGRESS_FIELDS})

    def plot(self, title: str) -> None:
        plot_curve(self.progress_csv, self.curve_png, title)

    # ------------------------------------------------------------------ policies
    def save_candidate(self, actor: dict[str, np.ndarray], stats: dict[str, np.ndarray],
                       manifest: dict[str, Any]) -> None:
        save_policy(self.out / CANDIDATE, actor, stats, manifest)

    def save_snapshot(self, env_steps: int, actor: dict[str, np.ndarray],
                      stats: dict[str, np.ndarray], manifest: dict[str, Any]) -> None:
        save_policy(self.snapshot_dir(env_steps), actor, stats, manifest)

    def snapshot_dir(self, env_steps: int) -> Path:
        return self.out / SNAPSHOTS / f"{env_steps:09d}"

    def has_snapshot(self, env_steps: int) -> bool:
        return (self.snapshot_dir(env_steps) / MANIFEST).is_file()

    def inherit_snapshots(self, parent: RunDir) -> int:
        """Copy ``parent``'s snapshots (and its own lineage) into ``lineage/``; how many.

        Named by the env steps of the whole lineage at that point (``budget_env_steps``),
        so a grandparent's and a parent's never collide, and the child's budget curve
        (``trainer budget-curves``) starts at the beginning of its training, not at its
        own first step. Files are copied byte for byte: their manifests' hashes hold.
        """
        n = 0
        sources = [d for sub in (SNAPSHOTS, LINEAGE) if (parent.out / sub).is_dir()
                   for d in sorted((parent.out / sub).iterdir()) if (d / MANIFEST).is_file()]
        for src in sources:
            manifest = json.loads((src / MANIFEST).read_text())
            steps = int(manifest.get("budget_env_steps", manifest["env_steps"]))
            dest = self.out / LINEAGE / f"{steps:09d}"
            if dest.exists():
                continue
            dest.mkdir(parents=True)
            for f in sorted(src.iterdir()):
                if f.is_file():
                    shutil.copy2(f, dest / f.name)
            n += 1
        return n

    def mark_run(self, run_id: str, run_info: dict[str, Any]) -> None:
        """Tell this run's candidate and shipped manifests how far the run has got."""
        for path in (self.out / CANDIDATE / MANIFEST, self.out / MANIFEST):
            if not path.is_file():
                continue
            manifest = json.loads(path.read_text())
            if manifest.get("run_id") != run_id:
                continue  # shipped from an earlier run: its own record stays
            manifest["run"] = run_info
            write_json(path, manifest)

    # ------------------------------------------------------------------ resume state
    def save_state(self, tensors: dict[str, torch.Tensor]) -> None:
        """The learner's tensors, by temp file and rename (``save_state_json`` goes last)."""
        self.state_dir.mkdir(parents=True, exist_ok=True)
        tmp = self.state_dir / (STATE_TENSORS + ".tmp")
        save_torch(tensors, str(tmp))
        tmp.replace(self.state_dir / STATE_TENSORS)

    def save_state_json(self, state: dict[str, Any]) -> None:
        write_json(self.state_dir / STATE_JSON, state)

    def load_state(self) -> dict[str, Any]:
        path = self.state_dir / STATE_JSON
        if not path.is_file():
            raise FileNotFoundError(f"--resume: no training state at {path}")
        state: dict[str, Any] = json.loads(path.read_text())
        return state

    def load_state_tensors(self) -> dict[str, torch.Tensor]:
        return load_torch(str(self.state_dir / STATE_TENSORS))

    # ------------------------------------------------------------------ replay buffer
    def buffer_store(self, run_id: str) -> BufferStore:
        return BufferStore(run_id, self.buffer_root)

    @property
    def legacy_replay(self) -> Path:
        return self.state_dir / LEGACY_REPLAY

    def load_legacy_buffer(self, n_stored: int) -> dict[str, np.ndarray] | BufferMismatch:
        """The buffer a state from before run ids kept beside it, if it is that save's."""
        legacy = self.legacy_replay
        if not legacy.is_file():
            return BufferMismatch(f"no replay buffer at {legacy}")
        with np.load(legacy, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
        saved = int(arrays["n_stored"][0])
        if saved != n_stored:
            return BufferMismatch(f"{legacy} is from another save ({saved} episodes stored, "
                                  f"the state says {n_stored})")
        return arrays
