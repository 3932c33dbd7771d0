"""``python -m trainer robustness``: the served chain under latency, noise and physics changes.

The chain ``/episode`` runs by default (``SERVED``: z-y-z, ``converge``, ``aware``, 100 steps a
stage, every model under ``--models`` loaded, as the service loads them) on ``--goals`` fresh
uniformly random goal rotations, drawn here from ``--seed`` (never the paper's test set), under
each condition of ``CONDITIONS``, one perturbation at a time (``trainer.hand.perturbation``).
Every condition sees the same goals and the same episode seeds, so its starts are the
nominal ones and conditions compare pair by pair.

Success, drops and steps are the episode records' own (``EpisodeRecord.success``,
``dropped``, ``steps``): whatever read-out the chain code reports, nothing recomputed here.

Writes under ``--out`` (default ``runs/robustness``): ``robustness.json`` (per condition:
episodes, successes, the 95% Wilson interval, drops, median steps of the successes),
``robustness.md`` (the table), ``robustness_delay.png`` (success against action delay, 0 to
60 ms, with the intervals) and ``episodes.jsonl.gz`` (one row per episode). Finished
episodes go to ``journal.jsonl`` as they come (``trainer.evaluation.journal``): a stopped or
repeated run reruns only what changed (requests, models, episode code, platform). Output
files git tracks (a committed ``results/`` table) are only replaced with ``--force``.
"""

from __future__ import annotations

import argparse
import json
import logging
import statistics
import subprocess
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from trainer.backends import default_workers
from trainer.chain.request import AWARE_TILTED, CHAINED, EpisodeRequest
from trainer.chain.rules import ChainRules
from trainer.evaluation.journal import Journal, job_digest, read_rows, write_rows
from trainer.evaluation.runners import Runner, Stopped, available_models, run_requests
from trainer.evaluation.stage_angles import wilson
from trainer.hand.perturbation import IDENTITY, Perturbation
from trainer.rotation.decompose import SEQUENCES
from trainer.rotation.quaternion import canonical
from trainer.stopping import EXIT_STOPPED, StopRequest

log = logging.getLogger(__name__)

SERVED: dict[str, Any] = {"policy": CHAINED, "sequence": "zyz", "mode": "converge",
                          "tilted_stages": AWARE_TILTED, "steps_per_stage": 100,
                          "split_large": False, "budget": None}
"""``/episode``'s defaults (``service.schemas.EpisodeBody``; ``tests/test_robustness.py``
checks they stay the service's)."""

CONDITIONS: dict[str, Perturbation] = {
    "nominal": IDENTITY,
    "obs-noise-0.01": Perturbation(obs_qpos_std=0.01, obs_qvel_std=0.01, obs_cube_pos_std=0.01),
    "cube-quat-noise-0.02": Perturbation(obs_cube_quat_std=0.02),
    "action-noise-0.05": Perturbation(action_std=0.05),
    "friction-x0.7": Perturbation(friction_scale=0.7),
    "friction-x1.3": Perturbation(friction_scale=1.3),
    "mass-x0.7": Perturbation(mass_scale=0.7),
    "mass-x1.5": Perturbation(mass_scale=1.5),
    "damping-x1.3": Perturbation(damping_scale=1.3),
    "kp-x0.8": Perturbation(kp_scale=0.8),
    **{f"delay-{ms}ms": Perturbation.with_delay_ms(ms) for ms in (10, 20, 30, 40, 60)},
}
"""The suite, one perturbation at a time (#41): the outside probe's conditions, and the
delays of the plot."""
DELAYS_MS = (0, 10, 20, 30, 40, 60)
"""The plot's action delays; 0 is ``nominal``."""

SEED_BASE = 41_000_000
SEED_STRIDE = 100_000
"""Episode seeds ``SEED_BASE + SEED_STRIDE * seed + goal``: far from training's (small),
``held_out``'s (1,000,000 on) and the test set's (2,000,000 on)."""
JSON, MARKDOWN, PLOT, ROWS, JOURNAL = ("robustness.json", "robustness.md",
                                       "robustness_delay.png", "episodes.jsonl.gz",
                                       "journal.jsonl")
DEFAULT_OUT = "runs/robustness"


