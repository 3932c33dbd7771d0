"""The end-to-end policy as the chain's tilted-stage primitive: plain chain vs hybrid.

The tables say where the chain loses: a z stage that starts with the cube tilted (the third
stage of z-a-z, after an x or y turn), which the plain z primitive, trained from flat
starts, rarely completes. ``rotate-z-tilted`` is trained for those stages, but it waits in
the queue; the end-to-end ``rotate-xyz`` policy meanwhile has seen every orientation on
the way to RotateXYZ's goals. This runs the same test cases twice in one process: with the
shipped primitives alone, and with the end-to-end checkpoint loaded in the chain-aware
slot (a copy whose manifest says ``rotate-z-tilted``: the planner then hands it every z
stage that starts over ``TILTED_ABOVE`` from face-down, the rest stay on ``rotate-z``).

The hybrid's training budget is the primitives' plus the end-to-end run's; both are printed.

    python benchmarks/tilted_by_end_to_end.py --e2e models/rotate-xyz/candidate --limit 40
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
from contextlib import ExitStack
from pathlib import Path

import numpy as np

from trainer.chain.request import EpisodeRequest
from trainer.evaluation.runners import available_models, make_runner, run_requests
from trainer.evaluation.testset import load_testset
from trainer.policy import MANIFEST, read_manifest

PRIMITIVES = ("rotate-x", "rotate-y", "rotate-z")
TILTED = "rotate-z-tilted"


def model_dirs(models: Path, e2e: Path, root: Path) -> dict[str, Path]:
    """``plain``: links to the primitives; ``hybrid``: the same plus ``e2e`` as the tilted z."""
    out = {"plain": root / "plain", "hybrid": root / "hybrid"}
    for d in out.values():
        d.mkdir()
        for task in PRIMITIVES:
            (d / task).symlink_to((models / task).resolve(), target_is_directory=True)
    dest = out["hybrid"] / TILTED
    dest.mkdir()
    for f in e2e.iterdir():
        if f.is_file():
            shutil.copy2(f, dest / f.name)
    manifest = json.loads((dest / MANIFEST).read_text())
    manifest.update(task=TILTED, name=TILTED)  # weights untouched: their hash still holds
    (dest / MANIFEST).write_text(json.dumps(manifest, indent=1) + "\n")
    return out


def budget(models_dir: Path) -> int:
    return sum(int(m.get("budget_env_steps", m["env_steps"]))
               for m in (read_manifest(d) for d in sorted(models_dir.iterdir())))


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
    with tempfile.TemporaryDirectory(prefix="davenport-hybrid-") as tmp:
        dirs = model_dirs(Path(args.models), Path(args.e2e), Path(tmp))
        for side, d in dirs.items():
            hashes = {k: v["sha256"][:12] for k, v in available_models(d).items()}
            print(f"{side}: budget {budget(d) / 1e6:.2f}M env steps, models {hashes}")
        print(f"{'suite':>9} {'seq':>4} {'mode':>10} {'side':>7} "
              + " ".join(f"{f'n={n}':>7}" for n in (1, 2, 3)))
        with ExitStack() as stack:
            opened = {side: stack.enter_context(make_runner("local", d, args.workers))
                      for side, d in dirs.items()}
            for suite in args.suites.split(","):
                for seq in args.sequences.split(","):
                    cases = [c for c in load_testset(limit=args.limit)
                             if c.sequence == seq and c.suite == suite]
                    for mode in args.modes.split(","):
                        for side, (runner, parallel) in opened.items():
                            requests = [EpisodeRequest(rotation=c.rotation, seed=c.seed,
                                                       sequence=seq, mode=mode,
                                                       record="summary") for c in cases]
                            records = run_requests(requests, runner, parallel, progress=False)
                            rates = [np.mean([r["success"] for c, r in
                                              zip(cases, records, strict=True)
                                              if c.n_rotations == n]) for n in (1, 2, 3)]
                            print(f"{suite:>9} {seq:>4} {mode:>10} {side:>7} "
                                  + " ".join(f"{100 * x:>6.1f}%" for x in rates), flush=True)
    print(f"({args.limit} cases per cell; the e2e checkpoint: {args.e2e})")


if __name__ == "__main__":
    main()
