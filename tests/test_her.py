"""HER relabelling and the normaliser, checked against first principles."""

from __future__ import annotations

import numpy as np

from trainer.hand.env import make_env
from trainer.her.normalizer import Normalizer
from trainer.her.replay import EpisodeBuffer, dropped_fail


def _episodes(n=6, T=100, seed=0):
    rng = np.random.default_rng(seed)
    ag = rng.normal(size=(n, T + 1, 7)).astype(np.float32)
    ag[..., 3:] /= np.linalg.norm(ag[..., 3:], axis=-1, keepdims=True)
    return {"o": rng.normal(size=(n, T + 1, 61)).astype(np.float32), "ag": ag,
            "g": np.repeat(ag[:, -1:, :], T, axis=1) * 0 + ag[:, :1, :],
            "u": rng.uniform(-1, 1, size=(n, T, 20)).astype(np.float32)}


def test_relabelled_goals_come_from_the_same_episodes_future():
    env = make_env("rotate-z")
    buf = EpisodeBuffer(10_000, 100, {"o": 61, "g": 7, "u": 20})
    eps = _episodes()
    buf.store(eps)
    batch = buf.sample(4096, np.random.default_rng(0), env.compute_reward, future_p=0.8)
    her = batch["her"]
    assert 0.75 < her.mean() < 0.85
    ep, t, ft = batch["ep"], batch["t"], batch["future_t"]
    assert np.all(ft[her] > t[her]) and np.all(ft[her] <= 100)
    assert np.array_equal(batch["g"][her], eps["ag"][ep[her], ft[her]])
    assert np.array_equal(batch["g"][~her], eps["g"][ep[~her], t[~her]])
    assert np.array_equal(batch["o2"], eps["o"][ep, t + 1])
    # the reward is the task's own, on the achieved goal after the action
    assert np.array_equal(batch["r"], env.compute_reward(eps["ag"][ep, t + 1], batch["g"], {}))
    # a goal relabelled to the very next achieved goal is a success
    nxt = her & (ft == t + 1)
    assert nxt.any() and np.all(batch["r"][nxt] == 0.0)


def test_ring_buffer_overwrites_oldest():
    buf = EpisodeBuffer(300, 100, {"o": 61, "g": 7, "u": 20})
    assert buf.capacity == 3
    for s in range(2):
        buf.store(_episodes(n=2, seed=s))
    assert buf.size == 3 and buf.n_stored == 4
    assert np.array_equal(buf.o[0], _episodes(n=2, seed=1)["o"][1])


def test_normaliser_matches_numpy():
    rng = np.random.default_rng(0)
    norm = Normalizer(5, eps=0.01, clip=5.0)
    chunks = [rng.normal(3.0, 2.0, size=(n, 5)) for n in (7, 100, 33)]
    for c in chunks:
        norm.update(c)
    allx = np.concatenate(chunks)
    assert np.allclose(norm.mean, allx.mean(0))
    assert np.allclose(norm.std, allx.std(0))
    x = rng.normal(size=(10, 5)) * 100
    assert np.allclose(norm.normalize(x), np.clip((x - allx.mean(0)) / allx.std(0), -5, 5))
    const = Normalizer(2, eps=0.01)
    const.update(np.ones((10, 2)))
    assert np.allclose(const.std, 0.01)  # eps floors the std of a constant input


def test_a_dropped_cube_achieves_no_goal_under_dropped_fail():
    """A cube put on the floor in a real MuJoCo step: the task's reward scores its resting
    orientation as a goal reached; ``dropped_fail`` does not, and it agrees with the env's
    own drop test; a cube on the palm keeps the task's reward."""
    import mujoco
    from gymnasium_robotics.utils import mujoco_utils

    env = make_env("rotate-y")
    env.reset(seed=3)
    sim = env.unwrapped
    on_palm, *_ = env.step(np.zeros(20))
    qpos = mujoco_utils.get_joint_qpos(sim.model, sim.data, "object:joint").copy()
    qpos[2] = 0.03  # the floor: well under the palm
    mujoco_utils.set_joint_qpos(sim.model, sim.data, "object:joint", qpos)
    mujoco.mj_forward(sim.model, sim.data)
    dropped, *_ = env.step(np.zeros(20))
    assert sim.cube_dropped()

    reward = dropped_fail(env.compute_reward)
    ag = np.stack([on_palm["achieved_goal"], dropped["achieved_goal"]])
    goal = ag.copy()  # HER's relabelling: each goal is the achieved goal itself
    assert np.array_equal(env.compute_reward(ag, goal, {}), [0.0, 0.0])
    assert np.array_equal(reward(ag, goal, {}), [0.0, -1.0])
    # batched over episodes and steps, as the replay calls it
    assert reward(np.stack([ag, ag]), np.stack([goal, goal]), {}).shape == (2, 2)
