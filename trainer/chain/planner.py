"""Which stages an episode runs, how, and on which model: plans scored from measurements.

The planner holds one plain primitive per axis, and beside it the chain-aware variants
and end-to-end models a request may let run an axis's stages. Every choice it makes is
read from the models' measured stage tables (``trainer.chain.stage_table``: success by
start context, tilt and signed angle, measured on dev seeds by ``trainer stage-table``),
never from a rule written for one set of weights:

- **which model** runs a stage: of the candidates the request allows for its axis
  (``tilted_stages``), the one its table predicts likeliest to make this turn from this
  start (``Planner.choose``);
- **how** a stage runs: as one turn, as two halves, the other way round (two turns of 2 pi
  less its angle, of the other sign) or out past its goal and back, whichever the tables
  predict likeliest (``Planner.moves``);
- **which sequence** "auto" and every ``converge`` re-plan take: of every proper and
  Tait-Bryan sequence over the loaded primitives, the plan whose stages' predicted
  successes multiply highest, each stage scored from the start the one before hands it
  (``Planner.score``, ``Planner.measured_rule``); a ``converge`` episode's first plan by
  that score as its sequence's measured episodes bear it out, the sequence measured best
  kept unless another is clearly likelier, where the models' sequence table applies
  (``trainer.chain.sequence_table``: converge recovers some sequences' misses far better
  than others').

With ``rules.score_holds`` a plan's last move is scored, and its model chosen, as the
read-out will judge it: it must reach the target and then hold it (``final``: the table's
success times its hold rate). Off by default: measured on the dev set, it did worse.

Where a table says nothing (a model without one for these weights), a stage is predicted
``rules.unmeasured_success``, so unmeasured plans rank by their stage count alone. What no
table can decide (hold steps, the stall cut, how sparse cells are read) is the frozen
``trainer.chain.rules.ChainRules``, set per request.

A goal is decomposed from the cube's settled pose, so whether a plan can run is known
only then (a goal about z alone runs under zxz with just the z primitive): ``check``
refuses before any step only what can never run, and ``plan`` refuses a plan whose stage
has no primitive.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import replace
from typing import TYPE_CHECKING

import numpy as np

from trainer.chain.request import AUTO_TILTED, AWARE_TILTED, PLAIN_TILTED, EpisodeRequest
from trainer.chain.rules import DEFAULT_RULES, ChainRules
from trainer.chain.sequence_table import SequenceTable
from trainer.chain.stage_table import (
    CONTEXTS,
    FIRST,
    HANDOVER,
    TIPPED_EDGES,
    StageTable,
    angle_bin,
    load_stage_table,
    tipped_bin,
)
from trainer.hand.constants import (
    HANDOVER_START,
    PRIMITIVE_AXES,
    TASKS,
    TILTED_START,
    chain_start,
    is_chain_aware,
)
from trainer.rotation.decompose import (
    SEQUENCES,
    SequenceRule,
    Stage,
    axis_name,
    decompose,
    relative_rotation,
    stage_turns,
    turn_about,
)
from trainer.rotation.quaternion import canonical, tipped
from trainer.rotation.validation import RequestError

if TYPE_CHECKING:
    from trainer.policy import Policy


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


def starts_tilted(current: np.ndarray) -> bool:
    """Whether a stage from orientation ``current`` starts off the upright bin of the stage
    tables (``stage_table.TIPPED_EDGES``): where a request's named ``tilted_stages`` model
    takes over. Measured by ``tipped`` (own z axis from upright), not ``tilt`` (nearest face
    from flat): after a quarter turn about x or y the cube lies flat on a side face, which
    ``tilt`` calls flat and the plain primitives fail (Parallel y-z-y, two rotations, open
    loop: all 22 failures at the z stage, ``results/paper_tables.md``)."""
    return tipped(current) >= TIPPED_EDGES[0]


TILTED_FALLBACK = "rotate-xyz"
"""The end-to-end task whose model "auto" may run an axis's stages on when no chain-aware
variant of that axis is loaded: it learned goals in every orientation. Only a candidate:
its stage table decides whether it runs a stage (unmeasured, it never does)."""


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


# ------------------------------------------------------------------ moves
TIE = 1e-9
"""Predicted successes this close are equal: float noise decides nothing."""
CHOSEN_CACHE = 4096
"""Remembered model choices per planner at most (``Planner._choose``)."""
Failed = frozenset[tuple[str, str, int]]
"""(axis, model name, signed-angle bin) cells a ``converge`` episode's moves just failed in:
the next plan's first stage keeps off them (``ChainRules.retry_failed``)."""
NONE_FAILED: Failed = frozenset()


