"""One dataclass for every training knob; the defaults are OpenAI baselines' HER.

Baselines' values (its ``her/experiment/config.py``): 3x256 ReLU nets with tanh
output, lr 1e-3 for both, buffer 1e6 transitions, polyak 0.95 applied once per cycle, action L2 1.0,
observations clipped to 200, gamma = 1 - 1/T, target clipped to
[-1/(1-gamma), 0], 50 cycles x 2 episodes x 40 batches of 256 per epoch,
random_eps 0.3, noise_eps 0.2, 'future' replay with k=4, normaliser eps 0.01
and clip 5.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

ADAM_IMPLS = ("foreach", "fused", "single")


@dataclass
class TrainConfig:
    task: str = field(default="rotate-z", metadata={"help": "task name (trainer.hand.env.TASKS)"})
    start: str | None = field(default=None, metadata={"help": "start pose for x/y tasks"})
    seed: int = field(default=0, metadata={"help": "seed of networks, envs and sampling"})
    total_steps: int = field(default=2_000_000, metadata={"help": "env steps to train"})
    n_envs: int = field(default=2, metadata={"help": "episodes per cycle (rollout_batch_size)"})
    n_workers: int = field(default=1, metadata={"help": "env worker processes"})
    n_cycles: int = field(default=50, metadata={"help": "cycles per epoch"})
    n_batches: int = field(default=40, metadata={"help": "gradient steps per cycle"})
    batch_size: int = 256
    buffer_size: int = field(default=1_000_000, metadata={"help": "transitions kept"})
    hidden: int = 256
    layers: int = 3
    lr_actor: float = 1e-3
    lr_critic: float = 1e-3
    polyak: float = 0.95
    action_l2: float = 1.0
    clip_obs: float = 200.0
    gamma: float | None = field(default=None, metadata={"help": "None: 1 - 1/T"})
    clip_return: bool = True
    random_eps: float = 0.3
    noise_eps: float = 0.2
    replay_k: int = 4
    norm_eps: float = 0.01
    norm_clip: float = 5.0
    n_test_episodes: int = field(default=10, metadata={"help": "deterministic tests per epoch"})
    torch_threads: int = 1
    learner_threads: int = field(
        default=2,
        metadata={"help": "1: each gradient step's critic then actor update in turn; 2: the "
                          "actor's update k beside the critic's update k+1 on a second "
                          "thread, the same numbers (trainer.her.ddpg.DDPGLearner.update_many)"},
    )
    bf16: bool = field(
        default=False,
        metadata={"help": "learner forward/backward under bfloat16 autocast (AMX CPUs)"},
    )
    adam: str = field(
        default="foreach", metadata={"help": "Adam kernel: 'foreach', 'fused' or 'single'"},
    )
    overlap: bool = field(
        default=True,
        metadata={"help": "collect the next cycle while updating (policy one cycle stale)"},
    )
    symmetric: bool = field(
        default=False,
        metadata={"help": "feed the networks the cube's pose in the symmetry frame nearest "
                          "the world's, one input per physical pose (trainer.her.symmetry)"},
    )
    dropped_fails: bool = field(
        default=False,
        metadata={"help": "score a dropped cube -1 whatever its relabelled goal "
                          "(trainer.her.replay.dropped_fail)"},
    )
    perturb: bool = field(
        default=False,
        metadata={"help": "train through a real hand's latency and errors: every exploring "
                          "episode draws a perturbation (action delay 0-2 steps and the "
                          "substeps between, observation and action noise, cube friction and "
                          "mass, joint damping, actuator kp; trainer.hand.perturbation."
                          "draw_training); test episodes stay nominal"},
    )
    checkpoint_every_s: float = 300.0
    snapshot_every: int = field(
        default=1_000_000, metadata={"help": "keep the policy every this many env steps (0: off)"},
    )
    episode_steps: int = 100

    def __post_init__(self) -> None:
        if self.n_envs % self.n_workers:
            raise ValueError(f"n_envs ({self.n_envs}) must be a multiple of n_workers")
        if self.n_test_episodes % self.n_workers:
            raise ValueError("n_test_episodes must be a multiple of n_workers")
        if self.learner_threads not in (1, 2):
            raise ValueError(f"learner_threads must be 1 or 2, not {self.learner_threads}")
        if self.adam not in ADAM_IMPLS:
            raise ValueError(f"adam must be one of {ADAM_IMPLS}, not {self.adam!r}")
        for name in ("total_steps", "n_envs", "n_cycles", "n_batches", "batch_size"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be positive")

    @property
    def discount(self) -> float:
        return self.gamma if self.gamma is not None else 1.0 - 1.0 / self.episode_steps

    @property
    def steps_per_epoch(self) -> int:
        return self.n_cycles * self.n_envs * self.episode_steps

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"unknown config keys: {sorted(unknown)}")
        return cls(**data)
