"""What a run's per-case rows say: Tables II and III, their cells, and how they print.

``paper-tables`` writes its tables from its rows (``summarize``) into
``paper_tables.json`` and prints them (``markdown``, ``plot``); ``budget-curves`` reads
its points' success the same way (``cell``), and ``readme-tables`` prints the README's
tables with the same figures (``pct``, ``millions``) beside the paper's (``PAPER``). All
of it is a pure function of rows and metadata: nothing here runs an episode, so the
tables of a committed cases file can be made again without a model.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from trainer.chain.request import CHAINED
from trainer.evaluation import losses
from trainer.evaluation.case_rows import CaseRow
from trainer.evaluation.intervals import wilson
from trainer.evaluation.lineage import spent_env_steps
from trainer.evaluation.testset import PROPER
from trainer.evaluation.variants import Variant
from trainer.readout import HOLD_STEPS

PAPER: dict[str, dict[str, tuple[float, float, float]]] = {
    # Table II: comparable to RotateXYZ
    "xyz": {"end-to-end": (57.5, 47.25, 43.85),
            "zxz": (96.16, 82.21, 51.68), "zyz": (96.16, 88.89, 51.80),
            "xyx": (93.0, 71.13, 48.75), "xzx": (93.0, 80.35, 49.07),
            "yxy": (90.50, 73.10, 45.65), "yzy": (90.50, 79.65, 49.42)},
    # Table III: comparable to RotateParallel
    "parallel": {"end-to-end": (69.0, 63.4, 47.15),
                 "zxz": (97.5, 88.40, 66.05), "zyz": (97.5, 89.30, 68.20),
                 "xyx": (92.0, 80.10, 62.65), "xzx": (92.0, 83.60, 62.90),
                 "yxy": (94.0, 82.90, 60.65), "yzy": (94.0, 85.20, 62.30)},
}
"""Success (%) per 1/2/3 rotations, copied from the paper's Tables II and III."""
TABLE_TITLE = {"xyz": "Table II: comparable to RotateXYZ",
               "parallel": "Table III: comparable to RotateParallel"}


def cell(rows: Sequence[CaseRow]) -> dict[str, Any]:
    """Episodes, success rate (None without episodes), its 95% interval, and drops of some
    per-case rows; also the paper's read-out where the rows carry it (``trainer.readout``)."""
    n = len(rows)
    wins = sum(bool(r.success) for r in rows)
    paper = [r.paper_success for r in rows]
    return {"episodes": n,
            "success": wins / n if n else None,
            "interval": list(wilson(wins, n)) if n else None,
            "paper_success": (sum(map(bool, paper)) / n) if n and None not in paper else None,
            "dropped": sum(r.dropped for r in rows)}


def summarize(rows: Sequence[CaseRow], variants: Sequence[Variant], steps_per_stage: int,
              models: dict[str, dict[str, Any]] | None = None
              ) -> dict[str, list[dict[str, Any]]]:
    """Per suite, one table row per (variant, sequence) with success, episodes and drops by n.

    With ``models`` (``available_models``), a row also says what the models its episodes
    ran cost to train together (``lineage.spent_env_steps``): the issues bound the
    budget, and a row that ran ``rotate-x`` in no episode did not spend its steps.
    """
    tables: dict[str, list[dict[str, Any]]] = {}
    e2e = [(v, "end-to-end") for v in variants if v.policy != CHAINED]
    chained = [(v, seq) for seq in PROPER for v in variants if v.policy == CHAINED]
    for suite in ("xyz", "parallel"):
        out = []
        for variant, seq in e2e + chained:
            mine = [r for r in rows if r.suite == suite and r.variant == variant.name
                    and (seq == "end-to-end" or r.sequence == seq)]
            if not mine:
                continue
            cells = {str(n): cell([r for r in mine if r.n_rotations == n]) for n in (1, 2, 3)}
            used = sorted({name for r in mine for name in r.models})
            out.append({"label": variant.label(seq, steps_per_stage), "variant": variant.name,
                        "sequence": seq, "cells": cells, "paper": list(PAPER[suite][seq]),
                        "models_used": used, "budget_env_steps":
                            None if models is None else spent_env_steps(models, used)})
        if out:
            tables[suite] = out
    return tables


def pct(x: float | None) -> str:
    """A success rate as the tables print it (here and in the README's, ``readme_tables``)."""
    return "-" if x is None else f"{100 * x:.1f}%"


def interval_text(interval: list[float] | None) -> str:
    """A cell's 95% interval as the tables print it, after its rate: " [97.1, 98.4]"."""
    return "" if not interval else f" [{100 * interval[0]:.1f}, {100 * interval[1]:.1f}]"


def millions(steps: int | None) -> str:
    """Env steps as the tables' "trained" column prints them."""
    return "-" if steps is None else f"{steps / 1e6:.2f}M"


