"""The command line of ``paper-tables``, and the options every test-set evaluation shares.

``python -m trainer paper-tables`` and ``python -m service paper-tables`` parse the same
options (``add_parser``) and run the same core (``paper_tables.run_paper_tables``) with
another runner; ``budget-curves`` takes the run options (``add_run_arguments``,
``check_run_args``, ``parse_sequences``) and ``handovers`` the model subset
(``only_models``). Kept apart from the run so that a caller that only parses, or only
runs, needs nothing of the other, and the run takes plain values, not a ``Namespace``.
"""

from __future__ import annotations

import argparse
import shlex
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from trainer.backends import BACKENDS, default_workers
from trainer.evaluation import paper_tables
from trainer.evaluation.paper_tables import CASES, DEFAULT_CHUNK, run_paper_tables
from trainer.evaluation.runners import ModelSet, available_models, make_runner, model_dirs
from trainer.evaluation.testset import DEFAULT_PATH, DRAWS, PROPER, SUITES
from trainer.evaluation.variants import VARIANTS, variants_from_args
from trainer.files import versions
from trainer.stopping import EXIT_STOPPED, StopRequest


def parse_sequences(text: str) -> list[str]:
    """``--sequences``: "all" or comma-separated proper sequences ("zyz,z-x-z")."""
    if text == "all":
        return list(PROPER)
    out = [s.strip().replace("-", "") for s in text.split(",") if s.strip()]
    bad = [s for s in out if s not in PROPER]
    if bad or not out:
        raise ValueError(f"--sequences takes 'all' or some of {', '.join(PROPER)}, "
                         f"not {text!r}")
    return out


def parse_suite(choice: str) -> tuple[str, ...]:
    """``--suite``: "both" or one suite's name (argparse checks the choice)."""
    return SUITES if choice == "both" else (choice,)


def parse_dirs(text: str) -> list[Path]:
    """``--reuse``: comma-separated directories."""
    return [Path(d.strip()) for d in text.split(",") if d.strip()]


def command_line(package: str, argv: Sequence[str]) -> str:
    """``python -m <package> <argv>``, quoted: how a result was made, for its record."""
    return shlex.join(["python", "-m", package, *argv])


def check_run_args(args: argparse.Namespace) -> None:
    """Refuse non-positive ``--limit``, ``--workers`` or ``--chunk`` before any work."""
    if args.limit is not None and args.limit < 1:
        raise ValueError("--limit must be positive")
    if args.workers < 1:
        raise ValueError("--workers must be positive")
    if args.chunk < 1:
        raise ValueError("--chunk must be positive")


def only_models(models_dir: str | Path, only: str | None) -> ModelSet:
    """What a runner loads: ``models_dir``, or with ``--only`` just the named models in it,
    as name -> model directory (``runners.ModelSet``; no directory of links).

    A chain plans with every primitive loaded, so which models are loaded is part of the
    method: without ``rotate-x`` every plan and re-plan of z-y-z goes through y and z, and
    the row's training budget leaves x's steps out. The runner loads the chosen model
    directories themselves, so their hashes, and the journal's rows, are the same as from
    a directory holding only those models.
    """
    if only is None:
        return Path(models_dir)
    names = [n.strip() for n in only.split(",") if n.strip()]
    found = model_dirs(models_dir)
    unknown = sorted(set(names) - set(found))
    if unknown or not names:
        raise ValueError(f"--only names models under {models_dir}: "
                         f"{', '.join(sorted(found)) or 'none there'}; not {only!r}")
    return {name: found[name] for name in names}


def recipe_seed_models(models_dir: str | Path, seed: int, only: str | None = None
                       ) -> dict[str, Path]:
    """``--recipe-seed K``: each chosen model's seed-K recipe run (``<model>/seed-K/``,
    ``trainer.recipes``) in place of the shipped one, so one seed's chain runs the tables
    and the results over seeds (``over_seeds``) have a table per seed.

    A chosen model without a recipe (an experiment such as ``rotate-y-dropped``) is left
    out; one whose recipe has not finished seed K is refused, naming it: a chain that
    mixed seeds, or fell back to the shipped model, would be no seed's. Each run plans
    with its own stage table where it has one (``trainer stage-table``); without one its
    moves are scored at the rules' ``unmeasured_success``, which the row then measures.
    """
    from trainer.policy import MANIFEST
    from trainer.recipes import RECIPES

    chosen = only_models(models_dir, only)
    names = list(chosen) if isinstance(chosen, dict) else list(model_dirs(chosen))
    out: dict[str, Path] = {}
    missing = []
    for name in names:
        recipe = RECIPES.get(name)
        if recipe is None:
            continue
        run = recipe.run_dir(seed, models_dir)
        if seed in recipe.seeds and (run / MANIFEST).is_file():
            out[name] = run
        else:
            missing.append(f"{name} ({run})")
    if missing:
        raise ValueError(f"--recipe-seed {seed}: no finished seed-{seed} run of "
                         f"{', '.join(missing)}: train it (trainer recipe NAME --seed {seed}) "
                         f"or leave it out with --only")
    if not out:
        raise ValueError(f"--recipe-seed {seed}: none of {', '.join(names)} has a recipe")
    return out


