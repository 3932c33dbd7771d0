"""One episode of each kind, as a generator the driver steps: end-to-end, open loop, converge.

An episode is reset with its request's seed, so a request names its episode completely
and the same request gives the same record bit for bit. Its start pose is the *settled*
cube quaternion after the reset (and after ``set_cube_orientation(initial)`` when
given): the palm tilts the cube by 0.10-0.15 rad while it settles, so decomposing from
the requested pose instead would bake that error into every stage goal.

- ``open_loop`` is the paper's method: every stage gets its whole budget
  (``steps_per_stage``) and success is read at its end, the cube carried over and the
  goal switched with ``env.set_goal``.
- ``converge`` is the closed loop (the paper's future work, "iteratively decompose"):
  after every stage the *remaining* rotation, from the cube's actual orientation to the
  final target, is planned again (see ``trainer.chain.planner`` for what a re-plan
  drops and refuses); stages end once their goal holds, re-plans pick the sequence the
  primitives do best, and the budget goes to corrections until the target holds (see
  ``converge``). A re-plan that needs a primitive that is not loaded ends the episode
  as a failure with a ``reason``: its steps are spent, never an error after work.
- ``end_to_end``: a multi-axis model runs as one stage aimed at the final target.

``converge`` and end-to-end get ``total_budget`` steps (``CHAIN_LENGTH`` stage budgets,
a full chain's, unless the request says otherwise), so the comparison with the open
loop chain is fair. A drop (``env.cube_dropped()``) ends the episode as a failure and
is recorded: upstream never checks, so a cube on the floor at the right orientation
would otherwise count as a success.

Every mode is read the one way ``trainer.readout`` says: success is the cube within the
bar of the final target, not dropped, for each of the episode's last ``HOLD_STEPS``
steps. ``converge`` and end-to-end stop as soon as the target has held
that long (``Run.stop_when_held``); open loop runs its fixed stages and is read at their
end. The record also keeps the paper's read-out (``paper_success``: the angle alone at
the last step), labelled as such.

What decides and what is read apart: the controller (the planner's choices, a stage's
hold and stall checks, the re-plans, which moves failed) sees the cube as the policy does,
through the observation (``sensed``: under ``obs_cube_quat_std`` a noisy estimate, as a
real hand's tracker gives; nominally MuJoCo's own quaternion bit for bit). The read-out,
the drop check and the stage records read the true pose: they are the measurement, not
part of the controller.
"""

from __future__ import annotations

from collections.abc import Callable, Generator, Sequence
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

import numpy as np

from trainer.chain.driver import EpisodeGen, StepRequest
from trainer.chain.planner import Planner
from trainer.chain.request import (
    AUTO_TILTED,
    CHAINED,
    END_TO_END,
    MODES,
    EpisodeRecord,
    EpisodeRequest,
    StageRecord,
    unit_quaternion,
)
from trainer.chain.rules import DEFAULT_RULES, ChainRules
from trainer.chain.stage_table import angle_bin
from trainer.hand.constants import ACTION_DIM, CUBE_QUAT
from trainer.readout import READOUT, HoldCounter
from trainer.rotation.decompose import Stage
from trainer.rotation.quaternion import SUCCESS_THRESHOLD, angle_between, as_tuple, quat_mul

if TYPE_CHECKING:
    from trainer.hand.env import HandRotateEnv
    from trainer.policy import Policy

AT_TARGET = 1e-6
"""A stage goal this close (rad) to the final target is aimed at the target itself."""

Outcome = tuple[str, bool, "str | None"]
"""How an episode kind ended: (sequence, dropped, reason)."""
Steps = Generator[StepRequest, np.ndarray, Outcome]


def sensed(obs: np.ndarray) -> np.ndarray:
    """The cube's orientation as the controller sees it: the observation's quaternion (its
    noise included), never the simulator's true pose, which a real hand does not have."""
    return obs[CUBE_QUAT].copy()


class Trace:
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
            out["action"] = np.array(self.act).reshape(-1, ACTION_DIM)
            out["observation"] = np.array(self.obs).reshape(len(self.obs), -1)
        return out


