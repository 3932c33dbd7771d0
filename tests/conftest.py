"""Shared fixtures: small but real checkpoints, made through the project's own save path."""

from __future__ import annotations

import os
import warnings

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
warnings.filterwarnings("ignore", message=".*AdroitHand.*")


@pytest.fixture(scope="session")
def tiny_models(tmp_path_factory):
    """models/ with untrained rotate-x/y/z checkpoints (hidden 32) for executor/service tests."""
    from trainer.policy import save_untrained

    root = tmp_path_factory.mktemp("models")
    for i, task in enumerate(("rotate-x", "rotate-y", "rotate-z")):
        save_untrained(root / task, task, hidden=32, seed=i)
    return root


@pytest.fixture(scope="session")
def tiny_models_e2e(tmp_path_factory):
    """``tiny_models`` plus an untrained rotate-xyz: the chained and the end-to-end rows of
    an evaluation (paper-tables, twins)."""
    from trainer.policy import save_untrained

    root = tmp_path_factory.mktemp("models-e2e")
    for i, task in enumerate(("rotate-x", "rotate-y", "rotate-z", "rotate-xyz")):
        save_untrained(root / task, task, hidden=32, seed=i)
    return root


@pytest.fixture(autouse=True)
def _replay_cache(tmp_path_factory, monkeypatch):
    """Training runs in tests keep their replay buffers in a temp cache, never in ~/.cache."""
    monkeypatch.setenv("DAVENPORT_CACHE", str(tmp_path_factory.mktemp("cache")))