def halves(stage: Stage, current: np.ndarray) -> tuple[Stage, Stage]:
    """``stage`` as two half turns, the second to the stage's own goal."""
    half = turn_about(stage, current, stage.angle / 2)
    return half, replace(half, angle=stage.angle - half.angle, goal=stage.goal)


def other_way(stage: Stage, current: np.ndarray) -> tuple[Stage, Stage]:
    """``stage`` turned the other way round: two equal turns of the opposite sign, summing
    to 2 pi less its |angle|, the second to the stage's own goal. A goal about a half turn
    away is the same goal either way round, so a model that turns one way surer than the
    other (its table's signed bins show it) can take its sure way."""
    sign = float(np.sign(stage.angle)) or 1.0
    half = (stage.angle - sign * 2 * np.pi) / 2
    first = turn_about(stage, current, half)
    return first, replace(first, angle=half, goal=stage.goal)


def out_and_back(stage: Stage, current: np.ndarray, past: float) -> tuple[Stage, Stage]:
    """``stage`` as a turn ``past`` rad beyond its goal and one back to the goal itself: a
    small correction a model stops short of can be two turns it makes surer."""
    sign = float(np.sign(stage.angle)) or 1.0
    out = turn_about(stage, current, stage.angle + sign * past)
    return out, replace(out, angle=-sign * past, goal=stage.goal)


def move_angles(angle: float, rules: ChainRules) -> list[tuple[str, tuple[float, ...]]]:
    """Every way ``rules.moves`` allows of turning ``angle``: (kind, the moves' angles)."""
    sign = math.copysign(1.0, angle) if angle else 1.0
    out: list[tuple[str, tuple[float, ...]]] = [("whole", (angle,))]
    if "halves" in rules.moves:
        out.append(("halves", (angle / 2, angle - angle / 2)))
    if "other_way" in rules.moves and angle:
        half = (angle - sign * 2 * math.pi) / 2
        out.append(("other_way", (half, half)))
    if "out_and_back" in rules.moves and abs(angle) + rules.out_and_back <= math.pi:
        out.append(("out_and_back", (angle + sign * rules.out_and_back,
                                     -sign * rules.out_and_back)))
    return out


def as_moves(kind: str, stage: Stage, current: np.ndarray, rules: ChainRules
             ) -> tuple[Stage, ...]:
    """``stage`` run as the move ``kind`` (one of ``rules.moves``) from ``current``."""
    if kind == "halves":
        return halves(stage, current)
    if kind == "other_way":
        return other_way(stage, current)
    if kind == "out_and_back":
        return out_and_back(stage, current, rules.out_and_back)
    return (stage,)


Q = tuple[float, float, float, float]


def _turned(axis: tuple[float, float, float], angle: float, q: Q) -> Q:
    """R_axis(angle) q, in plain floats: the scorer's inner loop (numpy's per-call cost on
    4-vectors is most of a re-plan otherwise)."""
    h = angle / 2
    c, s = math.cos(h), math.sin(h)
    a, b, d = s * axis[0], s * axis[1], s * axis[2]
    w, x, y, z = q
    return (c * w - a * x - b * y - d * z, c * x + a * w + b * z - d * y,
            c * y - a * z + b * w + d * x, c * z + a * y - b * x + d * w)


def _tipped(q: Q) -> float:
    """``quaternion.tipped`` in plain floats."""
    w, x, y, z = q
    n = w * w + x * x + y * y + z * z
    return math.acos(min(1.0, max(-1.0, 1.0 - 2.0 * (x * x + y * y) / n)))


