"""The online actor against its polyak-averaged target, on the same held-out episodes.

DDPG keeps a slow average of the actor (the target, polyak 0.95 per cycle) for the
critic's bootstrap. An average of recent weights is often a steadier deterministic
policy than the last one, and the resume state holds both, so this asks whether
shipping the target would score higher, before changing what the trainer saves.

    python benchmarks/target_actor.py models/rotate-y --episodes 200

Measured on 2026-12-15, 200 episodes each: rotate-y at 3.48M 91.5% -> 94.0% with the target,
rotate-z 95.5% -> 94.5%, the raw rotate-x 73.0% -> 73.5%. No consistent gain, so the trainer
still ships the online actor; a lower learning rate at the end did pay (README).
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from trainer.evaluation.held_out import evaluate_policy
from trainer.her.config import TrainConfig
from trainer.her.ddpg import DDPGLearner
from trainer.her.run_dir import RunDir
from trainer.policy import read_manifest, save_policy

DROP = ("sha256", "evaluations", "weights", "shapes", "selection")


def export(run: Path, out: Path) -> dict[str, Path]:
    """Both actors of ``run``'s resume state as policy directories under ``out``."""
    rd = RunDir(run)
    state = rd.load_state()
    learner = DDPGLearner(TrainConfig.from_dict(state["config"]))
    learner.load_state_tensors(rd.load_state_tensors())
    base = {k: v for k, v in read_manifest(run / "candidate").items() if k not in DROP}
    base["env_steps"] = int(state["env_steps"])
    dirs = {}
    for name, net in (("actor", learner.actor), ("target", learner.actor_target)):
        weights = {k: v.detach().numpy().copy() for k, v in net.state_dict().items()}
        save_policy(out / name, weights, learner.norm_stats(), {**base, "name": name})
        dirs[name] = out / name
    return dirs


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path, help="a run directory with resume/ and candidate/")
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        dirs = export(args.run, Path(tmp))
        res = {k: evaluate_policy(d, args.episodes, args.workers) for k, d in dirs.items()}
    # evaluate_policy keeps no per-episode outcomes; the binned rows show where they differ
    for name, r in res.items():
        bins = " / ".join(f"{b['success_rate']:.1%}" for b in r["bins"] if b["episodes"])
        print(f"{args.run} {name}: {r['success_rate']:.1%} (bins {bins}), "
              f"drops {r['drop_rate']:.1%}, mean error {r['mean_angle_error']:.3f} rad")
    print(f"target - actor: {res['target']['success_rate'] - res['actor']['success_rate']:+.1%} "
          f"on the same {args.episodes} episodes (seeds {res['actor']['seeds']})")


if __name__ == "__main__":
    main()
