"""Where the chain loses: failed episodes of the best and worst sequence, broken down by stage.

A success rate says how often a chain fails, not where; the next improvement needs the
where. For every chained variant, suite and rotation count of a paper-tables run, the
sequences are ranked by success and the failed episodes of the best and the worst one
are classified from their per-case records (``case_rows.CaseRow.to_json``) by:

- **first missed**: the first stage (1-based, in the order the stages ran) whose cube
  ended theta >= 0.1 rad from that *stage's own goal*; "none" when every stage met its
  goal (then the episode failed by a drop during a stage that still ended near its goal);
  a miss at stage 1 of a z-y-z chain is the z primitive's, at stage 2 the y primitive's,
  so the axis of that stage is counted too (**missed by**);
- **dropped at**: the stage during which the cube fell (the episode's last stage);
- **final error**: the episode's final theta to the target, in ``ERROR_BINS``; a near
  miss (0.1-0.25 rad) wants a finer last stage, an error over 1 rad a whole stage lost.

In open loop stage k is the plan's k-th stage (with ``split_large`` a split stage counts
as two); in ``converge`` it is the k-th stage run, re-plans included. The breakdown needs
only the records, so it is a pure function of a run's rows and unit-testable on
constructed ones.
"""

from __future__ import annotations

import itertools
import math
from collections import Counter
from collections.abc import Sequence
from typing import Any

from trainer.rotation.decompose import PROPER_SEQUENCES
from trainer.rotation.quaternion import SUCCESS_THRESHOLD

ERROR_BINS = (0.0, SUCCESS_THRESHOLD, 0.25, 0.5, 1.0, math.pi)
"""Edges (rad) of the final-error bins; the last bin includes pi. Below 0.1 rad only a
dropped episode can fail."""
ERROR_LABELS = tuple(f"{lo:g}-{hi:.3g}" for lo, hi in itertools.pairwise(ERROR_BINS))
NONE = "none"


def error_bin(angle_error: float) -> str:
    """The ``ERROR_LABELS`` entry of a final error (pi and above go into the last bin)."""
    for label, hi in zip(ERROR_LABELS, ERROR_BINS[1:], strict=True):
        if angle_error < hi:
            return label
    return ERROR_LABELS[-1]


def classify(row: dict[str, Any]) -> dict[str, Any]:
    """How one failed episode failed: first stage that missed its goal, drop stage, error bin.

    Stages are numbered from 1 as they ran; ``first_missed`` (and ``missed_by``, its
    stage's axis) is None when every stage met its own goal, ``dropped_at`` None when the
    cube stayed in the hand.
    """
    stages = row["stages"]
    missed = next((k for k, s in enumerate(stages, start=1) if not s["success"]), None)
    return {"first_missed": missed,
            "missed_by": None if missed is None else stages[missed - 1].get("axis"),
            "dropped_at": (len(stages) or None) if row["dropped"] else None,
            "final_error": error_bin(float(row["angle_error"]))}


def _counts(values: Sequence[int | str | None]) -> dict[str, int]:
    """Stage number (or axis) -> count, in order, "none" last; zero counts left out."""
    c = Counter(values)
    keys = sorted((k for k in c if k is not None), key=lambda k: (str(type(k)), k))
    out = {str(k): c[k] for k in keys}
    if None in c:
        out[NONE] = c[None]
    return out


def describe_failures(rows: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Counts over the failed episodes among ``rows`` (successes are skipped)."""
    failed = [classify(r) for r in rows if not r["success"]]
    bins = Counter(f["final_error"] for f in failed)
    return {
        "episodes": len(rows),
        "success": sum(bool(r["success"]) for r in rows) / len(rows) if rows else None,
        "failures": len(failed),
        "first_missed": _counts([f["first_missed"] for f in failed]),
        "missed_by": _counts([f["missed_by"] for f in failed]),
        "dropped": sum(f["dropped_at"] is not None for f in failed),
        "dropped_at": _counts([f["dropped_at"] for f in failed if f["dropped_at"] is not None]),
        "final_error": {label: bins.get(label, 0) for label in ERROR_LABELS},
    }


def breakdown(rows: Sequence[dict[str, Any]], variants: Sequence[str]) -> list[dict[str, Any]]:
    """Per chained variant, suite and n: the failures of the best and the worst sequence.

    Ties go to the sequence first in ``PROPER_SEQUENCES`` (for both ranks), so the
    choice is deterministic; a cell with one sequence gives one entry, "best and worst".
    """
    out = []
    for variant, suite, n in itertools.product(variants, ("xyz", "parallel"), (1, 2, 3)):
        cell = [r for r in rows if r["variant"] == variant and r["suite"] == suite
                and r["n_rotations"] == n]
        by_seq = {s: [r for r in cell if r["sequence"] == s] for s in PROPER_SEQUENCES}
        by_seq = {s: rs for s, rs in by_seq.items() if rs}
        if not by_seq:
            continue
        rate = {s: sum(bool(r["success"]) for r in rs) / len(rs) for s, rs in by_seq.items()}
        order = list(by_seq)  # PROPER_SEQUENCES order
        best = max(order, key=lambda s: (rate[s], -order.index(s)))
        worst = min(order, key=lambda s: (rate[s], order.index(s)))
        ranks = [("best and worst", best)] if best == worst else [("best", best),
                                                                  ("worst", worst)]
        for rank, seq in ranks:
            out.append({"variant": variant, "suite": suite, "n_rotations": n, "rank": rank,
                        "sequence": seq, **describe_failures(by_seq[seq])})
    return out


def _stages(counts: dict[str, int]) -> str:
    return ", ".join(f"{k}: {v}" for k, v in counts.items()) or "-"


def markdown(entries: Sequence[dict[str, Any]], titles: dict[str, str]) -> list[str]:
    """The "Where the chain loses" section of ``paper_tables.md`` (lines; empty if no entry).

    ``titles`` names each suite's table (the paper's, as ``table_report`` heads them)."""
    if not entries:
        return []
    lines = ["## Where the chain loses", "",
             "Failed episodes of the best and the worst sequence of each cell: the stage "
             "that first ended >= 0.1 rad from its own stage goal (stage: episodes; none = "
             "every stage met its goal) and that stage's axis, the stage in which the cube "
             "dropped, and the final error to the target (episodes per bin, rad)."]
    for suite in ("xyz", "parallel"):
        mine = [e for e in entries if e["suite"] == suite]
        if not mine:
            continue
        bins = " | ".join(f"err {b}" for b in ERROR_LABELS)
        lines += ["", f"### {titles[suite]}", "",
                  "| variant | n | rank | sequence | success | failures | first missed "
                  f"| missed by | dropped at | {bins} |",
                  "|---" * (9 + len(ERROR_LABELS)) + "|"]
        for e in mine:
            lines.append(
                f"| {e['variant']} | {e['n_rotations']} | {e['rank']} | {'-'.join(e['sequence'])} "
                f"| {100 * e['success']:.1f}% | {e['failures']} / {e['episodes']} "
                f"| {_stages(e['first_missed'])} | {_stages(e['missed_by'])} "
                f"| {_stages(e['dropped_at'])} | "
                + " | ".join(str(e["final_error"][b]) for b in ERROR_LABELS) + " |")
    return lines
