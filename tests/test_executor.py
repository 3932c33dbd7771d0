"""The chained executor on real MuJoCo with real (small, untrained) checkpoints."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
from stage_tables import TILTED_SURE, flat, measure_as

from trainer.chain.episodes import Run, Trace
from trainer.chain.executor import Executor
from trainer.chain.request import EpisodeRecord, EpisodeRequest
from trainer.chain.rules import DEFAULT_RULES
from trainer.hand.constants import ACTION_DIM
from trainer.hand.env import make_env
from trainer.policy import Policy, read_manifest, save_policy, save_untrained
from trainer.rotation.decompose import decompose
from trainer.rotation.quaternion import (
    SUCCESS_THRESHOLD,
    angle_between,
    quat_from_axis_angle,
    quat_mul,
)
from trainer.rotation.validation import RequestError

SPS = 12  # steps per stage: small, the tests check bookkeeping, not skill
ZXZ = quat_mul(quat_from_axis_angle("z", 0.7),
               quat_mul(quat_from_axis_angle("x", 1.2), quat_from_axis_angle("z", -0.5)))


def _dropper(path, task="rotate-z"):
    """A real checkpoint whose actor saturates every actuator at -1: that drops the cube.

    (Measured: a constant -1 action drops the cube off the palm within 9-42
    steps for seeds 0-2; the tests use seed 1, 9 steps.)
    """
    save_untrained(path, task, hidden=32)
    policy = Policy.load(path)
    weights = {k: v.detach().numpy().copy() for k, v in policy.actor.state_dict().items()}
    last = max(k for k in weights if k.endswith(".weight"))
    weights[last][:] = 0.0
    weights[last.replace("weight", "bias")][:] = -10.0
    manifest = {k: v for k, v in read_manifest(path).items()
                if k not in ("sha256", "shapes", "weights", "format_version")}
    save_policy(path, weights, policy.stats, {**manifest, "name": "dropper"})
    return Policy.load(path)


@pytest.fixture(scope="module")
def models(tiny_models, tmp_path_factory):
    out = {d.name: Policy.load(d) for d in sorted(tiny_models.iterdir())}
    root = tmp_path_factory.mktemp("e2e")
    save_untrained(root / "rotate-xyz", "rotate-xyz", hidden=32, seed=7)
    measure_as(root / "rotate-xyz", "xyz", TILTED_SURE)  # "auto" runs tilted stages on it
    out["rotate-xyz"] = Policy.load(root / "rotate-xyz")
    return out


@pytest.fixture(scope="module")
def executor(models):
    return Executor(models)


def _same(a: EpisodeRecord, b: EpisodeRecord) -> bool:
    """Bitwise: JSON of floats is exact (repr round-trips), arrays compared as arrays."""
    return (json.dumps(a.to_dict()) == json.dumps(b.to_dict())
            and a.trajectory.keys() == b.trajectory.keys()
            and all(np.array_equal(a.trajectory[k], b.trajectory[k]) for k in a.trajectory))


def test_open_loop_stage_records_are_consistent(executor):
    req = EpisodeRequest(rotation=ZXZ, sequence="zxz", steps_per_stage=SPS, seed=3)
    rec = executor.run(req)
    start = np.array(rec.initial)
    plan = decompose(rec.target, start, "zxz")
    assert [s.axis for s in rec.stages] == ["z", "x", "z"]
    assert [s.goal for s in rec.stages] == [s.goal for s in plan.stages]
    assert [s.angle for s in rec.stages] == pytest.approx([-0.5, 1.2, 0.7])
    assert all(s.steps == SPS and s.attempt == 0 for s in rec.stages)  # full budget each
    assert rec.steps == sum(s.steps for s in rec.stages) == 3 * SPS
    assert rec.success == (rec.angle_error < SUCCESS_THRESHOLD) and not rec.dropped
    # the target is the rotation applied to the settled start
    assert angle_between(quat_mul(ZXZ, start), rec.target) < 1e-12
    quat = rec.trajectory["quaternion"]
    assert quat.shape == (rec.steps + 1, 4)
    assert rec.trajectory["position"].shape == (rec.steps + 1, 3)
    assert np.array_equal(quat[0], start)
    for k, stage in enumerate(rec.stages):
        at_end = quat[(k + 1) * SPS]
        assert stage.angle_error == pytest.approx(float(angle_between(at_end, stage.goal)), abs=0)
        assert stage.success == (stage.angle_error < SUCCESS_THRESHOLD)
    assert rec.angle_error == float(angle_between(quat[-1], rec.target))
    assert set(rec.models) == {"rotate-x", "rotate-z"}
    json.dumps(rec.to_dict())  # JSON-ready
    # the settled start is the RotateZ task's start for the seed
    env = make_env("rotate-z")
    env.reset(seed=3)
    assert np.array_equal(env.cube_pose()[3:], start)


def test_same_request_same_record_bit_for_bit(executor):
    req = EpisodeRequest(rotation=ZXZ, sequence="auto", steps_per_stage=SPS, seed=5, record="full")
    first = executor.run(req)
    executor.run(EpisodeRequest(rotation=ZXZ, sequence="xyx", steps_per_stage=SPS, seed=9))
    again = executor.run(req)
    assert _same(first, again)
    assert first.sequence in ("zxz", "zyz", "xyx", "xzx", "yxy", "yzy")
    traj = first.trajectory
    assert traj["action"].shape == (first.steps, 20)
    assert traj["observation"].shape == (first.steps + 1, 61)
    assert np.array_equal(traj["observation"][:, 57:61], traj["quaternion"])
    other = executor.run(EpisodeRequest(rotation=ZXZ, sequence="auto", steps_per_stage=SPS, seed=6))
    assert other.initial != first.initial


@pytest.mark.slow
def test_run_batch_equals_run_one_by_one(models, executor):
    requests = [
        EpisodeRequest(rotation=ZXZ, sequence="zxz", steps_per_stage=SPS, seed=1),
        EpisodeRequest(rotation=ZXZ, sequence="yzy", steps_per_stage=SPS, seed=2, record="full"),
        EpisodeRequest(rotation=ZXZ, sequence="zxz", steps_per_stage=SPS, seed=3,
                       mode="converge"),
        EpisodeRequest(target=(0.0, 1.0, 0.0, 0.0), sequence="zyz", steps_per_stage=SPS, seed=4,
                       split_large=True, record="summary"),
        EpisodeRequest(rotation=ZXZ, policy="rotate-xyz", steps_per_stage=SPS, seed=5),
        EpisodeRequest(rotation=ZXZ, axes=("z", "x", "z"), steps_per_stage=SPS, seed=6,
                       initial=(0.9, 0.0, 0.0, 0.3)),
    ] + [EpisodeRequest(rotation=ZXZ, sequence="zxz", steps_per_stage=SPS, seed=s)
         for s in range(10, 30)]  # 26 episodes: more than one inference block of 16
    one_by_one = [executor.run(r) for r in requests]
    calls = []
    batched_executor = Executor(models)
    for policy in batched_executor.primitives.values():
        original = policy.act

        def counted(o, g, _orig=original, _name=policy.name):
            calls.append((_name, len(o)))
            return _orig(o, g)

        policy.act = counted
    try:
        batched = batched_executor.run_batch(requests)
    finally:
        for policy in batched_executor.primitives.values():
            del policy.act
    assert all(_same(a, b) for a, b in zip(batched, one_by_one, strict=True))
    # lockstep: per step one call per policy, not one per episode
    z_rows = [n for name, n in calls if name == "rotate-z"]
    assert max(z_rows) >= 21 and len(calls) < sum(r.steps for r in one_by_one) / 4
    # and in smaller batches too (other neighbours, other block positions)
    small = Executor(models, max_batch=5).run_batch(requests[::-1])[::-1]
    assert all(_same(a, b) for a, b in zip(small, one_by_one, strict=True))


def test_policy_rows_do_not_depend_on_their_batch(models):
    """What run_batch's bitwise claim rests on: Policy.act pads to fixed blocks."""
    policy = models["rotate-z"]
    rng = np.random.default_rng(0)
    o, g = rng.normal(size=(40, 61)) * 3, rng.normal(size=(40, 7))
    alone = np.stack([policy.act(o[i], g[i]) for i in range(40)])
    for n in (2, 15, 16, 17, 40):
        idx = rng.permutation(40)[:n]
        assert np.array_equal(policy.act(o[idx], g[idx]), alone[idx])


