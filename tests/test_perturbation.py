"""The perturbation suite: each perturbation read back from the real MuJoCo model and data.

The identity spec must leave every trajectory what it was before perturbations existed:
``PINNED`` holds rollouts recorded with the env as it was (commit 7b9701d), and an env
that was perturbed and set back must step bit for bit as a fresh one.
"""

from __future__ import annotations

import hashlib
import json
from importlib import metadata

import mujoco
import numpy as np
import pytest
import torch

from trainer.chain.executor import Executor
from trainer.chain.request import EpisodeRequest
from trainer.hand.constants import (
    ACTION_DIM,
    CUBE_POSE,
    CUBE_POSITION,
    CUBE_QUAT,
    CUBE_QVEL,
    JOINT_QPOS,
    JOINT_QVEL,
)
from trainer.hand.env import HandRotateEnv, make_env
from trainer.hand.perturbation import (
    IDENTITY,
    SUBSTEPS,
    Perturbation,
    PerturbationError,
)
from trainer.policy import Policy, save_untrained
from trainer.rotation.quaternion import angle_between
from trainer.rotation.validation import RequestError

PLATFORM = {"mujoco": "3.11.0", "numpy": "2.4.6", "torch": "2.13.0+cpu"}
PINNED_CPU = "AVX2"
"""Recorded on an AMD EPYC (AVX2) before ``trainer.hand.perturbation`` existed."""
PINNED_ROLLOUTS = {
    "rotate-z": "00e68963a47f7065a0e9a3cf686a496970cf88dd4d269ad71f62c8885ad178f4",
    "rotate-y": "62fb91a1e85ede860236e75b84aae7b11112f74d775b04213f304ad362fc8aba",
    "rotate-z-tilted": "c00125c78192cb5e91667da2f3bcecb131e01621e60968f50685973b5532c51a",
    "rotate-y-handover": "2e01177ba01a410c7133a0855b77e4d4c2800e2f28fd6b99f8092a17b9e4f2c2",
}
PINNED_EPISODE = "815e45ce667f383f59bb15dcaabfe188b2a8efd22b4e99274514e0f7cab83a0a"
"""A served-default chained episode (z-y-z, converge, aware) on untrained models.

Re-pinned 2026-12-22 (an AVX2 machine; the pin is only checked on one): the measured planner
(#37, 40aadd4) re-plans a missed turn in halves where the old rules retried it whole, and
bfaed8b added each stage's ``move`` and ``part``; both were intended, the first two stages'
trajectories are unchanged, and no AVX2 run had checked the pin since."""


def _platform_matches() -> bool:
    here = {"mujoco": metadata.version("mujoco"), "numpy": metadata.version("numpy"),
            "torch": torch.__version__}
    return here == PLATFORM and torch.backends.cpu.get_cpu_capability() == PINNED_CPU


def rollout_digest(env: HandRotateEnv, seed: int, steps: int = 40, episodes: int = 2) -> str:
    """Two episodes of seeded uniform actions: observations, ctrl, velocities, rewards."""
    h = hashlib.sha256()
    rng = np.random.default_rng(seed)
    for e in range(episodes):
        obs, _ = env.reset(seed=seed if e == 0 else None)
        for k in ("observation", "achieved_goal", "desired_goal"):
            h.update(obs[k].tobytes())
        for _ in range(steps):
            obs, reward, _, _, _ = env.step(rng.uniform(-1.0, 1.0, ACTION_DIM))
            for k in ("observation", "achieved_goal"):
                h.update(obs[k].tobytes())
            h.update(env.data.ctrl.tobytes())
            h.update(env.data.qvel.tobytes())
            h.update(np.float64(reward).tobytes())
    return h.hexdigest()


EVERYTHING = Perturbation(delay_steps=1, delay_substeps=7, obs_qpos_std=0.01, obs_qvel_std=0.1,
                          obs_cube_pos_std=0.002, obs_cube_quat_std=0.02, action_std=0.05,
                          friction_scale=0.7, mass_scale=1.5, damping_scale=1.3, kp_scale=0.8)


@pytest.fixture(scope="module")
def served_models(tmp_path_factory) -> dict[str, Policy]:
    root = tmp_path_factory.mktemp("perturb-models")
    out = {}
    for i, task in enumerate(("rotate-y", "rotate-z")):
        save_untrained(root / task, task, hidden=16, layers=2, seed=40 + i)
        out[task] = Policy.load(root / task)
    return out


