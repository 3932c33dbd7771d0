"""Measured success of a policy on its own task, with seeds training never draws.

Training envs are seeded from small integers; evaluation episodes are reset
with seeds from ``EVAL_SEED_BASE`` on, one per episode, so a result names
exactly the episodes it ran and any machine can rerun them.
"""

from __future__ import annotations

import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from trainer.checkpoint import MANIFEST, Policy, read_manifest, write_json
from trainer.rollout import run_episodes
from trainer.tasks import EPISODE_STEPS, make_env

EVAL_SEED_BASE = 1_000_000
BATCH = 10  # episodes stepped side by side, the policy queried once per step for all


def _run_seeds(model_dir: str, task: str, seeds: list[int]) -> dict[str, list[float]]:
    import torch

    torch.set_num_threads(1)
    policy = Policy.load(model_dir)
    envs = [make_env(task) for _ in range(min(BATCH, len(seeds)))]
    succ, err = [], []
    for i in range(0, len(seeds), len(envs)):
        chunk = seeds[i : i + len(envs)]
        res = run_episodes(envs[: len(chunk)], policy.act, EPISODE_STEPS, seeds=chunk)
        succ += res["success"].tolist()
        err += res["angle_error"].tolist()
    return {"success": succ, "angle_error": err}


def evaluate_policy(model_dir: str | Path, episodes: int = 100, workers: int = 1,
                    task: str | None = None, seed_base: int = EVAL_SEED_BASE) -> dict[str, Any]:
    """Deterministic episodes on the policy's task; success is read at the last step."""
    manifest = read_manifest(model_dir)
    task = task or manifest["task"]
    seeds = list(range(seed_base, seed_base + episodes))
    t0 = time.monotonic()
    if workers <= 1:
        parts = [_run_seeds(str(model_dir), task, seeds)]
    else:
        chunks = [seeds[i::workers] for i in range(workers)]
        with ProcessPoolExecutor(workers) as ex:
            parts = list(ex.map(_run_seeds, [str(model_dir)] * workers, [task] * workers, chunks))
        order = np.argsort(np.concatenate(chunks))
        parts = [{k: np.concatenate([p[k] for p in parts])[order].tolist() for k in parts[0]}]
    succ = np.array(parts[0]["success"])
    err = np.array(parts[0]["angle_error"])
    return {
        "task": task,
        "episodes": episodes,
        "seeds": [seed_base, seed_base + episodes - 1],
        "success_rate": float(succ.mean()),
        "mean_angle_error": float(err.mean()),
        "median_angle_error": float(np.median(err)),
        "wall_s": round(time.monotonic() - t0, 1),
        "sha256": manifest["sha256"],
    }


def record_evaluation(model_dir: str | Path, result: dict[str, Any]) -> None:
    """Store a measured evaluation in the manifest (the weights, and so the hash, stay)."""
    manifest = read_manifest(model_dir)
    if result["sha256"] != manifest["sha256"]:
        raise ValueError("evaluation was measured on other weights than the manifest's")
    manifest.setdefault("evaluations", {})[result["task"]] = result
    write_json(Path(model_dir) / MANIFEST, manifest)
