"""Training throughput (env steps per wall second, updates included): ours vs SB3.

Both sides train on RotateZ with the same networks (3x256), batch size (256)
and gradient steps per env step (40 per 200, baselines' ratio), for a fixed
number of env steps, in this one process, alternating rounds; the median
wall time of each side gives the ratio. SB3 is a benchmark-only dependency
(``pip install .[bench]``): ``HerReplayBuffer`` + ``DDPG``, one env,
``train_freq`` one episode with 20 gradient steps.

Ours runs as shipped: one learner process and one env worker, collection
overlapped with updates. Run it on an otherwise idle machine: a second job on
the two cores hurts the side that uses both more.

    python benchmarks/bench_train.py [--steps 10000] [--rounds 3]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
import warnings

warnings.filterwarnings("ignore")


def run_ours(steps: int, threads: int) -> float:
    from trainer.config import TrainConfig
    from trainer.train import Trainer

    cfg = TrainConfig(task="rotate-z", total_steps=steps, n_cycles=steps // 200,
                      n_test_episodes=2, torch_threads=threads, checkpoint_every_s=1e9)
    with tempfile.TemporaryDirectory() as d:
        trainer = Trainer(cfg, d, progress=False, keep_buffer=False)
        t0 = time.perf_counter()
        trainer.run()
        return time.perf_counter() - t0


def run_sb3(steps: int, threads: int) -> float:
    import gymnasium
    import gymnasium_robotics
    import torch
    from stable_baselines3 import DDPG, HerReplayBuffer
    from stable_baselines3.common.noise import NormalActionNoise

    gymnasium.register_envs(gymnasium_robotics)
    torch.set_num_threads(threads)
    env = gymnasium.make("HandManipulateBlockRotateZ-v1")
    model = DDPG(
        "MultiInputPolicy", env,
        replay_buffer_class=HerReplayBuffer,
        replay_buffer_kwargs={"n_sampled_goal": 4, "goal_selection_strategy": "future"},
        policy_kwargs={"net_arch": [256, 256, 256]},
        batch_size=256, learning_rate=1e-3, buffer_size=1_000_000, gamma=0.99, tau=0.05,
        train_freq=(1, "episode"), gradient_steps=20, learning_starts=200,
        action_noise=NormalActionNoise(mean=[0.0] * 20, sigma=[0.2] * 20), device="cpu", seed=0,
    )
    t0 = time.perf_counter()
    model.learn(total_timesteps=steps)
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=10000)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--sb3-threads", type=int, default=1)
    args = ap.parse_args()
    times: dict[str, list[float]] = {"ours": [], "sb3": []}
    for r in range(args.rounds):
        times["ours"].append(run_ours(args.steps, 1))
        times["sb3"].append(run_sb3(args.steps, args.sb3_threads))
        print(f"round {r}: ours {times['ours'][-1]:.1f} s, sb3 {times['sb3'][-1]:.1f} s",
              flush=True)
    ours = args.steps / statistics.median(times["ours"])
    sb3 = args.steps / statistics.median(times["sb3"])
    print(f"ours {ours:.0f} env steps/s, SB3 HER+DDPG {sb3:.0f} env steps/s "
          f"(median of {args.rounds}, {args.steps} steps each, updates included)")
    print(f"ratio ours / SB3 {ours / sb3:.2f}x   (goal >= 1.5x)")


if __name__ == "__main__":
    main()