def served_request(**kwargs: object) -> EpisodeRequest:
    """``/episode``'s defaults (z-y-z, converge, aware), short stages."""
    base: dict[str, object] = dict(rotation=[0.5, 0.5, -0.5, 0.5], sequence="zyz",
                                   mode="converge", tilted_stages="aware", steps_per_stage=10,
                                   seed=9, record="full")
    return EpisodeRequest(**{**base, **kwargs})  # type: ignore[arg-type]


READOUT_FIELDS = ("readout", "held_steps", "paper_success")
"""Added to every record by the strict read-out (#36) after the pin; left out of it, so the
pin still says the episode's trajectory, stages and success are the ones recorded."""


def record_digest(record: dict[str, object]) -> str:
    kept = {k: v for k, v in record.items() if k not in READOUT_FIELDS}
    return hashlib.sha256(json.dumps(kept, sort_keys=True).encode()).hexdigest()


# ------------------------------------------------------------------------ the spec
def test_spec_is_frozen_validated_and_names_the_bad_key():
    assert IDENTITY.is_identity and Perturbation.from_dict({}) == IDENTITY
    with pytest.raises(AttributeError):
        IDENTITY.kp_scale = 2.0  # type: ignore[misc]
    for bad, key in (({"obs_qpos_std": -0.1}, "obs_qpos_std"), ({"action_std": float("nan")},
                     "action_std"), ({"delay_substeps": SUBSTEPS}, "delay_substeps"),
                     ({"delay_steps": 1.0}, "delay_steps"), ({"mass_scale": True}, "mass_scale"),
                     ({"kp_scale": 0.0}, "kp_scale"), ({"latency": 1}, "latency")):
        with pytest.raises(PerturbationError) as info:
            Perturbation.from_dict(bad)
        assert info.value.field == key
    with pytest.raises(PerturbationError, match="known: delay_steps"):
        Perturbation.from_dict({"latency": 1})
    assert Perturbation(mass_scale=2).mass_scale == 2.0
    sixty = Perturbation.with_delay_ms(60)
    assert (sixty.delay_steps, sixty.delay_substeps, sixty.delay_total_substeps) == (1, 10, 30)
    assert sixty.delay_s == pytest.approx(0.06)
    with pytest.raises(PerturbationError):
        Perturbation.with_delay_ms(3)
    assert Perturbation(friction_scale=0.7).changed() == {"friction_scale": 0.7}


def test_request_refuses_a_bad_perturbation_naming_the_key():
    for bad, name in (({"obs_qpos_std": -1.0}, "perturbation.obs_qpos_std"),
                      ({"bogus": 1.0}, "perturbation.bogus"), ([1, 2], "perturbation")):
        with pytest.raises(RequestError) as info:
            served_request(perturbation=bad).validate()
        assert info.value.field == name
    served_request(perturbation={"delay_steps": 1}).validate()
    assert served_request(perturbation={"kp_scale": 0.8}).perturbation_spec() == \
        Perturbation(kp_scale=0.8)


# --------------------------------------------------------------- identity, bit for bit
def test_identity_is_bit_for_bit_the_unperturbed_env():
    """Today's rollouts (pinned where recorded), and a perturbed env set back to the identity
    steps exactly as a fresh one: the model is restored bit for bit, mj_setConst included."""
    if _platform_matches():
        for task, digest in PINNED_ROLLOUTS.items():
            assert rollout_digest(make_env(task), 3) == digest, task
    fresh = rollout_digest(make_env("rotate-z"), 3)
    env = make_env("rotate-z")
    pristine = {k: getattr(env.model, k).copy() for k in (
        "geom_friction", "geom_priority", "body_mass", "body_inertia", "body_invweight0",
        "dof_invweight0", "dof_M0", "body_subtreemass", "dof_damping", "actuator_gainprm",
        "actuator_biasprm")}
    env.set_perturbation(EVERYTHING)
    assert rollout_digest(env, 3) != fresh
    env.set_perturbation(None)
    for k, v in pristine.items():
        assert np.array_equal(getattr(env.model, k), v), k
    assert rollout_digest(env, 3) == fresh
    env.set_perturbation({})
    assert env.perturbation is IDENTITY and rollout_digest(env, 3) == fresh


