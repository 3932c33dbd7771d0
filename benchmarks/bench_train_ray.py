"""Training throughput on the Ray backend: env steps/s, local pool vs Ray actors (1 and 2).

The same short config (``--preset``, RotateZ, two epochs of ``--steps`` env steps,
4 test episodes each) trains with 1 and 2 env workers, each on the local process
pool and as actors on one local Ray instance (2 CPUs, started once and not timed),
in this one process, rounds interleaved so drift of a shared machine hits all
alike. Reported per configuration: the median env steps/s of the second epoch
(steady state: updates, weights out and episodes back, test episodes included;
the rate ``progress.csv`` gets), the median start-up (how much longer the first
epoch took: it waits for the workers' processes or actors, their imports and
envs, which start in the background), and the ratios Ray / local for the same worker count and
each to one local worker. Runs with the same worker count must be identical
whatever the backend; the script checks that on every round's progress rows.

    python benchmarks/bench_train_ray.py [--preset fast] [--steps 8000] [--rounds 3]
"""

from __future__ import annotations

import argparse
import csv
import statistics
import tempfile
import warnings
from pathlib import Path

warnings.filterwarnings("ignore")

CONFIGS = [("local", 1), ("ray", 1), ("local", 2), ("ray", 2)]
SAME = ("test_angle_error", "critic_loss", "actor_loss", "buffer_episodes")


def run_once(preset: str, steps: int, backend: str,
             workers: int) -> tuple[float, float, list[dict]]:
    """(env steps/s of the second epoch, first epoch's extra seconds, the progress rows)."""
    from trainer.her.presets import preset_config
    from trainer.her.train import Trainer

    base = preset_config(preset)
    cfg = preset_config(preset, task="rotate-z", total_steps=2 * steps, snapshot_every=0,
                        n_cycles=max(1, steps // (base.n_envs * base.episode_steps)),
                        n_workers=workers, n_test_episodes=4, checkpoint_every_s=1e9)
    with tempfile.TemporaryDirectory() as d:
        trainer = Trainer(cfg, d, progress=False, keep_buffer=False, backend=backend)
        trainer.run()
        with (Path(d) / "progress.csv").open() as f:
            rows = list(csv.DictReader(f))
    first, second = float(rows[0]["wall_s"]), float(rows[1]["wall_s"]) - float(rows[0]["wall_s"])
    return cfg.steps_per_epoch / second, first - second, rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--preset", default="fast", help="trainer.her.presets name (fast: 8 envs)")
    ap.add_argument("--steps", type=int, default=8000, help="env steps per run (one epoch)")
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()

    import ray

    from trainer.backends import init_ray

    init_ray(num_cpus=2)  # one instance for every Ray run; each pool joins and leaves it up
    sps: dict[tuple[str, int], list[float]] = {c: [] for c in CONFIGS}
    startup: dict[tuple[str, int], list[float]] = {c: [] for c in CONFIGS}
    identical = True
    try:
        for r in range(args.rounds):
            rows = {}
            for backend, workers in CONFIGS:
                s, up, rows[backend, workers] = run_once(args.preset, args.steps, backend, workers)
                sps[backend, workers].append(s)
                startup[backend, workers].append(up)
            for workers in (1, 2):
                same = all(a[k] == b[k] for a, b in zip(rows["local", workers],
                                                        rows["ray", workers], strict=True)
                           for k in SAME)
                identical &= same
            print(f"round {r}: " + ", ".join(f"{b} x{w} {sps[b, w][-1]:.0f}"
                                             for b, w in CONFIGS) + " env steps/s", flush=True)
    finally:
        ray.shutdown()

    med = {c: statistics.median(v) for c, v in sps.items()}
    base = med["local", 1]
    print(f"\n{'backend':>8} {'workers':>7} {'env steps/s':>12} {'x local 1':>10} "
          f"{'x local same':>13} {'start-up s':>11}")
    for backend, workers in CONFIGS:
        c = (backend, workers)
        print(f"{backend:>8} {workers:>7} {med[c]:>12.0f} {med[c] / base:>9.2f}x "
              f"{med[c] / med['local', workers]:>12.2f}x {statistics.median(startup[c]):>11.1f}")
    print(f"(median of {args.rounds} interleaved rounds, preset {args.preset}, "
          f"{args.steps} env steps an epoch, RotateZ)")
    print(f"Ray 1 / local 1 {med['ray', 1] / med['local', 1]:.2f}x, "
          f"Ray 2 / local 2 {med['ray', 2] / med['local', 2]:.2f}x, "
          f"Ray 2 / Ray 1 {med['ray', 2] / med['ray', 1]:.2f}x")
    print("runs identical across backends for each worker count:", "yes" if identical else "NO")
    if not identical:
        raise SystemExit(1)


if __name__ == "__main__":
    main()
