"""Which stages an episode runs, and with which primitive: the plan and its re-plans.

The planner holds one primitive per axis. A goal is decomposed from the cube's
settled pose; whether a plan can run is known only then (a goal about z alone runs
under zxz with just the z primitive), so ``check`` refuses before any step only what
can never run, and ``plan`` refuses a plan whose stage has no primitive. With only
some primitives loaded, "auto" chooses among the proper sequences that need no other
(``candidates``), and when none covers all three axes, among those whose plan for this
very goal does (``covered``). Closed loop re-plans drop stages under ``skip_below``
before asking for primitives: the palm's own settling tilt would otherwise ask for an
axis the goal does not need.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING

import numpy as np

from trainer.chain.request import EpisodeRequest
from trainer.hand.constants import PRIMITIVE_AXES
from trainer.rotation.decompose import PROPER_SEQUENCES, SequenceRule, Stage, axis_name, decompose
from trainer.rotation.validation import RequestError

if TYPE_CHECKING:
    from trainer.policy import Policy

MIN_STAGE_ANGLE = 0.05
"""Closed loop skips re-planned stages smaller than this (rad), half the success bar."""


def kept(stages: Sequence[Stage], skip_below: float) -> list[Stage]:
    """The stages worth running: those of at least ``skip_below``, else the largest one
    (the target is not reached yet, or the caller would have stopped)."""
    out = [s for s in stages if abs(s.angle) >= skip_below]
    if not out and stages:
        out = [max(stages, key=lambda s: abs(s.angle))]
    return out


def select_primitives(models: Mapping[str, Policy], chosen: Mapping[str, str] | None = None
                      ) -> dict[str, Policy]:
    """axis -> the model that chains it.

    ``chosen`` (axis -> model name), when given, says which models chain which axes, and
    no other model does; else each axis's primitive is found by its task (the model
    named after the task wins over others of that task; two others are ambiguous).
    """
    out: dict[str, Policy] = {}
    for axis, name in (chosen or {}).items():
        policy = models.get(name)
        if policy is None or policy.task not in PRIMITIVE_AXES \
                or (policy.axis or PRIMITIVE_AXES[policy.task]) != axis:
            raise ValueError(f"primitive for axis {axis}: {name!r} is not a loaded "
                             f"rotate-{axis} model")
        out[axis] = policy
    if chosen is not None:
        return out  # the caller chose; no other model chains an axis
    for name, policy in sorted(models.items()):
        if policy.task not in PRIMITIVE_AXES:
            continue
        axis = policy.axis or PRIMITIVE_AXES[policy.task]
        other = out.get(axis)
        if other is not None and policy.task not in (name, other.name):
            raise ValueError(f"two primitives for axis {axis}: {other.name!r} and {name!r}; "
                             f"name the one to use {policy.task!r}")
        if other is None or name == policy.task:
            out[axis] = policy
    return out


class Planner:
    """Plans chained episodes with the primitives it holds (axis -> policy).

    ``rule`` is the "auto" sequence rule (``decompose.DEFAULT_RULE`` when None).
    """

    def __init__(self, primitives: Mapping[str, Policy], rule: SequenceRule | None = None
                 ) -> None:
        self.primitives = dict(primitives)
        self.rule = rule

    @property
    def candidates(self) -> tuple[str, ...]:
        """The proper sequences "auto" prefers: those whose every axis has a primitive."""
        return tuple(s for s in PROPER_SEQUENCES if set(s) <= set(self.primitives))

    def loaded(self) -> str:
        return ", ".join(f"{a} ({p.name})" for a, p in sorted(self.primitives.items())) or "none"

    def covered(self, target: np.ndarray, current: np.ndarray, split: bool,
                skip_below: float = 0.0) -> tuple[str, ...]:
        """Proper sequences whose plan for this goal, stages under ``skip_below`` dropped,
        needs only loaded primitives."""
        return tuple(s for s in PROPER_SEQUENCES
                     if all(st.axis in self.primitives for st in kept(
                         decompose(target, current, s, split_large=split).stages, skip_below)))

    def check(self, request: EpisodeRequest) -> None:
        """Refuse a chained request that no start pose could let run (RequestError)."""
        axes = request.axis_vectors()
        if axes is not None:
            missing = sorted({axis_name(v) for v in axes} - set(self.primitives))
            if missing:  # an explicit triple names its stages' axes: all must have primitives
                raise RequestError("axes", f"axes: no primitive for axis {', '.join(missing)}; "
                                           f"loaded: {self.loaded()}")
            return
        named = set("xyz") if request.sequence == "auto" else set(request.sequence)
        # Which stages a goal needs is known only once the start pose is: a goal about
        # z alone runs under zxz with just the z primitive. Refuse here only what can
        # never run; ``plan`` refuses a plan whose stage lacks its primitive.
        if not named & set(self.primitives):
            raise RequestError("sequence", "sequence: no primitive for any of its axes "
                                           f"({', '.join(sorted(named))}); "
                                           f"loaded: {self.loaded()}")

    def plan(self, target: np.ndarray, current: np.ndarray, req: EpisodeRequest,
             skip_below: float = 0.0) -> tuple[str, list[Stage]]:
        """The stages from ``current`` to ``target`` and the sequence that gave them.

        Stages under ``skip_below`` are dropped first (all of them under it: the largest
        still runs, the target is not reached yet); then a stage without a primitive is a
        RequestError naming ``axes`` or ``sequence``.
        """
        candidates = self.candidates
        if req.resolved_sequence == "auto" and not candidates:
            candidates = self.covered(target, current, req.split_large, skip_below)
            if not candidates:
                raise RequestError("sequence", "sequence: no proper sequence reaches this "
                                               f"target with the loaded primitives "
                                               f"({self.loaded()})")
        dec = decompose(target, current, req.resolved_sequence, axes=req.axis_vectors(),
                        split_large=req.split_large, candidates=candidates, rule=self.rule)
        # Small stages go first: a re-plan's stage under the tolerance is skipped anyway, so
        # it must not make the plan ask for a primitive (the palm's settling tilt does).
        stages = kept(dec.stages, skip_below)
        missing = sorted({s.axis for s in stages} - set(self.primitives))
        if missing:
            field = "axes" if req.axes is not None else "sequence"
            raise RequestError(field, f"{field}: this target needs a stage about "
                                      f"{', '.join(missing)}, which has no primitive; "
                                      f"loaded: {self.loaded()}")
        return dec.sequence, stages

    def primitive(self, stage: Stage) -> Policy:
        """The policy that runs ``stage`` (``plan`` has refused plans without one)."""
        policy = self.primitives.get(stage.axis)
        if policy is None:
            raise RequestError("axes", f"axes: no primitive for axis {stage.axis}; "
                                       f"loaded: {self.loaded()}")
        return policy
