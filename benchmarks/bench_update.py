"""Cost of one DDPG update (actor + critic, Adam) by batch size, precision and Adam kernel.

All variants run in this one process on the same synthetic batches, interleaved
round by round, one torch thread (the learner's setting); the median time per
update gives each variant's ratio to the faithful one (batch 256, fp32, per-tensor
Adam), per update and per sample.

    python benchmarks/bench_update.py [--rounds 5] [--updates 20]
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from trainer.her.config import TrainConfig
from trainer.her.ddpg import DDPGLearner, synthetic_batch

VARIANTS = [  # (batch, bf16, adam)
    (256, False, "single"), (256, False, "foreach"), (256, False, "fused"),
    (256, True, "foreach"), (1024, False, "foreach"), (1024, True, "foreach"),
    (1024, True, "fused"), (2048, True, "foreach"),
]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--updates", type=int, default=20)
    args = ap.parse_args()
    torch.set_num_threads(1)
    learners, batches = {}, {}
    for v in VARIANTS:
        batch, bf16, adam = v
        learners[v] = DDPGLearner(TrainConfig(batch_size=batch, bf16=bf16, adam=adam))
        batches[v] = synthetic_batch(batch, seed=batch)
        learners[v].update(batches[v])  # warm-up: allocations, autocast caches
    times: dict[tuple, list[float]] = {v: [] for v in VARIANTS}
    for _ in range(args.rounds):
        for v in VARIANTS:
            t0 = time.perf_counter()
            for _ in range(args.updates):
                learners[v].update(batches[v])
            times[v].append((time.perf_counter() - t0) / args.updates)
    base = statistics.median(times[VARIANTS[0]])
    print(f"{'batch':>5} {'bf16':>5} {'adam':>8} {'ms/update':>10} {'x faithful':>11} "
          f"{'per-sample x':>13}")
    for v in VARIANTS:
        med = statistics.median(times[v])
        print(f"{v[0]:>5} {v[1]!s:>5} {v[2]:>8} {med * 1e3:>10.2f} {med / base:>11.2f} "
              f"{(med / v[0]) / (base / 256):>13.2f}")
    print(f"(median of {args.rounds} rounds x {args.updates} updates, one torch thread)")


if __name__ == "__main__":
    main()
