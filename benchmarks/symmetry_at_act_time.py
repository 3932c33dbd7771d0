"""A policy trained on raw inputs, acting on symmetric ones: same episodes, both ways.

``--symmetric`` training feeds the networks one input per physical pose of the cube
(``trainer.her.symmetry``). Before training anything that way, this asks what the
relabelling does to a policy that never saw it: each model runs the same held-out
episodes (``trainer evaluate``'s seeds) with its raw inputs and with the symmetric ones,
and the two success rates and their paired difference are printed.

    python benchmarks/symmetry_at_act_time.py models/rotate-z models/rotate-x --episodes 200
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from trainer.evaluation.held_out import SELECTION_SEED_BASE


def _run(model: str, seeds: list[int], symmetric: bool) -> list[float]:
    import torch

    from trainer.hand.constants import EPISODE_STEPS
    from trainer.hand.env import make_env
    from trainer.her.rollout import run_episodes
    from trainer.policy import Policy

    torch.set_num_threads(1)
    policy = Policy.load(model)
    policy.symmetric = symmetric
    envs = [make_env(policy.task) for _ in range(10)]
    out: list[float] = []
    for i in range(0, len(seeds), len(envs)):
        chunk = seeds[i:i + len(envs)]
        out += run_episodes(envs[:len(chunk)], policy.act, EPISODE_STEPS, seeds=chunk)[
            "success"].tolist()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("models", nargs="+")
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    seeds = list(range(SELECTION_SEED_BASE, SELECTION_SEED_BASE + args.episodes))
    parts = [seeds[i::args.workers] for i in range(args.workers)]
    with ProcessPoolExecutor(args.workers, mp_context=mp.get_context("spawn")) as ex:
        for model in args.models:
            res = {}
            for sym in (False, True):
                runs = ex.map(_run, [model] * len(parts), parts, [sym] * len(parts))
                res[sym] = np.concatenate([np.asarray(r) for r in runs])
            diff = res[True] - res[False]
            print(f"{model}: raw {res[False].mean():.1%}, symmetric {res[True].mean():.1%} "
                  f"(paired difference {diff.mean():+.1%}, {int((diff > 0).sum())} episodes "
                  f"won, {int((diff < 0).sum())} lost, of {len(diff)})")


if __name__ == "__main__":
    main()