@dataclass(frozen=True)
class Job:
    condition: str
    goal: int
    request: EpisodeRequest

    @property
    def case(self) -> str:
        return f"{self.condition}/{self.goal:04d}"


def uniform_goals(n: int, seed: int) -> np.ndarray:
    """``n`` uniformly random rotations (normalised Gaussian 4-vectors: the Haar measure),
    w >= 0, from their own stream."""
    rng = np.random.default_rng([seed, 41])
    return canonical(rng.normal(size=(n, 4)))


def episode_seed(seed: int, goal: int) -> int:
    return SEED_BASE + SEED_STRIDE * seed + goal


def build_jobs(goals: np.ndarray, conditions: Sequence[str], seed: int,
               sequence: str | None = None, rules: Mapping[str, Any] | None = None
               ) -> list[Job]:
    """Every condition on every goal: the goal as a rotation of the settled start, one
    episode seed per goal shared by the conditions; ``sequence`` in place of the served
    chain's (e.g. "auto", to set the planner's own choice against it), ``rules`` over the
    chain's default rules (e.g. ``{"action_smoothing": 0.7}``)."""
    served = {**SERVED, **({"sequence": sequence} if sequence is not None else {})}
    jobs = []
    for name in conditions:
        spec = CONDITIONS[name]
        for i, q in enumerate(goals):
            req = EpisodeRequest(rotation=[float(v) for v in q], seed=episode_seed(seed, i),
                                 record="summary", **served,
                                 perturbation=None if spec.is_identity else spec,
                                 rules=None if not rules else dict(rules))
            req.validate()
            jobs.append(Job(name, i, req))
    return jobs


def row_of(job: Job, record: dict[str, Any], digest: str) -> dict[str, Any]:
    return {"condition": job.condition, "goal": job.goal, "seed": job.request.seed,
            "success": bool(record["success"]), "dropped": bool(record["dropped"]),
            "steps": int(record["steps"]), "angle_error": float(record["angle_error"]),
            "reason": record.get("reason"), "digest": digest}


def summarize(rows: Sequence[dict[str, Any]], conditions: Sequence[str]) -> list[dict[str, Any]]:
    """Per condition: success with its 95% Wilson interval, drops, median steps."""
    out = []
    for name in conditions:
        mine = [r for r in rows if r["condition"] == name]
        n, won = len(mine), sum(r["success"] for r in mine)
        lo, hi = wilson(won, n) if n else (None, None)
        spec = CONDITIONS[name]
        out.append({
            "condition": name, "perturbation": spec.changed(), "delay_ms": 1000 * spec.delay_s,
            "episodes": n, "successes": won, "success": won / n if n else None,
            "ci95": [lo, hi], "drops": sum(r["dropped"] for r in mine),
            "median_steps_success": statistics.median(r["steps"] for r in mine if r["success"])
            if won else None,
            "median_steps": statistics.median(r["steps"] for r in mine) if n else None,
        })
    return out


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:.1f}"


def markdown(summary: Sequence[dict[str, Any]], meta: dict[str, Any]) -> str:
    lines = [
        "# The served chain under perturbations",
        "",
        f"{meta['goals']} uniformly random goal rotations (seed {meta['seed']}), the chain "
        f"`/episode` runs by default ({meta['served']})"
        + ("" if not meta.get("rules") else ", with rules " + ", ".join(
            f"{k}={v}" for k, v in meta["rules"].items()))
        + ", one perturbation at a time (docs/robustness.md). Success and drops are the "
        "episode records' own.",
        "",
        "| condition | perturbation | success % (95% CI) | drops | median steps (successes) |",
        "|---|---|---|---|---|",
    ]
    for s in summary:
        spec = ", ".join(f"{k}={v:g}" for k, v in s["perturbation"].items()) or "-"
        lo, hi = s["ci95"]
        ci = "" if lo is None else f" ({_pct(lo)}-{_pct(hi)})"
        steps = "-" if s["median_steps_success"] is None else f"{s['median_steps_success']:g}"
        lines.append(f"| {s['condition']} | {spec} | {_pct(s['success'])}{ci} | {s['drops']} "
                     f"of {s['episodes']} | {steps} |")
    lines += ["", f"Models: {', '.join(f'{k} ({v[:12]})' for k, v in meta['models'].items())}.",
              f"Made by `{meta['command']}`.", ""]
    return "\n".join(lines)


