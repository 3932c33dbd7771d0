"""The executor's pieces on their own: the planner with some primitives missing, and the
lockstep driver; no MuJoCo, no torch (policies here are stand-ins with the same fields)."""

from __future__ import annotations

import subprocess
import sys
from dataclasses import dataclass, field

import numpy as np
import pytest

from trainer.chain.driver import drive
from trainer.chain.planner import (
    MIN_STAGE_ANGLE,
    OUT_AND_BACK,
    OUT_AND_BACK_BELOW,
    THE_OTHER_WAY,
    UNMEASURED_SUCCESS,
    LikeliestRule,
    Planner,
    halves_pay,
    kept,
    select_handover,
    select_primitives,
    select_tilted,
    success_by_angle,
)
from trainer.chain.request import EpisodeRecord, EpisodeRequest
from trainer.rotation.decompose import PROPER_SEQUENCES, decompose
from trainer.rotation.quaternion import quat_from_axis_angle, quat_mul
from trainer.rotation.validation import RequestError

IDENTITY = np.array([1.0, 0.0, 0.0, 0.0])
YAW = quat_from_axis_angle("z", 0.6)
TILT = quat_from_axis_angle("x", 0.8)


@dataclass(eq=False)
class Stub:
    """What the planner and driver read of a policy; ``act`` logs its batch sizes."""

    name: str
    task: str
    axis: str | None = None
    sha256: str = "0" * 64
    manifest: dict = field(default_factory=dict)
    calls: list[int] = field(default_factory=list)

    def act(self, observation: np.ndarray, desired_goal: np.ndarray) -> np.ndarray:
        self.calls.append(len(observation))
        return observation[:, :1] + 1.0


def planner(*axes: str) -> Planner:
    models = {f"rotate-{a}": Stub(f"rotate-{a}", f"rotate-{a}", a) for a in axes}
    return Planner(select_primitives(models))


