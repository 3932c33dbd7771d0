"""The README's result tables, rendered from the committed ``paper_tables.json`` files.

A table typed in by hand goes stale the day a row is re-run, and nothing notices. Here a
README block names the results it shows; ``trainer readme-tables`` writes the table
between its markers from those files, and ``--check`` (run by the test suite) fails while
any block differs from what its files say. The prose around a block stays the author's.

A block::

    <!-- readme-tables: results/full/zyz/paper_tables.json results/zyz-yz/paper_tables.json -->
    ...written here...
    <!-- /readme-tables -->

The opening marker takes JSON paths (relative to the README's directory), each with an
optional ``:open,split,e2e-3`` to show only those rows of it. The rows are shown suite by
suite (Table II's, then Table III's), each file's in the marker's order, then the paper's
own rows for the sequences shown, so ours and the paper's stand in one table.
"""

from __future__ import annotations

import argparse
import difflib
import json
import re
import sys
from pathlib import Path
from typing import Any

from trainer.evaluation.paper_tables import PAPER

OPEN_MARK = re.compile(r"^<!-- readme-tables: (?P<args>.+?) -->$", re.MULTILINE)
CLOSE_MARK = "<!-- /readme-tables -->"
SUITE_NAME = {"xyz": "XYZ-comparable", "parallel": "Parallel-comparable"}


class BlockError(ValueError):
    """A block that cannot be rendered: its marker, a file it names, or a row filter."""


def _pct(cell: dict[str, Any]) -> str:
    return "-" if cell["success"] is None else f"{100 * cell['success']:.1f}%"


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


def render(sources: list[Source], root: Path) -> list[str]:
    """The table's lines: ours per suite and source, then the paper's rows it compares to."""
    docs = [(path, variants, _source(path, root)) for path, variants in sources]
    for path, variants, doc in docs:
        have = {row["variant"] for table in doc["tables"].values() for row in table}
        if variants is not None and not variants <= have:
            raise BlockError(f"{path} has no {', '.join(sorted(variants - have))} row "
                             f"(it has {', '.join(sorted(have)) or 'none'})")
    lines = ["| ours, success on | 1 rotation | 2 rotations | 3 rotations | episodes | drops "
             "| trained | from |", "|---|---|---|---|---|---|---|---|"]
    shown: dict[str, list[str]] = {suite: [] for suite in SUITE_NAME}
    for suite, name in SUITE_NAME.items():
        for path, variants, doc in docs:
            partial = bool(doc["meta"].get("partial"))
            for row in doc["tables"].get(suite, []):
                if variants is not None and row["variant"] not in variants:
                    continue
                cells = [_pct(row["cells"][str(n)]) for n in (1, 2, 3)]
                eps = sum(c["episodes"] for c in row["cells"].values())
                drops = sum(c["dropped"] for c in row["cells"].values())
                jobs = row.get("jobs", eps)
                budget = row.get("budget_env_steps")
                lines.append(
                    f"| {name}, {row['label']} | {' | '.join(cells)} "
                    f"| {eps if eps == jobs else f'{eps} of {jobs}'} | {drops} "
                    f"| {'-' if budget is None else f'{budget / 1e6:.2f}M'} "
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


def rewrite(text: str, root: Path) -> str:
    """``text`` with every block's table written again from its files."""
    out, pos = [], 0
    for match in OPEN_MARK.finditer(text):
        if match.start() < pos:
            raise BlockError("a readme-tables block opens inside another")
        end = text.find(CLOSE_MARK, match.end())
        if end < 0:
            raise BlockError(f"the block at {match.group(0)!r} has no {CLOSE_MARK}")
        nested = OPEN_MARK.search(text, match.end(), end)
        if nested:
            raise BlockError(f"the block at {match.group(0)!r} has no {CLOSE_MARK} before "
                             "the next block opens")
        sources = parse_marker(match.group("args"))
        out += [text[pos:match.end()], "\n", "\n".join(render(sources, root)), "\n"]
        pos = end
    return "".join(out) + text[pos:]


def cmd_readme_tables(args: argparse.Namespace) -> int:
    path = Path(args.readme)
    text = path.read_text()
    new = rewrite(text, path.resolve().parent)
    if not args.check:
        if new != text:
            path.write_text(new)
        print(f"{path}: {'rewritten' if new != text else 'already current'} "
              f"({len(OPEN_MARK.findall(text))} blocks)")
        return 0
    if new == text:
        return 0
    sys.stdout.writelines(difflib.unified_diff(text.splitlines(True), new.splitlines(True),
                                               str(path), f"{path} from its results"))
    print(f"{path}: a results table differs from its files: run `python -m trainer "
          f"readme-tables {path}`")
    return 1


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``readme-tables`` on ``trainer.cli``'s parser."""
    p = subparsers.add_parser("readme-tables", help="write the README's result tables from "
                              "their paper_tables.json", description=__doc__.split("\n\n")[0])
    p.add_argument("readme", nargs="?", default="README.md")
    p.add_argument("--check", action="store_true",
                   help="change nothing; exit 1 with a diff where a table is stale")
    p.set_defaults(func=cmd_readme_tables)
    return p
