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
from dataclasses import replace
from typing import TYPE_CHECKING

import numpy as np

from trainer.chain.request import AUTO_TILTED, AWARE_TILTED, PLAIN_TILTED, EpisodeRequest
from trainer.hand.constants import (
    HANDOVER_START,
    PRIMITIVE_AXES,
    TASKS,
    TILTED_START,
    chain_start,
    is_chain_aware,
)
from trainer.rotation.decompose import (
    ANGLE_TOL,
    PROPER_SEQUENCES,
    SequenceRule,
    Stage,
    axis_name,
    decompose,
    first_half,
    turn_about,
)
from trainer.rotation.quaternion import SUCCESS_THRESHOLD, tipped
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


TILTED_ABOVE = 0.3
"""Angle (rad) of the cube's own z axis from upright over which a stage starts "tilted" and
a chain-aware variant, when one is loaded, runs it: every plain primitive trained from
upright starts (under ~0.25 rad, p90, ``results/start_poses``)."""


def starts_tilted(current: np.ndarray) -> bool:
    """Whether a stage from orientation ``current`` is off its plain primitive's training
    start. Measured by ``tipped`` (own z axis from upright), not ``tilt`` (nearest face from
    flat): after a quarter turn about x or y the cube lies flat on a side face, which ``tilt``
    calls flat and the plain primitives fail (Parallel y-z-y, two rotations, open loop: all
    22 failures at the z stage, ``results/paper_tables.md``)."""
    return tipped(current) > TILTED_ABOVE


TILTED_FALLBACK = "rotate-xyz"
"""The end-to-end task whose model runs an axis's tilted stages when no chain-aware variant
of that axis is loaded: it learned goals in every orientation, so it has met tilted cubes
(``results/paper_tables.md``: 63.8% -> 90.0% on three rotations, six-sequence mean)."""


def select_variants(models: Mapping[str, Policy], start: str) -> dict[str, Policy]:
    """axis -> the loaded chain-aware variant that trained from ``start`` (``chain_start``).

    Only a model named after its task counts (``rotate-z-tilted``), so a second copy under
    another name never changes what the chain runs.
    """
    out: dict[str, Policy] = {}
    for name, policy in sorted(models.items()):
        axis = TASKS[policy.task].axis if policy.task in TASKS else None
        if axis is not None and name == policy.task and chain_start(policy.task) == start:
            out[axis] = policy
    return out


def select_tilted(models: Mapping[str, Policy]) -> dict[str, Policy]:
    """axis -> the model that runs that axis's stages starting tilted ("auto").

    The axis's chain-aware variant (a task with the ``tilted`` start) when one is loaded,
    else the ``TILTED_FALLBACK`` end-to-end model when that is (named after its task).
    """
    out = select_variants(models, TILTED_START)
    fallback = models.get(TILTED_FALLBACK)
    if fallback is not None and fallback.task == TILTED_FALLBACK:
        for axis in sorted(set(PRIMITIVE_AXES.values()) - set(out)):
            out[axis] = fallback
    return out


def select_handover(models: Mapping[str, Policy]) -> dict[str, Policy]:
    """axis -> the chain-aware variant that runs that axis's stages after an episode's
    first (a task with the ``handover`` start, e.g. ``rotate-y-handover``)."""
    return select_variants(models, HANDOVER_START)


UNMEASURED_SUCCESS = 0.5
"""A primitive's assumed success at any angle when its manifest has no held-out evaluation."""


def success_by_angle(policy: Policy) -> list[tuple[float, float, float]]:
    """(lo, hi, success) per |goal angle| bin of the policy's held-out evaluation on its task.

    ``trainer ship`` and ``evaluate --record`` store them in the manifest; only an
    evaluation of these very weights (same sha256) counts.
    """
    record = policy.manifest.get("evaluations", {}).get(policy.task, {})
    if record.get("sha256") != policy.sha256:
        return []
    return [(float(b["goal_angle"][0]), float(b["goal_angle"][1]), float(b["success_rate"]))
            for b in record.get("bins", []) if b.get("episodes")]


def rate_at(table: Sequence[tuple[float, float, float]], angle: float) -> float | None:
    """The measured success at |angle| from ``success_by_angle``'s bins (None: no bin has it).

    The top bin ends at pi, so a turn a float's width over it still counts as in it."""
    a = abs(angle)
    for lo, hi, rate in table:
        if lo <= a < hi or (a >= hi and hi >= np.pi - ANGLE_TOL):
            return rate
    return None


