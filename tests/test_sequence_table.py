"""The sequence table: how each sequence's first plans fare as converge episodes (#37).

Its fit, its file, where it applies, and that a real converge episode's first plan (and
nothing else) follows it, on real MuJoCo with real untrained checkpoints."""

from __future__ import annotations

import json
import math
import shutil
from dataclasses import replace

import numpy as np
import pytest
from stage_tables import flat, measure_as

from trainer.chain.executor import Executor
from trainer.chain.request import EpisodeRequest
from trainer.chain.rules import DEFAULT_RULES
from trainer.chain.sequence_table import (
    TABLE_FILE,
    SequenceTableError,
    episode_config,
    fit_shift,
    fit_table,
    load_sequence_table,
    logit,
    parse_sequence_table,
    sigmoid,
    table_path,
    write_sequence_table,
)
from trainer.evaluation.runners import available_models
from trainer.policy import Policy, save_untrained
from trainer.rotation.quaternion import quat_from_axis_angle, quat_mul

DEFAULT_MARGIN = DEFAULT_RULES.route_margin
GOAL = quat_mul(quat_from_axis_angle("z", 0.7),
                quat_mul(quat_from_axis_angle("y", 1.1), quat_from_axis_angle("z", -0.5)))


def _request(**kw) -> EpisodeRequest:
    base = {"rotation": [float(v) for v in GOAL], "sequence": "auto", "mode": "converge",
            "tilted_stages": "aware", "steps_per_stage": 8, "seed": 3, "record": "summary"}
    return EpisodeRequest(**{**base, **kw})


def test_the_fitted_shift_makes_the_scores_average_to_the_target():
    ps = [0.5, 0.8, 0.9, 0.99]
    for target in (0.3, 0.8, 0.95):
        b = fit_shift(ps, target)
        assert np.mean([sigmoid(logit(p) + b) for p in ps]) == pytest.approx(target, abs=1e-6)
    assert fit_shift(ps, 1.0) == 10.0 and fit_shift(ps, 0.0) == -10.0  # bounded
    assert sigmoid(logit(1.0)) < 1.0 and math.isfinite(logit(0.0))


def test_a_sequence_that_recovers_better_is_shifted_up_and_a_thin_one_reads_as_the_pool():
    recovers = [(0.8, True, False)] * 95 + [(0.8, False, True)] * 5
    drops = [(0.9, True, False)] * 88 + [(0.9, False, True)] * 12
    thin = [(0.7, False, True)] * 2
    t = fit_table({"zyz": recovers, "xyx": drops, "yzy": thin}, {"rotate-z": "a" * 64},
                  {"mode": "converge"}, prior=20.0)
    assert t.rows["zyz"].shift > t.rows["xyx"].shift
    assert t.calibrated("zyz", 0.8) > t.calibrated("xyx", 0.9)  # the ranking flips
    # two failures against 20 pseudo-episodes at the pool: much nearer the pool than -10
    assert t.pooled_shift - 1.0 < t.rows["yzy"].shift < t.pooled_shift
    own = fit_table({"yzy": thin, "zyz": recovers}, {}, {}, prior=0.0)
    assert own.rows["yzy"].shift == -10.0  # without the prior, its own two failures
    assert t.calibrated("zxz", 0.8) == pytest.approx(sigmoid(logit(0.8) + t.pooled_shift))
    with pytest.raises(ValueError, match="prior"):
        fit_table({"zyz": recovers}, {}, {}, prior=-1.0)
    with pytest.raises(ValueError, match="no episodes"):
        fit_table({"zyz": []}, {}, {}, prior=1.0)


def test_the_file_round_trips_and_a_bad_one_is_refused(tmp_path):
    t = fit_table({"zyz": [(0.8, True, False), (0.7, False, True)]}, {"rotate-z": "a" * 64},
                  {"mode": "converge"}, prior=5.0, meta={"seed": 2})
    (tmp_path / "rotate-z").mkdir()
    path = write_sequence_table(tmp_path, t)
    assert path == tmp_path / TABLE_FILE
    back = load_sequence_table([tmp_path / "rotate-z"])
    assert back is not None and back.digest == t.digest and back.rows == t.rows
    assert back.meta["seed"] == 2
    doc = json.loads(path.read_text())
    doc["sequences"]["zyz"]["succeeded"] = 5
    with pytest.raises(SequenceTableError, match="more outcomes"):
        parse_sequence_table(doc)
    doc["sequences"]["zyz"] = {"episodes": 2}
    with pytest.raises(SequenceTableError, match="malformed"):
        parse_sequence_table(doc)
    with pytest.raises(SequenceTableError, match="not a sequence table"):
        parse_sequence_table({"format": 9})
    path.write_text("{")
    with pytest.raises(SequenceTableError, match="not JSON"):
        load_sequence_table([tmp_path / "rotate-z"])
    other = tmp_path / "elsewhere" / "rotate-x"
    other.mkdir(parents=True)
    assert table_path([tmp_path / "rotate-z", other]) is None  # models living apart


