"""paper-tables end to end on a tiny subset with untrained models: outputs, and invariance."""

from __future__ import annotations

import json
import shutil

import pytest

from trainer.cli import main
from trainer.evaluation import paper_args
from trainer.evaluation.journal import read_rows
from trainer.evaluation.paper_tables import CASES, JOURNAL, build_jobs, run_paper_tables
from trainer.evaluation.runners import (
    InProcessRunner,
    ProcessRunner,
    available_models,
    make_runner,
    model_dirs,
)
from trainer.evaluation.testset import PROPER, load_testset
from trainer.evaluation.variants import CONVERGE, E2E_FULL, OPEN

SPS = 4


@pytest.fixture(scope="module")
def models_dir(tiny_models_e2e):
    return tiny_models_e2e


@pytest.mark.slow
def test_cli_writes_markdown_json_and_png(models_dir, tmp_path):
    out = tmp_path / "results"
    rc = main(["paper-tables", "--models", str(models_dir), "--limit", "1", "--workers", "1",
               "--steps-per-stage", str(SPS), "--out", str(out), "--no-progress"])
    assert rc == 0
    md = (out / "paper_tables.md").read_text()
    assert "Table II" in md and "Table III" in md and "96.16%" in md and "z-y-z" in md
    assert "no rotate-parallel model" in md  # what could not run is said, not hidden
    assert f"Reproduce: `python -m trainer paper-tables --models {models_dir} --limit 1" in md
    assert "rotate-z `" + available_models(models_dir)["rotate-z"]["sha256"][:12] in md
    doc = json.loads((out / "paper_tables.json").read_text())
    assert "cases" not in doc  # they are in their own compressed file
    doc["cases"] = read_rows(out / CASES)
    n_cases = len(load_testset(limit=1))
    n_xyz = sum(c.suite == "xyz" for c in load_testset(limit=1))
    assert len(doc["cases"]) == n_cases + 2 * n_xyz  # chained on all, both e2e on xyz
    keys = [(r["variant"], r["case_id"]) for r in doc["cases"]]
    assert keys == sorted(keys) and len(set(keys)) == len(keys)
    assert {r["variant"] for r in doc["cases"]} == {"open", "e2e-3", "e2e-1"}
    e2e = [r for r in doc["cases"] if r["variant"] == "e2e-3"]
    assert all(r["steps"] == 3 * SPS or r["dropped"] for r in e2e)
    assert doc["tables"]["xyz"][0]["label"] == f"End-to-end HER ({3 * SPS} steps)"
    # each row names the models its episodes ran and what they cost (untrained: 0 steps)
    assert doc["tables"]["xyz"][0]["models_used"] == ["rotate-xyz"]
    chained = [r for rows in doc["tables"].values() for r in rows if r["variant"] == "open"]
    assert all(set(r["models_used"]) <= {"rotate-x", "rotate-y", "rotate-z"} and
               r["models_used"] and r["budget_env_steps"] == 0 for r in chained)
    assert "| trained |" in md and "| 0.00M |" in md
    assert doc["meta"]["models"]["rotate-z"]["sha256"]
    # where the chain loses: every chained cell, failures classified from the real records
    assert "## Where the chain loses" in md
    assert {(e["variant"], e["suite"], e["n_rotations"]) for e in doc["losses"]} == {
        ("open", s, n) for s in ("xyz", "parallel") for n in (1, 2, 3)}
    for e in doc["losses"]:
        assert e["failures"] == e["episodes"] - round(e["success"] * e["episodes"])
        assert sum(e["first_missed"].values()) == sum(e["final_error"].values()) == e["failures"]
    assert (out / "paper_tables.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.slow
def test_results_do_not_depend_on_workers(models_dir, tmp_path):
    models = available_models(models_dir)
    kwargs = {"limit": 1, "variants": [OPEN, CONVERGE, E2E_FULL], "steps_per_stage": SPS,
              "progress": False}
    one = run_paper_tables(models, InProcessRunner(models_dir), tmp_path / "one", **kwargs)
    runner = ProcessRunner(models_dir, 2)
    try:
        two = run_paper_tables(models, runner, tmp_path / "two", parallel=2, chunk=5, **kwargs)
    finally:
        runner.close()
    assert one["cases"] == two["cases"] and one["tables"] == two["tables"]
    assert (tmp_path / "one" / "paper_tables.md").read_text() == \
        (tmp_path / "two" / "paper_tables.md").read_text()


def test_flags_choose_the_row_families_and_converge_rows_say_so():
    from trainer.evaluation.variants import VARIANTS, choose_variants, parse_rows

    names = lambda **kw: [v.name for v in choose_variants(**kw)]  # noqa: E731
    assert names() == ["open", "e2e-3", "e2e-1"]
    assert names(converge=True) == ["open", "converge", "e2e-3", "e2e-1"]
    assert names(all_variants=True) == ["open", "split", "converge", "converge+split",
                                        "open+aware", "converge+aware", "converge+auto",
                                        "open+e2e", "converge+e2e", "e2e-3", "e2e-1"]
    assert names(hybrid=True) == ["open", "open+e2e", "converge+e2e", "e2e-3", "e2e-1"]
    assert names(aware=True) == ["open", "open+aware", "converge+aware", "converge+auto",
                                 "e2e-3", "e2e-1"]
    assert CONVERGE.label("zyz", 100) == "z-y-z (converging)"
    # the closed_loop mode is gone (#36): no row runs it, and --rows refuses its old names
    assert all(v.mode in ("open_loop", "converge") for v in VARIANTS.values())
    for old in ("closed", "closed+split"):
        with pytest.raises(ValueError, match="--rows takes some of"):
            parse_rows(old)


def test_run_requests_keeps_the_order_whatever_finishes_first_and_checks_counts():
    import threading
    import time

    import pytest

    from trainer.evaluation.runners import run_requests

    seen = []
    lock = threading.Lock()

    def runner(chunk):
        time.sleep(0.1 * (10 - chunk[0]) / 3)  # later chunks come back first
        with lock:
            seen.append(chunk[0])
        return [{"request": r} for r in chunk]

    out = run_requests(list(range(10)), runner, parallel=4, chunk=3, progress=False)
    assert [r["request"] for r in out] == list(range(10))
    assert seen != sorted(seen)  # they did finish out of order
    with pytest.raises(RuntimeError, match="returned 2 records for 3 requests"):
        run_requests(list(range(6)), lambda c: [{}] * 2, parallel=2, chunk=3, progress=False)


@pytest.mark.slow
def test_a_stopped_evaluation_resumes_where_it_stopped_and_ends_as_an_unbroken_one(
        models_dir, tmp_path):
    import shutil

    models = available_models(models_dir)
    kwargs = {"limit": 1, "variants": [OPEN, E2E_FULL], "steps_per_stage": SPS,
              "progress": False, "chunk": 8}
    inner = InProcessRunner(models_dir)
    ran: list[int] = []

    def counting(requests, fail_after=None):
        if fail_after is not None and len(ran) >= fail_after:
            raise RuntimeError("the machine went away")
        ran.append(len(requests))
        return inner(requests)

    unbroken = run_paper_tables(models, counting, tmp_path / "unbroken", **kwargs)
    total = sum(ran)
    assert unbroken["meta"]["reused"] == 0 and total == len(unbroken["cases"])

    out = tmp_path / "stopped"
    ran.clear()
    with pytest.raises(RuntimeError, match="went away"):
        run_paper_tables(models, lambda r: counting(r, fail_after=3), out, **kwargs)
    assert not (out / "paper_tables.json").exists()
    kept = (out / JOURNAL).read_text().splitlines()
    assert len(kept) == sum(ran) == 24  # three chunks of 8 were done and kept

    ran.clear()
    resumed = run_paper_tables(models, counting, out, **kwargs)
    assert sum(ran) == total - 24 and resumed["meta"]["reused"] == 24
    assert resumed["cases"] == unbroken["cases"] and resumed["tables"] == unbroken["tables"]

    # the committed per-case file alone resumes a machine without the journal: nothing runs
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    shutil.copy(out / CASES, elsewhere)
    ran.clear()
    again = run_paper_tables(models, counting, elsewhere, **kwargs)
    assert ran == [] and again["cases"] == unbroken["cases"]
    # a larger --limit runs only the new cases; fresh runs everything
    ran.clear()
    bigger = run_paper_tables(models, counting, out, **{**kwargs, "limit": 2})
    assert sum(ran) == len(bigger["cases"]) - total
    ran.clear()
    run_paper_tables(models, counting, out, **kwargs, resume=False)
    assert sum(ran) == total


@pytest.mark.slow
def test_parts_run_one_sequence_each_assemble_into_the_whole_table(models_dir, tmp_path):
    """--reuse: a table too long for one sitting runs a sequence at a time, each part's
    per-case file committed; the run over all of them runs nothing and equals one run."""
    models = available_models(models_dir)
    kwargs = {"limit": 1, "variants": [OPEN], "steps_per_stage": SPS, "progress": False}
    runner = InProcessRunner(models_dir)
    ran: list[int] = []

    def counting(requests):
        ran.append(len(requests))
        return runner(requests)

    whole = run_paper_tables(models, runner, tmp_path / "whole", **kwargs)
    parts = [tmp_path / "zyz", tmp_path / "others"]
    zyz = run_paper_tables(models, counting, parts[0], sequences=["zyz"], **kwargs)
    assert {r["sequence"] for r in zyz["cases"]} == {"zyz"}
    run_paper_tables(models, counting, parts[1], sequences=["zxz", "xyx", "xzx", "yxy", "yzy"],
                     **kwargs)
    assert sum(ran) == len(whole["cases"])
    ran.clear()
    assembled = run_paper_tables(models, counting, tmp_path / "all", reuse=parts, **kwargs)
    assert ran == [] and assembled["meta"]["reused"] == len(whole["cases"])
    assert assembled["cases"] == whole["cases"] and assembled["tables"] == whole["tables"]
    # the rows stay in the parts' files, once: the assembly names them instead
    assert not (tmp_path / "all" / CASES).exists()
    assert assembled["meta"]["cases_in"] == [str(p) for p in parts]
    assert f"(`{parts[0]}`, `{parts[1]}`) hold the rows" in (
        tmp_path / "all" / "paper_tables.md").read_text()
    assert zyz["meta"]["cases_in"] is None and (parts[0] / CASES).exists()
    # re-reading a finished part or assembly leaves its files as they are, whatever the
    # command line; files that no longer say what the rows say are written again
    for out, reuse in ((parts[0], []), (tmp_path / "all", parts)):
        files = {p.name: p.read_bytes() for p in out.iterdir() if p.name != JOURNAL}
        again = run_paper_tables(models, counting, out, reuse=reuse, **kwargs,
                                 sequences=["zyz"] if not reuse else PROPER,
                                 extra_meta={"command": "another command line"})
        assert again["meta"]["unchanged"] and ran == []
        assert {p.name: p.read_bytes() for p in out.iterdir() if p.name in files} == files
        (out / "paper_tables.md").unlink()
        rewritten = run_paper_tables(models, counting, out, reuse=reuse, **kwargs,
                                     sequences=["zyz"] if not reuse else PROPER,
                                     extra_meta={"command": "another command line"})
        assert "unchanged" not in rewritten["meta"] and ran == []
        assert "another command line" in (out / "paper_tables.json").read_text()
    with pytest.raises(ValueError, match="not both"):
        run_paper_tables(models, counting, tmp_path / "all", reuse=parts, resume=False, **kwargs)
    with pytest.raises(ValueError, match="holding a"):
        run_paper_tables(models, counting, tmp_path / "all", reuse=[tmp_path / "none"], **kwargs)


def test_a_retrained_model_reruns_the_rows_that_use_it_only(models_dir):
    from trainer.evaluation.variants import CONVERGE_HYBRID

    models = available_models(models_dir)
    cases = [c for c in load_testset(limit=1) if c.suite == "xyz"][:3]
    variants = [OPEN, CONVERGE_HYBRID, E2E_FULL]
    jobs, _ = build_jobs(cases, variants, models, SPS)
    assert {j.variant.name for j in jobs} == {"open", "converge+e2e", "e2e-3"}
    assert all(j.digest for j in jobs)
    # the paper's chain runs every stage on the primitives; the hybrid names the e2e model
    assert {j.variant.name: j.request.tilted_stages for j in jobs} == {
        "open": "plain", "converge+e2e": "rotate-xyz", "e2e-3": "auto"}

    def changed(name: str, key: str = "0" * 64) -> set[str]:
        retrained = {**models, name: {**models[name], "sha256": key, "digest_key": key}}
        again, _ = build_jobs(cases, variants, retrained, SPS)
        return {j.variant.name for j, k in zip(jobs, again, strict=True) if j.digest != k.digest}

    assert changed("rotate-y") == {"open", "converge+e2e"}
    assert changed("rotate-xyz") == {"converge+e2e", "e2e-3"}
    # the planner reads each model's stage table: a re-measured one re-runs its rows too
    sha = models["rotate-y"]["sha256"]
    assert changed("rotate-y", f"{sha}+table:{'1' * 64}") == {"open", "converge+e2e"}


def test_a_model_s_digest_key_names_its_stage_table(models_dir, tmp_path):
    from stage_tables import flat, measure_as

    copy = tmp_path / "models"
    shutil.copytree(models_dir, copy)
    before = available_models(copy)["rotate-y"]
    assert before["digest_key"] == before["sha256"]  # unmeasured: its weights alone
    measure_as(copy / "rotate-y", "y", flat(0.9))
    after = available_models(copy)["rotate-y"]
    assert after["sha256"] == before["sha256"]
    assert after["digest_key"].startswith(before["sha256"] + "+table:")


def test_chain_aware_rows_name_the_variant_and_loading_it_reruns_no_other_row(models_dir):
    from trainer.evaluation.variants import (
        CONVERGE_AUTO,
        CONVERGE_AWARE,
        CONVERGE_HYBRID,
        OPEN_AWARE,
    )

    models = available_models(models_dir)
    cases = [c for c in load_testset(limit=1) if c.suite == "xyz"][:3]
    variants = [OPEN, OPEN_AWARE, CONVERGE_AWARE, CONVERGE_AUTO, CONVERGE_HYBRID, E2E_FULL]
    jobs, notes = build_jobs(cases, variants, models, SPS)
    assert {j.variant.name for j in jobs} == {"open", "converge+e2e", "e2e-3"}
    assert "no chain-aware model (e.g. rotate-z-tilted): open+aware rows skipped" in notes

    aware = {"task": "rotate-z-tilted", "sha256": "a" * 64, "untrained": True,
             "env_steps": 1}
    more, notes = build_jobs(cases, variants, {**models, "rotate-z-tilted": aware}, SPS)
    assert not notes
    assert {j.variant.name: j.request.tilted_stages for j in more} == {
        "open": "plain", "open+aware": "aware", "converge+aware": "aware",
        "converge+auto": "auto", "converge+e2e": "rotate-xyz", "e2e-3": "auto"}
    before = {j.key: j.digest for j in jobs}
    assert all(before[j.key] == j.digest for j in more if j.key in before)

    def changed(name: str) -> set[str]:
        both = {**models, "rotate-z-tilted": aware}
        retrained = {**both[name], "sha256": "0" * 64, "digest_key": "0" * 64}
        again, _ = build_jobs(cases, variants, {**both, name: retrained}, SPS)
        return {j.variant.name for j, k in zip(more, again, strict=True) if j.digest != k.digest}

    # the service's default (auto) runs rotate-xyz where no variant is loaded: it counts
    assert changed("rotate-z-tilted") == {"open+aware", "converge+aware", "converge+auto"}
    assert changed("rotate-xyz") == {"converge+auto", "converge+e2e", "e2e-3"}
    # a copy under another name is not what "aware" runs, so it is no chain-aware model
    _, notes = build_jobs(cases, [OPEN_AWARE], {**models, "spare": aware}, SPS)
    assert notes and "open+aware rows skipped" in notes[0]
    assert OPEN_AWARE.label("zyz", 100) == "z-y-z (chain-aware on tilted stages)"


@pytest.mark.slow
def test_sequences_narrow_every_row_and_a_bad_one_is_refused(models_dir, tmp_path, capsys):
    out = tmp_path / "zyz"
    rc = main(["paper-tables", "--models", str(models_dir), "--limit", "1", "--workers", "1",
               "--steps-per-stage", str(SPS), "--out", str(out), "--no-progress",
               "--sequences", "z-y-z"])
    assert rc == 0
    doc = json.loads((out / "paper_tables.json").read_text())
    assert doc["meta"]["sequences"] == ["zyz"]
    rows = read_rows(out / CASES)
    assert rows and {r["sequence"] for r in rows} == {"zyz"}
    assert len(rows) == sum(c.sequence == "zyz" for c in load_testset(limit=1)) + 2 * sum(
        c.sequence == "zyz" and c.suite == "xyz" for c in load_testset(limit=1))
    assert main(["paper-tables", "--models", str(models_dir), "--sequences", "zyx",
                 "--out", str(tmp_path / "bad")]) == 2
    assert "--sequences takes 'all' or some of" in capsys.readouterr().err


@pytest.mark.slow
def test_suite_runs_one_table_and_a_run_of_both_reuses_it(models_dir, tmp_path, capsys):
    """--suite parallel runs Table III's cases only; a later run of both tables that
    reuses it runs just Table II's, and a suite that is not one is refused."""
    args = ["paper-tables", "--models", str(models_dir), "--limit", "1", "--workers", "1",
            "--steps-per-stage", str(SPS), "--no-progress", "--sequences", "zyz",
            "--rows", "open"]
    one = tmp_path / "parallel"
    assert main([*args, "--out", str(one), "--suite", "parallel"]) == 0
    doc = json.loads((one / "paper_tables.json").read_text())
    assert doc["meta"]["suites"] == ["parallel"] and list(doc["tables"]) == ["parallel"]
    cases = [c for c in load_testset(limit=1) if c.sequence == "zyz"]
    n_parallel = sum(c.suite == "parallel" for c in cases)
    assert {r["suite"] for r in read_rows(one / CASES)} == {"parallel"}
    assert len(read_rows(one / CASES)) == n_parallel
    capsys.readouterr()
    assert main([*args, "--out", str(tmp_path / "both"), "--reuse", str(one)]) == 0
    assert f"({n_parallel} from the journal)" in capsys.readouterr().out
    both = json.loads((tmp_path / "both" / "paper_tables.json").read_text())
    assert both["meta"]["episodes"] == len(cases) and list(both["tables"]) == ["xyz", "parallel"]
    with pytest.raises(SystemExit) as refused:
        main([*args, "--out", str(tmp_path / "bad"), "--suite", "tilted"])
    assert refused.value.code == 2
    assert "invalid choice: 'tilted'" in capsys.readouterr().err


@pytest.mark.slow
def test_rows_run_exactly_the_named_families_and_a_bad_name_is_refused(models_dir, tmp_path,
                                                                      capsys):
    out = tmp_path / "rows"
    rc = main(["paper-tables", "--models", str(models_dir), "--limit", "1", "--workers", "1",
               "--steps-per-stage", str(SPS), "--out", str(out), "--no-progress",
               "--sequences", "zyz", "--rows", "converge,open,converge"])
    assert rc == 0
    doc = json.loads((out / "paper_tables.json").read_text())
    assert doc["meta"]["variants"] == ["converge", "open"]  # no end-to-end rows unasked
    rows = read_rows(out / CASES)
    n = sum(c.sequence == "zyz" for c in load_testset(limit=1))
    assert sorted({r["variant"] for r in rows}) == ["converge", "open"] and len(rows) == 2 * n
    assert main(["paper-tables", "--models", str(models_dir), "--rows", "converge+magic",
                 "--out", str(tmp_path / "bad")]) == 2
    err = capsys.readouterr().err
    assert "--rows takes some of" in err and "converge+aware" in err
    assert not (tmp_path / "bad").exists()  # refused before any work


def loaded_model_sets(monkeypatch) -> list:
    """The model sets ``paper-tables`` hands its runner, recorded as it runs them."""
    loaded: list = []

    def recording(backend, models, *rest):
        loaded.append(models)
        return make_runner(backend, models, *rest)

    monkeypatch.setattr(paper_args, "make_runner", recording)
    return loaded


@pytest.mark.slow
def test_only_loads_just_the_named_models_and_a_name_not_there_is_refused(
        models_dir, tmp_path, capsys, monkeypatch):
    """Without rotate-x loaded no plan takes an x stage, and the row's cost leaves it out.

    The subset reaches the runner as data (name -> the model's own directory), and the
    rows are those of a directory that holds only those models."""
    loaded = loaded_model_sets(monkeypatch)
    out = tmp_path / "yz"
    argv = ["--limit", "1", "--workers", "1", "--steps-per-stage", str(SPS), "--no-progress",
            "--sequences", "zyz", "--rows", "converge"]
    rc = main(["paper-tables", "--models", str(models_dir), "--out", str(out), *argv,
               "--only", "rotate-y,rotate-z"])
    assert rc == 0
    assert loaded == [{"rotate-y": models_dir / "rotate-y", "rotate-z": models_dir / "rotate-z"}]
    doc = json.loads((out / "paper_tables.json").read_text())
    assert sorted(doc["meta"]["models"]) == ["rotate-y", "rotate-z"]
    rows = read_rows(out / CASES)
    assert rows and all(set(r["models"]) <= {"rotate-y", "rotate-z"} for r in rows)
    assert all(st["axis"] != "x" for r in rows for st in r["stages"])
    whole = available_models(models_dir)
    assert all(doc["meta"]["models"][n]["sha256"] == whole[n]["sha256"] for n in whole
               if n in doc["meta"]["models"])
    # the same rows, journal and meta's models as from a directory of just those two
    alone = tmp_path / "alone"
    for name in ("rotate-y", "rotate-z"):
        shutil.copytree(models_dir / name, alone / name)
    assert main(["paper-tables", "--models", str(alone), "--out", str(tmp_path / "copy"),
                 *argv]) == 0
    assert loaded[1] == alone
    assert read_rows(tmp_path / "copy" / CASES) == rows
    journals = [[json.loads(line) for line in (d / JOURNAL).read_text().splitlines()]
                for d in (out, tmp_path / "copy")]
    assert journals[0] and journals[0] == journals[1]
    copy = json.loads((tmp_path / "copy" / "paper_tables.json").read_text())
    assert copy["meta"]["models"] == doc["meta"]["models"]
    assert copy["tables"] == doc["tables"]
    assert main(["paper-tables", "--models", str(models_dir), "--only", "rotate-y,rotate-w",
                 "--out", str(tmp_path / "bad")]) == 2
    err = capsys.readouterr().err
    assert "--only names models under" in err and "rotate-xyz" in err and "rotate-w" in err
    assert not (tmp_path / "bad").exists()


def test_a_model_subset_is_a_mapping_of_the_models_own_directories(models_dir, tmp_path):
    """``--only`` as data: no directory of links; a listed directory without a manifest is
    refused, and every ``ModelSet`` form reads the same manifests."""
    assert paper_args.only_models(models_dir, None) == models_dir
    chosen = paper_args.only_models(models_dir, "rotate-z, rotate-y")
    assert chosen == {"rotate-z": models_dir / "rotate-z", "rotate-y": models_dir / "rotate-y"}
    assert list(model_dirs(chosen)) == ["rotate-y", "rotate-z"]  # sorted, as a directory's
    whole = available_models(models_dir)
    assert available_models(chosen) == {n: whole[n] for n in ("rotate-y", "rotate-z")}
    with pytest.raises(ValueError, match=r"--only names models under .*rotate-xyz.*rotate-w"):
        paper_args.only_models(models_dir, "rotate-y,rotate-w")
    with pytest.raises(ValueError, match="--only names models under"):
        paper_args.only_models(models_dir, " , ")
    with pytest.raises(FileNotFoundError, match=r"manifest\.json for rotate-z"):
        available_models({"rotate-z": tmp_path})


def test_recipe_seed_runs_one_seeds_chain_and_refuses_a_mix(models_dir, tmp_path, monkeypatch):
    """``--recipe-seed K`` loads every chosen model's ``seed-K`` run, as data; a model with
    no recipe is left out, one whose seed K has not finished is refused by name."""
    root = tmp_path / "models"
    for name in ("rotate-y", "rotate-z"):
        shutil.copytree(models_dir / name, root / name)
        shutil.copytree(models_dir / name, root / name / "seed-1")
    shutil.copytree(models_dir / "rotate-y", root / "rotate-y-dropped")  # no recipe
    assert paper_args.recipe_seed_models(root, 1) == {
        "rotate-y": root / "rotate-y" / "seed-1", "rotate-z": root / "rotate-z" / "seed-1"}
    with pytest.raises(ValueError, match=r"no finished seed-2 run of rotate-y .*rotate-z "):
        paper_args.recipe_seed_models(root, 2)
    shutil.copytree(models_dir / "rotate-z", root / "rotate-z-tilted")
    with pytest.raises(ValueError, match=r"seed-1 run of rotate-z-tilted"):
        paper_args.recipe_seed_models(root, 1)
    assert paper_args.recipe_seed_models(root, 1, "rotate-z") == {
        "rotate-z": root / "rotate-z" / "seed-1"}
    loaded = loaded_model_sets(monkeypatch)
    out = tmp_path / "seed-1"
    assert main(["paper-tables", "--models", str(root), "--out", str(out), "--limit", "1",
                 "--workers", "1", "--steps-per-stage", str(SPS), "--no-progress",
                 "--sequences", "zyz", "--rows", "converge", "--recipe-seed", "1",
                 "--only", "rotate-y,rotate-z"]) == 0
    assert loaded == [{"rotate-y": root / "rotate-y" / "seed-1",
                       "rotate-z": root / "rotate-z" / "seed-1"}]
    assert sorted(json.loads((out / "paper_tables.json").read_text())["meta"]["models"]) == [
        "rotate-y", "rotate-z"]