@dataclass
class Run:
    """One episode's env, its final target and what it has recorded so far."""

    env: HandRotateEnv
    trace: Trace
    target: np.ndarray
    stop_when_held: bool = True
    """End the episode once the target has held ``HOLD_STEPS`` (every mode but open loop)."""
    hold: HoldCounter = field(default_factory=HoldCounter)
    """Steps in a row, up to now, within the bar of the final target: the read-out."""
    records: list[StageRecord] = field(default_factory=list)
    used: dict[str, str] = field(default_factory=dict)
    tilted: Policy | str = AUTO_TILTED
    """The request's ``tilted_stages``, resolved: "auto", "plain" or the model to run them."""
    rules: ChainRules = DEFAULT_RULES
    """The request's ``rules``, resolved: hold steps, the stall cut, how tables are read."""
    failed: set[tuple[str, str, int]] = field(default_factory=set)
    """(axis, model, signed-angle bin) of the moves that failed since the last success: a
    ``converge`` episode's next plan keeps off them unless the rules' ``retry_failed``
    says otherwise."""
    keeps_off_failed: bool = False
    """Whether this mode's plans keep off ``failed`` (``converge``; the paper's open loop
    runs its plan as it comes)."""

    @property
    def done(self) -> bool:
        """The target has held long enough and this mode stops there."""
        return self.stop_when_held and self.hold.held

    stage_held: bool = False
    """Whether the last ``stage`` with ``hold`` ended because its goal held."""
    sent: np.ndarray | None = None
    """The last action sent to the hand (after ``rules.action_smoothing``); None before the
    episode's first."""

    def filtered(self, action: np.ndarray) -> np.ndarray:
        """``action`` as sent to the hand: the rules' low-pass filter over what was sent
        before (none at 0, so the policy's action passes untouched)."""
        share = self.rules.action_smoothing
        if share > 0.0 and self.sent is not None:
            action = share * self.sent + (1.0 - share) * np.asarray(action, np.float64)
        self.sent = np.asarray(action, np.float64)
        return action

    def stage(self, policy: Policy, goal: np.ndarray, steps: int, obs: np.ndarray,
              hold: int | None = None, final: bool | None = None
              ) -> Generator[StepRequest, np.ndarray, tuple[int, bool, np.ndarray]]:
        """Up to ``steps`` env steps towards ``goal``; returns (steps used, dropped, obs).

        Every step updates the read-out (``hold``, against the final target); the stage,
        and with it the episode, ends once that has held where the mode stops there
        (``done``). With ``hold`` (``converge``), a stage towards an intermediate goal also
        ends once the cube has been within the success bar of ``goal`` for ``hold``
        consecutive steps; any converging stage ends once it has stalled: run the rules'
        ``stall_min_steps`` and not come ``stall_gain`` closer than its best in the last
        ``stall_window``. The rest of its steps go to later stages. ``final`` says whether
        ``goal`` is the final target (None: it is when it is within ``AT_TARGET`` of it).
        """
        env = self.env
        env.set_goal(goal)
        at_target = (float(angle_between(goal, self.target)) < AT_TARGET if final is None
                     else final)
        self.stage_held = False
        rules = self.rules
        held, best, best_at = 0, np.inf, 0
        for t in range(steps):
            action = self.filtered((yield policy, obs, env.goal.copy()))
            self.trace.action(action)
            obs = env.step(action)[0]["observation"]
            self.trace.observe(env, obs)
            if env.cube_dropped():
                return t + 1, True, obs
            self.hold.observe(float(angle_between(env.cube_pose()[3:], self.target)))
            if self.done:
                return t + 1, False, obs
            if hold is not None:
                err = float(angle_between(sensed(obs), goal))
                held = held + 1 if err < SUCCESS_THRESHOLD else 0
                if held >= hold and not at_target:
                    self.stage_held = True
                    return t + 1, False, obs
                if err < best - rules.stall_gain:
                    best, best_at = err, t
                if t + 1 >= rules.stall_min_steps and t - best_at >= rules.stall_window:
                    return t + 1, False, obs
        return steps, False, obs

    def planned_stage(self, planner: Planner, stage: Stage, steps: int, obs: np.ndarray,
                      attempt: int, hold: int | None = None, final: bool = False,
                      move: str = "whole", part: int = 0
                      ) -> Generator[StepRequest, np.ndarray, tuple[int, bool, np.ndarray]]:
        """One planned stage on the primitive the planner picks for the cube's pose, for
        whether a stage ran before it (a hand-over) and for whether it is the plan's last
        move (``final``: the one that must hold the target), recorded as turn ``part`` of
        its ``move``."""
        policy = planner.primitive(stage, sensed(obs), self.tilted,
                                   handover=bool(self.records), rules=self.rules,
                                   failed=self.avoid, final=final)
        goal = np.asarray(stage.goal, np.float64)
        used, dropped, obs = yield from self.stage(policy, goal, steps, obs, hold)
        self.finish(policy, stage.axis, stage.angle, goal, used, attempt, move, part)
        if angle_between(sensed(obs), goal) < SUCCESS_THRESHOLD:  # as the controller saw it
            self.failed.clear()
        else:
            self.failed.add((stage.axis, policy.name, angle_bin(stage.angle)))
        return used, dropped, obs

    @property
    def avoid(self) -> frozenset[tuple[str, str, int]]:
        """The cells the next plan keeps off (none where the rules allow a retry)."""
        if self.rules.retry_failed or not self.keeps_off_failed:
            return frozenset()
        return frozenset(self.failed)

    def finish(self, policy: Policy, axis: str | None, angle: float, goal: np.ndarray,
               steps: int, attempt: int, move: str = "whole", part: int = 0) -> None:
        """Record a stage that just ended: its error to its own goal, read now."""
        err = float(angle_between(self.env.cube_pose()[3:], goal))
        self.used[policy.name] = policy.sha256
        self.records.append(StageRecord(axis, float(angle), as_tuple(goal), policy.name, steps,
                                        bool(err < SUCCESS_THRESHOLD), err, attempt, move,
                                        part))


