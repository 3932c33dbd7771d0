"""Stage-start measurement: the tilt metric, per-stage reading of real chained episodes, the CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest

from trainer.evaluation import start_poses as sp
from trainer.rotation.quaternion import (
    angle_between,
    quat_from_axis_angle,
    quat_mul,
    tilt,
    tipped,
)


@pytest.mark.parametrize(("quat", "expected"), [
    (quat_from_axis_angle("x", 0.3), 0.3),
    (quat_from_axis_angle("y", -0.7), 0.7),
    (quat_from_axis_angle("x", np.pi / 4), np.pi / 4),
    (quat_from_axis_angle("x", np.pi / 2), 0.0),  # another face flat
    (quat_from_axis_angle("z", 2.0), 0.0),  # yaw keeps it flat
    (quat_mul(quat_from_axis_angle("z", 1.0), quat_from_axis_angle("y", np.pi + 0.2)), 0.2),
    # a body diagonal vertical: on a corner, the largest tilt there is
    (quat_mul(quat_from_axis_angle("x", np.arctan(np.sqrt(0.5))),
              quat_from_axis_angle("y", np.pi / 4)), np.arccos(1 / np.sqrt(3))),
])
def test_tilt_is_the_angle_to_the_nearest_face_down_pose(quat, expected):
    assert tilt(quat) == pytest.approx(expected, abs=1e-9)


@pytest.mark.parametrize(("quat", "expected", "off_start"), [
    (quat_from_axis_angle("z", 2.0), 0.0, False),  # any yaw: every primitive's start
    (quat_from_axis_angle("x", 0.2), 0.2, False),  # the palm's own settling tilt
    (quat_from_axis_angle("x", 0.8), 0.8, True),  # on an edge
    (quat_from_axis_angle("y", np.pi / 2), np.pi / 2, True),  # flat, but on a side face
    (quat_mul(quat_from_axis_angle("z", 1.0), quat_from_axis_angle("x", -np.pi / 2)),
     np.pi / 2, True),
    (quat_from_axis_angle("x", np.pi), np.pi, True),  # upside down
])
def test_tipped_tells_the_faces_apart_and_routes_what_tilt_calls_flat(quat, expected,
                                                                      off_start):
    from trainer.chain.planner import starts_tilted

    assert tipped(quat) == pytest.approx(expected, abs=1e-7)
    assert tipped(-quat) == pytest.approx(expected, abs=1e-7)  # q and -q: one orientation
    assert starts_tilted(quat) is off_start


@pytest.fixture(scope="module")
def zxz_record(tiny_models):
    from trainer.chain.executor import Executor
    from trainer.chain.request import EpisodeRequest
    from trainer.evaluation.runners import load_models

    rotation = quat_mul(quat_from_axis_angle("z", 0.6),
                        quat_mul(quat_from_axis_angle("x", 0.9), quat_from_axis_angle("z", -0.5)))
    request = EpisodeRequest(rotation=tuple(rotation), seed=3, sequence="zxz",
                             record="full", steps_per_stage=20)
    return Executor(load_models(tiny_models)).run(request).to_dict()


def test_stage_starts_read_each_stage_where_the_previous_one_left_the_cube(zxz_record):
    rows = sp.stage_starts(zxz_record)
    stages = zxz_record["stages"]
    assert [r["axis"] for r in rows] == [s["axis"] for s in stages] == ["z", "x", "z"]
    quats = np.asarray(zxz_record["trajectory"]["quaternion"])
    obs = np.asarray(zxz_record["trajectory"]["observation"])
    t = 0
    nominal = np.asarray(zxz_record["initial"])
    for row, stage in zip(rows, stages, strict=True):
        assert row["offset"] == pytest.approx(float(angle_between(quats[t], nominal)))
        assert row["tilt"] == pytest.approx(tilt(quats[t]))
        assert row["tipped"] == pytest.approx(tipped(quats[t]))
        assert row["spin"] == pytest.approx(float(np.linalg.norm(obs[t, 51:54])))
        moved = obs[t, :24] - obs[0, :24]
        assert row["hand"] == pytest.approx(float(np.sqrt(np.mean(moved**2))))
        assert row["fingers"] == pytest.approx(float(np.sqrt(np.mean(obs[t, 24:48] ** 2))))
        assert row["success"] == stage["success"]
        t += stage["steps"]
        nominal = np.asarray(stage["goal"])
    assert rows[0]["offset"] < 1e-9  # the first stage starts where the plan started
    assert rows[1]["offset"] > 0.0  # an untrained z stage does not reach its goal
    assert rows[0]["hand"] == 0.0 and rows[1]["hand"] > 0.01  # 20 steps moved the fingers


def test_stage_starts_need_observations(zxz_record):
    slim = {**zxz_record, "trajectory": {"quaternion": zxz_record["trajectory"]["quaternion"]}}
    with pytest.raises(ValueError, match="record='full'"):
        sp.stage_starts(slim)


def test_success_by_thirds_ranks_stages_by_the_quantity():
    rows = [{"hand": h, "success": ok} for h, ok in
            [(0.3, False), (0.0, True), (0.2, True), (0.1, True), (0.25, False), (0.05, True)]]
    thirds = sp.success_by_thirds(rows, "hand")
    assert [(t["from"], t["to"], t["n"], t["success"]) for t in thirds] == [
        (0.0, 0.05, 2, 1.0), (0.1, 0.2, 2, 1.0), (0.25, 0.3, 2, 0.0)]
    assert sp.success_by_thirds(rows[:1], "hand") == [
        {"from": 0.3, "to": 0.3, "n": 1, "success": 0.0}]


def test_histogram_keeps_overflow_in_the_last_bin():
    h = sp.histogram([0.0, 0.5, 7.0, 100.0], "spin")
    assert sum(h["counts"]) == h["n"] == 4
    assert h["counts"][-1] == 2 and h["counts"][0] == 1


@pytest.mark.slow
def test_cli_writes_histograms_for_every_stage_and_training_start(tiny_models, tmp_path, capsys):
    from trainer.cli import main

    out = tmp_path / "sp"
    assert main(["start-poses", "--models", str(tiny_models), "--sequences", "zxz",
                 "--limit", "2", "--training-episodes", "3", "--out", str(out),
                 "--no-progress"]) == 0
    data = json.loads((out / "start_poses.json").read_text())
    assert (out / "start_poses.png").stat().st_size > 1000
    groups = data["groups"]
    assert set(groups) == {"xyz zxz stage 1 (z)", "xyz zxz stage 2 (x)", "xyz zxz stage 3 (z)",
                           "rotate-x training start", "rotate-y training start",
                           "rotate-z training start"}
    assert all(g["tilt"]["n"] == 2 for k, g in groups.items() if "stage" in k)
    assert groups["rotate-z training start"]["spin"]["n"] == 3
    assert groups["rotate-z training start"]["hand"]["n"] == 3
    assert groups["xyz zxz stage 1 (z)"]["hand"]["p90"] == 0.0  # the settled reset itself
    # every primitive trained upright: its own z axis within the settling tilt
    assert groups["rotate-z training start"]["tipped"]["p90"] < 0.3
    assert set(data["meta"]["models"]) == {"rotate-x", "rotate-y", "rotate-z"}
    assert sum(t["n"] for t in groups["xyz zxz stage 2 (x)"]["success_by_hand"]) == 2
    printed = capsys.readouterr().out
    assert "stage 3 (z)" in printed and "stage success by hand third" in printed


def test_cli_refuses_a_selection_without_cases(tiny_models, tmp_path, capsys):
    from trainer.cli import main

    assert main(["start-poses", "--models", str(tiny_models), "--sequences", "abc",
                 "--out", str(tmp_path)]) == 2
    assert "no test cases" in capsys.readouterr().err


@pytest.mark.slow
def test_every_stage_runs_on_its_plain_primitive_whatever_else_is_loaded(tiny_models):
    """The paper's chain: with rotate-xyz loaded, "auto" would hand it the tilted stages and
    measure a hybrid's starts instead."""
    from trainer.evaluation.runners import InProcessRunner
    from trainer.evaluation.testset import load_testset

    inner = InProcessRunner(tiny_models)
    asked = []

    def runner(requests):
        asked.extend(requests)
        return inner(requests)

    cases = [c for c in load_testset(limit=1) if c.sequence == "zxz" and c.n_rotations == 3]
    sp.measure(cases, runner, progress=False)
    assert asked and {r.tilted_stages for r in asked} == {"plain"}
