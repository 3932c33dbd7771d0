"""Command line: train a primitive, evaluate a checkpoint, reproduce the paper's tables."""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import sys
from pathlib import Path

from trainer.backends import BACKENDS
from trainer.evaluation.budget_curves import add_parser as add_budget_curves
from trainer.evaluation.over_seeds import add_parser as add_seeds_summary
from trainer.evaluation.paper_args import add_parser as add_tables
from trainer.evaluation.readme_tables import add_parser as add_readme_tables
from trainer.evaluation.record_handovers import add_parser as add_handovers
from trainer.evaluation.robustness import add_parser as add_robustness
from trainer.evaluation.sequence_tables import add_parser as add_sequence_table
from trainer.evaluation.stage_angles import add_parser as add_stage_angles
from trainer.evaluation.stage_tables import add_parser as add_stage_table
from trainer.evaluation.start_poses import add_parser as add_start_poses
from trainer.her.config import TrainConfig
from trainer.her.presets import PRESETS
from trainer.her.run_dir import STATE_JSON, RunDir
from trainer.run_store import add_parser as add_pack


def _add_config_flags(p: argparse.ArgumentParser) -> None:
    """Every TrainConfig field becomes a --flag, with its help string."""
    for f in dataclasses.fields(TrainConfig):
        if f.name in ("task", "seed", "total_steps", "n_envs"):  # named flags below
            continue
        flag = "--" + f.name.replace("_", "-")
        help_ = f.metadata.get("help", "")
        if f.type in ("bool", bool):
            p.add_argument(flag, action=argparse.BooleanOptionalAction, default=None, help=help_)
        elif f.name in ("gamma",):
            p.add_argument(flag, type=float, default=None, help=help_)
        elif f.name == "start":
            p.add_argument(flag, choices=["identity", "yaw", "quarter"], default=None, help=help_)
        else:
            typ = type(f.default) if f.default is not None else str
            p.add_argument(flag, type=typ, default=None, help=help_)


def cmd_train(args: argparse.Namespace) -> int:
    """A resumed run takes its saved config; flags given now override it."""
    from trainer.her.train import train

    given = {f.name: getattr(args, f.name) for f in dataclasses.fields(TrainConfig)
             if getattr(args, f.name, None) is not None}
    for flag, name in (("steps", "total_steps"), ("envs", "n_envs")):
        if getattr(args, flag) is not None:
            given[name] = getattr(args, flag)
    state = RunDir(args.out).state_dir / STATE_JSON
    if args.resume and args.preset is not None:
        raise ValueError("--preset starts a run; a resumed run keeps its saved config "
                         "(give single flags to change it)")
    if args.resume and state.is_file():
        base = json.loads(state.read_text())["config"]
    else:
        base = PRESETS[args.preset or "faithful"]
    cfg = TrainConfig.from_dict({**base, **given})
    result = train(cfg, args.out, resume=args.resume, progress=not args.no_progress,
                   backend=args.backend, address=args.address, init_from=args.init_from)
    print(json.dumps(result))
    return 0


def cmd_evaluate(args: argparse.Namespace) -> int:
    from trainer.evaluation.held_out import (
        SEED_RANGES,
        evaluate_policy,
        format_report,
        record_evaluation,
    )

    result = evaluate_policy(args.model, episodes=args.episodes, workers=args.workers,
                             task=args.task, seed_base=SEED_RANGES[args.seeds])
    print(f"{args.model}: success {result['success_rate']:.3f} over {result['episodes']} episodes "
          f"on {result['task']}, mean final angle error {result['mean_angle_error']:.3f} rad "
          f"(seeds {result['seeds'][0]}..{result['seeds'][1]}, {result['wall_s']} s)")
    print(format_report(result))
    if args.record:
        record_evaluation(args.model, result)
    return 0


def cmd_ship(args: argparse.Namespace) -> int:
    from trainer.evaluation.ship import describe, ship

    result = ship(args.run, episodes=args.episodes, workers=args.workers,
                  snapshots=args.snapshots, replace_chain_aware=args.replace_chain_aware)
    print(describe(result))
    return 0


