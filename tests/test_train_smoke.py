"""A two-cycle training run through the real CLI: writes a loadable checkpoint, resumes."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
from process_groups import kill_group
from run_records import assert_same_run, run_record, start_training

from trainer.cli import main
from trainer.files import sha256_file
from trainer.policy import Policy

FLAGS = ["--task", "rotate-z", "--n-cycles", "2", "--n-batches", "2", "--batch-size", "32",
         "--hidden", "32", "--n-test-episodes", "2", "--buffer-size", "2000", "--no-progress"]


@pytest.mark.slow
def test_two_cycles_then_resume(tmp_path):
    out = tmp_path / "rz"
    assert main(["train", "--out", str(out), "--steps", "400", *FLAGS]) == 0
    policy = Policy.load(out / "candidate")  # the run's best; `ship` decides what is served
    assert policy.act(np.zeros(61), np.zeros(7)).shape == (20,)
    assert not (out / "manifest.json").exists()
    state = json.loads((out / "resume" / "state.json").read_text())
    assert state["env_steps"] == 400 and state["epoch"] == 1
    run = json.loads((out / "candidate" / "manifest.json").read_text())["run"]
    assert run["finished"] and run["env_steps"] == 400
    assert (out / "curve.png").stat().st_size > 1000
    # a second run into the same directory without --resume is refused, nothing overwritten
    assert main(["train", "--out", str(out), "--steps", "400", *FLAGS]) == 2
    assert main(["train", "--out", str(out), "--steps", "800", "--resume", *FLAGS]) == 0
    rows = list(csv.DictReader((out / "progress.csv").open()))
    assert [int(r["env_steps"]) for r in rows] == [400, 800]
    state = json.loads((out / "resume" / "state.json").read_text())
    assert state["env_steps"] == 800 and state["buffer_n_stored"] == 8


@pytest.mark.slow
def test_a_finished_run_keeps_its_last_policy_as_a_snapshot(tmp_path):
    """The candidate is picked on a few noisy test episodes and may be an early epoch's (a
    fine-tune's was its parent before any update), so the end of a run shorter than
    --snapshot-every must be kept for `ship --snapshots 1` to measure; once, not on resume."""
    from safetensors.numpy import load_file

    out = tmp_path / "rz"
    args = ["train", "--out", str(out), "--steps", "800", "--snapshot-every", "100000", *FLAGS]
    assert main(args) == 0
    snap = out / "snapshots" / "000000800"
    assert [p.name for p in (out / "snapshots").iterdir()] == [snap.name]
    manifest = json.loads((snap / "manifest.json").read_text())
    assert manifest["snapshot"] and manifest["env_steps"] == 800
    weights = load_file(snap / "policy.safetensors")
    learner = load_file(out / "resume" / "state.safetensors")
    assert all(np.array_equal(weights[k], learner[k]) for k in weights if k.startswith("actor."))
    before = (snap / "policy.safetensors").stat().st_mtime_ns
    assert main([*args, "--resume"]) == 0  # already finished: nothing new, nothing rewritten
    assert (snap / "policy.safetensors").stat().st_mtime_ns == before
    assert main(["train", "--out", str(out), "--steps", "1200", "--resume",
                 "--snapshot-every", "100000", *FLAGS]) == 0
    assert sorted(p.name for p in (out / "snapshots").iterdir()) == [snap.name, "000001200"]


@pytest.mark.slow
def test_an_interrupted_run_resumed_is_the_uninterrupted_run(tmp_path):
    """Stopped after its first epoch and resumed: networks, optimisers, normaliser, buffer,
    counters and every RNG come back, so the second epoch is the one it would have been."""
    whole = run_record(tmp_path / "whole", "--steps", "800", *FLAGS)
    halves = tmp_path / "halves"
    assert main(["train", "--out", str(halves), "--steps", "400", *FLAGS]) == 0
    assert_same_run(run_record(halves, "--steps", "800", "--resume", *FLAGS), whole)


@pytest.mark.slow
def test_same_seed_same_run(tmp_path):
    for name in ("a", "b"):
        assert main(["train", "--out", str(tmp_path / name), "--steps", "400", *FLAGS]) == 0
    a = (tmp_path / "a" / "candidate" / "policy.safetensors").read_bytes()
    b = (tmp_path / "b" / "candidate" / "policy.safetensors").read_bytes()
    assert a == b


@pytest.mark.slow
@pytest.mark.parametrize("to_group", [False, True], ids=["to-the-trainer", "to-the-group"])
def test_sigterm_saves_the_state_and_exits_cleanly(tmp_path, to_group):
    """A session's end signals the whole process group, env workers too: they must leave
    the stop to the trainer, which finishes its epoch with them and saves."""
    import os
    import signal

    out = tmp_path / "rz"
    proc = start_training(out, "--steps", "1000000", "--n-workers", "2", *FLAGS,
                          first_epoch_within=120)
    try:
        if to_group:
            os.killpg(proc.pid, signal.SIGTERM)
        else:
            proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=120) == 0, proc.stdout.read()
    finally:
        kill_group(proc.pid)
    rows = list(csv.DictReader((out / "progress.csv").open()))
    state = json.loads((out / "resume" / "state.json").read_text())
    assert state["env_steps"] == int(rows[-1]["env_steps"]) < 1_000_000
    assert main(["train", "--out", str(out), "--resume", "--steps",
                 str(state["env_steps"] + 400), *FLAGS]) == 0


@pytest.mark.slow
def test_init_from_starts_a_variant_from_another_runs_learner(tmp_path, capsys):
    """A chain-aware variant fine-tunes its plain primitive: it starts from the parent's
    saved networks, optimisers and normaliser (not its buffer or counters), on its own
    task, and its manifests count the parent's env steps in its budget."""
    from safetensors.torch import load_file

    from trainer.her.config import TrainConfig
    from trainer.her.train import Trainer

    parent = tmp_path / "rz"
    assert main(["train", "--out", str(parent), "--steps", "400", *FLAGS]) == 0
    saved = load_file(str(parent / "resume" / "state.safetensors"))
    cfg = TrainConfig(task="rotate-z-tilted", n_cycles=2, n_batches=2, batch_size=32,
                      hidden=32, n_test_episodes=2, buffer_size=2000, total_steps=400,
                      symmetric=True)
    fresh = Trainer(cfg, tmp_path / "plain", progress=False).learner.state_tensors()
    child = Trainer(cfg, tmp_path / "tilted", progress=False, init_from=parent)
    got = child.learner.state_tensors()
    assert set(got) == set(saved)
    assert all(np.array_equal(got[k].numpy(), saved[k].numpy()) for k in saved)
    assert not np.array_equal(fresh["actor.net.0.weight"].numpy(),
                              saved["actor.net.0.weight"].numpy())
    assert child.env_steps == 0 and child.buffer.size == 0
    child.run()
    manifest = json.loads((tmp_path / "tilted" / "candidate" / "manifest.json").read_text())
    assert manifest["task"] == "rotate-z-tilted" and manifest["env_steps"] == 400
    assert manifest["init_from"]["task"] == "rotate-z"
    # the parent saw raw inputs, the child symmetric ones: both are on record
    assert manifest["init_from"]["symmetric"] is False and manifest["config"]["symmetric"]
    assert manifest["init_from"]["env_steps"] == 400
    assert manifest["budget_env_steps"] == 800
    # the parent is named by its state's hash too, so it can be found once it has moved
    assert manifest["init_from"]["state_sha256"] == sha256_file(
        parent / "resume" / "state.safetensors")
    # resumed, it still knows where it started; a second generation adds up the budgets
    assert main(["train", "--out", str(tmp_path / "tilted"), "--resume", "--steps", "800",
                 *FLAGS[2:]]) == 0
    state = json.loads((tmp_path / "tilted" / "resume" / "state.json").read_text())
    assert state["init_from"]["env_steps"] == 400
    assert main(["train", "--task", "rotate-z-tilted", "--out", str(tmp_path / "g2"),
                 "--steps", "400", "--init-from", str(tmp_path / "tilted"), *FLAGS[2:]]) == 0
    g2 = json.loads((tmp_path / "g2" / "candidate" / "manifest.json").read_text())
    assert g2["init_from"]["budget_env_steps"] == 800 + 400
    assert g2["budget_env_steps"] == 400 + 1200
    # what models cost together: each generation holds its parents' steps, counted once
    from trainer.evaluation.lineage import spent_env_steps
    from trainer.evaluation.runners import available_models

    both = tmp_path / "models"
    both.mkdir()
    for name, run in (("rz", parent), ("tilted", tmp_path / "tilted"), ("g2", tmp_path / "g2")):
        (both / name).symlink_to(run / "candidate", target_is_directory=True)
    models = available_models(both)
    assert spent_env_steps(models, ["rz"]) == 400
    assert spent_env_steps(models, ["rz", "tilted"]) == 1200  # not 400 + 1200
    assert spent_env_steps(models, ["g2"]) == spent_env_steps(models, ["rz", "g2"]) == 1600
    assert spent_env_steps(models, ["rz", "tilted", "g2"]) == 1600
    alone = tmp_path / "alone"
    alone.mkdir()
    (alone / "g2").symlink_to(tmp_path / "g2" / "candidate", target_is_directory=True)
    assert spent_env_steps(available_models(alone), ["g2"]) == 1600  # ancestry charged


