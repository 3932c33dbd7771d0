"""Learning per wall hour: test success of several runs against wall time and env steps.

Each run is a ``progress.csv`` (the trainer's own per-epoch log); the curves are the
mean of the last ``--smooth`` epochs' test success, the time is the trainer's own
clock (epochs only, pauses between sessions excluded). Prints each run's time and
env steps to ``--bar`` and writes one figure with both views side by side.

    python benchmarks/learning_per_hour.py faithful=results/presets/rotate-z-faithful.csv \\
        fast=results/presets/rotate-z-fast.csv --out results/presets.png
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import numpy as np


def read(path: Path) -> dict[str, np.ndarray]:
    with path.open() as f:
        rows = list(csv.DictReader(f))
    return {k: np.array([float(r[k]) for r in rows]) for k in ("env_steps", "wall_s",
                                                                 "test_success")}


def smoothed(x: np.ndarray, k: int) -> np.ndarray:
    """Mean of the last k values at each epoch (fewer at the start)."""
    c = np.cumsum(np.insert(x, 0, 0.0))
    i = np.arange(1, len(x) + 1)
    lo = np.maximum(0, i - k)
    return (c[i] - c[lo]) / (i - lo)


def first_reaching(run: dict[str, np.ndarray], bar: float, k: int) -> int | None:
    s = smoothed(run["test_success"], k)
    hits = np.nonzero((s >= bar - 1e-9) & (np.arange(len(s)) >= k - 1))[0]
    return int(hits[0]) if len(hits) else None


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("runs", nargs="+", help="label=path/to/progress.csv")
    ap.add_argument("--bar", type=float, default=0.9)
    ap.add_argument("--smooth", type=int, default=3)
    ap.add_argument("--out", default="results/presets.png")
    ap.add_argument("--title", default="RotateZ, HER+DDPG, 2 cores")
    args = ap.parse_args()
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_t, ax_s) = plt.subplots(1, 2, figsize=(11, 4), dpi=110, sharey=True)
    for spec in args.runs:
        label, path = spec.rsplit("=", 1)
        run = read(Path(path))
        s = smoothed(run["test_success"], args.smooth)
        hit = first_reaching(run, args.bar, args.smooth)
        rate = run["env_steps"][-1] / run["wall_s"][-1]
        if hit is None:
            print(f"{label}: mean-of-{args.smooth} < {args.bar} through "
                  f"{run['env_steps'][-1] / 1e6:.2f}M steps, {run['wall_s'][-1] / 60:.0f} min; "
                  f"best {s.max():.2f} ({rate:.0f} env steps/s)")
        else:
            print(f"{label}: mean-of-{args.smooth} >= {args.bar} at "
                  f"{run['wall_s'][hit] / 60:.1f} min, {run['env_steps'][hit] / 1e6:.2f}M steps; "
                  f"best {s.max():.2f} ({rate:.0f} env steps/s)")
        (line,) = ax_t.plot(run["wall_s"] / 60, s, lw=2, label=f"{label} ({rate:.0f} steps/s)")
        ax_s.plot(run["env_steps"] / 1e6, s, lw=2, color=line.get_color(), label=label)
    for ax, xl in ((ax_t, "training wall time (min)"), (ax_s, "env steps (millions)")):
        ax.axhline(args.bar, color="grey", ls="--", lw=1)
        ax.set(xlabel=xl, ylim=(-0.02, 1.02))
        ax.grid(alpha=0.3)
    ax_t.set_ylabel(f"test success, mean of {args.smooth} epochs")
    ax_t.legend(loc="lower right")
    fig.suptitle(args.title)
    fig.tight_layout()
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
