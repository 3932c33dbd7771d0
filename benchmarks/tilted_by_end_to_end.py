"""The end-to-end policy on the chain's tilted stages: plain chain vs hybrid.

The tables say where the chain loses: a stage that starts with the cube tilted (the third
stage of z-a-z, after an x or y turn), which the plain primitives, trained from flat
starts, rarely complete. ``rotate-z-tilted`` is trained for those stages, but it waits in
the queue; the end-to-end ``rotate-xyz`` policy meanwhile has seen every orientation on
the way to RotateXYZ's goals. This runs the same test cases twice in one process, on the
shipped primitives plus the end-to-end checkpoint: with ``tilted_stages="plain"`` (the
primitives run every stage, the paper's chain) and with ``tilted_stages`` naming the
end-to-end model (it runs every stage that ``planner.starts_tilted``).

The hybrid's training budget is the primitives' plus the end-to-end run's; both are printed.

    python benchmarks/tilted_by_end_to_end.py --e2e models/rotate-xyz/candidate --limit 40
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from trainer.chain.request import PLAIN_TILTED, EpisodeRequest
from trainer.evaluation.runners import available_models, make_runner, run_requests
from trainer.evaluation.testset import load_testset
from trainer.policy import read_manifest

PRIMITIVES = ("rotate-x", "rotate-y", "rotate-z")
E2E = "e2e"
SIDES = {"plain": PLAIN_TILTED, "hybrid": E2E}
"""Row label -> the requests' ``tilted_stages``."""


def model_dirs(models: Path, e2e: Path) -> dict[str, Path]:
    """What the runner loads: the primitives, and the end-to-end checkpoint as ``E2E``."""
    return {**{task: models / task for task in PRIMITIVES}, E2E: e2e}


def budget(loads: dict[str, Path], names: tuple[str, ...]) -> int:
    return sum(int(m.get("budget_env_steps", m["env_steps"]))
               for m in (read_manifest(loads[n]) for n in names))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--models", default="models")
    ap.add_argument("--e2e", default="models/rotate-xyz/candidate",
                    help="the end-to-end checkpoint to put in the tilted slot")
    ap.add_argument("--sequences", default="zyz,zxz")
    ap.add_argument("--suites", default="xyz,parallel")
    ap.add_argument("--modes", default="open_loop,converge")
    ap.add_argument("--limit", type=int, default=40)
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    d = model_dirs(Path(args.models), Path(args.e2e))
    print("models:", {k: v["sha256"][:12] for k, v in available_models(d).items()})
    print(f"budget: plain {budget(d, PRIMITIVES) / 1e6:.2f}M env steps, hybrid "
          f"{budget(d, (*PRIMITIVES, E2E)) / 1e6:.2f}M")
    print(f"{'suite':>9} {'seq':>4} {'mode':>10} {'side':>7} "
          + " ".join(f"{f'n={n}':>7}" for n in (1, 2, 3)))
    with make_runner("local", d, args.workers) as (runner, parallel):
        for suite in args.suites.split(","):
            for seq in args.sequences.split(","):
                cases = [c for c in load_testset(limit=args.limit)
                         if c.sequence == seq and c.suite == suite]
                for mode in args.modes.split(","):
                    for side, tilted in SIDES.items():
                        requests = [EpisodeRequest(rotation=c.rotation, seed=c.seed,
                                                   sequence=seq, mode=mode,
                                                   record="summary", tilted_stages=tilted)
                                    for c in cases]
                        records = run_requests(requests, runner, parallel, progress=False)
                        rates = [np.mean([r["success"] for c, r in
                                          zip(cases, records, strict=True)
                                          if c.n_rotations == n]) for n in (1, 2, 3)]
                        print(f"{suite:>9} {seq:>4} {mode:>10} {side:>7} "
                              + " ".join(f"{100 * x:>6.1f}%" for x in rates), flush=True)
    print(f"({args.limit} cases per cell; the e2e checkpoint: {args.e2e})")


if __name__ == "__main__":
    main()