def end_to_end(run: Run, policy: Policy, target: np.ndarray, start: np.ndarray,
               budget: int, obs: np.ndarray) -> Steps:
    """The whole budget as one stage aimed at the target."""
    steps, dropped, obs = yield from run.stage(policy, target, budget, obs)
    run.finish(policy, None, float(angle_between(start, target)), target, steps, 0)
    return END_TO_END, dropped, None


def open_loop(run: Run, planner: Planner, req: EpisodeRequest, target: np.ndarray,
              start: np.ndarray, obs: np.ndarray) -> Steps:
    """The plan from the settled start, every stage its whole ``steps_per_stage``."""
    sequence, stages = planner.plan(target, sensed(obs), req, tilted=run.tilted)
    for k, stage in enumerate(stages):
        _, dropped, obs = yield from run.planned_stage(planner, stage, req.steps_per_stage, obs,
                                                       0, final=k + 1 == len(stages))
        if dropped:
            return sequence, True, None
    return sequence, False, None


def converge(run: Run, planner: Planner, req: EpisodeRequest, target: np.ndarray,
             start: np.ndarray, obs: np.ndarray) -> Steps:
    """The closed loop: re-plan from the actual orientation after every stage, spending the
    budget where the measurements say it pays, until the target holds.

    The first plan is the request's (its sequence, so table rows stay per sequence; its
    refusal is a RequestError, as nothing has run yet); then:

    - a stage ends as soon as its goal has held for the rules' ``stage_hold_steps``, or
      once it has stalled (``stall_window``), so what a quick or a stuck stage leaves of
      its ``steps_per_stage`` goes to later stages;
    - every stage runs as the likeliest of its moves (``planner.moves``: whole, in halves,
      the other way round, or out and back, scored from the models' stage tables), each
      move with its own ``steps_per_stage``, and the re-plan comes after all of them;
    - after every stage the rest is re-planned with the sequence the tables predict
      likeliest from where the cube is (``planner.measured_rule``, over every sequence of
      the loaded primitives), though the route it is on stays unless another is likelier
      by the rules' ``route_margin``. A re-plan's leading stages under the success bar
      wait while a larger one follows (the large stage moves the cube more than they
      would correct it; open loop, which never corrects, beat a loop that corrected at
      once), so small residuals are corrected at the end, in short stages (under
      ``min_stage_angle`` dropped);
    - there are no passes: stages run while budget is left, and the episode ends once
      the target has held for the read-out's ``HOLD_STEPS``. A plan's last move is aimed
      at the target itself (a correction's own goal is off it by the stages too small to
      run, and within the bar of that goal a correction "succeeded" over and over while
      the target stayed 0.1-0.2 rad away: dev set, 2026-12-22) and runs on until then;
      a stage that ends with the cube within the success bar of the target (or a re-plan
      with nothing left above ``min_stage_angle``) is followed by
      its model holding the target, not by corrections: one that drifts out of the bar
      while holding is re-planned as before.
    """
    rules = run.rules
    run.keeps_off_failed = True
    sequence, plan = planner.plan(target, sensed(obs), req, rules.min_stage_angle,
                                  tilted=run.tilted, calibrate=True)
    replan = req if req.axes is not None else replace(req, sequence="auto")
    route = sequence  # the sequence being followed: a re-plan keeps it unless clearly worse
    budget = req.total_budget
    attempt = 0
    last_move: Stage | None = None
    hold = False
    while budget > 0:
        if not plan:
            if last_move is None:
                break  # nothing to turn and nothing ran: the start is the target
            hold = True  # within min_stage_angle of the target, not yet held: hold it
        if hold:
            # the last stage's model, aimed at the target itself, until the target has
            # held (the episode ends), the stage stalls or its steps are spent
            if last_move is None:
                break
            moves: Sequence[Stage] = [replace(last_move, angle=0.0, goal=as_tuple(target))]
            kind = "hold"
        else:
            _, kind, moves = planner.best_moves(plan[0], sensed(obs),
                                                bool(run.records), run.tilted, rules,
                                                run.avoid, final=len(plan) == 1)
        for i, move in enumerate(moves):
            if budget <= 0:
                break
            final = hold or (len(plan) == 1 and i == len(moves) - 1)
            if final and not hold:
                # the plan's last move: aimed at the target itself, it runs until the target
                # has held (or it stalls), not 3 steps within the bar of a goal that is
                # itself off the target by the stages too small to run
                move = replace(move, goal=as_tuple(target))
            steps, dropped, obs = yield from run.planned_stage(
                planner, move, min(req.steps_per_stage, budget), obs, attempt,
                rules.stage_hold_steps, final=final, move=kind, part=i)
            budget -= steps
            last_move = move
            if dropped:
                return sequence, True, None
            if run.done:
                return sequence, False, None
        current = sensed(obs)
        attempt += 1
        hold = bool(angle_between(current, target) < SUCCESS_THRESHOLD)
        if hold:
            continue  # within the bar at a stage's end: hold there rather than correct
        rule = planner.measured_rule(run.tilted, True, rules, incumbent=route,
                                     split=req.split_large, failed=run.avoid)
        try:
            route, plan = planner.plan(target, current, replan, rules.min_stage_angle,
                                       rule=rule, tilted=run.tilted, handover=True)
        except ValueError as exc:
            return sequence, False, f"re-plan after stage {len(run.records)}: {exc}"
        while len(plan) > 1 and abs(plan[0].angle) < SUCCESS_THRESHOLD:
            plan.pop(0)  # a correction under the bar waits: the next large stage moves it anyway
    return sequence, False, None


