"""The README's result tables, rendered from the committed results and model manifests.

A table typed in by hand goes stale the day a row is re-run, and nothing notices. Here a
README block names the results it shows; ``trainer readme-tables`` writes the table
between its markers from those files, and ``--check`` (run by the test suite) fails while
any block differs from what its files say. The prose around a block stays the author's.
The same holds for ``docs/*.md`` (the measured record): by default the command rewrites the
README and every docs page.

A block::

    <!-- readme-tables: results/full/zyz/paper_tables.json results/zyz-yz/paper_tables.json -->
    ...written here...
    <!-- /readme-tables -->

The opening marker takes JSON paths (relative to the project's root, the nearest directory
above the page holding ``pyproject.toml``, so a docs page names ``results/...`` as the
README does and both print the same "from" column), each with an
optional ``:open,split,e2e-3`` to show only those rows of it. The rows are shown suite by
suite (Table II's, then Table III's), each file's in the marker's order, then the paper's
own rows for the sequences shown, so ours and the paper's stand in one table.

``<!-- readme-matrix: ... -->`` takes the same files and filters and shows the same rows
at a glance: a line a method, both suites side by side, each cell ours / the paper's.

``<!-- readme-models: models -->`` ... ``<!-- /readme-models -->`` is the shipped models'
table: each manifest's own held-out measurement, refused where it measured other weights.

``<!-- readme-seeds: models -->`` is every recipe seed's state (#38): shipped, with its
report-seed figure and whether a primitive meets the 95% bar, training (the steps its
resume state reached) or queued; once two seeds are finished, their mean over seeds with
its stratified bootstrap interval (``over_seeds``).
"""

from __future__ import annotations

import argparse
import difflib
import json
import re
import sys
from pathlib import Path
from typing import Any

from trainer.evaluation.held_out import REPORT_SEED_BASE, report_evaluation
from trainer.evaluation.intervals import wilson
from trainer.evaluation.over_seeds import evaluation_counts, over_seeds
from trainer.evaluation.table_report import PAPER, millions, pct
from trainer.files import sha256_file
from trainer.readout import READOUT

OPEN_MARK = re.compile(r"^<!-- readme-(?P<kind>tables|matrix|models|seeds): (?P<args>.+?) -->$",
                       re.MULTILINE)
CLOSE_MARK = "<!-- /readme-{kind} -->"
SUITE_NAME = {"xyz": "XYZ-comparable", "parallel": "Parallel-comparable"}


class BlockError(ValueError):
    """A block that cannot be rendered: its marker, a file it names, or a row filter."""


def _source(path: Path, root: Path) -> dict[str, Any]:
    try:
        doc = json.loads((root / path).read_text())
    except (OSError, ValueError) as err:
        raise BlockError(f"{path}: not a readable paper_tables.json ({err})") from err
    if not (isinstance(doc, dict) and isinstance(doc.get("tables"), dict)
            and isinstance(doc.get("meta"), dict)):
        raise BlockError(f"{path}: not a paper_tables.json (no tables and meta)")
    return doc


Source = tuple[Path, "set[str] | None"]
"""A block's file and the variants of it to show (None: every row)."""


def parse_marker(args: str) -> list[Source]:
    """The opening marker's files, each with its ``:variants`` filter."""
    sources: list[Source] = []
    for token in args.split():
        path, _, only = token.partition(":")
        if not path.endswith(".json"):
            raise BlockError(f"readme-tables marker: {token!r} is not a .json path "
                             "(optionally with :variant,variant)")
        sources.append((Path(path), {v for v in only.split(",") if v} if only else None))
    if not sources:
        raise BlockError("readme-tables marker names no paper_tables.json")
    return sources