def test_drop_ends_the_episode_as_a_failure(models, tmp_path):
    dropper = _dropper(tmp_path / "rotate-z")
    executor = Executor({**models, "rotate-z": dropper})
    rec = executor.run(EpisodeRequest(rotation=ZXZ, sequence="zxz", steps_per_stage=100, seed=1))
    assert rec.dropped and not rec.success
    assert len(rec.stages) == 1 and rec.stages[0].model == "dropper"
    assert rec.steps == rec.stages[0].steps < 100
    assert rec.trajectory["position"][-1, 2] < 0.1  # the cube's centre is off the palm
    assert rec.trajectory["quaternion"].shape == (rec.steps + 1, 4)
    converged = executor.run(EpisodeRequest(rotation=ZXZ, sequence="zxz", steps_per_stage=100,
                                         seed=1, mode="converge"))
    assert converged.dropped and not converged.success
    assert converged.steps == rec.steps and len(converged.stages) == 1


def test_end_to_end_runs_through_the_same_executor(executor):
    rec = executor.run(EpisodeRequest(rotation=ZXZ, policy="rotate-xyz", steps_per_stage=SPS,
                                      seed=3))
    chained = executor.run(EpisodeRequest(rotation=ZXZ, sequence="zxz", steps_per_stage=SPS,
                                          seed=3))
    assert rec.initial == chained.initial and rec.target == chained.target  # same episode
    assert rec.sequence == "end-to-end" and len(rec.stages) == 1
    stage = rec.stages[0]
    assert stage.axis is None and stage.model == "rotate-xyz" and stage.goal == rec.target
    assert rec.steps == stage.steps == 3 * SPS  # the chain's total budget
    assert stage.angle == pytest.approx(float(angle_between(rec.initial, rec.target)))
    assert rec.models == {"rotate-xyz": executor.models["rotate-xyz"].sha256}
    short = executor.run(EpisodeRequest(rotation=ZXZ, policy="rotate-xyz", steps_per_stage=SPS,
                                        seed=3, budget=SPS))
    assert short.steps == SPS
    assert np.array_equal(short.trajectory["quaternion"], rec.trajectory["quaternion"][:SPS + 1])


