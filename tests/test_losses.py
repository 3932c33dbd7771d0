"""Where the chain loses: the breakdown of failed episodes, on constructed records."""

from __future__ import annotations

from trainer.evaluation.losses import breakdown, classify, error_bin, markdown


def _row(sequence, success, stages, dropped=False, error=0.0, variant="open", n=2,
         suite="xyz"):
    return {"variant": variant, "suite": suite, "sequence": sequence, "n_rotations": n,
            "success": success, "dropped": dropped, "angle_error": error,
            "stages": [{"success": s, "axis": a} for s, a in zip(stages, sequence, strict=False)]}


def test_classify_names_the_first_missed_stage_the_drop_stage_and_the_error_bin():
    assert classify(_row("zxz", False, [True, False, False], error=0.3)) == {
        "first_missed": 2, "missed_by": "x", "dropped_at": None, "final_error": "0.25-0.5"}
    assert classify(_row("zxz", False, [True, True], dropped=True, error=0.05)) == {
        "first_missed": None, "missed_by": None, "dropped_at": 2, "final_error": "0-0.1"}
    assert error_bin(0.1) == "0.1-0.25" and error_bin(3.14159266) == "1-3.14"


def test_breakdown_picks_best_and_worst_sequence_and_counts_their_failures():
    rows = [
        _row("zxz", True, [True, True]),
        _row("zxz", False, [False, True], error=0.3),
        _row("zxz", False, [True, False], dropped=True, error=1.5),
        _row("zyz", True, [True, True]),
        _row("zyz", True, [True, True]),
        _row("xyx", False, [False, False], error=0.12),
        _row("xyx", False, [True, True], dropped=True, error=0.05),
        _row("xyx", False, [True, False], error=2.0, variant="e2e-3"),  # not a chained variant
        _row("yxy", False, [False], n=1),  # n=1: two sequences tie at 0%
        _row("yzy", False, [False], n=1),
    ]
    entries = breakdown(rows, ["open"])
    cell = {e["rank"]: e for e in entries if e["n_rotations"] == 2}
    assert set(cell) == {"best", "worst"}
    assert cell["best"]["sequence"] == "zyz" and cell["best"]["failures"] == 0
    worst = cell["worst"]
    assert worst["sequence"] == "xyx" and worst["episodes"] == 2 and worst["success"] == 0.0
    assert worst["first_missed"] == {"1": 1, "none": 1}
    assert worst["missed_by"] == {"x": 1, "none": 1}
    assert worst["dropped"] == 1 and worst["dropped_at"] == {"2": 1}
    assert worst["final_error"] == {"0-0.1": 1, "0.1-0.25": 1, "0.25-0.5": 0, "0.5-1": 0,
                                    "1-3.14": 0}
    # a tie: the first in PROPER_SEQUENCES order, reported once
    (tie,) = [e for e in entries if e["n_rotations"] == 1]
    assert tie["rank"] == "best and worst" and tie["sequence"] == "yxy"
    # the middle sequence, zxz, is neither
    assert all(e["sequence"] != "zxz" for e in entries)
    lines = markdown(entries, {"xyz": "Table II: comparable to RotateXYZ"})
    assert lines[0] == "## Where the chain loses"
    assert ("| open | 2 | worst | x-y-x | 0.0% | 2 / 2 | 1: 1, none: 1 | x: 1, none: 1 | 2: 1 "
            "| 1 | 1 | 0 | 0 | 0 |") in lines
    assert markdown([], {}) == []
