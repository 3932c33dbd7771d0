"""What the measured planner costs an episode: its share of ``/episode``'s time.

The planner scores every proper and Tait-Bryan sequence over the loaded primitives, each
stage's four moves and each move's candidate models, before the first stage and after
every stage of a ``converge`` episode. This runs the service's default episode (z-y-z,
``converge``, ``aware``, the shipped models and their stage tables) on uniformly random
goals, one at a time in this process, and times the planner's calls (``plan``, ``moves``,
``primitive``) inside each episode against the episode's whole wall time. The issue's
bar: the planner adds no more than 5% of an episode's median time.

    python benchmarks/bench_planner.py [--episodes 20] [--models models]
"""

from __future__ import annotations

import argparse
import functools
import statistics
import time
from typing import Any

import numpy as np

from trainer.chain.executor import Executor
from trainer.chain.planner import Planner
from trainer.chain.request import EpisodeRequest
from trainer.evaluation.runners import load_models
from trainer.rotation.quaternion import canonical

SEED_BASE = 43_000_000
"""Goals and env seeds of their own (no test set, dev set or robustness goal)."""
TIMED = ("plan", "moves", "primitive")


def uniform_goal(rng: np.random.Generator) -> tuple[float, ...]:
    q = rng.normal(size=4)
    return tuple(float(v) for v in canonical(q / np.linalg.norm(q)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--models", default="models")
    args = ap.parse_args()

    import torch

    torch.set_num_threads(1)
    executor = Executor(load_models(args.models))
    spent = [0.0]
    originals: dict[str, Any] = {}
    for name in TIMED:
        original = getattr(Planner, name)
        originals[name] = original

        @functools.wraps(original)
        def timed(self: Planner, *a: Any, _f: Any = original, **k: Any) -> Any:
            t0 = time.perf_counter()
            try:
                return _f(self, *a, **k)
            finally:
                spent[0] += time.perf_counter() - t0
        setattr(Planner, name, timed)
    shares, walls, plans, stages = [], [], [], []
    try:
        for i in range(args.episodes):
            rng = np.random.default_rng([SEED_BASE, i])
            req = EpisodeRequest(rotation=uniform_goal(rng), seed=SEED_BASE + i,
                                 sequence="zyz", mode="converge", tilted_stages="aware",
                                 record="summary")
            spent[0] = 0.0
            t0 = time.perf_counter()
            rec = executor.run(req)
            wall = time.perf_counter() - t0
            walls.append(wall)
            plans.append(spent[0])
            shares.append(spent[0] / wall)
            stages.append(len(rec.stages))
    finally:
        for name, original in originals.items():
            setattr(Planner, name, original)
    print(f"{args.episodes} episodes (z-y-z, converge, aware), {statistics.median(stages):.0f} "
          f"stages median")
    print(f"episode wall  median {1000 * statistics.median(walls):.1f} ms")
    print(f"planner time  median {1000 * statistics.median(plans):.1f} ms")
    print(f"planner share median {100 * statistics.median(shares):.2f}%, "
          f"max {100 * max(shares):.2f}%; ratio of medians "
          f"{statistics.median(plans) / statistics.median(walls):.4f} (bar: 0.05)")


if __name__ == "__main__":
    main()