@pytest.mark.slow
def test_init_from_the_same_task_lends_the_parents_buffer(tmp_path, caplog):
    """A fine-tune of the same task (say, a lower learning rate) starts with the parent's
    saved episodes, not a cold buffer; where the cache lacks them it starts empty and says
    why, and the counters of its own run start at zero either way."""
    from trainer.her.buffer_store import BufferStore
    from trainer.her.config import TrainConfig
    from trainer.her.train import Trainer

    parent = tmp_path / "rz"
    assert main(["train", "--out", str(parent), "--steps", "400", "--snapshot-every", "400",
                 *FLAGS]) == 0
    state = json.loads((parent / "resume" / "state.json").read_text())
    stored = BufferStore(state["run_id"]).load(state["env_steps"], state["buffer_n_stored"])
    assert isinstance(stored, dict) and stored["o"].shape[0] == 4
    cfg = TrainConfig(task="rotate-z", n_cycles=2, n_batches=2, batch_size=32, hidden=32,
                      n_test_episodes=2, buffer_size=2000, total_steps=400, lr_actor=2.5e-4)
    child = Trainer(cfg, tmp_path / "slow", progress=False, init_from=parent)
    assert child.env_steps == 0 and child.buffer.size == 4
    arrays = child.buffer.arrays()
    assert all(np.array_equal(arrays[k][:4], stored[k]) for k in ("o", "ag", "g", "u"))
    assert child.init_from["buffer_episodes"] == 4
    # the parent's snapshots come along, byte for byte, so its history outlives it
    kept = sorted(d.name for d in (parent / "snapshots").iterdir())
    assert kept == ["000000400"] and child.init_from["lineage_snapshots"] == 1
    for steps in kept:
        for name in ("manifest.json", "policy.safetensors"):
            assert (tmp_path / "slow" / "lineage" / steps / name).read_bytes() == \
                (parent / "snapshots" / steps / name).read_bytes()
    child.run()
    assert child.buffer.size == 8  # its own 4 episodes beside the parent's
    BufferStore(state["run_id"]).delete()
    cold = Trainer(cfg, tmp_path / "cold", progress=False, init_from=parent)
    assert cold.buffer.size == 0 and cold.init_from["buffer_episodes"] == 0
    assert "empty replay buffer" in caplog.text and state["run_id"] in caplog.text