def plot(summary: Sequence[dict[str, Any]], path: Path) -> bool:
    """Success against action delay (``DELAYS_MS``, those that ran; 0 is ``nominal``), with
    the intervals; False (no file) when no delay condition ran."""
    by_delay = {0.0 if s["condition"] == "nominal" else s["delay_ms"]: s for s in summary
                if s["episodes"] and (s["condition"] == "nominal"
                                      or s["condition"].startswith("delay-"))}
    points = sorted((ms, s) for ms, s in by_delay.items() if round(ms) in DELAYS_MS)
    if not any(ms > 0 for ms, _ in points):
        return False
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    xs = [ms for ms, _ in points]
    ys = [100 * s["success"] for _, s in points]
    err = [[100 * (s["success"] - s["ci95"][0]) for _, s in points],
           [100 * (s["ci95"][1] - s["success"]) for _, s in points]]
    fig, ax = plt.subplots(figsize=(6.0, 4.0))
    ax.errorbar(xs, ys, yerr=err, marker="o", capsize=4)
    ax.axvline(40, color="0.7", ls=":", lw=1)
    ax.text(40, 2, " one env step", color="0.5", fontsize=8)
    ax.set_xticks(list(DELAYS_MS))
    ax.set_xlim(-3, 63)
    ax.set_ylim(0, 103)
    ax.set_xlabel("action delay (ms)")
    ax.set_ylabel("success (%), 95% interval")
    ax.set_title(f"served chain, {points[0][1]['episodes']} uniform goals")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return True


def tracked_by_git(path: Path) -> bool:
    """Whether git tracks ``path`` (a committed result); False outside a work tree."""
    try:
        done = subprocess.run(["git", "ls-files", "--error-unmatch", path.name], cwd=path.parent,
                              capture_output=True, check=False)
    except (OSError, ValueError):
        return False
    return done.returncode == 0


def check_out_dir(out: Path, force: bool) -> None:
    committed = [p for p in (out / n for n in (JSON, MARKDOWN, PLOT, ROWS))
                 if p.exists() and tracked_by_git(p)]
    if committed and not force:
        raise FileExistsError(f"{out}: {', '.join(p.name for p in committed)} committed; give "
                              f"--force to replace them, or another --out")