HALVING_GAIN = 0.05
"""How much likelier (absolute success) two half turns must be measured than one whole
before ``converge`` halves a stage: over the bins' own noise (about 0.04 for a 0.92 rate
on 50 episodes), so a flat table (rotate-x, rotate-y) never halves on a coin's toss."""


def halves_pay(policy: Policy, angle: float) -> bool:
    """Whether ``policy`` is measured likelier to make two turns of angle/2 than one of angle.

    The plain rotate-z succeeds at every held-out goal up to a quarter turn and at 91-92%
    beyond (its manifest), so a turn of 2.9 rad is better made as two of 1.45. Only one-axis
    models: their bins measure turns about that axis, an end-to-end model's do not.
    """
    if policy.axis is None:
        return False
    table = success_by_angle(policy)
    whole, half = rate_at(table, angle), rate_at(table, angle / 2)
    return whole is not None and half is not None and half * half >= whole + HALVING_GAIN


OUT_AND_BACK = 0.5
"""How far past its goal (rad) ``converge`` turns a small correction that a primitive has
just stopped short of, before turning back to the goal."""
OUT_AND_BACK_FROM, OUT_AND_BACK_BELOW = SUCCESS_THRESHOLD, 0.25
"""The corrections (|angle|, rad) that run out and back once their axis's last stage missed."""


def out_and_back(stage: Stage, current: np.ndarray) -> tuple[Stage, Stage]:
    """``stage`` as a turn ``OUT_AND_BACK`` past its goal and one back to the goal itself.

    After a stage that missed, the plain primitives often stop short of the small correction
    the re-plan asks next, and again on every retry: a rotate-z that ended 0.12 rad off
    turned 0.11 rad three times without closing it, and the budget ran out before the turn
    the goal needed (Parallel two rotations, ``results/zyz-yz``). They are measured surer at
    half-radian turns, so the correction runs as two of those. On the test set's z-y-z
    episodes where the shipped code re-planned such a correction (144 of 9,800, y and z
    only), out and back by 0.5 rad won 46 and lost 7; by 0.2, 0.3 and 0.8 rad it netted 34,
    33 and 27. On the second test set, not used to choose, 0.5 rad won 33 and lost 15.
    """
    sign = float(np.sign(stage.angle))
    out = turn_about(stage, current, stage.angle + sign * OUT_AND_BACK)
    return out, replace(out, angle=-sign * OUT_AND_BACK, goal=stage.goal)


RE_PLAN_ADDS = frozenset("yz")
"""The axes a ``converge`` re-plan may bring in beside its first plan's: y and z, never x.
Measured on the whole test set, every model loaded, ``converge`` + aware, paired by case:
a z-y-z episode whose re-plans could take x lost 120 cases and won 97 against re-plans
kept to y and z (2026-12-21, ``results/zyz-all-aware`` against ``results/zyz-yz``); a
z-x-z episode whose re-plans could take y won 441 and lost 194 against re-plans kept to
x and z (2026-12-22, ``results/zxz`` against ``results/zxz-xz``). rotate-x's chained
stages are its weak ones: the manifests' flat-start success (x 96.5%, y 96.5%) cannot
tell, so the rule is kept here, by axis (as ``THE_OTHER_WAY`` is)."""


THE_OTHER_WAY = {"y": 2.2}
"""Axis -> |angle| (rad) beyond which ``converge`` runs a turn the plan labels negative the
other way round, as two positive turns to the same goal."""


def the_other_way(stage: Stage, current: np.ndarray) -> tuple[Stage, Stage]:
    """``stage`` turned the other way round: two equal turns of the opposite sign, summing to
    2 pi less its |angle|, the second to the stage's own goal.

    The shipped rotate-y turns the cube one way far surer than the other. Over the test
    set's z-y-z episodes (``results/zyz-yz`` as of commit 60e8f31), its chained y stages of
    2.9 rad or more succeeded 85% of the time labelled negative against 96% positive, and of
    2.0-2.5 rad 95% against 98%. A negative half turn is the worst of it: the policy sets
    off, stalls half a radian or so in, and often drops the cube (Parallel's two rotations:
    15 of its 32 failures fail a y stage of -2.2 rad or more). One stage cannot steer the
    direction, since a goal about a half turn away is the same goal either way round, so
    the turn runs as two that each take the policy's sure way. Paired on the Parallel two-rotation
    episodes with such a turn, by the code before the change: beyond 2.9 rad it won 8 of
    46 and lost none (as two negative halves instead: won 7, lost 2); at 2.2-2.9 rad it
    won 13 of 92 and lost 2. Positive turns beyond 2.9 rad halved lost more than they won.
    """
    sign = float(np.sign(stage.angle))
    half = (stage.angle - sign * 2 * np.pi) / 2
    first = turn_about(stage, current, half)
    return first, replace(first, angle=half, goal=stage.goal)


