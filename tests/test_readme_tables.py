"""README result tables: written from the committed results, and stale ones caught."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from trainer.cli import main
from trainer.evaluation.readme_tables import BlockError, rewrite

ROOT = Path(__file__).resolve().parent.parent
SOURCE = ROOT / "results" / "full" / "zyz" / "paper_tables.json"


def test_the_readme_tables_say_what_their_results_files_say():
    text = (ROOT / "README.md").read_text()
    assert "<!-- readme-tables: " in text
    assert rewrite(text, ROOT) == text, "run `python -m trainer readme-tables`"


@pytest.fixture()
def readme(tmp_path):
    (tmp_path / "r").mkdir()
    shutil.copy(SOURCE, tmp_path / "r" / "paper_tables.json")
    path = tmp_path / "README.md"
    path.write_text("# x\n\nprose\n\n<!-- readme-tables: r/paper_tables.json:open -->\n"
                    "| typed by hand |\n<!-- /readme-tables -->\n\nmore prose\n")
    return path


def test_a_block_is_written_from_its_file_and_a_changed_result_is_caught(readme, capsys):
    assert main(["readme-tables", "--check", str(readme)]) == 1
    assert "typed by hand" in capsys.readouterr().out
    assert main(["readme-tables", str(readme)]) == 0
    text = readme.read_text()
    assert text.startswith("# x\n\nprose\n\n") and text.endswith("\n\nmore prose\n")
    rows = [line for line in text.splitlines() if line.startswith("| XYZ-comparable, z-y-z |")]
    expect = json.loads(SOURCE.read_text())["tables"]["xyz"]
    open_row = next(r for r in expect if r["variant"] == "open")
    assert rows == [f"| XYZ-comparable, z-y-z | {100 * open_row['cells']['1']['success']:.1f}% "
                    f"| {100 * open_row['cells']['2']['success']:.1f}% "
                    f"| {100 * open_row['cells']['3']['success']:.1f}% | 6600 "
                    f"| {sum(c['dropped'] for c in open_row['cells'].values())} | 7.04M "
                    "| `r` |"]
    assert "split large" not in text and "the paper's z-y-z chain | 96.16% |" in text
    assert main(["readme-tables", "--check", str(readme)]) == 0
    # a re-run result moves a number: the check fails until the block is written again
    doc = json.loads((readme.parent / "r" / "paper_tables.json").read_text())
    doc["tables"]["xyz"][[r["variant"] for r in doc["tables"]["xyz"]].index("open")][
        "cells"]["3"]["success"] = 0.5
    (readme.parent / "r" / "paper_tables.json").write_text(json.dumps(doc))
    capsys.readouterr()
    assert main(["readme-tables", "--check", str(readme)]) == 1
    out = capsys.readouterr().out
    assert "+| XYZ-comparable, z-y-z | 89.3% | 93.5% | 50.0% |" in out and "differs" in out


@pytest.mark.parametrize(("block", "error"), [
    ("<!-- readme-tables: nowhere/paper_tables.json -->\n<!-- /readme-tables -->",
     "not a readable paper_tables.json"),
    ("<!-- readme-tables: r/paper_tables.json -->\nno end", "has no <!-- /readme-tables -->"),
    ("<!-- readme-tables: r/paper_tables.json -->\n<!-- readme-tables: r/paper_tables.json -->"
     "\n<!-- /readme-tables -->", "before the next block opens"),
    ("<!-- readme-tables: r/paper_tables.json:open,nothing -->\n<!-- /readme-tables -->",
     "has no nothing row"),
    ("<!-- readme-tables: r/paper_tables.json --all -->\n<!-- /readme-tables -->",
     "is not a .json path"),
    ("<!-- readme-tables:   -->\n<!-- /readme-tables -->", "names no"),
])
def test_a_bad_block_is_refused_with_what_is_wrong(readme, capsys, block, error):
    readme.write_text(f"# x\n\n{block}\n")
    with pytest.raises(BlockError, match=error):
        rewrite(readme.read_text(), readme.parent)
    assert main(["readme-tables", str(readme)]) == 2
    assert error in capsys.readouterr().err
    assert readme.read_text() == f"# x\n\n{block}\n"


def test_a_file_that_is_not_a_results_file_is_refused(readme):
    (readme.parent / "r" / "paper_tables.json").write_text("[1, 2]")
    with pytest.raises(BlockError, match="no tables and meta"):
        rewrite(readme.read_text(), readme.parent)