def test_served_episode_is_unchanged_by_the_identity(served_models):
    """A real chained episode (the service's default configuration) on pooled envs: the
    identity gives today's record, before and after a perturbed request on the same env."""
    ex = Executor(served_models, max_batch=1)
    nominal = ex.run(served_request()).to_dict()
    if _platform_matches():
        assert record_digest(nominal) == PINNED_EPISODE
    delayed = ex.run(served_request(perturbation={"delay_steps": 1})).to_dict()
    assert delayed != nominal
    assert ex.run(served_request(perturbation={})).to_dict() == nominal
    again = ex.run(served_request(perturbation=EVERYTHING)).to_dict()
    assert again == ex.run(served_request(perturbation=EVERYTHING)).to_dict()  # seeded noise


def test_the_controller_sees_the_observed_pose_the_readout_the_true_one(served_models,
                                                                        monkeypatch):
    """Under cube-quaternion noise every pose the planner is asked about is one the policy
    observed (noise and all), never the simulator's true one; the record's read-out and
    trajectory stay the truth. Nominally the two are the same numbers."""
    from trainer.chain.planner import Planner

    asked: list[np.ndarray] = []
    real = Planner.primitive

    def spying(self, stage, current, *args, **kwargs):  # type: ignore[no-untyped-def]
        asked.append(np.array(current))
        return real(self, stage, current, *args, **kwargs)

    monkeypatch.setattr(Planner, "primitive", spying)
    ex = Executor(served_models, max_batch=1)
    for std in (0.05, 0.0):
        asked.clear()
        rec = ex.run(served_request(perturbation={"obs_cube_quat_std": std})).to_dict()
        seen = np.asarray(rec["trajectory"]["observation"])[:, CUBE_QUAT]
        true = np.asarray(rec["trajectory"]["quaternion"])
        assert len(asked) >= 2
        for pose in asked:
            step = int(np.argmin(np.abs(seen - pose).sum(axis=1)))
            assert np.array_equal(seen[step], pose)
            if std > 0:
                assert angle_between(true[step], pose) > 1e-4  # the estimate, not the truth
            else:
                assert np.array_equal(true[step], pose)
        final = float(angle_between(true[-1], rec["target"]))
        assert rec["angle_error"] == pytest.approx(final, abs=1e-12)


def test_action_smoothing_filters_what_the_hand_is_sent(served_models):
    """rules.action_smoothing s: every action sent after the episode's first is s times the
    one sent before plus (1 - s) times the policy's; 0 sends the policy's own."""
    from trainer.chain.episodes import Run, Trace
    from trainer.chain.rules import ChainRules

    run = Run(make_env("rotate-z"), Trace("summary"), np.array([1.0, 0, 0, 0]),
              rules=ChainRules(action_smoothing=0.5))
    first, second = np.full(ACTION_DIM, 0.8), np.full(ACTION_DIM, -0.4)
    assert np.array_equal(run.filtered(first), first)
    assert np.allclose(run.filtered(second), 0.5 * first + 0.5 * second)
    ex = Executor(served_models, max_batch=1)
    plain = ex.run(served_request(record="full")).to_dict()
    smooth = ex.run(served_request(record="full", rules={"action_smoothing": 0.6})).to_dict()
    a0, a1 = np.asarray(plain["trajectory"]["action"]), np.asarray(smooth["trajectory"]["action"])
    assert np.array_equal(a0[0], a1[0])  # the same state, nothing sent before
    raw = (a1[1:] - 0.6 * a1[:-1]) / 0.4  # what the policy asked for
    assert np.all(np.abs(raw) <= 1 + 1e-9) and not np.allclose(raw, a1[1:])
    assert plain == ex.run(served_request(record="full", rules={"action_smoothing": 0.0})
                           ).to_dict()
    with pytest.raises(RequestError, match=r"rules\.action_smoothing"):
        served_request(rules={"action_smoothing": 1.0}).validate()