def turns_the_other_way(stage: Stage) -> bool:
    """Whether ``converge`` runs ``stage`` as ``the_other_way``."""
    beyond = THE_OTHER_WAY.get(stage.axis)
    return beyond is not None and stage.angle < -beyond


ROUTE_MARGIN = 0.05
"""How much likelier (measured) another sequence's plan must be before a re-plan leaves the
route it is on: score gaps under the bins' noise are no evidence. On the whole z-y-z test set,
before route keeping (``results/zyz-full/halving-only``, 1M rotate-z-tilted), the re-plans that
left z-y-z for a large x turn scored x's flat 0.96 against y's 0.94 and then failed more
often (80.4% against 93.9% on Parallel's three rotations, 72 of 521 dropped)."""


class LikeliestRule:
    """An "auto" rule: among the plans with the fewest stages of at least the success bar,
    the one the loaded primitives most likely complete.

    A plan's score is the product over its stages of the stage's primitive's measured
    success at that |angle| (its manifest's binned held-out evaluation); stages under
    ``MIN_STAGE_ANGLE`` count as done. The stage count comes first because the scores are
    measured from flat, settled starts: ranked by score alone, a re-plan whose rest is one
    x stage took a z-y-z detour through the better-measured y and z (two extra quarter
    turns, each stage starting from where the last one left the cube) and the budget ran
    out. On 60 two-rotation z-x-z goals, the same primitives, ``converge`` succeeded 46.7%
    of the time ranking by score alone and 70.0% with a stage count first. Stages under the
    bar are corrections, not counted. Ties keep the earlier candidate; ``keeping`` gives
    the route an episode is on the benefit of ``ROUTE_MARGIN``.
    """

    def __init__(self, primitives: Mapping[str, Policy]) -> None:
        self.tables = {axis: success_by_angle(p) for axis, p in primitives.items()}

    def p_stage(self, axis: str, angle: float) -> float:
        if abs(angle) < MIN_STAGE_ANGLE:
            return 1.0
        rate = rate_at(self.tables.get(axis, []), angle)
        return (UNMEASURED_SUCCESS if axis in self.tables else 0.0) if rate is None else rate

    def key(self, target: object, initial: object, name: str) -> tuple[bool, int, float]:
        """Smaller is better: runnable at all, then fewer large stages, then likelier."""
        stages = decompose(target, initial, name).stages
        score = float(np.prod([self.p_stage(s.axis, s.angle) for s in stages]))
        n_large = sum(abs(s.angle) >= SUCCESS_THRESHOLD for s in stages)
        return score <= 0.0, n_large, -round(score, 12)

    def __call__(self, target: object, initial: object, candidates: Sequence[str],
                 incumbent: str | None = None) -> str:
        keys = {name: self.key(target, initial, name) for name in candidates}
        best = min(candidates, key=keys.__getitem__)  # first of ties
        if incumbent in keys and incumbent != best:
            mine, theirs = keys[incumbent], keys[best]
            if mine[:2] == theirs[:2] and -mine[2] >= -theirs[2] - ROUTE_MARGIN:
                return incumbent
        return best

    def keeping(self, incumbent: str) -> SequenceRule:
        """This rule, but ``incumbent`` stays chosen unless another plan has fewer large
        stages or is measured likelier by more than ``ROUTE_MARGIN``."""
        return lambda target, initial, candidates: self(target, initial, candidates, incumbent)


