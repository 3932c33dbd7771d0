"""The hand tasks: RotateX/Y/Z, RotateParallel and RotateXYZ on one fast env class.

All tasks keep gymnasium-robotics' ``MujocoHandBlockEnv`` dynamics unchanged
(same XML, 20 substeps, 100-step episodes, sparse reward, position ignored).
What differs from upstream, and why:

- success and reward use the sign-invariant angle (``trainer.rotation.quaternion.angle_between``):
  upstream scores q and -q as 2 pi apart, so ~18% of random-policy steps are
  mislabelled;
- the observation is read through precomputed qpos/qvel indices instead of 48
  name look-ups per step (bitwise identical, see ``tests/test_tasks.py``);
- ``step`` skips upstream's per-step re-derivation of the actuator ranges;
- RotateX/RotateY exist (upstream has only z, parallel, xyz): their goal is a
  uniform angle about the fixed world axis, applied to the start pose.

Start poses for RotateX/RotateY (``start=``), a choice that matters for chaining:
  ``identity``  the XML's flat pose, the paper's tasks; the goal is then R_axis(angle).
  ``yaw``       flat, random yaw as RotateZ's start. In a chained episode every
                x/y stage that follows a z stage, and every first stage (the test
                set starts from RotateZ's start), begins from exactly this.
  ``quarter``   a random multiple of pi/2 about the task's axis, then a random yaw:
                flat on any face, which covers stages after a +-pi/2 step.

And for RotateZ, ``tilted`` (task ``rotate-z-tilted``, the chain-aware z primitive): a
random yaw, then a uniform angle about world x or y, as the third stage of an a-b-a
chain about z receives the cube; the goal is a uniform yaw of that start. Measured
(``results/start_poses``): the plain z primitive, trained from flat starts only,
completes 6% of such third stages.
For RotateX and RotateY (``rotate-x-tilted``), ``tilted`` is a random yaw, then a uniform
angle about a horizontal axis of uniform direction: an x stage starts tilted after a y
stage (y-x-y, x-y-x's last) or after an x stage and a z one (x-z-x's last: tipped about x,
then turned about z, so about any horizontal axis), and z-x-z's x stage after a z stage
starts flat. The goal is a uniform turn about the task's axis from that start.

And ``handover`` (task ``rotate-y-handover``), for a one-axis task: the hand and the cube
as a recorded chained episode handed them to a stage about that axis (``trainer.hand.
handovers``): fingers where the previous stage left them, not at a settled reset. The goal
is a uniform turn about the axis from that start.

Perturbations (``trainer.hand.perturbation``, ``set_perturbation``): action latency, noise
on the observation and the action, and the cube's friction and mass, the hand's damping and
gains off nominal. Training's workers, the evaluation and the service all step this env, so
a spec acts the same everywhere; the identity spec (the default) takes the unperturbed code
path, bit for bit.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

try:  # gymnasium-robotics prints a notice about its Adroit envs at import; we use none
    import farama_notifications

    farama_notifications.notifications.pop("gymnasium_robotics", None)
except ImportError:  # pragma: no cover
    pass
from gymnasium_robotics.envs.shadow_dexterous_hand.manipulate_block import MujocoHandBlockEnv

from trainer.hand.constants import (
    ACTION_DIM,
    CUBE_POSE,
    CUBE_POSITION,
    CUBE_QUAT,
    CUBE_QVEL,
    DROP_HEIGHT,
    GOAL_QUAT,
    JOINT_QPOS,
    JOINT_QVEL,
    ON_PALM_HEIGHT,
    SETTLE_STEPS,
    GoalMode,
    StartMode,
    task_spec,
)
from trainer.hand.handovers import Bank, default_bank, load_bank
from trainer.hand.perturbation import (
    IDENTITY,
    NOISE_STREAM,
    SUBSTEP_S,
    SUBSTEPS,
    Perturbation,
)
from trainer.rotation.quaternion import quat_from_axis_angle, quat_mul, within_threshold


class HandRotateEnv(MujocoHandBlockEnv):
    """One-axis or multi-axis block rotation on the Shadow Hand, fast and sign-invariant."""

    def __init__(
        self,
        goal_mode: GoalMode = "z",
        start: StartMode = "upstream",
        render_mode: str | None = None,
        width: int = 480,
        height: int = 480,
        handovers: str | Path | None = None,
    ) -> None:
        if goal_mode not in ("x", "y", "z", "parallel", "xyz"):
            raise ValueError(f"goal_mode must be x, y, z, parallel or xyz, not {goal_mode!r}")
        if start not in ("identity", "yaw", "quarter", "upstream", "tilted", "handover"):
            raise ValueError("start must be identity, yaw, quarter, upstream, tilted or "
                             f"handover, not {start!r}")
        if start == "tilted" and goal_mode not in ("x", "y", "z"):
            raise ValueError("the tilted start is for the one-axis tasks only")
        if start == "handover" and goal_mode not in ("x", "y", "z"):
            raise ValueError("the handover start is for the one-axis tasks only")
        if start not in ("upstream", "tilted", "handover") and goal_mode not in ("x", "y"):
            raise ValueError("identity, yaw and quarter starts are for the x and y tasks only")
        if start == "upstream" and goal_mode in ("x", "y"):
            start = "yaw"
        self.goal_mode = goal_mode
        self.start = start
        # perturbation state first: the parent's __init__ reads an observation
        self._perturbation = IDENTITY
        self._plain = True  # the identity: today's code path, bit for bit
        self._obs_noise = False
        self._noise_rng = np.random.default_rng(NOISE_STREAM)
        self._pending: deque[np.ndarray] = deque()  # delayed ctrl, oldest first
        self._scratch: mujoco.MjData | None = None
        self._start_quat = np.array([1.0, 0.0, 0.0, 0.0])
        self.handovers: Bank | None = None
        if start == "handover":
            bank = load_bank(handovers if handovers is not None else default_bank(goal_mode))
            if bank.meta["axis"] != goal_mode:
                raise ValueError(f"a bank of {bank.meta['axis']} stages' hand-overs for a "
                                 f"{goal_mode} task")
            self.handovers = bank
        # The parent only knows five rotation modes and hard-wires its start
        # randomisation to yaw; x/y tasks and the tilted and handover starts pass 'z'
        # and draw their own start and goal.
        custom = goal_mode in ("x", "y") or start in ("tilted", "handover")
        self._custom = custom
        super().__init__(
            target_position="ignore",
            target_rotation="z" if custom else goal_mode,
            reward_type="sparse",
            randomize_initial_rotation=not custom,
            render_mode=render_mode,
            width=width,
            height=height,
        )
        if self.n_substeps != SUBSTEPS or self.model.opt.timestep != SUBSTEP_S:
            raise RuntimeError(f"the hand model steps {self.n_substeps} x "
                               f"{self.model.opt.timestep} s; trainer.hand.perturbation "
                               f"assumes {SUBSTEPS} x {SUBSTEP_S} s")

    # ------------------------------------------------------------------ fast paths
    def _env_setup(self, initial_qpos: dict) -> None:
        super()._env_setup(initial_qpos)
        self._index_model()  # the parent's __init__ reads an observation right after this

    def _index_model(self) -> None:
        """Precompute what upstream looks up by name on every step."""
        model = self.model
        robot = [n for n in self._model_names.joint_names if n.startswith("robot")]
        jids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n) for n in robot]
        self._robot_qpos_idx = np.array([model.jnt_qposadr[j] for j in jids])
        self._robot_qvel_idx = np.array([model.jnt_dofadr[j] for j in jids])
        obj = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, "object:joint")
        qa, va = int(model.jnt_qposadr[obj]), int(model.jnt_dofadr[obj])
        self._obj_qpos = slice(qa, qa + 7)
        self._obj_qvel = slice(va, va + 6)
        self._center_site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "object:center")
        lo, hi = model.actuator_ctrlrange[:, 0].copy(), model.actuator_ctrlrange[:, 1].copy()
        self._ctrl_lo, self._ctrl_hi = lo, hi
        self._ctrl_center = (hi + lo) / 2.0
        self._ctrl_half = (hi - lo) / 2.0
        # what a perturbation scales, and the nominal values it scales from
        self._cube_body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "object")
        self._cube_geoms = np.flatnonzero(model.geom_bodyid == self._cube_body)
        self._cube_priority = int(model.geom_priority.max()) + 1
        self._nominal = {
            "friction": model.geom_friction[self._cube_geoms].copy(),
            "priority": model.geom_priority[self._cube_geoms].copy(),
            "mass": float(model.body_mass[self._cube_body]),
            "inertia": model.body_inertia[self._cube_body].copy(),
            "damping": model.dof_damping[self._robot_qvel_idx].copy(),
            "kp": model.actuator_gainprm[:, 0].copy(),
            "bias": model.actuator_biasprm[:, 1].copy(),
        }
        self._scales = IDENTITY.model_scales

    def _get_obs(self) -> dict[str, np.ndarray]:
        qpos, qvel = self.data.qpos, self.data.qvel
        achieved = qpos[self._obj_qpos].copy()
        observation = np.concatenate(
            [qpos[self._robot_qpos_idx], qvel[self._robot_qvel_idx], qvel[self._obj_qvel], achieved]
        )
        if self._obs_noise:
            observation = self._noisy(observation)
        return {
            "observation": observation,
            "achieved_goal": achieved.copy(),
            "desired_goal": self.goal.ravel().copy(),
        }

    def _ctrl_for(self, action: np.ndarray) -> np.ndarray:
        return np.clip(self._ctrl_center + action * self._ctrl_half, self._ctrl_lo, self._ctrl_hi)

    def _set_action(self, action: np.ndarray) -> None:
        self.data.ctrl[:] = self._ctrl_for(action)

    def step(self, action: np.ndarray
             ) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (ACTION_DIM,):
            raise ValueError(f"action must have shape ({ACTION_DIM},), got {action.shape}")
        if self._plain:
            self._set_action(np.clip(action, -1.0, 1.0))
            mujoco.mj_step(self.model, self.data, nstep=self.n_substeps)
        else:
            self._perturbed_step(action)
        if self.render_mode == "human":
            self.render()
        obs = self._get_obs()
        success = float(within_threshold(obs["achieved_goal"][GOAL_QUAT], self.goal[GOAL_QUAT]))
        info = {"is_success": success}
        return obs, success - 1.0, False, False, info

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Upstream's reset; a seeded one also seeds the perturbation noises (their own
        stream: the start and goal a seed draws are the same under every perturbation)."""
        if seed is not None:
            self._noise_rng = np.random.default_rng([int(seed), NOISE_STREAM])
        self._pending.clear()
        return super().reset(seed=seed, options=options)

    # ------------------------------------------------------------------ perturbations
    @property
    def perturbation(self) -> Perturbation:
        """The spec in force (``IDENTITY`` unless ``set_perturbation`` said otherwise)."""
        return self._perturbation

    def set_perturbation(self, spec: Perturbation | Mapping[str, Any] | None,
                         noise_seed: int | None = None) -> None:
        """Apply ``spec`` (None: the identity) from now on; call it before a reset so the
        episode settles under it. The model's scaled quantities are always written from
        their nominal values, so specs do not compound and the identity restores the model
        bit for bit; queued delayed actions are dropped. ``noise_seed`` reseeds the noise
        generator (else a seeded reset does)."""
        if noise_seed is not None:
            self._noise_rng = np.random.default_rng([int(noise_seed), NOISE_STREAM])
        spec = Perturbation.coerce(spec) or IDENTITY
        if spec.is_identity:
            spec = IDENTITY
        self._pending.clear()
        if spec.model_scales != self._scales:
            self._scale_model(spec)
        self._perturbation = spec
        self._plain = spec.is_identity
        self._obs_noise = spec.has_obs_noise

    def _scale_model(self, spec: Perturbation) -> None:
        model, nominal = self.model, self._nominal
        friction, mass, damping, kp = spec.model_scales
        geoms = self._cube_geoms
        model.geom_friction[geoms] = nominal["friction"] * friction
        # a contact takes the larger friction of its geoms unless their priorities differ:
        # then the higher one's (the cube's)
        model.geom_priority[geoms] = (nominal["priority"] if friction == 1.0
                                      else self._cube_priority)
        model.dof_damping[self._robot_qvel_idx] = nominal["damping"] * damping
        model.actuator_gainprm[:, 0] = nominal["kp"] * kp
        model.actuator_biasprm[:, 1] = nominal["bias"] * kp
        if mass != self._scales[1]:
            model.body_mass[self._cube_body] = nominal["mass"] * mass
            model.body_inertia[self._cube_body] = nominal["inertia"] * mass
            # dof_M0, invweight0, subtreemass follow the mass only through mj_setConst;
            # it overwrites the state of the data it is given, so a scratch one
            if self._scratch is None:
                self._scratch = mujoco.MjData(model)
            mujoco.mj_setConst(model, self._scratch)
        self._scales = spec.model_scales

    def _perturbed_step(self, action: np.ndarray) -> None:
        """One env step under the spec: action noise, then the delay (see
        ``trainer.hand.perturbation``)."""
        spec = self._perturbation
        if spec.action_std > 0.0:
            action = action + self._noise_rng.normal(0.0, spec.action_std, ACTION_DIM)
        ctrl = self._ctrl_for(np.clip(action, -1.0, 1.0))
        steps, sub = spec.delay_steps, spec.delay_substeps
        if steps == 0 and sub == 0:
            self.data.ctrl[:] = ctrl
            mujoco.mj_step(self.model, self.data, nstep=self.n_substeps)
            return
        self._pending.append(ctrl)
        if len(self._pending) <= steps:  # nothing due this step: the held ctrl acts
            mujoco.mj_step(self.model, self.data, nstep=self.n_substeps)
            return
        if sub:
            mujoco.mj_step(self.model, self.data, nstep=sub)
        self.data.ctrl[:] = self._pending.popleft()
        mujoco.mj_step(self.model, self.data, nstep=self.n_substeps - sub)

    def _noisy(self, observation: np.ndarray) -> np.ndarray:
        """The observation with the spec's sensor noise (drawn group by group, in order)."""
        spec, rng = self._perturbation, self._noise_rng
        for std, part in ((spec.obs_qpos_std, JOINT_QPOS), (spec.obs_qvel_std, JOINT_QVEL),
                          (spec.obs_cube_pos_std, CUBE_POSITION)):
            if std > 0.0:
                observation[part] += rng.normal(0.0, std, part.stop - part.start)
        if spec.obs_cube_quat_std > 0.0:
            rotvec = rng.normal(0.0, spec.obs_cube_quat_std, 3)
            angle = float(np.linalg.norm(rotvec))
            if angle > 0.0:
                quat = observation[CUBE_QUAT]
                turned = quat_mul(quat_from_axis_angle(rotvec, angle), quat)
                observation[CUBE_QUAT] = turned / np.linalg.norm(turned)
        return observation

    # ------------------------------------------------------------ goal and metric
    def _is_success(self, achieved_goal: np.ndarray, desired_goal: np.ndarray) -> np.ndarray:
        return within_threshold(achieved_goal[..., GOAL_QUAT],
                                desired_goal[..., GOAL_QUAT]).astype(np.float32)

    def compute_reward(self, achieved_goal: np.ndarray, goal: np.ndarray,
                       info: Any) -> np.ndarray:
        """Sparse reward, 0 on success else -1, vectorised over leading axes (HER uses it)."""
        return self._is_success(achieved_goal, goal) - 1.0

    def cube_dropped(self) -> bool:
        """True when the cube's centre fell below the palm (upstream never checks)."""
        return bool(self.data.site_xpos[self._center_site, 2] < DROP_HEIGHT)

    def _reset_sim(self) -> bool:
        if not self._custom:
            return super()._reset_sim()
        self.data.time = self.initial_time
        self.data.qpos[:] = self.initial_qpos
        self.data.qvel[:] = self.initial_qvel
        if self.handovers is not None:
            return self._restore_handover(self.handovers,
                                          int(self.np_random.integers(len(self.handovers))))
        mujoco.mj_forward(self.model, self.data)
        pos = self.data.qpos[self._obj_qpos][:3].copy()
        quat = np.array([1.0, 0.0, 0.0, 0.0])
        if self.start == "quarter":
            k = int(self.np_random.integers(4))
            quat = quat_from_axis_angle(self.goal_mode, k * np.pi / 2)
        if self.start in ("yaw", "quarter", "tilted"):
            quat = quat_mul(quat_from_axis_angle("z", self.np_random.uniform(-np.pi, np.pi)), quat)
        if self.start == "tilted" and self.goal_mode == "z":  # what an x or y stage hands on
            axis = "xy"[int(self.np_random.integers(2))]
            quat = quat_mul(quat_from_axis_angle(axis, self.np_random.uniform(-np.pi, np.pi)),
                            quat)
        elif self.start == "tilted":  # tipped about any horizontal axis: see the module doc
            phi = self.np_random.uniform(-np.pi, np.pi)
            tip = np.array([np.cos(phi), np.sin(phi), 0.0])
            quat = quat_mul(quat_from_axis_angle(tip, self.np_random.uniform(-np.pi, np.pi)),
                            quat)
        pos += self.np_random.normal(size=3, scale=0.005)
        self._start_quat = quat / np.linalg.norm(quat)
        self.data.qpos[self._obj_qpos] = np.concatenate([pos, self._start_quat])
        self._settle()
        return bool(self.data.site_xpos[self._center_site, 2] > ON_PALM_HEIGHT)

    def _restore_handover(self, bank: Bank, i: int) -> bool:
        """Hand and cube as the bank's ``i``-th hand-over left them, moving as they were and
        the actuators holding the last action: no settle, since the point is a hand that
        is not at rest."""
        obs, action = bank.observation[i], bank.action[i]
        self.data.qpos[self._robot_qpos_idx] = obs[JOINT_QPOS]
        self.data.qvel[self._robot_qvel_idx] = obs[JOINT_QVEL]
        self.data.qpos[self._obj_qpos] = obs[CUBE_POSE]
        self.data.qvel[self._obj_qvel] = obs[CUBE_QVEL]
        self._set_action(action)
        mujoco.mj_forward(self.model, self.data)
        quat = obs[CUBE_POSE][3:]
        self._start_quat = quat / np.linalg.norm(quat)
        return bool(self.data.site_xpos[self._center_site, 2] > ON_PALM_HEIGHT)

    def _settle(self) -> None:
        """SETTLE_STEPS steps with the hand at rest, so a newly placed cube lies still."""
        for _ in range(SETTLE_STEPS):
            self._set_action(np.zeros(ACTION_DIM))
            mujoco.mj_step(self.model, self.data, nstep=self.n_substeps)
        mujoco.mj_forward(self.model, self.data)

    def _sample_goal(self) -> np.ndarray:
        if not self._custom:
            return super()._sample_goal()
        angle = self.np_random.uniform(-np.pi, np.pi)
        quat = quat_mul(quat_from_axis_angle(self.goal_mode, angle), self._start_quat)
        pos = self.data.qpos[self._obj_qpos][:3].copy()
        return np.concatenate([pos, quat / np.linalg.norm(quat)])

    # ----------------------------------------------------- state for the executor
    def set_goal(self, goal_quat: np.ndarray) -> None:
        """Point the episode at a new absolute orientation (chained stages do this)."""
        q = np.asarray(goal_quat, dtype=np.float64)
        self.goal = np.concatenate([self.data.qpos[self._obj_qpos][:3], q / np.linalg.norm(q)])

    def observation(self) -> dict[str, np.ndarray]:
        """The current observation dict, as ``step`` would return it."""
        return self._get_obs()

    def cube_pose(self) -> np.ndarray:
        """Cube position (3) and quaternion (4) as MuJoCo holds them."""
        return self.data.qpos[self._obj_qpos].copy()

    def set_cube_orientation(self, quat: np.ndarray) -> None:
        """Place the cube at an orientation and settle it, as the reset does."""
        q = np.asarray(quat, dtype=np.float64)
        self.data.qpos[self._obj_qpos.start + 3 : self._obj_qpos.stop] = q / np.linalg.norm(q)
        self.data.qvel[self._obj_qvel] = 0.0
        self._pending.clear()  # the hand is put at rest: no action is on its way
        self._settle()

    def bind_render_context(self) -> None:
        """Make this env's offscreen GL context current on the calling thread (an EGL
        context belongs to the thread that made it current; the service renders on its
        pool threads). Needs ``render_mode="rgb_array"``."""
        self.mujoco_renderer._get_viewer("rgb_array").make_context_current()

    def show_observation(self, observation: np.ndarray, goal_quat: np.ndarray) -> None:
        """Pose the hand and the cube as a recorded observation has them, the goal marker at
        ``goal_quat`` beside the cube: a kinematic replay (nothing is simulated) for
        rendering a recorded episode."""
        obs = np.asarray(observation, dtype=np.float64)
        self.data.qpos[self._robot_qpos_idx] = obs[JOINT_QPOS]
        self.data.qpos[self._obj_qpos] = obs[CUBE_POSE]
        self.goal = np.concatenate([obs[CUBE_POSITION], np.asarray(goal_quat, np.float64)])


def make_env(task: str, render_mode: str | None = None, **kwargs: Any) -> HandRotateEnv:
    """The bare env for a task name (no wrappers: the trainer counts its own steps)."""
    spec = task_spec(task)
    start = kwargs.pop("start", spec.start)
    return HandRotateEnv(goal_mode=spec.goal, start=start, render_mode=render_mode, **kwargs)