def _load(sources: list[Source], root: Path) -> list[tuple[Path, set[str] | None, Any]]:
    """Each source's file read, refused where its filter names a row it does not have."""
    docs = [(path, variants, _source(path, root)) for path, variants in sources]
    for path, variants, doc in docs:
        have = {row["variant"] for table in doc["tables"].values() for row in table}
        if variants is not None and not variants <= have:
            raise BlockError(f"{path} has no {', '.join(sorted(variants - have))} row "
                             f"(it has {', '.join(sorted(have)) or 'none'})")
    return docs


def render(sources: list[Source], root: Path) -> list[str]:
    """The table's lines: ours per suite and source, then the paper's rows it compares to."""
    docs = _load(sources, root)
    lines = ["| ours, success on | 1 rotation | 2 rotations | 3 rotations | episodes | drops "
             "| trained | from |", "|---|---|---|---|---|---|---|---|"]
    shown: dict[str, list[str]] = {suite: [] for suite in SUITE_NAME}
    for suite, name in SUITE_NAME.items():
        for path, variants, doc in docs:
            partial = bool(doc["meta"].get("partial"))
            for row in doc["tables"].get(suite, []):
                if variants is not None and row["variant"] not in variants:
                    continue
                cells = [pct(row["cells"][str(n)]["success"]) for n in (1, 2, 3)]
                eps = sum(c["episodes"] for c in row["cells"].values())
                drops = sum(c["dropped"] for c in row["cells"].values())
                jobs = row.get("jobs", eps)
                lines.append(
                    f"| {name}, {row['label']} | {' | '.join(cells)} "
                    f"| {eps if eps == jobs else f'{eps} of {jobs}'} | {drops} "
                    f"| {millions(row.get('budget_env_steps'))} "
                    f"| `{path.parent}`{' (partial)' if partial else ''} |")
                if row["sequence"] not in shown[suite]:
                    shown[suite].append(row["sequence"])
    for suite, name in SUITE_NAME.items():
        for seq in shown[suite]:
            e2e = seq == "end-to-end"  # the paper states the chain's budget, not end to end's
            what = "end to end" if e2e else f"{'-'.join(seq)} chain"
            paper = [f"{x:.2f}%" for x in PAPER[suite][seq]]
            lines.append(f"| {name}, the paper's {what} | {' | '.join(paper)} | | "
                         f"| {'not stated' if e2e else '10M'} | paper |")
    return lines


def render_models(args: str, root: Path) -> list[str]:
    """The shipped models' own measurements, from their manifests (``trainer ship``'s).

    A manifest whose evaluation measured other weights than its own is refused: the
    README would show a figure no shipped file earned.
    """
    models_dir = root / args.strip()
    names = sorted(p.parent.name for p in models_dir.glob("*/manifest.json"))
    if not names:
        raise BlockError(f"readme-models: no */manifest.json under {args.strip()}")
    lines = ["| model | task | env steps: own (with its parents') | success [95% interval] "
             "| by goal angle: "
             "< pi/4, < pi/2, < 3pi/4, <= pi | mean final error | drops | sha256 |",
             "|---|---|---|---|---|---|---|---|"]
    for name in names:
        m = json.loads((models_dir / name / "manifest.json").read_text())
        if sha256_file(models_dir / name / Path(m["weights"]).name) != m["sha256"]:
            raise BlockError(f"{name}: {m['weights']} is not the file its manifest hashed")
        ev = (m.get("evaluations") or {}).get(m["task"])
        if ev is None:
            raise BlockError(f"{name}: its manifest has no evaluation on its task {m['task']} "
                             "(measure it: trainer ship / trainer evaluate --record)")
        if ev.get("sha256") != m["sha256"]:
            raise BlockError(f"{name}: its evaluation measured weights {ev.get('sha256')!s:.12}, "
                             f"not its own {m['sha256']:.12}: measure it again")
        if ev.get("readout") != READOUT or ev.get("seeds", [None])[0] != REPORT_SEED_BASE:
            raise BlockError(f"{name}: its evaluation is not {READOUT} on the report seeds "
                             f"({REPORT_SEED_BASE} on): trainer evaluate --model "
                             f"{models_dir.name}/{name} --episodes 200 --record")
        bins = " / ".join(f"{100 * b['success_rate']:.1f}" for b in ev["bins"])
        lo, hi = wilson(round(ev["success_rate"] * ev["episodes"]), ev["episodes"])
        lines.append(
            f"| `{name}` | {m['task']} | {m['env_steps'] / 1e6:.2f}M "
            f"({m['budget_env_steps'] / 1e6:.2f}M) | **{100 * ev['success_rate']:.1f}%** "
            f"[{100 * lo:.1f}, {100 * hi:.1f}] of {ev['episodes']} | {bins}% "
            f"| {ev['mean_angle_error']:.3f} rad | {100 * ev['drop_rate']:.1f}% "
            f"| `{m['sha256'][:12]}` |")
    return lines


