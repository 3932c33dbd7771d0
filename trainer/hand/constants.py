"""Every number and name the hand tasks share: sizes, observation layout, tasks, axes.

The env, the learner, the executor, the renderer, the evaluation and the service's
schemas all read them from here (standard library only, so the schemas and the
decomposition need neither MuJoCo nor torch for them).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

OBS_DIM, GOAL_DIM, ACTION_DIM = 61, 7, 20
"""Observation, goal (cube position + quaternion) and action (actuators) sizes."""
N_JOINTS = 24
"""The hand's joints: the first 24 qpos and qvel entries of the observation."""

# The observation, in order: joint positions, joint velocities, the cube's velocity
# (linear, angular), the cube's pose (position, quaternion w x y z).
JOINT_QPOS = slice(0, N_JOINTS)
JOINT_QVEL = slice(N_JOINTS, 2 * N_JOINTS)
CUBE_QVEL = slice(2 * N_JOINTS, 2 * N_JOINTS + 6)
CUBE_POSE = slice(2 * N_JOINTS + 6, OBS_DIM)
CUBE_POSITION = slice(CUBE_POSE.start, CUBE_POSE.start + 3)
CUBE_QUAT = slice(CUBE_POSITION.stop, OBS_DIM)
GOAL_QUAT = slice(3, GOAL_DIM)
"""A goal (and an achieved goal) is the cube's position (ignored by every task), then
its quaternion."""

EPISODE_STEPS = 100
"""Env steps of one episode, as upstream (each step 20 MuJoCo substeps of 2 ms)."""
SETTLE_STEPS = 10
"""Steps with the hand at rest that let a newly placed cube settle on the palm."""
DROP_HEIGHT = 0.1
"""World z (m) of the cube's centre under which it has left the palm (on the palm ~0.16+):
an episode whose cube falls under this is a failure."""
ON_PALM_HEIGHT = 0.04
"""World z (m) the cube's centre must exceed after a reset's settle, else the reset is
drawn again: upstream's own ``is_on_palm`` bound. Lower than ``DROP_HEIGHT`` on purpose:
it only rejects a start that fell through or off, and keeping upstream's value keeps the
reset's random draws, and so every seeded start, what they were."""

GoalMode = Literal["x", "y", "z", "parallel", "xyz"]
StartMode = Literal["identity", "yaw", "quarter", "upstream", "tilted", "handover"]


@dataclass(frozen=True)
class TaskSpec:
    """A named task: which goals it draws, where the cube starts, the axis it rotates about."""

    name: str
    goal: GoalMode
    start: StartMode
    axis: str | None
    """The world axis of a one-axis primitive ('x', 'y', 'z'); None for multi-axis tasks."""
    gym_id: str


TASKS: dict[str, TaskSpec] = {
    "rotate-x": TaskSpec("rotate-x", "x", "yaw", "x", "HandManipulateBlockRotateX-v1"),
    "rotate-y": TaskSpec("rotate-y", "y", "yaw", "y", "HandManipulateBlockRotateY-v1"),
    "rotate-z": TaskSpec("rotate-z", "z", "upstream", "z", "DavenportRotateZ-v1"),
    "rotate-z-tilted": TaskSpec("rotate-z-tilted", "z", "tilted", "z",
                                "DavenportRotateZTilted-v1"),
    "rotate-x-tilted": TaskSpec("rotate-x-tilted", "x", "tilted", "x",
                                "DavenportRotateXTilted-v1"),
    "rotate-y-handover": TaskSpec("rotate-y-handover", "y", "handover", "y",
                                  "DavenportRotateYHandover-v1"),
    "rotate-parallel": TaskSpec(
        "rotate-parallel", "parallel", "upstream", None, "DavenportRotateParallel-v1"
    ),
    "rotate-xyz": TaskSpec("rotate-xyz", "xyz", "upstream", None, "DavenportRotateXYZ-v1"),
}


TILTED_START: StartMode = "tilted"
"""A chain-aware variant's start for stages whose cube starts tilted (``planner.starts_tilted``)."""
HANDOVER_START: StartMode = "handover"
"""A chain-aware variant's start for stages after an episode's first: the hand where the last
stage left it (``trainer.hand.handovers``)."""
CHAIN_STARTS = (TILTED_START, HANDOVER_START)
"""Starts that only a chain's later stages see."""


def chain_start(task: str) -> StartMode | None:
    """The chain start a one-axis chain-aware ``task`` (#12) trained from, which says the
    stages the planner hands it (``planner.select_variants``); None for any other task: it
    is meant for the stages that start so, never the first stage its plain primitive
    learned."""
    spec = TASKS.get(task)
    if spec is None or spec.axis is None or spec.start not in CHAIN_STARTS:
        return None
    return spec.start


def is_chain_aware(task: str) -> bool:
    """Whether ``task`` is a one-axis variant trained from starts the chain hands over."""
    return chain_start(task) is not None


PRIMITIVE_AXES: dict[str, str] = {name: spec.axis for name, spec in TASKS.items()
                                  if spec.axis is not None and not is_chain_aware(name)}
"""Task name -> axis of the one-axis primitives the chained executor runs. The chain-aware
variants are one-axis too but not among them: each is meant for the stages that start
as it trained (``chain_start``), and the planner hands it those (``planner.select_variants``)
when it is loaded beside the plain one."""

CHAIN_ENV_TASK = "rotate-z"
"""The task whose env every chained episode and the test set use: RotateZ's seeded starts."""


def task_spec(name: str) -> TaskSpec:
    """Look a task up by name, naming the known ones when it is unknown."""
    try:
        return TASKS[name]
    except KeyError:
        raise ValueError(f"unknown task {name!r}; known tasks: {', '.join(TASKS)}") from None
