"""Measure the models' sequence table: ``python -m trainer sequence-table --models models/``.

"auto" ranks a ``converge`` episode's first plans by their open-loop score, and converge
recovers some sequences' misses far better than others' (``trainer.chain.sequence_table``).
This command measures how each sequence's first plans fare as whole episodes, on a dev
stream that chooses nothing else and reports nothing:

1. for every sequence "auto" may take with the models, the robustness suite's nominal
   episodes (``trainer.evaluation.robustness``: ``--goals`` uniform random goals of
   robustness ``--seed``, the served chain's settings) with that sequence's first plan,
   journaled under ``--runs`` so a stopped measurement resumes;
2. for each episode, its first plan's open-loop score (``Planner.plan_scores`` from the
   episode's own settled start), and its outcome under the strict read-out;
3. per sequence, the logit shift that makes the scores average to the measured success,
   shrunk towards the pooled shift by ``--prior`` pseudo-episodes.

The table goes beside the model folders (``models/sequence_table.json``), keyed by every
model's weights hash and the episode setting it measured; a summary (``sequence_table.md``,
``.json``: per sequence the episodes, successes, drops, mean predicted and calibrated
score, and how often "auto" would start each sequence on these goals before and after)
goes to ``--out``. ``--no-run`` fits from the episodes already under ``--runs``.

Robustness seed 1 chose the planner's rules and seed 0 is the outside probe's suite, so the
default here is seed 2; validate a table on another stream (seed 3) before relying on it.
"""

from __future__ import annotations

import argparse
import json
import logging
from collections import Counter
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from trainer.backends import default_workers
from trainer.chain.sequence_table import (
    TABLE_FILE,
    SequenceTable,
    episode_config,
    fit_table,
    write_sequence_table,
)
from trainer.evaluation.journal import read_rows
from trainer.evaluation.robustness import JSON, ROWS, build_jobs, run_robustness, uniform_goals
from trainer.stopping import EXIT_STOPPED, StopRequest

log = logging.getLogger(__name__)

DEFAULT_SEED = 2
DEFAULT_PRIOR = 20.0
"""Pseudo-episodes at the pooled calibration each sequence's own is shrunk towards: with
100 episodes a sequence's own rate counts five times the pool's, with 10 half as much."""
DEFAULT_RUNS = "runs/sequence-table/episodes"
DEFAULT_OUT = "runs/sequence-table"
CONDITION = "nominal"


class FirstPlans:
    """The first plans of the dev stream's episodes, as the served chain's planner makes
    them: each goal's settled start and target (``episodes.begin``), the score of every
    sequence's plan from there, and which sequence "auto" starts with a given table."""

    def __init__(self, models_dir: str | Path, goals: int, seed: int) -> None:
        from trainer.chain.episodes import begin
        from trainer.chain.executor import Executor
        from trainer.evaluation.runners import load_models
        from trainer.hand.constants import CHAIN_ENV_TASK
        from trainer.hand.env import make_env

        self.executor = Executor(load_models(models_dir))
        planner = self.executor.planner
        held = planner.hashes()
        self.models = {n: p.sha256 for n, p in self.executor.models.items() if p.sha256 in held}
        """name -> sha256 of every model the planner may run a stage on."""
        self.jobs = build_jobs(uniform_goals(goals, seed), [CONDITION], seed, "auto")
        self.config = episode_config(self.jobs[0].request)
        env = make_env(CHAIN_ENV_TASK)
        try:
            self.poses = [begin(env, job.request)[1:] for job in self.jobs]
        finally:
            env.close()

    @property
    def candidates(self) -> list[str]:
        return list(self.executor.planner.candidates)

    def scores(self, sequences: Sequence[str]) -> dict[str, list[float]]:
        """Per sequence, each goal's first-plan score (``Planner.plan_scores``)."""
        planner = self.executor.planner
        out: dict[str, list[float]] = {s: [] for s in sequences}
        for job, (start, target) in zip(self.jobs, self.poses, strict=True):
            req = job.request
            got = planner.plan_scores(target, start, sequences,
                                      self.executor.tilted_policy(req.tilted_stages), False,
                                      req.chain_rules, req.split_large)
            for s in sequences:
                out[s].append(got[s])
        return out

    def starts(self, table: SequenceTable | None) -> Counter[str]:
        """How often "auto" starts each sequence on these goals with ``table`` in place of
        the models' own (None: uncalibrated): the planner's own choice (``Planner.plan``)."""
        planner = self.executor.planner
        kept, planner.sequences = planner.sequences, table
        try:
            out: Counter[str] = Counter()
            for job, (start, target) in zip(self.jobs, self.poses, strict=True):
                req = job.request
                min_angle = req.chain_rules.min_stage_angle
                out[planner.plan(target, start, req, min_angle, calibrate=True,
                                 tilted=self.executor.tilted_policy(req.tilted_stages))[0]] += 1
            return out
        finally:
            planner.sequences = kept


def read_outcomes(runs: Path, sequence: str, goals: int, seed: int,
                  models: dict[str, str]) -> list[tuple[bool, bool]]:
    """(success, dropped) of each goal's episode under ``runs/sequence``, checked to be the
    whole run of these goals with these models' weights."""
    where = runs / sequence
    try:
        meta = json.loads((where / JSON).read_text())["meta"]
    except (OSError, ValueError, KeyError) as exc:
        raise FileNotFoundError(f"{where}: no finished run ({exc}); run without --no-run"
                                ) from None
    if not meta.get("complete") or meta.get("goals") != goals or meta.get("seed") != seed:
        raise ValueError(f"{where}: not a complete run of {goals} goals of seed {seed}")
    ran = {str(v).split("+")[0] for v in meta.get("models", {}).values()}
    if not set(models.values()) <= ran:
        raise ValueError(f"{where}: measured other weights than the models' now; run again")
    rows = sorted(read_rows(where / ROWS), key=lambda r: r["goal"])
    if [r["goal"] for r in rows] != list(range(goals)):
        raise ValueError(f"{where}: its episodes are not goals 0..{goals - 1}")
    return [(bool(r["success"]), bool(r["dropped"])) for r in rows]