def markdown(tables: dict[str, list[dict[str, Any]]], meta: dict[str, Any],
             loss_entries: list[dict[str, Any]] | None = None) -> str:
    """Tables II and III (ours / paper's), then where the chain loses (``losses``)."""
    lines = ["# Paper tables, measured", ""]
    lines.append(f"Test set `{meta['testset']}` ({meta['cases']} cases"
                 + (f", first {meta['limit']} per cell" if meta["limit"] else "") + "), "
                 f"{meta['steps_per_stage']} steps per stage; success = "
                 f"{meta.get('readout', 'theta < 0.1 rad at the end of the last stage')}: "
                 "within 0.1 rad of the target, not dropped, held for the episode's last "
                 f"{HOLD_STEPS} steps (`trainer.readout`). Cells: ours [95% interval] / "
                 "paper; the paper's own read-out (the angle alone at the last step) in the "
                 "last column, labelled.")
    if meta.get("command"):
        lines += ["", f"Reproduce: `{meta['command']}`"]
    if meta.get("cases_in"):
        lines += ["", "Every episode here is one of its parts': their per-case files "
                      f"({', '.join(f'`{d}`' for d in meta['cases_in'])}) hold the rows, "
                      "not copied here."]
    if meta.get("partial"):
        lines += ["", f"**Partial: {meta['episodes']} of {meta['partial']['jobs']} episodes**; "
                      "the run was stopped, and the same command runs the rest (its episodes "
                      "are reused from this directory's cases file)."]

    def trained(m: dict[str, Any]) -> str:
        steps = m.get("env_steps")
        return f" ({steps / 1e6:.2f}M env steps)" if isinstance(steps, int) else ""

    lines += ["", "Models: " + ", ".join(f"{name} `{m['sha256'][:12]}`{trained(m)}"
                                         for name, m in sorted(meta["models"].items())) + "."]
    if meta.get("platform"):
        cpu = meta["platform"]
        lines += ["", f"Measured on {cpu['vendor']} {cpu['machine']} ({cpu['simd']}): another kind "
                      "of CPU reproduces the rates, not every episode (``journal.cpu_platform``)."]
    untrained = sorted(n for n, m in meta["models"].items() if m.get("untrained"))
    if untrained:
        lines += ["", f"**Untrained models: {', '.join(untrained)}** (a smoke run, not results)."]
    for note in meta["notes"]:
        lines += ["", f"Note: {note}."]
    for suite, rows in tables.items():
        lines += ["", f"## {TABLE_TITLE[suite]}", "",
                  "| Method | 1 rotation | 2 rotations | 3 rotations | episodes | drops "
                  "| trained | paper's read-out 1 / 2 / 3 |", "|---|---|---|---|---|---|---|---|"]
        for row in rows:
            cells = [f"{pct(row['cells'][str(n)]['success'])}"
                     f"{interval_text(row['cells'][str(n)].get('interval'))}"
                     f" / {row['paper'][n - 1]:.2f}%" for n in (1, 2, 3)]
            paper_readout = " / ".join(pct(row["cells"][str(n)].get("paper_success"))
                                       for n in (1, 2, 3))
            eps = sum(c["episodes"] for c in row["cells"].values())
            drops = sum(c["dropped"] for c in row["cells"].values())
            jobs = row.get("jobs", eps)  # a stopped run's row says how far it got
            shown = f"{eps}" if eps == jobs else f"{eps} of {jobs}"
            lines.append(f"| {row['label']} | {' | '.join(cells)} | {shown} | {drops} "
                         f"| {millions(row.get('budget_env_steps'))} | {paper_readout} |")
    lines += ["", "Trained: the env steps the models a row's episodes ran were trained, a shared "
              "ancestor once (a fine-tuned variant holds its parent's steps; "
              "``lineage.spent_env_steps``). The paper's chain: 10M (4M + 4M + 2M)."]
    lines += ["", "Paper notes: its z-y-z 2-rotation 88.89% (Table II) is with the large-rotation "
              "split (67.05% without); the paper does not state the end-to-end step budget, "
              "so its number stands beside both of ours."]
    section = losses.markdown(loss_entries or [], TABLE_TITLE)
    return "\n".join([*lines, *([""] if section else []), *section, ""])


def plot(tables: dict[str, list[dict[str, Any]]], path: Path) -> None:
    """Grouped bars: one group per table row, one bar per rotation count; paper as markers."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    widest = max(len(rows) for rows in tables.values())
    fig, axes = plt.subplots(len(tables), 1, figsize=(max(8.0, 3 + 0.45 * widest),
                                                      4.5 * len(tables)), squeeze=False)
    width = 0.27
    for ax, (suite, rows) in zip(axes[:, 0], tables.items(), strict=True):
        for n in (1, 2, 3):
            xs = [i + (n - 2) * width for i in range(len(rows))]
            ours = [100 * (r["cells"][str(n)]["success"] or 0.0) for r in rows]
            ax.bar(xs, ours, width, label=f"{n} rotation{'s' if n > 1 else ''} (ours)",
                   color=f"C{n - 1}")
            ax.scatter(xs, [r["paper"][n - 1] for r in rows], marker="_", s=200, color="k",
                       zorder=3, label="paper" if n == 1 else None)
        ax.set_xticks(range(len(rows)))
        ax.set_xticklabels([r["label"] for r in rows], rotation=25, ha="right", fontsize=8)
        ax.set_ylim(0, 100)
        ax.set_ylabel("success (%)")
        ax.set_title(TABLE_TITLE[suite])
        ax.legend(fontsize=8, ncol=4)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
