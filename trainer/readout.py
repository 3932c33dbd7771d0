"""The one success read-out: within 0.1 rad of the target, not dropped, and held there.

Every number the project prints is read this way, whatever produced the episode: a
primitive on its own task (``trainer evaluate``, ``trainer ship``, the training's test
episodes), every chain mode, the end-to-end baselines and ``/episode``. An episode
succeeds when the cube ends within ``SUCCESS_THRESHOLD`` of the target, is not dropped,
and has been within it for each of the last ``HOLD_STEPS`` env steps. A mode may stop
an episode early once the target has held that long; otherwise the episode runs its
budget and is read at its end.

Why a hold, and why 25 steps: a cube that swings through the goal, or reaches it and
drifts off, is not a cube at the goal. The audit of the old 3-step read-out found 13 of
385 ``converge`` episodes that met it and had drifted off by step 100
(``../shared/FACTS.md``, "How the numbers are read"). 25 steps are 1 s of simulated time
(0.04 s a step), long against the hand's settle (10 steps) and against a primitive's
median time to a goal, short against a stage's 100: an episode that can hold the goal
holds it that long, one that cannot shows it.

``PAPER_READOUT`` is the paper's own: the angle alone at the episode's last step (the
end of its fixed stages for open loop), drops not checked, as upstream never checks.
Results keep it in a column of its own, labelled, for the comparison with the paper.
"""

from __future__ import annotations

import numpy as np

from trainer.rotation.quaternion import SUCCESS_THRESHOLD

HOLD_STEPS = 25
"""Env steps (1 s) the cube must have stayed within the bar at the end of an episode."""
READOUT = f"held-{HOLD_STEPS}"
"""The name results and replies give this read-out."""
PAPER_READOUT = "paper: angle at the last step"
"""The name of the paper's read-out, kept beside ours in the paper-comparison tables."""

__all__ = ["HOLD_STEPS", "PAPER_READOUT", "READOUT", "SUCCESS_THRESHOLD", "HoldCounter",
           "held_success"]


class HoldCounter:
    """How many steps in a row, up to now, the cube has been within the bar of a target."""

    def __init__(self, hold_steps: int = HOLD_STEPS) -> None:
        self.hold_steps = hold_steps
        self.run = 0

    def observe(self, error: float) -> None:
        self.run = self.run + 1 if error < SUCCESS_THRESHOLD else 0

    @property
    def held(self) -> bool:
        """The target has held for ``hold_steps``: an episode may stop here, successful."""
        return self.run >= self.hold_steps


def held_success(errors: np.ndarray, dropped: np.ndarray | bool,
                 hold_steps: int = HOLD_STEPS) -> np.ndarray:
    """The read-out of episodes from their errors to the target after every step.

    ``errors`` is ``(..., T)``, one row an episode, the last column its last step; an
    episode shorter than ``hold_steps`` cannot succeed. Returns a boolean per episode.
    """
    errors = np.asarray(errors, np.float64)
    if errors.shape[-1] < hold_steps:
        return np.zeros(errors.shape[:-1], bool)
    tail = errors[..., errors.shape[-1] - hold_steps:]
    return np.all(tail < SUCCESS_THRESHOLD, axis=-1) & ~np.asarray(dropped, bool)