@pytest.fixture(scope="module")
def measured(tiny_models, tmp_path_factory):
    """The tiny primitives, each measured flat, in one models directory of their own."""
    root = tmp_path_factory.mktemp("seq-models")
    for d in sorted(tiny_models.iterdir()):
        shutil.copytree(d, root / d.name)
        measure_as(root / d.name, d.name[-1], flat(0.9))
    return root


def _models(root) -> dict[str, Policy]:
    return {d.name: Policy.load(d) for d in sorted(root.iterdir()) if d.is_dir()}


def _calibrating(root, favour: str, executor: Executor, req: EpisodeRequest) -> None:
    """A table for ``executor``'s models and ``req``'s setting that favours ``favour``."""
    planner = executor.planner
    models = {n: p.sha256 for n, p in executor.models.items()}
    rows = {s: [(0.9, s == favour, False)] * 50 for s in planner.candidates}
    table = fit_table(rows, models, episode_config(req), prior=0.0)
    assert planner.hashes() == set(models.values())
    write_sequence_table(root, table)


def test_the_table_applies_only_to_its_models_and_setting(measured, tmp_path):
    executor = Executor(_models(measured))
    req = _request()
    _calibrating(measured, "yzy", executor, req)
    try:
        executor = Executor(_models(measured))
        planner = executor.planner
        assert planner.calibration(req) is not None
        assert planner.calibration(replace(req, steps_per_stage=9)) is None
        assert planner.calibration(replace(req, rules={"route_margin": 0.1})) is None
        assert planner.calibration(replace(req, rules={"action_smoothing": 0.6})) is None
        assert planner.calibration(replace(req, rules={"action_smoothing": 0.0})) is not None
        assert planner.calibration(replace(req, mode="open_loop")) is None
        save_untrained(tmp_path / "rotate-x", "rotate-x", hidden=32, seed=11)  # retrained
        swapped = _models(measured)
        swapped["rotate-x"] = Policy.load(tmp_path / "rotate-x")
        assert Executor(swapped).planner.sequences is None  # its folder holds no table
        mixed = _planner_of(swapped, measured)
        assert mixed.calibration(req) is None  # a table of other weights
        # an evaluation digest names the table beside the models it measured
        keys = available_models(measured)
        assert all(f"+sequences:{planner.sequences.digest}" in m["digest_key"]
                   for m in keys.values())
    finally:
        (measured / TABLE_FILE).unlink()
    assert all("+sequences" not in m["digest_key"] for m in available_models(measured).values())


def test_the_shipped_table_applies_to_the_served_auto_request():
    """The table beside the shipped models calibrates what ``/episode`` runs with
    ``sequence: auto``, though it was measured before rules it does not name (each at the
    default that keeps its episodes), and not a request that changes one of them."""
    from pathlib import Path

    from trainer.chain.sequence_table import completed
    from trainer.evaluation.robustness import SERVED

    models = Path(__file__).resolve().parents[1] / "models"
    table = load_sequence_table([models / "rotate-z"])
    assert table is not None
    from trainer.evaluation.runners import load_models

    planner = Executor(load_models(models)).planner  # every shipped model, as served
    req = EpisodeRequest(rotation=[1.0, 0, 0, 0], **{**SERVED, "sequence": "auto"})
    assert planner.calibration(req) is not None
    assert planner.calibration(replace(req, rules={"action_smoothing": 0.6})) is None
    older = {**table.config, "rules": {k: v for k, v in table.config["rules"].items()
                                      if k != "route_margin"}}
    assert completed(older) == completed(table.config)


def _planner_of(models, root):
    from trainer.chain.planner import Planner, select_handover, select_primitives, select_tilted

    return Planner(select_primitives(models), None, select_tilted(models),
                   select_handover(models), load_sequence_table([root / "rotate-z"]))


