"""The policy a checkpoint holds: ``Policy.load(model_dir).act(obs, goal) -> action``.

The files (``policy.safetensors`` + ``manifest.json``) and their checks are
``trainer.checkpoint``'s; its names are re-exported here for the callers that import
them from this module. ``Policy.load`` refuses a file whose hash or tensor shapes
disagree with its manifest.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from trainer.checkpoint import (
    FORMAT_VERSION,
    MANIFEST,
    WEIGHTS,
    CheckpointError,
    actor_shapes,
    check_actor_shapes,
    header_shapes,
    read_checkpoint,
    read_manifest,
    save_policy,
)
from trainer.hand.constants import GOAL_DIM, OBS_DIM, task_spec
from trainer.her.config import TrainConfig
from trainer.her.networks import Actor, preprocess

__all__ = ["FORMAT_VERSION", "INFERENCE_BLOCK", "MANIFEST", "WEIGHTS", "CheckpointError",
           "Policy", "actor_shapes", "check_actor_shapes", "header_shapes", "read_checkpoint",
           "read_manifest", "save_policy", "save_untrained"]

INFERENCE_BLOCK = 16
"""Rows per actor call; see ``Policy.act``. Set ``policy.block = 0`` for one unpadded call."""


class Policy:
    """A deterministic actor loaded from a checkpoint: ``act(obs, goal) -> action``.

    The evaluation, the chained executor and the service all act through this.
    """

    def __init__(self, manifest: dict[str, Any], tensors: dict[str, np.ndarray],
                 path: Path | None = None) -> None:
        cfg = manifest["config"]
        self.manifest = manifest
        self.path = path
        self.name = manifest.get("name", path.name if path else "policy")
        self.task: str = manifest["task"]
        self.axis: str | None = manifest.get("axis")
        self.sha256: str = manifest["sha256"]
        self.clip_obs = float(cfg["clip_obs"])
        self.norm_clip = float(cfg["norm_clip"])
        self.symmetric = cfg.get("symmetric", False)  # absent: trained before the option
        if not isinstance(self.symmetric, bool):
            raise CheckpointError(f"{path or 'policy'}: manifest config.symmetric must be true "
                                  f"or false, got {self.symmetric!r}")
        self.stats = {k: tensors[k] for k in ("o_mean", "o_std", "g_mean", "g_std")}
        # Before building: the network's size comes from the config, not the tensors.
        check_actor_shapes(cfg, {k: v.shape for k, v in tensors.items()}, str(path or "policy"))
        self.actor = Actor(int(cfg["hidden"]), int(cfg["layers"]))
        weights = {k[len("actor."):]: torch.from_numpy(v.copy()) for k, v in tensors.items()
                   if k.startswith("actor.")}
        try:
            self.actor.load_state_dict(weights, strict=True)
        except RuntimeError as exc:
            raise CheckpointError(f"weights do not fit the manifest's network: {exc}") from exc
        self.actor.eval()
        self.block = INFERENCE_BLOCK

    @classmethod
    def load(cls, model_dir: str | Path) -> Policy:
        """The policy in ``model_dir``, its files checked first (``read_checkpoint``)."""
        model_dir = Path(model_dir)
        manifest, tensors = read_checkpoint(model_dir)
        return cls(manifest, tensors, model_dir)

    @torch.no_grad()
    def act(self, observation: np.ndarray, desired_goal: np.ndarray) -> np.ndarray:
        """Deterministic action(s): (61,) + (7,) -> (20,), or (B, 61) + (B, 7) -> (B, 20)."""
        o = np.asarray(observation, np.float64)
        g = np.asarray(desired_goal, np.float64)
        single = o.ndim == 1
        o2, g2 = np.atleast_2d(o), np.atleast_2d(g)
        if o2.shape[1:] != (OBS_DIM,) or g2.shape[1:] != (GOAL_DIM,) or o2.shape[0] != g2.shape[0]:
            raise ValueError(
                f"expected observation (B, {OBS_DIM}) and desired_goal (B, {GOAL_DIM}), "
                f"got {o.shape} and {g.shape}"
            )
        x = preprocess(o2, g2, self.stats, self.clip_obs, self.norm_clip, self.symmetric)
        n = x.shape[0]
        if self.block:
            # A GEMM of one fixed shape does the same operations for every row,
            # whatever the other rows hold; so padding every call to whole blocks
            # makes an episode's actions independent of which episodes share its
            # batch (1 or 2 workers, local or Ray, in-process or over HTTP).
            pad = (-n) % self.block
            x = np.concatenate([x, np.zeros((pad, x.shape[1]), np.float32)]) if pad else x
            u = np.concatenate([self.actor(torch.from_numpy(x[i:i + self.block])).numpy()
                                for i in range(0, x.shape[0], self.block)])[:n]
        else:
            u = self.actor(torch.from_numpy(x)).numpy()
        u = u.astype(np.float64)
        return u[0] if single else u


def save_untrained(out_dir: str | Path, task: str, hidden: int = 32, layers: int = 2,
                   seed: int = 0) -> dict[str, Any]:
    """A real, loadable checkpoint of a randomly initialised actor.

    Tests and demos of the executor and the service need a model file before
    any trained one exists; this goes through exactly the same save path.
    """
    spec = task_spec(task)
    cfg = TrainConfig(task=task, seed=seed, hidden=hidden, layers=layers)
    torch.manual_seed(seed)
    actor = Actor(hidden, layers)
    stats = {"o_mean": np.zeros(OBS_DIM), "o_std": np.ones(OBS_DIM),
             "g_mean": np.zeros(GOAL_DIM), "g_std": np.ones(GOAL_DIM)}
    weights = {k: v.detach().numpy() for k, v in actor.state_dict().items()}
    manifest: dict[str, Any] = {
        "name": Path(out_dir).name, "task": task, "axis": spec.axis, "start": spec.start,
        "config": cfg.to_dict(), "env_steps": 0, "epochs": 0, "wall_s": 0.0,
        "curve": {"env_steps": [], "test_success": []}, "untrained": True}
    return save_policy(out_dir, weights, stats, manifest)