# --------------------------------------------------------------------- the delay
@pytest.mark.parametrize(("steps", "substeps"), [(0, 5), (0, 10), (1, 0), (1, 10), (2, 3)])
def test_delayed_action_reaches_ctrl_at_its_substep(monkeypatch, steps, substeps):
    """data.ctrl read at every MuJoCo substep: the action chosen at step t acts from
    substep 20 (t + steps) + substeps on, the one before it (or the reset's) until then."""
    env = make_env("rotate-z")
    env.set_perturbation(Perturbation(delay_steps=steps, delay_substeps=substeps))
    env.reset(seed=1)
    held = env.data.ctrl.copy()
    seen: list[np.ndarray] = []
    real = mujoco.mj_step

    def recording(model: mujoco.MjModel, data: mujoco.MjData, nstep: int = 1) -> None:
        for _ in range(nstep):
            seen.append(data.ctrl.copy())
            real(model, data)

    monkeypatch.setattr(mujoco, "mj_step", recording)
    n = 5
    actions = [np.full(ACTION_DIM, -0.8 + 0.3 * t) for t in range(n)]
    for a in actions:
        env.step(a)
    assert len(seen) == n * SUBSTEPS
    delay = steps * SUBSTEPS + substeps
    for k, ctrl in enumerate(seen):
        j = (k - delay) // SUBSTEPS  # the latest action due by substep k
        want = held if j < 0 else env._ctrl_for(actions[j])
        assert np.array_equal(ctrl, want), (k, j)
    # a reset drops the queue: the first step holds the settled hand's ctrl again
    env.reset(seed=2)
    held, seen[:] = env.data.ctrl.copy(), []
    env.step(np.ones(ACTION_DIM))
    assert all(np.array_equal(c, held) for c in seen[:delay])


# ---------------------------------------------------------------------- the noises
def test_observation_noise_has_its_std_per_group_and_spares_the_truth():
    spec = Perturbation(obs_qpos_std=0.01, obs_qvel_std=0.05, obs_cube_pos_std=0.003,
                        obs_cube_quat_std=0.02)
    env = make_env("rotate-z")
    env.set_perturbation(spec)
    obs, _ = env.reset(seed=4)
    true = np.concatenate([env.data.qpos[env._robot_qpos_idx], env.data.qvel[env._robot_qvel_idx],
                           env.data.qvel[env._obj_qvel], env.data.qpos[env._obj_qpos]])
    assert np.array_equal(obs["achieved_goal"], env.cube_pose())  # the truth, noise-free
    draws = np.array([env.observation()["observation"] for _ in range(3000)])
    err = draws - true
    for part, std in ((JOINT_QPOS, 0.01), (JOINT_QVEL, 0.05), (CUBE_POSITION, 0.003)):
        assert np.std(err[:, part]) == pytest.approx(std, rel=0.05)
        assert abs(np.mean(err[:, part])) < 0.1 * std
    assert np.all(err[:, CUBE_QVEL] == 0.0)
    angles = angle_between(draws[:, CUBE_QUAT], true[CUBE_QUAT])
    assert np.sqrt(np.mean(angles**2) / 3.0) == pytest.approx(0.02, rel=0.05)
    assert np.allclose(np.linalg.norm(draws[:, CUBE_QUAT], axis=1), 1.0)
    # seeded: the same seed draws the same noise; the start and goal are the nominal ones
    again = make_env("rotate-z")
    again.set_perturbation(spec)
    obs2, _ = again.reset(seed=4)
    assert np.array_equal(obs2["observation"], obs["observation"])
    nominal, _ = make_env("rotate-z").reset(seed=4)
    assert np.array_equal(nominal["desired_goal"], obs["desired_goal"])
    assert np.array_equal(nominal["observation"][CUBE_POSE], true[CUBE_POSE])


def test_action_noise_has_its_std_in_ctrl():
    env = make_env("rotate-z")
    env.set_perturbation(Perturbation(action_std=0.05))
    env.reset(seed=5)
    got = []
    for _ in range(150):
        env.step(np.zeros(ACTION_DIM))
        got.append((env.data.ctrl - env._ctrl_center) / env._ctrl_half)
    noise = np.array(got)
    assert np.std(noise) == pytest.approx(0.05, rel=0.05) and abs(noise.mean()) < 0.005


# ------------------------------------------------------------------------ the physics
def _cube_contacts(env: HandRotateEnv) -> list[np.ndarray]:
    cube = set(env._cube_geoms.tolist())
    return [c.friction.copy() for c in env.data.contact[:env.data.ncon]
            if c.geom1 in cube or c.geom2 in cube]


@pytest.mark.parametrize("scale", [0.7, 1.3])
def test_friction_is_the_cubes_in_its_contacts(scale):
    env = make_env("rotate-z")
    env.set_perturbation(Perturbation(friction_scale=scale))
    env.reset(seed=0)
    mujoco.mj_forward(env.model, env.data)
    contacts = _cube_contacts(env)
    assert contacts, "the settled cube should touch the palm"
    for friction in contacts:  # (slide, slide, torsion, roll, roll), the cube's own
        assert friction[:3] == pytest.approx([scale, scale, 0.005 * scale])
    env.set_perturbation(None)  # back to MuJoCo's rule: the larger, the hand's 1.0
    env.reset(seed=0)
    mujoco.mj_forward(env.model, env.data)
    assert all(f[0] == 1.0 for f in _cube_contacts(env))
    assert np.all(env.model.geom_priority == 0)


