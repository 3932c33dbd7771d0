"""budget-curves: which checkpoints a budget point picks, and a tiny real run through the CLI.

Runs of untrained seeded checkpoints (real MuJoCo, real torch) with fake snapshot
directories at chosen env steps; no rotate-y run, so sequences needing y are left out.
"""

from __future__ import annotations

import json
from contextlib import contextmanager

import pytest

from trainer.cli import main
from trainer.evaluation.budget_curves import (
    find_runs,
    parse_shares,
    parse_steps,
    plan_points,
    run_budget_curves,
)
from trainer.evaluation.runners import make_runner
from trainer.files import write_json
from trainer.policy import MANIFEST, save_untrained

# make test-fast leaves this module out: runs real episodes at several budgets (~15 s)
pytestmark = pytest.mark.slow

M = 1_000_000


def _checkpoint(path, task, env_steps, seed):
    """An untrained checkpoint that says it trained ``env_steps`` (the weights' hash holds)."""
    save_untrained(path, task, hidden=16, layers=1, seed=seed)
    manifest = json.loads((path / MANIFEST).read_text())
    manifest.update(env_steps=env_steps, name=task)
    write_json(path / MANIFEST, manifest)
    return manifest["sha256"]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """rotate-x: snapshots 1M, 2M, candidate 1.5M shipped too; rotate-z: snapshots 0.5M,
    1M and a shipped 1M of other weights; rotate-xyz: snapshots 1M, 3M."""
    root = tmp_path_factory.mktemp("models")
    sha = {}
    for task, steps, seed in (("rotate-x", M, 10), ("rotate-x", 2 * M, 11),
                              ("rotate-z", M // 2, 20), ("rotate-z", M, 21),
                              ("rotate-xyz", M, 30), ("rotate-xyz", 3 * M, 31)):
        sha[task, steps] = _checkpoint(root / task / "snapshots" / f"{steps:09d}", task, steps,
                                       seed)
    sha["rotate-x", 3 * M // 2] = _checkpoint(root / "rotate-x" / "candidate", "rotate-x",
                                              3 * M // 2, 12)
    _checkpoint(root / "rotate-x", "rotate-x", 3 * M // 2, 12)  # shipped: the candidate
    sha["rotate-z", "shipped"] = _checkpoint(root / "rotate-z", "rotate-z", M, 22)
    return root, sha


def _picks(point):
    return {c.task: c.env_steps for c in point.checkpoints}


def test_checkpoints_one_per_hash_and_env_steps_snapshots_win_ties(runs):
    root, sha = runs
    found = find_runs(root, ["rotate-x", "rotate-y", "rotate-z"])
    assert set(found) == {"rotate-x", "rotate-z"}
    assert [(c.env_steps, c.kind) for c in found["rotate-x"]] == [
        (M, "snapshot"), (3 * M // 2, "candidate+shipped"), (2 * M, "snapshot")]
    assert [(c.env_steps, c.sha256) for c in found["rotate-z"]] == [
        (M // 2, sha["rotate-z", M // 2]), (M, sha["rotate-z", M])]  # not the shipped 1M


def test_share_points_take_the_nearest_checkpoint_not_above_each_share(runs):
    root, _ = runs
    plan = plan_points(root, ["xyz"], ["zxz", "zyz"])
    assert plan.sequences == ["zxz"] and any("rotate-y run: zyz" in n for n in plan.notes)
    chained = [p for p in plan.points if p.method == "chained"]
    # default totals: where a 4:4:2 share lands on a checkpoint (2.5M, 3.75M, 5M)
    assert [(p.budget, _picks(p), p.env_steps) for p in chained] == [
        (2_500_000, {"rotate-x": M, "rotate-z": M // 2}, 3 * M // 2),
        (3_750_000, {"rotate-x": 3 * M // 2, "rotate-z": M // 2}, 2 * M),
        (5 * M, {"rotate-x": 2 * M, "rotate-z": M}, 3 * M)]
    assert [(p.method, p.env_steps) for p in plan.points if p.method != "chained"] == [
        ("rotate-xyz", M), ("rotate-xyz", 3 * M)]
    given = plan_points(root, ["xyz"], ["zxz"], budgets=[2 * M, 4 * M, 10 * M])
    chained = [p for p in given.points if p.method == "chained"]
    # 2M: x's share 0.8M is below its first snapshot; 10M: both runs end below their share
    assert [(p.budget, _picks(p)) for p in chained] == [
        (4 * M, {"rotate-x": 3 * M // 2, "rotate-z": M // 2}),
        (10 * M, {"rotate-x": 2 * M, "rotate-z": M})]
    assert any("budget 2000000: no rotate-x" in n for n in given.notes)
    grid = [p for p in plan_points(root, ["xyz"], ["zxz"], choice="grid").points
            if p.method == "chained"]
    assert len(grid) == 3 * 2 and [p.env_steps for p in grid] == sorted(p.env_steps for p in grid)
    with pytest.raises(ValueError, match="no share"):
        plan_points(root, ["xyz"], ["zxz"], shares="4:4:0")


def test_parse_steps_and_shares():
    assert parse_steps("2.5M") == 2_500_000 and parse_steps("500k") == 500_000
    assert parse_steps("10000000") == 10 * M
    shares = parse_shares("4:4:2")
    assert shares["rotate-x"] == shares["rotate-y"] == 2 * shares["rotate-z"]
    assert sum(shares.values()) == 1
    for bad in ("1.5k5", "-1M", "0.5"):
        with pytest.raises(ValueError):
            parse_steps(bad)
    with pytest.raises(ValueError):
        parse_shares("1:2")


def test_cli_writes_json_and_png_with_every_measured_hash(runs, tmp_path):
    root, sha = runs
    out = tmp_path / "results"
    rc = main(["budget-curves", "--models", str(root), "--out", str(out), "--limit", "1",
               "--suite", "xyz", "--sequences", "zxz", "--budgets", "5M",
               "--steps-per-stage", "3", "--workers", "1", "--no-progress"])
    assert rc == 0
    doc = json.loads((out / "budget_curves.json").read_text())
    assert (out / "budget_curves.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    chained, *e2e = doc["points"]
    assert chained["method"] == "chained" and chained["env_steps"] == 3 * M
    assert sorted(chained["measured_sha256"]) == sorted([sha["rotate-x", 2 * M],
                                                         sha["rotate-z", M]])
    assert [p["measured_sha256"] for p in e2e] == [[sha["rotate-xyz", M]],
                                                   [sha["rotate-xyz", 3 * M]]]
    assert doc["hashes"] == sorted({*chained["measured_sha256"],
                                    *(h for p in e2e for h in p["measured_sha256"])})
    assert [c["path"] for c in chained["checkpoints"]] == ["rotate-x/snapshots/002000000",
                                                           "rotate-z/snapshots/001000000"]
    # the same held-out cases for every point: zxz with 1, 2, 3 rotations
    ids = [[c["case_id"] for c in p["cases"]] for p in doc["points"]]
    assert ids[0] == ["xyz-zxz-1-0000", "xyz-zxz-2-0000", "xyz-zxz-3-0000"]
    assert ids == [ids[0]] * 3
    for p in doc["points"]:
        assert p["results"]["xyz"]["all"]["episodes"] == 3
        assert [p["results"]["xyz"][n]["episodes"] for n in "123"] == [1, 1, 1]
    assert all(c["steps"] == 9 or c["dropped"] for p in e2e for c in p["cases"])


def test_a_runner_that_runs_other_models_is_refused(runs, tmp_path):
    root, _ = runs
    other = tmp_path / "other"
    _checkpoint(other / "rotate-x", "rotate-x", M, 99)
    _checkpoint(other / "rotate-z", "rotate-z", M, 98)

    @contextmanager
    def wrong_models(backend, models_dir, workers, address):
        with make_runner(backend, other, workers, address) as pair:
            yield pair

    with pytest.raises(RuntimeError, match="the runner ran models"):
        run_budget_curves(root, tmp_path / "out", suites=["xyz"], sequences=["zxz"], limit=1,
                          budgets=[5 * M], steps_per_stage=2, progress=False,
                          runner_factory=wrong_models)
    assert not (tmp_path / "out").exists()


def test_a_second_run_reuses_every_episode_and_a_new_point_costs_only_itself(
        runs, tmp_path):
    root, _ = runs
    episodes: list[int] = []
    loaded: list = []

    @contextmanager
    def counting(backend, models, workers, address):
        loaded.append(models)
        with make_runner(backend, models, workers, address) as (runner, parallel):
            def run(requests):
                episodes.append(len(requests))
                return runner(requests)
            yield run, parallel

    kwargs = {"suites": ["xyz"], "sequences": ["zxz"], "limit": 1, "budgets": [5 * M],
              "steps_per_stage": 2, "progress": False, "runner_factory": counting}
    first = run_budget_curves(root, tmp_path / "out", **kwargs)
    assert sum(episodes) == first["meta"]["episodes"] == 9
    # each point's checkpoints reach its runner as data, task -> the checkpoint's own
    # directory (no directory of links), in the points' order
    assert [{t: str(d.relative_to(root)) for t, d in m.items()} for m in loaded] == [
        {c["task"]: c["path"] for c in p["checkpoints"]} for p in first["points"]]
    episodes.clear()
    second = run_budget_curves(root, tmp_path / "out", **kwargs)
    assert episodes == []
    assert [p["cases"] for p in second["points"]] == [p["cases"] for p in first["points"]]
    assert second["hashes"] == first["hashes"]
    # a smaller budget picks other checkpoints for the chain: only that point runs
    run_budget_curves(root, tmp_path / "out", **{**kwargs, "budgets": [2_500_000, 5 * M]})
    assert sum(episodes) == 3
    episodes.clear()
    run_budget_curves(root, tmp_path / "out", **kwargs, resume=False)
    assert sum(episodes) == 9


def test_a_fine_tuned_run_counts_its_parents_snapshots_at_their_budget(tmp_path):
    from trainer.evaluation.budget_curves import run_checkpoints

    run = tmp_path / "rotate-y"
    parent = _checkpoint(run / "lineage" / "001000000", "rotate-y", M, 40)
    child = _checkpoint(run / "snapshots" / "001000000", "rotate-y", M, 41)
    manifest = json.loads((run / "snapshots" / "001000000" / MANIFEST).read_text())
    manifest["budget_env_steps"] = 3 * M  # 1M of its own after a 2M parent
    write_json(run / "snapshots" / "001000000" / MANIFEST, manifest)
    got = [(c.kind, c.env_steps, c.sha256) for c in run_checkpoints(run, "rotate-y")]
    assert got == [("lineage", M, parent), ("snapshot", 3 * M, child)]


def _on_run(path, run_id, own, budget=None, parent=None):
    """Place a checkpoint on a training run, as a real run's manifests do."""
    manifest = json.loads((path / MANIFEST).read_text())
    manifest.update(run_id=run_id, env_steps=own, budget_env_steps=budget or own)
    if parent is not None:
        manifest["init_from"] = parent
    write_json(path / MANIFEST, manifest)


def test_an_aware_point_holds_the_variant_and_charges_its_parent_run_once(tmp_path):
    """rotate-z-tilted forked from the plain z run at 2M: a point on z's 1M snapshot and the
    variant spent z's run to 2M once, plus the variant's own 0.5M."""
    root = tmp_path / "models"
    x = root / "rotate-x" / "snapshots" / f"{M:09d}"
    _checkpoint(x, "rotate-x", M, 1)
    _on_run(x, "x-run", M)
    for steps, seed in ((M, 2), (2 * M, 3)):
        z = root / "rotate-z" / "snapshots" / f"{steps:09d}"
        _checkpoint(z, "rotate-z", steps, seed)
        _on_run(z, "z-run", steps)
    tilted = root / "rotate-z-tilted"
    _checkpoint(tilted, "rotate-z-tilted", M // 2, 4)
    _on_run(tilted, "tilted-run", M // 2, 5 * M // 2,
            {"run_id": "z-run", "env_steps": 2 * M, "budget_env_steps": 2 * M})
    plain = [p for p in plan_points(root, ["xyz"], ["zxz"]).points if p.method == "chained"]
    aware = [p for p in plan_points(root, ["xyz"], ["zxz"], aware=True).points
             if p.method == "chained"]
    assert [_picks(p) for p in aware] == [{**_picks(p), "rotate-z-tilted": 5 * M // 2}
                                          for p in plain]
    # x 1M + z 1M: plainly 2M; with the variant, z's run to the fork (2M) + its own 0.5M
    assert [(p.env_steps, q.env_steps) for p, q in zip(plain, aware, strict=True)] == [
        (2 * M, M + 2 * M + M // 2), (3 * M, M + 2 * M + M // 2)]
    (tilted / MANIFEST).unlink()  # no shipped variant: the aware curve cannot be drawn
    with pytest.raises(ValueError, match=r"needs a shipped .*rotate-z-tilted"):
        plan_points(root, ["xyz"], ["zxz"], aware=True)
