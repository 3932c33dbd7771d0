"""The cube's symmetry group, the symmetric inputs, and the physics they rely on."""

from __future__ import annotations

import json

import mujoco
import numpy as np
import pytest

from trainer.cli import main
from trainer.hand.env import make_env
from trainer.her.symmetry import CUBE_ROTATIONS, rotation_matrix, symmetric_inputs
from trainer.policy import Policy
from trainer.rotation.quaternion import angle_between, quat_mul

FLAGS = ["--task", "rotate-x", "--n-cycles", "2", "--n-batches", "2", "--batch-size", "32",
         "--hidden", "32", "--n-test-episodes", "2", "--buffer-size", "2000", "--no-progress"]


def random_inputs(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    o = rng.standard_normal((n, 61))
    q = rng.standard_normal((n, 4))
    o[:, 57:61] = q / np.linalg.norm(q, axis=1, keepdims=True)
    g = rng.standard_normal((n, 7))
    g[:, 3:7] /= np.linalg.norm(g[:, 3:7], axis=1, keepdims=True)
    return o, g


def relabelled(o: np.ndarray, g: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The same physical state and goal with the cube's body axes renamed by ``s``."""
    o, g = o.copy(), g.copy()
    o[:, 57:61] = quat_mul(o[:, 57:61], s)
    o[:, 51:54] = o[:, 51:54] @ rotation_matrix(s)  # R(s)^T omega, row-wise
    g[:, 3:7] = quat_mul(g[:, 3:7], s)
    return o, g


def test_the_24_rotations_are_the_cube_group():
    mats = np.round(rotation_matrix(CUBE_ROTATIONS), 12) + 0.0  # + 0.0: no -0.0 bytes
    assert len({m.tobytes() for m in mats}) == 24
    for m in mats:  # signed permutations of determinant 1
        assert sorted(np.abs(m).ravel().tolist()) == [0.0] * 6 + [1.0] * 3
        assert np.isclose(np.linalg.det(m), 1.0)
    keys = {m.tobytes() for m in mats}
    for a in mats:
        for b in mats:
            assert (np.round(a @ b, 12) + 0.0).tobytes() in keys  # closed under composition


def test_one_input_per_physical_pose_and_nothing_physical_changes():
    o, g = random_inputs(500)
    so, sg = symmetric_inputs(o, g)
    for s in CUBE_ROTATIONS:
        ro, rg = symmetric_inputs(*relabelled(o, g, s))
        np.testing.assert_allclose(ro, so, atol=1e-9)
        np.testing.assert_allclose(rg, sg, atol=1e-9)
    q, sq = o[:, 57:61], so[:, 57:61]
    # the rotation still to go, the world-frame spin and everything else stay
    np.testing.assert_allclose(angle_between(sq, sg[:, 3:7]), angle_between(q, g[:, 3:7]),
                               atol=1e-9)
    world = np.einsum("nij,nj->ni", rotation_matrix(q), o[:, 51:54])
    np.testing.assert_allclose(np.einsum("nij,nj->ni", rotation_matrix(sq), so[:, 51:54]),
                               world, atol=1e-9)
    rest = np.r_[0:51, 54:57]
    np.testing.assert_array_equal(so[:, rest], o[:, rest])
    np.testing.assert_array_equal(sg[:, :3], g[:, :3])
    # the frame nearest the world: within the group's covering radius (62.8 deg) of it
    assert np.all(sq[:, 0] >= np.cos(np.radians(62.8) / 2) - 1e-9)
    assert np.all(np.sum(sq * sg[:, 3:7], axis=1) >= 0)
    assert np.array_equal(o, random_inputs(500)[0])  # inputs untouched


def test_the_hand_treats_a_relabelled_cube_alike():
    """The assumption the feature rests on, in MuJoCo: the block is a uniform box, so the
    same state with its body axes renamed steps to the same motion (up to the contact
    solver's tolerance, far under the 0.1 rad success threshold)."""
    env = make_env("rotate-z")
    env.reset(seed=3)
    start = mujoco.MjData(env.model)
    mujoco.mj_copyData(start, env.model, env.data)
    action = np.random.default_rng(0).uniform(-1, 1, 20)

    def one_step(s: np.ndarray) -> np.ndarray:
        mujoco.mj_copyData(env.data, env.model, start)
        qpos = env.data.qpos[env._obj_qpos]
        env.data.qpos[env._obj_qpos.start + 3:env._obj_qpos.stop] = quat_mul(qpos[3:], s)
        mujoco.mj_forward(env.model, env.data)
        return env.step(action)[0]["observation"]

    base = one_step(np.array([1.0, 0.0, 0.0, 0.0]))
    for s in CUBE_ROTATIONS[1:]:
        obs = one_step(s)
        assert np.abs(obs[54:57] - base[54:57]).max() < 2e-4  # cube position, m
        assert float(angle_between(obs[57:61], quat_mul(base[57:61], s))) < 1e-2
        assert np.abs(obs[:24] - base[:24]).max() < 2e-3  # the hand's joints, rad


@pytest.mark.slow
def test_a_symmetric_run_serves_a_policy_blind_to_relabelling(tmp_path, capsys):
    out = tmp_path / "rx"
    assert main(["train", "--out", str(out), "--steps", "400", "--symmetric", *FLAGS]) == 0
    manifest = json.loads((out / "candidate" / "manifest.json").read_text())
    assert manifest["config"]["symmetric"] is True and manifest["preset"] == "custom"
    policy = Policy.load(out / "candidate")
    # the normaliser learned the symmetric inputs: their w is never under cos(31.4 deg)
    assert policy.stats["o_mean"][57] > 0.85 and policy.stats["g_mean"][3] > 0.85
    o, g = random_inputs(64, seed=1)
    u = policy.act(o, g)
    for s in CUBE_ROTATIONS[[3, 11, 17]]:
        np.testing.assert_allclose(policy.act(*relabelled(o, g, s)), u, atol=1e-5)
    assert not np.allclose(policy.act(o, relabelled(o, g, CUBE_ROTATIONS[5])[1]), u,
                           atol=1e-5)  # the goal alone renamed is another goal
    # a resumed run cannot switch the inputs its networks learned on
    assert main(["train", "--out", str(out), "--steps", "800", "--resume",
                 "--no-symmetric", *FLAGS[2:]]) == 2
    assert "symmetric is True in the saved run" in capsys.readouterr().err


@pytest.mark.parametrize("bad", ["yes", 1, None])
def test_a_manifest_must_say_symmetric_as_a_boolean(tmp_path, bad):
    from trainer.policy import CheckpointError, save_untrained

    save_untrained(tmp_path / "m", "rotate-z")
    path = tmp_path / "m" / "manifest.json"
    manifest = json.loads(path.read_text())
    manifest["config"]["symmetric"] = bad
    path.write_text(json.dumps(manifest))
    with pytest.raises(CheckpointError, match=r"config\.symmetric"):
        Policy.load(tmp_path / "m")


def test_the_symmetric_preset_is_named_apart_from_its_plain_twin():
    from trainer.her.presets import preset_config, preset_name

    sym = preset_config("fast40-sym", task="rotate-y", total_steps=10, seed=3)
    assert sym.symmetric and preset_name(sym) == "fast40-sym"
    assert preset_name(preset_config("fast40", symmetric=True)) == "fast40-sym"
    assert preset_name(preset_config("fast40-sym", symmetric=False)) == "fast40"