ChainMode = Callable[["Run", Planner, EpisodeRequest, np.ndarray, np.ndarray, np.ndarray], Steps]
CHAIN_MODES: dict[str, ChainMode] = {
    "open_loop": open_loop,
    "converge": converge,
}
"""The chained episode of each ``mode``: the one registry the request's ``MODES`` must
match (checked below, at import), so a mode cannot be requested without a generator, nor
fall through to another mode's."""
if set(CHAIN_MODES) != set(MODES):
    raise ImportError(f"trainer.chain.request.MODES {sorted(MODES)} and the episode "
                      f"generators {sorted(CHAIN_MODES)} differ")
STOPS_WHEN_HELD = {"open_loop": False, "converge": True}
"""Whether a mode ends its episode once the target has held (open loop runs its fixed
stages, the paper's method, and is read at their end); end to end always does."""


def begin(env: HandRotateEnv, req: EpisodeRequest) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``env`` reset for ``req``: the first observation, the cube's start orientation (the
    seeded settled reset's, or the request's ``initial``) and the target (the request's
    ``target``, else its ``rotation`` applied to the start)."""
    obs = env.reset(seed=int(req.seed))[0]["observation"]
    if req.initial is not None:
        env.set_cube_orientation(unit_quaternion(req.initial, "initial"))
        obs = env.observation()["observation"]
    start = env.cube_pose()[3:]
    if req.target is not None:
        target = unit_quaternion(req.target, "target")
    else:
        target = quat_mul(unit_quaternion(req.rotation, "rotation"), start)
        target /= np.linalg.norm(target)
    return obs, start, target


def episode(env: HandRotateEnv, req: EpisodeRequest, planner: Planner,
            model: Policy | None = None, tilted: Policy | str = AUTO_TILTED) -> EpisodeGen:
    """One episode as a generator: yields step requests, returns its record.

    ``model`` is the end-to-end policy of a request whose ``policy`` is not "chained";
    ``tilted`` its ``tilted_stages`` resolved (the model it names, or the word).
    """
    obs, start, target = begin(env, req)
    if req.policy == CHAINED:
        mode = CHAIN_MODES[req.mode]  # validated: a KeyError here is a bug, not a request
        stops = STOPS_WHEN_HELD[req.mode]
    else:
        stops = True
    run = Run(env, Trace(req.record), target, stop_when_held=stops, tilted=tilted,
              rules=req.chain_rules)
    run.trace.observe(env, obs)
    if req.policy != CHAINED:
        if model is None:
            raise ValueError(f"episode: no end-to-end model given for policy {req.policy!r}")
        outcome = yield from end_to_end(run, model, target, start, req.total_budget, obs)
    else:
        outcome = yield from mode(run, planner, req, target, start, obs)
    sequence, dropped, reason = outcome
    final = float(angle_between(env.cube_pose()[3:], target))
    return EpisodeRecord(
        success=bool(run.hold.held and not dropped), angle_error=final,
        steps=sum(r.steps for r in run.records), dropped=bool(dropped), seed=int(req.seed),
        sequence=sequence, target=as_tuple(target), initial=as_tuple(start),
        stages=run.records, trajectory=run.trace.arrays(), models=run.used, reason=reason,
        readout=READOUT, held_steps=int(run.hold.run),
        paper_success=bool(final < SUCCESS_THRESHOLD))