def test_converge_re_plans_with_the_likeliest_sequence_and_spends_the_budget(executor):
    # retries allowed, so each re-plan follows from the pose alone (test below for the rest)
    req = EpisodeRequest(rotation=ZXZ, sequence="zxz", steps_per_stage=SPS, seed=3,
                         mode="converge", rules={"retry_failed": True})
    rules = req.chain_rules
    rec = executor.run(req)
    assert rec.sequence == "zxz"  # the first plan is the request's
    assert rec.stages[0].goal == decompose(rec.target, rec.initial, "zxz").stages[0].goal
    assert all(s.steps <= SPS for s in rec.stages)
    assert rec.steps == sum(s.steps for s in rec.stages) <= 3 * SPS
    if not (rec.success or rec.dropped):
        assert rec.steps == 3 * SPS  # no passes: it runs until the budget is spent
    quat = rec.trajectory["quaternion"]
    planner = executor.planner
    t, route, k, checked = 0, rec.sequence, 0, 0
    moves = list(rec.stages)
    while len(moves) > 1:
        # each stage runs as its likeliest moves; the re-plan comes after all of them
        prev = moves.pop(0)
        t += prev.steps
        if moves[0].attempt == prev.attempt:
            continue  # the second move of the same stage
        k += 1
        assert moves[0].attempt == k
        if angle_between(quat[t], rec.target) < SUCCESS_THRESHOLD:
            assert moves[0].goal == rec.target  # within the bar: hold the target
            continue
        rule = planner.measured_rule(handover=True, rules=rules, incumbent=route)
        seq = route = rule(rec.target, quat[t], planner.candidates)
        plan = [s for s in decompose(rec.target, quat[t], seq).stages
                if abs(s.angle) >= DEFAULT_RULES.min_stage_angle]
        if not plan:
            assert moves[0].goal == rec.target
            continue
        while len(plan) > 1 and abs(plan[0].angle) < SUCCESS_THRESHOLD:
            plan.pop(0)  # small leading corrections wait for the large stage
        expected = planner.moves(plan[0], quat[t], handover=True, rules=rules)
        last = len(plan) == 1 and len(expected) == 1  # the plan's last move aims at the target
        assert moves[0].goal == (rec.target if last else expected[0].goal)
        assert moves[0].axis == expected[0].axis
        checked += 1
    assert checked >= 1
    again = executor.run(req)
    assert _same(rec, again)


