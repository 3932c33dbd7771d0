"""How surely each primitive makes its chained stages, by the stage's signed angle.

A primitive's manifest measures it on its own task by |goal angle|, from the training
start: it cannot see a primitive that turns one way surer than the other, nor how a turn
fares when it starts where the last stage left the cube. The chain's own records can:
every stage of a ``paper-tables`` run is kept with its axis, signed angle and outcome
(``case_rows.CaseRow``). This tallies them per axis and signed-angle bin and plots them.
It is how the old hand-written "other way" rule was found (the shipped rotate-y, chained,
made turns of 2.9 rad or more 85% of the time labelled negative and 96% positive), before
the planner read such asymmetries from each model's measured stage table
(``trainer stage-table``); it stays as a check of what a run's own stages did.

``python -m trainer stage-angles results/zyz-yz/paper_tables.cases.jsonl.gz --out DIR``
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

from trainer.evaluation import journal
from trainer.evaluation.intervals import wilson

EDGES = (0.5, 1.0, 1.4, 1.7, 2.0, 2.2, 2.5, 2.9)
"""|angle| bin edges (rad), mirrored for negative turns, with pi closing both ends; finer
where Parallel's quarter and half turns sit."""


def signed_edges(edges: Sequence[float] = EDGES) -> list[float]:
    """-pi, -edges..., 0, edges..., pi: the bins' edges over the signed angle."""
    return [-math.pi, *(-e for e in reversed(edges)), 0.0, *edges, math.pi]


def tally(rows: Iterable[dict[str, Any]], edges: Sequence[float] = EDGES
          ) -> dict[str, list[dict[str, Any]]]:
    """axis -> one entry per signed-angle bin: ``lo``, ``hi``, ``stages``, ``succeeded``,
    ``success`` (None for an empty bin). Every stage counts, corrections and retries
    too: each is a turn its primitive was asked to make."""
    bounds = signed_edges(edges)
    out: dict[str, list[dict[str, Any]]] = {}
    for row in rows:
        for stage in row["stages"]:
            bins = out.setdefault(stage["axis"], [
                {"lo": lo, "hi": hi, "stages": 0, "succeeded": 0}
                for lo, hi in itertools.pairwise(bounds)])
            angle = min(max(float(stage["angle"]), -math.pi), math.pi)
            k = next(i for i, b in enumerate(bins) if angle < b["hi"] or i == len(bins) - 1)
            bins[k]["stages"] += 1
            bins[k]["succeeded"] += bool(stage["success"])
    for bins in out.values():
        for b in bins:
            b["success"] = b["succeeded"] / b["stages"] if b["stages"] else None
    return dict(sorted(out.items()))


def markdown(tables: dict[str, list[dict[str, Any]]], sources: Sequence[str]) -> str:
    lines = ["# Chained stages by signed angle", "",
             f"From {', '.join(f'`{s}`' for s in sources)}: every stage an episode ran, "
             "by its axis and the signed angle it was asked to turn.", ""]
    for axis, bins in tables.items():
        lines += [f"## {axis}", "", "| angle (rad) | stages | success |", "|---|---|---|"]
        lines += [f"| {b['lo']:+.2f} .. {b['hi']:+.2f} | {b['stages']} | "
                  + ("-" if b["success"] is None else f"{100 * b['success']:.1f}%") + " |"
                  for b in bins]
        lines.append("")
    return "\n".join(lines)


def plot(tables: dict[str, list[dict[str, Any]]], path: Path) -> None:
    """Success by |angle|, one panel per axis, negative and positive turns as two lines with
    95% intervals: a turn's two signs side by side, where a table hides the asymmetry."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(tables), figsize=(5.5 * len(tables), 3.6), squeeze=False)
    for ax, (axis, bins) in zip(axes[0], tables.items(), strict=True):
        for sign, colour, label in ((-1, "tab:red", "negative"), (1, "tab:blue", "positive")):
            mine = [b for b in bins if b["stages"] and (b["lo"] >= 0) == (sign > 0)]
            x = [abs(b["lo"] + b["hi"]) / 2 + sign * 0.015 for b in mine]
            y = [b["success"] for b in mine]
            spans = [wilson(b["succeeded"], b["stages"]) for b in mine]
            ax.errorbar(x, y, yerr=[[v - lo for v, (lo, _) in zip(y, spans, strict=True)],
                                    [hi - v for v, (_, hi) in zip(y, spans, strict=True)]],
                        color=colour, marker="o", ms=3, capsize=2, lw=1,
                        label=f"{label} ({sum(b['stages'] for b in mine)} stages)")
        ax.set_xlim(0, math.pi)
        ax.set_xlabel(f"|stage angle| about {axis} (rad)")
        ax.set_ylabel("stage success")
        ax.set_title(f"chained {axis} stages")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="lower left")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write(sources: Sequence[str | Path], out_dir: str | Path) -> dict[str, Any]:
    """Tally the stages of every row in ``sources`` (cases files), write
    ``stage_angles.{json,md,png}`` under ``out_dir``; returns the JSON document."""
    missing = [str(s) for s in sources if not Path(s).is_file()]
    if missing or not sources:
        raise ValueError(f"stage-angles takes paper-tables cases files: "
                         f"{', '.join(missing) or 'none given'}")
    rows = []
    for source in sources:
        mine = journal.read_rows(Path(source))
        if not mine:
            raise ValueError(f"{source} holds no paper-tables rows (a .jsonl.gz cases file)")
        rows += mine
    tables = tally(rows)
    names = [str(s) for s in sources]
    doc = {"sources": names, "episodes": len(rows), "edges": list(EDGES), "axes": tables}
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "stage_angles.json").write_text(json.dumps(doc, indent=1) + "\n")
    (out / "stage_angles.md").write_text(markdown(tables, names))
    if tables:
        plot(tables, out / "stage_angles.png")
    return doc


def cmd_stage_angles(args: argparse.Namespace) -> int:
    doc = write(args.cases, args.out)
    print(f"{doc['episodes']} episodes, axes {', '.join(doc['axes']) or 'none'}: wrote "
          f"{Path(args.out) / 'stage_angles.md'}, .json, .png")
    return 0


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``stage-angles`` on ``trainer.cli``'s parser."""
    p = subparsers.add_parser("stage-angles", help="chained stage success by signed angle",
                              description=__doc__.split("\n\n")[0])
    p.add_argument("cases", nargs="+", help="paper-tables cases files (.jsonl.gz)")
    p.add_argument("--out", default="results/stage_angles", help="output directory")
    p.set_defaults(func=cmd_stage_angles)
    return p