def run_robustness(models_dir: str | Path, runner: Runner, out_dir: str | Path, *,
                   goals: int, seed: int, conditions: Sequence[str], parallel: int = 1,
                   chunk: int = 8, progress: bool = True, command: str = "",
                   stop: Any = None, sequence: str | None = None,
                   rules: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """Run (or resume) the suite and write its outputs; the JSON document."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    models = {k: m["digest_key"] for k, m in available_models(models_dir).items()}
    jobs = build_jobs(uniform_goals(goals, seed), conditions, seed, sequence, rules)
    digests = [job_digest(j.request, j.case, models.values()) for j in jobs]
    journal, done = Journal.open(out / JOURNAL, resume=True, extra=read_rows(out / ROWS))
    rows: dict[int, dict[str, Any]] = {}
    todo = []
    for k, d in enumerate(digests):
        if d in done:
            rows[k] = done[d]
        else:
            todo.append(k)
    log.info("robustness: %d episodes (%d conditions x %d goals), %d reused, %d to run",
             len(jobs), len(conditions), goals, len(rows), len(todo))

    def on_chunk(start: int, records: list[dict[str, Any]]) -> None:
        new = []
        for i, record in enumerate(records):
            k = todo[start + i]
            rows[k] = row_of(jobs[k], record, digests[k])
            new.append(rows[k])
        journal.append(new)

    stopped = None
    try:
        run_requests([jobs[k].request for k in todo], runner, parallel=parallel, chunk=chunk,
                     progress=progress, desc="robustness", on_chunk=on_chunk, stop=stop)
    except Stopped as exc:
        stopped = str(exc)
    ordered = [rows[k] for k in sorted(rows)]
    summary = summarize(ordered, conditions)
    meta = {"goals": goals, "seed": seed, "models": models, "command": command,
            "served": ", ".join(f"{k}={v}" for k, v in {**SERVED, **(
                {"sequence": sequence} if sequence else {})}.items() if v is not None),
            "rules": dict(rules or {}),
            "conditions": {n: CONDITIONS[n].changed() for n in conditions},
            "episode_seeds": [episode_seed(seed, 0), episode_seed(seed, goals - 1)],
            "complete": stopped is None, "stopped": stopped}
    doc: dict[str, Any] = {"meta": meta, "summary": summary}
    write_rows(out / ROWS, ordered)
    (out / JSON).write_text(json.dumps(doc, indent=2) + "\n")
    (out / MARKDOWN).write_text(markdown(summary, meta))
    doc["plot"] = plot(summary, out / PLOT)
    return doc


def parse_conditions(text: str | None) -> list[str]:
    if text is None:
        return list(CONDITIONS)
    names = [t.strip() for t in text.split(",") if t.strip()]
    unknown = [n for n in names if n not in CONDITIONS]
    if unknown or not names:
        raise ValueError(f"unknown condition(s) {', '.join(unknown) or '(none given)'}; "
                         f"known: {', '.join(CONDITIONS)}")
    return list(dict.fromkeys(names))


def parse_rules(text: str | None) -> dict[str, Any]:
    """``--rules``: a JSON object of ``ChainRules`` fields, checked now (a bad one names
    itself before any episode runs)."""
    if not text:
        return {}
    given = json.loads(text)
    if not isinstance(given, dict):
        raise ValueError(f"--rules takes a JSON object of rule fields, not {text!r}")
    ChainRules.coerce(given)
    return given


def cmd_robustness(args: argparse.Namespace) -> int:
    from trainer.evaluation.runners import make_runner

    conditions = parse_conditions(args.conditions)
    if args.goals < 1:
        raise ValueError(f"--goals must be positive, got {args.goals}")
    out = Path(args.out)
    check_out_dir(out, args.force)
    command = "python -m trainer " + " ".join(getattr(args, "argv", []) or ["robustness"])
    with StopRequest("keeping the episodes in flight, then writing what ran") as stop, \
            make_runner("local", args.models, args.workers) as (runner, parallel):
        doc = run_robustness(args.models, runner, out, goals=args.goals, seed=args.seed,
                             conditions=conditions, parallel=parallel, chunk=args.chunk,
                             progress=not args.no_progress, command=command, stop=stop,
                             sequence=args.sequence, rules=parse_rules(args.rules))
    print((out / MARKDOWN).read_text())
    print(f"wrote {out / JSON}, {out / MARKDOWN}"
          + (f", {out / PLOT}" if doc["plot"] else " (no delay condition ran: no plot)"))
    return 0 if doc["meta"]["complete"] else EXIT_STOPPED


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "robustness", help="the served chain under latency, noise and physics changes (#41)",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--models", default="models", help="models directory (models)")
    p.add_argument("--goals", type=int, default=300, help="uniform random goals (300)")
    p.add_argument("--seed", type=int, default=0, help="goal and episode seed stream (0)")
    p.add_argument("--conditions", default=None,
                   help=f"comma-separated, default all: {', '.join(CONDITIONS)}")
    p.add_argument("--sequence", default=None, choices=["auto", *SEQUENCES],
                   help="the first plan's sequence in place of the served chain's (zyz)")
    p.add_argument("--rules", default=None,
                   help='JSON object of chain rules over the defaults, e.g. '
                        '\'{"action_smoothing": 0.7}\' (trainer.chain.rules)')
    p.add_argument("--out", default=DEFAULT_OUT, help=f"output directory ({DEFAULT_OUT})")
    p.add_argument("--force", action="store_true",
                   help="replace output files that git tracks (a committed result)")
    p.add_argument("--workers", type=int, default=default_workers(),
                   help="episode worker processes (one per core)")
    p.add_argument("--chunk", type=int, default=8, help="episodes per worker call (8)")
    p.add_argument("--no-progress", action="store_true", help="log lines instead of a bar")
    p.set_defaults(func=cmd_robustness)
    return p