def test_converge_re_plans_leave_the_request_s_axes_where_the_tables_say_so(
        models, tiny_models, tmp_path):
    """A pure x turn asked for as z-y-z: its re-plans may take any loaded axis, and take x
    when its table makes the one x stage likelier than the y-z detour, and not when it
    does not."""
    import shutil

    def with_x(rate):
        folder = tmp_path / f"x-{rate}"
        shutil.copytree(tiny_models / "rotate-x", folder)
        measure_as(folder, "x", flat(rate))
        return Executor({**models, "rotate-x": Policy.load(folder)})

    for rate, uses_x in ((0.9, True), (0.01, False)):
        ex = with_x(rate)
        rec = ex.run(EpisodeRequest(rotation=quat_from_axis_angle("x", 1.2), sequence="zyz",
                                    steps_per_stage=SPS, seed=3, mode="converge",
                                    budget=5 * SPS))
        assert len(rec.stages) >= 2 and not rec.success  # untrained: it re-planned
        assert ("rotate-x" in rec.models) is uses_x, rate


def test_a_stage_with_hold_ends_once_its_goal_has_held(models):
    env = make_env("rotate-z")
    obs = env.reset(seed=0)[0]["observation"]
    here = env.cube_pose()[3:]
    policy = models["rotate-z"]
    # the episode's target lies elsewhere: these stages aim at intermediate goals
    run = Run(env, Trace("summary"), quat_mul(quat_from_axis_angle("x", 2.0), here))

    def drive(stage):
        request = next(stage)
        try:
            while True:
                p, o, g = request
                request = stage.send(p.act(o[None], g[None])[0])
        except StopIteration as done:
            return done.value[:2]

    # already at its goal: it ends after three steps held
    held = drive(run.stage(policy, here, 50, obs, hold=DEFAULT_RULES.stage_hold_steps))
    assert held == (DEFAULT_RULES.stage_hold_steps, False)
    far = quat_mul(quat_from_axis_angle("z", 2.5), here)
    obs = env.observation()["observation"]
    # an untrained policy never holds a goal 2.5 rad away: every step is spent
    hold = DEFAULT_RULES.stage_hold_steps
    assert drive(run.stage(policy, far, 20, obs, hold=hold)) == (20, False)
    env.close()


def test_a_converging_stage_that_stalls_ends_and_leaves_its_steps(models):
    """A hand that holds still brings the cube no closer: the stage ends the rules'
    ``stall_window`` steps after its last best (at least ``stall_min_steps`` in), where a
    stage without ``hold`` runs on."""
    env = make_env("rotate-z")
    policy = models["rotate-z"]

    def still(hold):
        obs = env.reset(seed=1)[0]["observation"]
        goal = quat_mul(quat_from_axis_angle("z", 0.8), env.cube_pose()[3:])
        run = Run(env, Trace("summary"), goal)  # the stage aims at the episode's target
        stage, errors = run.stage(policy, goal, 100, obs, hold), []
        next(stage)
        while True:
            try:
                stage.send(np.zeros(ACTION_DIM))
            except StopIteration as done:
                return done.value[:2], errors
            finally:  # the step just taken, the last one too
                errors.append(float(angle_between(env.cube_pose()[3:], goal)))

    (used, dropped), errors = still(DEFAULT_RULES.stage_hold_steps)
    assert not dropped and DEFAULT_RULES.stall_min_steps <= used < 100 and len(errors) == used
    best_before = min(errors[:used - DEFAULT_RULES.stall_window])
    late = min(errors[used - DEFAULT_RULES.stall_window:])
    assert late > best_before - DEFAULT_RULES.stall_gain  # no progress at the end
    assert min(errors) > SUCCESS_THRESHOLD  # it never held the goal either
    assert still(None)[0] == (100, False)  # open loop spends the stage's steps
    env.close()