def cmd_recipe(args: argparse.Namespace) -> int:
    """Train one seed of a recipe to its budget (resumable), then ship its best checkpoint."""
    from trainer.recipes import RECIPES, markdown, train_recipe
    from trainer.stopping import EXIT_STOPPED

    if args.list:
        print(markdown())
        return 0
    if args.name is None:
        raise ValueError(f"name a recipe ({', '.join(RECIPES)}) or pass --list")
    result = train_recipe(args.name, args.seed, root=args.root, progress=not args.no_progress,
                          backend=args.backend, address=args.address)
    print(json.dumps(result))
    if not result["finished"]:
        return EXIT_STOPPED
    if args.no_ship:
        return 0
    if not result["trained"] and (Path(result["run"]) / "manifest.json").is_file():
        print(f"recipe {args.name} seed {args.seed}: finished and shipped before; "
              f"nothing to do (ship {result['run']} to compare its checkpoints again)")
        return 0
    from trainer.evaluation.ship import describe, ship
    from trainer.recipes import SHIP_SNAPSHOTS

    print(describe(ship(result["run"], episodes=args.episodes, workers=args.workers,
                        snapshots=SHIP_SNAPSHOTS)))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m trainer", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    t = sub.add_parser("train", help="train a primitive or baseline with HER+DDPG")
    t.add_argument("--task", default=None, help="rotate-x, rotate-y, rotate-z, ... (rotate-z)")
    t.add_argument("--steps", type=int, default=None, help="total env steps (2,000,000)")
    t.add_argument("--out", required=True, help="model directory, e.g. models/rotate-z")
    t.add_argument("--resume", action="store_true", help="continue the run saved in --out")
    t.add_argument("--preset", choices=sorted(PRESETS), default=None,
                   help="named config, flags override it: faithful (baselines' HER, the "
                        "default), fast (two env workers, large bf16 updates), fast40 "
                        "(fast with twice the updates) or fast40-sym (fast40 on symmetric "
                        "inputs: the quickest measured)")
    t.add_argument("--init-from", default=None, metavar="RUN",
                   help="start from another run's saved learner (networks, optimisers, "
                        "normaliser), e.g. models/rotate-z for a chain-aware rotate-z-tilted")
    t.add_argument("--envs", type=int, default=None, help="episodes per cycle")
    t.add_argument("--seed", type=int, default=None, help="seed (0)")
    t.add_argument("--no-progress", action="store_true", help="log lines instead of a bar")
    t.add_argument("--backend", choices=BACKENDS, default="local",
                   help="where the env workers run: local processes (default) or Ray actors; "
                        "not saved with the run, a resumed run may use the other")
    t.add_argument("--address", default=None,
                   help="Ray cluster address, e.g. auto or ray://HEAD:10001 "
                        "(default: start a local Ray instance)")
    _add_config_flags(t)
    t.set_defaults(func=cmd_train)

    e = sub.add_parser("evaluate", help="measure a checkpoint's success on its task")
    e.add_argument("--model", required=True)
    e.add_argument("--episodes", type=int, default=100)
    e.add_argument("--workers", type=int, default=1)
    e.add_argument("--task", default=None, help="another task than the checkpoint's own")
    e.add_argument("--seeds", choices=("report", "selection"), default="report",
                   help="the episodes: report (5,000,000 on: a figure to publish, chooses "
                        "nothing) or selection (1,000,000 on: where ship chooses)")
    e.add_argument("--record", action="store_true", help="write the result into the manifest")
    e.set_defaults(func=cmd_evaluate)

    s = sub.add_parser("ship", help="replace a run's shipped policy by its candidate if better")
    s.add_argument("--run", required=True, help="run directory, e.g. models/rotate-x")
    s.add_argument("--episodes", type=int, default=200)
    s.add_argument("--workers", type=int, default=1)
    s.add_argument("--snapshots", type=int, default=0,
                   help="also measure the run's last N snapshots; the best contender competes")
    s.add_argument("--replace-chain-aware", action="store_true",
                   help="replace a shipped chain-aware variant (rotate-z-tilted) by a contender "
                        "that measures better on its own task; without it the chain decides "
                        "(measure both with paper-tables first)")
    s.set_defaults(func=cmd_ship)

    r = sub.add_parser("recipe", help="train one seed of a model's recipe from scratch "
                                      "(resumable), then ship its best checkpoint")
    r.add_argument("name", nargs="?", default=None, help="the recipe: rotate-z, rotate-y, ...")
    r.add_argument("--seed", type=int, default=0, help="which seed (0, 1, 2)")
    r.add_argument("--root", default="models", help="runs go to ROOT/<name>/seed-<k>")
    r.add_argument("--list", action="store_true", help="print the recipe table and exit")
    r.add_argument("--no-ship", action="store_true", help="train only")
    r.add_argument("--episodes", type=int, default=200, help="ship's episodes per contender")
    r.add_argument("--workers", type=int, default=1, help="ship's evaluation workers")
    r.add_argument("--no-progress", action="store_true", help="log lines instead of a bar")
    r.add_argument("--backend", choices=BACKENDS, default="local",
                   help="where the env workers run (as for train)")
    r.add_argument("--address", default=None, help="Ray cluster address (as for train)")
    r.set_defaults(func=cmd_recipe)

    add_tables(sub)
    add_budget_curves(sub)
    add_start_poses(sub)
    add_stage_angles(sub)
    add_stage_table(sub)
    add_sequence_table(sub)
    add_seeds_summary(sub)
    add_handovers(sub)
    add_readme_tables(sub)
    add_robustness(sub)
    add_pack(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser().parse_args(argv)
    args.argv = argv  # for the record of how a result was made
    try:
        return int(args.func(args))
    except (ValueError, FileNotFoundError, FileExistsError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
