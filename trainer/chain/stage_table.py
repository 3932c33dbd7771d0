"""A model's measured stage table: how surely it makes a chained stage, by where it starts.

A manifest measures a primitive on its own task, from its training start, by |goal angle|.
A chain hands it other starts: after a first stage the hand is where the last one left it,
and after an x or y stage the cube lies on a side face or upside down. The stage table
measures each model on exactly those stage starts, on dev seeds of its own
(``trainer stage-table``, ``trainer.evaluation.stage_tables``), and the planner scores its
plans from it, so a retrained model needs a new table, not new rules.

A cell is (axis, context, tipped bin, signed-angle bin):

- ``context``: "first", the episode's first stage, from the settled reset; "handover", any
  later stage, from where the stage before left the hand and the cube;
- ``tipped``: the cube's own z axis from upright at the stage's start
  (``quaternion.tipped``), binned by ``TIPPED_EDGES``: upright, on a side, upside down;
- ``angle``: the signed turn asked of the stage, binned by ``ANGLE_EDGES`` mirrored, so a
  model that turns one way surer than the other shows it.

Each cell counts stages, successes (the stage's goal within the success bar and held for
the rules' ``stage_hold_steps``, undropped, within the stage budget), drops and the summed
final error. Sparse cells are read through their coarser cells (``StageTable.success``).

A plan's last stage must do more than reach its goal: the read-out (``trainer.readout``)
wants the target held ``HOLD_STEPS`` undropped, by the model that reached it. Reaching and
holding are different skills (on the dev set's uniform goals, six of the nine episodes
``auto`` lost had reached the target and then let the cube drift off or fall while
holding it), so a cell also counts its hold trials: stages that succeeded and were then
held on, and how many of them held the read-out's ``HOLD_STEPS`` (``hold_trials``,
``held``). A final stage's prediction is the stage's success times its hold rate
(``StageTable.estimates`` with ``final``), which the planner reads only with
``rules.score_holds`` (off: it chose worse on the dev set, ``docs/results.md``).

The file is ``stage_table.json`` beside the model's manifest, keyed by the weights' sha256:
a table of other weights is not read (``load_stage_table``).
"""

from __future__ import annotations

import bisect
import hashlib
import json
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

TABLE_FILE = "stage_table.json"
TABLE_FORMAT = 2
READ_FORMATS = (1, 2)
"""Formats read: 1 has no hold trials (its final stages are predicted as its others)."""
CONTEXTS = ("first", "handover")
FIRST, HANDOVER = CONTEXTS
ANGLE_EDGES = (0.25, 0.8, 1.4, 1.8, 2.4)
"""|angle| bin edges (rad), mirrored for negative turns, pi closing both ends: corrections
under 0.25, then up to a quarter turn in two, around it, and the large turns in three,
where the primitives' one-way asymmetries sit."""
TIPPED_EDGES = (0.3, 2.0)
"""Tipped-angle bin edges (rad): upright (every primitive's training start is under ~0.25
at p90, ``results/start_poses``), on a side face (around pi/2), upside down."""
TIPPED_LABELS = ("upright", "on a side", "upside down")


def signed_edges(edges: Sequence[float] = ANGLE_EDGES) -> list[float]:
    """-pi, -edges..., 0, edges..., pi: the signed-angle bins' edges."""
    return [-math.pi, *(-e for e in reversed(edges)), 0.0, *edges, math.pi]


SIGNED_EDGES = tuple(signed_edges())
N_ANGLE = len(SIGNED_EDGES) - 1
N_TIPPED = len(TIPPED_EDGES) + 1


def angle_bin(angle: float) -> int:
    """The signed-angle bin of ``angle`` (clipped to [-pi, pi]; each bin holds its lower
    edge, the last also pi)."""
    a = min(max(float(angle), -math.pi), math.pi)
    return min(bisect.bisect_right(SIGNED_EDGES, a) - 1, N_ANGLE - 1)


def tipped_bin(tipped: float) -> int:
    return bisect.bisect_right(TIPPED_EDGES, float(tipped))


def bin_span(edges: Sequence[float], k: int) -> tuple[float, float]:
    return float(edges[k]), float(edges[k + 1])


@dataclass
class Counts:
    """One cell's tallies."""

    stages: int = 0
    succeeded: int = 0
    dropped: int = 0
    error_sum: float = 0.0
    hold_trials: int = 0
    """Successful stages then held on towards the same goal (a probe's last stage)."""
    held: int = 0
    """Of ``hold_trials``, those that held ``HOLD_STEPS``, undropped."""

    def add(self, other: Counts) -> None:
        self.stages += other.stages
        self.succeeded += other.succeeded
        self.dropped += other.dropped
        self.error_sum += other.error_sum
        self.hold_trials += other.hold_trials
        self.held += other.held


CellKey = tuple[str, str, int, int]
"""(axis, context, tipped bin, signed-angle bin)."""


def _shrunk(counts: np.ndarray, n: np.ndarray, prior: np.ndarray, k: float) -> np.ndarray:
    return (counts + k * prior) / (n + k)


