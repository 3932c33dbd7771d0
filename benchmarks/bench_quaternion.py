"""The quaternion helpers' scalar paths against their vectorised paths, in one process.

The chain calls ``angle_between`` twice every env step (the read-out and the stage's
hold) and the planner calls it and ``quat_mul`` thousands of times an episode, always on
single quaternions, where numpy's per-call overhead is most of the cost. One quaternion
takes plain-float paths that give the vectorised paths' bits (``tests/test_quaternion.py``);
this times both sides on the same pairs, interleaved round by round, and prints the
median ratio (vectorised / scalar: how many times faster the scalar path is).

    python benchmarks/bench_quaternion.py [--rounds 7] [--calls 20000]
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from trainer.rotation.quaternion import angle_between, quat_mul


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rounds", type=int, default=7)
    p.add_argument("--calls", type=int, default=20_000)
    args = p.parse_args()
    rng = np.random.default_rng(0)
    one = [(rng.normal(size=4), rng.normal(size=4)) for _ in range(args.calls)]
    batch = [(a[None], b[None]) for a, b in one]  # shape (1, 4): the vectorised path
    ratios: dict[str, list[float]] = {"angle_between": [], "quat_mul": []}
    for _ in range(args.rounds):
        for name, fn in (("angle_between", angle_between), ("quat_mul", quat_mul)):
            t0 = time.perf_counter()
            for a, b in batch:
                fn(a, b)
            t1 = time.perf_counter()
            for a, b in one:
                fn(a, b)
            t2 = time.perf_counter()
            ratios[name].append((t1 - t0) / (t2 - t1))
    for name, r in ratios.items():
        print(f"{name}: scalar path {statistics.median(r):.1f}x the vectorised one "
              f"(median of {args.rounds} rounds of {args.calls} calls; range "
              f"{min(r):.1f}-{max(r):.1f})")


if __name__ == "__main__":
    main()