def test_the_rotation_core_and_the_planner_load_no_simulator_no_torch():
    light = ("trainer.rotation.decompose", "trainer.rotation.validation",
             "trainer.hand.constants", "trainer.chain.request", "trainer.chain.planner")
    code = (f"import sys, {', '.join(light)}; "
            "print([m for m in ('mujoco', 'torch', 'gymnasium') if m in sys.modules])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout
    assert out.strip() == "[]"


def test_primitives_are_found_by_task_and_a_choice_is_honoured():
    models = {"rotate-z": Stub("rotate-z", "rotate-z", "z"),
              "rotate-z-v2": Stub("rotate-z-v2", "rotate-z", "z"),
              "rotate-xyz": Stub("rotate-xyz", "rotate-xyz")}
    assert select_primitives(models)["z"].name == "rotate-z"  # the one named after its task
    assert select_primitives(models, {"z": "rotate-z-v2"})["z"].name == "rotate-z-v2"
    with pytest.raises(ValueError, match="not a loaded rotate-x model"):
        select_primitives(models, {"x": "rotate-z"})
    del models["rotate-z"]
    models["rotate-z-v3"] = Stub("rotate-z-v3", "rotate-z", "z")
    with pytest.raises(ValueError, match="two primitives for axis z"):
        select_primitives(models)


def test_candidates_are_the_sequences_every_axis_of_which_has_a_primitive():
    assert planner("z").candidates == ()
    assert planner("x", "z").candidates == ("zxz", "xzx")
    assert planner("x", "y", "z").candidates == ("zxz", "zyz", "xyx", "xzx", "yxy", "yzy")


def test_with_one_primitive_auto_takes_a_sequence_this_goal_needs_nothing_else_for():
    only_z = planner("z")
    req = EpisodeRequest(target=YAW)
    assert only_z.covered(YAW, IDENTITY, False) == ("zxz", "zyz", "xzx", "yzy")  # z alone
    sequence, stages = only_z.plan(YAW, IDENTITY, req)
    assert sequence == "zxz" and [s.axis for s in stages] == ["z"]
    assert stages[0].angle == pytest.approx(0.6)
    assert only_z.primitive(stages[0]).name == "rotate-z"


@pytest.mark.parametrize(("sequence", "field", "words"), [
    ("zxz", "sequence", "sequence: this target needs a stage about x"),
    ("auto", "sequence", "sequence: no proper sequence reaches this target"),
])
def test_a_plan_that_needs_a_missing_primitive_is_refused_naming_the_field(sequence, field, words):
    with pytest.raises(RequestError, match=words) as info:
        planner("z").plan(quat_mul(YAW, TILT), IDENTITY, EpisodeRequest(target=YAW,
                                                                         sequence=sequence))
    assert info.value.field == field and "z (rotate-z)" in str(info.value)


def test_on_axes_keeps_auto_to_the_sequences_about_those_axes():
    x_turn = quat_from_axis_angle("x", 1.2)
    req = EpisodeRequest(target=x_turn)
    every = planner("x", "y", "z")
    sequence, stages = every.plan(x_turn, IDENTITY, req)
    assert [s.axis for s in stages] == ["x"]  # one stage: fewest wins when every axis may run
    sequence, stages = every.plan(x_turn, IDENTITY, req, on_axes=frozenset("yz"))
    assert sequence in ("zyz", "yzy") and {s.axis for s in stages} <= {"y", "z"}
    assert len(stages) == 3  # the same turn by way of y and z
    # with too few primitives loaded, what covers the goal is kept to the axes too
    only_z = planner("z")
    assert only_z.plan(YAW, IDENTITY, req, on_axes=frozenset("yz"))[0] == "zyz"
    with pytest.raises(RequestError, match="no proper sequence about y, z reaches") as info:
        planner("x", "z").plan(x_turn, IDENTITY, req, on_axes=frozenset("yz"))
    assert info.value.field == "sequence"


def test_check_refuses_only_what_no_start_pose_could_run():
    only_z = planner("z")
    only_z.check(EpisodeRequest(target=TILT, sequence="zxz"))  # a yaw goal would run
    with pytest.raises(RequestError, match="no primitive for any of its axes") as info:
        only_z.check(EpisodeRequest(target=TILT, sequence="xyx"))
    assert info.value.field == "sequence"
    with pytest.raises(RequestError, match="axes: no primitive for axis x") as info:
        only_z.check(EpisodeRequest(target=TILT, axes=("z", "x", "z")))
    assert info.value.field == "axes"


def test_a_re_plan_drops_small_stages_before_it_asks_for_primitives():
    """The palm's settling tilts the cube by a few hundredths: a re-plan must not need x."""
    only_z = planner("z")
    target = quat_mul(YAW, TILT)
    current = quat_from_axis_angle("x", 0.82)  # 0.02 rad of tilt left, 0.6 of yaw
    req = EpisodeRequest(target=target, mode="closed_loop")
    with pytest.raises(RequestError):
        only_z.plan(target, current, req)  # every stage counts: the tilt needs x
    _, stages = only_z.plan(target, current, req, MIN_STAGE_ANGLE)
    assert [s.axis for s in stages] == ["z"] and abs(stages[0].angle) > 0.5


def test_kept_keeps_the_largest_stage_when_every_one_is_small():
    stages = planner("x", "y", "z").plan(quat_from_axis_angle("y", 0.03), IDENTITY,
                                         EpisodeRequest(target=YAW, sequence="zyz"))[1]
    assert [s.axis for s in kept(stages, MIN_STAGE_ANGLE)] == ["y"]
    assert kept([], MIN_STAGE_ANGLE) == []


def _episode(policy: Stub, steps: int, tag: float):
    """A stand-in episode: ``steps`` actions from ``policy``, the last one its record."""
    action = None
    for _ in range(steps):
        action = yield policy, np.array([tag]), np.zeros(7)
    return EpisodeRecord(success=True, angle_error=float(action[0]), steps=steps,
                         dropped=False, seed=0, sequence="zxz", target=(1.0, 0.0, 0.0, 0.0),
                         initial=(1.0, 0.0, 0.0, 0.0))


def test_the_driver_batches_each_step_by_policy_and_keeps_the_order():
    a, b = Stub("a", "rotate-x", "x"), Stub("b", "rotate-z", "z")
    records = drive([_episode(a, 3, 10.0), _episode(b, 1, 20.0), _episode(a, 2, 30.0)])
    assert [r.steps for r in records] == [3, 1, 2]
    assert [r.angle_error for r in records] == [11.0, 21.0, 31.0]  # each got its own action
    assert a.calls == [2, 2, 1] and b.calls == [1]  # one call per policy and step


def _measured(axis: str, rates: tuple[float, float, float, float], sha: str = "0" * 64) -> Stub:
    """A primitive whose manifest holds a binned held-out evaluation of its own weights."""
    edges = np.linspace(0.0, np.pi, 5).round(4)
    bins = [{"goal_angle": [float(lo), float(hi)], "episodes": 50, "success_rate": r}
            for lo, hi, r in zip(edges[:-1], edges[1:], rates, strict=True)]
    task = f"rotate-{axis}"
    return Stub(task, task, axis, manifest={"evaluations": {task: {"sha256": sha, "bins": bins}}})


def test_success_by_angle_reads_only_an_evaluation_of_these_weights():
    stub = _measured("x", (0.9, 0.8, 0.7, 0.6))
    assert [r for *_, r in success_by_angle(stub)] == [0.9, 0.8, 0.7, 0.6]
    stale = _measured("x", (0.9, 0.8, 0.7, 0.6), sha="1" * 64)
    assert success_by_angle(stale) == []


def test_the_likeliest_rule_picks_the_plan_with_the_best_product_of_measured_success():
    # x is reliable only over small angles, z over all: the rule must weigh each stage's
    # own angle, which fewest-stages never looks at.
    prims = {"x": _measured("x", (0.95, 0.6, 0.2, 0.05)), "z": _measured("z", (0.9,) * 4)}
    rule = LikeliestRule(prims)
    rates = {"x": (0.95, 0.6, 0.2, 0.05), "z": (0.9,) * 4}

    def score(seq: str, target: np.ndarray) -> float:
        out = 1.0
        for st in decompose(target, IDENTITY, seq).stages:
            a = abs(st.angle)
            if a >= MIN_STAGE_ANGLE:
                out *= rates[st.axis][min(3, int(a // (np.pi / 4)))]
        return out

    rng = np.random.default_rng(4)
    candidates = ("zxz", "xzx")
    for _ in range(20):
        q = rng.normal(size=4)
        target = q / np.linalg.norm(q)
        chosen = rule(target, IDENTITY, candidates)
        assert score(chosen, target) == pytest.approx(max(score(s, target) for s in candidates))


def test_the_likeliest_rule_takes_no_detour_through_better_measured_primitives():
    """What is left after a stage is often one x turn plus a small correction. Scored by
    measured success alone, a z-y-z detour (two extra quarter turns through a y and z that
    measure better than x) would win and overrun the budget: the count of stages over the
    success bar comes first, small corrections do not count."""
    prims = {"x": _measured("x", (0.9,) * 4), "y": _measured("y", (1.0,) * 4),
             "z": _measured("z", (1.0,) * 4)}
    rule = LikeliestRule(prims)
    for residual in (0.0, 0.07):
        target = quat_mul(quat_from_axis_angle("x", 1.0), quat_from_axis_angle("z", residual))
        chosen = rule(target, IDENTITY, PROPER_SEQUENCES)
        large = [s for s in decompose(target, IDENTITY, chosen).stages if abs(s.angle) >= 0.1]
        assert [s.axis for s in large] == ["x"], (residual, chosen)


def test_a_re_plan_keeps_its_route_unless_another_is_clearly_likelier():
    target = quat_mul(quat_from_axis_angle("z", 0.7),
                      quat_mul(quat_from_axis_angle("y", 1.2), quat_from_axis_angle("z", -0.9)))
    for seq in ("zyz", "zxz"):  # three large stages either way: the score decides
        assert len([s for s in decompose(target, IDENTITY, seq).stages if abs(s.angle) >= 0.1]
                   ) == 3
    close = LikeliestRule({"x": _measured("x", (0.96,) * 4), "y": _measured("y", (0.94,) * 4),
                            "z": _measured("z", (1.0,) * 4)})
    assert close(target, IDENTITY, ("zyz", "zxz")) == "zxz"  # x measures 0.02 better
    assert close.keeping("zyz")(target, IDENTITY, ("zyz", "zxz")) == "zyz"  # within the noise
    assert close.keeping("zxz")(target, IDENTITY, ("zyz", "zxz")) == "zxz"
    clear = LikeliestRule({"x": _measured("x", (0.96,) * 4), "y": _measured("y", (0.85,) * 4),
                            "z": _measured("z", (1.0,) * 4)})
    assert clear.keeping("zyz")(target, IDENTITY, ("zyz", "zxz")) == "zxz"  # 0.11 better
    # fewer large stages win whatever the route: a pure x turn leaves z-y-z
    x_turn = quat_from_axis_angle("x", 1.2)
    assert close.keeping("zyz")(x_turn, IDENTITY, ("zyz", "zxz")) == "zxz"


def test_unmeasured_primitives_make_the_likeliest_rule_prefer_fewer_stages():
    prims = {a: Stub(f"rotate-{a}", f"rotate-{a}", a) for a in "xyz"}
    rule = LikeliestRule(prims)
    target = quat_mul(quat_from_axis_angle("x", 0.7), quat_from_axis_angle("z", 0.9))
    chosen = rule(target, IDENTITY, PROPER_SEQUENCES)
    n = len([s for s in decompose(target, IDENTITY, chosen).stages if abs(s.angle) >= 0.05])
    assert n == 2 and UNMEASURED_SUCCESS < 1.0  # x-z-x does it in two, a-b-a others in three


def test_a_turn_is_halved_only_where_two_half_turns_are_measured_likelier():
    # the plain rotate-z's shape: sure up to a quarter turn, 91% beyond
    z = _measured("z", (1.0, 1.0, 0.91, 0.91))
    assert [a for a in (0.6, 1.2, 1.5, 1.7, 2.4, 2.9, -2.9, np.pi) if halves_pay(z, a)] == [
        1.7, 2.4, 2.9, -2.9, np.pi]
    # rotate-y's shape: 0.98 squared is no surer than 0.94 by more than the bins' noise
    assert not any(halves_pay(_measured("y", (0.98, 0.98, 0.95, 0.94)), a)
                   for a in np.linspace(0.1, np.pi, 12))
    stale = _measured("z", (1.0, 1.0, 0.91, 0.91), sha="1" * 64)  # of other weights
    e2e = Stub("rotate-xyz", "rotate-xyz", None, manifest=z.manifest)  # bins of any goal
    assert not halves_pay(stale, 2.9) and not halves_pay(e2e, 2.9)
    assert not halves_pay(Stub("rotate-z", "rotate-z", "z"), 2.9)  # unmeasured


def test_a_halved_stage_is_two_moves_the_second_to_the_stage_s_own_goal():
    prims = {"z": _measured("z", (1.0, 1.0, 0.91, 0.91)), "x": _measured("x", (0.9,) * 4)}
    p = Planner(prims)
    start = quat_from_axis_angle("x", 0.05)  # settled slightly off flat
    z_turn = decompose(quat_mul(quat_from_axis_angle("z", 2.8), start), start, "zxz").stages
    assert [s.axis for s in z_turn] == ["z"]
    first, second = p.moves(z_turn[0], start)
    assert first.axis == second.axis == "z"
    assert first.angle == pytest.approx(1.4) and second.angle == pytest.approx(1.4)
    assert np.allclose(first.goal, quat_mul(quat_from_axis_angle("z", 1.4), start))
    assert second.goal == z_turn[0].goal  # wherever the first half ended
    assert p.moves(first, start) == (first,)  # 1.4 rad: one turn is sure already
    x_turn = decompose(quat_mul(quat_from_axis_angle("x", 2.8), start), start, "xzx").stages
    assert p.moves(x_turn[0], start) == (x_turn[0],)  # a flat table never halves


def test_a_small_correction_after_a_miss_runs_out_and_back_to_the_stage_s_own_goal():
    p = Planner({"z": _measured("z", (1.0, 1.0, 0.91, 0.91))})
    start = quat_mul(quat_from_axis_angle("z", 1.3), quat_from_axis_angle("x", 0.05))
    stage = decompose(quat_mul(quat_from_axis_angle("z", -0.12), start), start, "zxz").stages[0]
    assert stage.axis == "z" and stage.angle == pytest.approx(-0.12)
    assert p.moves(stage, start) == (stage,)  # no miss before it: the turn itself
    out, back = p.moves(stage, start, missed=True)
    assert out.axis == back.axis == "z"
    assert out.angle == pytest.approx(-0.12 - OUT_AND_BACK) and back.angle == OUT_AND_BACK
    assert np.allclose(out.goal, quat_mul(quat_from_axis_angle("z", -0.12 - OUT_AND_BACK), start))
    assert back.goal == stage.goal  # back to where the correction aimed, wherever out ended
    # only small corrections: a larger turn is one the primitive makes
    for angle in (0.05, OUT_AND_BACK_BELOW + 0.01, 1.0):
        turn = decompose(quat_mul(quat_from_axis_angle("z", angle), start), start, "zxz").stages
        assert p.moves(turn[0], start, missed=True) == (turn[0],)


def test_a_large_negative_y_turn_runs_the_other_way_round_in_two_positive_turns():
    p = Planner({"y": _measured("y", (0.98, 0.98, 0.95, 0.94)),
                 "z": _measured("z", (1.0, 1.0, 0.91, 0.91))})
    start = quat_mul(quat_from_axis_angle("z", 0.9), quat_from_axis_angle("x", 0.05))
    beyond = THE_OTHER_WAY["y"]

    def y_turn(angle):
        stages = decompose(quat_mul(quat_from_axis_angle("y", angle), start), start,
                           "yzy").stages
        assert [s.axis for s in stages] == ["y"] and stages[0].angle == pytest.approx(angle)
        return stages[0]

    turn = y_turn(-3.0)
    first, second = p.moves(turn, start)
    assert first.axis == second.axis == "y"
    assert first.angle == pytest.approx(np.pi - 1.5) and second.angle == first.angle
    assert np.allclose(first.goal, quat_mul(quat_from_axis_angle("y", np.pi - 1.5), start))
    assert second.goal == turn.goal  # the same goal, reached the other way round
    # only negative turns beyond the bound, and only about the axes it names
    for angle in (3.0, -(beyond - 0.05), -1.5):
        assert p.moves(y_turn(angle), start) == (y_turn(angle),)
    z_turn = decompose(quat_mul(quat_from_axis_angle("z", -2.4), start), start,
                       "zxz").stages[0]
    assert "z" not in THE_OTHER_WAY and p.moves(z_turn, start)[0].angle == pytest.approx(-1.2)


def test_a_stage_that_starts_tilted_goes_to_the_chain_aware_variant():
    models = {"rotate-x": Stub("rotate-x", "rotate-x", "x"),
              "rotate-z": Stub("rotate-z", "rotate-z", "z"),
              "rotate-z-tilted": Stub("rotate-z-tilted", "rotate-z-tilted", "z"),
              "spare": Stub("spare", "rotate-z-tilted", "z")}
    p = Planner(select_primitives(models), tilted=select_tilted(models))
    assert set(p.primitives) == {"x", "z"} and p.primitives["z"].name == "rotate-z"
    _, stages = p.plan(quat_mul(YAW, TILT), IDENTITY, EpisodeRequest(target=(1, 0, 0, 0),
                                                                       sequence="zxz"))
    z_stage = next(s for s in stages if s.axis == "z")
    assert p.primitive(z_stage).name == "rotate-z"  # no pose given: the plain one
    assert p.primitive(z_stage, IDENTITY).name == "rotate-z"
    assert p.primitive(z_stage, quat_from_axis_angle("x", 0.2)).name == "rotate-z"
    assert p.primitive(z_stage, TILT).name == "rotate-z-tilted"  # 0.8 rad on an edge
    x_stage = next(s for s in stages if s.axis == "x")
    assert p.primitive(x_stage, TILT).name == "rotate-x"  # no x variant loaded
    # a variant alone does not make an axis chainable
    alone = Planner(select_primitives({"rotate-x": models["rotate-x"]}),
                    tilted=select_tilted(models))
    assert alone.tilted == {} and alone.candidates == ()


def test_aware_routes_tilted_stages_to_chain_aware_variants_only_never_the_fallback():
    models = {f"rotate-{a}": Stub(f"rotate-{a}", f"rotate-{a}", a) for a in "xyz"}
    models["rotate-z-tilted"] = Stub("rotate-z-tilted", "rotate-z-tilted", "z")
    models["rotate-xyz"] = Stub("rotate-xyz", "rotate-xyz")
    p = Planner(select_primitives(models), tilted=select_tilted(models))
    _, stages = p.plan(quat_mul(YAW, TILT), IDENTITY, EpisodeRequest(target=(1, 0, 0, 0),
                                                                       sequence="zxz"))
    z_stage = next(s for s in stages if s.axis == "z")
    x_stage = next(s for s in stages if s.axis == "x")
    route = {mode: (p.primitive(z_stage, TILT, mode).name, p.primitive(x_stage, TILT, mode).name)
             for mode in ("auto", "aware", "plain")}
    assert route == {"auto": ("rotate-z-tilted", "rotate-xyz"),
                     "aware": ("rotate-z-tilted", "rotate-x"),
                     "plain": ("rotate-z", "rotate-x")}
    assert p.primitive(z_stage, IDENTITY, "aware").name == "rotate-z"  # upright: plain


def test_a_stage_after_the_first_goes_to_the_hand_over_variant_tilted_or_not():
    models = {f"rotate-{a}": Stub(f"rotate-{a}", f"rotate-{a}", a) for a in "yz"}
    models["rotate-y-handover"] = Stub("rotate-y-handover", "rotate-y-handover", "y")
    models["spare"] = Stub("spare", "rotate-y-handover", "y")  # not under its task's name
    models["rotate-xyz"] = Stub("rotate-xyz", "rotate-xyz")
    assert {a: m.name for a, m in select_handover(models).items()} == {"y": "rotate-y-handover"}
    p = Planner(select_primitives(models), tilted=select_tilted(models),
                handover=select_handover(models))
    assert p.primitives["y"].name == "rotate-y"  # the variant never chains y itself
    _, stages = p.plan(quat_mul(quat_from_axis_angle("y", 1.0), YAW), IDENTITY,
                       EpisodeRequest(target=(1, 0, 0, 0), sequence="zyz"))
    y_stage = next(s for s in stages if s.axis == "y")
    z_stage = next(s for s in stages if s.axis == "z")

    def route(current, mode, handover):
        return p.primitive(y_stage, current, mode, handover).name

    assert [route(IDENTITY, m, False) for m in ("auto", "aware", "plain")] == ["rotate-y"] * 3
    assert [route(IDENTITY, m, True) for m in ("auto", "aware", "plain")] == [
        "rotate-y-handover", "rotate-y-handover", "rotate-y"]
    # a tilted y stage: the first goes where tilted stages go, a later one to the variant
    assert route(TILT, "auto", False) == "rotate-xyz" and route(TILT, "auto", True) == (
        "rotate-y-handover")
    assert route(TILT, "aware", False) == "rotate-y"
    # an end-to-end model a request names runs tilted stages only; the rest stay plain
    assert route(IDENTITY, models["rotate-xyz"], True) == "rotate-y"
    assert route(TILT, models["rotate-xyz"], True) == "rotate-xyz"
    assert p.primitive(z_stage, IDENTITY, "auto", True).name == "rotate-z"  # no z variant
    alone = Planner(select_primitives({"rotate-z": models["rotate-z"]}),
                    handover=select_handover(models))
    assert alone.handover == {}  # a variant stands in beside a plain primitive only
