"""``python -m trainer robustness``: the served chain's defaults, the suite, its outputs."""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import pytest

from service.schemas import EpisodeBody
from trainer.chain.executor import Executor
from trainer.evaluation import robustness
from trainer.evaluation.runners import InProcessRunner, load_models
from trainer.hand.perturbation import SUBSTEPS


def test_served_defaults_are_the_services():
    fields = EpisodeBody.model_fields
    for name, value in robustness.SERVED.items():
        assert fields[name].default == value, name


def test_suite_has_the_issues_conditions():
    c = robustness.CONDITIONS
    assert c["nominal"].is_identity
    assert c["friction-x0.7"].friction_scale == 0.7 and c["mass-x1.5"].mass_scale == 1.5
    assert c["obs-noise-0.01"].obs_qpos_std == 0.01 and c["cube-quat-noise-0.02"].obs_cube_quat_std
    for ms in (10, 20, 30, 40, 60):
        assert c[f"delay-{ms}ms"].delay_total_substeps * 2 == ms
    assert c["delay-40ms"].delay_steps == 1 and c["delay-60ms"].delay_substeps == SUBSTEPS // 2
    with pytest.raises(ValueError, match="known: nominal"):
        robustness.parse_conditions("nominal,latency")


def test_goals_are_uniform_seeded_and_shared_by_the_conditions():
    goals = robustness.uniform_goals(4000, 0)
    assert np.allclose(np.linalg.norm(goals, axis=1), 1.0) and np.all(goals[:, 0] >= 0)
    assert np.array_equal(goals, robustness.uniform_goals(4000, 0))
    assert not np.array_equal(goals[:5], robustness.uniform_goals(5, 1))
    # Haar: the rotation angle 2 acos|w| has density (1 - cos t) / pi, mean pi/2 + 2/pi
    angles = 2 * np.arccos(np.clip(goals[:, 0], -1, 1))
    assert angles.mean() == pytest.approx(np.pi / 2 + 2 / np.pi, abs=0.03)
    jobs = robustness.build_jobs(goals[:3], ["nominal", "delay-40ms"], 0)
    assert [j.request.seed for j in jobs[:3]] == [j.request.seed for j in jobs[3:]]
    assert jobs[0].request.perturbation is None and jobs[3].request.perturbation_spec() == \
        robustness.CONDITIONS["delay-40ms"]
    assert jobs[0].request.mode == "converge" and jobs[0].request.sequence == "zyz"


def test_success_and_drops_are_the_records_own(tiny_models, tmp_path):
    """A runner whose records say success with a large angle error, or a drop: counted as
    said, nothing recomputed."""
    def runner(requests: list[Any]) -> list[dict[str, Any]]:
        return [{"success": r.seed % 2 == 0, "dropped": r.seed % 2 == 1, "steps": 7,
                 "angle_error": 3.0, "reason": None} for r in requests]

    doc = robustness.run_robustness(tiny_models, runner, tmp_path, goals=6, seed=0,
                                    conditions=["nominal", "kp-x0.8"], progress=False)
    for s in doc["summary"]:
        assert (s["episodes"], s["successes"], s["drops"], s["median_steps_success"]) == \
            (6, 3, 3, 7)
        assert s["ci95"][0] < 0.5 < s["ci95"][1]
    assert not doc["plot"]  # no delay condition, no plot


def test_a_real_run_writes_resumes_and_keeps_committed_results(tiny_models, tmp_path,
                                                                monkeypatch):
    monkeypatch.setitem(robustness.SERVED, "steps_per_stage", 8)
    runner = InProcessRunner(tiny_models)
    doc = robustness.run_robustness(tiny_models, runner, tmp_path, goals=2, seed=3,
                                    conditions=["nominal", "delay-20ms"], progress=False)
    assert doc["meta"]["complete"] and doc["plot"]
    for name in ("robustness.json", "robustness.md", "robustness_delay.png",
                 "episodes.jsonl.gz", "journal.jsonl"):
        assert (tmp_path / name).is_file(), name
    saved = json.loads((tmp_path / "robustness.json").read_text())
    assert [s["condition"] for s in saved["summary"]] == ["nominal", "delay-20ms"]
    # each row is the executor's own record of that request
    jobs = robustness.build_jobs(robustness.uniform_goals(2, 3), ["nominal", "delay-20ms"], 3)
    records = Executor(load_models(tiny_models)).run_batch([j.request for j in jobs])
    rows = robustness.read_rows(tmp_path / "episodes.jsonl.gz")
    assert [(r["success"], r["dropped"], r["steps"]) for r in rows] == \
        [(x.success, x.dropped, x.steps) for x in records]
    assert records[0].steps != records[2].steps or records[0].angle_error != \
        records[2].angle_error  # the delay changed the episode

    def refuse(requests: list[Any]) -> list[dict[str, Any]]:
        raise AssertionError("a rerun must reuse every episode")

    again = robustness.run_robustness(tiny_models, refuse, tmp_path, goals=2, seed=3,
                                      conditions=["nominal", "delay-20ms"], progress=False)
    assert again["summary"] == doc["summary"]
    monkeypatch.setattr(robustness, "tracked_by_git", lambda path: True)
    with pytest.raises(FileExistsError, match="--force"):
        robustness.check_out_dir(tmp_path, force=False)
    robustness.check_out_dir(tmp_path, force=True)
