"""Davenport decomposition of a goal orientation into one-axis rotation stages.

The hand can only execute rotations about one fixed (world) axis at a time, so a
3D goal is split into three *extrinsic* elementary rotations (the paper's
Davenport chained rotations): ``R_rel = R_a3(c) R_a2(b) R_a1(a)``, first angle
applied first, where ``R_rel = R_target R_initial^-1``. Each non-zero angle
becomes a :class:`Stage` whose ``goal`` is the absolute orientation the cube
should have after it; the executor hands those goals to the primitives.

One solver serves every axis triple. With ``a2`` orthogonal to ``a1`` and
``a3``, ``a3 = R_a2(lam) a1`` for some ``lam`` (0 for proper Euler sequences,
-+pi/2 for Tait-Bryan ones), so ``R_a3(c) = R_a2(lam) R_a1(c) R_a2(-lam)`` and
``R_a2(-lam) R_rel = R_a1(c) R_a2(b - lam) R_a1(a)``: a proper sequence about
``a1, a2, a1``. Expressed in the frame (a1, a2, a1 x a2) that is the x-y-x
sequence, whose angles come straight from the quaternion with ``atan2`` only
(no ``arccos``/``arcsin``), which keeps full float64 precision up to and at
gimbal lock. scipy's ``as_euler``/``as_davenport`` are not used: they warn and
pick their own convention at gimbal lock, and we need the choice between the
two equivalent angle triples to follow our stage-count rule.

Quaternions are (w, x, y, z), as in :mod:`trainer.rotation.quaternion`. A bad argument
raises :class:`~trainer.rotation.validation.RequestError` naming it.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import Any, Final

import numpy as np

from trainer.rotation.quaternion import (
    AXES,
    Quat,
    Vec3,
    angle_between,
    as_tuple,
    as_vec3,
    canonical,
    quat_from_axis_angle,
    quat_mul,
)
from trainer.rotation.validation import RequestError, check_quaternion, davenport_axes

PROPER_SEQUENCES: tuple[str, ...] = ("zxz", "zyz", "xyx", "xzx", "yxy", "yzy")
TAIT_BRYAN_SEQUENCES: tuple[str, ...] = ("xyz", "xzy", "yxz", "yzx", "zxy", "zyx")
SEQUENCES: tuple[str, ...] = PROPER_SEQUENCES + TAIT_BRYAN_SEQUENCES

ANGLE_TOL = 1e-6
"""Angles (rad) with ``|a| < ANGLE_TOL`` are not turned into stages.

Such a stage is far below what a primitive can resolve (success is 0.1 rad) and
would only cost 100 env steps. Dropping one is the only source of
recomposition error beyond float rounding: ``recomposition_error`` is then at
most the sum of the dropped angles, counting an outer pair that merged (middle
dropped) into a stage under ANGLE_TOL, so < 3 * ANGLE_TOL; otherwise < 1e-9.
The ``angles`` field keeps the exact values, so it always recomposes exactly.
"""

_NOISE = 1e-12
"""Angles this close to 0 or +-pi are float noise and snapped (error <= 1e-12)."""

_GIMBAL = 1e-12
"""|sin(b/2)| or |cos(b/2)| under this is treated as exact gimbal lock."""

_PARALLEL = 1e-13
"""|u x v| under this makes two stage axes one axis, so their stages can merge."""

_TIE = 1e-12
"""Total rotations closer than this count as equal (then the first option wins)."""

Quaternion = np.ndarray
SequenceRule = Callable[[Any, Any, Sequence[str]], str]
"""(target, initial, candidates) -> the chosen candidate: what ``sequence="auto"`` asks."""


@dataclass(frozen=True)
class Stage:
    """One primitive rotation: ``angle`` rad about ``axis``, ending at ``goal``."""

    axis: str
    axis_vector: Vec3
    angle: float
    goal: Quat

    def to_dict(self) -> dict[str, Any]:
        return {
            "axis": self.axis,
            "axis_vector": list(self.axis_vector),
            "angle": self.angle,
            "goal": list(self.goal),
        }


@dataclass(frozen=True)
class Decomposition:
    """A goal split into extrinsic elementary rotations, and the stages to run."""

    sequence: str
    axes: tuple[Vec3, ...]
    angles: tuple[float, float, float]
    initial: Quat
    target: Quat
    relative: Quat
    stages: tuple[Stage, ...]
    recomposition_error: float

    @property
    def n_rotations(self) -> int:
        return len(self.stages)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: plain lists and Python floats only."""
        return {
            "sequence": self.sequence,
            "axes": [list(a) for a in self.axes],
            "angles": list(self.angles),
            "initial": list(self.initial),
            "target": list(self.target),
            "relative": list(self.relative),
            "stages": [s.to_dict() for s in self.stages],
            "n_rotations": self.n_rotations,
            "recomposition_error": self.recomposition_error,
        }


