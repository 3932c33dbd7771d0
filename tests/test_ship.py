"""`ship`: a candidate replaces the shipped policy only when it measures better on the
same held-out episodes, and the evaluation reports success by goal-angle bin and drops."""

from __future__ import annotations

import json

import numpy as np
import pytest

from trainer.cli import main
from trainer.evaluation.held_out import (
    ANGLE_BINS,
    REPORT_SEED_BASE,
    SELECTION_SEED_BASE,
    binned_report,
    evaluate_policy,
    evaluation_key,
    record_evaluation,
    seed_range,
    seed_role,
)
from trainer.evaluation.ship import ship
from trainer.policy import Policy, read_manifest, save_untrained
from trainer.readout import READOUT


def test_binned_report_puts_every_episode_in_one_bin():
    angles = np.array([0.0, 0.5, np.pi / 4, 1.6, 2.5, np.pi])
    succ = np.array([1, 1, 0, 1, 0, 0], float)
    err = np.array([0.01, 0.05, 0.9, 0.02, 2.0, 3.0])
    drop = np.array([0, 0, 0, 0, 1, 0], float)
    rows = binned_report(succ, err, angles, drop)
    assert [r["episodes"] for r in rows] == [2, 1, 1, 2]  # pi/4 opens bin 2; pi closes bin 4
    assert rows[0]["success_rate"] == 1.0 and rows[1]["success_rate"] == 0.0
    assert rows[3]["drop_rate"] == 0.5 and rows[3]["mean_angle_error"] == 2.5
    assert len(rows) == len(ANGLE_BINS) - 1


def test_evaluation_reports_bins_and_drops_that_add_up(tmp_path):
    save_untrained(tmp_path / "m", "rotate-z", seed=3)
    res = evaluate_policy(tmp_path / "m", episodes=6)
    assert sum(b["episodes"] for b in res["bins"]) == 6
    assert 0.0 <= res["drop_rate"] <= 1.0
    weighted = sum(b["episodes"] * b["success_rate"] for b in res["bins"] if b["episodes"])
    assert abs(weighted / 6 - res["success_rate"]) < 1e-12


def test_a_recorded_first_seed_names_its_range_and_manifest_key(tmp_path):
    """One lookup from a result's first seed to its role: evaluate labels, record files and
    ship reads back by it."""
    assert seed_range(SELECTION_SEED_BASE, 4) == [SELECTION_SEED_BASE, SELECTION_SEED_BASE + 3]
    assert seed_role(SELECTION_SEED_BASE) == "selection"
    assert seed_role(REPORT_SEED_BASE) == "report"
    assert seed_role(REPORT_SEED_BASE + 1) is None
    assert evaluation_key(SELECTION_SEED_BASE) == "selection_evaluations"
    assert evaluation_key(REPORT_SEED_BASE) == "evaluations"
    with pytest.raises(ValueError, match="report seeds"):
        evaluation_key(7)
    save_untrained(tmp_path / "m", "rotate-z", seed=3)
    sha = read_manifest(tmp_path / "m")["sha256"]
    with pytest.raises(ValueError, match="from seed 7"):
        record_evaluation(tmp_path / "m", {"sha256": sha, "task": "rotate-z", "seeds": [7, 9]})
    res = evaluate_policy(tmp_path / "m", episodes=2, seed_base=SELECTION_SEED_BASE)
    assert res["seed_range"] == "selection" and res["seeds"] == seed_range(SELECTION_SEED_BASE, 2)
    record_evaluation(tmp_path / "m", res)
    assert read_manifest(tmp_path / "m")["selection_evaluations"]["rotate-z"] == res


def _as_candidate(run, seed):
    save_untrained(run / "candidate", "rotate-z", seed=seed)


def test_ship_keeps_the_better_policy(tmp_path, monkeypatch):
    run = tmp_path / "rotate-z"
    _as_candidate(run, seed=1)
    first = ship(run, episodes=4)
    assert first["shipped"] and first["previous"] is None
    shipped = read_manifest(run)
    assert shipped["sha256"] == first["candidate"]["sha256"]
    assert shipped["evaluations"]["rotate-z"]["bins"], "the shipped manifest carries its report"
    # chosen on the selection seeds, its figure measured on report seeds that chose nothing
    chose, report = shipped["selection_evaluations"]["rotate-z"], shipped["evaluations"]["rotate-z"]
    assert chose["seeds"] == [SELECTION_SEED_BASE, SELECTION_SEED_BASE + 3]
    assert report["seeds"] == [REPORT_SEED_BASE, REPORT_SEED_BASE + 3]
    assert report["readout"] == chose["readout"] == READOUT
    assert first["report"]["seeds"] == report["seeds"]
    Policy.load(run)  # loadable, hash checked
    # an equally good candidate with a larger error is not shipped: make the comparison decide
    import trainer.evaluation.ship as ship_mod

    _as_candidate(run, seed=2)
    results = {first["candidate"]["sha256"]: (0.5, 0.3)}

    def fake_eval(model_dir, episodes, workers, seed_base):
        sha = read_manifest(model_dir)["sha256"]
        rate, err = results.get(sha, (0.5, 0.9))
        return {"task": "rotate-z", "sha256": sha, "success_rate": rate, "episodes": episodes,
                "mean_angle_error": err, "seeds": [seed_base, seed_base + episodes - 1],
                "bins": [], "drop_rate": 0.0, "readout": READOUT}

    monkeypatch.setattr(ship_mod, "evaluate_policy", fake_eval)
    monkeypatch.setattr(ship_mod, "_recorded", lambda *a: None)
    second = ship(run, episodes=4)
    assert not second["shipped"] and read_manifest(run)["sha256"] == first["candidate"]["sha256"]
    results[read_manifest(run / "candidate")["sha256"]] = (0.75, 0.9)
    assert ship(run, episodes=4)["shipped"]
    assert read_manifest(run)["sha256"] == read_manifest(run / "candidate")["sha256"]


