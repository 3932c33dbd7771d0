"""The replay buffer between sessions: saved outside the work tree, found by run id,
refused when it belongs to another run or save, carried over when its size changes."""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path

import numpy as np
import pytest

from trainer.cli import main
from trainer.files import cache_root
from trainer.her.buffer_store import BufferMismatch, BufferStore
from trainer.her.replay import EpisodeBuffer
from trainer.her.train import Trainer

FLAGS = ["--task", "rotate-z", "--n-cycles", "2", "--n-batches", "2", "--batch-size", "32",
         "--hidden", "32", "--n-test-episodes", "2", "--no-progress"]
DIMS = {"o": 3, "g": 2, "u": 1}


def _episodes(first: int, n: int, T: int = 4) -> dict[str, np.ndarray]:
    """Episodes whose every entry is their 1-based serial number: zeros mean 'no episode'."""
    serial = np.arange(first, first + n, dtype=np.float32)[:, None, None]
    return {"o": np.broadcast_to(serial, (n, T + 1, 3)).copy(),
            "ag": np.broadcast_to(serial, (n, T + 1, 2)).copy(),
            "g": np.broadcast_to(serial, (n, T, 2)).copy(),
            "u": np.broadcast_to(serial, (n, T, 1)).copy()}


def _cache() -> Path:
    return Path(os.environ["DAVENPORT_CACHE"])


def test_the_cache_is_davenport_cache_else_xdg_else_home(monkeypatch, tmp_path):
    """``trainer.files.cache_root``, where the buffers and the dev test-set draws go."""
    monkeypatch.setenv("DAVENPORT_CACHE", str(tmp_path / "mine"))
    assert cache_root() == tmp_path / "mine"
    assert BufferStore("rz-1").dir == tmp_path / "mine" / "replay" / "rz-1"
    monkeypatch.delenv("DAVENPORT_CACHE")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cache_root() == tmp_path / "xdg" / "davenport-hrl"
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path))
    assert cache_root() == tmp_path / ".cache" / "davenport-hrl"


@pytest.mark.slow
def test_buffer_is_saved_outside_the_run_and_found_on_resume(tmp_path, caplog):
    out = tmp_path / "rz"
    assert main(["train", "--out", str(out), "--steps", "400", *FLAGS]) == 0
    state = json.loads((out / "resume" / "state.json").read_text())
    store = BufferStore(state["run_id"])
    assert store.path.is_file() and _cache() in store.path.parents
    assert not list(out.rglob("*.npz")), "no buffer may be written into the run directory"
    saved = dict(np.load(store.path))
    caplog.set_level(logging.INFO, logger="trainer")
    from trainer.her.config import TrainConfig

    cfg = TrainConfig.from_dict({**state["config"], "total_steps": 800})
    trainer = Trainer(cfg, out, resume=True, progress=False)
    assert "replay buffer restored: 4 episodes" in caplog.text
    for key in ("o", "ag", "g", "u"):
        np.testing.assert_array_equal(trainer.buffer.arrays()[key], saved[key])


@pytest.mark.slow
def test_a_buffer_from_another_save_or_run_is_refused(tmp_path, caplog):
    out = tmp_path / "rz"
    assert main(["train", "--out", str(out), "--steps", "400", *FLAGS]) == 0
    state = json.loads((out / "resume" / "state.json").read_text())
    store = BufferStore(state["run_id"])
    # counters disagree: the state is at 400 steps, the buffer claims 999
    info = json.loads((store.dir / "replay.json").read_text())
    (store.dir / "replay.json").write_text(json.dumps({**info, "env_steps": 999}))
    assert isinstance(store.load(400, 4), BufferMismatch)
    caplog.set_level(logging.WARNING, logger="trainer")
    assert main(["train", "--out", str(out), "--steps", "800", "--resume", *FLAGS]) == 0
    assert "EMPTY replay buffer" in caplog.text and "saved at env step 999" in caplog.text
    # another run's id under this run's name
    other = BufferStore("rotate-z-s0-other")
    other.dir.mkdir(parents=True)
    (other.dir / "replay.npz").write_bytes(store.path.read_bytes())
    (other.dir / "replay.json").write_text(json.dumps({**info, "run_id": "someone-else"}))
    got = other.load(info["env_steps"], info["n_stored"])
    assert isinstance(got, BufferMismatch) and "someone-else" in got.reason