def test_stages_that_start_tilted_run_on_the_chain_aware_variant(models, tmp_path):
    from trainer.chain.planner import starts_tilted

    save_untrained(tmp_path / "rotate-z-tilted", "rotate-z-tilted", hidden=32, seed=9)
    measure_as(tmp_path / "rotate-z-tilted", "z", TILTED_SURE)
    variant = Policy.load(tmp_path / "rotate-z-tilted")
    with_variant = Executor({**models, "rotate-z-tilted": variant})
    on_edge = quat_from_axis_angle("x", 0.8)  # placed on an edge: the first z stage is tilted
    rec = with_variant.run(EpisodeRequest(rotation=ZXZ, sequence="zxz", steps_per_stage=SPS,
                                          seed=3, initial=tuple(on_edge)))
    quat, t, used = rec.trajectory["quaternion"], 0, []
    for stage in rec.stages:
        # z's variant; for the other axes the end-to-end rotate-xyz stands in ("auto")
        tilted_model = "rotate-z-tilted" if stage.axis == "z" else "rotate-xyz"
        expected = tilted_model if starts_tilted(quat[t]) else f"rotate-{stage.axis}"
        assert stage.model == expected
        used.append(stage.model)
        t += stage.steps
    assert used[0] == "rotate-z-tilted" and "rotate-xyz" in used  # the x stage, on its edge
    assert set(rec.models) == set(used)
    # which model "auto" picks per axis: the variant first, then rotate-xyz, then none
    from trainer.chain.planner import select_tilted
    names = lambda ms: {a: p.name for a, p in select_tilted(ms).items()}  # noqa: E731
    assert names({**models, "rotate-z-tilted": variant}) == {
        "x": "rotate-xyz", "y": "rotate-xyz", "z": "rotate-z-tilted"}
    plain = {k: v for k, v in models.items() if k != "rotate-xyz"}
    assert names(plain) == {} and names({**plain, "rotate-z-tilted": variant}) == {
        "z": "rotate-z-tilted"}
    assert names({**plain, "xyz-copy": models["rotate-xyz"]}) == {}  # not under its task name


def test_stages_after_the_first_run_on_the_hand_over_variant(models, tmp_path):
    save_untrained(tmp_path / "rotate-y-handover", "rotate-y-handover", hidden=32, seed=11)
    measure_as(tmp_path / "rotate-y-handover", "y",
               lambda ctx, tip, angle: 0.9 if ctx == "handover" else 0.3)
    ex = Executor({**models, "rotate-y-handover": Policy.load(tmp_path / "rotate-y-handover")})
    zyz = quat_mul(quat_from_axis_angle("z", 0.7),
                   quat_mul(quat_from_axis_angle("y", 1.2), quat_from_axis_angle("z", -0.5)))
    yzy = quat_mul(quat_from_axis_angle("y", 0.6),
                   quat_mul(quat_from_axis_angle("z", 1.2), quat_from_axis_angle("y", -0.5)))

    def models_of(rotation, sequence, tilted_stages="auto", mode="open_loop"):
        rec = ex.run(EpisodeRequest(rotation=rotation, sequence=sequence, mode=mode,
                                    steps_per_stage=SPS, seed=3, tilted_stages=tilted_stages))
        return [(s.axis, s.model) for s in rec.stages], rec.models

    stages, used = models_of(zyz, "zyz")
    assert stages == [("z", "rotate-z"), ("y", "rotate-y-handover"), ("z", "rotate-z")]
    assert set(used) == {"rotate-z", "rotate-y-handover"}
    # the first stage starts at the settled reset its plain primitive trained from
    stages, _ = models_of(yzy, "yzy")
    assert stages[0] == ("y", "rotate-y") and stages[2] == ("y", "rotate-y-handover")
    assert models_of(zyz, "zyz", "aware")[0][1] == ("y", "rotate-y-handover")
    assert all(m == f"rotate-{a}" for a, m in models_of(zyz, "zyz", "plain")[0])
    # converge: an untrained y leaves the cube where it was, so the re-plans retry y: on
    # the variant, as every stage after the first
    stages, _ = models_of(yzy, "yzy", mode="converge")
    assert stages[0] == ("y", "rotate-y") and len(stages) > 1
    assert all(m == "rotate-y-handover" for a, m in stages[1:] if a == "y")
    assert ("y", "rotate-y-handover") in stages[1:]