# ---------------------------------------------------------------- the planner
class Planner:
    """Plans chained episodes with the models it holds, scored from their stage tables.

    ``primitives`` (axis -> plain primitive) are what every axis chains with; ``tilted``
    and ``handover`` (axis -> model) are the other candidates a request's ``tilted_stages``
    lets run that axis's stages ("aware": chain-aware variants; "auto": also the
    ``TILTED_FALLBACK`` end-to-end model). ``rule``, when given, replaces the measured
    "auto" rule (``measured_rule``). ``sequences``, the models' sequence table
    (``trainer.chain.sequence_table``), calibrates a ``converge`` episode's first plan where
    it applies.
    """

    def __init__(self, primitives: Mapping[str, Policy], rule: SequenceRule | None = None,
                 tilted: Mapping[str, Policy] | None = None,
                 handover: Mapping[str, Policy] | None = None,
                 sequences: SequenceTable | None = None) -> None:
        self.primitives = dict(primitives)
        self.tilted = {a: p for a, p in (tilted or {}).items() if a in self.primitives}
        """axis -> a variant (or end-to-end model) for its stages (only beside a plain one)."""
        self.handover = {a: p for a, p in (handover or {}).items() if a in self.primitives}
        """axis -> the hand-over variant for its stages (only beside a plain one)."""
        self.rule = rule
        self.sequences = sequences
        self._tables: dict[int, StageTable | None] = {}
        self._chosen: dict[tuple[object, ...], tuple[Policy, float]] = {}

    # ------------------------------------------------------------ tables
    def table(self, policy: Policy) -> StageTable | None:
        """``policy``'s stage table for its very weights (None: unmeasured), read once."""
        key = id(policy)
        if key not in self._tables:
            self._tables[key] = load_stage_table(getattr(policy, "path", None), policy.sha256)
        return self._tables[key]

    def hashes(self) -> set[str]:
        """The weights hashes of every model this planner may run a stage on."""
        held = [*self.primitives.values(), *self.tilted.values(), *self.handover.values()]
        return {p.sha256 for p in held}

    def calibration(self, req: EpisodeRequest) -> SequenceTable | None:
        """The sequence table, where it measured these models and ``req``'s setting."""
        table = self.sequences
        return table if table is not None and table.applies(self.hashes(), req) else None

    def _success(self, policy: Policy, axis: str, ctx: int, tip: int, ang: int,
                 rules: ChainRules, final: bool = False) -> float:
        """``policy``'s predicted success in a cell (``final``: reached, then held)."""
        table = self.table(policy)
        est = None if table is None else table.estimates(axis, rules.prior_strength, final)
        return rules.unmeasured_success if est is None else float(est[ctx, tip, ang])

    def candidates_for(self, axis: str, tilted: Policy | str) -> list[Policy]:
        """The models a stage about ``axis`` may run on under ``tilted_stages``, plain first."""
        plain = self.primitives.get(axis)
        if plain is None:
            raise RequestError("axes", f"axes: no primitive for axis {axis}; "
                                       f"loaded: {self.loaded()}")
        out = [plain]
        if tilted in (AUTO_TILTED, AWARE_TILTED):
            for variant in (self.handover.get(axis), self.tilted.get(axis)):
                if variant is None or any(v is variant for v in out):
                    continue
                table = self.table(variant)
                if is_chain_aware(variant.task) or (tilted == AUTO_TILTED and table is not None
                                                    and axis in table.axes):
                    out.append(variant)
        return out

    def choose(self, axis: str, angle: float, start: np.ndarray, context: str,
               tilted: Policy | str = AUTO_TILTED, rules: ChainRules = DEFAULT_RULES,
               failed: Failed = NONE_FAILED, final: bool = False) -> tuple[Policy, float]:
        """The model that runs a stage about ``axis`` of ``angle`` from ``start``, and its
        predicted success: a request's named ``tilted_stages`` model for a stage that
        ``starts_tilted``, else the likeliest of ``candidates_for`` (ties: the earlier),
        none in a cell of ``failed`` (then the plain primitive, predicted 0). ``final``:
        the plan's last move, which must also hold the target (``StageTable.estimates``)."""
        q: Q = tuple(float(v) for v in start)  # type: ignore[assignment]
        return self._choose(axis, angle, CONTEXTS.index(context), _tipped(q), tilted, rules,
                            failed, final)

    def _choose(self, axis: str, angle: float, ctx: int, tipped_now: float,
                tilted: Policy | str, rules: ChainRules, failed: Failed = NONE_FAILED,
                final: bool = False) -> tuple[Policy, float]:
        tip, ang = tipped_bin(tipped_now), angle_bin(angle)
        final = final and rules.score_holds  # what the answer depends on (the cache's key)
        if not isinstance(tilted, str) and tipped_now >= TIPPED_EDGES[0]:
            p = self._success(tilted, axis, ctx, tip, ang, rules, final)
            return tilted, 0.0 if (axis, tilted.name, ang) in failed else p
        # A plan's score asks the same few cells again and again: remember each answer
        # (bounded: the key holds only what a cell's answer depends on).
        key = (axis, ctx, tip, ang, tilted if isinstance(tilted, str) else id(tilted),
               rules.prior_strength, rules.unmeasured_success, failed, final)
        hit = self._chosen.get(key)
        if hit is not None:
            return hit
        best: tuple[Policy, float] | None = None
        for policy in self.candidates_for(axis, tilted):
            p = self._success(policy, axis, ctx, tip, ang, rules, final)
            if (axis, policy.name, ang) in failed:
                p = 0.0
            if best is None or p > best[1]:
                best = (policy, p)
        assert best is not None  # candidates_for always holds the plain primitive
        if len(self._chosen) >= CHOSEN_CACHE:
            self._chosen.clear()
        self._chosen[key] = best
        return best

    # ------------------------------------------------------------ scoring
    def _best_option(self, axis: str, vector: tuple[float, float, float], angle: float,
                     start: Q, handover: bool, tilted: Policy | str, rules: ChainRules,
                     failed: Failed = NONE_FAILED, final: bool = False) -> tuple[float, str]:
        """The likeliest way to turn ``angle`` about ``axis`` from ``start``: (its predicted
        success, its kind). Whole unless another way is likelier by ``rules.move_margin``;
        of those, the likeliest, then the least turning (time and drops grow with it), then
        the first listed (``move_angles``). ``final``: the stage is the plan's last, so its
        last move is scored as one that must hold the target. A way with a turn under
        ``rules.min_stage_angle`` is not offered: such a turn still runs (a move's turns all
        do) but would score as done, so halving a 0.09 rad correction scored 1.0 (dev set:
        corrections then ran as two 0.045 rad halves, the second stalling)."""
        best: tuple[float, float, str] | None = None
        whole = 0.0
        first_ctx = CONTEXTS.index(HANDOVER if handover else FIRST)
        later_ctx = CONTEXTS.index(HANDOVER)
        start_tip = _tipped(start)
        for kind, angles in move_angles(angle, rules):
            if kind != "whole" and min(abs(a) for a in angles) < rules.min_stage_angle:
                continue
            p, q, tip = 1.0, start, start_tip
            for k, a in enumerate(angles):
                if k:
                    tip = _tipped(q)
                if abs(a) >= rules.min_stage_angle:
                    p *= self._choose(axis, a, first_ctx if k == 0 else later_ctx, tip,
                                      tilted, rules, failed,
                                      final and k + 1 == len(angles))[1]
                if k + 1 < len(angles):
                    q = _turned(vector, a, q)
            turning = sum(abs(a) for a in angles)
            if kind == "whole":
                whole = p
            elif p <= whole + rules.move_margin:
                continue
            if best is None or best[2] == "whole" or p > best[0] + TIE \
                    or (p >= best[0] - TIE and turning < best[1]):
                best = (p, turning, kind)
        assert best is not None
        return best[0], best[2]

    def best_moves(self, stage: Stage, current: np.ndarray, handover: bool,
                   tilted: Policy | str, rules: ChainRules, failed: Failed = NONE_FAILED,
                   final: bool = False) -> tuple[float, str, tuple[Stage, ...]]:
        """The likeliest way to run ``stage`` from ``current`` (``_best_option``): its
        predicted success, its kind (``rules.MOVES``) and its stages, each move's goal from
        where the one before aims, the last one the stage's own."""
        q: Q = tuple(float(v) for v in current)  # type: ignore[assignment]
        p, kind = self._best_option(stage.axis, stage.axis_vector, stage.angle, q, handover,
                                    tilted, rules, failed, final)
        return p, kind, as_moves(kind, stage, current, rules)

    def score(self, stages: Sequence[Stage], current: np.ndarray, handover: bool,
              tilted: Policy | str = AUTO_TILTED, rules: ChainRules = DEFAULT_RULES) -> float:
        """A plan's predicted success: the product over its stages of their likeliest
        moves' predicted success, each stage from the goal of the one before (stages under
        ``rules.min_stage_angle`` count as done). 0 when a stage has no primitive."""
        start: Q = tuple(float(v) for v in current)  # type: ignore[assignment]
        return self.score_turns([(s.axis, s.axis_vector, s.angle) for s in stages], start,
                                handover, tilted, rules)

    def score_turns(self, turns: Sequence[tuple[str, tuple[float, float, float], float]],
                    current: Q, handover: bool, tilted: Policy | str, rules: ChainRules,
                    failed: Failed = NONE_FAILED) -> float:
        """``score`` of a plan given as (axis, axis vector, angle) turns from ``current``
        (``decompose.stage_turns``), each stage's start turned in plain floats; its first
        stage's moves keep off the cells that just ``failed``; its last stage that runs is
        scored as the one that must hold the target."""
        p, start = 1.0, current
        last = max((k for k, t in enumerate(turns) if abs(t[2]) >= rules.min_stage_angle),
                   default=-1)
        for k, (axis, vector, angle) in enumerate(turns):
            if abs(angle) >= rules.min_stage_angle:
                if axis not in self.primitives:
                    return 0.0
                p *= self._best_option(axis, vector, angle, start, handover or k > 0, tilted,
                                       rules, failed if k == 0 else NONE_FAILED,
                                       k == last)[0]
            if k + 1 < len(turns):
                start = _turned(vector, angle, start)
        return p

    def plan_scores(self, target: object, initial: object, candidates: Sequence[str],
                    tilted: Policy | str = AUTO_TILTED, handover: bool = False,
                    rules: ChainRules = DEFAULT_RULES, split: bool = False,
                    failed: Failed = NONE_FAILED) -> dict[str, float]:
        """Each candidate sequence's plan from ``initial`` to ``target``, ``score``d (what
        "auto" ranks, and what ``trainer sequence-table`` calibrates)."""
        current = canonical(np.asarray(initial, np.float64))
        relative = relative_rotation(canonical(np.asarray(target, np.float64)), current)
        start: Q = tuple(float(v) for v in current)  # type: ignore[assignment]
        return {name: self.score_turns(stage_turns(relative, name, split), start, handover,
                                       tilted, rules, failed)
                for name in candidates}

    def measured_rule(self, tilted: Policy | str = AUTO_TILTED, handover: bool = False,
                      rules: ChainRules = DEFAULT_RULES, incumbent: str | None = None,
                      split: bool = False, failed: Failed = NONE_FAILED,
                      calibration: SequenceTable | None = None) -> SequenceRule:
        """The "auto" rule: of the candidate sequences, the one whose plan ``score`` rates
        likeliest (ties: the earlier), each score first ``calibration``'s for its sequence
        when one is given (a ``converge`` episode's first plan). With ``incumbent`` (the
        route a ``converge`` episode is on), that one stays unless another is likelier by
        ``rules.route_margin``; the first stage keeps off the cells that just ``failed``."""
        def rule(target: object, initial: object, candidates: Sequence[str]) -> str:
            scores = self.plan_scores(target, initial, candidates, tilted, handover, rules,
                                      split, failed)
            if calibration is not None:
                scores = {n: calibration.calibrated(n, p) for n, p in scores.items()}
            best = max(candidates, key=lambda n: scores[n])  # first of ties
            if incumbent in scores and scores[incumbent] >= scores[best] - rules.route_margin:
                return incumbent
            return best
        return rule

    # ------------------------------------------------------------ plans
    @property
    def candidates(self) -> tuple[str, ...]:
        """The sequences "auto" chooses among: every proper and Tait-Bryan sequence whose
        every axis has a primitive."""
        return tuple(s for s in SEQUENCES if set(s) <= set(self.primitives))

    def loaded(self) -> str:
        return ", ".join(f"{a} ({p.name})" for a, p in sorted(self.primitives.items())) or "none"

    def covered(self, target: np.ndarray, current: np.ndarray, split: bool,
                skip_below: float = 0.0) -> tuple[str, ...]:
        """Sequences whose plan for this goal, stages under ``skip_below`` dropped, needs
        only loaded primitives."""
        return tuple(s for s in SEQUENCES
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
             tilted: Policy | str = AUTO_TILTED, handover: bool = False,
             calibrate: bool = False) -> tuple[str, list[Stage]]:
        """The stages from ``current`` to ``target`` and the sequence that gave them.

        "auto" takes ``rule``, else the planner's own, else ``measured_rule`` for a stage
        that starts as ``handover`` says, its models as ``tilted`` allows; ``calibrate``
        (a ``converge`` episode's first plan) ranks its plans by the sequence table's
        ``calibration`` where one applies, its ``incumbent`` kept unless another is likelier
        by ``rules.route_margin``.

        Stages under ``skip_below`` are dropped first (all of them under it: the largest
        still runs, the target is not reached yet); then a stage without a primitive is a
        RequestError naming ``axes`` or ``sequence``.
        """
        candidates = self.candidates
        if req.resolved_sequence == "auto" and not candidates:
            candidates = self.covered(target, current, req.split_large, skip_below)
            if not candidates:
                raise RequestError("sequence", f"sequence: no sequence reaches this target "
                                               f"with the loaded primitives ({self.loaded()})")
        calibration = self.calibration(req) if calibrate else None
        chosen = rule or self.rule or self.measured_rule(
            tilted, handover, req.chain_rules, split=req.split_large, calibration=calibration,
            incumbent=None if calibration is None else calibration.incumbent(candidates))
        dec = decompose(target, current, req.resolved_sequence, axes=req.axis_vectors(),
                        split_large=req.split_large, candidates=candidates, rule=chosen)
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
              handover: bool = False, rules: ChainRules = DEFAULT_RULES,
              failed: Failed = NONE_FAILED, final: bool = False) -> tuple[Stage, ...]:
        """``stage`` as ``converge`` runs it from ``current``: the likeliest of its move
        options (``best_moves``; ``final``: the plan's last stage). All of a stage's moves
        run before the next re-plan: re-planned half way, a route through another sequence
        took over and the cube was dropped on four of five three-rotation goals lost that
        way."""
        return self.best_moves(stage, current, handover, tilted, rules, failed, final)[2]

    def primitive(self, stage: Stage, current: np.ndarray | None = None,
                  tilted: Policy | str = AUTO_TILTED, handover: bool = False,
                  rules: ChainRules = DEFAULT_RULES, failed: Failed = NONE_FAILED,
                  final: bool = False) -> Policy:
        """The model that runs ``stage`` from the cube's ``current`` orientation (``choose``;
        without ``current``, the axis's plain primitive). ``handover`` says the stage is
        not the episode's first: it starts where the last stage left the hand; ``final``
        that it is the plan's last move, the one that must hold the target."""
        if current is None:
            return self.candidates_for(stage.axis, PLAIN_TILTED)[0]
        context = HANDOVER if handover else FIRST
        return self.choose(stage.axis, stage.angle, np.asarray(current, np.float64), context,
                           tilted, rules, failed, final)[0]