@pytest.mark.slow
def test_no_buffer_on_a_new_machine_warns_and_starts_empty(tmp_path, caplog, monkeypatch):
    out = tmp_path / "rz"
    assert main(["train", "--out", str(out), "--steps", "400", *FLAGS]) == 0
    monkeypatch.setenv("DAVENPORT_CACHE", str(tmp_path / "fresh-machine"))
    caplog.set_level(logging.WARNING, logger="trainer")
    assert main(["train", "--out", str(out), "--steps", "800", "--resume", *FLAGS]) == 0
    assert "no replay buffer for run" in caplog.text


def _actor(trainer: Trainer) -> dict[str, np.ndarray]:
    return {k: v.copy() for k, v in trainer.learner.actor_weights().items()}


@pytest.mark.slow
def test_trained_networks_with_an_empty_buffer_collect_before_they_fit(tmp_path, caplog,
                                                                       monkeypatch):
    """A lost buffer must not cost the networks what they learnt: no gradient step until
    the buffer is refilled, and a run stopped mid-refill goes on refilling after resume."""
    from trainer.her.config import TrainConfig

    out = tmp_path / "rz"
    small = [*FLAGS, "--buffer-size", "800"]  # 8 episodes: refilled after two epochs
    assert main(["train", "--out", str(out), "--steps", "400", *small]) == 0
    monkeypatch.setenv("DAVENPORT_CACHE", str(tmp_path / "fresh-machine"))
    caplog.set_level(logging.INFO, logger="trainer")
    state = json.loads((out / "resume" / "state.json").read_text())
    cfg = TrainConfig.from_dict({**state["config"], "total_steps": 800})
    trainer = Trainer(cfg, out, resume=True, progress=False)
    assert trainer.buffer.size == 0 and trainer.refill_to == 8
    before = _actor(trainer)
    trainer.run()
    assert trainer.buffer.size == 4
    assert all(np.array_equal(before[k], v) for k, v in _actor(trainer).items())
    assert json.loads((out / "resume" / "state.json").read_text())["refill_to"] == 8
    cfg = TrainConfig.from_dict({**state["config"], "total_steps": 1600})
    trainer = Trainer(cfg, out, resume=True, progress=False)
    assert trainer.buffer.size == 4 and trainer.refill_to == 8
    trainer.run()
    assert "refilled (8 episodes): updates resume" in caplog.text and trainer.refill_to == 0
    assert any(not np.array_equal(before[k], v) for k, v in _actor(trainer).items())


@pytest.mark.parametrize("new_capacity", [3, 8, 20])
def test_other_capacity_keeps_the_newest_episodes_and_never_samples_an_empty_one(new_capacity):
    old = EpisodeBuffer(8 * 4, 4, DIMS)  # 8 episodes, filled 13 times round: wrapped
    old.store(_episodes(1, 13))
    new = EpisodeBuffer(new_capacity * 4, 4, DIMS)
    new.load_arrays(old.arrays())
    kept = min(new_capacity, 8)
    assert new.size == kept
    held = sorted(new.o[: new.size, 0, 0].tolist())
    assert held == list(range(14 - kept, 14)), "the newest episodes, each once"
    rng = np.random.default_rng(0)
    reward = lambda ag, g, info: -(ag[:, 0] != g[:, 0]).astype(np.float32)  # noqa: E731
    batch = new.sample(4096, rng, reward, 0.8)
    assert batch["o"].min() >= 14 - kept, "sampled a slot that holds no episode"
    new.store(_episodes(100, 1))  # the ring continues after the carried-over episodes
    assert 100 in new.o[: new.size, 0, 0]


def test_same_capacity_restores_the_ring_slot_for_slot():
    old = EpisodeBuffer(8 * 4, 4, DIMS)
    old.store(_episodes(1, 13))
    new = EpisodeBuffer(8 * 4, 4, DIMS)
    new.load_arrays(old.arrays())
    assert new.n_stored == 13
    np.testing.assert_array_equal(new.o, old.o)


@pytest.mark.slow
def test_resume_with_a_larger_buffer_size_through_the_cli(tmp_path):
    out = tmp_path / "rz"
    small = ["--buffer-size", "300"]  # 3 episodes: the 4 of the first epoch wrap it
    assert main(["train", "--out", str(out), "--steps", "400", *FLAGS, *small]) == 0
    assert main(["train", "--out", str(out), "--steps", "800", "--resume", *FLAGS,
                 "--buffer-size", "2000"]) == 0
    state = json.loads((out / "resume" / "state.json").read_text())
    arrays = np.load(BufferStore(state["run_id"]).path)
    assert arrays["o"].shape[0] == 3 + 4 and int(arrays["n_stored"][0]) == 7
    assert (np.abs(arrays["o"]).reshape(7, -1).max(axis=1) > 0).all()