def _hierarchical(s: np.ndarray, n: np.ndarray, k: float) -> np.ndarray:
    """Rates of [context, tipped, angle] counts ``s`` of ``n``, each cell shrunk with
    strength ``k`` towards its (tipped, angle) over contexts, that towards its angle, that
    towards the whole rate with one success and one failure added."""
    root = (s.sum() + 1.0) / (n.sum() + 2.0)
    by_angle = _shrunk(s.sum((0, 1)), n.sum((0, 1)), np.full(N_ANGLE, root), k)
    by_start = _shrunk(s.sum(0), n.sum(0), np.broadcast_to(by_angle, (N_TIPPED, N_ANGLE)), k)
    return _shrunk(s, n, np.broadcast_to(by_start, s.shape), k)


@dataclass
class StageTable:
    """A model's measured stage outcomes (see the module docstring); read, never trained."""

    model: str
    sha256: str
    cells: dict[CellKey, Counts]
    meta: dict[str, Any] = field(default_factory=dict)
    digest: str = ""
    """sha256 of the table's cells and edges: what an evaluation digest keys on."""
    _estimates: dict[tuple[str, float, bool], np.ndarray] = field(default_factory=dict,
                                                                  repr=False)

    @property
    def axes(self) -> tuple[str, ...]:
        return tuple(sorted({key[0] for key in self.cells}))

    def estimates(self, axis: str, prior_strength: float, final: bool = False
                  ) -> np.ndarray | None:
        """[context, tipped, angle] predicted success for stages about ``axis`` (None when
        the table has none); with ``final``, for a plan's last stage: reached, then held
        for the read-out.

        Each cell is shrunk towards the same (tipped, angle) over both contexts, that
        towards the same angle over every start, that towards the axis's whole rate (with
        one success and one failure added): a sparse cell reads as its coarser neighbours
        until its own stages outweigh ``prior_strength``. The start's tilt comes before the
        context because a cube on its side is what a primitive trained upright never saw.

        A final stage's estimate is that times the hold rate of its (tipped, angle),
        shrunk the same way over its hold trials (both contexts pooled: probes hold on
        only after their last stage, a hand-over). A table without hold trials for
        ``axis`` (format 1) predicts a final stage as any other.
        """
        key = (axis, float(prior_strength), bool(final))
        if key in self._estimates:
            return self._estimates[key]
        if axis not in self.axes:
            return None
        s = np.zeros((len(CONTEXTS), N_TIPPED, N_ANGLE))
        n = np.zeros_like(s)
        h = np.zeros((N_TIPPED, N_ANGLE))
        t = np.zeros_like(h)
        for (a, ctx, tip, ang), c in self.cells.items():
            if a == axis:
                s[CONTEXTS.index(ctx), tip, ang] += c.succeeded
                n[CONTEXTS.index(ctx), tip, ang] += c.stages
                h[tip, ang] += c.held
                t[tip, ang] += c.hold_trials
        k = float(prior_strength)
        out = _hierarchical(s, n, k)
        if final and t.sum() > 0:
            root = (h.sum() + 1.0) / (t.sum() + 2.0)
            by_angle = _shrunk(h.sum(0), t.sum(0), np.full(N_ANGLE, root), k)
            out = out * _shrunk(h, t, np.broadcast_to(by_angle, h.shape), k)
        self._estimates[key] = out
        return out

    def success(self, axis: str, context: str, tipped: float, angle: float,
                prior_strength: float, final: bool = False) -> float | None:
        """Predicted success of a stage about ``axis`` turning ``angle`` from a start of
        ``context`` tipped ``tipped`` (None: this model was never measured about ``axis``);
        ``final``: a plan's last stage, which must then hold (``estimates``)."""
        est = self.estimates(axis, prior_strength, final)
        if est is None:
            return None
        return float(est[CONTEXTS.index(context), tipped_bin(tipped), angle_bin(angle)])

    # ------------------------------------------------------------- the file
    def rows(self) -> list[dict[str, Any]]:
        """The cells as JSON rows, in a fixed order."""
        out = []
        for (axis, ctx, tip, ang), c in sorted(self.cells.items()):
            out.append({"axis": axis, "context": ctx, "tipped": list(bin_span(
                (0.0, *TIPPED_EDGES, math.pi), tip)), "angle": list(bin_span(SIGNED_EDGES, ang)),
                "stages": c.stages, "succeeded": c.succeeded, "dropped": c.dropped,
                "mean_error": round(c.error_sum / c.stages, 6) if c.stages else None,
                "hold_trials": c.hold_trials, "held": c.held})
        return out

    @property
    def measures_holds(self) -> bool:
        return any(c.hold_trials for c in self.cells.values())

    def document(self) -> dict[str, Any]:
        return {"format": TABLE_FORMAT, "kind": "stage-table", "model": self.model,
                "sha256": self.sha256, "edges": {"angle": list(ANGLE_EDGES),
                                                 "tipped": list(TIPPED_EDGES)},
                **self.meta, "cells": self.rows()}


