"""Where each chained stage starts, against where its primitive learned to start.

The paper blames the fall from one rotation to three on stage starts the primitives
never saw in training: the cube left tilted on an edge by an x or y stage, off its
nominal pose by the previous stage's error, still moving. Chain-aware primitives
(trained from that distribution) are only worth their compute if the gap is real, so
this measures it on the test set before anything is trained:

- ``tilt``: the angle to the nearest face-down pose (0 when a face lies flat on the
  palm, up to ~0.96 rad on a corner). Every primitive's training start is flat up to
  the palm's own settling tilt.
- ``tipped``: the angle of the cube's own z axis from upright (0 upright, pi/2 flat on a
  side face, pi upside down). ``tilt`` calls a cube flat on any face flat; the primitives
  all trained upright, and ``planner.starts_tilted`` routes by this one.
- ``offset``: the angle from the stage's nominal start (the previous stage's goal,
  or the settled start for the first stage) to where the cube actually is.
- ``spin``: the cube's angular speed (rad/s) at the stage's first step, read from the
  observation (training starts come after a 10-step settle with the hand at rest).
- ``hand``: how far the fingers are from a training start: the RMS over the 24 joints of
  their angle from the episode's own settled reset (rad), which is where every training
  episode starts them. A stage after the first starts wherever the last one left them,
  with a cube that may look like a training start's. For training starts it is the RMS
  from the mean of the resets measured (their own spread).
- ``fingers``: the RMS joint speed (rad/s) at the stage's first step.

Episodes run open loop through the chained executor (``record="full"``), every stage on
its plain primitive (``tilted_stages="plain"``, whatever else is loaded), so these are
exactly the poses the paper's method hands to each stage.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from trainer.backends import BACKENDS
from trainer.evaluation.runners import Runner, available_models, make_runner, run_requests
from trainer.evaluation.testset import Case, load_testset
from trainer.hand.constants import CUBE_QVEL, JOINT_QPOS, JOINT_QVEL, PRIMITIVE_AXES
from trainer.rotation.quaternion import angle_between, tilt, tipped

QUANTITIES = ("tilt", "tipped", "offset", "spin", "hand", "fingers")
BINS: dict[str, np.ndarray] = {
    "tilt": np.linspace(0.0, 1.0, 26),
    "tipped": np.linspace(0.0, np.pi, 37),
    "offset": np.linspace(0.0, 1.5, 31),
    "spin": np.linspace(0.0, 6.0, 31),
    "hand": np.linspace(0.0, 0.6, 31),
    "fingers": np.linspace(0.0, 3.0, 31),
}
"""Histogram edges per quantity; values past the last edge count in the last bin."""
ANGULAR = slice(CUBE_QVEL.start + 3, CUBE_QVEL.stop)
"""The cube's angular velocity inside the observation (body frame; its norm is the speed)."""


def stage_starts(record: dict[str, Any]) -> list[dict[str, Any]]:
    """Per stage of one ``record="full"`` episode record: where it started, how it ended."""
    traj = record["trajectory"]
    if "observation" not in traj:
        raise ValueError("stage starts need a record='full' episode (observations)")
    quats = np.asarray(traj["quaternion"], np.float64)
    obs = np.asarray(traj["observation"], np.float64)
    nominal = np.asarray(record["initial"], np.float64)
    reset = obs[0, JOINT_QPOS]
    out, t = [], 0
    for k, stage in enumerate(record["stages"]):
        if t >= len(quats):
            break
        q = quats[t]
        out.append({
            "stage": k + 1, "axis": stage["axis"], "angle": float(stage["angle"]),
            "tilt": tilt(q), "tipped": tipped(q), "offset": float(angle_between(q, nominal)),
            "spin": float(np.linalg.norm(obs[t, ANGULAR])),
            "hand": _rms(obs[t, JOINT_QPOS] - reset), "fingers": _rms(obs[t, JOINT_QVEL]),
            "success": bool(stage["success"]), "angle_error": float(stage["angle_error"]),
        })
        t += int(stage["steps"])
        nominal = np.asarray(stage["goal"], np.float64)
    return out


def _rms(v: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(v))))


