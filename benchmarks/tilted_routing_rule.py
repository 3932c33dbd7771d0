"""Which stages count as "tilted": nearest face from flat (``tilt``) vs own z axis from
upright (``tipped``), on the hybrid chain.

A stage that starts tilted goes to the tilted-stage model (a chain-aware variant, or the
end-to-end ``rotate-xyz``); the others to the plain primitive. The first rule, ``tilt``,
calls a cube flat whatever face it lies on, so after a quarter turn about x or y the next
stage stays on a primitive that only ever started upright. ``tipped`` sends those to the
tilted-stage model too. This runs the same test cases under both rules in one process
(in-process runner, so the rule swapped here is the one the episodes use) and prints each
cell and the ratio of successes.

    python benchmarks/tilted_routing_rule.py --limit 40
"""

from __future__ import annotations

import argparse
from collections.abc import Callable

import numpy as np

from trainer.chain import planner
from trainer.chain.request import EpisodeRequest
from trainer.evaluation.runners import available_models, make_runner, run_requests
from trainer.evaluation.testset import load_testset
from trainer.rotation.quaternion import tilt, tipped

RULES: dict[str, Callable[[np.ndarray], bool]] = {
    "face": lambda q: tilt(q) > planner.TILTED_ABOVE,
    "upright": lambda q: tipped(q) > planner.TILTED_ABOVE,
}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--models", default="models")
    ap.add_argument("--tilted-stages", default="rotate-xyz",
                    help="the model the tilted stages go to (a loaded end-to-end model)")
    ap.add_argument("--sequences", default="xzx,yzy,zyz,zxz")
    ap.add_argument("--suites", default="xyz")
    ap.add_argument("--modes", default="converge")
    ap.add_argument("--limit", type=int, default=40)
    args = ap.parse_args()
    print("models:", {k: v["sha256"][:12] for k, v in available_models(args.models).items()})
    print(f"{'suite':>9} {'seq':>4} {'mode':>10} {'rule':>8} "
          + " ".join(f"{f'n={n}':>7}" for n in (1, 2, 3)))
    totals = {rule: 0 for rule in RULES}
    original = planner.starts_tilted
    try:
        with make_runner("local", args.models, 1) as (runner, parallel):
            for suite in args.suites.split(","):
                for seq in args.sequences.split(","):
                    cases = [c for c in load_testset(limit=args.limit)
                             if c.sequence == seq and c.suite == suite]
                    for mode in args.modes.split(","):
                        requests = [EpisodeRequest(rotation=c.rotation, seed=c.seed,
                                                   sequence=seq, mode=mode, record="summary",
                                                   tilted_stages=args.tilted_stages)
                                    for c in cases]
                        for rule, starts_tilted in RULES.items():
                            planner.starts_tilted = starts_tilted
                            records = run_requests(requests, runner, parallel, progress=False)
                            ok = [bool(r["success"]) for r in records]
                            totals[rule] += sum(ok)
                            rates = [np.mean([o for c, o in zip(cases, ok, strict=True)
                                              if c.n_rotations == n]) for n in (1, 2, 3)]
                            print(f"{suite:>9} {seq:>4} {mode:>10} {rule:>8} "
                                  + " ".join(f"{100 * x:>6.1f}%" for x in rates), flush=True)
    finally:
        planner.starts_tilted = original
    print(f"successes: face {totals['face']}, upright {totals['upright']}, ratio "
          f"{totals['upright'] / max(totals['face'], 1):.3f} "
          f"({args.limit} cases per cell, tilted stages on {args.tilted_stages})")


if __name__ == "__main__":
    main()
