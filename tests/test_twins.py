"""Rows that follow from a twin's record are the rows a real run of them gives, and a stop
keeps what ran (``trainer.evaluation.twins``, ``paper_tables.run_jobs``, SIGTERM)."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from process_groups import group_empties, kill_group

from trainer.evaluation.journal import read_rows
from trainer.evaluation.paper_tables import CASES, JOURNAL, build_jobs, run_jobs, run_paper_tables
from trainer.evaluation.runners import InProcessRunner, Stopped, available_models, run_requests
from trainer.evaluation.testset import load_testset
from trainer.evaluation.twins import cut, split_follows
from trainer.evaluation.variants import E2E_FULL, E2E_ONE, OPEN, SPLIT
from trainer.stopping import EXIT_STOPPED

SPS = 4


@pytest.fixture(scope="module")
def models_dir(tiny_models_e2e):
    return tiny_models_e2e


@pytest.mark.slow
def test_rows_that_follow_from_their_twins_equal_the_episodes_run(models_dir):
    models = available_models(models_dir)
    cases = [c for c in load_testset(limit=1) if c.sequence in ("zyz", "xyx")]
    jobs, _ = build_jobs(cases, [OPEN, SPLIT, E2E_FULL, E2E_ONE], models, SPS)
    runner = InProcessRunner(models_dir)
    truth = sorted((j.row(r) for j, r in zip(jobs, runner([j.request for j in jobs]),
                                              strict=True)), key=lambda r: r.key)
    sent: list[int] = []

    def counting(requests):
        sent.append(len(requests))
        return runner(requests)

    rows = run_jobs(jobs, counting, chunk=5, progress=False)
    assert rows == truth  # every field, bit for bit: angles, errors, steps, drops
    by_key = {r.key: r for r in truth}
    follow = [c for c in cases if split_follows(by_key["open", c.case_id].to_json())]
    n_e2e = sum(j.variant is E2E_ONE for j in jobs)
    assert 0 < len(follow) < len(cases)  # both kinds are in the sample
    assert n_e2e > 0
    assert sum(sent) == len(jobs) - n_e2e - len(follow)


@pytest.mark.slow
def test_a_split_twin_of_a_done_open_row_follows_without_running_it(models_dir, tmp_path):
    models = available_models(models_dir)
    kwargs = {"limit": 1, "sequences": ["zyz"], "steps_per_stage": SPS, "progress": False}
    runner = InProcessRunner(models_dir)
    sent: list[int] = []

    def counting(requests):
        sent.append(len(requests))
        return runner(requests)

    run_paper_tables(models, counting, tmp_path, variants=[OPEN], **kwargs)
    opened = sum(sent)
    sent.clear()
    doc = run_paper_tables(models, counting, tmp_path, variants=[OPEN, SPLIT], **kwargs)
    large = [r for r in doc["cases"] if r["variant"] == "open" and not split_follows(r)]
    assert sum(sent) == len(large) < opened  # only the split episodes with a large stage ran
    assert doc["meta"]["reused"] == opened


def test_cut_reads_a_shorter_budget_from_the_trajectory_and_keeps_an_early_drop():
    stage = {"axis": None, "angle": 1.0, "goal": [1, 0, 0, 0], "model": "m", "steps": 300,
             "success": False, "angle_error": 1.0, "attempt": 0}
    quats = [[1.0, 0.0, 0.0, 0.0]] * 100 + [[0.0, 1.0, 0.0, 0.0]] * 201
    record = {"success": False, "angle_error": 3.14159, "steps": 300, "dropped": False,
              "target": [1.0, 0.0, 0.0, 0.0], "stages": [stage],
              "trajectory": {"quaternion": quats}}
    short = cut(record, 99)  # pose 99 (after step 99) is still on target
    assert short["success"] and short["steps"] == 99 and short["angle_error"] == 0.0
    assert short["stages"][0]["steps"] == 99 and short["trajectory"] == {}
    assert not cut(record, 100)["success"]
    dropped = {**record, "steps": 50, "dropped": True, "trajectory": {"quaternion": quats[:51]}}
    assert cut(dropped, 100) == {**dropped, "trajectory": {}}  # it fell first: same episode
    with pytest.raises(ValueError, match="trajectory"):
        cut({**record, "trajectory": {}}, 100)


@pytest.mark.slow
def test_a_stop_keeps_the_chunks_in_flight_and_writes_a_partial_table(models_dir, tmp_path):
    models = available_models(models_dir)
    kwargs = {"limit": 1, "sequences": ["zyz", "zxz"], "variants": [OPEN, E2E_FULL],
              "steps_per_stage": SPS, "progress": False, "chunk": 4}
    runner = InProcessRunner(models_dir)
    unbroken = run_paper_tables(models, runner, tmp_path / "unbroken", **kwargs)
    out = tmp_path / "stopped"
    asked = iter([False] + [True] * 100)  # no at the start, yes once a chunk is back
    doc = run_paper_tables(models, runner, out, stop=lambda: next(asked), **kwargs)
    part = doc["meta"]["episodes"]
    assert doc["meta"]["partial"] == {"jobs": len(unbroken["cases"])}
    assert 0 < part < len(unbroken["cases"])
    assert read_rows(out / CASES) == doc["cases"]
    assert len((out / JOURNAL).read_text().splitlines()) == part
    md = (out / "paper_tables.md").read_text()
    assert f"**Partial: {part} of {len(unbroken['cases'])} episodes**" in md
    assert re.search(r"\| [12] of 3 \|", md)  # the row cut short says how far it got
    # the cases file alone (another machine) carries the part: the rest runs, and no more
    (out / JOURNAL).unlink()
    sent: list[int] = []

    def counting(requests):
        sent.append(len(requests))
        return runner(requests)

    done = run_paper_tables(models, counting, out, **kwargs)
    assert sum(sent) == len(unbroken["cases"]) - part and done["meta"]["partial"] is None
    assert done["cases"] == unbroken["cases"] and done["tables"] == unbroken["tables"]
    asked = iter([False, True])
    with pytest.raises(Stopped, match="stopped after 3 of 9"):
        run_requests(list(range(9)), lambda c: [{}] * len(c), chunk=3, progress=False,
                     stop=lambda: next(asked))
    with pytest.raises(Stopped, match="stopped after 0 of 9"):  # asked before it began
        run_requests(list(range(9)), lambda c: [{}] * len(c), chunk=3, progress=False,
                     stop=lambda: True)


@pytest.mark.slow
@pytest.mark.parametrize("backend", ["local", "ray"])
def test_sigterm_stops_the_cli_with_its_episodes_kept(models_dir, tmp_path, backend):
    """The group a session's end signals holds the workers too (and, on Ray, the local
    instance's GCS and raylet): the run must stop with every finished chunk kept."""
    if backend == "ray":
        pytest.importorskip("ray", reason="ray is not installed (optional extra)")
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "trainer", "paper-tables", "--models", str(models_dir),
           "--limit", "2", "--sequences", "zyz", "--steps-per-stage", "30", "--workers", "2",
           "--chunk", "2", "--backend", backend,
           "--no-progress", "--out", str(out)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True)
    journal = out / JOURNAL
    try:
        deadline = time.monotonic() + 300
        while not (journal.exists() and journal.read_text().count("\n") >= 2):
            assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()[0]
            time.sleep(0.2)
        os.killpg(proc.pid, signal.SIGTERM)  # the whole group, as a session's end sends it
        output = proc.communicate(timeout=120)[0]
        assert proc.returncode == EXIT_STOPPED, output
        assert group_empties(proc.pid), "a worker or Ray process of the run outlived it"
    finally:
        kill_group(proc.pid)
    assert "stopped:" in output and "the same command runs the rest" in output
    rows = read_rows(out / CASES)
    kept = [json.loads(line) for line in journal.read_text().splitlines()]
    assert len(rows) == len(kept) >= 2  # the workers finished their chunks: none was lost
    doc = json.loads((out / "paper_tables.json").read_text())
    assert doc["meta"]["partial"]["jobs"] > len(rows)
    assert Path(out / "paper_tables.md").read_text().count("**Partial:") == 1


