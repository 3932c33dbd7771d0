"""How each sequence's first plan fares as a whole ``converge`` episode: measured, per model set.

A plan's score (``planner.Planner.score``) is an open-loop prediction: the product of its
stages' measured success. ``converge`` then re-plans after every stage, and it recovers
some first plans' misses far better than others'. On 100 uniform dev goals, z-y-z first
plans were predicted 0.80 and succeeded 0.94; the other plans "auto" took were predicted
0.88 and succeeded 0.89 (docs/results.md, "Hold trials"). Ranking first plans by their
open-loop score therefore picked the sequences converge recovers worst.

This table closes that gap with measurements, not rules: for every sequence, the first
plans of that sequence on a dev stream of uniform goals (``trainer sequence-table``), each
with its predicted score and the episode's outcome under the strict read-out. Per sequence
one logit shift ``b`` is fitted so that ``sigmoid(logit(p) + b)`` averages to the measured
success over its episodes (Platt scaling with the slope held at one: a few failures per
sequence can place an intercept, not a slope), shrunk towards the shift fitted on all
sequences together by ``prior`` pseudo-episodes. "auto" ranks a ``converge`` episode's
first plans by the calibrated score, and keeps the sequence whose first plans succeeded
most often (``incumbent``) unless another is likelier by the rules' ``route_margin``, as a
re-plan keeps its route: on two dev streams the plans "auto" preferred by less were as
likely to lose as to win (docs/results.md, "The sequence table"). Re-plans, open loop and
fixed sequences are untouched.

The table applies only where it was measured: the same models (every model the planner
holds, by weights hash) and the same episode settings (mode, ``tilted_stages``, stage
steps, budget, ``split_large`` and the rules). Anywhere else "auto" ranks by the open-loop
score, as it would without a table: a retrained model is uncalibrated until the command
runs again, and no code changes.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from trainer.chain.request import CHAINED
from trainer.chain.rules import DEFAULT_RULES

TABLE_FILE = "sequence_table.json"
"""Where a models directory keeps its sequence table (beside the model folders)."""
TABLE_FORMAT = 1
P_CLIP = 1e-4
"""Predicted scores are read within [P_CLIP, 1 - P_CLIP], so a logit is finite."""
SHIFT_BOUND = 10.0
"""The largest logit shift fitted (a sequence that never failed would otherwise ask for an
infinite one)."""


SEQUENCES_KEY = "+sequences:"
"""How an evaluation digest's model key names the sequence table (``available_models``)."""


def ranks_first_plan(req: Any) -> bool:
    """Whether a sequence table can decide anything of ``req``'s episode: a chained
    ``converge`` episode whose first plan "auto" chooses."""
    return (getattr(req, "policy", None) == CHAINED and getattr(req, "mode", None) == "converge"
            and getattr(req, "sequence", None) == "auto" and getattr(req, "axes", None) is None)


class SequenceTableError(ValueError):
    """A sequence table that cannot be read as one."""


def logit(p: float) -> float:
    p = min(max(float(p), P_CLIP), 1.0 - P_CLIP)
    return math.log(p / (1.0 - p))


def sigmoid(x: float) -> float:
    return 1.0 / (1.0 + math.exp(-x)) if x >= 0 else math.exp(x) / (1.0 + math.exp(x))


def fit_shift(predicted: Sequence[float], target_mean: float) -> float:
    """The ``b`` with mean(sigmoid(logit(p) + b)) == ``target_mean`` (bisection; the mean
    rises with ``b``), within +-``SHIFT_BOUND``."""
    if not predicted:
        return 0.0
    logits = [logit(p) for p in predicted]

    def mean_at(b: float) -> float:
        return sum(sigmoid(x + b) for x in logits) / len(logits)

    lo, hi = -SHIFT_BOUND, SHIFT_BOUND
    if target_mean <= mean_at(lo):
        return lo
    if target_mean >= mean_at(hi):
        return hi
    for _ in range(100):
        mid = 0.5 * (lo + hi)
        if mean_at(mid) < target_mean:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