def test_ship_through_the_cli_without_a_candidate_is_a_clear_error(tmp_path, capsys):
    assert main(["ship", "--run", str(tmp_path / "nothing")]) == 2
    assert "no candidate policy" in capsys.readouterr().err


def test_a_second_ship_reuses_the_recorded_evaluation(tmp_path, monkeypatch):
    run = tmp_path / "rotate-z"
    _as_candidate(run, seed=1)
    ship(run, episodes=3)
    import trainer.evaluation.ship as ship_mod

    def boom(*a, **k):
        raise AssertionError("measured again although the record matches")

    monkeypatch.setattr(ship_mod, "evaluate_policy", boom)
    result = ship(run, episodes=3)
    assert not result["shipped"]  # same weights: not better than itself
    recorded = json.loads((run / "manifest.json").read_text())["evaluations"]["rotate-z"]
    assert recorded["episodes"] == 3


def test_a_later_snapshot_that_measures_better_ships_in_place_of_the_candidate(
        tmp_path, monkeypatch, capsys):
    """The candidate is chosen on 20-episode tests and sticks; --snapshots N lets the
    run's last snapshots compete on the same held-out episodes."""
    import trainer.evaluation.ship as ship_mod

    run = tmp_path / "rotate-z"
    _as_candidate(run, seed=1)
    for steps, seed in ((1000, 4), (2000, 5), (3000, 6)):
        save_untrained(run / "snapshots" / f"{steps:09d}", "rotate-z", seed=seed)
    sha = {d: read_manifest(run / d)["sha256"] for d in
           ("candidate", "snapshots/000001000", "snapshots/000002000", "snapshots/000003000")}
    rates = {sha["candidate"]: 0.6, sha["snapshots/000001000"]: 0.9,
             sha["snapshots/000002000"]: 0.8, sha["snapshots/000003000"]: 0.7}
    seen = []

    def fake_eval(model_dir, episodes, workers, seed_base):
        h = read_manifest(model_dir)["sha256"]
        seen.append(h)
        return {"task": "rotate-z", "sha256": h, "success_rate": rates.get(h, 0.5),
                "episodes": episodes, "mean_angle_error": 0.1,
                "seeds": [seed_base, seed_base + episodes - 1], "bins": [], "drop_rate": 0.0,
                "readout": READOUT}

    monkeypatch.setattr(ship_mod, "evaluate_policy", fake_eval)
    monkeypatch.setattr(ship_mod, "_recorded", lambda *a: None)
    result = ship(run, episodes=4, snapshots=2)  # the last two: 2000 and 3000, not 1000
    assert sha["snapshots/000001000"] not in seen
    assert result["shipped"] and result["source"] == "snapshots/000002000"
    assert read_manifest(run)["sha256"] == sha["snapshots/000002000"]
    assert read_manifest(run)["name"] == "rotate-z"
    Policy.load(run)  # the shipped copy loads, hash checked
    assert [c["source"] for c in result["contenders"]] == [
        "candidate", "snapshots/000003000", "snapshots/000002000"]
    assert main(["ship", "--run", str(run), "--episodes", "4", "--snapshots", "3"]) == 0
    out = capsys.readouterr().out
    assert "best: snapshots/000001000" in out and "shipped snapshots/000001000" in out
    assert read_manifest(run)["sha256"] == sha["snapshots/000001000"]


def test_a_shipped_chain_aware_variant_is_replaced_only_when_asked(tmp_path, monkeypatch, capsys):
    """Its own task does not rank it in the chain: a better own-task score is recorded, and
    the shipped policy stays until --replace-chain-aware says the chain was measured."""
    import trainer.evaluation.ship as ship_mod

    run = tmp_path / "rotate-z-tilted"
    save_untrained(run / "candidate", "rotate-z-tilted", seed=1)
    assert ship(run, episodes=2)["shipped"]  # nothing shipped yet: it ships
    first = read_manifest(run)["sha256"]
    save_untrained(run / "candidate", "rotate-z-tilted", seed=2)
    rates = {first: 0.5, read_manifest(run / "candidate")["sha256"]: 0.9}

    def fake_eval(model_dir, episodes, workers, seed_base):
        h = read_manifest(model_dir)["sha256"]
        return {"task": "rotate-z-tilted", "sha256": h, "success_rate": rates[h],
                "episodes": episodes, "mean_angle_error": 0.1,
                "seeds": [seed_base, seed_base + episodes - 1], "bins": [], "drop_rate": 0.0,
                "readout": READOUT}

    monkeypatch.setattr(ship_mod, "evaluate_policy", fake_eval)
    monkeypatch.setattr(ship_mod, "_recorded", lambda *a: None)
    assert main(["ship", "--run", str(run), "--episodes", "2"]) == 0
    out = capsys.readouterr().out
    assert "chain-aware and the chain decides" in out
    assert read_manifest(run)["sha256"] == first
    chosen_on = read_manifest(run / "candidate")["selection_evaluations"]["rotate-z-tilted"]
    assert chosen_on["success_rate"] == 0.9  # measured and recorded all the same
    assert main(["ship", "--run", str(run), "--episodes", "2", "--replace-chain-aware"]) == 0
    assert read_manifest(run)["sha256"] == read_manifest(run / "candidate")["sha256"] != first
