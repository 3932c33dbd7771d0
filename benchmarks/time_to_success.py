"""Env steps and wall time until a run's test success first reaches a bar.

Reads a run's ``progress.csv`` (test success over ``n_test_episodes`` per epoch)
and reports the first epoch whose mean over the last ``--smooth`` epochs reaches
``--bar``, with the run's config from its manifest. Wall time is the trainer's
own clock (time spent in epochs, so pauses between resumed sessions are excluded).

    python benchmarks/time_to_success.py models/rotate-z [--bar 0.9] [--smooth 3]
"""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

import numpy as np


def first_reaching(rows: list[dict[str, float]], bar: float, smooth: int) -> dict | None:
    succ = np.array([r["test_success"] for r in rows])
    for i in range(smooth - 1, len(rows)):
        if succ[i - smooth + 1 : i + 1].mean() >= bar:
            return rows[i]
    return None


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("model_dir")
    ap.add_argument("--bar", type=float, default=0.9)
    ap.add_argument("--smooth", type=int, default=3)
    args = ap.parse_args()
    model = Path(args.model_dir)
    with (model / "progress.csv").open() as f:
        rows = [{k: float(v) for k, v in r.items()} for r in csv.DictReader(f)]
    cfg = json.loads((model / "manifest.json").read_text())["config"]
    keys = ("n_envs", "n_workers", "n_cycles", "n_batches", "batch_size", "overlap",
            "torch_threads", "n_test_episodes")
    print("config:", ", ".join(f"{k}={cfg[k]}" for k in keys))
    hit = first_reaching(rows, args.bar, args.smooth)
    last = rows[-1]
    if hit is None:
        print(f"not reached: mean-of-{args.smooth} test success < {args.bar} through "
              f"{int(last['env_steps'])} env steps ({last['wall_s'] / 3600:.2f} h)")
        return
    print(f"mean-of-{args.smooth} test success >= {args.bar} at epoch {int(hit['epoch'])}: "
          f"{int(hit['env_steps'])} env steps, {hit['wall_s'] / 60:.1f} min of training "
          f"({hit['env_steps'] / hit['wall_s']:.0f} env steps/s)")


if __name__ == "__main__":
    main()