@dataclass(frozen=True)
class SequenceRow:
    """One sequence's measured first plans."""

    episodes: int
    succeeded: int
    dropped: int
    predicted: float
    """The mean open-loop score of its first plans."""
    shift: float
    """The fitted logit shift (shrunk towards the pooled one)."""

    @property
    def rate(self) -> float:
        return self.succeeded / self.episodes if self.episodes else 0.0


def episode_config(req: Any) -> dict[str, Any]:
    """What of a request decides how a chained episode recovers from its first plan: what
    a table must share with a request to apply to it."""
    return {"mode": req.mode, "tilted_stages": req.tilted_stages,
            "steps_per_stage": int(req.steps_per_stage), "budget": int(req.total_budget),
            "split_large": bool(req.split_large), "rules": req.chain_rules.as_dict()}


def completed(config: Mapping[str, Any]) -> dict[str, Any]:
    """A measured ``episode_config`` with the rules added since it was measured at their
    defaults: a new rule's default keeps the old episodes bit for bit
    (``trainer.chain.rules``), so a table measured before it still describes them."""
    out = dict(config)
    rules = out.get("rules")
    if isinstance(rules, Mapping):
        out["rules"] = {**DEFAULT_RULES.as_dict(), **rules}
    return out


@dataclass
class SequenceTable:
    """Per sequence, its first plans' calibration for one model set and episode setting."""

    models: dict[str, str]
    """model name -> weights sha256: every model the planner held when it was measured."""
    config: dict[str, Any]
    """``episode_config`` of the measured requests."""
    rows: dict[str, SequenceRow]
    pooled_shift: float
    meta: dict[str, Any] = field(default_factory=dict)
    digest: str = ""

    def applies(self, hashes: Iterable[str], req: Any) -> bool:
        """Whether this table measured these models (their weights hashes, all of them) and
        this request's episode setting."""
        return sorted(set(hashes)) == sorted(set(self.models.values())) \
            and episode_config(req) == completed(self.config)

    def incumbent(self, candidates: Sequence[str]) -> str | None:
        """Of ``candidates``, the sequence whose first plans succeeded most often (one
        success and one failure added, so a sequence of few episodes does not lead; ties:
        the earlier): the one a first plan keeps unless another is clearly likelier."""
        measured = [s for s in candidates if s in self.rows]
        if not measured:
            return None
        return max(measured, key=lambda s: (self.rows[s].succeeded + 1)
                   / (self.rows[s].episodes + 2))

    def calibrated(self, sequence: str, p: float) -> float:
        """A first plan's open-loop score ``p`` as its sequence's episodes bear it out (a
        sequence not measured takes the pooled shift)."""
        row = self.rows.get(sequence)
        return sigmoid(logit(p) + (self.pooled_shift if row is None else row.shift))

    def document(self) -> dict[str, Any]:
        return {"format": TABLE_FORMAT, "kind": "sequence-table", "models": self.models,
                "config": self.config, "pooled_shift": self.pooled_shift, **self.meta,
                "sequences": {s: {"episodes": r.episodes, "succeeded": r.succeeded,
                                  "dropped": r.dropped, "predicted": r.predicted,
                                  "shift": r.shift}
                              for s, r in sorted(self.rows.items())}}


def table_digest(doc: Mapping[str, Any]) -> str:
    """sha256 over what the planner reads: models, setting, shifts (not the metadata)."""
    body = {"models": doc["models"], "config": doc["config"],
            "pooled": round(float(doc["pooled_shift"]), 6),
            "shifts": {s: round(float(r["shift"]), 6) for s, r in doc["sequences"].items()}}
    return hashlib.sha256(json.dumps(body, sort_keys=True).encode()).hexdigest()