def test_tilted_stages_a_request_hands_to_an_end_to_end_model_or_to_no_one(models, tmp_path):
    from trainer.chain.planner import starts_tilted

    save_untrained(tmp_path / "rotate-z-tilted", "rotate-z-tilted", hidden=32, seed=9)
    measure_as(tmp_path / "rotate-z-tilted", "z", TILTED_SURE)
    ex = Executor({**models, "rotate-z-tilted": Policy.load(tmp_path / "rotate-z-tilted")})
    on_edge = tuple(quat_from_axis_angle("x", 0.8))

    def run(tilted_stages):
        rec = ex.run(EpisodeRequest(rotation=ZXZ, sequence="zxz", steps_per_stage=SPS, seed=3,
                                    initial=on_edge, tilted_stages=tilted_stages))
        quat, t, out = rec.trajectory["quaternion"], 0, []
        for stage in rec.stages:
            out.append((stage.axis, bool(starts_tilted(quat[t])), stage.model))
            t += stage.steps
        return out

    by_e2e = run("rotate-xyz")
    assert by_e2e[0] == ("z", True, "rotate-xyz")  # not the loaded variant: the request's
    assert all(m == ("rotate-xyz" if tilted else f"rotate-{a}") for a, tilted, m in by_e2e)
    plain = run("plain")
    assert plain[0] == ("z", True, "rotate-z")
    assert all(m == f"rotate-{a}" for a, _, m in plain)
    assert run("auto")[0] == ("z", True, "rotate-z-tilted")
    aware = run("aware")  # the variant on its axis; no end-to-end model on any
    assert aware[0] == ("z", True, "rotate-z-tilted")
    assert all(m == ("rotate-z-tilted" if a == "z" and tilted else f"rotate-{a}")
               for a, tilted, m in aware)
    for bad, why in (("rotate-x", "one-axis model"), ("rotate-z-tilted", "one-axis model"),
                     ("nope", "not a loaded model"), ("", "tilted_stages must be")):
        for policy in ("chained", "rotate-xyz"):  # refused before any step, either way
            with pytest.raises(RequestError, match=why) as info:
                ex.run_batch([EpisodeRequest(rotation=ZXZ, policy=policy, tilted_stages=bad)])
            assert info.value.field == "tilted_stages"


def test_split_large_runs_quarter_turns(executor):
    rot = quat_from_axis_angle("y", 2.6)
    rec = executor.run(EpisodeRequest(rotation=rot, sequence="zyz", split_large=True,
                                      steps_per_stage=SPS, seed=2, record="summary"))
    assert [s.axis for s in rec.stages] == ["y", "y"]
    assert [s.angle for s in rec.stages] == pytest.approx([np.pi / 2, 2.6 - np.pi / 2])
    assert rec.trajectory == {} and rec.to_dict()["trajectory"] == {}


def test_initial_pose_is_settled_then_used(executor):
    initial = quat_from_axis_angle("z", 1.0)
    target = quat_mul(quat_from_axis_angle("x", np.pi / 2), initial)
    rec = executor.run(EpisodeRequest(target=target, initial=initial, sequence="zxz",
                                      steps_per_stage=SPS, seed=0))
    assert angle_between(rec.initial, initial) < 0.3  # settled near the requested pose
    assert rec.target == tuple(target)
    assert angle_between(rec.stages[-1].goal, target) < 1e-9


@pytest.mark.parametrize(("fields", "match"), [
    ({}, "exactly one of target and rotation"),
    ({"rotation": ZXZ, "target": ZXZ}, "exactly one"),
    ({"rotation": (0, 0, 0, 0)}, "rotation"),
    ({"rotation": (1, 0, 0)}, "rotation"),
    ({"rotation": ZXZ, "initial": (1, float("nan"), 0, 0)}, "initial"),
    ({"rotation": ZXZ, "steps_per_stage": 0}, "steps_per_stage"),
    ({"rotation": ZXZ, "steps_per_stage": 1001}, "steps_per_stage"),
    ({"rotation": ZXZ, "steps_per_stage": 2.5}, "steps_per_stage"),
    ({"rotation": ZXZ, "budget": 0}, "budget"),
    ({"rotation": ZXZ, "budget": 10**6}, "budget"),
    ({"rotation": ZXZ, "sequence": "zzz"}, "sequence"),
    ({"rotation": ZXZ, "axes": ("z", "x", "z"), "sequence": "zxz"}, "sequence"),
    ({"rotation": ZXZ, "axes": ("z", "x")}, "axes"),
    ({"rotation": ZXZ, "axes": ("z", "w", "z")}, "axes"),
    ({"rotation": ZXZ, "axes": ((1, 1, 0), (0, 0, 1), (1, 1, 0))}, "axes: no primitive"),
    ({"rotation": ZXZ, "axes": ("x", (1, 1, 0), "x")}, "axes: Davenport axes must"),
    ({"rotation": ZXZ, "mode": "loop"}, "mode"),
    ({"rotation": ZXZ, "record": "all"}, "record"),
    ({"rotation": ZXZ, "seed": -1}, "seed"),
    ({"rotation": ZXZ, "policy": "rotate-w"}, "policy"),
])
def test_bad_requests_name_the_field(executor, fields, match):
    with pytest.raises(ValueError, match=match):
        executor.run_batch([EpisodeRequest(rotation=ZXZ, steps_per_stage=SPS),
                            EpisodeRequest(**fields)])


