"""Cost of one DDPG update (actor + critic, Adam) by batch size, precision, Adam kernel and thread.

All variants run in this one process on the same synthetic batches, interleaved
round by round, one torch thread (the learner's setting); the median time per
update gives each variant's ratio to the faithful one (batch 256, fp32, per-tensor
Adam), per update and per sample. A cycle's updates go through ``update_many`` as
in training, so ``learner_threads`` 2 (the actor's step beside the next critic step)
is timed as it runs. Wall time is what a run waits for; CPU time (``--cpu``) is what
it costs the machine, and is the steadier measure beside other work.

``--malloc`` instead times the fp32 batch-1024 update with glibc's defaults, then with
``keep_freed_memory`` (freed activations kept for the next update), in this process: CPU
time and page faults per update.

    python benchmarks/bench_update.py [--rounds 5] [--updates 20] [--variants fp32]
    python benchmarks/bench_update.py --malloc [--rounds 7]
"""

from __future__ import annotations

import argparse
import resource
import statistics
import time

import torch

from trainer.her.config import TrainConfig
from trainer.her.ddpg import DDPGLearner, keep_freed_memory, synthetic_batch

VARIANTS = [  # (batch, bf16, adam, learner_threads)
    (256, False, "single", 1), (256, False, "foreach", 1), (256, False, "fused", 1),
    (256, True, "foreach", 1), (1024, False, "foreach", 1), (1024, False, "fused", 1),
    (1024, False, "fused", 2), (1024, True, "foreach", 1), (1024, True, "fused", 1),
    (2048, True, "foreach", 1),
]
FP32 = [v for v in VARIANTS if not v[1]]


def _clock(cpu: bool) -> float:
    return time.process_time() if cpu else time.perf_counter()


def bench_variants(variants: list[tuple], rounds: int, updates: int, cpu: bool) -> None:
    learners, batches = {}, {}
    for v in variants:
        batch, bf16, adam, threads = v
        learners[v] = DDPGLearner(TrainConfig(batch_size=batch, bf16=bf16, adam=adam,
                                              learner_threads=threads))
        batches[v] = [synthetic_batch(batch, seed=batch + i) for i in range(updates)]
        learners[v].update_many(batches[v][:2])  # warm-up: allocations, autocast caches
    times: dict[tuple, list[float]] = {v: [] for v in variants}
    for _ in range(rounds):
        for v in variants:
            t0 = _clock(cpu)
            learners[v].update_many(batches[v])
            times[v].append((_clock(cpu) - t0) / updates)
    base = statistics.median(times[variants[0]])
    clock = "CPU" if cpu else "wall"
    print(f"{'batch':>5} {'bf16':>5} {'adam':>8} {'threads':>7} {clock + ' ms/update':>14} "
          f"{'x first':>8} {'per-sample x':>13}")
    for v in variants:
        med = statistics.median(times[v])
        print(f"{v[0]:>5} {v[1]!s:>5} {v[2]:>8} {v[3]:>7} {med * 1e3:>14.2f} {med / base:>8.2f} "
              f"{(med / v[0]) / (base / variants[0][0]):>13.2f}")
    print(f"(median of {rounds} rounds x {updates} updates, one torch thread per learner thread)")


def bench_malloc(rounds: int, updates: int) -> None:
    """glibc's own defaults cannot be restored once mallopt has set a threshold (setting it
    turns off glibc's dynamic threshold), so the default rounds come first, then the same
    rounds with ``keep_freed_memory``: one process, not interleaved."""
    learner = DDPGLearner(TrainConfig(batch_size=1024, adam="fused", learner_threads=1))
    batches = [synthetic_batch(1024, seed=i) for i in range(updates)]
    learner.update_many(batches[:2])
    cpu: dict[bool, list[float]] = {False: [], True: []}
    faults: dict[bool, list[float]] = {False: [], True: []}
    for keep in (False, True):
        if keep:
            keep_freed_memory()
            learner.update_many(batches[:1])  # settle the allocator in its new mode
        for _ in range(rounds):
            r0, t0 = resource.getrusage(resource.RUSAGE_SELF), time.process_time()
            learner.update_many(batches)
            r1, t1 = resource.getrusage(resource.RUSAGE_SELF), time.process_time()
            cpu[keep].append((t1 - t0) / updates)
            faults[keep].append((r1.ru_minflt - r0.ru_minflt) / updates)
    for keep, name in ((False, "glibc defaults"), (True, "keep_freed_memory")):
        print(f"{name:>18}: {statistics.median(cpu[keep]) * 1e3:7.2f} CPU ms/update, "
              f"{statistics.median(faults[keep]):7.1f} page faults/update")
    print(f"ratio {statistics.median(cpu[True]) / statistics.median(cpu[False]):.2f} "
          f"(median of {rounds} rounds x {updates} updates each, fp32, batch 1024, one thread; "
          "defaults first, then kept)")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--updates", type=int, default=20)
    ap.add_argument("--variants", choices=("all", "fp32"), default="all",
                    help="fp32: only the variants a CPU without native bf16 would run")
    ap.add_argument("--cpu", action="store_true", help="time CPU seconds, not wall seconds")
    ap.add_argument("--malloc", action="store_true", help="glibc's defaults vs keep_freed_memory")
    args = ap.parse_args()
    torch.set_num_threads(1)
    if args.malloc:
        bench_malloc(args.rounds, args.updates)
    else:
        keep_freed_memory()  # as in training
        bench_variants(FP32 if args.variants == "fp32" else VARIANTS, args.rounds, args.updates,
                       args.cpu)


if __name__ == "__main__":
    main()
