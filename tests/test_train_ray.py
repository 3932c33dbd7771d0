"""Training on Ray actors: the same run as the local pool, bit for bit, even when actors die.

Every run goes through the real CLI (``python -m trainer train --backend ray``) on
one local 2-CPU Ray instance shared by the module, with real MuJoCo envs and tiny
networks: 2 env workers (one env each), 2 epochs of 2 cycles. The reference is the
same config on the default local process pool.
"""

from __future__ import annotations

import csv
import json
import os
import signal
from pathlib import Path
from typing import Any

import pytest
from process_groups import group_empties, kill_group
from run_records import assert_same_run, run_record, start_training

from trainer.cli import main

try:
    import ray
except ImportError:  # pragma: no cover - depends on the install
    pytest.skip("ray is not installed (optional extra: pip install '.[ray]')",
                allow_module_level=True)

from trainer.her.ray_pool import RayWorkerPool

# make test-fast leaves this module out: starts a local Ray cluster (~10 s with its shutdown)
pytestmark = pytest.mark.slow

FLAGS = ["--task", "rotate-z", "--n-cycles", "2", "--n-batches", "2", "--batch-size", "32",
         "--hidden", "32", "--n-test-episodes", "2", "--buffer-size", "2000", "--no-progress",
         "--n-workers", "2", "--envs", "2"]
STEPS = ["--steps", "800"]  # 2 epochs: a test round and a worker-state save in between


def train(out: Path, *extra: str) -> dict[str, Any]:
    """Run the CLI into ``out`` with this module's flags (``run_records.run_record``)."""
    return run_record(out, *FLAGS, *extra)


@pytest.fixture(scope="module")
def ray_instance():
    """One local Ray instance of 2 CPUs for the module (``trainer`` as a py_module)."""
    from trainer.backends import init_ray

    init_ray(num_cpus=2)
    yield ray
    ray.shutdown()


@pytest.fixture(scope="module")
def local_run(tmp_path_factory) -> dict[str, Any]:
    """The reference: the same config on the local process pool."""
    root = tmp_path_factory.mktemp("local")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("DAVENPORT_CACHE", str(root / "cache"))
        return train(root / "run", *STEPS)


@pytest.mark.slow
def test_ray_backend_gives_the_local_run_bitwise(ray_instance, local_run, tmp_path):
    assert_same_run(train(tmp_path / "ray", *STEPS, "--backend", "ray"), local_run)


@pytest.mark.heavy
@pytest.mark.slow
@pytest.mark.parametrize(("how", "at_rollout", "victim"),
                         [("ray.kill", 2, 0), ("os.kill", 3, 1)])
def test_a_killed_actor_loses_no_episode_and_counts_none_twice(
        ray_instance, local_run, tmp_path, monkeypatch, how, at_rollout, victim):
    """Kill one actor while it collects a cycle (epoch 1's second, or epoch 2's first)."""
    pools: list[RayWorkerPool] = []
    rollouts = 0
    send = RayWorkerPool.send

    def send_then_kill(self: RayWorkerPool, cmd: str, payloads: list[Any]) -> None:
        nonlocal rollouts
        if self not in pools:
            pools.append(self)
        rollouts += cmd == "rollout"
        kill = cmd == "rollout" and rollouts == at_rollout
        pid = self.pid(victim) if kill and how == "os.kill" else None  # asked while idle
        send(self, cmd, payloads)
        if kill and pid is None:
            ray.kill(self.actors[victim])
        elif kill:
            os.kill(pid, signal.SIGKILL)

    monkeypatch.setattr(RayWorkerPool, "send", send_then_kill)
    got = train(tmp_path / "ray", *STEPS, "--backend", "ray")
    assert [p.restarts for p in pools] == [1]
    assert_same_run(got, local_run)


@pytest.mark.heavy
@pytest.mark.slow
def test_resume_on_ray_continues_a_local_run(ray_instance, local_run, tmp_path):
    """Half a run on the local pool, the rest on Ray: the run it would have been."""
    out = tmp_path / "run"
    assert main(["train", "--out", str(out), *FLAGS, "--steps", "400"]) == 0
    assert_same_run(train(out, *STEPS, "--resume", "--backend", "ray"), local_run)


def test_bad_backend_settings_are_refused_before_any_work(ray_instance, tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["train", "--out", str(out), *FLAGS, "--address", "auto"]) == 2
    assert "only used with --backend ray" in capsys.readouterr().err
    # 2 CPUs cannot hold 4 one-CPU actors: refused rather than waiting forever
    assert main(["train", "--out", str(out), *FLAGS, "--backend", "ray", "--n-workers", "4",
                 "--envs", "4", "--n-test-episodes", "4"]) == 2
    assert "exceed the Ray cluster's 2 CPUs" in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.heavy
@pytest.mark.slow
def test_an_actor_that_keeps_dying_stops_the_run(ray_instance, monkeypatch):
    """A worker that cannot even start (here: an unknown task) fails the run after
    MAX_RESTARTS replacements (1 here, to start fewer actors), with its own error as
    the cause, instead of looping."""
    from trainer.her import ray_pool
    from trainer.her.rollout import RolloutSpec

    monkeypatch.setattr(ray_pool, "MAX_RESTARTS", 1)
    spec = RolloutSpec("no-such-task", None, 1, 0, 10, 32, 3, 200.0, 5.0, 0.2, 0.3)
    pool = RayWorkerPool(spec, 1)
    try:
        pool.broadcast("get_rng")
        with pytest.raises(RuntimeError, match="died 2 times") as info:
            pool.gather()
        assert pool.restarts == 1
        assert "no-such-task" in str(info.value.__cause__)
    finally:
        pool.close()


@pytest.mark.heavy
@pytest.mark.slow
def test_a_group_sigterm_mid_epoch_saves_the_state_and_leaves_no_ray_process(tmp_path):
    """A session's end signals the job's whole process group, which holds the local Ray
    instance the job started. The trainer must finish its epoch on it and save; before
    ``backends.init_ray`` started Ray with the stop signals blocked, the raylet died of the
    signal, and the trainer with it (exit 1, nothing saved)."""
    import time

    out = tmp_path / "run"
    proc = start_training(out, "--steps", "1000000", *FLAGS, "--n-cycles", "6",
                          "--backend", "ray", first_epoch_within=300)
    try:
        time.sleep(0.5)  # into a later epoch: its rollouts are in flight on the actors
        os.killpg(proc.pid, signal.SIGTERM)
        assert proc.wait(timeout=180) == 0, proc.stdout.read()
        state = json.loads((out / "resume" / "state.json").read_text())
        rows = list(csv.DictReader((out / "progress.csv").open()))
        # the epoch in flight finished and saved (how many ran depends on the machine's speed)
        assert state["env_steps"] == int(rows[-1]["env_steps"]) >= 2 * 1200
        assert group_empties(proc.pid), "processes of the job's Ray instance outlived it"
    finally:
        kill_group(proc.pid)
