"""Measured success of a policy on held-out episodes of its own task (``trainer evaluate``).

What ``trainer ship`` compares a candidate by, and what a manifest records under
``evaluations``; the paper's tables are the other evaluation (``paper_tables``).

Training envs are seeded from small integers; evaluation episodes are reset with seeds
from one of two disjoint ranges, one per episode, so a result names exactly the episodes it
ran and any machine can rerun them. ``SELECTION_SEED_BASE`` (1,000,000 on) is where
``ship`` chooses among a run's candidate, snapshots and the shipped policy;
``REPORT_SEED_BASE`` (5,000,000 on, clear of the test sets' env seeds too: 2,000,000 +
100,000 a draw) is where the chosen policy's figure is measured, once, and never chooses
anything. A success is ``trainer.readout``'s: within 0.1 rad at the end,
held for the last 25 steps, not dropped.
"""

from __future__ import annotations

import itertools
import multiprocessing as mp
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from trainer.files import write_json
from trainer.hand.constants import EPISODE_STEPS
from trainer.hand.env import make_env
from trainer.her.rollout import run_episodes
from trainer.policy import MANIFEST, Policy, read_manifest
from trainer.readout import READOUT

SELECTION_SEED_BASE = 1_000_000
"""Seeds ``ship`` chooses on (they chose every shipped model before the report range existed)."""
REPORT_SEED_BASE = 5_000_000
"""Seeds a manifest's figure is measured on; nothing is chosen on them."""
SEED_RANGES = {"selection": SELECTION_SEED_BASE, "report": REPORT_SEED_BASE}
MAX_EPISODES = SEED_RANGES["report"] - SEED_RANGES["selection"]
"""More episodes than this from the selection base would run into the report seeds."""
EVALUATION_KEYS = {"report": "evaluations", "selection": "selection_evaluations"}
"""Where a manifest keeps an evaluation by its seed range: the report figure under
``evaluations`` (what tables and ``/models`` read), what chose under
``selection_evaluations``."""
BATCH = 10  # episodes stepped side by side, the policy queried once per step for all
ANGLE_BINS = (0.0, np.pi / 4, np.pi / 2, 3 * np.pi / 4, np.pi)
"""Bins of the goal's rotation from the settled start; the last one includes pi."""
PER_EPISODE = ("success", "paper_success", "angle_error", "goal_angle", "dropped")


def seed_range(base: int, episodes: int) -> list[int]:
    """The first and last seed of ``episodes`` episodes from ``base``: a result's ``seeds``."""
    return [base, base + episodes - 1]


def seed_role(first_seed: int) -> str | None:
    """The range (``"selection"`` or ``"report"``) a recorded first seed opens, else None."""
    return next((role for role, base in SEED_RANGES.items() if base == first_seed), None)


def evaluation_key(first_seed: int) -> str:
    """The manifest key an evaluation from ``first_seed`` is kept under (``EVALUATION_KEYS``);
    a ValueError for a first seed that opens neither range (such a result is not recorded)."""
    role = seed_role(first_seed)
    if role is None:
        raise ValueError(f"only an evaluation on the report seeds ({REPORT_SEED_BASE} on) or "
                         f"the selection seeds ({SELECTION_SEED_BASE} on) is recorded, not "
                         f"one from seed {first_seed}")
    return EVALUATION_KEYS[role]


def _run_seeds(model_dir: str, task: str, seeds: list[int]) -> dict[str, list[float]]:
    import torch

    torch.set_num_threads(1)
    policy = Policy.load(model_dir)
    envs = [make_env(task) for _ in range(min(BATCH, len(seeds)))]
    out: dict[str, list[float]] = {k: [] for k in PER_EPISODE}
    for i in range(0, len(seeds), len(envs)):
        chunk = seeds[i : i + len(envs)]
        res = run_episodes(envs[: len(chunk)], policy.act, EPISODE_STEPS, seeds=chunk)
        for k in PER_EPISODE:
            out[k] += np.asarray(res[k], np.float64).tolist()
    return out


def binned_report(success: np.ndarray, angle_error: np.ndarray, goal_angle: np.ndarray,
                  dropped: np.ndarray) -> list[dict[str, Any]]:
    """Success, mean final error and drops by the size of the rotation asked for.

    A primitive that fails mostly on large goals needs another training regime than
    one that drops the cube, and a single success rate hides which it is.
    """
    rows = []
    for lo, hi in itertools.pairwise(ANGLE_BINS):
        last = hi == ANGLE_BINS[-1]
        sel = (goal_angle >= lo) & ((goal_angle <= hi) if last else (goal_angle < hi))
        n = int(sel.sum())
        rows.append({
            "goal_angle": [round(lo, 4), round(hi, 4)], "episodes": n,
            "success_rate": float(success[sel].mean()) if n else None,
            "mean_angle_error": float(angle_error[sel].mean()) if n else None,
            "drop_rate": float(dropped[sel].mean()) if n else None,
        })
    return rows


