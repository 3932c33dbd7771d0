"""Training throughput (env steps per wall second, updates included): presets, and ours vs SB3.

``--presets`` (the default): every named preset (``trainer.her.presets``) and a few
in-between configs train RotateZ for the same env steps in this one process,
interleaved round by round; each prints env steps/s, updates/s and samples/s,
and its env-steps/s ratio to the first config run (``faithful`` when all run). ``--sb3`` runs
the comparison below.

Both sides train on RotateZ with the same networks (3x256), batch size (256)
and gradient steps per env step (40 per 200, baselines' ratio), for a fixed
number of env steps, in this one process, alternating rounds; the median
wall time of each side gives the ratio. SB3 is a benchmark-only dependency
(``pip install .[bench]``): ``HerReplayBuffer`` + ``DDPG``, one env,
``train_freq`` one episode with 20 gradient steps.

Ours runs as shipped: one learner process and one env worker, collection
overlapped with updates. Run it on an otherwise idle machine: a second job on
the two cores hurts the side that uses both more.

    python benchmarks/bench_train.py [--steps 16000] [--rounds 3]          # presets
    python benchmarks/bench_train.py --configs fast,fast40              # some of them
    python benchmarks/bench_train.py --sb3 [--steps 10000] [--rounds 3]    # vs SB3
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
import warnings

warnings.filterwarnings("ignore")


CONFIGS: dict[str, dict] = {
    "faithful": {"preset": "faithful"},
    "faithful+fused": {"preset": "faithful", "adam": "fused"},
    "4 envs, 1 worker": {"preset": "faithful", "n_envs": 4, "adam": "fused"},
    "fast fp32": {"preset": "fast", "bf16": False},
    "fast": {"preset": "fast"},
    "fast40": {"preset": "fast40"},
    # the shipped runs' regime on a CPU without native bf16 (--no-bf16), where the learner
    # sets the pace: does a second torch thread for it pay beside the two env workers?
    "fast40-sym fp32": {"preset": "fast40-sym", "bf16": False, "learner_threads": 1},
    "fast40-sym fp32 2 threads": {"preset": "fast40-sym", "bf16": False, "torch_threads": 2,
                                  "learner_threads": 1},
    # the actor's update beside the next critic update (the same numbers, DDPGLearner.update_many)
    "fast40-sym fp32 pipelined": {"preset": "fast40-sym", "bf16": False, "learner_threads": 2},
}


def run_config(steps: int, preset: str = "faithful", **over) -> float:
    """Wall seconds for ``steps`` env steps: one epoch, its test episodes included."""
    from trainer.her.presets import preset_config
    from trainer.her.train import Trainer

    base = preset_config(preset)
    per_cycle = over.get("n_envs", base.n_envs) * base.episode_steps
    cfg = preset_config(preset, task="rotate-z", total_steps=steps, snapshot_every=0,
                        n_cycles=max(1, steps // per_cycle), checkpoint_every_s=1e9,
                        n_test_episodes=over.get("n_workers", base.n_workers) * 2, **over)
    with tempfile.TemporaryDirectory() as d:
        trainer = Trainer(cfg, d, progress=False, keep_buffer=False)
        t0 = time.perf_counter()
        trainer.run()
        return time.perf_counter() - t0


def run_ours(steps: int, threads: int) -> float:
    return run_config(steps, torch_threads=threads)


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


def compare_presets(steps: int, rounds: int, only: list[str] | None = None) -> None:
    from trainer.her.presets import preset_config

    names = only if only else list(CONFIGS)
    unknown = set(names) - set(CONFIGS)
    if unknown:
        raise SystemExit(f"unknown configs {sorted(unknown)}; known: {list(CONFIGS)}")
    configs = {n: CONFIGS[n] for n in names}
    times: dict[str, list[float]] = {name: [] for name in configs}
    for r in range(rounds):
        for name, over in configs.items():
            times[name].append(run_config(steps, **dict(over)))
        print(f"round {r}: " + ", ".join(f"{n} {t[-1]:.1f} s" for n, t in times.items()),
              flush=True)
    base = steps / statistics.median(times[names[0]])
    print(f"\n{'config':>26} {'env steps/s':>12} {'x first':>8} {'updates/s':>10} "
          f"{'samples/s':>10}")
    for name, over in configs.items():
        over = dict(over)
        cfg = preset_config(over.pop("preset"), **over)
        wall = statistics.median(times[name])
        cycles = steps // (cfg.n_envs * cfg.episode_steps)
        updates = cycles * cfg.n_batches
        print(f"{name:>26} {steps / wall:>12.0f} {steps / wall / base:>7.2f}x "
              f"{updates / wall:>10.1f} {updates * cfg.batch_size / wall:>10.0f}")
    print(f"(median of {rounds} interleaved rounds, {steps} env steps each, RotateZ)")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=16000)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--configs", default=None,
                    help="comma-separated names of CONFIGS to run; ratios are to the first")
    ap.add_argument("--sb3", action="store_true", help="ours (faithful) against SB3 instead")
    ap.add_argument("--sb3-threads", type=int, default=1)
    args = ap.parse_args()
    if not args.sb3:
        compare_presets(args.steps, args.rounds,
                        args.configs.split(",") if args.configs else None)
        return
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
