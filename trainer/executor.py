"""The chained executor: one episode = a Davenport decomposition run stage by stage.

Why it looks like this:

- Every episode runs in a ``rotate-z`` env (the test set's starts are RotateZ's
  seeded random starts), reset with the request's seed, so a request names its
  episode completely and the same request gives the same record bit for bit.
- The start pose is the *settled* cube quaternion after the reset (and after
  ``set_cube_orientation(initial)`` when given): the palm tilts the cube by
  0.10-0.15 rad while settling (FACTS), so decomposing from the requested pose
  instead would bake that error into every stage goal.
- ``open_loop`` is the paper's method: every stage gets its whole budget
  (``steps_per_stage``, 100 by default) and success is read at its end, the
  cube carried over and the goal switched with ``env.set_goal``.
- ``closed_loop`` is the paper's future work ("iteratively decompose"): after
  every stage the *remaining* rotation, from the cube's actual orientation to
  the final target, is decomposed again with the same sequence rule and the
  first stage of that new plan runs next. Stages under ``MIN_STAGE_ANGLE`` are
  skipped (not worth a stage: the palm's own settling tilt is larger). The
  episode stops early once the target is reached at a stage's end. A pass
  (``attempt``) ends after as many stages as its plan had; an unsuccessful pass
  starts another while budget is left, at most ``MAX_ATTEMPTS`` passes. With
  ``sequence="auto"`` every re-plan chooses again (the record names the first).
  Small stages are dropped *before* the plan is checked for missing primitives;
  a re-plan that still needs one that is not loaded ends the episode as a
  failure with a ``reason`` (its steps are spent: never an error after work).
- Closed loop and end-to-end policies get ``CHAIN_LENGTH * steps_per_stage``
  steps (300 by default, a full 3-stage chain's budget) unless the request's
  ``budget`` says otherwise (the paper tables also run end-to-end at one
  stage's budget, 100), so the comparison with the open-loop chain is fair. An
  end-to-end model runs through this same code as one stage aimed at the
  final target.
- A drop (``env.cube_dropped()``) ends the episode as a failure and is recorded:
  upstream never checks, so a cube on the floor at the right orientation would
  otherwise count as a success.
- ``run_batch`` steps many episodes side by side: each episode is a generator
  that yields (policy, observation, goal) and receives its action, and the
  driver answers all episodes that wait on one policy with a single batched
  ``Policy.act``. ``Policy.act`` pads to fixed blocks, so an episode's actions
  do not depend on which other episodes share its batch: ``run_batch`` gives
  exactly what ``run`` gives one by one (``tests/test_executor.py`` checks it).
- Envs are pooled and reused (a reset restores all a trajectory depends on);
  each call takes its own, so one executor may serve several threads.
"""

from __future__ import annotations

import threading
from collections.abc import Generator, Mapping, Sequence
from dataclasses import asdict, dataclass, field, fields
from typing import Any

import numpy as np

from trainer.checkpoint import Policy
from trainer.decompose import PROPER_SEQUENCES, SEQUENCES, Stage, axis_name, decompose
from trainer.rotations import AXES, SUCCESS_THRESHOLD, angle_between, quat_mul
from trainer.tasks import HandRotateEnv, make_env

Quat = tuple[float, float, float, float]

MODES = ("open_loop", "closed_loop")
RECORDS = ("summary", "trajectory", "full")
PRIMITIVE_TASKS = {"rotate-x": "x", "rotate-y": "y", "rotate-z": "z"}
CHAINED = "chained"
DAVENPORT = "davenport"
END_TO_END = "end-to-end"
"""``EpisodeRecord.sequence`` of an episode run by an end-to-end model."""

CHAIN_LENGTH = 3
"""Stages of a full Davenport chain; closed loop and end-to-end get this many stage budgets."""
MAX_STEPS_PER_STAGE = 1000
MAX_BUDGET = CHAIN_LENGTH * MAX_STEPS_PER_STAGE
MAX_ATTEMPTS = 3
"""Closed-loop passes at most; the budget usually ends an episode first."""
MIN_STAGE_ANGLE = 0.05
"""Closed loop skips re-planned stages smaller than this (rad), half the success bar."""
ENV_TASK = "rotate-z"

StepRequest = tuple[Policy, np.ndarray, np.ndarray]
EpisodeGen = Generator[StepRequest, np.ndarray, "EpisodeRecord"]


