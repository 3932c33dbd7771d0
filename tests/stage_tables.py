"""Stand-in stage tables for tests: every cell of one axis measured at a chosen rate."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from trainer.chain.stage_table import (
    CONTEXTS,
    N_ANGLE,
    N_TIPPED,
    SIGNED_EDGES,
    Counts,
    StageTable,
    table_digest,
    write_stage_table,
)

N_MEASURED = 10_000
"""Stages per cell: enough that shrinkage leaves each cell's own rate."""

Rate = Callable[[str, int, float], float]
"""(context, tipped bin, the angle bin's middle) -> the cell's success rate."""


def flat(p: float) -> Rate:
    return lambda ctx, tip, angle: p


def table(axes: str, rate: Rate, sha: str = "0" * 64, name: str = "model",
          hold: Rate | None = None) -> StageTable:
    """A table of every cell about each axis in ``axes`` ("z", or "xy"); with ``hold``,
    every successful stage of a hand-over cell was a hold trial, held at that rate."""
    cells = {}
    for axis, ctx in ((a, c) for a in axes for c in CONTEXTS):
        for tip in range(N_TIPPED):
            for ang in range(N_ANGLE):
                mid = (SIGNED_EDGES[ang] + SIGNED_EDGES[ang + 1]) / 2
                ok = round(rate(ctx, tip, mid) * N_MEASURED)
                trials = ok if hold is not None and ctx == CONTEXTS[1] else 0
                held = round(hold(ctx, tip, mid) * trials) if hold is not None else 0
                cells[(axis, ctx, tip, ang)] = Counts(N_MEASURED, ok, 0, 0.0, trials, held)
    out = StageTable(name, sha, cells)
    out.digest = table_digest(out.rows())
    return out


TILTED_SURE: Rate = lambda ctx, tip, angle: 0.3 if tip == 0 else 0.9  # noqa: E731
"""A chain-aware variant's shape: unsure from upright, sure on a side or upside down."""


def measure_as(model_dir: Path, axis: str, rate: Rate) -> Path:
    """Give the model saved in ``model_dir`` a table of ``rate`` for its own weights."""
    from trainer.checkpoint import read_manifest

    sha = str(read_manifest(model_dir)["sha256"])
    return write_stage_table(model_dir, table(axis, rate, sha, Path(model_dir).name))