@pytest.mark.parametrize("favour", ["yzy", "xzx"])
def test_a_real_converge_episode_starts_the_sequence_the_table_favours(measured, favour):
    """On flat tables every z-y-z-shaped goal would start zyz (fewest stages first, ties
    the earlier); a table whose measured episodes favour another sequence makes "auto"'s
    converge episode start that one, and leaves open loop and a named sequence alone."""
    def load() -> Executor:
        return Executor(_models(measured))

    req = _request()
    before = load().run(req)
    open_before = load().run(replace(req, mode="open_loop"))
    fixed_before = load().run(replace(req, sequence="zyz"))
    assert before.sequence != favour
    _calibrating(measured, favour, load(), req)
    try:
        executor = load()
        assert executor.run(req).sequence == favour
        assert executor.run(replace(req, mode="open_loop")).to_dict() == open_before.to_dict()
        assert executor.run(replace(req, sequence="zyz")).to_dict() == fixed_before.to_dict()
    finally:
        (measured / TABLE_FILE).unlink()


@pytest.mark.slow
def test_the_command_measures_fits_writes_and_a_second_run_reuses_every_episode(
        measured, tmp_path, monkeypatch, capsys):
    """Real episodes of two sequences' first plans on three goals: the table beside the
    models, its counts the episodes' own, and a second run (or a refit) runs nothing."""
    from trainer.cli import main
    from trainer.evaluation import robustness, sequence_tables

    monkeypatch.setitem(robustness.SERVED, "steps_per_stage", 8)
    runs, out = tmp_path / "runs", tmp_path / "out"
    argv = ["sequence-table", "--models", str(measured), "--goals", "3", "--seed", "5",
            "--sequences", "zyz,xyx", "--runs", str(runs), "--out", str(out), "--workers",
            "1", "--no-progress", "--prior", "4"]
    try:
        assert main(argv) == 0
        table = load_sequence_table([measured / "rotate-z"])
        assert table is not None and sorted(table.rows) == ["xyx", "zyz"]
        assert table.config["steps_per_stage"] == 8 and table.meta["seed"] == 5
        assert sorted(table.models.values()) == sorted(
            Executor(_models(measured)).planner.hashes())
        for seq in ("zyz", "xyx"):
            rows = robustness.read_rows(runs / seq / robustness.ROWS)
            assert table.rows[seq].episodes == 3
            assert table.rows[seq].succeeded == sum(r["success"] for r in rows)
            assert table.rows[seq].dropped == sum(r["dropped"] for r in rows)
        summary = json.loads((out / "sequence_table.json").read_text())
        assert sum(summary["auto_starts_before"].values()) == 3
        assert (out / "sequence_table.md").read_text().count("| zyz |") == 1

        def refuse(requests, *args, **kwargs):
            if requests:
                raise AssertionError("a second run must reuse every episode")

        monkeypatch.setattr(robustness, "run_requests", refuse)
        assert main(argv) == 0  # the fixed sequences' rows do not name the table
        assert main([*argv, "--no-run"]) == 0
        assert load_sequence_table([measured / "rotate-z"]).digest == table.digest
        capsys.readouterr()
        assert main([*argv, "--sequences", "zyz,abc"]) != 0
        assert "abc not among" in capsys.readouterr().err
        assert sequence_tables.DEFAULT_SEED == 2  # robustness seed 1 chose the rules
    finally:
        (measured / TABLE_FILE).unlink(missing_ok=True)


def test_a_first_plan_keeps_the_best_measured_sequence_unless_another_is_clearly_likelier(
        measured):
    """On flat tables every three-stage plan scores alike; the sequence whose episodes
    succeeded most often starts unless another's calibrated score beats it by the rules'
    route margin, the margin a re-plan keeps its route by."""
    from trainer.chain.sequence_table import SequenceRow, SequenceTable

    planner = Executor(_models(measured)).planner
    req = _request()
    start = np.array([1.0, 0.0, 0.0, 0.0])
    target = np.asarray(GOAL)
    raw = planner.plan_scores(target, start, planner.candidates, "aware")
    assert len(set(np.round(list(raw.values()), 9))) == 1  # all alike: ties go to the first

    def first(yzy_shift: float) -> str:
        rows = {"zyz": SequenceRow(100, 99, 1, 0.7, 0.0),
                "yzy": SequenceRow(100, 60, 30, 0.7, yzy_shift)}
        models = {str(i): h for i, h in enumerate(sorted(planner.hashes()))}
        planner.sequences = SequenceTable(models, episode_config(req), rows, 0.0)
        return planner.plan(target, start, req, calibrate=True, tilted="aware")[0]

    p = raw["yzy"]
    assert sigmoid(logit(p) + 0.1) - p < DEFAULT_MARGIN
    assert first(0.1) == "zyz"  # likelier by less than the margin: the incumbent stays
    assert sigmoid(logit(p) + 1.0) - p > DEFAULT_MARGIN
    assert first(1.0) == "yzy"
    assert planner.plan(target, start, req, tilted="aware")[0] == planner.candidates[0]