def _quat(value: Sequence[float], name: str) -> np.ndarray:
    """A unit quaternion from a request field, with an error that names the field."""
    try:
        q = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be 4 numbers (w, x, y, z)") from None
    if q.shape != (4,) or not np.all(np.isfinite(q)):
        raise ValueError(f"{name} must be 4 finite numbers (w, x, y, z), got {value!r}")
    norm = float(np.linalg.norm(q))
    if norm < 1e-6:
        raise ValueError(f"{name} must be a non-zero quaternion")
    return q / norm


def _axis_vectors(axes: Sequence[Any]) -> tuple[np.ndarray, ...]:
    """Davenport axes as vectors; "x"/"y"/"z" are accepted for the basis axes."""
    out = []
    for i, a in enumerate(axes):
        if isinstance(a, str):
            if a not in AXES:
                raise ValueError(f"axes[{i}] must be 'x', 'y', 'z' or a 3-vector, not {a!r}")
            out.append(AXES[a])
            continue
        try:
            v = np.asarray(a, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"axes[{i}] must be 'x', 'y', 'z' or a 3-vector") from None
        if v.shape != (3,) or not np.all(np.isfinite(v)) or np.linalg.norm(v) < 1e-12:
            raise ValueError(f"axes[{i}] must be a finite non-zero 3-vector, got {a!r}")
        out.append(v / np.linalg.norm(v))
    return tuple(out)


def _kept(stages: Sequence[Stage], skip_below: float) -> list[Stage]:
    """The stages worth running: those of at least ``skip_below``, else the largest one
    (the target is not reached yet, or the caller would have stopped)."""
    kept = [s for s in stages if abs(s.angle) >= skip_below]
    if not kept and stages:
        kept = [max(stages, key=lambda s: abs(s.angle))]
    return kept


def _tuple(q: np.ndarray) -> Quat:
    return tuple(float(v) for v in q)  # type: ignore[return-value]


