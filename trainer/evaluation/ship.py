"""Ship a run's candidate policy only when it measures better than the one shipped.

The trainer keeps its best policy by test success in ``<run>/candidate/``; those
tests are 10-20 episodes an epoch, +-15% noise. ``ship`` runs the candidate
and, where its record is missing or was taken on other episodes, the shipped
policy on the same held-out *selection* seeds, and replaces ``<run>/policy.safetensors``
and ``manifest.json`` only when the candidate succeeds more often (equal success: lower
mean final error). Either way the measured evaluation is recorded in each contender's
manifest (``selection_evaluations``), so asking again costs nothing until the candidate
changes. Then the policy that ships is measured once on the *report* seeds, which chose
nothing, and that is the figure its manifest records (``evaluations``): the best of several
contenders on the seeds that picked it reads high by the luck of the pick.

``snapshots=N`` puts the run's last N snapshots beside the candidate. The candidate is the
best mean of three 20-episode tests, and once three epochs in a row score 100% only
another such streak replaces it (``rotate-xyz``: its 6.96M candidate); a later snapshot
may measure better on 200 episodes, and only measuring tells.

A chain-aware variant (``rotate-z-tilted``) is shipped for the chain, and its own task does
not rank it there: its 2M snapshot measured 94.5% against the shipped 1.8M candidate's 91.0%
and lost 292 whole-test-set z-y-z cases to it while winning 183
(``results/zyz-full/tilted-2m/``). So once one is shipped, a contender that only measures
better on its own task is recorded, not shipped, unless ``replace_chain_aware`` says the
chain was measured with it (``paper-tables``) and it won there.
"""

from __future__ import annotations

import hashlib
import json
import logging
from pathlib import Path
from typing import Any

from trainer.evaluation.held_out import (
    REPORT_SEED_BASE,
    SELECTION_SEED_BASE,
    evaluate_policy,
    evaluation_key,
    format_report,
    record_evaluation,
    seed_range,
)
from trainer.files import atomic_write_bytes, write_json
from trainer.hand.constants import is_chain_aware
from trainer.her.run_dir import CANDIDATE, SNAPSHOTS
from trainer.policy import MANIFEST, WEIGHTS, read_manifest
from trainer.readout import READOUT

log = logging.getLogger("trainer")


class CandidateChanged(ValueError):
    """The run replaced its candidate while ``ship`` was measuring the old one."""


def _recorded(model_dir: Path, episodes: int, seed_base: int) -> dict[str, Any] | None:
    """A stored evaluation of these exact weights on these exact episodes, under today's
    read-out, if any."""
    manifest = read_manifest(model_dir)
    rec = (manifest.get(evaluation_key(seed_base)) or {}).get(manifest["task"])
    want = seed_range(seed_base, episodes)
    if rec and rec.get("sha256") == manifest["sha256"] and rec.get("seeds") == want \
            and "bins" in rec and rec.get("readout") == READOUT:
        return rec
    return None


def _measure(model_dir: Path, episodes: int, workers: int, seed_base: int) -> dict[str, Any]:
    rec = _recorded(model_dir, episodes, seed_base)
    if rec is None:
        rec = evaluate_policy(model_dir, episodes=episodes, workers=workers, seed_base=seed_base)
        record_evaluation(model_dir, rec)
    return rec


def _better(new: dict[str, Any], old: dict[str, Any]) -> bool:
    if new["success_rate"] != old["success_rate"]:
        return new["success_rate"] > old["success_rate"]
    return new["mean_angle_error"] < old["mean_angle_error"]


def last_snapshots(run: Path, n: int) -> list[Path]:
    """The run's ``n`` latest snapshot directories (by env steps), oldest first."""
    if n <= 0 or not (run / SNAPSHOTS).is_dir():
        return []
    found = sorted((d for d in (run / SNAPSHOTS).iterdir() if (d / MANIFEST).is_file()),
                   key=lambda d: int(d.name))
    return found[-n:]