STORM = """
import os, signal, sys, threading, time
from trainer.evaluation.runners import ProcessRunner

got = []
signal.signal(signal.SIGTERM, lambda *_: got.append(1))  # a handler: exec resets it
done = threading.Event()

def storm():
    while not done.is_set():
        os.killpg(0, signal.SIGTERM)
        time.sleep(0.002)

threading.Thread(target=storm, daemon=True).start()
runner = ProcessRunner(sys.argv[1], 2)
pids = {runner.pool.submit(os.getpid).result() for _ in range(8)}  # broken if one died
done.set()
pids |= {runner.pool.submit(os.getpid).result() for _ in range(8)}
assert pids <= set(runner.pids), (pids, runner.pids)
for pid in runner.pids:
    os.kill(pid, 0)  # alive, both
runner.close()
print("signals", len(got), "workers", len(runner.pids))
"""


@pytest.mark.slow
def test_workers_outlive_a_sigterm_that_comes_while_they_start(models_dir):
    # a SIGTERM to the whole group every 2 ms, from before the pool exists until its
    # workers are up: none may die of one (the flaky CI run of the test above)
    proc = subprocess.run([sys.executable, "-c", STORM, str(models_dir)], capture_output=True,
                          text=True, timeout=120, start_new_session=True)
    assert proc.returncode == 0, proc.stderr[-3000:]
    signals, workers = re.fullmatch(r"signals (\d+) workers (\d+)\n", proc.stdout).groups()
    assert int(signals) > 10 and int(workers) == 2