def training_starts(task: str, episodes: int, seed: int = 10_000_000) -> list[dict[str, float]]:
    """The same quantities at the reset of ``episodes`` seeded episodes of a training task."""
    from trainer.hand.env import make_env

    env = make_env(task)
    out, joints = [], []
    for i in range(episodes):
        obs = env.reset(seed=seed + i)[0]["observation"]
        q = env.cube_pose()[3:]
        joints.append(obs[JOINT_QPOS])
        out.append({"tilt": tilt(q), "tipped": tipped(q), "offset": 0.0,
                    "spin": float(np.linalg.norm(obs[ANGULAR])),
                    "fingers": _rms(obs[JOINT_QVEL])})
    env.close()
    mean = np.mean(joints, axis=0) if joints else None
    for row, j in zip(out, joints, strict=True):
        row["hand"] = _rms(j - mean)
    return out


def histogram(values: Iterable[float], quantity: str) -> dict[str, Any]:
    """Counts over ``BINS[quantity]`` (overflow in the last bin) and the quantiles."""
    v = np.asarray(list(values), np.float64)
    edges = BINS[quantity]
    counts = np.histogram(np.clip(v, edges[0], edges[-1]), bins=edges)[0]
    q = np.quantile(v, [0.5, 0.9, 0.99]).tolist() if len(v) else [None] * 3
    return {"edges": edges.tolist(), "counts": counts.tolist(), "n": len(v),
            "median": q[0], "p90": q[1], "p99": q[2]}


def success_by_thirds(rows: Sequence[dict[str, Any]], quantity: str) -> list[dict[str, Any]]:
    """Stage success in each third of ``rows`` ranked by ``quantity``: whether a start
    that differs more from training is a stage that fails more (a cause to train for)."""
    ranked = sorted(rows, key=lambda r: r[quantity])
    thirds = np.array_split(np.arange(len(ranked)), 3)
    return [{"from": ranked[int(ix[0])][quantity], "to": ranked[int(ix[-1])][quantity],
             "n": len(ix), "success": float(np.mean([ranked[int(i)]["success"] for i in ix]))}
            for ix in thirds if len(ix)]


def summarize(groups: dict[str, list[dict[str, Any]]]) -> dict[str, Any]:
    """Histograms of every quantity per group, plus stage success for chained groups."""
    out: dict[str, Any] = {}
    for name, rows in groups.items():
        entry: dict[str, Any] = {q: histogram((r[q] for r in rows), q) for q in QUANTITIES}
        if rows and "success" in rows[0]:
            entry["stage_success"] = float(np.mean([r["success"] for r in rows]))
            if len({r["hand"] for r in rows}) > 1:  # a first stage starts at the reset itself
                entry["success_by_hand"] = success_by_thirds(rows, "hand")
        out[name] = entry
    return out


def plot(summary: dict[str, Any], path: str | Path, title: str = "") -> None:
    """One panel per quantity, one step histogram (as a density) per group."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, grid = plt.subplots(2, len(QUANTITIES) // 2, figsize=(15, 7.2), dpi=110)
    axes = grid.ravel()
    units = {"tilt": "rad from face-down", "tipped": "rad, own z axis from upright",
             "offset": "rad from nominal start",
             "spin": "rad/s at the stage's first step",
             "hand": "rad RMS, joints from the settled reset",
             "fingers": "rad/s RMS, joint speed"}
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


def measure(cases: Sequence[Case], runner: Runner, parallel: int = 1, chunk: int = 16,
            progress: bool = True) -> dict[str, list[dict[str, Any]]]:
    """Run ``cases`` open loop (full records) and group stage starts by suite, sequence, stage.

    Group names read ``"<suite> <sequence> stage <k> (<axis>)"``.
    """
    from trainer.chain.request import PLAIN_TILTED, EpisodeRequest

    requests = [EpisodeRequest(rotation=c.rotation, seed=c.seed, sequence=c.sequence,
                               mode="open_loop", record="full", tilted_stages=PLAIN_TILTED)
                for c in cases]
    records = run_requests(requests, runner, parallel, chunk, progress, desc="start-poses")
    groups: dict[str, list[dict[str, Any]]] = {}
    for case, record in zip(cases, records, strict=True):
        for row in stage_starts(record):
            key = f"{case.suite} {case.sequence} stage {row['stage']} ({row['axis']})"
            groups.setdefault(key, []).append(row)
    return dict(sorted(groups.items()))


def run_start_poses(models_dir: str | Path, sequences: Sequence[str], out_dir: str | Path, *,
                    suites: Sequence[str] = ("xyz",), n_rotations: int = 3,
                    limit: int | None = 100, training_episodes: int = 200,
                    backend: str = "local", workers: int = 1, address: str | None = None,
                    testset: str | Path | None = None, progress: bool = True) -> dict[str, Any]:
    """Measure chained stage starts of ``sequences`` and the primitives' training starts."""
    models = available_models(models_dir)
    cases = [c for c in load_testset(testset, limit) if c.sequence in sequences
             and c.suite in suites and c.n_rotations == n_rotations]
    if not cases:
        raise ValueError(f"no test cases for sequences {list(sequences)}, suites "
                         f"{list(suites)}, {n_rotations} rotations")
    with make_runner(backend, models_dir, workers, address) as (runner, parallel):
        groups = measure(cases, runner, parallel, progress=progress)
    for task in sorted({m["task"] for m in models.values() if m["task"] in PRIMITIVE_AXES}):
        groups[f"{task} training start"] = training_starts(task, training_episodes)
    summary = summarize(groups)
    meta = {"command": "python -m trainer start-poses " + " ".join(
                [f"--sequences {','.join(sequences)}", f"--suites {','.join(suites)}",
                 f"--n-rotations {n_rotations}", f"--limit {limit}"]),
            "cases": len(cases), "models": {k: v["sha256"] for k, v in models.items()},
            "title": f"Stage starts of {n_rotations}-rotation goals "
                     f"({', '.join(sequences)}), open loop, vs training starts"}
    write(summary, meta, out_dir)
    return {"meta": meta, "groups": summary}