class Planner:
    """Plans chained episodes with the primitives it holds (axis -> policy).

    ``rule`` is the "auto" sequence rule (``decompose.DEFAULT_RULE`` when None).
    """

    def __init__(self, primitives: Mapping[str, Policy], rule: SequenceRule | None = None,
                 tilted: Mapping[str, Policy] | None = None,
                 handover: Mapping[str, Policy] | None = None) -> None:
        self.primitives = dict(primitives)
        self.tilted = {a: p for a, p in (tilted or {}).items() if a in self.primitives}
        """axis -> chain-aware variant for stages that start tilted (only beside a plain one)."""
        self.handover = {a: p for a, p in (handover or {}).items() if a in self.primitives}
        """axis -> chain-aware variant for stages after an episode's first (beside a plain one)."""
        self.rule = rule
        self.likeliest_rule = LikeliestRule(self.primitives)
        """The rule ``converge`` re-plans with: the loaded primitives' measured success."""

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
             skip_below: float = 0.0, rule: SequenceRule | None = None,
             on_axes: frozenset[str] | None = None) -> tuple[str, list[Stage]]:
        """The stages from ``current`` to ``target`` and the sequence that gave them.

        ``rule`` overrides the planner's own "auto" rule for this plan; ``on_axes`` keeps
        "auto" to the sequences about those axes only (``converge``'s re-plans).

        Stages under ``skip_below`` are dropped first (all of them under it: the largest
        still runs, the target is not reached yet); then a stage without a primitive is a
        RequestError naming ``axes`` or ``sequence``.
        """
        def allowed(names: tuple[str, ...]) -> tuple[str, ...]:
            return names if on_axes is None else tuple(s for s in names if set(s) <= on_axes)

        candidates = allowed(self.candidates)
        if req.resolved_sequence == "auto" and not candidates:
            candidates = allowed(self.covered(target, current, req.split_large, skip_below))
            if not candidates:
                on = "" if on_axes is None else f" about {', '.join(sorted(on_axes))}"
                raise RequestError("sequence", f"sequence: no proper sequence{on} reaches "
                                               f"this target with the loaded primitives "
                                               f"({self.loaded()})")
        dec = decompose(target, current, req.resolved_sequence, axes=req.axis_vectors(),
                        split_large=req.split_large, candidates=candidates,
                        rule=rule or self.rule)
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

    def moves(self, stage: Stage, current: np.ndarray, tilted: Policy | str = AUTO_TILTED,
              handover: bool = False, missed: bool = False) -> tuple[Stage, ...]:
        """``stage`` as ``converge`` runs it from ``current``: two half turns, the second to
        the stage's own goal, when the policy that would run it makes them likelier than one
        (``halves_pay``); a turn past the goal and back to it when it is a small correction
        about the axis whose last stage just ``missed`` its goal (``out_and_back``); two turns
        the other way round when the stage is a large turn its axis's primitive makes surer
        that way (``the_other_way``); else the stage itself.

        Both halves run before the next re-plan: re-planned half way, the likeliest rule
        took another sequence's route from there (z-x-z's large x turn instead of the rest of
        z-y-z's z), and four of five three-rotation goals lost that way dropped the cube.
        """
        if missed and OUT_AND_BACK_FROM <= abs(stage.angle) < OUT_AND_BACK_BELOW:
            return out_and_back(stage, current)
        if turns_the_other_way(stage):
            return the_other_way(stage, current)
        policy = self.primitive(stage, current, tilted, handover)
        if not halves_pay(policy, stage.angle):
            return (stage,)
        half = first_half(stage, current)
        return half, replace(half, angle=stage.angle - half.angle, goal=stage.goal)

    def primitive(self, stage: Stage, current: np.ndarray | None = None,
                  tilted: Policy | str = AUTO_TILTED, handover: bool = False) -> Policy:
        """The policy that runs ``stage`` from the cube's ``current`` orientation.

        ``handover`` says the stage is not the episode's first: it starts where the last
        stage left the hand. With "auto" or "aware", such a stage goes to the axis's
        hand-over variant when one is loaded, tilted or not (the y bank's starts are tipped
        over ``TILTED_ABOVE`` a quarter of the time: it learned those too). Otherwise a stage
        that ``starts_tilted`` goes to ``tilted`` when it is a policy (a request's
        ``tilted_stages`` model), else, with "auto", to the axis's ``select_tilted`` model,
        and with "aware" to it only when it is the axis's chain-aware variant (not the
        end-to-end fallback). Every other stage, and every stage with "plain", goes to the
        plain primitive (``plan`` has refused plans without one).
        """
        if handover and tilted in (AUTO_TILTED, AWARE_TILTED) and stage.axis in self.handover:
            return self.handover[stage.axis]
        if current is not None and tilted != PLAIN_TILTED and starts_tilted(current):
            if not isinstance(tilted, str):
                return tilted
            chosen = self.tilted.get(stage.axis)
            if chosen is not None and (tilted != AWARE_TILTED or is_chain_aware(chosen.task)):
                return chosen
        policy = self.primitives.get(stage.axis)
        if policy is None:
            raise RequestError("axes", f"axes: no primitive for axis {stage.axis}; "
                                       f"loaded: {self.loaded()}")
        return policy