@pytest.mark.slow
def test_init_from_refuses_what_cannot_be_a_start(tmp_path, capsys):
    parent = tmp_path / "rz"
    assert main(["train", "--out", str(parent), "--steps", "400", *FLAGS]) == 0
    wider = [f if f != "32" else "64" for f in FLAGS]  # --hidden 64 (and batch size 64)
    assert main(["train", "--out", str(tmp_path / "a"), "--steps", "400",
                 "--init-from", str(parent), *wider]) == 2
    assert "hidden is 32" in capsys.readouterr().err
    assert main(["train", "--out", str(tmp_path / "b"), "--steps", "400",
                 "--init-from", str(tmp_path / "nowhere"), *FLAGS]) == 2
    assert "holds no training state" in capsys.readouterr().err
    assert main(["train", "--out", str(parent), "--steps", "800", "--resume",
                 "--init-from", str(parent), *FLAGS]) == 2
    assert "resumed run continues from its own state" in capsys.readouterr().err
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


@pytest.mark.slow
def test_dropped_fails_is_a_setting_of_the_run(tmp_path):
    """``--dropped-fails`` reaches the learner's rewards and the run's records, and a
    resumed run keeps it without the flag."""
    from trainer.her.config import TrainConfig
    from trainer.her.train import Trainer

    out = tmp_path / "rz"
    assert main(["train", "--out", str(out), "--steps", "400", "--dropped-fails", *FLAGS]) == 0
    state = json.loads((out / "resume" / "state.json").read_text())
    assert state["config"]["dropped_fails"] is True
    assert main(["train", "--out", str(out), "--steps", "800", "--resume", *FLAGS]) == 0
    assert json.loads((out / "resume" / "state.json").read_text())["config"]["dropped_fails"]

    floor = np.array([[1.0, 0.87, 0.03, 1.0, 0.0, 0.0, 0.0]], np.float32)  # on the floor
    palm = floor.copy()
    palm[0, 2] = 0.16
    ag = np.concatenate([palm, floor])
    small = dict(n_cycles=2, n_batches=2, batch_size=32, hidden=32, n_test_episodes=2,
                 buffer_size=2000, total_steps=400)
    plain = Trainer(TrainConfig(**small), tmp_path / "plain", progress=False)
    averse = Trainer(TrainConfig(**small, dropped_fails=True), tmp_path / "df", progress=False)
    assert np.array_equal(plain.reward_fn(ag, ag, {}), [0.0, 0.0])
    assert np.array_equal(averse.reward_fn(ag, ag, {}), [0.0, -1.0])
