"""The executor's pieces on their own: the planner with some primitives missing, and the
lockstep driver; no MuJoCo, no torch (policies here are stand-ins with the same fields)."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import dataclass, field

import numpy as np
import pytest
from stage_tables import flat, table

from trainer.chain.driver import drive
from trainer.chain.planner import (
    Planner,
    kept,
    select_handover,
    select_primitives,
    select_tilted,
)
from trainer.chain.request import MODES, EpisodeRecord, EpisodeRequest
from trainer.chain.rules import DEFAULT_RULES
from trainer.rotation.decompose import SEQUENCES, decompose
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
    path: object = None
    """A folder holding its ``stage_table.json`` (``measured``), or None: unmeasured."""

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
    assert planner("x", "y", "z").candidates == SEQUENCES  # proper and Tait-Bryan


def test_with_one_primitive_auto_takes_a_sequence_this_goal_needs_nothing_else_for():
    only_z = planner("z")
    req = EpisodeRequest(target=YAW)
    assert only_z.covered(YAW, IDENTITY, False) == tuple(s for s in SEQUENCES if "z" in s)
    sequence, stages = only_z.plan(YAW, IDENTITY, req)
    assert sequence == "zxz" and [s.axis for s in stages] == ["z"]
    assert stages[0].angle == pytest.approx(0.6)
    assert only_z.primitive(stages[0]).name == "rotate-z"


@pytest.mark.parametrize(("sequence", "field", "words"), [
    ("zxz", "sequence", "sequence: this target needs a stage about x"),
    ("auto", "sequence", "sequence: no sequence reaches this target"),
])
def test_a_plan_that_needs_a_missing_primitive_is_refused_naming_the_field(sequence, field, words):
    with pytest.raises(RequestError, match=words) as info:
        planner("z").plan(quat_mul(YAW, TILT), IDENTITY, EpisodeRequest(target=YAW,
                                                                         sequence=sequence))
    assert info.value.field == field and "z (rotate-z)" in str(info.value)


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
    req = EpisodeRequest(target=target, mode="converge")
    with pytest.raises(RequestError):
        only_z.plan(target, current, req)  # every stage counts: the tilt needs x
    _, stages = only_z.plan(target, current, req, DEFAULT_RULES.min_stage_angle)
    assert [s.axis for s in stages] == ["z"] and abs(stages[0].angle) > 0.5


def test_the_removed_closed_loop_mode_is_refused_naming_the_modes():
    """``closed_loop`` lost to both other modes in every cell and was removed (#36): a request
    naming it is refused on ``mode``, with the modes there are and what became of it."""
    assert MODES == ("open_loop", "converge")
    with pytest.raises(RequestError) as info:
        EpisodeRequest(rotation=YAW, mode="closed_loop").validate()
    assert info.value.field == "mode"
    assert str(info.value) == ("mode must be one of open_loop, converge, not 'closed_loop' "
                               "(removed in #36; converge is the closed loop)")
    for mode in MODES:
        EpisodeRequest(rotation=YAW, mode=mode).validate()


def test_kept_keeps_the_largest_stage_when_every_one_is_small():
    stages = planner("x", "y", "z").plan(quat_from_axis_angle("y", 0.03), IDENTITY,
                                         EpisodeRequest(target=YAW, sequence="zyz"))[1]
    assert [s.axis for s in kept(stages, DEFAULT_RULES.min_stage_angle)] == ["y"]
    assert kept([], DEFAULT_RULES.min_stage_angle) == []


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


# ------------------------------------------------------------ measured tables
def _measured(tmp_path, name: str, task: str, axis: str | None, rate, table_axis=None,
              sha: str = "0" * 64, hold=None) -> Stub:
    """A model whose folder holds a stage table of ``rate`` (and ``hold``) for its weights."""
    from trainer.chain.stage_table import write_stage_table

    folder = tmp_path / name
    folder.mkdir()
    write_stage_table(folder, table(table_axis or axis, rate, sha, name, hold))
    return Stub(name, task, axis, path=folder)


def test_a_stage_table_round_trips_and_is_read_only_for_its_own_weights(tmp_path):
    from trainer.chain.stage_table import StageTableError, load_stage_table, tally

    rows = [{"axis": "z", "context": "first", "tipped": 0.1, "angle": a, "success": ok,
             "dropped": not ok, "angle_error": 0.05} for a, ok in
            [(0.6, True), (0.7, True), (0.65, False), (-2.8, False), (2.8, True)]]
    measured = tally(rows, "rotate-z", "a" * 64)
    from trainer.chain.stage_table import write_stage_table

    write_stage_table(tmp_path, measured)
    back = load_stage_table(tmp_path, "a" * 64)
    assert back is not None and back.digest == measured.digest
    assert back.cells == measured.cells
    assert load_stage_table(tmp_path, "b" * 64) is None  # a table of other weights
    assert load_stage_table(tmp_path / "none", "a" * 64) is None
    # the sparse cells read through their coarser ones, a dense one as itself
    k = DEFAULT_RULES.prior_strength
    p = back.success("z", "first", 0.1, 0.6, k)
    assert 0.5 < p < 1.0 and back.success("x", "first", 0.1, 0.6, k) is None
    assert back.success("z", "first", 0.1, -2.8, k) < back.success("z", "first", 0.1, 2.8, k)
    dense = table("z", lambda c, t, a: 0.3 if a < 0 else 0.9)
    assert dense.success("z", "handover", 1.5, -1.0, k) == pytest.approx(0.3, abs=1e-3)
    doc = json.loads((tmp_path / "stage_table.json").read_text())
    doc["edges"]["angle"] = [0.5, 1.0]
    (tmp_path / "stage_table.json").write_text(json.dumps(doc))
    with pytest.raises(StageTableError, match="other bin edges"):
        load_stage_table(tmp_path, "a" * 64)


def test_hold_trials_make_a_final_stage_reach_and_then_hold(tmp_path):
    """A final stage is predicted as reached times held; a table without hold trials (format
    1) predicts it as any other, and keeps the digest it had."""
    from trainer.chain.stage_table import (
        StageTableError,
        angle_bin,
        load_stage_table,
        parse_stage_table,
        table_digest,
        tally,
        write_stage_table,
    )

    rows = [{"axis": "z", "context": "handover", "tipped": 1.2, "angle": 1.0, "success": ok,
             "dropped": False, "angle_error": 0.05, "held": held}
            for ok, held in [(True, True)] * 30 + [(True, False)] * 30 + [(False, None)] * 20]
    rows += [{"axis": "z", "context": "first", "tipped": 0.1, "angle": 1.0, "success": True,
              "dropped": False, "angle_error": 0.05, "held": None}] * 40
    measured = tally(rows, "rotate-z", "a" * 64)
    cell = measured.cells[("z", "handover", 1, angle_bin(1.0))]
    assert (cell.stages, cell.succeeded, cell.hold_trials, cell.held) == (80, 60, 60, 30)
    k = DEFAULT_RULES.prior_strength
    reach = measured.success("z", "handover", 1.2, 1.0, k)
    final = measured.success("z", "handover", 1.2, 1.0, k, final=True)
    assert reach == pytest.approx(0.75, abs=0.03)
    assert final == pytest.approx(reach * 0.5, abs=0.03)  # half the reached ones held
    # the first stages held nothing on: their hold rate is the hand-overs' (pooled)
    first = measured.success("z", "first", 0.1, 1.0, k, final=True)
    assert first < measured.success("z", "first", 0.1, 1.0, k)
    write_stage_table(tmp_path, measured)
    back = load_stage_table(tmp_path, "a" * 64)
    assert back is not None and back.digest == measured.digest
    assert {key: (c.stages, c.succeeded, c.hold_trials, c.held) for key, c in back.cells.items()} \
        == {key: (c.stages, c.succeeded, c.hold_trials, c.held)
            for key, c in measured.cells.items()}
    # format 1: no hold counts; final reads as any stage, and the digest is the old one
    old = [{k2: v for k2, v in r.items() if k2 != "held"} for r in rows]
    v1 = tally(old, "rotate-z", "a" * 64)
    assert v1.success("z", "handover", 1.2, 1.0, k, final=True) == \
        v1.success("z", "handover", 1.2, 1.0, k)
    doc = v1.document()
    doc["format"] = 1
    for r in doc["cells"]:
        del r["hold_trials"], r["held"]
    assert parse_stage_table(doc).digest == v1.digest == table_digest(doc["cells"])
    doc["cells"][0].update(hold_trials=1, held=2)
    with pytest.raises(StageTableError, match="more outcomes"):
        parse_stage_table(doc)


def test_with_score_holds_a_plan_ends_on_the_model_that_holds_the_target(tmp_path):
    """Two z models reach alike; the one that holds is the last move's, and a sequence whose
    last stage cannot hold ranks below one whose last stage can. The default rules score
    no holds (measured worse on the dev set): then only reaching counts."""
    holding = DEFAULT_RULES.__class__(score_holds=True)
    reach = flat(0.95)
    models = {"rotate-z": _measured(tmp_path, "rotate-z", "rotate-z", "z", reach,
                                    hold=flat(0.5)),
              "rotate-z-tilted": _measured(tmp_path, "rotate-z-tilted", "rotate-z-tilted",
                                           "z", reach, hold=flat(0.99))}
    p = Planner(select_primitives(models), tilted=select_tilted(models))
    stage = _turn("z", 1.0)
    assert p.primitive(stage, IDENTITY, "aware", handover=True).name == "rotate-z"  # a tie
    assert p.primitive(stage, IDENTITY, "aware", handover=True, rules=holding,
                       final=True).name == "rotate-z-tilted"
    assert p.primitive(stage, IDENTITY, "aware", handover=True, final=True).name == "rotate-z"
    # y reaches surer than z but cannot hold: without holds y-z-y wins (0.97 * 0.95 * 0.97
    # against 0.95 * 0.97 * 0.95); with them z-y-z, which ends on the z that holds
    holds = {"y": _measured(tmp_path, "rotate-y", "rotate-y", "y", flat(0.97), hold=flat(0.4)),
             "z": _measured(tmp_path, "z-holds", "rotate-z", "z", flat(0.95), hold=flat(0.99))}
    q = Planner(holds)
    target = quat_mul(quat_from_axis_angle("z", 0.7),
                      quat_mul(quat_from_axis_angle("y", 0.9), quat_from_axis_angle("z", 0.6)))
    pair = ("yzy", "zyz")
    plans = {s: decompose(target, IDENTITY, s).stages for s in pair}
    assert [st.axis for st in plans["zyz"]] == ["z", "y", "z"]
    assert [st.axis for st in plans["yzy"]] == ["y", "z", "y"]
    assert all(abs(st.angle) >= 0.25 for st in plans["yzy"])
    scores = {s: q.score(plans[s], IDENTITY, False, rules=holding) for s in pair}
    assert scores["zyz"] == pytest.approx(0.95 * 0.97 * 0.95 * 0.99, abs=0.01)
    assert scores["yzy"] == pytest.approx(0.97 * 0.95 * 0.97 * 0.4, abs=0.01)
    assert q.measured_rule(rules=holding)(target, IDENTITY, pair) == "zyz"
    assert q.measured_rule()(target, IDENTITY, pair) == "yzy"
    assert q.score(plans["yzy"], IDENTITY, False) == pytest.approx(0.97 * 0.95 * 0.97, abs=0.01)


def test_the_likeliest_model_runs_a_stage_and_plain_wins_ties(tmp_path):
    upright_only = lambda ctx, tip, a: 0.95 if tip == 0 else 0.4  # noqa: E731
    tilted_sure = lambda ctx, tip, a: 0.6 if tip == 0 else 0.9  # noqa: E731
    models = {"rotate-z": _measured(tmp_path, "rotate-z", "rotate-z", "z", upright_only),
              "rotate-z-tilted": _measured(tmp_path, "rotate-z-tilted", "rotate-z-tilted", "z",
                                           tilted_sure),
              "rotate-x": Stub("rotate-x", "rotate-x", "x")}
    p = Planner(select_primitives(models), tilted=select_tilted(models))
    z_stage = decompose(quat_mul(YAW, IDENTITY), IDENTITY, "zxz").stages[0]
    assert p.primitive(z_stage).name == "rotate-z"  # no pose given: the plain one
    assert p.primitive(z_stage, IDENTITY).name == "rotate-z"  # upright: plain is surer
    assert p.primitive(z_stage, TILT).name == "rotate-z-tilted"  # tipped 0.8: the variant
    assert p.primitive(z_stage, TILT, "plain").name == "rotate-z"
    policy, prob = p.choose("z", 0.6, TILT, "first")
    assert policy.name == "rotate-z-tilted" and prob == pytest.approx(0.9, abs=1e-3)
    # unmeasured: rules.unmeasured_success, and the plain primitive wins the tie
    x_stage = decompose(quat_from_axis_angle("x", 0.6), IDENTITY, "xzx").stages[0]
    assert p.choose("x", 0.6, TILT, "first")[1] == DEFAULT_RULES.unmeasured_success
    assert p.primitive(x_stage, TILT).name == "rotate-x"
    # a model of other weights is unmeasured too
    stale = {"rotate-z": _measured(tmp_path, "stale", "rotate-z", "z", upright_only,
                                   sha="1" * 64)}
    assert Planner(select_primitives(stale)).table(stale["rotate-z"]) is None


def test_aware_never_runs_an_end_to_end_model_and_auto_only_a_measured_one(tmp_path):
    models = {f"rotate-{a}": _measured(tmp_path, f"rotate-{a}", f"rotate-{a}", a, flat(0.7))
              for a in "xz"}
    models["rotate-xyz"] = _measured(tmp_path, "rotate-xyz", "rotate-xyz", None, flat(0.9),
                                     table_axis="x")
    p = Planner(select_primitives(models), tilted=select_tilted(models))
    x_stage = decompose(quat_from_axis_angle("x", 0.6), IDENTITY, "xzx").stages[0]
    route = {mode: p.primitive(x_stage, TILT, mode).name for mode in ("auto", "aware", "plain")}
    assert route == {"auto": "rotate-xyz", "aware": "rotate-x", "plain": "rotate-x"}
    # measured about x only: for z stages the end-to-end model is no candidate
    assert [m.name for m in p.candidates_for("z", "auto")] == ["rotate-z"]
    unmeasured = dict(models, **{"rotate-xyz": Stub("rotate-xyz", "rotate-xyz")})
    q = Planner(select_primitives(unmeasured), tilted=select_tilted(unmeasured))
    assert [m.name for m in q.candidates_for("x", "auto")] == ["rotate-x"]
    # a named end-to-end model runs the tilted stages, whatever the tables say
    assert p.primitive(x_stage, TILT, unmeasured["rotate-xyz"]).name == "rotate-xyz"
    assert p.primitive(x_stage, IDENTITY, unmeasured["rotate-xyz"]).name == "rotate-x"


def test_a_stage_after_the_first_reads_the_hand_over_cells(tmp_path):
    models = {"rotate-y": _measured(tmp_path, "rotate-y", "rotate-y", "y",
                                    lambda c, t, a: 0.95 if c == "first" else 0.7),
              "rotate-y-handover": _measured(tmp_path, "rotate-y-handover",
                                             "rotate-y-handover", "y", flat(0.85)),
              "rotate-z": Stub("rotate-z", "rotate-z", "z")}
    p = Planner(select_primitives(models), handover=select_handover(models))
    assert p.primitives["y"].name == "rotate-y"  # the variant never chains y itself
    y_stage = decompose(quat_from_axis_angle("y", 1.0), IDENTITY, "yzy").stages[0]
    assert p.primitive(y_stage, IDENTITY, "aware", handover=False).name == "rotate-y"
    assert p.primitive(y_stage, IDENTITY, "aware", handover=True).name == "rotate-y-handover"
    assert p.primitive(y_stage, IDENTITY, "plain", handover=True).name == "rotate-y"
    alone = Planner(select_primitives({"rotate-z": models["rotate-z"]}),
                    handover=select_handover(models))
    assert alone.handover == {}  # a variant stands in beside a plain primitive only


def _turn(axis: str, angle: float, start=IDENTITY):
    seq = {"x": "xzx", "y": "yzy", "z": "zxz"}[axis]
    stages = decompose(quat_mul(quat_from_axis_angle(axis, angle), start), start, seq).stages
    assert [s.axis for s in stages] == [axis] and stages[0].angle == pytest.approx(angle)
    return stages[0]


def test_a_turn_is_halved_where_the_table_makes_two_halves_likelier(tmp_path):
    # the plain rotate-z's shape: sure up to a quarter turn, 80% beyond 1.8 rad
    z = _measured(tmp_path, "rotate-z", "rotate-z", "z",
                  lambda c, t, a: 0.99 if abs(a) < 1.7 else 0.8)
    p = Planner({"z": z})
    start = quat_from_axis_angle("x", 0.05)  # settled slightly off flat
    turn = _turn("z", 2.8, start)
    first, second = p.moves(turn, start)
    assert first.axis == second.axis == "z"
    assert first.angle == pytest.approx(1.4) and second.angle == pytest.approx(1.4)
    assert np.allclose(first.goal, quat_mul(quat_from_axis_angle("z", 1.4), start))
    assert second.goal == turn.goal  # wherever the first half ended
    assert p.moves(first, start) == (first,)  # 1.4 rad: one turn is the likeliest already
    even = Planner({"z": _measured(tmp_path, "even", "rotate-z", "z", flat(0.95))})
    assert even.moves(turn, start) == (turn,)  # a flat table never halves
    # halves under min_stage_angle would score as done (1.0 against 0.95): never offered
    small = _turn("z", 1.8 * DEFAULT_RULES.min_stage_angle, start)
    assert even.moves(small, start) == (small,)


def test_a_turn_one_sign_of_which_is_unsure_runs_the_other_way_round(tmp_path):
    y = _measured(tmp_path, "rotate-y", "rotate-y", "y",
                  lambda c, t, a: 0.6 if a < -1.0 else 0.98)
    p = Planner({"y": y})
    turn = _turn("y", -3.0, YAW)
    first, second = p.moves(turn, YAW)
    assert first.axis == second.axis == "y"
    assert first.angle == pytest.approx(np.pi - 1.5) and second.angle == first.angle
    assert np.allclose(first.goal, quat_mul(quat_from_axis_angle("y", np.pi - 1.5), YAW))
    assert second.goal == turn.goal  # the same goal, reached the other way round
    for angle in (3.0, -0.5):  # the sure sign, and a small turn: as they are
        assert p.moves(_turn("y", angle, YAW), YAW) == (_turn("y", angle, YAW),)


def test_a_small_correction_a_model_stops_short_of_runs_out_and_back(tmp_path):
    z = _measured(tmp_path, "rotate-z", "rotate-z", "z",
                  lambda c, t, a: 0.4 if abs(a) < 0.25 else 0.97)
    p = Planner({"z": z})
    start = quat_mul(quat_from_axis_angle("z", 1.3), quat_from_axis_angle("x", 0.05))
    stage = _turn("z", -0.12, start)
    out, back = p.moves(stage, start, handover=True)
    past = DEFAULT_RULES.out_and_back
    assert out.axis == back.axis == "z"
    assert out.angle == pytest.approx(-0.12 - past) and back.angle == past
    assert np.allclose(out.goal, quat_mul(quat_from_axis_angle("z", -0.12 - past), start))
    assert back.goal == stage.goal  # back to where the correction aimed, wherever out ended
    only_whole = DEFAULT_RULES.__class__(moves=("whole",))
    assert p.moves(stage, start, handover=True, rules=only_whole) == (stage,)


def test_auto_takes_the_sequence_whose_plan_the_tables_predict_likeliest(tmp_path):
    # x is sure only over small angles, z over all: the rule must weigh each stage's
    # own angle, which fewest-stages never looks at
    x_rate = lambda c, t, a: 0.95 if abs(a) < 0.8 else 0.6 if abs(a) < 1.8 else 0.1  # noqa: E731
    prims = {"x": _measured(tmp_path, "rotate-x", "rotate-x", "x", x_rate),
             "z": _measured(tmp_path, "rotate-z", "rotate-z", "z", flat(0.9))}
    p = Planner(prims)
    rule = p.measured_rule()
    rng = np.random.default_rng(4)
    candidates = ("zxz", "xzx")
    for _ in range(20):
        q = rng.normal(size=4)
        target = q / np.linalg.norm(q)
        scores = {s: p.score(decompose(target, IDENTITY, s).stages, IDENTITY, False)
                  for s in candidates}
        assert scores[rule(target, IDENTITY, candidates)] == max(scores.values())


def test_a_plan_is_scored_from_the_start_each_stage_will_meet(tmp_path):
    """After a quarter turn about x the cube lies on its side: a z stage then reads the
    table's on-a-side hand-over cells, not the upright first-stage ones."""
    z = _measured(tmp_path, "rotate-z", "rotate-z", "z",
                  lambda c, t, a: 0.95 if t == 0 else 0.5)
    x = _measured(tmp_path, "rotate-x", "rotate-x", "x", flat(0.9))
    p = Planner({"x": x, "z": z})
    target = quat_mul(quat_from_axis_angle("z", 1.0), quat_from_axis_angle("x", np.pi / 2))
    stages = decompose(target, IDENTITY, "xzx").stages
    assert [s.axis for s in stages] == ["x", "z"] or len(stages) == 3
    score = p.score(stages, IDENTITY, False)
    lone_z = p.score(stages[1:], np.asarray(stages[0].goal), True)
    assert lone_z == pytest.approx(0.5 ** (len(stages) - 1), rel=0.01)
    assert score == pytest.approx(0.9 * lone_z, rel=0.01)


def test_a_re_plan_keeps_its_route_unless_another_is_clearly_likelier(tmp_path):
    target = quat_mul(quat_from_axis_angle("z", 0.7),
                      quat_mul(quat_from_axis_angle("y", 1.2), quat_from_axis_angle("z", -0.9)))

    def planner_with(x_rate, y_rate):
        folder = tmp_path / f"{x_rate}-{y_rate}"
        folder.mkdir()
        return Planner({"x": _measured(folder, "rotate-x", "rotate-x", "x", flat(x_rate)),
                        "y": _measured(folder, "rotate-y", "rotate-y", "y", flat(y_rate)),
                        "z": _measured(folder, "rotate-z", "rotate-z", "z", flat(1.0))})

    close = planner_with(0.96, 0.94)
    pair = ("zyz", "zxz")
    assert close.measured_rule()(target, IDENTITY, pair) == "zxz"  # x measures 0.02 better
    assert close.measured_rule(incumbent="zyz")(target, IDENTITY, pair) == "zyz"  # noise
    clear = planner_with(0.96, 0.80)
    assert clear.measured_rule(incumbent="zyz")(target, IDENTITY, pair) == "zxz"


def test_unmeasured_models_make_auto_prefer_fewer_stages():
    p = planner("x", "y", "z")
    target = quat_mul(quat_from_axis_angle("x", 0.7), quat_from_axis_angle("z", 0.9))
    chosen = p.measured_rule()(target, IDENTITY, p.candidates)
    n = len([s for s in decompose(target, IDENTITY, chosen).stages
             if abs(s.angle) >= DEFAULT_RULES.min_stage_angle])
    assert n == 2 and DEFAULT_RULES.unmeasured_success < 1.0


def test_rules_are_checked_and_set_per_request():
    from trainer.chain.rules import ChainRules

    assert ChainRules.coerce(None) is DEFAULT_RULES
    mine = ChainRules.coerce({"stage_hold_steps": 5, "moves": ["whole", "halves"]})
    assert mine.stage_hold_steps == 5 and mine.moves == ("whole", "halves")
    assert mine.route_margin == DEFAULT_RULES.route_margin
    for bad, field_name in [({"stage_hold_steps": 0}, "rules.stage_hold_steps"),
                            ({"stall_gain": float("nan")}, "rules.stall_gain"),
                            ({"moves": ["halves"]}, "rules.moves"),
                            ({"hold": 3}, "rules.hold"),
                            ({"stage_hold_steps": True}, "rules.stage_hold_steps")]:
        with pytest.raises(RequestError) as info:
            EpisodeRequest(target=YAW, rules=bad).validate()
        assert info.value.field == field_name
    req = EpisodeRequest(target=YAW, rules={"stall_window": 7})
    req.validate()
    assert req.chain_rules.stall_window == 7
