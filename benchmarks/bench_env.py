"""Env steps/s: the project's RotateZ vs upstream ``gymnasium.make`` vs raw ``mj_step``.

All three run in this one process, interleaved round by round on the same
action sequence, so drift of a shared machine hits them alike; we report the
median over rounds and the ratios of medians.

    python benchmarks/bench_env.py [--rounds 7] [--steps 2000]
"""

from __future__ import annotations

import argparse
import statistics
import time
import warnings

import gymnasium
import gymnasium_robotics
import mujoco
import numpy as np

warnings.filterwarnings("ignore")
from trainer.hand.env import make_env  # noqa: E402

gymnasium.register_envs(gymnasium_robotics)


def steps_per_s(step, reset, actions: np.ndarray) -> float:
    reset()
    t0 = time.perf_counter()
    for i, a in enumerate(actions):
        step(a)
        if i % 100 == 99:
            t1 = time.perf_counter()
            reset()  # resets are not steps: keep them out of the clock
            t0 += time.perf_counter() - t1
    return len(actions) / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--steps", type=int, default=2000)
    args = ap.parse_args()
    actions = np.random.default_rng(0).uniform(-1, 1, size=(args.steps, 20))

    ours = make_env("rotate-z")
    upstream = gymnasium.make("HandManipulateBlockRotateZ-v1")
    raw = make_env("rotate-z")

    def raw_step(a):
        ctrl = raw._ctrl_center + a * raw._ctrl_half
        raw.data.ctrl[:] = np.clip(ctrl, raw._ctrl_lo, raw._ctrl_hi)
        mujoco.mj_step(raw.model, raw.data, nstep=20)

    sides = {
        "project RotateZ (env.step)": (ours.step, lambda: ours.reset(seed=0)),
        "upstream gymnasium.make": (upstream.step, lambda: upstream.reset(seed=0)),
        "raw mj_step(nstep=20)": (raw_step, lambda: raw.reset(seed=0)),
    }
    results: dict[str, list[float]] = {k: [] for k in sides}
    for _ in range(args.rounds):
        for name, (step, reset) in sides.items():
            results[name].append(steps_per_s(step, reset, actions))
    med = {k: statistics.median(v) for k, v in results.items()}
    for k, v in med.items():
        print(f"{k:32s} {v:8.0f} steps/s (median of {args.rounds})")
    ours_m, up_m, raw_m = med.values()
    print(f"ratio project / upstream      {ours_m / up_m:.2f}x   (goal >= 1.3x)")
    print(f"ratio project / raw physics   {ours_m / raw_m:.2f}    (goal >= 0.85)")


if __name__ == "__main__":
    main()
