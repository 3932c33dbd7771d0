"""stage-angles: chained stages tallied by axis and signed angle, from a cases file."""

from __future__ import annotations

import json
import math

from trainer.cli import main
from trainer.evaluation.journal import write_rows
from trainer.evaluation.stage_angles import signed_edges, tally


def _row(*stages):
    return {"case_id": "c", "stages": [{"axis": a, "angle": x, "success": ok}
                                       for a, x, ok in stages]}


def test_stages_fall_in_their_signed_bin_and_the_two_signs_stay_apart():
    rows = [_row(("y", -3.0, False), ("y", 3.0, True), ("z", 0.2, True)),
            _row(("y", -3.1, True), ("y", -math.pi, False), ("y", math.pi, True)),
            _row(("y", 1.5, True), ("y", -1.5, True))]
    tables = tally(rows)
    assert list(tables) == ["y", "z"]
    y = {(round(b["lo"], 2), round(b["hi"], 2)): b for b in tables["y"]}
    assert y[(-3.14, -2.9)]["stages"] == 3 and y[(-3.14, -2.9)]["succeeded"] == 1
    assert y[(2.9, 3.14)]["stages"] == 2 and y[(2.9, 3.14)]["success"] == 1.0
    assert y[(1.4, 1.7)]["stages"] == 1 and y[(-1.7, -1.4)]["stages"] == 1
    assert y[(0.0, 0.5)]["success"] is None  # an empty bin says so, not 0%
    assert sum(b["stages"] for b in tables["y"]) == 7
    assert len(tables["y"]) == len(signed_edges()) - 1


def test_cli_writes_the_tally_and_refuses_a_file_without_rows(tmp_path, capsys):
    cases = tmp_path / "cases.jsonl.gz"
    write_rows(cases, [_row(("y", -2.5, False), ("y", 2.5, True))])
    out = tmp_path / "out"
    assert main(["stage-angles", str(cases), "--out", str(out)]) == 0
    doc = json.loads((out / "stage_angles.json").read_text())
    assert doc["episodes"] == 1
    assert [b["success"] for b in doc["axes"]["y"] if b["stages"]] == [0.0, 1.0]
    assert (out / "stage_angles.png").stat().st_size > 0
    assert "| +2.50 .. +2.90 | 1 | 100.0% |" in (out / "stage_angles.md").read_text()
    empty = tmp_path / "empty.jsonl.gz"
    empty.write_bytes(b"")
    assert main(["stage-angles", str(empty), "--out", str(tmp_path / "bad")]) == 2
    assert "holds no paper-tables rows" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()