def cmd_paper_tables(args: argparse.Namespace, runner_factory: Callable[..., Any] | None = None
                     ) -> int:
    """The CLI entry; ``runner_factory`` (same signature as ``make_runner``) swaps the backend."""
    check_run_args(args)
    sequences = parse_sequences(args.sequences)
    variants = variants_from_args(args)
    factory = runner_factory or make_runner
    chosen: ModelSet = (only_models(args.models, args.only) if args.recipe_seed is None
                        else recipe_seed_models(args.models, args.recipe_seed, args.only))
    with factory(args.backend, chosen, args.workers, args.address) as (runner, parallel), \
            StopRequest("keeping the episodes in flight, then writing what ran") as stop:
        models = available_models(chosen)
        doc = run_paper_tables(
            models, runner, args.out, parallel=parallel, testset=args.testset, limit=args.limit,
            variants=variants, sequences=sequences, suites=parse_suite(args.suite),
            steps_per_stage=args.steps_per_stage, chunk=args.chunk, reuse=parse_dirs(args.reuse),
            progress=not args.no_progress, resume=not args.fresh, stop=stop,
            extra_meta={"backend": args.backend, "workers": args.workers, "versions": versions(),
                        "command": command_line("trainer", getattr(args, "argv", []))})
    meta = doc["meta"]
    wrote = (f"{args.out} already held them: left as they are" if meta.get("unchanged")
             else f"wrote {Path(args.out) / 'paper_tables.md'}, .json, .png, {CASES}")
    print(f"{meta['episodes']} episodes ({meta['reused']} from the journal), "
          f"{meta['env_steps']} env steps in {meta['wall_s']} s; {wrote}")
    return exit_status(meta)


def exit_status(meta: dict[str, Any]) -> int:
    """0, or for a run a signal stopped (``meta["partial"]``) EXIT_STOPPED, with a line
    that says so: a script chaining runs must not take a part for the whole."""
    if not meta["partial"]:
        return 0
    print(f"stopped: {meta['episodes']} of {meta['partial']['jobs']} episodes are done and "
          "kept; the same command runs the rest")
    return EXIT_STOPPED


def add_run_arguments(p: argparse.ArgumentParser) -> None:
    """The options every test-set evaluation shares (``paper-tables``, ``budget-curves``)."""
    p.add_argument("--models", default="models", help="directory of model directories")
    p.add_argument("--workers", type=int, default=default_workers(),
                   help="worker processes / Ray actors")
    p.add_argument("--out", default="runs/paper-tables",
                   help="output directory (default runs/paper-tables, which git ignores: the "
                        "committed results/ are written only when named, e.g. --out results/x)")
    p.add_argument("--backend", choices=BACKENDS, default="local")
    p.add_argument("--address", default=None, help="Ray cluster address (default: start one)")
    p.add_argument("--steps-per-stage", type=int, default=100)
    p.add_argument("--chunk", type=int, default=DEFAULT_CHUNK, help="episodes per runner call")
    p.add_argument("--testset", default=None,
                   help=f"test set: a named draw ({', '.join(DRAWS)}: test is the paper's, "
                        f"reported once per release; choose on dev) or a file (default "
                        f"{DEFAULT_PATH.name}, the test draw)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--fresh", action="store_true",
                   help="run every episode again instead of reusing the journal's")
    p.add_argument("--reuse", default="",
                   help="comma-separated output directories of earlier runs (e.g. one a "
                        "sequence): their per-case files count as done episodes too")


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``paper-tables`` on ``trainer.cli``'s parser (``service paper-tables`` too)."""
    p = subparsers.add_parser("paper-tables", help="reproduce the paper's Tables II and III",
                              description=(paper_tables.__doc__ or "").split("\n\n")[0])
    p.add_argument("--limit", type=int, default=None,
                   help="first N cases of every (suite, sequence, n) cell")
    p.add_argument("--split-large", action="store_true", help="add the +-pi/2 split rows")
    p.add_argument("--converge", action="store_true",
                   help="add the closed-loop rows (mode converge)")
    p.add_argument("--hybrid", action="store_true",
                   help="add open loop and converge with the suite's end-to-end model on the "
                        "stages that start tilted")
    p.add_argument("--aware", action="store_true",
                   help="add open loop and converge with the loaded chain-aware variants "
                        "(rotate-z-tilted) on the stages that start tilted, and converge "
                        "with 'auto' (the service's default)")
    p.add_argument("--all-variants", action="store_true",
                   help="split, converge, each with split, the chain-aware rows and the "
                        "hybrids")
    p.add_argument("--rows", default=None,
                   help="comma-separated row families, exactly these instead of the flags' "
                        f"(e.g. converge+aware for one row on the whole test set): "
                        f"{', '.join(VARIANTS)}")
    p.add_argument("--sequences", default="all",
                   help="comma-separated proper sequences (zyz,zxz) or all: the chained rows "
                        "and the cases of every row")
    p.add_argument("--only", default=None,
                   help="comma-separated model names under --models: load just these (e.g. "
                        "rotate-y,rotate-z,rotate-z-tilted: the chain without an x primitive)")
    p.add_argument("--recipe-seed", type=int, default=None, metavar="K",
                   help="run each chosen model's seed-K recipe run (<model>/seed-K/) instead "
                        "of the shipped one: one seed's table for the results over seeds "
                        "(trainer seeds-summary --tables K=...)")
    p.add_argument("--suite", choices=("both", *SUITES), default="both",
                   help="one table's cases only (xyz: Table II, parallel: Table III); a later "
                        "run with both reuses them (--reuse)")
    add_run_arguments(p)
    p.set_defaults(func=cmd_paper_tables)
    return p
