"""The hand tasks: registration, env checker, the fast observation path, the metric."""

from __future__ import annotations

import os
import subprocess
import sys

import gymnasium
import gymnasium_robotics
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import trainer.hand.registration  # noqa: F401  (registers the tasks)
from trainer.hand.constants import TASKS
from trainer.hand.env import make_env
from trainer.rotation.quaternion import angle_between, quat_from_axis_angle, quat_mul

gymnasium.register_envs(gymnasium_robotics)


@pytest.mark.parametrize("task", sorted(TASKS))
def test_registered_and_passes_env_checker(task):
    env = gymnasium.make(TASKS[task].gym_id)
    check_env(env.unwrapped, skip_render_check=True)
    obs, _ = env.reset(seed=0)
    assert obs["observation"].shape == (61,)
    for _ in range(3):
        obs, reward, *_ = env.step(env.action_space.sample())
        assert np.all(np.isfinite(obs["observation"]))
        assert reward in (0.0, -1.0)
    env.close()


def test_rotate_x_and_y_by_upstream_names():
    for gym_id in ("HandManipulateBlockRotateX-v1", "HandManipulateBlockRotateY-v1"):
        env = gymnasium.make(gym_id)
        assert env.spec.max_episode_steps == 100
        env.close()


@pytest.mark.parametrize("axis", ["x", "y"])
def test_xy_goal_is_a_rotation_about_the_world_axis_of_the_start(axis):
    env = make_env(f"rotate-{axis}", start="identity")
    for seed in range(5):
        obs, _ = env.reset(seed=seed)
        goal = obs["desired_goal"][3:]
        # identity start: the goal is R_axis(angle) itself, so its vector part lies on the axis
        vec = goal[1:]
        other = [i for i in range(3) if "xyz"[i] != axis]
        assert np.allclose(vec[other], 0.0, atol=1e-12)
    env = make_env(f"rotate-{axis}", start="yaw")
    obs, _ = env.reset(seed=1)
    start = env._start_quat
    rel = quat_mul(obs["desired_goal"][3:], start * np.array([1, -1, -1, -1]))
    assert np.allclose(rel[1:][[i for i in range(3) if "xyz"[i] != axis]], 0.0, atol=1e-12)


def test_tilted_z_starts_where_a_third_stage_does_and_its_goal_is_a_yaw_of_that_start():
    from trainer.rotation.quaternion import tilt

    tilted, flat = make_env("rotate-z-tilted"), make_env("rotate-z")
    tilts, flats = [], []
    for seed in range(12):
        obs, _ = tilted.reset(seed=seed)
        start = tilted._start_quat
        rel = quat_mul(obs["desired_goal"][3:], start * np.array([1, -1, -1, -1]))
        assert np.allclose(rel[1:3], 0.0, atol=1e-12)  # a rotation about world z
        tilts.append(tilt(tilted.cube_pose()[3:]))
        flat.reset(seed=seed)
        flats.append(tilt(flat.cube_pose()[3:]))
    # settled where they were put: most on an edge, where RotateZ's own starts lie flat
    assert np.median(tilts) > 0.3 > np.median(flats)
    with pytest.raises(ValueError, match="one-axis tasks only"):
        make_env("rotate-xyz", start="tilted")
    tilted.close()
    flat.close()


def test_tilted_x_starts_tipped_about_any_horizontal_axis_and_its_goal_turns_about_x():
    from trainer.rotation.quaternion import tilt

    env = make_env("rotate-x-tilted")
    tilts, tip_axes = [], []
    for seed in range(12):
        obs, _ = env.reset(seed=seed)
        start = env._start_quat
        rel = quat_mul(obs["desired_goal"][3:], start * np.array([1, -1, -1, -1]))
        assert np.allclose(rel[2:], 0.0, atol=1e-12)  # a rotation about world x
        tilts.append(tilt(env.cube_pose()[3:]))
        up = quat_mul(quat_mul(start, [0, 0, 0, 1]), start * np.array([1, -1, -1, -1]))[1:]
        tip_axes.append(np.arctan2(up[1], up[0]))  # where the cube's own z axis leans
    assert np.median(tilts) > 0.3
    # not only about x or y, as the z task's tilted starts are: every direction of lean
    leans = np.mod(np.asarray(tip_axes), np.pi / 2)
    assert np.ptp(leans) > 0.5 and np.min(np.abs(leans - np.pi / 4)) < 0.5
    env.close()