PRIMITIVE_BAR = 0.95
"""#38's bar for a primitive's recipe on its report seeds, drops as failures."""
PRIMITIVES = ("rotate-x", "rotate-y", "rotate-z")
"""The tasks the bar is for (a chain-aware variant's own task is its tilted starts)."""


def render_seeds(args: str, root: Path) -> list[str]:
    """Every recipe seed (``trainer.recipes``), a line a recipe: shipped ones with their
    report-seed figure from their manifest (a primitive under the 95% bar says by how
    much), unfinished ones with the steps their resume state reached, the rest queued."""
    from trainer.recipes import RECIPES, SEEDS, has_resume_state, saved_steps

    models_dir = root / args.strip()
    lines = ["| recipe | budget | " + " | ".join(f"seed {k}" for k in SEEDS)
             + " | over seeds |", "|---|---|" + "---|" * (len(SEEDS) + 1)]
    for recipe in RECIPES.values():
        cells, counts = [], []
        for seed in SEEDS:
            run = recipe.run_dir(seed, models_dir)
            manifest = run / "manifest.json"
            if seed not in recipe.seeds:
                cells.append("-")
            elif manifest.is_file():
                m = json.loads(manifest.read_text())
                if sha256_file(run / Path(m["weights"]).name) != m["sha256"]:
                    raise BlockError(f"{run}: {m['weights']} is not the file its manifest "
                                     f"hashed")
                try:
                    ev = report_evaluation(m, str(run))
                except ValueError as exc:
                    raise BlockError(str(exc)) from exc
                counts.append(evaluation_counts(seed, ev))
                rate = ev["success_rate"]
                lo, hi = wilson(round(rate * ev["episodes"]), ev["episodes"])
                short = (f", **{100 * (PRIMITIVE_BAR - rate):.1f} under 95%**"
                         if recipe.task in PRIMITIVES and rate < PRIMITIVE_BAR else "")
                cells.append(f"{100 * rate:.1f}% [{100 * lo:.1f}, {100 * hi:.1f}], "
                             f"{100 * ev['drop_rate']:.1f}% drops{short}")
            elif has_resume_state(run):
                cells.append(f"training: {saved_steps(run) / 1e6:.2f}M")
            else:
                cells.append("queued")
        over = over_seeds(counts).text() if len(counts) > 1 else "-"
        lines.append(f"| `{recipe.name}` | {recipe.own_steps / 1e6:g}M | {' | '.join(cells)} "
                     f"| {over} |")
    return lines