def fit_table(outcomes: Mapping[str, Sequence[tuple[float, bool, bool]]],
              models: Mapping[str, str], config: Mapping[str, Any], prior: float,
              meta: Mapping[str, Any] | None = None) -> SequenceTable:
    """A table from each sequence's (predicted score, success, dropped) first plans,
    its numbers rounded as its file keeps them (so a table reads back as it was fitted).

    The pooled shift fits every episode together; a sequence's own target is its measured
    successes plus ``prior`` pseudo-episodes at what the pooled shift predicts for its
    plans, so a sequence of few episodes reads as the pool."""
    if prior < 0:
        raise ValueError(f"prior must be >= 0, got {prior}")
    every = [o for rows in outcomes.values() for o in rows]
    if not every:
        raise ValueError("no episodes to fit")
    pooled = fit_shift([p for p, _, _ in every], sum(s for _, s, _ in every) / len(every))
    rows = {}
    for seq, mine in sorted(outcomes.items()):
        if not mine:
            continue
        ps = [p for p, _, _ in mine]
        at_pool = sum(sigmoid(logit(p) + pooled) for p in ps) / len(ps)
        won = sum(s for _, s, _ in mine)
        target = (won + prior * at_pool) / (len(mine) + prior)
        rows[seq] = SequenceRow(len(mine), int(won), int(sum(d for _, _, d in mine)),
                                round(sum(ps) / len(ps), 6), round(fit_shift(ps, target), 6))
    table = SequenceTable(dict(models), dict(config), rows, round(pooled, 6),
                          {"prior": prior, **dict(meta or {})})
    table.digest = table_digest(table.document())
    return table


def write_sequence_table(models_dir: str | Path, table: SequenceTable) -> Path:
    path = Path(models_dir) / TABLE_FILE
    doc = table.document()
    doc["digest"] = table.digest
    path.write_text(json.dumps(doc, indent=1) + "\n")
    return path


def parse_sequence_table(doc: Mapping[str, Any], where: str = "sequence table"
                         ) -> SequenceTable:
    """A table from its JSON document, every field checked (SequenceTableError)."""
    if doc.get("format") != TABLE_FORMAT or doc.get("kind") != "sequence-table":
        raise SequenceTableError(f"{where}: not a sequence table of format {TABLE_FORMAT}")
    try:
        models = {str(k): str(v) for k, v in dict(doc["models"]).items()}
        config = dict(doc["config"])
        pooled = float(doc["pooled_shift"])
        rows = {}
        for seq, r in dict(doc["sequences"]).items():
            row = SequenceRow(int(r["episodes"]), int(r["succeeded"]), int(r["dropped"]),
                              float(r["predicted"]), float(r["shift"]))
            if not 0 <= row.succeeded <= row.episodes or not 0 <= row.dropped <= row.episodes:
                raise SequenceTableError(f"{where}: {seq} counts more outcomes than episodes")
            if not all(math.isfinite(v) for v in (row.predicted, row.shift)):
                raise SequenceTableError(f"{where}: {seq} has a non-finite value")
            rows[str(seq)] = row
    except (KeyError, TypeError, ValueError) as exc:
        if isinstance(exc, SequenceTableError):
            raise
        raise SequenceTableError(f"{where}: malformed ({exc!r})") from None
    if not math.isfinite(pooled):
        raise SequenceTableError(f"{where}: non-finite pooled shift")
    meta = {k: v for k, v in doc.items() if k not in ("format", "kind", "models", "config",
                                                     "pooled_shift", "sequences", "digest")}
    table = SequenceTable(models, config, rows, pooled, meta)
    table.digest = table_digest(table.document())
    return table


def table_path(model_dirs: Iterable[str | Path | None]) -> Path | None:
    """The sequence table of a model set: in the one directory that holds every model's
    folder (a models directory); None when the models live apart, or there is none."""
    parents = {Path(d).resolve().parent for d in model_dirs if d is not None}
    if len(parents) != 1:
        return None
    path = parents.pop() / TABLE_FILE
    return path if path.is_file() else None


def load_sequence_table(model_dirs: Iterable[str | Path | None]) -> SequenceTable | None:
    """The models' sequence table (``table_path``), read and checked; None without one."""
    path = table_path(model_dirs)
    if path is None:
        return None
    try:
        doc = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise SequenceTableError(f"{path}: not JSON ({exc})") from None
    return parse_sequence_table(doc, str(path))
