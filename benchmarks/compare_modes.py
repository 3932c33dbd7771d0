"""Chained modes side by side on the same test cases: open loop and converge.

Every mode runs the first ``--limit`` cases of each (suite, sequence, n) cell of the
test set, with the shipped models, in one process pool; episodes are deterministic, so
the rows differ only by mode. Prints success per number of rotations and the models'
hashes. A quick A/B while primitives train; the full tables are ``paper-tables``.

    python benchmarks/compare_modes.py --sequence zxz --limit 60 --workers 2
"""

from __future__ import annotations

import argparse

import numpy as np

from trainer.chain.request import MODES, EpisodeRequest
from trainer.evaluation.runners import available_models, make_runner, run_requests
from trainer.evaluation.testset import load_testset


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--models", default="models")
    ap.add_argument("--sequence", default="zxz")
    ap.add_argument("--suite", default="xyz", choices=("xyz", "parallel"))
    ap.add_argument("--limit", type=int, default=60)
    ap.add_argument("--modes", default=",".join(MODES))
    ap.add_argument("--split-large", action="store_true")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--tilted-stages", default="plain",
                    help="plain (the primitives run every stage), auto, or a model's name")
    args = ap.parse_args()
    cases = [c for c in load_testset(limit=args.limit)
             if c.sequence == args.sequence and c.suite == args.suite]
    print("models:", {k: v["sha256"][:12] for k, v in available_models(args.models).items()})
    print(f"{'mode':>12} " + " ".join(f"{f'n={n}':>8}" for n in (1, 2, 3)))
    with make_runner("local", args.models, args.workers) as (runner, parallel):
        for mode in args.modes.split(","):
            requests = [EpisodeRequest(rotation=c.rotation, seed=c.seed, sequence=c.sequence,
                                       mode=mode, split_large=args.split_large,
                                       record="summary", tilted_stages=args.tilted_stages)
                        for c in cases]
            records = run_requests(requests, runner, parallel, progress=False)
            rates = [np.mean([r["success"] for c, r in zip(cases, records, strict=True)
                              if c.n_rotations == n]) for n in (1, 2, 3)]
            print(f"{mode:>12} " + " ".join(f"{100 * x:>7.1f}%" for x in rates), flush=True)
    print(f"({args.limit} cases per cell, {args.suite} suite, {args.sequence}"
          f"{', split large' if args.split_large else ''}, tilted stages {args.tilted_stages})")


if __name__ == "__main__":
    main()
