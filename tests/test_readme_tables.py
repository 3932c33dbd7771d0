"""README result tables: written from the committed results, and stale ones caught."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import pytest

from trainer.cli import main
from trainer.evaluation.readme_tables import BlockError, rewrite

ROOT = Path(__file__).resolve().parent.parent
SOURCE = ROOT / "results" / "full" / "zyz" / "paper_tables.json"


@pytest.mark.parametrize("page", ["README.md", "docs/results.md"])
def test_the_readme_tables_say_what_their_results_files_say(page):
    text = (ROOT / page).read_text()
    assert "<!-- readme-tables: " in text
    assert rewrite(text, ROOT) == text, "run `python -m trainer readme-tables`"


def test_a_docs_page_names_its_results_from_the_project_root(tmp_path, monkeypatch, capsys):
    (tmp_path / "pyproject.toml").write_text("[project]\nname = 'x'\n")
    (tmp_path / "r").mkdir()
    shutil.copy(SOURCE, tmp_path / "r" / "paper_tables.json")
    (tmp_path / "docs").mkdir()
    page = tmp_path / "docs" / "record.md"
    page.write_text("<!-- readme-tables: r/paper_tables.json:open -->\n<!-- /readme-tables -->\n")
    (tmp_path / "README.md").write_text("# x\n")
    monkeypatch.chdir(tmp_path)
    assert main(["readme-tables", "--check"]) == 1  # the default pages include docs/*.md
    assert "docs/record.md: a results table differs" in capsys.readouterr().out
    assert main(["readme-tables"]) == 0
    assert "| XYZ-comparable, z-y-z |" in page.read_text() and "`r` |" in page.read_text()
    assert main(["readme-tables", "--check"]) == 0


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
    moved = (f"+| XYZ-comparable, z-y-z | {100 * open_row['cells']['1']['success']:.1f}% "
             f"| {100 * open_row['cells']['2']['success']:.1f}% | 50.0% |")
    assert moved in out and "differs" in out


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
    with pytest.raises(BlockError, match=re.escape(error)):
        rewrite(readme.read_text(), readme.parent)
    assert main(["readme-tables", str(readme)]) == 2
    assert error in capsys.readouterr().err
    assert readme.read_text() == f"# x\n\n{block}\n"


def test_a_file_that_is_not_a_results_file_is_refused(readme):
    (readme.parent / "r" / "paper_tables.json").write_text("[1, 2]")
    with pytest.raises(BlockError, match="no tables and meta"):
        rewrite(readme.read_text(), readme.parent)
    (readme.parent / "r" / "paper_tables.json").write_text(
        json.dumps({"meta": {}, "tables": {"xyz": [{"variant": "open"}]}}))
    with pytest.raises(BlockError, match="a file it reads lacks 'cells'"):
        rewrite(readme.read_text(), readme.parent)


@pytest.fixture()
def models_readme(tmp_path):
    for name in ("rotate-y", "rotate-z"):
        (tmp_path / "models" / name).mkdir(parents=True)
        for f in ("manifest.json", "policy.safetensors"):
            shutil.copy(ROOT / "models" / name / f, tmp_path / "models" / name / f)
    path = tmp_path / "README.md"
    path.write_text("<!-- readme-models: models -->\n<!-- /readme-models -->\n")
    return path


def test_the_models_table_reads_each_manifests_own_measurement(models_readme):
    assert main(["readme-tables", str(models_readme)]) == 0
    rows = [line for line in models_readme.read_text().splitlines() if line.startswith("| `")]
    assert [r.split(" | ")[0] for r in rows] == ["| `rotate-y`", "| `rotate-z`"]
    m = json.loads((ROOT / "models" / "rotate-y" / "manifest.json").read_text())
    ev = m["evaluations"]["rotate-y"]
    assert f"**{100 * ev['success_rate']:.1f}%** [" in rows[0]
    assert f"] of {ev['episodes']} |" in rows[0]
    assert f"`{m['sha256'][:12]}`" in rows[0]
    assert main(["readme-tables", "--check", str(models_readme)]) == 0


def test_a_measurement_of_other_weights_is_refused(models_readme):
    manifest = models_readme.parent / "models" / "rotate-z" / "manifest.json"
    m = json.loads(manifest.read_text())
    m["evaluations"]["rotate-z"]["sha256"] = "0" * 64  # measured before the weights changed
    manifest.write_text(json.dumps(m))
    with pytest.raises(BlockError, match="rotate-z: its evaluation measured weights 000000000000"):
        rewrite(models_readme.read_text(), models_readme.parent)
    m["evaluations"]["rotate-z"]["sha256"] = m["sha256"]
    m["evaluations"]["rotate-z"]["readout"] = "last step"  # measured before #36's read-out
    manifest.write_text(json.dumps(m))
    with pytest.raises(BlockError, match="rotate-z: its evaluation is not held-25 on the report"):
        rewrite(models_readme.read_text(), models_readme.parent)
    del m["evaluations"]["rotate-z"]
    manifest.write_text(json.dumps(m))
    with pytest.raises(BlockError, match="no evaluation on its task rotate-z"):
        rewrite(models_readme.read_text(), models_readme.parent)


def test_weights_that_are_not_the_manifests_are_refused(models_readme):
    weights = models_readme.parent / "models" / "rotate-y" / "policy.safetensors"
    weights.write_bytes(weights.read_bytes()[:-1] + b"\0")
    with pytest.raises(BlockError, match=r"rotate-y: policy\.safetensors is not the file"):
        rewrite(models_readme.read_text(), models_readme.parent)
    models_readme.write_text("<!-- readme-models: nothing -->\n<!-- /readme-models -->\n")
    with pytest.raises(BlockError, match=r"no \*/manifest\.json under nothing"):
        rewrite(models_readme.read_text(), models_readme.parent)


def test_the_matrix_puts_both_suites_on_one_line_beside_the_papers(readme):
    readme.write_text("<!-- readme-matrix: r/paper_tables.json:open,e2e-3 -->\n"
                      "<!-- /readme-matrix -->\n")
    assert main(["readme-tables", str(readme)]) == 0
    lines = readme.read_text().splitlines()
    doc = json.loads(SOURCE.read_text())["tables"]

    def cells(variant: str) -> list[str]:
        want = []
        for suite in ("xyz", "parallel"):
            row = next(r for r in doc[suite] if r["variant"] == variant)
            for n in range(3):
                ours = 100 * row["cells"][str(n + 1)]["success"]
                mine = f"{ours:.1f}%"
                want.append(f"{f'**{mine}**' if ours > row['paper'][n] else mine} "
                            f"/ {row['paper'][n]:.2f}%")
        return want

    assert f"| z-y-z | {' | '.join(cells('open'))} | 7.04M | `r` |" in lines
    # end to end is two models, one a suite: both budgets are shown
    e2e = next(line for line in lines if line.startswith("| End-to-end HER (300 steps) |"))
    assert e2e == (f"| End-to-end HER (300 steps) | {' | '.join(cells('e2e-3'))} "
                   "| 10.00M / 9.28M | `r` |")
    assert len(lines) == 6 and "**" in e2e  # header, rule, two rows, the markers
    readme.write_text("<!-- readme-matrix: r/paper_tables.json:nothing -->\n"
                      "<!-- /readme-matrix -->\n")
    with pytest.raises(BlockError, match="has no nothing row"):
        rewrite(readme.read_text(), readme.parent)


def test_the_seeds_table_says_where_every_recipe_seed_stands(tmp_path):
    """Shipped seeds read their manifests (a primitive under 95% says by how much), a run
    with a resume state is training, the rest queued; a manifest of other weights is
    refused."""
    from trainer.her.run_dir import STATE_JSON, RunDir

    for name, seeds in (("rotate-y", (0, 2)), ("rotate-z", (0,))):
        for seed in seeds:  # rotate-y's seed 0 stands in for seed 2 as well
            run = tmp_path / "models" / name / f"seed-{seed}"
            run.mkdir(parents=True)
            for f in ("manifest.json", "policy.safetensors"):
                shutil.copy(ROOT / "models" / name / "seed-0" / f, run / f)
    training = RunDir(tmp_path / "models" / "rotate-z" / "seed-1")
    training.state_dir.mkdir(parents=True)
    (training.state_dir / STATE_JSON).write_text(json.dumps({"env_steps": 1_250_000}))
    page = tmp_path / "README.md"
    page.write_text("<!-- readme-seeds: models -->\n<!-- /readme-seeds -->\n")
    assert main(["readme-tables", str(page)]) == 0
    rows = {line.split(" | ")[0]: line.split(" | ")[2:] for line in
            page.read_text().splitlines() if line.startswith("| `")}
    ev = json.loads((ROOT / "models/rotate-y/seed-0/manifest.json").read_text())[
        "evaluations"]["rotate-y"]
    assert rows["| `rotate-y`"][0].startswith(f"{100 * ev['success_rate']:.1f}% [")
    assert ("under 95%" in rows["| `rotate-y`"][0]) == (ev["success_rate"] < 0.95)
    assert rows["| `rotate-z`"][1] == "training: 1.25M"
    assert rows["| `rotate-z`"][3] == "- |"  # one finished seed: no figure over seeds yet
    assert rows["| `rotate-y`"][2] == rows["| `rotate-y`"][0]
    over = rows["| `rotate-y`"][3]
    assert over.startswith(f"{100 * ev['success_rate']:.1f}% [") and over.endswith(
        "over 2 seeds |")
    assert rows["| `rotate-x`"] == ["queued", "queued", "queued", "- |"]
    assert rows["| `rotate-parallel`"] == ["queued", "-", "-", "- |"]  # one seed only
    weights = tmp_path / "models" / "rotate-z" / "seed-0" / "policy.safetensors"
    weights.write_bytes(weights.read_bytes()[:-1] + b"\0")
    with pytest.raises(BlockError, match=r"seed-0: policy\.safetensors is not the file"):
        rewrite(page.read_text(), page.parent)
