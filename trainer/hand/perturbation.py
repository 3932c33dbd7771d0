"""What a real hand does that the simulator does not: latency, sensor noise, physics off nominal.

A ``Perturbation`` is a frozen, validated spec; ``HandRotateEnv.set_perturbation`` applies
it, the same way for training (the rollout workers step the same env), evaluation and the
service (``EpisodeRequest.perturbation``). The default spec is the identity and the env
then takes exactly today's code path: every trajectory stays bit for bit what it was
(``tests/test_perturbation.py`` pins it).

What each field does (the env applies it; ``docs/robustness.md`` says how each is checked):

- ``delay_steps``, ``delay_substeps``: action latency. An env step is ``SUBSTEPS`` MuJoCo
  substeps of ``SUBSTEP_S`` (20 x 2 ms = 40 ms). With a delay of ``k`` substeps the action
  chosen at a step takes effect ``k`` substeps into that step, the previous one held until
  then; whole steps of delay queue the actions, so the action chosen at step ``t`` acts
  from substep ``SUBSTEPS * (t + delay_steps) + delay_substeps``. Before the first delayed
  action arrives the hand holds what it held at the reset.
- ``obs_qpos_std``, ``obs_qvel_std``, ``obs_cube_pos_std``: Gaussian noise (std) added to
  the observation's joint positions (rad), joint velocities (rad/s) and cube position (m).
- ``obs_cube_quat_std``: the observed cube quaternion is turned by a small random rotation
  whose rotation vector has this std (rad) per world axis (so an RMS angle of sqrt(3) x it).
  Noise reaches only the policy's ``observation``: ``achieved_goal``, the reward, success
  and ``cube_pose`` stay the true state.
- ``action_std``: Gaussian noise (std) added to the normalised action before its clip to
  [-1, 1].
- ``friction_scale``: the cube's geom friction (sliding, torsional, rolling) times this,
  and the cube's geoms given priority over the hand's, so the cube's friction is the
  contact's: MuJoCo otherwise takes the larger of the two geoms' (the hand's 1.0), and a
  cube scaled down alone changes nothing.
- ``mass_scale``: the cube's mass and its inertia times this, then ``mj_setConst`` (without
  it MuJoCo keeps the precomputed ``dof_M0``/``invweight0`` and a cube in free fall
  accelerates at -9.81 x the scale).
- ``damping_scale``: the hand joints' damping times this.
- ``kp_scale``: the position actuators' gain ``kp`` times this (``gainprm[0]`` and
  ``biasprm[1] = -kp`` together, so the actuator still pulls to its target).

The noises come from the env's own generator, seeded by each seeded reset (and otherwise
continuing), never from the env's start-and-goal generator: a seed gives the same start and
goal under every spec, and the same noise under the same spec.

Training (``TrainConfig.perturb``, ``--perturb``) draws a spec per exploring episode with
``draw_training``; its test episodes stay nominal.

Standard library and numpy only, so a request and the service's schema check a spec
without MuJoCo.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, fields
from typing import Any

import numpy as np

SUBSTEPS = 20
"""MuJoCo substeps per env step (upstream's ``n_substeps``; the env checks its model)."""
SUBSTEP_S = 0.002
"""Seconds of one substep (the XML's timestep; the env checks its model)."""
STEP_S = SUBSTEPS * SUBSTEP_S
"""Seconds of one env step: 40 ms."""
MAX_DELAY_STEPS = 10
"""Whole steps of latency at most (400 ms)."""
NOISE_STREAM = 0x5E45_0E15
"""Mixed into a reset's seed for the noise generator, so its stream is not the env's."""


class PerturbationError(ValueError):
    """A spec that cannot be applied; ``field`` names the key to blame (None: the whole)."""

    def __init__(self, field_name: str | None, message: str) -> None:
        super().__init__(message)
        self.field = field_name
        self.message = message


@dataclass(frozen=True)
class Perturbation:
    """One perturbation of the hand, its sensors and the cube; the default is the identity."""

    delay_steps: int = field(default=0, metadata={
        "help": "whole env steps (40 ms each) an action waits before it acts",
        "min": 0, "max": MAX_DELAY_STEPS, "unit": "steps"})
    delay_substeps: int = field(default=0, metadata={
        "help": f"further substeps (2 ms each, under {SUBSTEPS}) into the step before the "
                "new action acts; the previous action is held until then",
        "min": 0, "max": SUBSTEPS - 1, "unit": "substeps"})
    obs_qpos_std: float = field(default=0.0, metadata={
        "help": "std of Gaussian noise on the observed joint positions",
        "min": 0.0, "max": 1.0, "unit": "rad"})
    obs_qvel_std: float = field(default=0.0, metadata={
        "help": "std of Gaussian noise on the observed joint velocities",
        "min": 0.0, "max": 10.0, "unit": "rad/s"})
    obs_cube_pos_std: float = field(default=0.0, metadata={
        "help": "std of Gaussian noise on the observed cube position",
        "min": 0.0, "max": 0.1, "unit": "m"})
    obs_cube_quat_std: float = field(default=0.0, metadata={
        "help": "std per world axis of the rotation vector of a random rotation applied to "
                "the observed cube quaternion",
        "min": 0.0, "max": 1.0, "unit": "rad"})
    action_std: float = field(default=0.0, metadata={
        "help": "std of Gaussian noise on the normalised action, before its clip to [-1, 1]",
        "min": 0.0, "max": 1.0, "unit": ""})
    friction_scale: float = field(default=1.0, metadata={
        "help": "the cube's friction times this (its geoms then take priority in contacts)",
        "min": 0.05, "max": 10.0, "unit": ""})
    mass_scale: float = field(default=1.0, metadata={
        "help": "the cube's mass and inertia times this (then mj_setConst)",
        "min": 0.05, "max": 10.0, "unit": ""})
    damping_scale: float = field(default=1.0, metadata={
        "help": "the hand joints' damping times this",
        "min": 0.0, "max": 10.0, "unit": ""})
    kp_scale: float = field(default=1.0, metadata={
        "help": "the position actuators' gain kp times this (gainprm[0] and biasprm[1])",
        "min": 0.05, "max": 10.0, "unit": ""})

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            lo, hi = f.metadata["min"], f.metadata["max"]
            if f.type in ("int", int):
                if isinstance(value, bool) or not isinstance(value, int):
                    raise PerturbationError(f.name, f"{f.name} must be an integer, "
                                                    f"got {value!r}")
            else:
                if isinstance(value, bool) or not isinstance(value, int | float):
                    raise PerturbationError(f.name, f"{f.name} must be a number, got {value!r}")
                if not math.isfinite(value):
                    raise PerturbationError(f.name, f"{f.name} must be finite, got {value!r}")
                object.__setattr__(self, f.name, float(value))
            if not lo <= value <= hi:
                raise PerturbationError(f.name, f"{f.name} must be in [{lo:g}, {hi:g}], "
                                                f"got {value!r}")

    # ------------------------------------------------------------------ reading
    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Perturbation:
        """A spec from a mapping of field names (absent ones keep the identity); an unknown
        key is refused with the known ones named."""
        if not isinstance(data, Mapping):
            raise PerturbationError(None, f"perturbation must be an object of "
                                          f"{', '.join(FIELD_NAMES)}, got {type(data).__name__}")
        unknown = [str(k) for k in data if k not in FIELD_NAMES]
        if unknown:
            raise PerturbationError(unknown[0], f"unknown perturbation key(s) "
                                                f"{', '.join(map(repr, unknown[:5]))}; known: "
                                                f"{', '.join(FIELD_NAMES)}")
        return cls(**dict(data))

    @classmethod
    def coerce(cls, value: Perturbation | Mapping[str, Any] | None) -> Perturbation | None:
        """``value`` as a spec, None kept (the identity)."""
        if value is None or isinstance(value, Perturbation):
            return value
        return cls.from_dict(value)

    @classmethod
    def with_delay_ms(cls, ms: float, **others: Any) -> Perturbation:
        """A spec with an action delay of ``ms`` milliseconds (a whole number of substeps)."""
        substeps = ms / (1000.0 * SUBSTEP_S)
        if not math.isfinite(substeps) or substeps < 0 or abs(substeps - round(substeps)) > 1e-9:
            raise PerturbationError("delay_substeps", f"a delay of {ms!r} ms is no whole number "
                                                      f"of {1000 * SUBSTEP_S:g} ms substeps")
        steps, sub = divmod(round(substeps), SUBSTEPS)
        return cls(delay_steps=steps, delay_substeps=sub, **others)

    def to_dict(self) -> dict[str, Any]:
        """Every field, JSON-ready."""
        return asdict(self)

    def changed(self) -> dict[str, Any]:
        """The fields off the identity."""
        return {k: v for k, v in asdict(self).items() if v != IDENTITY_VALUES[k]}

    # --------------------------------------------------------------- derived
    @property
    def is_identity(self) -> bool:
        return not self.changed()

    @property
    def delay_total_substeps(self) -> int:
        return self.delay_steps * SUBSTEPS + self.delay_substeps

    @property
    def delay_s(self) -> float:
        return self.delay_total_substeps * SUBSTEP_S

    @property
    def has_obs_noise(self) -> bool:
        return any(getattr(self, name) > 0.0 for name in OBS_NOISE_FIELDS)

    @property
    def model_scales(self) -> tuple[float, float, float, float]:
        """(friction, mass, damping, kp) scales: what the env writes into its model."""
        return self.friction_scale, self.mass_scale, self.damping_scale, self.kp_scale


FIELD_NAMES = tuple(f.name for f in fields(Perturbation))
OBS_NOISE_FIELDS = ("obs_qpos_std", "obs_qvel_std", "obs_cube_pos_std", "obs_cube_quat_std")
IDENTITY = Perturbation()
IDENTITY_VALUES = asdict(IDENTITY)


TRAINING_DELAY_SUBSTEPS = (0, 2 * SUBSTEPS)
"""Training's latency (``--perturb``): a whole number of substeps, uniform from none to two
env steps (80 ms) and every substep between."""
TRAINING_NOISE: dict[str, float] = {
    "obs_qpos_std": 0.015, "obs_qvel_std": 0.015, "obs_cube_pos_std": 0.015,
    "obs_cube_quat_std": 0.03, "action_std": 0.075,
}
"""Training's noise stds, each uniform from 0 to this: half again the suite's values."""
TRAINING_SCALES: dict[str, tuple[float, float]] = {
    "friction_scale": (0.6, 1.5), "mass_scale": (0.6, 1.6), "damping_scale": (0.8, 1.4),
    "kp_scale": (0.75, 1.25),
}
"""Training's physics scales, each log-uniform over its range, which holds the suite's."""


def draw_training(rng: np.random.Generator) -> Perturbation:
    """One training episode's perturbation (``--perturb``): every kind at once, each drawn
    from its training range (``TRAINING_*``), in a fixed order."""
    lo, hi = TRAINING_DELAY_SUBSTEPS
    steps, sub = divmod(int(rng.integers(lo, hi + 1)), SUBSTEPS)
    noise = {k: float(rng.uniform(0.0, top)) for k, top in TRAINING_NOISE.items()}
    scales = {k: float(np.exp(rng.uniform(np.log(a), np.log(b))))
              for k, (a, b) in TRAINING_SCALES.items()}
    return Perturbation(delay_steps=steps, delay_substeps=sub, **noise, **scales)


def field_specs() -> dict[str, dict[str, Any]]:
    """name -> {type, default, min, max, unit, help}: what a schema (the service's) needs."""
    return {f.name: {"type": "integer" if f.type in ("int", int) else "number",
                     "default": f.default, **dict(f.metadata)} for f in fields(Perturbation)}


__all__ = [
    "FIELD_NAMES",
    "IDENTITY",
    "STEP_S",
    "SUBSTEPS",
    "SUBSTEP_S",
    "TRAINING_NOISE",
    "TRAINING_SCALES",
    "Perturbation",
    "PerturbationError",
    "draw_training",
    "field_specs",
]
