"""``--perturb``: every exploring episode of a training run under a drawn perturbation."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from trainer.cli import main
from trainer.hand.perturbation import (
    IDENTITY,
    SUBSTEPS,
    TRAINING_NOISE,
    TRAINING_SCALES,
    draw_training,
)
from trainer.her.networks import Actor
from trainer.her.rollout import EnvWorker, RolloutSpec

SPEC = RolloutSpec(task="rotate-z", start=None, n_envs=2, seed=3, T=6, hidden=16, layers=2,
                   clip_obs=200.0, norm_clip=5.0, noise_eps=0.2, random_eps=0.3, perturb=True)


def _policy() -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    weights = {k: v.numpy() for k, v in Actor(16, 2).state_dict().items()}
    stats = {"o_mean": np.zeros(61), "o_std": np.ones(61), "g_mean": np.zeros(7),
             "g_std": np.ones(7)}
    return weights, stats


def test_training_draws_cover_their_ranges():
    rng = np.random.default_rng(0)
    draws = [draw_training(rng) for _ in range(3000)]
    delays = {d.delay_total_substeps for d in draws}
    assert delays == set(range(2 * SUBSTEPS + 1))  # 0 to 2 steps, every substep between
    for name, top in TRAINING_NOISE.items():
        values = [getattr(d, name) for d in draws]
        assert min(values) >= 0.0 and max(values) <= top and max(values) > 0.9 * top
    for name, (lo, hi) in TRAINING_SCALES.items():
        values = [getattr(d, name) for d in draws]
        assert lo <= min(values) < lo * 1.05 and hi / 1.05 < max(values) <= hi
    again = np.random.default_rng(0)
    assert [draw_training(again) for _ in range(5)] == draws[:5]


def test_worker_perturbs_each_exploring_episode_and_keeps_its_state_in_its_rngs():
    weights, stats = _policy()
    worker = EnvWorker(SPEC, 0)
    nominal_mass = float(worker.envs[0].model.body_mass[worker.envs[0]._cube_body])
    state = worker.get_rng()
    assert "perturb" in state
    first = worker.rollout(weights, stats)
    specs = [env.perturbation for env in worker.envs]
    assert all(s != IDENTITY for s in specs) and specs[0] != specs[1]
    for env, spec in zip(worker.envs, specs, strict=True):  # in the model, not just named
        assert env.model.body_mass[env._cube_body] == np.float64(nominal_mass) * spec.mass_scale
        assert np.allclose(env.model.actuator_gainprm[:, 0],
                           spec.kp_scale * env._nominal["kp"])
    assert all(env.perturbation is IDENTITY for env in worker.test_envs)
    worker.rollout(weights, stats)
    assert [env.perturbation for env in worker.envs] != specs  # drawn again per episode
    # a fresh worker put in the first state collects the same episodes, bit for bit
    fresh = EnvWorker(SPEC, 0)
    fresh.set_rng(state)
    replay = fresh.rollout(weights, stats)
    for k in ("o", "ag", "u"):
        assert np.array_equal(first[k], replay[k]), k
    # without --perturb the same seed explores nominally, with other observations
    plain = EnvWorker(replace(SPEC, perturb=False), 0)
    assert "perturb" not in plain.get_rng()
    nominal = plain.rollout(weights, stats)
    assert all(env.perturbation is IDENTITY for env in plain.envs)
    assert not np.array_equal(nominal["o"][:, 0, :48], first["o"][:, 0, :48])


@pytest.mark.slow
def test_perturb_is_a_setting_of_the_run(tmp_path):
    out = tmp_path / "rz"
    flags = ["--task", "rotate-z", "--n-cycles", "1", "--n-batches", "1", "--batch-size", "16",
             "--hidden", "16", "--n-test-episodes", "2", "--buffer-size", "1000",
             "--no-progress"]
    assert main(["train", "--out", str(out), "--steps", "200", "--perturb", *flags]) == 0
    state = json.loads((out / "resume" / "state.json").read_text())
    assert state["config"]["perturb"] is True
    assert all("perturb" in w for w in state["worker_rng"])  # the workers drew
