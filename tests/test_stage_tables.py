"""``trainer stage-table``: probes on real MuJoCo with real (tiny, untrained) checkpoints."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from trainer.chain.rules import DEFAULT_RULES
from trainer.chain.stage_table import (
    ANGLE_EDGES,
    FIRST,
    HANDOVER,
    SIGNED_EDGES,
    TABLE_FILE,
    angle_bin,
    load_stage_table,
    tipped_bin,
)
from trainer.cli import main
from trainer.evaluation.stage_tables import (
    PROTOCOL,
    SEED_BASE,
    STAGES_PER_PROBE,
    draw_probe,
    measurable,
)
from trainer.policy import read_manifest

# make test-fast leaves this module out: measures real probes in worker processes (~15 s)
pytestmark = pytest.mark.slow

PROBES = 6


@pytest.fixture()
def models(tiny_models, tmp_path):
    root = tmp_path / "models"
    shutil.copytree(tiny_models, root)
    return root


def test_probes_are_reproducible_and_cover_every_signed_bin_alike():
    models = {"rotate-x": "x", "rotate-z": "z"}
    assert draw_probe(3, models, 0.05) == draw_probe(3, models, 0.05)
    assert draw_probe(3, models, 0.05) != draw_probe(4, models, 0.05)
    angles = [a for i in range(600) for _, _, a in draw_probe(i, models, 0.05).stages]
    counts = np.bincount([angle_bin(a) for a in angles], minlength=len(SIGNED_EDGES) - 1)
    assert counts.min() > 0.6 * counts.mean()  # bins drawn uniformly, not angles
    assert min(abs(a) for a in angles) >= 0.05  # never a turn the planner would not run
    names = [n for i in range(600) for n, _, _ in draw_probe(i, models, 0.05).stages]
    assert 0.4 < names.count("rotate-x") / len(names) < 0.6
    drawn = [st for i in range(50) for st in draw_probe(i, models, 0.05).stages]
    assert all(models[n] == ax for n, ax, _ in drawn)


def test_only_one_axis_models_are_measured():
    class M:
        def __init__(self, task, axis=None):
            self.task, self.axis = task, axis

    assert measurable({"rotate-z": M("rotate-z", "z"), "rotate-xyz": M("rotate-xyz"),
                       "rotate-z-tilted": M("rotate-z-tilted", "z")}) == {
        "rotate-z": "z", "rotate-z-tilted": "z"}


def test_stage_table_measures_probes_writes_tables_and_resumes(models, tmp_path, capsys):
    out = tmp_path / "out"
    argv = ["stage-table", "--models", str(models), "--only", "rotate-x,rotate-z",
            "--probes", str(PROBES), "--steps-per-stage", "15", "--out", str(out),
            "--no-progress", "--chunk", "4"]
    assert main(argv) == 0
    rows = [json.loads(line) for line in (out / "stage_probes.jsonl").read_text().splitlines()]
    assert sorted({r["probe"] for r in rows}) == list(range(PROBES))
    for r in rows:
        assert r["context"] == (FIRST if r["stage"] == 0 else HANDOVER)
        assert r["steps"] <= 15 and (r["success"] <= (not r["dropped"]))
        assert r["axis"] == {"rotate-x": "x", "rotate-z": "z"}[r["model"]]
        probe = draw_probe(r["probe"], {"rotate-x": "x", "rotate-z": "z"},
                           DEFAULT_RULES.min_stage_angle)
        assert (r["model"], r["axis"], r["angle"]) == probe.stages[r["stage"]]
        assert r["protocol"] == PROTOCOL
        # only a probe's last stage, once it succeeded, is held on
        if r["success"] and r["stage"] == STAGES_PER_PROBE - 1:
            assert isinstance(r["held"], bool)
        else:
            assert r["held"] is None
    first = [r for r in rows if r["stage"] == 0]
    assert len(first) == PROBES and all(r["tipped"] < 0.3 for r in first)  # settled, upright
    for name, axis in (("rotate-x", "x"), ("rotate-z", "z")):
        sha = read_manifest(models / name)["sha256"]
        table = load_stage_table(models / name, sha)
        mine = [r for r in rows if r["model"] == name]
        assert table is not None and table.axes == ((axis,) if mine else ())
        assert sum(c.stages for c in table.cells.values()) == len(mine)
        assert sum(c.succeeded for c in table.cells.values()) == sum(r["success"] for r in mine)
        for r in mine:  # every stage counted in its own cell
            key = (axis, r["context"], tipped_bin(r["tipped"]), angle_bin(r["angle"]))
            assert table.cells[key].stages >= 1
        doc = json.loads((models / name / TABLE_FILE).read_text())
        assert doc["edges"]["angle"] == list(ANGLE_EDGES)
        assert doc["measured"]["seed_base"] == SEED_BASE and doc["measured"]["probes"] == PROBES
    assert not (models / "rotate-y" / TABLE_FILE).exists()  # not asked for
    assert "stage_tables.md" in {p.name for p in out.iterdir()}
    # a second run reuses every journaled probe: nothing runs, the tables come out the same
    journal = (out / "stage_probes.jsonl").read_text()
    tables = {n: (models / n / TABLE_FILE).read_text() for n in ("rotate-x", "rotate-z")}
    assert main(argv) == 0
    assert (out / "stage_probes.jsonl").read_text() == journal
    for n, text in tables.items():
        assert json.loads((models / n / TABLE_FILE).read_text())["digest"] == \
            json.loads(text)["digest"]
    # rows of another probe protocol are measured again, not reused
    (out / "stage_probes.jsonl").write_text("".join(
        json.dumps({**json.loads(line), "protocol": PROTOCOL - 1}) + "\n"
        for line in journal.splitlines()))
    assert main(argv) == 0
    again = (out / "stage_probes.jsonl").read_text().splitlines()
    assert len(again) == 2 * len(journal.splitlines())
    assert [json.loads(x) for x in again[len(journal.splitlines()):]] == \
        [json.loads(x) for x in journal.splitlines()]  # the same probes, measured alike
    # another model's weights: its journal rows are not this model's
    assert load_stage_table(models / "rotate-x", "0" * 64) is None


def test_stage_table_refuses_what_it_cannot_measure(models, tmp_path):
    with pytest.raises(SystemExit, match="--only names models"):
        main(["stage-table", "--models", str(models), "--only", "rotate-w",
              "--out", str(tmp_path)])
    with pytest.raises(SystemExit, match=r"rules\.stage_hold_steps must be"):
        main(["stage-table", "--models", str(models), "--rules", '{"stage_hold_steps": 0}',
              "--out", str(tmp_path)])