def test_missing_primitive_is_refused_before_running(models):
    only_z = Executor({"rotate-z": models["rotate-z"]})
    with pytest.raises(ValueError, match="sequence: this target needs a stage about x"):
        only_z.run(EpisodeRequest(rotation=ZXZ, sequence="zxz", steps_per_stage=SPS))
    with pytest.raises(ValueError, match="sequence: no sequence reaches"):
        only_z.run(EpisodeRequest(rotation=ZXZ, steps_per_stage=SPS))
    with pytest.raises(ValueError, match="sequence: no primitive for any of its axes"):
        only_z.check(EpisodeRequest(rotation=ZXZ, sequence="xyx"))
    # a goal about z alone needs only the z primitive, under a named sequence or auto
    yaw = (float(np.cos(0.4)), 0.0, 0.0, float(np.sin(0.4)))
    for sequence in ("zxz", "auto"):
        rec = only_z.run(EpisodeRequest(rotation=yaw, sequence=sequence, steps_per_stage=SPS))
        assert [s.axis for s in rec.stages] == ["z"] and rec.steps == SPS
    xz = Executor({k: models[k] for k in ("rotate-x", "rotate-z")})
    assert xz.candidates == ("zxz", "xzx")
    assert xz.run(EpisodeRequest(rotation=ZXZ, steps_per_stage=2)).sequence in xz.candidates


def test_a_one_axis_model_is_no_end_to_end_policy(models, tiny_models, tmp_path):
    """``policy`` runs the whole episode on one model, so a one-axis one (a primitive, a
    chain-aware variant) is refused before any step, as the service refuses it (its 422 is
    this RequestError); an end-to-end model runs."""
    save_untrained(tmp_path / "rotate-z-tilted", "rotate-z-tilted", hidden=32, seed=9)
    legacy = Policy.load(tiny_models / "rotate-y")
    legacy.axis = None  # a manifest from before ``axis`` was recorded: its task tells
    ex = Executor({**models, "rotate-z-tilted": Policy.load(tmp_path / "rotate-z-tilted"),
                   "old-y": legacy})
    for name, axis in (("rotate-z", "z"), ("rotate-x", "x"), ("rotate-z-tilted", "z"),
                       ("old-y", "y")):
        with pytest.raises(RequestError, match=rf"is a one-axis model \(axis {axis}\)") as info:
            ex.run_batch([EpisodeRequest(rotation=ZXZ, policy=name, steps_per_stage=SPS)])
        assert info.value.field == "policy"
        assert str(info.value).endswith("'chained' or one of: rotate-xyz"), str(info.value)
    with pytest.raises(RequestError, match="unknown model 'nope'") as info:
        ex.check(EpisodeRequest(rotation=ZXZ, policy="nope"))
    assert info.value.field == "policy"
    rec = ex.run(EpisodeRequest(rotation=ZXZ, policy="rotate-xyz", steps_per_stage=SPS))
    assert [s.model for s in rec.stages] == ["rotate-xyz"]


def test_one_executor_serves_concurrent_threads(executor):
    """The service calls one executor from a thread pool: each call gets its own envs."""
    from concurrent.futures import ThreadPoolExecutor

    reqs = [EpisodeRequest(rotation=ZXZ, sequence=s, steps_per_stage=SPS, seed=k)
            for k, s in enumerate(("zxz", "xzx", "yxy", "zyz"))]
    alone = [executor.run(r) for r in reqs]
    with ThreadPoolExecutor(4) as pool:
        together = list(pool.map(executor.run, reqs))
    assert all(_same(a, b) for a, b in zip(alone, together, strict=True))


# --------------------------------------------------------------------------- partial primitives
@pytest.fixture(scope="module")
def z_only(tmp_path_factory):
    """Only rotate-z loaded, as shipped today: yaw goals chain, tilt corrections cannot."""
    path = tmp_path_factory.mktemp("z-only") / "rotate-z"
    save_untrained(path, "rotate-z", hidden=16, seed=0)
    return Executor({"rotate-z": Policy.load(path)})


YAW_06 = quat_from_axis_angle("z", 0.6)


def test_re_plan_drops_small_stages_before_asking_for_primitives(z_only):
    """A 0.6 rad yaw left, with a 0.02 rad tilt (the palm's settling does that): z runs."""
    target = np.asarray(quat_mul(YAW_06, quat_from_axis_angle("x", 0.3)))
    current = np.asarray(quat_mul(quat_from_axis_angle("x", 0.32), [1.0, 0.0, 0.0, 0.0]))
    req = EpisodeRequest(target=target.tolist(), mode="converge")
    _, stages = z_only.planner.plan(target, current, req, DEFAULT_RULES.min_stage_angle)
    assert [s.axis for s in stages] == ["z"] and abs(stages[0].angle) > 0.5


