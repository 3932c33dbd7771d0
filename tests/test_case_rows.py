"""The per-case row type: committed cases files read into it and write back byte for byte,
and their tables come out as committed (``case_rows``, ``table_report``)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from trainer.evaluation.case_rows import ROW_KEYS, STAGE_KEYS, CaseRow, rows_for
from trainer.evaluation.journal import read_rows, write_rows
from trainer.evaluation.table_report import summarize
from trainer.evaluation.testset import load_testset
from trainer.evaluation.variants import VARIANTS

ROOT = Path(__file__).resolve().parents[1]
COMMITTED = [(ROOT / "results" / "dev-zyz-strict", True), (ROOT / "results" / "zyz", False)]
"""One cases file with the read-out's keys (``paper_success``, ``held_steps``), one without
(whose tables were written before the cells had intervals: its rows are compared alone)."""


@pytest.mark.parametrize(("results", "current"), COMMITTED, ids=["dev-zyz-strict", "zyz"])
def test_a_committed_cases_file_reads_into_rows_and_writes_back_the_same_bytes(results, current,
                                                                              tmp_path):
    path = results / "paper_tables.cases.jsonl.gz"
    raw = read_rows(path)
    rows = [CaseRow.from_json(r) for r in raw]
    assert [r.to_json() for r in rows] == raw
    assert all(list(r.to_json()) == list(d) for r, d in zip(rows, raw, strict=True))
    write_rows(tmp_path / "again.gz", [r.to_json() for r in rows])
    assert (tmp_path / "again.gz").read_bytes() == path.read_bytes()
    if not current:
        return
    doc = json.loads((results / "paper_tables.json").read_text())
    meta = doc["meta"]
    tables = summarize(rows, [VARIANTS[n] for n in meta["variants"]], meta["steps_per_stage"],
                       meta["models"])
    assert tables == doc["tables"]


def test_a_row_of_a_record_keeps_the_stage_fields_and_refuses_what_is_no_row():
    case = load_testset(limit=1)[0]
    stage = {"axis": "z", "angle": 0.5, "goal": [1.0, 0.0, 0.0, 0.0], "model": "rotate-z",
             "steps": 4, "success": True, "angle_error": 0.01, "attempt": 0}
    record = {"success": True, "paper_success": True, "held_steps": 3, "angle_error": 0.02,
              "steps": 4, "dropped": False, "stages": [stage], "models": {"rotate-z": "ab"},
              "trajectory": {}}
    row = CaseRow.from_record(record, variant="open", case=case, digest="d" * 64)
    data = row.to_json()
    assert list(data) == list(ROW_KEYS) and list(data["stages"][0]) == list(STAGE_KEYS)
    assert row.key == ("open", case.case_id) and CaseRow.from_json(data) == row
    assert rows_for({row.digest: data, "other": {}}, [row.digest, "absent"]) == {row.digest: row}
    with pytest.raises(ValueError, match="unknown keys"):
        CaseRow.from_json({**data, "trajectory": {}})
    with pytest.raises(ValueError, match=r"missing \['digest'\]"):
        CaseRow.from_json({k: v for k, v in data.items() if k != "digest"})
