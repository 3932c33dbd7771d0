"""How well each RotateX/RotateY start pose settles: the measurement behind the default.

For every start mode, reset many episodes and read, after upstream's 10-step
settle, the cube's spin (|angular velocity|, rad/s) and its tilt from the
nearest face-down pose (rad). A start the policy must first stabilise costs
learning; a start unlike what a chained stage begins from costs chaining.

    python benchmarks/measure_start_modes.py [--resets 200]
"""

from __future__ import annotations

import argparse
import itertools

import numpy as np

from trainer.hand.env import make_env
from trainer.rotation.quaternion import angle_between


def tilt(q: np.ndarray) -> float:
    """Angle between the world z axis and the nearest cube face normal."""
    w, x, y, z = q
    rot = np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])
    # rows of rot.T are the cube axes in world; the z components are rot[2]
    return float(np.arccos(np.clip(np.max(np.abs(rot[2])), -1, 1)))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--resets", type=int, default=200)
    args = ap.parse_args()
    print(f"{'task':9s} {'start':9s} {'spin median':>12s} {'spin max':>9s} "
          f"{'tilt median':>12s} {'goal dist median':>17s}")
    for task, start in itertools.product(("rotate-x", "rotate-y"), ("identity", "yaw", "quarter")):
        env = make_env(task, start=start)
        spins, tilts, dists = [], [], []
        for seed in range(args.resets):
            obs, _ = env.reset(seed=seed)
            spins.append(np.linalg.norm(obs["observation"][51:54]))
            tilts.append(tilt(obs["achieved_goal"][3:]))
            dists.append(float(angle_between(obs["achieved_goal"][3:], obs["desired_goal"][3:])))
        print(f"{task:9s} {start:9s} {np.median(spins):12.3f} {np.max(spins):9.3f} "
              f"{np.median(tilts):12.3f} {np.median(dists):17.3f}")


if __name__ == "__main__":
    main()