# ---------------------------------------------------------------- validation


def _as_quat(q: Any, name: str) -> np.ndarray:
    """A canonical unit quaternion, or RequestError saying what is wrong with ``q``."""
    return canonical(check_quaternion(q, name))


def _resolve_axes(sequence: str, axes: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    if sequence == "davenport":
        if axes is None:
            raise RequestError("axes", "sequence='davenport' needs axes=(a1, a2, a3), "
                                       "three 3-vectors")
        return davenport_axes(axes)
    if axes is not None:
        raise RequestError("axes", f"axes are only used with sequence='davenport', "
                                   f"not {sequence!r}")
    if sequence not in SEQUENCES:
        upper = sequence.isupper()
        hint = " (upper case is intrinsic; only extrinsic is supported)" if upper else ""
        raise RequestError("sequence",
            f"unknown sequence {sequence!r}{hint}; expected one of {', '.join(SEQUENCES)}, "
            "'auto' or 'davenport'"
        )
    return AXES[sequence[0]], AXES[sequence[1]], AXES[sequence[2]]


# ---------------------------------------------------------------- angles


def _wrap(angle: float) -> float:
    """Angle in (-pi, pi]; noise around 0 and +-pi snapped to 0 and +pi.

    pi and -pi are one rotation; always reporting +pi makes equal rotations give
    equal angle triples.
    """
    wrapped = float(np.pi - (np.pi - angle) % (2.0 * np.pi))
    if abs(wrapped) < _NOISE:
        return 0.0
    if wrapped > np.pi - _NOISE or wrapped <= -np.pi:
        return float(np.pi)
    return wrapped


def _solve_xyx(q: Quaternion) -> tuple[float, float, float]:
    """Extrinsic x-y-x angles (a, b, c), b in [0, pi], of the unit quaternion ``q``.

    q_x(c) q_y(b) q_x(a) = (cos(b/2) cos s, cos(b/2) sin s, sin(b/2) cos d,
    sin(b/2) sin d) with s = (a + c)/2, d = (c - a)/2. At gimbal lock only s (b = 0)
    or d (b = pi) is defined; we then set c = 0 so the whole turn is in the first
    angle, which is deterministic and exact.
    """
    w, x, y, z = q
    cos_half, sin_half = np.hypot(w, x), np.hypot(y, z)
    b = 2.0 * np.arctan2(sin_half, cos_half)
    if sin_half <= _GIMBAL:
        s = np.arctan2(x, w)
        return _wrap(2.0 * s), _wrap(b), 0.0
    if cos_half <= _GIMBAL:
        d = np.arctan2(z, y)
        return _wrap(-2.0 * d), _wrap(b), 0.0
    s, d = np.arctan2(x, w), np.arctan2(z, y)
    return _wrap(s - d), _wrap(b), _wrap(s + d)


@functools.lru_cache(maxsize=256)
def _frame(a1: tuple[float, ...], a2: tuple[float, ...], a3: tuple[float, ...]
           ) -> tuple[np.ndarray, float, np.ndarray]:
    """What an axis triple's reduction to x-y-x needs, computed once per triple: the unit
    normal n of (a1, a2), ``lam`` (a3 = R_a2(lam) a1) and R_a2(-lam). The planner solves
    every sequence after every stage; this is the part that never changes."""
    v1, v2, v3 = np.array(a1), np.array(a2), np.array(a3)
    n = np.cross(v1, v2)
    n /= np.linalg.norm(n)
    lam = float(np.arctan2(-np.dot(n, v3), np.dot(v1, v3)))
    n.setflags(write=False)
    turn = quat_from_axis_angle(v2, -lam)
    turn.setflags(write=False)
    return n, lam, turn


def _angle_triples(
    relative: Quaternion, a1: np.ndarray, a2: np.ndarray, a3: np.ndarray
) -> list[tuple[float, float, float]]:
    """Both angle triples (a, b, c) with R_a3(c) R_a2(b) R_a1(a) = relative.

    See the module docstring for the reduction to x-y-x. The second triple is
    (a + pi, 2 lam - b, c + pi): for proper sequences (a+pi, -b, c+pi), for
    Tait-Bryan (a+pi, pi-b, c+pi), all mod 2 pi.
    """
    n, lam, turn = _frame(tuple(map(float, a1)), tuple(map(float, a2)),
                          tuple(map(float, a3)))
    m = quat_mul(turn, relative)
    core = np.array([m[0], a1 @ m[1:], a2 @ m[1:], n @ m[1:]])
    a, b, c = _solve_xyx(core / np.linalg.norm(core))
    first = (a, _wrap(b + lam), c)
    second = (_wrap(a + np.pi), _wrap(lam - b), _wrap(c + np.pi))
    return [first, second]


# ---------------------------------------------------------------- stages


def stage_goals(
    initial: Any, axes_vectors: Sequence[Any], angles: Sequence[float]
) -> list[Quaternion]:
    """Absolute goals after each stage: goal_k = R(axis_k, angle_k) goal_{k-1}.

    Left multiplication because the primitives rotate about *world* axes;
    goal_{-1} is ``initial``. Each goal is canonical (w >= 0).
    """
    goal = _as_quat(initial, "initial")
    goals = []
    for axis, angle in zip(axes_vectors, angles, strict=True):
        goal = canonical(quat_mul(quat_from_axis_angle(np.asarray(axis, float), angle), goal))
        goals.append(goal)
    return goals


_BASIS = {name: tuple(float(c) for c in v) for name, v in AXES.items()}


def axis_name(v: np.ndarray) -> str:
    """'x'/'y'/'z' for a basis axis (so the executor can pick the primitive)."""
    t = tuple(float(c) for c in v)
    for name, basis in _BASIS.items():
        if t == basis:  # the usual case, exactly a basis vector: no allclose
            return name
    for name, vector in AXES.items():
        if np.allclose(v, vector, rtol=0.0, atol=1e-12):
            return name
    return "[" + ", ".join(repr(round(float(c), 6)) for c in v) + "]"


def _parallel(u: np.ndarray, v: np.ndarray) -> bool:
    """|u x v| < _PARALLEL, in plain floats (numpy's per-call cost on 3-vectors is most of
    a decomposition)."""
    ux, uy, uz = (float(c) for c in u)
    vx, vy, vz = (float(c) for c in v)
    cx, cy, cz = uy * vz - uz * vy, uz * vx - ux * vz, ux * vy - uy * vx
    return math.sqrt(cx * cx + cy * cy + cz * cz) < _PARALLEL


def _merge_stages(axes: Sequence[np.ndarray], angles: Sequence[float]
                  ) -> list[tuple[np.ndarray, float]]:
    """(axis, angle) stages: drop |angle| < ANGLE_TOL, merge neighbours on one axis.

    Merging only happens once a stage between them was dropped (e.g. the middle
    of a-b-a near gimbal lock); R_u(c) R_u(a) = R_u(a + c) exactly, so it costs
    no precision and saves a stage.
    """
    plan: list[tuple[np.ndarray, float]] = []
    for axis, angle in zip(axes, angles, strict=True):
        if abs(angle) < ANGLE_TOL:
            continue
        if plan and _parallel(plan[-1][0], axis):
            prev_axis, prev_angle = plan.pop()
            angle = _wrap(prev_angle + np.sign(np.dot(prev_axis, axis)) * angle)
            axis = prev_axis
            if abs(angle) < ANGLE_TOL:
                continue
        plan.append((axis, angle))
    return plan


def _stages(initial: Quaternion, plan: Sequence[tuple[np.ndarray, float]]) -> tuple[Stage, ...]:
    goals = stage_goals(initial, [a for a, _ in plan], [t for _, t in plan])
    return tuple(
        Stage(
            axis=axis_name(axis),
            axis_vector=as_vec3(axis),
            angle=float(angle),
            goal=as_tuple(goal),
        )
        for (axis, angle), goal in zip(plan, goals, strict=True)
    )


def _error(reached: Quaternion, target: Quaternion) -> float:
    """The recomposition error: the sign-invariant angle, exact near 0 (``angle_between``)."""
    return float(angle_between(reached, target))


def _total(plan: Sequence[tuple[np.ndarray, float]]) -> float:
    return sum(abs(t) for _, t in plan)


def _better(plan: Sequence[Any], best: Sequence[Any]) -> bool:
    """Fewer stages first, then the smaller total rotation; ties keep ``best``."""
    if len(plan) != len(best):
        return len(plan) < len(best)
    return _total(plan) < _total(best) - _TIE


# ---------------------------------------------------------------- public API


def decompose(
    target: Any,
    initial: Any = None,
    sequence: str = "zxz",
    *,
    axes: Any = None,
    split_large: bool = False,
    candidates: Sequence[str] = PROPER_SEQUENCES,
    rule: SequenceRule | None = None,
) -> Decomposition:
    """Split ``target`` (reached from ``initial``) into extrinsic one-axis stages.

    ``sequence`` is one of :data:`SEQUENCES`, ``"auto"`` (the sequence picked by
    :func:`choose_sequence` among ``candidates`` with ``rule``; the result names
    the chosen one), or ``"davenport"`` with ``axes=(a1, a2, a3)``.

    Of the two angle triples that give the rotation, the one with fewer stages
    wins, then the one with the smaller total rotation, so a target built from n
    elementary rotations of the sequence comes back as n stages whatever their
    signs. ``split_large`` applies :func:`split_large_stages` (the paper's
    +-pi/2 trick) after that choice.
    """
    q_target = _as_quat(target, "target")
    q_initial = _as_quat([1.0, 0.0, 0.0, 0.0] if initial is None else initial, "initial")
    if sequence == "auto":
        sequence = choose_sequence(q_target, q_initial, candidates, rule)
    a1, a2, a3 = _resolve_axes(sequence, axes)
    relative = relative_rotation(q_target, q_initial)
    best_angles, best_plan = _best_plan(relative, a1, a2, a3)
    stages = _stages(q_initial, best_plan)
    reached = np.asarray(stages[-1].goal) if stages else q_initial
    dec = Decomposition(
        sequence=sequence,
        axes=(as_vec3(a1), as_vec3(a2), as_vec3(a3)),
        angles=(float(best_angles[0]), float(best_angles[1]), float(best_angles[2])),
        initial=as_tuple(q_initial),
        target=as_tuple(q_target),
        relative=as_tuple(relative),
        stages=stages,
        recomposition_error=_error(reached, q_target),
    )
    return split_large_stages(dec) if split_large else dec


def relative_rotation(q_target: np.ndarray, q_initial: np.ndarray) -> np.ndarray:
    """R_rel = R_target R_initial^-1 of two checked unit quaternions, canonical."""
    return canonical(quat_mul(q_target, q_initial * np.array([1.0, -1.0, -1.0, -1.0])))


def _best_plan(relative: np.ndarray, a1: np.ndarray, a2: np.ndarray, a3: np.ndarray
               ) -> tuple[tuple[float, float, float], list[tuple[np.ndarray, float]]]:
    """Of the two angle triples, the one ``_better`` prefers, and its merged plan."""
    triples = _angle_triples(relative, a1, a2, a3)
    best_angles, best_plan = triples[0], _merge_stages((a1, a2, a3), triples[0])
    for angles in triples[1:]:
        plan = _merge_stages((a1, a2, a3), angles)
        if _better(plan, best_plan):
            best_angles, best_plan = angles, plan
    return best_angles, best_plan


def stage_turns(relative: np.ndarray, sequence: str, split_large: bool = False
                ) -> list[tuple[str, Vec3, float]]:
    """The (axis name, axis vector, angle) of each stage ``decompose`` gives for
    ``relative`` (``relative_rotation``) under a named ``sequence``, without the stages'
    goals: what a planner scoring every sequence after every stage needs, at a fraction of
    the cost. The same angles as ``decompose(...).stages``, bit for bit."""
    a1, a2, a3 = _resolve_axes(sequence, None)
    plan = _best_plan(relative, a1, a2, a3)[1]
    out: list[tuple[str, Vec3, float]] = []
    for axis, angle in plan:
        vec = as_vec3(axis)
        name = axis_name(axis)
        if split_large and abs(angle) > np.pi / 2:
            quarter = float(np.copysign(np.pi / 2, angle))
            out.append((name, vec, quarter))
            if abs(angle - quarter) >= ANGLE_TOL:
                out.append((name, vec, float(angle - quarter)))
        else:
            out.append((name, vec, float(angle)))
    return out


def split_large_stages(dec: Decomposition) -> Decomposition:
    """Run every stage with |angle| > pi/2 as a sign(angle) pi/2 stage, then the rest.

    The paper's "large rotation" trick: the primitives are reliable over quarter
    turns, where the cube ends face down. A remainder under ANGLE_TOL is dropped
    like any other tiny stage. Goals and the error are recomputed; ``angles``
    stays the triple. Idempotent.
    """
    plan: list[tuple[np.ndarray, float]] = []
    for stage in dec.stages:
        axis = np.asarray(stage.axis_vector)
        if abs(stage.angle) <= np.pi / 2:
            plan.append((axis, stage.angle))
            continue
        quarter = float(np.copysign(np.pi / 2, stage.angle))
        plan.append((axis, quarter))
        rest = stage.angle - quarter
        if abs(rest) >= ANGLE_TOL:
            plan.append((axis, rest))
    initial = np.asarray(dec.initial)
    stages = _stages(initial, plan)
    reached = np.asarray(stages[-1].goal) if stages else initial
    return replace(dec, stages=stages, recomposition_error=_error(reached, np.asarray(dec.target)))


def first_half(stage: Stage, initial: Any) -> Stage:
    """The first half of ``stage``, run from ``initial`` (where the cube is now).

    The closed loop (``converge``) that halves a stage runs this and re-plans the rest
    from wherever the cube ends, so no second half is planned here."""
    return turn_about(stage, initial, stage.angle / 2)


def turn_about(stage: Stage, initial: Any, angle: float) -> Stage:
    """A turn of ``angle`` about ``stage``'s axis from ``initial``: a part of the stage, or
    a turn past its goal that a second move brings back."""
    return _stages(np.asarray(initial, np.float64),
                   [(np.asarray(stage.axis_vector, np.float64), angle)])[0]


def fewest_stages_rule(target: Any, initial: Any, candidates: Sequence[str]) -> str:
    """The default "auto" rule: fewest stages, then smallest total |angle|, then order.

    Fewer stages first because every hand-over between primitives loses
    accuracy (the paper's 1 -> 2 -> 3 rotation drop); then the least rotation,
    since time and drop risk grow with it. Ties (within 1e-12 rad) go to the
    earlier candidate, so the choice is deterministic.
    """
    best_name, best_plan = None, None
    for name in candidates:
        dec = decompose(target, initial, name)
        plan = [(None, s.angle) for s in dec.stages]
        if best_plan is None or _better(plan, best_plan):
            best_name, best_plan = name, plan
    if best_name is None:
        raise ValueError("choose_sequence needs at least one candidate sequence")
    return best_name


DEFAULT_RULE: Final[SequenceRule] = fewest_stages_rule
"""The rule behind ``sequence="auto"`` when none is passed. A constant: the service runs
decompositions on many threads at once, so another rule (one learned from evaluation
results, say) is passed per call as ``rule=`` (the executor takes one too), never
assigned here."""


def choose_sequence(
    target: Any,
    initial: Any = None,
    candidates: Sequence[str] = PROPER_SEQUENCES,
    rule: SequenceRule | None = None,
) -> str:
    """The sequence ``sequence="auto"`` uses: ``rule`` (default DEFAULT_RULE) over candidates."""
    candidates = tuple(candidates)
    for name in candidates:
        if name not in SEQUENCES:
            raise RequestError("sequence", f"unknown candidate sequence {name!r}; expected "
                                           f"some of {SEQUENCES}")
    if not candidates:
        raise ValueError("choose_sequence needs at least one candidate sequence")
    q_target = _as_quat(target, "target")
    q_initial = _as_quat([1.0, 0.0, 0.0, 0.0] if initial is None else initial, "initial")
    chosen = (rule or DEFAULT_RULE)(q_target, q_initial, candidates)
    if chosen not in candidates:
        raise ValueError(f"sequence rule returned {chosen!r}, not one of {candidates}")
    return chosen
