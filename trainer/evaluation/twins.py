"""Episodes a table would run twice, run once: rows that follow from another row's record.

Two of the paper's row families repeat episodes another family runs, and on the whole
test set they are a sixth of its env steps:

- an open-loop *split large* episode whose plan has no stage beyond pi/2 is the open-loop
  episode itself. ``decompose.split_large_stages`` leaves such a plan as it is and the seed
  settles the same start, so plan, actions and record are the same bit for bit. Whether
  the plan has such a stage is known exactly only once the open-loop episode has run (it
  is decomposed from the settled start, and the test set's parallel goals sit on pi/2),
  so the split episode waits for its open twin and runs only where that one had a large
  stage. About half of the split episodes follow.
- an end-to-end episode of one stage budget (100 steps) is the first 100 steps of the
  three-budget one (300): the policy sees no clock, an episode's actions do not depend on
  its batch (``Policy.act`` pads) and a drop ends both alike, and so does the read-out's
  early stop once the target has held (``trainer.readout``). The long episode runs with a
  trajectory, and the short one's end is read from it at step 100.

``tests/test_twins.py`` runs both sides of each and compares the rows.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np

from trainer.chain.request import CHAINED, EpisodeRequest
from trainer.readout import held_success
from trainer.rotation.quaternion import SUCCESS_THRESHOLD, angle_between

TRAJECTORY = "trajectory"
"""The record level a long end-to-end episode runs with so that shorter ones can be cut."""


def split_twin(request: EpisodeRequest) -> EpisodeRequest | None:
    """The open-loop request whose record a split-large open-loop request may share."""
    if request.policy != CHAINED or request.mode != "open_loop" or not request.split_large:
        return None
    return replace(request, split_large=False)


def split_follows(open_record: dict[str, Any]) -> bool:
    """Whether the split twin of this open-loop record (or row) is the same episode.

    The test is ``split_large_stages``' own: a stage of at most pi/2 stays as it is. A
    dropped episode recorded only the stages it reached; the split episode runs those
    alike and drops alike, so the stages it never reached do not matter.
    """
    return all(abs(stage["angle"]) <= np.pi / 2 for stage in open_record["stages"])


def prefix_group(request: EpisodeRequest) -> str | None:
    """End-to-end requests that differ only in budget share a group; None for a chained one."""
    if request.policy == CHAINED:
        return None
    return repr(replace(request, budget=None, record="summary"))


def cut(record: dict[str, Any], budget: int) -> dict[str, Any]:
    """The record of the same end-to-end episode given ``budget`` steps instead.

    ``record`` ran at least ``budget`` steps' worth of budget with a trajectory (poses after
    the reset and after every step). The result is what a ``summary`` request gives.
    """
    if len(record["stages"]) != 1 or record["stages"][0]["axis"] is not None:
        raise ValueError("cut: an end-to-end record has one stage, on no axis")
    out = {**record, "trajectory": {}}
    if record["steps"] <= budget:  # it dropped by then: the short episode is the same one
        return out
    quats = record["trajectory"].get("quaternion")
    if quats is None or len(quats) <= budget:
        raise ValueError(f"cut: the record needs a trajectory of at least {budget + 1} poses")
    # poses after steps 1..budget; the read-out is trainer.readout's, as the episode's own
    errors = angle_between(np.asarray(quats[1:budget + 1], np.float64),
                           np.asarray(record["target"], np.float64))
    err = float(errors[-1])
    ok = bool(held_success(errors, False))
    within = errors < SUCCESS_THRESHOLD
    held = int(budget if within.all() else np.argmin(within[::-1]))
    stage = {**record["stages"][0], "steps": budget, "success": bool(err < SUCCESS_THRESHOLD),
             "angle_error": err}
    return {**out, "success": ok, "angle_error": err, "steps": budget, "dropped": False,
            "stages": [stage], "held_steps": held, "paper_success": bool(err < SUCCESS_THRESHOLD)}