def render_matrix(sources: list[Source], root: Path) -> list[str]:
    """At a glance: one line a method, both suites' cells side by side, each ``ours /
    paper`` and ours in bold where it beats the paper's. The same rows as ``render``'s,
    a third as many lines."""
    lines = ["| ours / paper | " + " | ".join(f"{SUITE_NAME[s].split('-')[0]}, {n} rot."
                                             for s in SUITE_NAME for n in (1, 2, 3))
             + " | trained | from |", "|---" * 9 + "|"]
    for path, variants, doc in _load(sources, root):
        rows: dict[str, dict[str, dict[str, Any]]] = {}
        for suite in SUITE_NAME:
            for row in doc["tables"].get(suite, []):
                if variants is None or row["variant"] in variants:
                    rows.setdefault(row["label"], {})[suite] = row
        partial = " (partial)" if doc["meta"].get("partial") else ""
        for label, by_suite in rows.items():
            cells = []
            for suite in SUITE_NAME:
                row = by_suite.get(suite)
                for n in range(3):
                    if row is None:
                        cells.append("-")
                        continue
                    ours = row["cells"][str(n + 1)]["success"]
                    paper = row["paper"][n]
                    mine = pct(ours)
                    if ours is not None and 100 * ours > paper:
                        mine = f"**{mine}**"
                    cells.append(f"{mine} / {paper:.2f}%")
            budgets = dict.fromkeys(millions(r.get("budget_env_steps"))
                                    for r in by_suite.values())  # end to end: two models
            lines.append(f"| {label} | {' | '.join(cells)} | {' / '.join(budgets)} "
                         f"| `{path.parent}`{partial} |")
    return lines


RENDER = {"tables": lambda args, root: render(parse_marker(args), root),
          "matrix": lambda args, root: render_matrix(parse_marker(args), root),
          "models": render_models,
          "seeds": render_seeds}
"""Block kind (``<!-- readme-KIND: ... -->``) -> its table's lines from the marker's args."""


def rewrite(text: str, root: Path) -> str:
    """``text`` with every block's table written again from its files."""
    out, pos = [], 0
    for match in OPEN_MARK.finditer(text):
        close = CLOSE_MARK.format(kind=match.group("kind"))
        end = text.find(close, match.end())
        if end < 0:
            raise BlockError(f"the block at {match.group(0)!r} has no {close}")
        if OPEN_MARK.search(text, match.end(), end):
            raise BlockError(f"the block at {match.group(0)!r} has no {close} before the next "
                             "block opens")
        try:
            lines = RENDER[match.group("kind")](match.group("args"), root)
        except (KeyError, TypeError, AttributeError) as err:  # a file of another shape
            raise BlockError(f"the block at {match.group(0)!r}: a file it reads lacks "
                             f"{err!s} where a table or manifest has it") from err
        out += [text[pos:match.end()], "\n", "\n".join(lines), "\n"]
        pos = end
    return "".join(out) + text[pos:]


def project_root(page: Path) -> Path:
    """The nearest directory at or above ``page``'s holding ``pyproject.toml`` (else its own):
    what a marker's paths are relative to."""
    here = page.resolve().parent
    return next((d for d in (here, *here.parents) if (d / "pyproject.toml").is_file()), here)


def default_pages() -> list[Path]:
    """The README and every docs page, from the working directory."""
    return [Path("README.md"), *sorted(Path("docs").glob("*.md"))]


def cmd_readme_tables(args: argparse.Namespace) -> int:
    stale = 0
    for path in map(Path, args.pages) if args.pages else default_pages():
        text = path.read_text()
        new = rewrite(text, project_root(path))
        if not args.check:
            if new != text:
                path.write_text(new)
            print(f"{path}: {'rewritten' if new != text else 'already current'} "
                  f"({len(OPEN_MARK.findall(text))} blocks)")
        elif new != text:
            stale += 1
            sys.stdout.writelines(difflib.unified_diff(text.splitlines(True),
                                                       new.splitlines(True), str(path),
                                                       f"{path} from its results"))
            print(f"{path}: a results table differs from its files: run `python -m trainer "
                  f"readme-tables {path}`")
    return 1 if stale else 0


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``readme-tables`` on ``trainer.cli``'s parser."""
    p = subparsers.add_parser("readme-tables", help="write the README's result tables from "
                              "their paper_tables.json", description=__doc__.split("\n\n")[0])
    p.add_argument("pages", nargs="*", metavar="page",
                   help="markdown pages to write (default: README.md and docs/*.md)")
    p.add_argument("--check", action="store_true",
                   help="change nothing; exit 1 with a diff where a table is stale")
    p.set_defaults(func=cmd_readme_tables)
    return p
