"""Hand-overs: the hand's and the cube's state where a chained stage starts, kept to train from.

A stage after the first starts where the last one left the hand, not at a settled reset:
on Parallel's two-rotation z-y-z goals the y stage's fingers start 0.15 / 0.28 rad RMS
(p50 / p90) from the reset every training episode starts them at, and the third of y
stages whose fingers start furthest succeed 86% of the time against 96-97% for the rest
(``results/start_poses/parallel-zyz-2``). The cube itself starts as a training start
does (flat, still). A bank holds such states, recorded from chained episodes on seeds
of their own (``trainer handovers``, never a test set's), and the env's ``handover``
start restores one at every reset, so a primitive can learn from what the chain hands
it.

A bank is an ``.npz`` read without pickle: ``observation`` [N, 61], the env's observation
at the stage's first step (the joints' positions and speeds, the cube's velocity and
pose: all the simulator state a step depends on, bar the actuators'); ``action`` [N, 20],
the last action the hand was given (the position actuators' targets, which it holds);
``meta``, a JSON string (the axis, how the states were recorded, the models' hashes).
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from trainer.hand.constants import ACTION_DIM, OBS_DIM

BANK_FORMAT = 1
BANK_DIR = Path(__file__).resolve().parent / "handovers"
"""Where the shipped banks live (package data): ``<axis>.npz``."""


def default_bank(axis: str) -> Path:
    """The shipped bank of an axis's hand-overs (the ``handover`` start's default)."""
    return BANK_DIR / f"{axis}.npz"


@dataclass(frozen=True)
class Bank:
    """Recorded hand-overs of one axis's stages: observation [N, 61], action [N, 20]."""

    observation: np.ndarray
    action: np.ndarray
    meta: dict[str, Any]

    def __len__(self) -> int:
        return len(self.observation)


def from_records(records: Iterable[Mapping[str, Any]], axis: str
                 ) -> tuple[np.ndarray, np.ndarray]:
    """The start of every stage about ``axis`` after an episode's first, from ``record="full"``
    episode records: (observations [N, 61], the actions held there [N, 20]).

    A first stage starts at a settled reset, which the plain start already is."""
    obs_rows, act_rows = [], []
    for record in records:
        traj = record["trajectory"]
        if "observation" not in traj or "action" not in traj:
            raise ValueError("hand-overs need record='full' episodes (observations, actions)")
        obs, act = np.asarray(traj["observation"]), np.asarray(traj["action"])
        t = 0
        for k, stage in enumerate(record["stages"]):
            if k > 0 and stage["axis"] == axis and 1 <= t < len(obs):
                obs_rows.append(obs[t])
                act_rows.append(act[t - 1])
            t += int(stage["steps"])
    return (np.asarray(obs_rows, np.float64).reshape(-1, OBS_DIM),
            np.asarray(act_rows, np.float64).reshape(-1, ACTION_DIM))


def save_bank(path: str | Path, observation: np.ndarray, action: np.ndarray,
              meta: Mapping[str, Any]) -> Path:
    """Write a bank (validated as ``load_bank`` reads it)."""
    bank = _checked(np.asarray(observation, np.float64), np.asarray(action, np.float64),
                    {**meta, "format": BANK_FORMAT}, str(path))
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    with out.open("wb") as f:  # an open file: np.savez would append ".npz" to a bare name
        np.savez_compressed(f, observation=bank.observation, action=bank.action,
                            meta=np.array(json.dumps(bank.meta, sort_keys=True)))
    return out


def load_bank(path: str | Path) -> Bank:
    """Read and check a bank; a missing or malformed one is a ValueError naming the file."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: no hand-over bank (record one: python -m trainer "
                                "handovers --axis y --out PATH)")
    try:
        with np.load(p, allow_pickle=False) as data:
            observation, action = data["observation"], data["action"]
            meta = json.loads(str(data["meta"]))
    except (KeyError, ValueError, OSError) as exc:
        raise ValueError(f"{p}: not a hand-over bank ({exc})") from exc
    return _checked(observation, action, meta, str(p))


def _checked(observation: np.ndarray, action: np.ndarray, meta: dict[str, Any],
             where: str) -> Bank:
    if observation.ndim != 2 or observation.shape[1] != OBS_DIM or not len(observation):
        raise ValueError(f"{where}: observation must be [N > 0, {OBS_DIM}], "
                         f"got {list(observation.shape)}")
    if action.shape != (len(observation), ACTION_DIM):
        raise ValueError(f"{where}: action must be [{len(observation)}, {ACTION_DIM}], "
                         f"got {list(action.shape)}")
    if not (np.isfinite(observation).all() and np.isfinite(action).all()):
        raise ValueError(f"{where}: the bank holds non-finite values")
    if np.abs(action).max() > 1.0:
        raise ValueError(f"{where}: actions must lie in [-1, 1]")
    if meta.get("format") != BANK_FORMAT or meta.get("axis") not in ("x", "y", "z"):
        raise ValueError(f"{where}: meta must give format {BANK_FORMAT} and an axis, got "
                         f"{ {k: meta.get(k) for k in ('format', 'axis')} }")
    return Bank(observation, action, dict(meta))
