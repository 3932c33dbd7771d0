"""Figures over training seeds (#38): the stratified bootstrap, the per-seed tables, the
command."""

from __future__ import annotations

import json

import numpy as np
import pytest

from trainer.cli import main
from trainer.evaluation.intervals import wilson
from trainer.evaluation.over_seeds import (
    SeedCounts,
    over_seeds,
    parse_tables,
    table_over_seeds,
)


def test_one_seed_is_an_interval_over_its_cases():
    one = over_seeds([SeedCounts(0, (180,), (200,))])
    lo, hi = wilson(180, 200)
    assert one.mean == 0.9 and one.lo < 0.9 < one.hi
    assert abs(one.lo - lo) < 0.015 and abs(one.hi - hi) < 0.015
    assert one.to_dict()["interval"] == "bootstrap over cases (one seed)"


def test_spread_seeds_widen_the_interval_beyond_their_cases():
    seeds = [SeedCounts(k, (wins,), (200,)) for k, wins in enumerate((160, 190, 198))]
    over = over_seeds(seeds)
    assert over.mean == pytest.approx(np.mean([0.8, 0.95, 0.99]))
    pooled = over_seeds([SeedCounts(0, (548,), (600,))])  # the same episodes as one seed
    assert over.lo < over.mean < over.hi
    assert over.hi - over.lo > 2 * (pooled.hi - pooled.lo)
    same = over_seeds([SeedCounts(k, (183,), (200,)) for k in range(3)])
    assert same.hi - same.lo < over.hi - over.lo
    assert over.text().endswith("over 3 seeds") and over.episodes == 600


def test_strata_keep_their_counts():
    """All of one bin won and all of another lost: resampling within bins cannot move the
    rate, resampling the pooled episodes can."""
    split = over_seeds([SeedCounts(0, (100, 0), (100, 100))])
    assert split.lo == split.hi == 0.5
    pooled = over_seeds([SeedCounts(0, (100,), (200,))])
    assert pooled.hi - pooled.lo > 0.1


def test_the_interval_is_seeded_and_stable():
    seeds = [SeedCounts(k, (w, 45), (50, 50)) for k, w in enumerate((40, 47))]
    assert over_seeds(seeds) == over_seeds(seeds)
    other = over_seeds(seeds, rng_seed=1)  # the means move in steps of 1 / (2 x 100)
    assert abs(other.lo - over_seeds(seeds).lo) <= 0.005 + 1e-12
    assert abs(other.hi - over_seeds(seeds).hi) <= 0.005 + 1e-12


@pytest.mark.parametrize("bad", [
    [],
    [SeedCounts(0, (1,), (2,)), SeedCounts(1, (1, 1), (2, 2))],
    [SeedCounts(0, (1,), (2,)), SeedCounts(0, (1,), (2,))],
])
def test_bad_sets_are_refused(bad):
    with pytest.raises(ValueError):
        over_seeds(bad)


def test_bad_counts_are_refused():
    for succ, eps in (((3,), (2,)), ((0,), (0,)), ((1,), (1, 1)), ((), ())):
        with pytest.raises(ValueError):
            SeedCounts(0, succ, eps)


def _doc(rate3: float, with_e2e: bool = True) -> dict:
    chain = {"label": "z-y-z", "variant": "converge+aware", "sequence": "zyz",
             "paper": [96.16, 88.89, 51.8],
             "cells": {"1": {"episodes": 600, "success": 0.99},
                       "2": {"episodes": 2000, "success": 0.97},
                       "3": {"episodes": 4000, "success": rate3}}}
    rows = [chain]
    if with_e2e:
        rows.append({"label": "end to end", "variant": "e2e-3", "sequence": None, "paper": None,
                     "cells": {"3": {"episodes": 4000, "success": 0.9}}})
    return {"tables": {"xyz": rows}}


def test_table_rows_over_seeds():
    unrun = _doc(0.95, with_e2e=False)
    unrun["tables"]["xyz"][0]["cells"]["2"] = {"episodes": 0, "success": None}
    rows = table_over_seeds({0: _doc(0.94), 1: _doc(0.96), 2: unrun})
    assert "2" not in rows[0]["cells"]  # a cell one seed did not run has no figure
    assert [r["variant"] for r in rows] == ["converge+aware"]  # e2e is not in every seed's
    cell = rows[0]["cells"]["3"]
    assert cell["seeds"] == [0, 1, 2] and cell["rates"] == [0.94, 0.96, 0.95]
    assert cell["mean"] == pytest.approx(0.95) and cell["ci95"][0] < 0.95 < cell["ci95"][1]
    assert parse_tables("0=a.json, 2=b/c.json") == {0: __import__("pathlib").Path("a.json"),
                                                     2: __import__("pathlib").Path("b/c.json")}
    for bad in ("a.json", "x=a.json", "0=a,0=b"):
        with pytest.raises(ValueError):
            parse_tables(bad)


def _seed_run(root, name: str, task: str, seed: int, wins: tuple[int, ...]) -> None:
    run = root / name / f"seed-{seed}"
    run.mkdir(parents=True)
    bins = [{"episodes": 50, "success_rate": w / 50, "goal_angle": [0, 1]} for w in wins]
    ev = {"bins": bins, "episodes": 50 * len(wins), "success_rate": sum(wins) / 200,
          "drop_rate": 0.01, "readout": "held-25", "seeds": [5_000_000, 5_000_199],
          "sha256": f"{seed:064d}", "task": task}
    (run / "manifest.json").write_text(json.dumps(
        {"task": task, "sha256": f"{seed:064d}", "evaluations": {task: ev}}))
    steps = np.arange(1, 6) * 40_000
    (run / "progress.csv").write_text("epoch,env_steps,test_success\n" + "".join(
        f"{i},{s},{min(1.0, 0.2 * i + 0.05 * seed)}\n" for i, s in enumerate(steps, 1)))


def test_seeds_summary_reads_the_runs_and_draws_the_band(tmp_path):
    models = tmp_path / "models"
    _seed_run(models, "rotate-z", "rotate-z", 0, (50, 49, 48, 46))
    _seed_run(models, "rotate-z", "rotate-z", 1, (50, 50, 47, 40))
    (tmp_path / "t0.json").write_text(json.dumps(_doc(0.94)))
    (tmp_path / "t1.json").write_text(json.dumps(_doc(0.96)))
    out = tmp_path / "out"
    assert main(["seeds-summary", "--models", str(models), "--out", str(out),
                 "--tables", f"0={tmp_path / 't0.json'},1={tmp_path / 't1.json'}"]) == 0
    doc = json.loads((out / "seeds.json").read_text())
    z = next(r for r in doc["recipes"] if r["recipe"] == "rotate-z")
    assert [s["seed"] for s in z["seeds"]] == [0, 1]
    assert z["over_seeds"]["mean"] == pytest.approx((193 / 200 + 187 / 200) / 2)
    assert next(r for r in doc["recipes"] if r["recipe"] == "rotate-y")["over_seeds"] is None
    assert len(doc["tables"]) == 2 and (out / "training_curves.png").stat().st_size > 10_000
    md = (out / "seeds.md").read_text()
    assert "| `rotate-z` | 96.5% (1.0% drops) | 93.5% (1.0% drops) | - | **95.0%**" in md
