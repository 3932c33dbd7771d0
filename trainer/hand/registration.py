"""The gymnasium ids of the hand tasks: ``register_envs()``, an explicit call.

Gymnasium 1.x reads no plugin entry points (the pinned 1.4 has no plugin loader), so
the ids exist once this is called, or once this module is imported, which calls it:
``gymnasium.make("trainer.hand.registration:HandManipulateBlockRotateX-v1")`` works in
a fresh interpreter (gymnasium imports the module named before the colon), as
gymnasium-robotics' own ids need ``gymnasium.register_envs(gymnasium_robotics)``.
Registering imports gymnasium only; MuJoCo loads when an env is made.
"""

from __future__ import annotations

from trainer.hand.constants import EPISODE_STEPS, TASKS

ENTRY_POINT = "trainer.hand.env:HandRotateEnv"


def register_envs() -> None:
    """Register every task's id with gymnasium (idempotent)."""
    import gymnasium

    for spec in TASKS.values():
        if spec.gym_id in gymnasium.registry:
            continue
        gymnasium.register(
            id=spec.gym_id,
            entry_point=ENTRY_POINT,
            kwargs={"goal_mode": spec.goal, "start": spec.start},
            max_episode_steps=EPISODE_STEPS,
        )


register_envs()
