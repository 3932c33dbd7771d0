"""Models loaded at start-up: every subdirectory of ``MODELS_DIR`` with a manifest.json.

``Policy.load`` checks the weights' sha256 and tensor shapes against the
manifest; a directory that fails is logged and left out, so one bad file
never takes the other models down.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from trainer.chain.planner import select_handover, select_tilted
from trainer.chain.sequence_table import SequenceTable, SequenceTableError, load_sequence_table
from trainer.chain.stage_table import load_stage_table
from trainer.hand.constants import PRIMITIVE_AXES
from trainer.policy import MANIFEST, Policy

log = logging.getLogger("service.models")


@dataclass(frozen=True)
class Registry:
    """Loaded policies by directory name, the refused directories and why, which
    model chains each axis (``primitives``) or why none does (``unresolved``), and which
    chain-aware variant takes that axis's stages that start tilted (``tilted``) and its
    stages after an episode's first (``handover``)."""

    models: dict[str, Policy] = field(default_factory=dict)
    refused: dict[str, str] = field(default_factory=dict)
    primitives: dict[str, str] = field(default_factory=dict)
    unresolved: dict[str, str] = field(default_factory=dict)
    tilted: dict[str, str] = field(default_factory=dict)
    handover: dict[str, str] = field(default_factory=dict)
    sequences: SequenceTable | None = None
    """The models directory's sequence table (``trainer.chain.sequence_table``), if any."""

    def sequence_table_info(self) -> dict[str, Any] | None:
        """What ``GET /models`` shows of the sequence table (None: there is none)."""
        table = self.sequences
        if table is None:
            return None
        chained = {*self.primitives.values(), *self.tilted.values(), *self.handover.values()}
        hashes = {self.models[n].sha256 for n in chained if n in self.models}
        return {"digest": table.digest,
                "applies": sorted(hashes) == sorted(set(table.models.values())),
                "setting": table.config, "seed": table.meta.get("seed"),
                "goals": table.meta.get("goals"),
                "sequences": {s: {"episodes": r.episodes, "succeeded": r.succeeded,
                                  "dropped": r.dropped, "predicted": r.predicted,
                                  "shift": r.shift} for s, r in sorted(table.rows.items())}}


def choose_variants(models: dict[str, Policy], chosen: Mapping[str, str]
                    ) -> tuple[dict[str, str], dict[str, str]]:
    """axis -> the model the executor runs that axis's tilted stages on by default, and
    axis -> the one it runs that axis's stages after an episode's first on.

    The planner's own rules (``select_tilted``: the chain-aware variant, else the
    end-to-end ``rotate-xyz``; ``select_handover``), kept to the axes that chain: a variant
    only ever stands in beside a plain primitive, so /models shows what episodes use.
    """
    def kept(selected: Mapping[str, Policy]) -> dict[str, str]:
        return {axis: policy.name for axis, policy in selected.items() if axis in chosen}
    return kept(select_tilted(models)), kept(select_handover(models))


def choose_primitives(models: dict[str, Policy], choice: Mapping[str, str] | None = None
                      ) -> tuple[dict[str, str], dict[str, str]]:
    """The model that chains each axis, and for the axes left without one, why.

    One primitive per axis is used as is; of several, the one ``choice``
    (PRIMITIVES) names, else the folder named after the task ('rotate-z'), as
    the trainer's executor does. Otherwise the axis is ambiguous: chained
    episodes cannot use it (which folder should?), but every model still serves
    ``/act`` and ``/models``, and the other axes still chain.
    """
    choice = dict(choice or {})
    claims: dict[str, list[str]] = {}
    for name, policy in sorted(models.items()):
        if policy.task in PRIMITIVE_AXES:
            claims.setdefault(policy.axis or PRIMITIVE_AXES[policy.task], []).append(name)
    chosen: dict[str, str] = {}
    unresolved: dict[str, str] = {}
    for axis in sorted(set(claims) | set(choice)):
        names = claims.get(axis, [])
        pick = choice.get(axis)
        if pick is not None:
            if pick in names:
                chosen[axis] = pick
            else:
                found = ", ".join(names) or "none"
                unresolved[axis] = (f"PRIMITIVES names {pick!r} for axis {axis}, but it is not a "
                                    f"loaded primitive for {axis} (loaded: {found})")
        elif len(names) == 1:
            chosen[axis] = names[0]
        else:
            named = [n for n in names if n == f"rotate-{axis}"]
            if named:
                chosen[axis] = named[0]
            else:
                unresolved[axis] = (f"{' and '.join(repr(n) for n in names)} all claim axis "
                                    f"{axis}; choose one with PRIMITIVES={axis}=NAME")
    for axis, why in unresolved.items():
        log.error("no primitive chains axis %s: %s", axis, why)
    return chosen, unresolved


def load_models(models_dir: Path, primitives: Mapping[str, str] | None = None) -> Registry:
    """Every loadable model under ``models_dir``; a bad one is logged and refused, never fatal."""
    models: dict[str, Policy] = {}
    refused: dict[str, str] = {}
    if not models_dir.is_dir():
        log.warning("models directory %s does not exist; serving no models", models_dir)
        chosen, unresolved = choose_primitives({}, primitives)
        return Registry(primitives=chosen, unresolved=unresolved)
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
    chosen, unresolved = choose_primitives(models, primitives)
    try:
        sequences = load_sequence_table(p.path for p in models.values())
    except SequenceTableError as exc:
        log.error("refusing the sequence table: %s", exc)
        sequences = None
    if sequences is not None:
        log.info("loaded the sequence table (%d sequences, digest %s...)",
                 len(sequences.rows), sequences.digest[:12])
    return Registry(models, refused, chosen, unresolved, *choose_variants(models, chosen),
                    sequences)


def model_info(name: str, policy: Policy) -> dict[str, Any]:
    """What ``GET /models`` shows: identity, training budget and measured success."""
    manifest = policy.manifest
    own = (manifest.get("evaluations") or {}).get(policy.task) or {}
    return {
        "name": name,
        "task": policy.task,
        "axis": policy.axis,
        "env_steps": manifest.get("env_steps"),
        "budget_env_steps": manifest.get("budget_env_steps", manifest.get("env_steps")),
        "success": own.get("success_rate"),
        "evaluated_episodes": own.get("episodes"),
        "untrained": bool(manifest.get("untrained", False)),
        "sha256": policy.sha256,
        "versions": {str(k): str(v) for k, v in (manifest.get("versions") or {}).items()},
        "stage_table": stage_table_info(policy),
    }


def stage_table_info(policy: Policy) -> dict[str, Any] | None:
    """The summary ``/models`` shows of a model's stage table (None: unmeasured)."""
    table = load_stage_table(policy.path, policy.sha256)
    if table is None:
        return None
    cells = table.cells.values()
    n = sum(c.stages for c in cells)
    measured = table.meta.get("measured") or {}
    return {"digest": table.digest, "stages": n,
            "success": sum(c.succeeded for c in cells) / n if n else 0.0,
            "dropped": sum(c.dropped for c in cells), "probes": measured.get("probes"),
            "seed_base": measured.get("seed_base")}
