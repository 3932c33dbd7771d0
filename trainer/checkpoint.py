"""The checkpoint format: safetensors weights + a JSON manifest; nothing is ever unpickled.

A model directory (``models/<name>/``, a run's ``candidate/`` or one of its
``snapshots/<env_steps>/``) holds ``policy.safetensors`` (actor weights and the o/g
normaliser mean and std) and ``manifest.json`` (task, sizes, config, env steps, curve,
evaluation, versions, sha256 of the weights). ``read_checkpoint`` refuses a directory
whose hash or tensor shapes disagree with its manifest.

This module knows the files, not the network: numpy and safetensors only, no torch, so
the trainer's run directory (``trainer.her.run_dir``) writes checkpoints without
importing the policy that acts from them (``trainer.policy``), which sits above it.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
from safetensors import safe_open
from safetensors.numpy import load_file as load_numpy
from safetensors.numpy import save_file as save_numpy

from trainer.files import sha256_file, versions, write_json
from trainer.hand.constants import ACTION_DIM, GOAL_DIM, OBS_DIM

WEIGHTS = "policy.safetensors"
MANIFEST = "manifest.json"
FORMAT_VERSION = 1
NORMALISERS = (("o_mean", OBS_DIM), ("o_std", OBS_DIM), ("g_mean", GOAL_DIM), ("g_std", GOAL_DIM))
"""The normaliser tensors every checkpoint holds beside ``actor.*``, with their length."""


class CheckpointError(ValueError):
    """A checkpoint that is missing, tampered with, or of the wrong shape."""


def save_policy(
    out_dir: str | Path,
    actor_weights: dict[str, np.ndarray],
    stats: dict[str, np.ndarray],
    manifest: dict[str, Any],
) -> dict[str, Any]:
    """Write weights then manifest (hash last), so a reader never sees a mismatched pair."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    tensors = {f"actor.{k}": np.ascontiguousarray(v, np.float32) for k, v in actor_weights.items()}
    tensors.update({k: np.ascontiguousarray(v, np.float64) for k, v in stats.items()})
    fd, tmp = tempfile.mkstemp(dir=out, prefix=".policy.")
    os.close(fd)
    save_numpy(tensors, tmp)
    os.chmod(tmp, 0o644)
    os.replace(tmp, out / WEIGHTS)
    full = {
        **manifest,
        "format_version": FORMAT_VERSION,
        "weights": WEIGHTS,
        "sha256": sha256_file(out / WEIGHTS),
        "shapes": {k: list(v.shape) for k, v in sorted(tensors.items())},
        "obs_dim": OBS_DIM,
        "goal_dim": GOAL_DIM,
        "action_dim": ACTION_DIM,
    }
    full.setdefault("versions", versions())
    write_json(out / MANIFEST, full)
    return full


def read_manifest(model_dir: str | Path) -> dict[str, Any]:
    path = Path(model_dir) / MANIFEST
    if not path.is_file():
        raise CheckpointError(f"{path}: no manifest (is {model_dir} a model directory?)")
    try:
        manifest = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise CheckpointError(f"{path}: manifest is not valid JSON ({exc})") from exc
    for key in ("sha256", "shapes", "config", "task", "weights"):
        if key not in manifest:
            raise CheckpointError(f"{path}: manifest lacks {key!r}")
    return manifest