def table_digest(rows: Iterable[Mapping[str, Any]]) -> str:
    """sha256 over the cells' counts and the edges (not the metadata around them); the
    hold counts enter only where some cell has them, so a format-1 table keeps its digest."""
    rows = list(rows)
    holds = any(r.get("hold_trials") for r in rows)
    body = {"edges": [list(ANGLE_EDGES), list(TIPPED_EDGES)],
            "cells": [[r["axis"], r["context"], r["tipped"], r["angle"], r["stages"],
                       r["succeeded"], r["dropped"],
                       *((r.get("hold_trials", 0), r.get("held", 0)) if holds else ())]
                      for r in rows]}
    return hashlib.sha256(json.dumps(body, sort_keys=True).encode()).hexdigest()


def tally(stages: Iterable[Mapping[str, Any]], model: str, sha256: str,
          meta: Mapping[str, Any] | None = None) -> StageTable:
    """A table from measured stages: dicts with ``axis``, ``context``, ``tipped``,
    ``angle``, ``success``, ``dropped``, ``angle_error`` (the probe's records), and
    ``held`` where the stage was held on after it (True / False; None or absent: not)."""
    cells: dict[CellKey, Counts] = {}
    for st in stages:
        if st["context"] not in CONTEXTS:
            raise ValueError(f"unknown stage context {st['context']!r}")
        key = (str(st["axis"]), str(st["context"]), tipped_bin(st["tipped"]),
               angle_bin(st["angle"]))
        success = bool(st["success"])
        trial = success and st.get("held") is not None
        cells.setdefault(key, Counts()).add(Counts(1, int(success), int(bool(st["dropped"])),
                                                   float(st["angle_error"]), int(trial),
                                                   int(trial and bool(st["held"]))))
    table = StageTable(model, sha256, cells, dict(meta or {}))
    table.digest = table_digest(table.rows())
    return table


def write_stage_table(model_dir: str | Path, table: StageTable) -> Path:
    path = Path(model_dir) / TABLE_FILE
    doc = table.document()
    doc["digest"] = table.digest
    path.write_text(json.dumps(doc, indent=1) + "\n")
    return path


class StageTableError(ValueError):
    """A stage table that cannot be read as one."""


def parse_stage_table(doc: Mapping[str, Any], where: str = "stage table") -> StageTable:
    """A table from its JSON document, every field checked (StageTableError)."""
    if doc.get("format") not in READ_FORMATS or doc.get("kind") != "stage-table":
        raise StageTableError(f"{where}: not a stage table of format "
                              f"{' or '.join(map(str, READ_FORMATS))}")
    edges = doc.get("edges", {})
    if list(edges.get("angle", [])) != list(ANGLE_EDGES) \
            or list(edges.get("tipped", [])) != list(TIPPED_EDGES):
        raise StageTableError(f"{where}: measured with other bin edges ({edges}); re-measure "
                              f"it with trainer stage-table")
    cells: dict[CellKey, Counts] = {}
    tipped_edges = (0.0, *TIPPED_EDGES, math.pi)
    try:
        for row in doc["cells"]:
            lo_t, lo_a = float(row["tipped"][0]), float(row["angle"][0])
            tip = next(k for k in range(N_TIPPED) if math.isclose(tipped_edges[k], lo_t))
            ang = next(k for k in range(N_ANGLE) if math.isclose(SIGNED_EDGES[k], lo_a))
            if row["context"] not in CONTEXTS:
                raise StageTableError(f"{where}: unknown context {row['context']!r}")
            c = Counts(int(row["stages"]), int(row["succeeded"]), int(row["dropped"]),
                       float(row["mean_error"] or 0.0) * int(row["stages"]),
                       int(row.get("hold_trials", 0)), int(row.get("held", 0)))
            if not 0 <= c.succeeded <= c.stages or not 0 <= c.dropped <= c.stages \
                    or not 0 <= c.held <= c.hold_trials <= c.succeeded:
                raise StageTableError(f"{where}: a cell counts more outcomes than stages")
            cells[(str(row["axis"]), str(row["context"]), tip, ang)] = c
    except (KeyError, TypeError, ValueError, StopIteration) as exc:
        if isinstance(exc, StageTableError):
            raise
        raise StageTableError(f"{where}: malformed cells ({exc!r})") from None
    meta = {k: v for k, v in doc.items() if k not in ("cells", "edges", "format", "kind",
                                                     "model", "sha256", "digest")}
    table = StageTable(str(doc.get("model", "")), str(doc.get("sha256", "")), cells, meta)
    table.digest = table_digest(table.rows())
    return table


def load_stage_table(model_dir: str | Path | None, sha256: str) -> StageTable | None:
    """The table beside a model's manifest when it measured these very weights, else None
    (no table, or one of other weights: a retrained model is unmeasured until
    ``trainer stage-table`` runs on it)."""
    if model_dir is None:
        return None
    path = Path(model_dir) / TABLE_FILE
    if not path.is_file():
        return None
    try:
        doc = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise StageTableError(f"{path}: not JSON ({exc})") from None
    table = parse_stage_table(doc, str(path))
    return table if table.sha256 == sha256 else None