def format_report(result: dict[str, Any]) -> str:
    lines = [f"{'|goal angle| (rad)':>18} {'episodes':>8} {'success':>8} {'mean err':>9} "
             f"{'drops':>6}"]
    for row in result["bins"]:
        lo, hi = row["goal_angle"]
        if not row["episodes"]:
            lines.append(f"{f'[{lo:.2f}, {hi:.2f})':>18} {0:>8}")
            continue
        lines.append(f"{f'[{lo:.2f}, {hi:.2f})':>18} {row['episodes']:>8} "
                     f"{row['success_rate']:>8.1%} {row['mean_angle_error']:>9.3f} "
                     f"{row['drop_rate']:>6.1%}")
    lines.append(f"{'all':>18} {result['episodes']:>8} {result['success_rate']:>8.1%} "
                 f"{result['mean_angle_error']:>9.3f} {result['drop_rate']:>6.1%}")
    return "\n".join(lines)


def evaluate_policy(model_dir: str | Path, episodes: int = 100, workers: int = 1,
                    task: str | None = None, seed_base: int = REPORT_SEED_BASE) -> dict[str, Any]:
    """Deterministic episodes on the policy's task, read by ``trainer.readout``."""
    if not 1 <= episodes <= MAX_EPISODES:
        raise ValueError(f"episodes must be in 1..{MAX_EPISODES} (the seed ranges are that "
                         f"far apart), got {episodes}")
    manifest = read_manifest(model_dir)
    task = task or manifest["task"]
    seeds = list(range(seed_base, seed_base + episodes))
    t0 = time.monotonic()
    if workers <= 1:
        parts = [_run_seeds(str(model_dir), task, seeds)]
    else:
        chunks = [seeds[i::workers] for i in range(workers)]
        # spawn, as every other pool here: forking after torch has started its threads
        # can deadlock the child
        with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as ex:
            parts = list(ex.map(_run_seeds, [str(model_dir)] * workers, [task] * workers, chunks))
        order = np.argsort(np.concatenate(chunks))
        parts = [{k: np.concatenate([p[k] for p in parts])[order].tolist() for k in parts[0]}]
    succ = np.array(parts[0]["success"], bool)
    paper = np.array(parts[0]["paper_success"], bool)
    err = np.array(parts[0]["angle_error"])
    goal_angle = np.array(parts[0]["goal_angle"])
    dropped = np.array(parts[0]["dropped"], bool)
    return {
        "task": task,
        "episodes": episodes,
        "seeds": seed_range(seed_base, episodes),
        "seed_range": seed_role(seed_base) or "other",
        "readout": READOUT,
        "success_rate": float(succ.mean()),
        "successes": int(succ.sum()),
        "paper_success_rate": float(paper.mean()),
        "mean_angle_error": float(err.mean()),
        "median_angle_error": float(np.median(err)),
        "drop_rate": float(dropped.mean()),
        "bins": binned_report(succ, err, goal_angle, dropped),
        "wall_s": round(time.monotonic() - t0, 1),
        "sha256": manifest["sha256"],
    }


def record_evaluation(model_dir: str | Path, result: dict[str, Any]) -> None:
    """Store a measured evaluation in the manifest (the weights, and so the hash, stay)."""
    manifest = read_manifest(model_dir)
    if result["sha256"] != manifest["sha256"]:
        raise ValueError("evaluation was measured on other weights than the manifest's")
    key = evaluation_key(result["seeds"][0] if result.get("seeds") else REPORT_SEED_BASE)
    manifest.setdefault(key, {})[result["task"]] = result
    write_json(Path(model_dir) / MANIFEST, manifest)


def report_evaluation(m: dict[str, Any], where: str) -> dict[str, Any]:
    """A manifest's evaluation on its own task, checked to be the read-out's on the report
    seeds for its own weights (ValueError otherwise)."""
    ev = (m.get("evaluations") or {}).get(m["task"])
    if ev is None or ev.get("sha256") != m["sha256"] or ev.get("readout") != READOUT \
            or ev.get("seeds", [None])[0] != REPORT_SEED_BASE:
        raise ValueError(f"{where}: its manifest has no {READOUT} evaluation of its own "
                         f"weights on the report seeds ({REPORT_SEED_BASE} on)")
    return dict(ev)
