"""Where each chained stage starts, against where its primitive learned to start.

The paper blames the fall from one rotation to three on stage starts the primitives
never saw in training: the cube left tilted on an edge by an x or y stage, off its
nominal pose by the previous stage's error, still moving. Chain-aware primitives
(trained from that distribution) are only worth their compute if the gap is real, so
this measures it on the test set before anything is trained:

- ``tilt``: the angle to the nearest face-down pose (0 when a face lies flat on the
  palm, up to ~0.96 rad on a corner). Every primitive's training start is flat up to
  the palm's own settling tilt.
- ``offset``: the angle from the stage's nominal start (the previous stage's goal,
  or the settled start for the first stage) to where the cube actually is.
- ``spin``: the cube's angular speed (rad/s) at the stage's first step, read from the
  observation (training starts come after a 10-step settle with the hand at rest).

Episodes run open loop through the chained executor (``record="full"``), so these
are exactly the poses the paper's method hands to each stage.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from trainer.hand.constants import CUBE_QVEL
from trainer.rotation.quaternion import angle_between

QUANTITIES = ("tilt", "offset", "spin")
BINS: dict[str, np.ndarray] = {
    "tilt": np.linspace(0.0, 1.0, 26),
    "offset": np.linspace(0.0, 1.5, 31),
    "spin": np.linspace(0.0, 6.0, 31),
}
"""Histogram edges per quantity; values past the last edge count in the last bin."""
ANGULAR = slice(CUBE_QVEL.start + 3, CUBE_QVEL.stop)
"""The cube's angular velocity inside the observation (body frame; its norm is the speed)."""


def tilt(q: np.ndarray) -> float:
    """Angle (rad) between the cube's nearest-to-vertical body axis and the world's vertical."""
    w, x, y, z = np.asarray(q, np.float64) / np.linalg.norm(q)
    # the third row of the rotation matrix: each body axis's world z component
    row = np.array([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)])
    return float(np.arccos(np.clip(np.abs(row).max(), 0.0, 1.0)))


def stage_starts(record: dict[str, Any]) -> list[dict[str, Any]]:
    """Per stage of one ``record="full"`` episode record: where it started, how it ended."""
    traj = record["trajectory"]
    if "observation" not in traj:
        raise ValueError("stage starts need a record='full' episode (observations)")
    quats = np.asarray(traj["quaternion"], np.float64)
    obs = np.asarray(traj["observation"], np.float64)
    nominal = np.asarray(record["initial"], np.float64)
    out, t = [], 0
    for k, stage in enumerate(record["stages"]):
        if t >= len(quats):
            break
        q = quats[t]
        out.append({
            "stage": k + 1, "axis": stage["axis"], "angle": float(stage["angle"]),
            "tilt": tilt(q), "offset": float(angle_between(q, nominal)),
            "spin": float(np.linalg.norm(obs[t, ANGULAR])),
            "success": bool(stage["success"]), "angle_error": float(stage["angle_error"]),
        })
        t += int(stage["steps"])
        nominal = np.asarray(stage["goal"], np.float64)
    return out


def training_starts(task: str, episodes: int, seed: int = 10_000_000) -> list[dict[str, float]]:
    """The same quantities at the reset of ``episodes`` seeded episodes of a training task."""
    from trainer.hand.env import make_env

    env = make_env(task)
    out = []
    for i in range(episodes):
        obs = env.reset(seed=seed + i)[0]["observation"]
        q = env.cube_pose()[3:]
        out.append({"tilt": tilt(q), "offset": 0.0,
                    "spin": float(np.linalg.norm(obs[ANGULAR]))})
    env.close()
    return out


def histogram(values: Iterable[float], quantity: str) -> dict[str, Any]:
    """Counts over ``BINS[quantity]`` (overflow in the last bin) and the quantiles."""
    v = np.asarray(list(values), np.float64)
    edges = BINS[quantity]
    counts = np.histogram(np.clip(v, edges[0], edges[-1]), bins=edges)[0]
    q = np.quantile(v, [0.5, 0.9, 0.99]).tolist() if len(v) else [None] * 3
    return {"edges": edges.tolist(), "counts": counts.tolist(), "n": len(v),
            "median": q[0], "p90": q[1], "p99": q[2]}


def summarize(groups: dict[str, list[dict[str, Any]]]) -> dict[str, Any]:
    """Histograms of every quantity per group, plus stage success for chained groups."""
    out: dict[str, Any] = {}
    for name, rows in groups.items():
        entry: dict[str, Any] = {q: histogram((r[q] for r in rows), q) for q in QUANTITIES}
        if rows and "success" in rows[0]:
            entry["stage_success"] = float(np.mean([r["success"] for r in rows]))
        out[name] = entry
    return out


def plot(summary: dict[str, Any], path: str | Path, title: str = "") -> None:
    """One panel per quantity, one step histogram (as a density) per group."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(QUANTITIES), figsize=(13, 3.8), dpi=110)
    units = {"tilt": "rad from face-down", "offset": "rad from nominal start",
             "spin": "rad/s at the stage's first step"}
    for ax, quantity in zip(axes, QUANTITIES, strict=True):
        for name, entry in summary.items():
            h = entry[quantity]
            if not h["n"]:
                continue
            counts = np.asarray(h["counts"], float) / h["n"]
            label = name if "stage_success" not in entry else \
                f"{name} ({100 * entry['stage_success']:.0f}% stage success)"
            ax.stairs(counts, h["edges"], label=label, linewidth=1.4)
        ax.set_xlabel(f"{quantity} ({units[quantity]})")
        ax.set_ylabel("fraction of stage starts")
    axes[0].legend(fontsize=7)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def write(summary: dict[str, Any], meta: dict[str, Any], out_dir: str | Path) -> Path:
    """``start_poses.json`` (histograms, quantiles, what was measured) and ``.png``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "start_poses.json").write_text(json.dumps({"meta": meta, "groups": summary},
                                                     indent=1) + "\n")
    plot(summary, out / "start_poses.png", meta.get("title", ""))
    return out


def measure(cases: list[Any], runner: Any, chunk: int = 16) -> dict[str, list[dict[str, Any]]]:
    """Run ``cases`` open loop (full records) and group stage starts by sequence and stage.

    Group names read ``"<suite> <sequence> stage <k> (<axis>)"``; only cases needing all
    three rotations are meant here (their third stage is the one the paper blames), but
    any case runs.
    """
    from trainer.chain.request import EpisodeRequest

    groups: dict[str, list[dict[str, Any]]] = {}
    for i in range(0, len(cases), chunk):
        part = cases[i:i + chunk]
        requests = [EpisodeRequest(rotation=c.rotation, seed=c.seed, sequence=c.sequence,
                                   mode="open_loop", record="full") for c in part]
        for case, record in zip(part, runner(requests), strict=True):
            for row in stage_starts(record):
                key = f"{case.suite} {case.sequence} stage {row['stage']} ({row['axis']})"
                groups.setdefault(key, []).append(row)
    return dict(sorted(groups.items()))
