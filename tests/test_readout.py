"""The one read-out (``trainer.readout``): within the bar, held for the last 25 steps, not
dropped; on real MuJoCo episodes of the chain's modes, end to end and a primitive's task."""

from __future__ import annotations

import numpy as np
import pytest

from trainer.chain.episodes import CHAIN_MODES, STOPS_WHEN_HELD, episode
from trainer.chain.planner import Planner
from trainer.chain.request import MODES, EpisodeRequest
from trainer.hand.constants import ACTION_DIM
from trainer.hand.env import make_env
from trainer.her.rollout import run_episodes
from trainer.policy import Policy, save_untrained
from trainer.readout import HOLD_STEPS, READOUT, HoldCounter, held_success
from trainer.rotation.quaternion import SUCCESS_THRESHOLD, angle_between


def test_held_success_needs_every_one_of_the_last_steps_within_the_bar():
    ok = np.full(30 + HOLD_STEPS, 0.05)
    drifted = ok.copy()
    drifted[-3] = 0.2  # reached, then swung out for a step near the end
    late = np.concatenate([np.full(30, 0.5), np.full(HOLD_STEPS - 1, 0.05)])  # one step short
    errors = np.stack([ok, drifted, np.concatenate([[1.0], late])])
    assert held_success(errors, [False, False, False]).tolist() == [True, False, False]
    assert held_success(errors, [True, False, False]).tolist() == [False, False, False]
    assert not held_success(np.full(HOLD_STEPS - 1, 0.0), False)  # too short to hold


def test_hold_counter_restarts_on_a_step_outside_the_bar():
    hold = HoldCounter(3)
    for err in (0.05, 0.05, 0.2, 0.05, 0.05):
        hold.observe(err)
    assert hold.run == 2 and not hold.held
    hold.observe(SUCCESS_THRESHOLD - 1e-9)
    assert hold.held


def _still(gen):
    """Drive an episode with the hand held still (zero actions): the cube stays put."""
    next(gen)
    return _still_from(gen)


@pytest.fixture(scope="module")
def e2e(tmp_path_factory) -> Policy:
    d = tmp_path_factory.mktemp("m") / "rotate-xyz"
    save_untrained(d, "rotate-xyz", seed=1)
    return Policy.load(d)


def _request(**over) -> EpisodeRequest:
    req = EpisodeRequest(**{"rotation": [1.0, 0.0, 0.0, 0.0], "policy": "rotate-xyz",
                            "seed": 3, **over})
    req.validate()
    return req


def test_an_episode_at_its_target_succeeds_once_held_and_stops_there(e2e):
    """A target the settled cube already meets: the episode ends after HOLD_STEPS steps, and
    its trajectory shows the hold."""
    env = make_env("rotate-z")
    rec = _still(episode(env, _request(), Planner({}), model=e2e))
    assert rec.success and not rec.dropped and rec.readout == READOUT
    assert rec.steps == HOLD_STEPS and rec.held_steps == HOLD_STEPS
    quats = rec.trajectory["quaternion"][-HOLD_STEPS:]
    assert len(quats) == HOLD_STEPS
    assert np.all(angle_between(quats, np.asarray(rec.target)) < SUCCESS_THRESHOLD)
    env.close()


def test_an_episode_too_short_to_hold_fails_where_the_papers_read_out_passes(e2e):
    env = make_env("rotate-z")
    rec = _still(episode(env, _request(budget=HOLD_STEPS - 5), Planner({}), model=e2e))
    assert rec.angle_error < SUCCESS_THRESHOLD and rec.paper_success
    assert not rec.success and rec.held_steps == HOLD_STEPS - 5
    env.close()


def test_a_dropped_cube_fails_whatever_its_orientation(e2e):
    env = make_env("rotate-z")
    gen = episode(env, _request(), Planner({}), model=e2e)
    next(gen)
    env.data.qpos[env._obj_qpos.start + 2] -= 0.3  # the cube falls from the palm
    rec = _still_from(gen)
    assert rec.dropped and not rec.success
    env.close()


def _still_from(gen):
    try:
        while True:
            gen.send(np.zeros(ACTION_DIM))
    except StopIteration as done:
        return done.value


def test_every_chain_mode_has_its_generator():
    assert set(CHAIN_MODES) == set(STOPS_WHEN_HELD) == set(MODES)


class _AtGoal:
    """A rotate-z env whose goal is where the cube settles: a still hand holds it."""

    def __init__(self) -> None:
        self.env = make_env("rotate-z")

    def reset(self, seed=None):
        _, info = self.env.reset(seed=seed)
        self.env.set_goal(self.env.cube_pose()[3:])
        return self.env.observation(), info

    def step(self, action):
        return self.env.step(action)

    def cube_dropped(self) -> bool:
        return self.env.cube_dropped()


def test_a_primitives_task_episodes_are_read_the_same_way():
    """``trainer evaluate`` and the training's tests: success is the held read-out of every
    step's error, not the env's is_success at the last step (kept as ``paper_success``)."""
    envs = [_AtGoal() for _ in range(2)]
    T = HOLD_STEPS + 5  # a still hand lets the cube creep (seeds 1, 2 stay within the bar)
    still = run_episodes(envs, lambda o, g: np.zeros((len(o), ACTION_DIM)), T, seeds=[1, 2])
    assert still["success"].tolist() == [1.0, 1.0] and not still["dropped"].any()

    calls = [0]

    def jolt_at_the_end(o, g):  # still, then a swing away in the last steps
        calls[0] += 1
        act = np.zeros((len(o), ACTION_DIM))
        if calls[0] > T - 5:
            act[:] = 1.0
        return act

    jolted = run_episodes(envs, jolt_at_the_end, T, seeds=[1, 2])
    ag, g = jolted["ag"].astype(np.float64), jolted["g"][:, -1].astype(np.float64)
    errors = angle_between(ag[:, 1:, 3:], g[:, None, 3:])
    want = held_success(errors, jolted["dropped"]).astype(float)
    assert jolted["success"].tolist() == want.tolist()
    assert np.all(errors[:, : T - 5] < SUCCESS_THRESHOLD)  # it had held
    for e in envs:
        e.env.close()