def markdown(table: SequenceTable, before: Counter[str], after: Counter[str]) -> str:
    meta = table.meta
    lines = [f"# The sequence table ({meta['goals']} uniform goals of robustness seed "
             f"{meta['seed']}, dev)", "",
             f"Made by `{meta['command']}`; prior {meta['prior']:g} pseudo-episodes; pooled "
             f"logit shift {table.pooled_shift:+.3f}. Success is the strict read-out "
             f"(held {meta['hold_steps']} steps, undropped).", "",
             "| first plan | episodes | success | drops | mean predicted | logit shift | "
             "auto starts it (before) | (after) |", "|---|---|---|---|---|---|---|---|"]
    for s, r in sorted(table.rows.items(), key=lambda kv: -kv[1].rate):
        lines.append(f"| {s} | {r.episodes} | {r.rate:.0%} | {r.dropped} | {r.predicted:.3f} "
                     f"| {r.shift:+.3f} | {before.get(s, 0)} | {after.get(s, 0)} |")
    lines += ["", "The models: " + ", ".join(f"{n} ({h[:12]})"
                                            for n, h in sorted(table.models.items())) + ".", ""]
    return "\n".join(lines)


def cmd_sequence_table(args: argparse.Namespace) -> int:
    from trainer.evaluation.runners import make_runner
    from trainer.readout import HOLD_STEPS

    if args.goals < 1:
        raise ValueError(f"--goals must be positive, got {args.goals}")
    runs, out = Path(args.runs), Path(args.out)
    log.info("sequence-table: first plans of %d goals", args.goals)
    plans = FirstPlans(args.models, args.goals, args.seed)
    candidates = plans.candidates
    scores = plans.scores(candidates)
    chosen = [s.strip() for s in args.sequences.split(",")] if args.sequences else candidates
    unknown = [s for s in chosen if s not in candidates]
    if unknown:
        raise ValueError(f"--sequences: {', '.join(unknown)} not among the sequences "
                         f"'auto' takes with these models ({', '.join(candidates)})")
    command = "python -m trainer " + " ".join(getattr(args, "argv", []) or ["sequence-table"])
    if not args.no_run:
        with StopRequest("keeping the episodes in flight, then writing what ran") as stop, \
                make_runner("local", args.models, args.workers) as (runner, parallel):
            for k, seq in enumerate(chosen):
                log.info("sequence-table: %s (%d of %d)", seq, k + 1, len(chosen))
                doc = run_robustness(args.models, runner, runs / seq, goals=args.goals,
                                     seed=args.seed, conditions=[CONDITION], parallel=parallel,
                                     progress=not args.no_progress, command=command, stop=stop,
                                     sequence=seq)
                if not doc["meta"]["complete"]:
                    log.warning("sequence-table: stopped in %s; run again to resume", seq)
                    return EXIT_STOPPED
    outcomes = {}
    for seq in chosen:
        got = read_outcomes(runs, seq, args.goals, args.seed, plans.models)
        outcomes[seq] = [(p, s, d) for p, (s, d) in zip(scores[seq], got, strict=True)]
    table = fit_table(outcomes, plans.models, plans.config, args.prior,
                      {"goals": args.goals, "seed": args.seed, "command": command,
                       "hold_steps": HOLD_STEPS})
    path = write_sequence_table(args.models, table)
    before, after = plans.starts(None), plans.starts(table)
    out.mkdir(parents=True, exist_ok=True)
    (out / "sequence_table.md").write_text(markdown(table, before, after))
    (out / "sequence_table.json").write_text(json.dumps(
        {**table.document(), "digest": table.digest, "auto_starts_before": dict(before),
         "auto_starts_after": dict(after),
         "episodes": {s: [{"goal": i, "predicted": round(p, 6), "success": ok, "dropped": d}
                          for i, (p, ok, d) in enumerate(rows)]
                      for s, rows in outcomes.items()}}, indent=1) + "\n")
    print((out / "sequence_table.md").read_text())
    print(f"wrote {path} and {out / 'sequence_table.md'}")
    return 0


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "sequence-table", help="measure how each sequence's first plans fare in converge (#37)",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--models", default="models",
                   help=f"models directory; the table is written there ({TABLE_FILE})")
    p.add_argument("--goals", type=int, default=100, help="uniform random goals (100)")
    p.add_argument("--seed", type=int, default=DEFAULT_SEED,
                   help=f"robustness goal and episode stream ({DEFAULT_SEED}, dev)")
    p.add_argument("--sequences", default=None,
                   help="comma-separated; default every sequence 'auto' takes")
    p.add_argument("--prior", type=float, default=DEFAULT_PRIOR,
                   help=f"pseudo-episodes of the pooled fit ({DEFAULT_PRIOR:g})")
    p.add_argument("--runs", default=DEFAULT_RUNS, help=f"episode journals ({DEFAULT_RUNS})")
    p.add_argument("--out", default=DEFAULT_OUT, help=f"summary directory ({DEFAULT_OUT})")
    p.add_argument("--no-run", action="store_true",
                   help="fit from the episodes already under --runs")
    p.add_argument("--workers", type=int, default=default_workers(),
                   help="episode worker processes (one per core)")
    p.add_argument("--no-progress", action="store_true", help="log lines instead of a bar")
    p.set_defaults(func=cmd_sequence_table)
    return p