def test_converge_with_missing_primitives_ends_as_a_failure_with_a_reason(z_only):
    # Measured with the tiny rotate-z: seed 0's first re-plan needs an x stage over the
    # tolerance; seed 1's re-plans only ever need small ones (the old code raised for both).
    stopped = EpisodeRequest(rotation=YAW_06, mode="converge", steps_per_stage=10, seed=0,
                             record="summary")
    runs_on = EpisodeRequest(rotation=YAW_06, mode="converge", steps_per_stage=10, seed=1,
                             record="summary")
    open_loop = EpisodeRequest(rotation=YAW_06, steps_per_stage=10, seed=2, record="summary")
    a, b, c = z_only.run_batch([stopped, runs_on, open_loop])  # one batch: nothing aborts it
    assert not a.success and a.steps == 10 and len(a.stages) == 1
    assert a.reason is not None and a.reason.startswith("re-plan after stage 1")
    assert "primitive" in a.reason and a.to_dict()["reason"] == a.reason
    assert b.reason is None and b.steps == 30 and all(s.axis == "z" for s in b.stages)
    assert c.reason is None and [s.axis for s in c.stages] == ["z"]
    assert _same(a, z_only.run(stopped)) and _same(b, z_only.run(runs_on))


def test_converge_halves_a_turn_its_primitive_is_measured_to_make_better_in_halves(
        models, tiny_models, tmp_path):
    import shutil

    shutil.copytree(tiny_models / "rotate-z", tmp_path / "rotate-z")  # the fixtures stay clean
    measure_as(tmp_path / "rotate-z", "z", lambda c, t, a: 1.0 if abs(a) < 1.7 else 0.91)
    z = Policy.load(tmp_path / "rotate-z")
    measured = Executor({**models, "rotate-z": z})
    turn = quat_from_axis_angle("z", 2.8)
    req = EpisodeRequest(rotation=turn, sequence="zxz", steps_per_stage=SPS, seed=3,
                         mode="converge")
    rec = measured.run(req)
    whole = decompose(rec.target, rec.initial, "zxz").stages[0]
    assert whole.axis == "z" and abs(whole.angle) > 2.7
    first, second = rec.stages[:2]
    assert first.axis == second.axis == "z" and first.attempt == second.attempt == 0
    assert (first.move, first.part, second.move, second.part) == ("halves", 0, "halves", 1)
    assert first.angle == pytest.approx(whole.angle / 2)
    assert angle_between(np.array(first.goal), np.array(rec.initial)) == pytest.approx(
        abs(whole.angle) / 2)
    # no re-plan between the halves; the plan's last move aims at the target itself (the
    # whole stage's goal, up to the decomposition's rounding)
    assert second.goal == rec.target and angle_between(whole.goal, rec.target) < 1e-9
    # open loop is the paper's chain: it never halves; unmeasured primitives never do
    assert measured.run(replace(req, mode="open_loop")).stages[0].angle == whole.angle
    assert {(st.move, st.part) for st in measured.run(replace(req, mode="open_loop")).stages} \
        == {("whole", 0)}
    assert all(st.move == "hold" for st in rec.stages[2:] if st.angle == 0.0)
    assert Executor(models).run(req).stages[0].angle == pytest.approx(whole.angle)


def test_converge_keeps_off_the_cell_a_move_just_failed_in(models):
    """An untrained model fails every turn: with retries kept off, the move after the first
    failed one is in another (axis, model, angle bin) cell; allowed, it retries that cell."""
    from trainer.chain.stage_table import angle_bin

    ex = Executor(models)
    # seed 4: from where its first stage leaves the cube, the likeliest re-plan turns about z
    # again in the same bin, so only the rule decides whether it may
    body = dict(rotation=quat_from_axis_angle("z", 0.7), sequence="zxz", steps_per_stage=SPS,
                seed=4, mode="converge", budget=4 * SPS, tilted_stages="plain")

    def first_two(rules):
        rec = ex.run(EpisodeRequest(**body, rules=rules))
        assert not rec.stages[0].success and rec.stages[1].attempt == 1  # a re-plan
        return [(s.axis, s.model, angle_bin(s.angle)) for s in rec.stages[:2]]

    failed, after = first_two(None)
    assert failed != after
    failed, after = first_two({"retry_failed": True})
    assert failed == after