@dataclass
class EpisodeRequest:
    """One episode to run; every field is validated by ``validate`` (errors name the field)."""

    target: Sequence[float] | None = None
    """Absolute world-frame target quaternion (w, x, y, z)."""
    rotation: Sequence[float] | None = None
    """Or a rotation relative to the settled start: target = rotation * start."""
    initial: Sequence[float] | None = None
    """Start orientation; None keeps the RotateZ task's seeded random start."""
    sequence: str = "auto"
    """A name in ``decompose.SEQUENCES`` or "auto" (or "davenport" with ``axes``)."""
    axes: Sequence[Any] | None = None
    """Davenport axes triple (names or vectors); then the sequence is "davenport"."""
    policy: str = CHAINED
    """"chained", or the name of an end-to-end model the executor holds."""
    mode: str = "open_loop"
    split_large: bool = False
    steps_per_stage: int = 100
    seed: int = 0
    record: str = "trajectory"
    """"summary" (no trajectory), "trajectory" (cube poses) or "full" (+ actions, observations)."""
    budget: int | None = None
    """Total steps for closed loop and end-to-end; None = CHAIN_LENGTH * steps_per_stage."""

    def validate(self) -> None:
        """Refuse anything that would be unbounded work or an ambiguous episode."""
        if (self.target is None) == (self.rotation is None):
            raise ValueError("give exactly one of target and rotation")
        for name in ("target", "rotation", "initial"):
            value = getattr(self, name)
            if value is not None:
                _quat(value, name)
        for name, hi in (("steps_per_stage", MAX_STEPS_PER_STAGE), ("budget", MAX_BUDGET)):
            value = getattr(self, name)
            if value is None and name == "budget":
                continue
            if isinstance(value, bool) or not isinstance(value, int | np.integer):
                raise ValueError(f"{name} must be an integer, got {value!r}")
            if not 1 <= value <= hi:
                raise ValueError(f"{name} must be in 1..{hi}, got {value}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int | np.integer):
            raise ValueError(f"seed must be an integer, got {self.seed!r}")
        if not 0 <= self.seed < 2**63:
            raise ValueError(f"seed must be in 0..2**63-1, got {self.seed}")
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {', '.join(MODES)}, not {self.mode!r}")
        if self.record not in RECORDS:
            raise ValueError(f"record must be one of {', '.join(RECORDS)}, not {self.record!r}")
        if not isinstance(self.split_large, bool):
            raise ValueError(f"split_large must be true or false, got {self.split_large!r}")
        if self.axes is not None:
            if self.sequence not in ("auto", DAVENPORT):
                raise ValueError(f"sequence must be 'davenport' (or 'auto') when axes are "
                                 f"given, not {self.sequence!r}")
            if isinstance(self.axes, str) or len(self.axes) != 3:
                raise ValueError("axes must be a triple of axes")
            vectors = _axis_vectors(self.axes)
            try:  # orthogonality, checked now rather than mid-episode
                decompose((1.0, 0.0, 0.0, 0.0), None, DAVENPORT, axes=vectors)
            except ValueError as exc:
                raise ValueError(f"axes: {exc}") from None
        elif self.sequence not in (*SEQUENCES, "auto"):
            raise ValueError(f"sequence must be 'auto' or one of {', '.join(SEQUENCES)}, "
                             f"not {self.sequence!r}")
        if not isinstance(self.policy, str) or not self.policy:
            raise ValueError("policy must be 'chained' or the name of an end-to-end model")

    @property
    def total_budget(self) -> int:
        """Steps a closed-loop or end-to-end episode may use."""
        return self.budget if self.budget is not None else CHAIN_LENGTH * self.steps_per_stage

    @property
    def resolved_sequence(self) -> str:
        return DAVENPORT if self.axes is not None else self.sequence


@dataclass
class StageRecord:
    """One stage as it ran: what it aimed at, with which model, and where it ended."""

    axis: str | None
    """The primitive's axis; None for an end-to-end model's single stage."""
    angle: float
    goal: Quat
    model: str
    steps: int
    success: bool
    """theta < SUCCESS_THRESHOLD to this stage's goal at the stage's end."""
    angle_error: float
    attempt: int


@dataclass
class EpisodeRecord:
    """A finished episode; ``to_dict`` is JSON-ready."""

    success: bool
    angle_error: float
    steps: int
    dropped: bool
    seed: int
    sequence: str
    target: Quat
    initial: Quat
    """The settled start orientation the decomposition started from."""
    stages: list[StageRecord] = field(default_factory=list)
    trajectory: dict[str, np.ndarray] = field(default_factory=dict)
    models: dict[str, str] = field(default_factory=dict)
    reason: str | None = None
    """Why the episode stopped before its plan or budget did: a closed-loop re-plan asked
    for a stage that no loaded primitive can run. None when it ran its course."""

    def to_dict(self) -> dict[str, Any]:
        out = {f.name: getattr(self, f.name) for f in fields(self)}
        out["target"], out["initial"] = list(self.target), list(self.initial)
        out["stages"] = [{**asdict(s), "goal": list(s.goal)} for s in self.stages]
        out["trajectory"] = {k: v.tolist() for k, v in self.trajectory.items()}
        out["models"] = dict(self.models)
        return out


class _Trace:
    """What an episode records step by step, by the request's ``record`` level."""

    def __init__(self, level: str) -> None:
        self.level = level
        self.quat: list[np.ndarray] = []
        self.pos: list[np.ndarray] = []
        self.obs: list[np.ndarray] = []
        self.act: list[np.ndarray] = []

    def observe(self, env: HandRotateEnv, observation: np.ndarray) -> None:
        if self.level == "summary":
            return
        pose = env.cube_pose()
        self.pos.append(pose[:3])
        self.quat.append(pose[3:])
        if self.level == "full":
            self.obs.append(np.asarray(observation, np.float64).copy())

    def action(self, action: np.ndarray) -> None:
        if self.level == "full":
            self.act.append(np.asarray(action, np.float64).copy())

    def arrays(self) -> dict[str, np.ndarray]:
        if self.level == "summary":
            return {}
        out = {"quaternion": np.array(self.quat).reshape(-1, 4),
               "position": np.array(self.pos).reshape(-1, 3)}
        if self.level == "full":
            out["action"] = np.array(self.act).reshape(-1, 20)
            out["observation"] = np.array(self.obs).reshape(len(self.obs), -1)
        return out


@dataclass
class _Run:
    """One episode's env and what it has recorded so far."""

    env: HandRotateEnv
    trace: _Trace
    records: list[StageRecord] = field(default_factory=list)
    used: dict[str, str] = field(default_factory=dict)

    def finish(self, policy: Policy, axis: str | None, angle: float, goal: np.ndarray,
               steps: int, attempt: int) -> None:
        """Record a stage that just ended: its error to its own goal, read now."""
        err = float(angle_between(self.env.cube_pose()[3:], goal))
        self.used[policy.name] = policy.sha256
        self.records.append(StageRecord(axis, float(angle), _tuple(goal), policy.name, steps,
                                        bool(err < SUCCESS_THRESHOLD), err, attempt))


class Executor:
    """Runs episode requests with the primitives and end-to-end models it was given.

    Primitives are the models whose task is rotate-x/-y/-z, found by
    ``policy.axis``; end-to-end models are found by their key in ``models``
    (or their task name, e.g. "rotate-xyz").
    """

    def __init__(self, models: dict[str, Policy], max_batch: int = 64,
                 primitives: Mapping[str, str] | None = None) -> None:
        """``primitives`` (axis -> model name), when given, says which models chain which
        axes, and no other model does; else each axis's primitive is found by its task."""
        if max_batch < 1:
            raise ValueError("max_batch must be positive")
        self.models = dict(models)
        self.max_batch = max_batch
        self.primitives: dict[str, Policy] = {}
        for axis, name in (primitives or {}).items():
            policy = self.models.get(name)
            if policy is None or policy.task not in PRIMITIVE_TASKS \
                    or (policy.axis or PRIMITIVE_TASKS[policy.task]) != axis:
                raise ValueError(f"primitive for axis {axis}: {name!r} is not a loaded "
                                 f"rotate-{axis} model")
            self.primitives[axis] = policy
        for name, policy in sorted(self.models.items()):
            if primitives is not None:
                break  # the caller chose; no other model chains an axis
            if policy.task not in PRIMITIVE_TASKS:
                continue
            axis = policy.axis or PRIMITIVE_TASKS[policy.task]
            other = self.primitives.get(axis)
            if other is not None and policy.task not in (name, other.name):
                raise ValueError(f"two primitives for axis {axis}: {other.name!r} and {name!r}; "
                                 f"name the one to use {policy.task!r}")
            if other is None or name == policy.task:
                self.primitives[axis] = policy
        self._free_envs: list[HandRotateEnv] = []
        self._lock = threading.Lock()

    # ------------------------------------------------------------------ public
    def run(self, request: EpisodeRequest) -> EpisodeRecord:
        """One episode (the same as ``run_batch([request])[0]``)."""
        return self.run_batch([request])[0]

    def run_batch(self, requests: list[EpisodeRequest]) -> list[EpisodeRecord]:
        """Many episodes in lockstep, one ``Policy.act`` per policy and step, bitwise as ``run``.

        All requests are validated before any runs, so a bad one costs nothing.
        """
        for req in requests:
            self.check(req)
        out: list[EpisodeRecord] = []
        for i in range(0, len(requests), self.max_batch):
            chunk = requests[i:i + self.max_batch]
            envs = self._take_envs(len(chunk))
            try:
                out += self._drive(envs, chunk)
            finally:
                with self._lock:
                    self._free_envs += envs
        return out

    def check(self, request: EpisodeRequest) -> None:
        """Validate a request against this executor's models (ValueError names the field)."""
        request.validate()
        if request.policy != CHAINED:
            self._end_to_end(request.policy)
            return
        if request.axes is not None:
            missing = sorted({axis_name(v) for v in _axis_vectors(request.axes)}
                             - set(self.primitives))
            if missing:  # an explicit triple names its stages' axes: all must have primitives
                raise ValueError(f"axes: no primitive for axis {', '.join(missing)}; "
                                 f"loaded: {self._loaded()}")
            return
        named = set("xyz") if request.sequence == "auto" else set(request.sequence)
        # Which stages a goal needs is known only once the start pose is: a goal about
        # z alone runs under zxz with just the z primitive. Refuse here only what can
        # never run; _plan refuses a plan whose stage lacks its primitive.
        if not named & set(self.primitives):
            raise ValueError("sequence: no primitive for any of its axes "
                             f"({', '.join(sorted(named))}); loaded: {self._loaded()}")

    @property
    def candidates(self) -> tuple[str, ...]:
        """The proper sequences "auto" prefers: those whose every axis has a primitive."""
        return tuple(s for s in PROPER_SEQUENCES if set(s) <= set(self.primitives))

    def _covered(self, target: np.ndarray, current: np.ndarray, split: bool,
                 skip_below: float = 0.0) -> tuple[str, ...]:
        """Proper sequences whose plan for this goal, stages under ``skip_below`` dropped,
        needs only loaded primitives."""
        return tuple(s for s in PROPER_SEQUENCES
                     if all(st.axis in self.primitives for st in _kept(
                         decompose(target, current, s, split_large=split).stages, skip_below)))

    def _loaded(self) -> str:
        return ", ".join(f"{a} ({p.name})" for a, p in sorted(self.primitives.items())) or "none"

    # ---------------------------------------------------------------- plumbing
    def _end_to_end(self, name: str) -> Policy:
        policy = self.models.get(name)
        if policy is None:
            hits = [p for p in self.models.values() if name in (p.task, p.name)]
            policy = hits[0] if len(hits) == 1 else None
        if policy is None:
            known = sorted(n for n, p in self.models.items() if p.task not in PRIMITIVE_TASKS)
            raise ValueError(f"policy: unknown model {name!r}; 'chained' or one of: "
                             f"{', '.join(known) or '(no end-to-end models loaded)'}")
        return policy

    def _primitive(self, stage: Stage) -> Policy:
        policy = self.primitives.get(stage.axis)
        if policy is None:  # _plan refuses such plans before any step
            raise ValueError(f"axes: no primitive for axis {stage.axis}; loaded: {self._loaded()}")
        return policy

    def _take_envs(self, n: int) -> list[HandRotateEnv]:
        """Envs for one batch, reused across calls; concurrent calls (threads) get their own.

        Reuse is safe: a reset restores everything a trajectory depends on
        (``tests/test_executor.py`` runs a request before and after another).
        """
        with self._lock:
            k = min(n, len(self._free_envs))
            envs = [self._free_envs.pop() for _ in range(k)]
        return envs + [make_env(ENV_TASK) for _ in range(n - k)]

    def _drive(self, envs: list[HandRotateEnv], requests: list[EpisodeRequest]
               ) -> list[EpisodeRecord]:
        """Advance every episode one step per round; batch the actor calls by policy."""
        results: list[EpisodeRecord | None] = [None] * len(requests)
        gens: dict[int, EpisodeGen] = {}
        waiting: dict[int, StepRequest] = {}

        def advance(i: int, action: np.ndarray | None) -> None:
            try:
                waiting[i] = gens[i].send(action) if action is not None else next(gens[i])
            except StopIteration as stop:
                results[i] = stop.value
                waiting.pop(i, None)
                del gens[i]

        for i, (env, req) in enumerate(zip(envs, requests, strict=True)):
            gens[i] = self._episode(env, req)
            advance(i, None)
        while waiting:
            groups: dict[int, list[int]] = {}
            for i in sorted(waiting):
                groups.setdefault(id(waiting[i][0]), []).append(i)
            for idx in groups.values():
                policy = waiting[idx[0]][0]
                actions = policy.act(np.stack([waiting[i][1] for i in idx]),
                                     np.stack([waiting[i][2] for i in idx]))
                for i, action in zip(idx, actions, strict=True):
                    advance(i, action)
        assert all(r is not None for r in results)
        return results  # type: ignore[return-value]

    def _plan(self, target: np.ndarray, current: np.ndarray, req: EpisodeRequest,
              skip_below: float = 0.0) -> tuple[str, list[Stage]]:
        """The stages from ``current`` to ``target``; closed loop skips tiny ones.

        When every stage is under ``skip_below`` the largest still runs: the
        target is not reached yet (or the caller would have stopped).
        """
        candidates = self.candidates
        if req.resolved_sequence == "auto" and not candidates:
            candidates = self._covered(target, current, req.split_large, skip_below)
            if not candidates:
                raise ValueError("sequence: no proper sequence reaches this target with the "
                                 f"loaded primitives ({self._loaded()})")
        dec = decompose(target, current, req.resolved_sequence,
                        axes=None if req.axes is None else _axis_vectors(req.axes),
                        split_large=req.split_large, candidates=candidates)
        # Small stages go first: a re-plan's stage under the tolerance is skipped anyway, so
        # it must not make the plan ask for a primitive (the palm's settling tilt does).
        stages = _kept(dec.stages, skip_below)
        missing = sorted({s.axis for s in stages} - set(self.primitives))
        if missing:
            field_ = "axes" if req.axes is not None else "sequence"
            raise ValueError(f"{field_}: this target needs a stage about {', '.join(missing)}, "
                             f"which has no primitive; loaded: {self._loaded()}")
        return dec.sequence, stages

    def _run_stage(self, run: _Run, policy: Policy, goal: np.ndarray, steps: int,
                   obs: np.ndarray
                   ) -> Generator[StepRequest, np.ndarray, tuple[int, bool, np.ndarray]]:
        """Up to ``steps`` env steps towards ``goal``; returns (steps used, dropped, obs)."""
        env = run.env
        env.set_goal(goal)
        for t in range(steps):
            action = yield policy, obs, env.goal.copy()
            run.trace.action(action)
            obs = env.step(action)[0]["observation"]
            run.trace.observe(env, obs)
            if env.cube_dropped():
                return t + 1, True, obs
        return steps, False, obs

    def _episode(self, env: HandRotateEnv, req: EpisodeRequest) -> EpisodeGen:
        """One episode as a generator: yields step requests, returns its record."""
        obs = env.reset(seed=int(req.seed))[0]["observation"]
        if req.initial is not None:
            env.set_cube_orientation(_quat(req.initial, "initial"))
            obs = env.observation()["observation"]
        start = env.cube_pose()[3:]
        if req.target is not None:
            target = _quat(req.target, "target")
        else:
            target = quat_mul(_quat(req.rotation, "rotation"), start)
            target /= np.linalg.norm(target)
        run = _Run(env, _Trace(req.record))
        run.trace.observe(env, obs)
        dropped = False
        reason: str | None = None
        if req.policy != CHAINED:
            policy = self._end_to_end(req.policy)
            sequence = END_TO_END
            steps, dropped, obs = yield from self._run_stage(run, policy, target,
                                                             req.total_budget, obs)
            run.finish(policy, None, float(angle_between(start, target)), target, steps, 0)
        elif req.mode == "open_loop":
            sequence, stages = self._plan(target, start, req)
            for stage in stages:
                policy = self._primitive(stage)
                goal = np.asarray(stage.goal, np.float64)
                steps, dropped, obs = yield from self._run_stage(run, policy, goal,
                                                                 req.steps_per_stage, obs)
                run.finish(policy, stage.axis, stage.angle, goal, steps, 0)
                if dropped:
                    break
        else:
            sequence, dropped, reason = yield from self._closed_loop(run, req, target, start,
                                                                     obs)
        final = float(angle_between(env.cube_pose()[3:], target))
        return EpisodeRecord(
            success=bool(final < SUCCESS_THRESHOLD and not dropped), angle_error=final,
            steps=sum(r.steps for r in run.records), dropped=bool(dropped), seed=int(req.seed),
            sequence=sequence, target=_tuple(target), initial=_tuple(start),
            stages=run.records, trajectory=run.trace.arrays(), models=run.used, reason=reason)

    def _closed_loop(self, run: _Run, req: EpisodeRequest, target: np.ndarray,
                     start: np.ndarray, obs: np.ndarray
                     ) -> Generator[StepRequest, np.ndarray, tuple[str, bool, str | None]]:
        """Re-plan from the actual orientation after every stage; retry passes on budget.

        Returns (sequence, dropped, reason). The first plan's refusal is a ValueError
        (nothing has run yet); a re-plan that cannot be run ends the episode as a
        failure with a ``reason``: the steps are spent, and in ``run_batch`` the other
        episodes of the batch go on.
        """
        sequence, plan = self._plan(target, start, req, MIN_STAGE_ANGLE)
        budget = req.total_budget
        attempt, in_pass, pass_len = 0, 0, len(plan)
        while plan and budget > 0:
            stage = plan[0]
            policy = self._primitive(stage)
            goal = np.asarray(stage.goal, np.float64)
            steps, dropped, obs = yield from self._run_stage(
                run, policy, goal, min(req.steps_per_stage, budget), obs)
            run.finish(policy, stage.axis, stage.angle, goal, steps, attempt)
            budget -= steps
            if dropped:
                return sequence, True, None
            current = run.env.cube_pose()[3:]
            if angle_between(current, target) < SUCCESS_THRESHOLD:
                break
            in_pass += 1
            try:
                _, plan = self._plan(target, current, req, MIN_STAGE_ANGLE)
            except ValueError as exc:
                return sequence, False, f"re-plan after stage {len(run.records)}: {exc}"
            if in_pass >= pass_len:
                attempt += 1
                if attempt >= MAX_ATTEMPTS:
                    break
                in_pass, pass_len = 0, len(plan)
        return sequence, False, None


__all__ = ["EpisodeRecord", "EpisodeRequest", "Executor", "StageRecord"]