def test_fast_observations_are_bitwise_upstream():
    """Our RotateZ and upstream's, same seed and actions: identical observations, always."""
    ours = make_env("rotate-z")
    upstream = gymnasium.make("HandManipulateBlockRotateZ-v1").unwrapped
    rng = np.random.default_rng(0)
    for episode in range(4):
        a, _ = ours.reset(seed=episode)
        b, _ = upstream.reset(seed=episode)
        for _ in range(100):
            for key in ("observation", "achieved_goal", "desired_goal"):
                assert np.array_equal(a[key], b[key]), key
            action = rng.uniform(-1, 1, 20)
            a, *_ = ours.step(action)
            b, *_ = upstream.step(action)


def test_q_and_minus_q_are_one_orientation():
    q = quat_from_axis_angle("z", 3.0)
    assert angle_between(q, -q) == pytest.approx(0.0, abs=1e-7)
    env = make_env("rotate-z")
    goal = np.concatenate([[1.0, 0.87, 0.2], q])
    flipped = np.concatenate([[1.0, 0.87, 0.2], -q])
    assert env.compute_reward(flipped, goal, {}) == 0.0
    # upstream's _goal_distance scores the same pair as 2 pi apart: the bug we fix
    upstream = gymnasium.make("HandManipulateBlockRotateZ-v1").unwrapped
    assert upstream.compute_reward(flipped, goal, {}) == -1.0


def test_metric_matches_the_paper_formula():
    rng = np.random.default_rng(1)
    q1 = rng.normal(size=(1000, 4))
    q2 = rng.normal(size=(1000, 4))
    q1 /= np.linalg.norm(q1, axis=1, keepdims=True)
    q2 /= np.linalg.norm(q2, axis=1, keepdims=True)
    paper = np.arccos(np.clip(2 * np.sum(q1 * q2, axis=1) ** 2 - 1, -1, 1))
    assert np.allclose(angle_between(q1, q2), paper, atol=1e-6)


def test_reward_is_vectorised_and_thresholded():
    env = make_env("rotate-z")
    base = np.array([1.0, 0.87, 0.2, 1.0, 0.0, 0.0, 0.0])
    goals = np.stack([np.concatenate([base[:3], quat_from_axis_angle("z", a)])
                      for a in (0.0, 0.09, 0.11, 2.0)])
    rewards = env.compute_reward(np.repeat(base[None], 4, 0), goals, {})
    assert rewards.tolist() == [0.0, 0.0, -1.0, -1.0]


def test_drop_is_detected():
    env = make_env("rotate-z")
    env.reset(seed=0)
    assert not env.cube_dropped()
    env.data.qpos[env._obj_qpos.start + 2] = 0.03  # on the floor
    import mujoco

    mujoco.mj_forward(env.model, env.data)
    assert env.cube_dropped()


def test_unknown_task_names_the_known_ones():
    with pytest.raises(ValueError, match="rotate-z"):
        make_env("rotate-w")


def test_fast_success_test_agrees_with_the_angle():
    from trainer.rotation.quaternion import SUCCESS_THRESHOLD, within_threshold

    rng = np.random.default_rng(2)
    base = rng.normal(size=(2000, 4))
    base /= np.linalg.norm(base, axis=1, keepdims=True)
    # angles spread around the threshold, signs of the second quaternion random
    angles = rng.uniform(0.0, 2 * SUCCESS_THRESHOLD, size=2000)
    axes = rng.normal(size=(2000, 3))
    delta = np.stack([quat_from_axis_angle(ax, a) for ax, a in zip(axes, angles, strict=True)])
    other = quat_mul(delta, base) * rng.choice([-1.0, 1.0], size=(2000, 1)) * 3.0  # not unit
    theta = angle_between(base, other)
    far = np.abs(theta - SUCCESS_THRESHOLD) > 1e-9
    assert np.array_equal(within_threshold(base, other)[far], (theta < SUCCESS_THRESHOLD)[far])


def test_the_ids_need_only_the_registration_module_in_a_fresh_interpreter():
    """Gymnasium 1.x reads no plugin entry points; its "module:id" form imports the module."""
    code = ("import gymnasium, sys; "
            "env = gymnasium.make('trainer.hand.registration:HandManipulateBlockRotateX-v1'); "
            "env.reset(seed=0); print(env.spec.id, 'torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, env={**os.environ, "PYTHONWARNINGS": "ignore"}).stdout
    assert out.split() == ["HandManipulateBlockRotateX-v1", "False"]