@pytest.mark.parametrize("scale", [0.7, 1.5])
def test_mass_and_inertia_act_in_free_fall(scale):
    """The cube lifted clear of the hand, at rest: gravity alone gives -g whatever the mass
    (mj_setConst ran: without it -g x scale); a force and a torque give F / m and tau / I."""
    env = make_env("rotate-z")
    nominal_mass = float(env.model.body_mass[env._cube_body])
    nominal_inertia = env.model.body_inertia[env._cube_body].copy()
    env.set_perturbation(Perturbation(mass_scale=scale))
    env.reset(seed=0)
    m, d, body = env.model, env.data, env._cube_body
    assert m.body_mass[body] == pytest.approx(nominal_mass * scale)
    assert np.allclose(m.body_inertia[body], nominal_inertia * scale)
    d.qpos[env._obj_qpos.start + 2] = 1.5
    d.qvel[:] = 0.0
    mujoco.mj_forward(m, d)
    assert not _cube_contacts(env)
    lin = slice(env._obj_qvel.start, env._obj_qvel.start + 3)
    ang = slice(env._obj_qvel.start + 3, env._obj_qvel.stop)
    g = m.opt.gravity[2]
    assert d.qacc[lin] == pytest.approx([0.0, 0.0, g], abs=1e-9)
    force, torque = 0.5, 1e-4
    d.xfrc_applied[body] = [0.0, 0.0, force, torque, 0.0, 0.0]
    mujoco.mj_forward(m, d)
    assert d.qacc[lin][2] == pytest.approx(g + force / (nominal_mass * scale), rel=1e-9)
    assert np.linalg.norm(d.qacc[ang]) == pytest.approx(torque / (nominal_inertia[0] * scale),
                                                        rel=1e-9)


def test_damping_scales_the_hand_joints_damper_force():
    env = make_env("rotate-z")
    nominal = env.model.dof_damping.copy()
    env.set_perturbation(Perturbation(damping_scale=1.3))
    env.reset(seed=0)
    dofs = env._robot_qvel_idx
    assert np.allclose(env.model.dof_damping[dofs], 1.3 * nominal[dofs])
    others = np.setdiff1d(np.arange(env.model.nv), dofs)
    assert np.array_equal(env.model.dof_damping[others], nominal[others])
    env.data.qvel[:] = 0.0
    env.data.qvel[dofs] = 0.5
    mujoco.mj_forward(env.model, env.data)
    assert env.data.qfrc_damper[dofs] == pytest.approx(-0.5 * 1.3 * nominal[dofs])


def test_kp_scales_the_actuator_force():
    """Position actuators: force = kp (ctrl - length), gainprm[0] and biasprm[1] scaled as one."""
    env = make_env("rotate-z")
    kp = env.model.actuator_gainprm[:, 0].copy()
    env.set_perturbation(Perturbation(kp_scale=0.8))
    env.reset(seed=0)
    m, d = env.model, env.data
    assert np.allclose(m.actuator_gainprm[:, 0], 0.8 * kp)
    assert np.allclose(m.actuator_biasprm[:, 1], -0.8 * kp)
    mujoco.mj_forward(m, d)
    lo, hi = m.actuator_ctrlrange[:, 0], m.actuator_ctrlrange[:, 1]
    d.ctrl[:] = np.clip(d.actuator_length + 0.05, lo, hi)
    mujoco.mj_forward(m, d)
    want = 0.8 * kp * (d.ctrl - d.actuator_length)
    assert np.all(np.abs(want) < m.actuator_forcerange[:, 1])  # no force limit in the way
    assert d.actuator_force == pytest.approx(want, rel=1e-9, abs=1e-12)
    assert np.any(np.abs(want) > 1e-3)


def test_spec_set_mid_life_does_not_compound():
    env = make_env("rotate-z")
    mass = float(env.model.body_mass[env._cube_body])
    for _ in range(3):
        env.set_perturbation(Perturbation(mass_scale=1.5, kp_scale=0.8))
    assert env.model.body_mass[env._cube_body] == pytest.approx(1.5 * mass)
    env.set_perturbation(Perturbation(kp_scale=0.8))
    assert env.model.body_mass[env._cube_body] == mass

