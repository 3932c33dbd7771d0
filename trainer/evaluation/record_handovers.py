"""``python -m trainer handovers``: record a bank of hand-overs to train a primitive from.

Runs chained episodes the way ``/episode`` serves them (``converge``, chain-aware tilted
stages) with full records and keeps, for every stage about ``--axis`` after an episode's
first, the hand's and the cube's state at its first step (``trainer.hand.handovers``).
The goals are a test-set-shaped draw of their own (``--seed``, default 3): the stored
test set is seed 0 and the second one seed 1, and a primitive trained on states from
their episodes would be measured on what it trained on, so both are refused.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from trainer.backends import BACKENDS
from trainer.chain.request import AUTO_TILTED, EpisodeRequest
from trainer.evaluation.paper_args import only_models
from trainer.evaluation.runners import ModelSet, available_models, make_runner, run_requests
from trainer.evaluation.testset import SUITES, generate_testset, subset
from trainer.files import versions
from trainer.hand.handovers import default_bank, from_records, save_bank

TEST_SET_SEEDS = (0, 1)
"""The draws the tables are measured on (the stored test set, the second one)."""
DEFAULT_SEED = 3


def record_handovers(models: ModelSet, axis: str, out: str | Path, *,
                     sequences: Sequence[str] = ("zyz",), suites: Sequence[str] = SUITES,
                     seed: int = DEFAULT_SEED, limit: int | None = 100,
                     backend: str = "local", workers: int = 1, address: str | None = None,
                     progress: bool = True, argv: Sequence[str] = ()) -> dict[str, Any]:
    """Run the episodes with ``models`` loaded (a directory of model directories, or name ->
    model directory), write the bank; returns its meta (with ``handovers``, the count)."""
    if axis not in ("x", "y", "z"):
        raise ValueError(f"--axis must be x, y or z, not {axis!r}")
    if seed in TEST_SET_SEEDS:
        raise ValueError(f"--seed {seed} draws a test set's goals; hand-overs to train from "
                         f"come from another draw (default {DEFAULT_SEED})")
    cases = [c for c in subset(generate_testset(seed), limit)
             if c.sequence in sequences and c.suite in suites and c.n_rotations > 1]
    if not cases:
        raise ValueError(f"no goals of more than one rotation for sequences {list(sequences)}"
                         f", suites {list(suites)}")
    requests = [EpisodeRequest(rotation=c.rotation, seed=c.seed, sequence=c.sequence,
                               mode="converge", record="full", tilted_stages=AUTO_TILTED)
                for c in cases]
    loaded = available_models(models)
    with make_runner(backend, models, workers, address) as (runner, parallel):
        records = run_requests(requests, runner, parallel, progress=progress,
                               desc="hand-overs")
    observation, action = from_records(records, axis)
    if not len(observation):
        raise ValueError(f"no stage about {axis} after an episode's first in {len(cases)} "
                         "episodes: nothing to keep")
    meta = {"axis": axis, "command": " ".join(["python -m trainer", *argv]),
            "seed": seed, "episodes": len(records), "sequences": list(sequences),
            "suites": list(suites), "mode": "converge", "tilted_stages": AUTO_TILTED,
            "models": {name: m["sha256"] for name, m in sorted(loaded.items())},
            "used": sorted({h for r in records for h in r["models"].values()}),
            "versions": versions()}
    save_bank(out, observation, action, meta)
    return {**meta, "handovers": len(observation)}


def cmd_handovers(args: argparse.Namespace) -> int:
    out = args.out or default_bank(args.axis)
    meta = record_handovers(
        only_models(args.models, args.only), args.axis, out,
        sequences=args.sequences.split(","), suites=args.suites.split(","), seed=args.seed,
        limit=args.limit, backend=args.backend, workers=args.workers, address=args.address,
        progress=not args.no_progress, argv=getattr(args, "argv", ()))
    print(f"{meta['handovers']} hand-overs to {args.axis} stages from {meta['episodes']} "
          f"episodes: wrote {out}")
    return 0


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``handovers`` on ``trainer.cli``'s parser."""
    p = subparsers.add_parser("handovers", help="record hand-overs to train a primitive from",
                              description=__doc__.split("\n\n")[0])
    p.add_argument("--models", default="models", help="directory of model directories")
    p.add_argument("--only", default=None,
                   help="comma-separated model names to load (the chain the bank is for)")
    p.add_argument("--axis", required=True, choices=("x", "y", "z"),
                   help="whose stages' starts to keep")
    p.add_argument("--sequences", default="zyz", help="comma-separated proper sequences")
    p.add_argument("--suites", default=",".join(SUITES), help="comma-separated: xyz, parallel")
    p.add_argument("--seed", type=int, default=DEFAULT_SEED,
                   help=f"the goals' draw (not {' or '.join(map(str, TEST_SET_SEEDS))}: "
                        "the test sets)")
    p.add_argument("--limit", type=int, default=100, help="first N goals of every cell")
    p.add_argument("--workers", type=int, default=1, help="worker processes / Ray actors")
    p.add_argument("--backend", choices=BACKENDS, default="local")
    p.add_argument("--address", default=None, help="Ray cluster address (default: start one)")
    p.add_argument("--out", default=None,
                   help="bank file (default: the shipped one, trainer/hand/handovers/<axis>.npz)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_handovers)
    return p