def ship(run_dir: str | Path, episodes: int = 200, workers: int = 1,
         snapshots: int = 0, replace_chain_aware: bool = False) -> dict[str, Any]:
    """Measure, compare, and replace the shipped policy if the best contender is better.

    The contenders are the candidate and the last ``snapshots`` snapshots; the best of them
    on the selection episodes (ties: lower error, then the candidate and later snapshots
    first) is compared with the shipped policy there. A shipped chain-aware variant is
    replaced only with ``replace_chain_aware`` (``held`` in the result says one was not).
    Whatever is shipped afterwards is measured on the report episodes (``report``).
    """
    seed_base = SELECTION_SEED_BASE
    run = Path(run_dir)
    candidate = run / CANDIDATE
    if not (candidate / MANIFEST).is_file():
        raise FileNotFoundError(f"{candidate}: no candidate policy (has the run saved one?)")
    contenders = [candidate, *reversed(last_snapshots(run, snapshots))]
    measured = [(d, _measure(d, episodes, workers, seed_base)) for d in contenders]
    source, new = measured[0]
    for d, rec in measured[1:]:
        if _better(rec, new):
            source, new = d, rec
    old = _measure(run, episodes, workers, seed_base) if (run / MANIFEST).is_file() else None
    better = old is None or _better(new, old)
    held = better and old is not None and is_chain_aware(new["task"]) and not replace_chain_aware
    shipped = better and not held
    if shipped:
        weights = (source / WEIGHTS).read_bytes()
        manifest = json.loads((source / MANIFEST).read_text())
        digest = hashlib.sha256(weights).hexdigest()
        if digest != new["sha256"] or \
                manifest["sha256"] != new["sha256"]:
            raise CandidateChanged(f"{source} changed while it was measured (the run saved a "
                                   "better one); run ship again")
        manifest["name"] = run.name
        atomic_write_bytes(run / WEIGHTS, weights)  # weights first, manifest (and hash) last
        write_json(run / MANIFEST, manifest)
    report = _measure(run, episodes, workers, REPORT_SEED_BASE) \
        if (run / MANIFEST).is_file() else None
    return {"shipped": shipped, "held": held, "candidate": new, "previous": old,
            "report": report,
            "source": str(source.relative_to(run)),
            "contenders": [{"source": str(d.relative_to(run)), "sha256": r["sha256"],
                            "success_rate": r["success_rate"],
                            "mean_angle_error": r["mean_angle_error"]} for d, r in measured]}


def describe(result: dict[str, Any]) -> str:
    new, old = result["candidate"], result["previous"]
    contenders = result["contenders"]
    lines = [f"{c['source']:<20} {c['sha256'][:12]}: {c['success_rate']:.1%}, mean error "
             f"{c['mean_angle_error']:.3f} rad" for c in contenders] if len(contenders) > 1 else []
    lines += [f"best: {result['source']} {new['sha256'][:12]}: {new['success_rate']:.1%} over "
              f"{new['episodes']} selection episodes (seeds {new['seeds'][0]}.."
              f"{new['seeds'][1]})",
              format_report(new)]
    if old is not None:
        lines.append(f"shipped {old['sha256'][:12]}: {old['success_rate']:.1%}, mean error "
                     f"{old['mean_angle_error']:.3f} rad")
    if result["shipped"]:
        lines.append(f"shipped {result['source']}")
    elif result.get("held"):
        lines.append(f"kept the shipped policy: {result['source']} measures better on its own "
                     f"task, but {new['task']} is chain-aware and the chain decides; measure "
                     "both with paper-tables, and ship --replace-chain-aware if it wins there")
    else:
        lines.append(f"kept the shipped policy: {result['source']} is not better")
    report = result.get("report")
    if report is not None:
        lines.append(f"shipped policy {report['sha256'][:12]} on the report seeds "
                     f"{report['seeds'][0]}..{report['seeds'][1]} (chose nothing): "
                     f"{report['success_rate']:.1%}, drops {report['drop_rate']:.1%}, "
                     f"read {report['readout']}: the figure its manifest records")
    return "\n".join(lines)