def actor_shapes(config: dict[str, Any], n_tensors: int) -> dict[str, tuple[int, ...]]:
    """The ``actor.*`` tensor shapes the manifest's ``config.hidden``/``layers`` imply.

    Checked against the file before any network is built: the network is sized
    by the config, so a manifest whose ``hidden`` says 10**9 would otherwise
    allocate for it (and exhaust memory) before its tensors were ever compared.
    ``n_tensors`` (the file's count of actor tensors) bounds ``layers`` first, so
    not even this dict can be made huge.
    """
    hidden, layers = config.get("hidden"), config.get("layers")
    for key, value in (("hidden", hidden), ("layers", layers)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise CheckpointError(f"manifest config.{key} must be a positive integer, "
                                  f"got {value!r}")
    assert isinstance(hidden, int) and isinstance(layers, int)
    if 2 * (layers + 1) != n_tensors:
        raise CheckpointError(f"manifest config.layers={layers} needs {2 * (layers + 1)} actor "
                              f"tensors; the weights have {n_tensors}")
    shapes: dict[str, tuple[int, ...]] = {}
    width = OBS_DIM + GOAL_DIM
    for i in range(layers + 1):
        out = hidden if i < layers else ACTION_DIM
        shapes[f"actor.net.{2 * i}.weight"] = (out, width)
        shapes[f"actor.net.{2 * i}.bias"] = (out,)
        width = out
    return shapes


def check_actor_shapes(config: dict[str, Any], shapes: dict[str, tuple[int, ...]],
                       where: str) -> None:
    """Refuse weights whose actor tensors are not the network ``config`` describes."""
    actual = {k: tuple(v) for k, v in shapes.items() if k.startswith("actor.")}
    expected = actor_shapes(config, len(actual))
    if actual != expected:
        wrong = sorted(k for k in expected.keys() | actual.keys()
                       if expected.get(k) != actual.get(k))
        raise CheckpointError(
            f"{where}: weights do not fit the manifest's network (config.hidden="
            f"{config['hidden']}, config.layers={config['layers']}): {wrong[0]} is "
            f"{actual.get(wrong[0])}, the config makes it {expected.get(wrong[0])}")


def header_shapes(path: Path) -> dict[str, tuple[int, ...]]:
    """Tensor shapes from a safetensors file's header alone (no tensor data is read)."""
    try:
        with safe_open(str(path), framework="numpy") as f:
            return {k: tuple(f.get_slice(k).get_shape()) for k in f.keys()}  # noqa: SIM118
    except Exception as exc:  # safetensors raises its own error types
        raise CheckpointError(f"{path}: not a readable safetensors file ({exc})") from exc


def read_checkpoint(model_dir: str | Path) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """A model directory's manifest and tensors, every check passed.

    Shapes first, from the header: the manifest's, the file's and the config's must
    agree before the weights are hashed, read or a network is built for them.
    """
    model_dir = Path(model_dir)
    manifest = read_manifest(model_dir)
    weights = model_dir / manifest["weights"]
    if Path(manifest["weights"]).name != manifest["weights"] or not weights.is_file():
        raise CheckpointError(f"{model_dir}: weight file {manifest['weights']!r} missing")
    expected = {k: tuple(v) for k, v in manifest["shapes"].items()}
    if not isinstance(manifest["config"], dict):
        raise CheckpointError(f"{model_dir}: manifest config is not an object")
    check_actor_shapes(manifest["config"], expected, str(model_dir / MANIFEST))
    if header_shapes(weights) != expected:
        raise CheckpointError(f"{weights}: tensor shapes differ from the manifest")
    digest = sha256_file(weights)
    if digest != manifest["sha256"]:
        raise CheckpointError(
            f"{weights}: sha256 {digest[:12]}... does not match the manifest's "
            f"{manifest['sha256'][:12]}...; the file was changed or corrupted"
        )
    try:
        tensors = load_numpy(str(weights))
    except Exception as exc:  # safetensors raises its own error types
        raise CheckpointError(f"{weights}: not a readable safetensors file ({exc})") from exc
    actual = {k: tuple(v.shape) for k, v in tensors.items()}
    if expected != actual:
        raise CheckpointError(f"{weights}: tensor shapes differ from the manifest")
    for k, dim in NORMALISERS:
        if actual.get(k) != (dim,):
            raise CheckpointError(f"{weights}: normaliser {k} must have shape ({dim},)")
    return manifest, tensors