def format_summary(summary: dict[str, Any]) -> str:
    """One line per group: median and p90 of each quantity, and stage success."""
    lines = [f"{'group':<34} {'n':>5} " + " ".join(f"{q + ' p50/p90':>16}" for q in QUANTITIES)
             + "  stage ok"]
    for name, entry in summary.items():
        cells = " ".join(f"{entry[q]['median']:>7.2f}/{entry[q]['p90']:<8.2f}" for q in QUANTITIES)
        ok = f"{100 * entry['stage_success']:7.1f}%" if "stage_success" in entry else ""
        lines.append(f"{name:<34} {entry['tilt']['n']:>5} {cells} {ok}")
        if entry.get("success_by_hand"):
            lines.append(f"{'':<34} stage success by hand third: " + ", ".join(
                f"{t['from']:.2f}-{t['to']:.2f} rad {100 * t['success']:.0f}% ({t['n']})"
                for t in entry["success_by_hand"]))
    return "\n".join(lines)


def cmd_start_poses(args: argparse.Namespace) -> int:
    result = run_start_poses(
        args.models, args.sequences.split(","), args.out, suites=args.suites.split(","),
        n_rotations=args.n_rotations, limit=args.limit, training_episodes=args.training_episodes,
        backend=args.backend, workers=args.workers, address=args.address,
        testset=args.testset, progress=not args.no_progress)
    print(format_summary(result["groups"]))
    print(f"wrote {Path(args.out) / 'start_poses.json'} and .png")
    return 0


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``start-poses`` on ``trainer.cli``'s parser."""
    p = subparsers.add_parser("start-poses", help="where chained stages start vs training starts",
                              description=__doc__.split("\n\n")[0])
    p.add_argument("--models", default="models", help="directory of model directories")
    p.add_argument("--sequences", default="zyz,zxz", help="comma-separated proper sequences")
    p.add_argument("--suites", default="xyz", help="comma-separated: xyz, parallel")
    p.add_argument("--n-rotations", type=int, choices=(1, 2, 3), default=3)
    p.add_argument("--limit", type=int, default=100, help="first N cases of every cell")
    p.add_argument("--training-episodes", type=int, default=200,
                   help="resets of each primitive's training task to compare with")
    p.add_argument("--workers", type=int, default=1, help="worker processes / Ray actors")
    p.add_argument("--backend", choices=BACKENDS, default="local")
    p.add_argument("--address", default=None, help="Ray cluster address (default: start one)")
    p.add_argument("--testset", default=None, help="test set file (default: the packaged one)")
    p.add_argument("--out", default="results/start_poses", help="output directory")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_start_poses)
    return p
