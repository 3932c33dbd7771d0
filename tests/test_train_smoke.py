"""A two-cycle training run through the real CLI: writes a loadable checkpoint, resumes."""

from __future__ import annotations

import csv
import json

import numpy as np

from trainer.checkpoint import Policy
from trainer.cli import main

FLAGS = ["--task", "rotate-z", "--n-cycles", "2", "--n-batches", "2", "--batch-size", "32",
         "--hidden", "32", "--n-test-episodes", "2", "--buffer-size", "2000", "--no-progress"]


def test_two_cycles_then_resume(tmp_path):
    out = tmp_path / "rz"
    assert main(["train", "--out", str(out), "--steps", "400", *FLAGS]) == 0
    policy = Policy.load(out)
    assert policy.act(np.zeros(61), np.zeros(7)).shape == (20,)
    state = json.loads((out / "resume" / "state.json").read_text())
    assert state["env_steps"] == 400 and state["epoch"] == 1
    assert (out / "curve.png").stat().st_size > 1000
    # a second run into the same directory without --resume is refused, nothing overwritten
    assert main(["train", "--out", str(out), "--steps", "400", *FLAGS]) == 2
    assert main(["train", "--out", str(out), "--steps", "800", "--resume", *FLAGS]) == 0
    rows = list(csv.DictReader((out / "progress.csv").open()))
    assert [int(r["env_steps"]) for r in rows] == [400, 800]
    state = json.loads((out / "resume" / "state.json").read_text())
    assert state["env_steps"] == 800 and state["buffer_n_stored"] == 8


def test_same_seed_same_run(tmp_path):
    for name in ("a", "b"):
        assert main(["train", "--out", str(tmp_path / name), "--steps", "400", *FLAGS]) == 0
    a = (tmp_path / "a" / "policy.safetensors").read_bytes()
    b = (tmp_path / "b" / "policy.safetensors").read_bytes()
    assert a == b
