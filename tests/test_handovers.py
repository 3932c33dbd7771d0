"""Hand-over banks: recorded from real chained episodes, restored into the real env."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from trainer.hand import handovers as ho
from trainer.hand.constants import ACTION_DIM, CUBE_POSE, JOINT_QPOS, OBS_DIM, task_spec
from trainer.rotation.quaternion import quat_mul

MODELS = Path(__file__).resolve().parents[1] / "models"


def _conj(q: np.ndarray) -> np.ndarray:
    return np.asarray(q) * np.array([1.0, -1.0, -1.0, -1.0])


@pytest.fixture(scope="module")
def zyz_record(tiny_models):
    from trainer.chain.executor import Executor
    from trainer.chain.request import EpisodeRequest
    from trainer.evaluation.runners import load_models
    from trainer.rotation.quaternion import quat_from_axis_angle

    rotation = quat_mul(quat_from_axis_angle("z", 0.7),
                        quat_mul(quat_from_axis_angle("y", 1.2), quat_from_axis_angle("z", -0.4)))
    request = EpisodeRequest(rotation=tuple(rotation), seed=5, sequence="zyz", mode="open_loop",
                             record="full", steps_per_stage=15)
    return Executor(load_models(tiny_models)).run(request).to_dict()


def test_from_records_keeps_the_axis_stages_after_the_first(zyz_record):
    stages = zyz_record["stages"]
    assert [s["axis"] for s in stages] == ["z", "y", "z"]
    obs = np.asarray(zyz_record["trajectory"]["observation"])
    act = np.asarray(zyz_record["trajectory"]["action"])
    t = stages[0]["steps"]
    y_obs, y_act = ho.from_records([zyz_record], "y")
    assert y_obs.shape == (1, OBS_DIM) and y_act.shape == (1, ACTION_DIM)
    np.testing.assert_array_equal(y_obs[0], obs[t])
    np.testing.assert_array_equal(y_act[0], act[t - 1])
    z_obs, _ = ho.from_records([zyz_record], "z")  # the first z stage starts at a reset
    np.testing.assert_array_equal(z_obs, obs[[t + stages[1]["steps"]]])
    slim = {**zyz_record, "trajectory": {"quaternion": zyz_record["trajectory"]["quaternion"]}}
    with pytest.raises(ValueError, match="record='full'"):
        ho.from_records([slim], "y")


def _recorded_state(steps: int = 12, seed: int = 4):
    """A real mid-episode state of the y task (random actions), the action that led there,
    and the next action with the observation it gives."""
    from trainer.hand.env import make_env

    env = make_env("rotate-y")
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    for _ in range(steps):
        action = rng.uniform(-1, 1, ACTION_DIM)
        obs = env.step(action)[0]["observation"]
    nxt = rng.uniform(-1, 1, ACTION_DIM)
    after = env.step(nxt)[0]["observation"]
    env.close()
    return obs, action, nxt, after


def test_the_handover_start_restores_the_hand_and_the_cube(tmp_path):
    from trainer.hand.env import HandRotateEnv

    obs, action, nxt, after = _recorded_state()
    path = ho.save_bank(tmp_path / "y.npz", obs[None], action[None], {"axis": "y"})
    env = HandRotateEnv(goal_mode="y", start="handover", handovers=path)
    start = env.reset(seed=0)[0]
    np.testing.assert_array_equal(start["observation"], obs)  # exactly the recorded state
    # the goal is a turn about world y of that start
    rel = quat_mul(start["desired_goal"][3:], _conj(obs[CUBE_POSE][3:]))
    assert abs(rel[1]) < 1e-9 and abs(rel[3]) < 1e-9 and abs(rel[2]) > 1e-3
    # and the next step is the recorded episode's: joints and actuators were restored
    stepped = env.step(nxt)[0]["observation"]
    np.testing.assert_allclose(stepped[JOINT_QPOS], after[JOINT_QPOS], atol=1e-4)
    np.testing.assert_allclose(stepped[CUBE_POSE], after[CUBE_POSE], atol=1e-4)
    moved = stepped - obs
    assert np.abs(moved[JOINT_QPOS]).max() > 1e-3  # the step did move the hand
    env.close()


def test_the_task_and_its_bank_must_agree(tmp_path):
    from trainer.hand.env import HandRotateEnv, make_env

    obs, action, _, _ = _recorded_state(steps=3)
    x_bank = ho.save_bank(tmp_path / "x.npz", obs[None], action[None], {"axis": "x"})
    with pytest.raises(ValueError, match="x stages' hand-overs for a y task"):
        HandRotateEnv(goal_mode="y", start="handover", handovers=x_bank)
    with pytest.raises(ValueError, match="one-axis tasks only"):
        HandRotateEnv(goal_mode="xyz", start="handover", handovers=x_bank)
    with pytest.raises(FileNotFoundError, match="handovers --axis y"):
        make_env("rotate-y-handover", handovers=tmp_path / "none.npz")
    assert task_spec("rotate-y-handover").start == "handover"


@pytest.mark.parametrize("change, match", [
    (lambda d: d.update(observation=d["observation"][:, :60]), "observation must be"),
    (lambda d: d.update(action=d["action"][:, :19]), "action must be"),
    (lambda d: d["observation"].__setitem__((0, 0), np.nan), "non-finite"),
    (lambda d: d["action"].__setitem__((0, 0), 1.5), r"\[-1, 1\]"),
    (lambda d: d.update(meta=np.array(json.dumps({"format": 1, "axis": "w"}))), "an axis"),
    (lambda d: d.update(meta=np.array(json.dumps({"format": 9, "axis": "y"}))), "format"),
    (lambda d: d.pop("action"), "not a hand-over bank"),
    (lambda d: d.update(meta=np.array([{"axis": "y"}], dtype=object)), "not a hand-over bank"),
])
def test_a_malformed_bank_is_refused_by_name(tmp_path, change, match):
    good = {"observation": np.zeros((2, OBS_DIM)), "action": np.zeros((2, ACTION_DIM)),
            "meta": np.array(json.dumps({"format": ho.BANK_FORMAT, "axis": "y"}))}
    assert len(ho.load_bank(ho.save_bank(tmp_path / "ok.npz", good["observation"],
                                         good["action"], {"axis": "y"}))) == 2
    change(good)
    path = tmp_path / "bad.npz"
    np.savez(path, **good)  # an object array needs pickle, which loading never allows
    with pytest.raises(ValueError, match=match) as info:
        ho.load_bank(path)
    assert str(path) in str(info.value)


@pytest.mark.slow
def test_the_cli_records_a_bank_from_the_shipped_chain(tmp_path, capsys):
    from trainer.cli import main

    out = tmp_path / "y.npz"
    argv = ["handovers", "--models", str(MODELS), "--only", "rotate-y,rotate-z",
            "--axis", "y", "--suites", "parallel", "--limit", "2", "--out", str(out),
            "--no-progress"]
    assert main(argv) == 0
    bank = ho.load_bank(out)  # the shipped primitives reach the y stage of these goals
    assert len(bank) >= 2 and bank.meta["axis"] == "y" and bank.meta["seed"] == 3
    assert set(bank.meta["models"]) == {"rotate-y", "rotate-z"}
    assert bank.meta["command"] == "python -m trainer " + " ".join(argv)
    assert f"wrote {out}" in capsys.readouterr().out


@pytest.mark.slow
def test_the_cli_refuses_the_test_sets_seeds_and_an_empty_bank(tiny_models, tmp_path, capsys):
    from trainer.cli import main

    args = ["handovers", "--models", str(tiny_models), "--axis", "y", "--suites", "xyz",
            "--limit", "1", "--out", str(tmp_path / "y.npz"), "--no-progress"]
    assert main([*args, "--seed", "1"]) == 2
    assert "test set" in capsys.readouterr().err
    # with only y and z loaded no plan or re-plan has an x stage: nothing to keep
    x_args = [*args[:4], "x", *args[5:], "--only", "rotate-y,rotate-z"]
    assert main(x_args) == 2
    assert "nothing to keep" in capsys.readouterr().err
    assert not (tmp_path / "y.npz").exists()


@pytest.mark.slow
def test_a_primitive_trains_from_the_shipped_hand_overs(tmp_path):
    """The rollout workers make the env by task name: the package's bank is found there."""
    from trainer.cli import main
    from trainer.policy import Policy

    out = tmp_path / "y-handover"
    assert main(["train", "--task", "rotate-y-handover", "--out", str(out), "--steps", "400",
                 "--n-cycles", "2", "--n-batches", "2", "--batch-size", "32", "--hidden", "32",
                 "--n-test-episodes", "2", "--buffer-size", "2000", "--no-progress"]) == 0
    policy = Policy.load(out / "candidate")
    assert policy.task == "rotate-y-handover" and policy.axis == "y"
    assert len(ho.load_bank(ho.default_bank("y"))) > 1000
