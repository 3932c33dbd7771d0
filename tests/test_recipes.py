"""Recipes: one from-scratch schedule per model, trained phase by phase and resumed as any run."""

from __future__ import annotations

import json

import pytest

from trainer.cli import main
from trainer.her.run_dir import STATE_JSON, RunDir
from trainer.recipes import RECIPES, Phase, Recipe, _frozen, markdown, train_recipe

# make test-fast leaves this module out: its fixture trains a recipe's phases for real (~10 s)
pytestmark = pytest.mark.slow

TINY = {"n_cycles": 1, "n_batches": 2, "batch_size": 32, "hidden": 16, "layers": 1,
        "n_test_episodes": 1, "snapshot_every": 0, "learner_threads": 1}


def test_every_recipe_is_well_formed_and_charged_its_lineage():
    for r in RECIPES.values():
        ends = [p.until for p in r.phases]
        assert ends and ends == sorted(set(ends))  # each phase goes further
        cfg = r.config(0, r.phases[0])  # a preset and settings TrainConfig accepts
        assert cfg.task == r.task and cfg.bf16 is False
        assert r.parent is None or r.parent in RECIPES
    assert RECIPES["rotate-z-tilted"].budget() == 1_000_000 + RECIPES["rotate-z"].own_steps
    assert list(RECIPES)[:3] == ["rotate-z", "rotate-y", "rotate-x"]  # the queue's order
    served = ("rotate-y", "rotate-z", "rotate-z-tilted", "rotate-x", "rotate-xyz")
    assert all(RECIPES[n].seeds == (0, 1, 2) for n in served)


def test_the_recipe_table_in_the_training_docs_is_the_recipes():
    from pathlib import Path

    text = (Path(__file__).resolve().parents[1] / "docs" / "training.md").read_text()
    assert markdown() in text, "docs/training.md's recipe table: python -m trainer recipe --list"


TINY_RECIPE = Recipe("tiny", "rotate-z", "faithful",
                     (Phase(200), Phase(400, _frozen({"lr_actor": 2.5e-4, "lr_critic": 2.5e-4}))),
                     _frozen(TINY))
"""A two-phase recipe of a few hundred steps: a learning-rate drop at step 200."""


@pytest.fixture
def tiny(monkeypatch):
    monkeypatch.setitem(RECIPES, "tiny", TINY_RECIPE)
    return TINY_RECIPE


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """Seed 1 of the tiny recipe, trained through both phases once for this module."""
    root = tmp_path_factory.mktemp("recipes")
    with pytest.MonkeyPatch.context() as mp:
        mp.setitem(RECIPES, "tiny", TINY_RECIPE)
        res = train_recipe("tiny", 1, root=root, progress=False)
    return root, res


def _saved(out):
    return json.loads((RunDir(out).state_dir / STATE_JSON).read_text())


def test_a_recipe_trains_its_phases_and_a_second_call_has_nothing_left(trained, tiny):
    root, res = trained
    out = root / "tiny" / "seed-1"
    assert res["finished"] and res["env_steps"] == 400 and res["run"] == str(out)
    state = _saved(out)
    assert state["env_steps"] == 400 and state["config"]["seed"] == 1
    assert state["config"]["lr_actor"] == 2.5e-4  # the second phase's settings took
    again = train_recipe("tiny", 1, root=root, progress=False)
    assert again["finished"] and _saved(out)["env_steps"] == 400  # nothing trained twice


def test_a_finished_run_without_its_resume_state_is_finished_not_retrained(trained, tiny,
                                                                          capsys):
    """A finished run keeps no resume state in git: a fresh checkout's recipe call must see
    it finished (from its progress log) and, once shipped, leave it alone."""
    import shutil

    root, _ = trained
    out = root / "tiny" / "seed-3"
    shutil.copytree(root / "tiny" / "seed-1", out)
    shutil.rmtree(RunDir(out).state_dir)
    res = train_recipe("tiny", 3, root=root, progress=False)
    assert res["finished"] and not res["trained"] and res["env_steps"] == 400
    (out / "manifest.json").write_text("{}")  # shipped
    assert main(["recipe", "tiny", "--seed", "3", "--root", str(root), "--no-progress"]) == 0
    assert "finished and shipped before; nothing to do" in capsys.readouterr().out
    # an unfinished run without its resume state cannot go on: said, not crashed
    rows = (out / "progress.csv").read_text().splitlines()
    (out / "progress.csv").write_text("\n".join(rows[:2]) + "\n")
    with pytest.raises(ValueError, match="holds no resume state to go on from"):
        train_recipe("tiny", 3, root=root, progress=False)


def test_a_run_of_another_seed_is_refused_not_continued(trained, tiny):
    import shutil

    root, _ = trained
    shutil.copytree(root / "tiny" / "seed-1", root / "tiny" / "seed-2")
    with pytest.raises(ValueError, match="not recipe tiny seed 2: seed 1"):
        train_recipe("tiny", 2, root=root, progress=False)


def test_a_child_recipe_waits_for_its_parents_finished_run(tiny, tmp_path, monkeypatch):
    monkeypatch.setitem(RECIPES, "tiny-child",
                        Recipe("tiny-child", "rotate-z-tilted", "faithful", (Phase(200),),
                               _frozen(TINY), parent="tiny"))
    with pytest.raises(ValueError, match="has not finished its 400 steps"):
        train_recipe("tiny-child", 0, root=tmp_path, progress=False)


def test_a_child_starts_from_its_parents_resume_state_and_says_when_it_is_gone(
        trained, tiny, monkeypatch):
    import shutil

    root, _ = trained
    monkeypatch.setitem(RECIPES, "tiny-child",
                        Recipe("tiny-child", "rotate-z-tilted", "faithful", (Phase(200),),
                               _frozen(TINY), parent="tiny"))
    parent = root / "tiny" / "seed-4"
    shutil.copytree(root / "tiny" / "seed-1", parent)
    shutil.rmtree(RunDir(parent).state_dir)  # finished: its resume state left git
    with pytest.raises(ValueError, match="resume state is not here"):
        train_recipe("tiny-child", 4, root=root, progress=False)


def test_the_cli_lists_the_recipes_and_names_an_unknown_one(capsys):
    assert main(["recipe", "--list"]) == 0
    assert "`rotate-y`" in capsys.readouterr().out
    assert main(["recipe", "rotate-w"]) == 2
    assert "unknown recipe 'rotate-w'" in capsys.readouterr().err
