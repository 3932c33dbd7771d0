"""Models loaded at start-up: every subdirectory of ``MODELS_DIR`` with a manifest.json.

``Policy.load`` checks the weights' sha256 and tensor shapes against the
manifest; a directory that fails is logged and left out, so one bad file
never takes the other models down.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from trainer.checkpoint import MANIFEST, Policy

log = logging.getLogger("service.models")


@dataclass(frozen=True)
class Registry:
    """Loaded policies by directory name, plus the refused directories and why."""

    models: dict[str, Policy] = field(default_factory=dict)
    refused: dict[str, str] = field(default_factory=dict)


def load_models(models_dir: Path) -> Registry:
    models: dict[str, Policy] = {}
    refused: dict[str, str] = {}
    if not models_dir.is_dir():
        log.warning("models directory %s does not exist; serving no models", models_dir)
        return Registry()
    for sub in sorted(p for p in models_dir.iterdir() if (p / MANIFEST).is_file()):
        try:
            policy = Policy.load(sub)
        except Exception as exc:  # CheckpointError, or anything a broken file raises
            refused[sub.name] = str(exc)
            log.error("refusing model %s: %s", sub.name, exc)
            continue
        if policy.name != sub.name:
            log.warning("model %s: manifest names it %r; serving it as %r",
                        sub.name, policy.name, sub.name)
            policy.name = sub.name
        models[sub.name] = policy
        log.info("loaded model %s (task %s, sha256 %s...)", sub.name, policy.task,
                 policy.sha256[:12])
    return Registry(models, refused)


def model_info(name: str, policy: Policy) -> dict[str, Any]:
    """What ``GET /models`` shows: identity, training budget and measured success."""
    manifest = policy.manifest
    own = (manifest.get("evaluations") or {}).get(policy.task) or {}
    return {
        "name": name,
        "task": policy.task,
        "axis": policy.axis,
        "env_steps": manifest.get("env_steps"),
        "success": own.get("success_rate"),
        "evaluated_episodes": own.get("episodes"),
        "untrained": bool(manifest.get("untrained", False)),
        "sha256": policy.sha256,
        "versions": {str(k): str(v) for k, v in (manifest.get("versions") or {}).items()},
    }
