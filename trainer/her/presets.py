"""Named training configurations: the paper's, and those that learn fastest per wall hour.

``faithful`` is OpenAI baselines' HER as the paper ran it, one worker's share: two
episodes and 40 updates of 256 per cycle (TrainConfig's defaults). On two cores its
learner, not the simulator, sets the pace (``benchmarks/bench_train.py``).

``fast`` keeps both cores on physics and makes the learner cheap: two env workers
with four envs each, 20 updates of 1024 per cycle under bf16 autocast with fused
Adam. That is fewer, larger updates per env step, like the published multi-worker
setups (baselines' 19 workers, MRN's 20 episodes a cycle); per wall hour it learns
faster than ``faithful``, per env step somewhat less (``results/presets.png``).

``fast40`` is ``fast`` with 40 updates a cycle, the learner's share of the CPU doubled:
measured on RotateZ (seed 0, one run each), it reached a mean-of-3 test success of 0.9
in 2.04M env steps and 48 min, where ``fast`` took 2.92M and 54 min, although it ran
beside other jobs.

``fast40-sym`` is ``fast40`` with symmetric inputs (``trainer.her.symmetry``: one network
input per physical pose of the cube). On RotateY (seed 0, against ``fast40``'s run) its
training success was about twice as high at equal env steps over the first 1M.
The default for new primitives.
"""

from __future__ import annotations

from typing import Any

from trainer.her.config import TrainConfig

PRESETS: dict[str, dict[str, Any]] = {
    "faithful": {},
    "fast": {"n_envs": 8, "n_workers": 2, "n_batches": 20, "batch_size": 1024,
             "bf16": True, "adam": "fused", "n_test_episodes": 20},
    "fast40": {"n_envs": 8, "n_workers": 2, "n_batches": 40, "batch_size": 1024,
               "bf16": True, "adam": "fused", "n_test_episodes": 20},
    "fast40-sym": {"n_envs": 8, "n_workers": 2, "n_batches": 40, "batch_size": 1024,
                   "bf16": True, "adam": "fused", "n_test_episodes": 20, "symmetric": True},
}

_IGNORED = {"task", "start", "seed", "total_steps", "checkpoint_every_s", "snapshot_every",
            "n_test_episodes", "torch_threads", "learner_threads"}
"""Fields that do not make a config another preset (what to train, how long, bookkeeping)."""


def preset_config(name: str, **overrides: Any) -> TrainConfig:
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; known: {', '.join(PRESETS)}")
    return TrainConfig(**{**PRESETS[name], **overrides})


def preset_name(cfg: TrainConfig) -> str:
    """The preset a config is, learning-wise, or 'custom'."""
    mine = {k: v for k, v in cfg.to_dict().items() if k not in _IGNORED}
    for name, over in PRESETS.items():
        ref = {k: v for k, v in TrainConfig(**over).to_dict().items() if k not in _IGNORED}
        if ref == mine:
            return name
    return "custom"
