"""Measure each model's stage table: ``python -m trainer stage-table --models models/``.

The planner scores plans from tables (``trainer.chain.stage_table``), so the tables must
measure the starts a chain hands a stage, for every turn it might ask, on seeds that
choose nothing else and report nothing. A probe is one two-stage episode in the chain's
own env (``CHAIN_ENV_TASK``, its seeded settled reset):

1. a first stage: a model drawn among those measured, a turn about its axis drawn from a
   signed-angle bin drawn uniformly (so every bin, corrections and half turns of either
   sign, is measured alike), from the settled start: context "first";
2. a second stage the same way from wherever the first left the hand and the cube (on its
   side after a quarter turn about x or y, upside down after a half): context "handover",
   binned by how tipped the cube starts.

Each stage runs as ``converge`` runs a stage towards an intermediate goal: until its goal
has held the rules' ``stage_hold_steps``, it stalls, or ``steps_per_stage`` are spent
(``episodes.Run.stage``); success is the goal held, undropped. A dropped first stage ends
its probe. Every model gets the same share of stages, so its table's cells fill alike.

A probe's last stage, once it succeeds, is held on as a plan's last stage is: the same
model, the same goal, for up to ``HOLD_BUDGET`` more steps, until the cube has been within
the bar for the read-out's ``HOLD_STEPS`` in a row (its ``held``: a hold trial of the
table). Nothing follows it, so holding on changes no other stage's start.

Probe ``i`` uses env seed ``SEED_BASE + i`` and draws its stages from
``default_rng([SEED_BASE, i])``: a table is reproducible from its probe count alone, and
these seeds are disjoint from the test sets', the held-out evaluations' and the
robustness goals'. Probes run in worker processes (``--workers``), journaled to ``--out``
as they finish, so a stopped measurement resumes; the tables are written beside each
model's manifest (``stage_table.json``) and summarised under ``--out``.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import multiprocessing as mp
import sys
from collections.abc import Generator, Iterator, Mapping, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from trainer.chain.driver import StepRequest, drive
from trainer.chain.episodes import Run, Trace
from trainer.chain.rules import DEFAULT_RULES, ChainRules
from trainer.chain.stage_table import (
    CONTEXTS,
    FIRST,
    HANDOVER,
    N_ANGLE,
    N_TIPPED,
    SIGNED_EDGES,
    TIPPED_LABELS,
    StageTable,
    tally,
    write_stage_table,
)
from trainer.files import versions
from trainer.hand.constants import CHAIN_ENV_TASK, TASKS
from trainer.readout import HOLD_STEPS, HoldCounter
from trainer.rotation.quaternion import (
    angle_between,
    canonical,
    quat_from_axis_angle,
    quat_mul,
    tipped,
)
from trainer.stopping import StopRequest, stop_signals_blocked

log = logging.getLogger(__name__)

SEED_BASE = 7_000_000
"""Env seeds of the probes: SEED_BASE + probe index (dev seeds of their own)."""
JOURNAL = "stage_probes.jsonl"
STAGES_PER_PROBE = 2
PROTOCOL = 2
"""The probes' protocol, in every journal row: 2 holds the last stage on (hold trials);
rows of another protocol are not reused."""
HOLD_BUDGET = 2 * HOLD_STEPS
"""Steps a hold trial may run after its stage succeeded: room for the read-out's hold, and
for one slip back into the bar, as a plan's last stage has before a re-plan corrects it."""


@dataclass(frozen=True)
class Probe:
    """One probe's draws: per stage, the model that runs it and the turn it makes."""

    index: int
    stages: tuple[tuple[str, str, float], ...]
    """(model name, axis, signed angle) per stage."""

    @property
    def seed(self) -> int:
        return SEED_BASE + self.index


def measurable(models: Mapping[str, Any]) -> dict[str, str]:
    """name -> axis of the models a table can measure: the one-axis ones (primitives and
    chain-aware variants), whose turns are about their own axis."""
    out = {}
    for name, policy in sorted(models.items()):
        axis = getattr(policy, "axis", None) or (TASKS[policy.task].axis
                                                 if policy.task in TASKS else None)
        if axis is not None:
            out[name] = axis
    return out


def draw_probe(index: int, models: Mapping[str, str], min_angle: float) -> Probe:
    """Probe ``index``'s stages over ``models`` (name -> axis), reproducibly.

    A stage's model is drawn uniformly, then a signed-angle bin uniformly, then the angle
    uniformly in that bin (the smallest bins from ``min_angle``: the planner never runs
    turns under it)."""
    rng = np.random.default_rng([SEED_BASE, index])
    names = sorted(models)
    stages = []
    for _ in range(STAGES_PER_PROBE):
        name = names[int(rng.integers(len(names)))]
        k = int(rng.integers(N_ANGLE))
        lo, hi = SIGNED_EDGES[k], SIGNED_EDGES[k + 1]
        if lo >= 0.0:
            lo = max(lo, min_angle)
        if hi <= 0.0:
            hi = min(hi, -min_angle)
        stages.append((name, models[name], float(rng.uniform(lo, hi))))
    return Probe(index, tuple(stages))


def probe_episode(env: Any, probe: Probe, policies: Mapping[str, Any], rules: ChainRules,
                  steps_per_stage: int) -> Generator[StepRequest, np.ndarray, list[dict]]:
    """Run ``probe`` in ``env``; its stages' rows (``stage_table.tally``'s input)."""
    obs = env.reset(seed=probe.seed)[0]["observation"]
    start = env.cube_pose()[3:]
    run = Run(env, Trace("summary"), target=start, stop_when_held=False, rules=rules)
    rows: list[dict[str, Any]] = []
    for k, (name, axis, angle) in enumerate(probe.stages):
        policy = policies[name]
        current = env.cube_pose()[3:]
        goal = canonical(quat_mul(quat_from_axis_angle(axis, angle), current))
        used, dropped, obs = yield from run.stage(policy, goal, steps_per_stage, obs,
                                                  hold=rules.stage_hold_steps, final=False)
        err = float(angle_between(env.cube_pose()[3:], goal))
        success = bool(not dropped and run.stage_held)
        held: bool | None = None
        if success and k == len(probe.stages) - 1:
            held, obs = yield from hold_on(run, policy, goal, obs, rules.stage_hold_steps)
        rows.append({"probe": probe.index, "stage": k, "model": name, "sha256": policy.sha256,
                     "axis": axis, "context": FIRST if k == 0 else HANDOVER,
                     "tipped": float(tipped(current)), "angle": angle, "steps": int(used),
                     "dropped": bool(dropped), "success": success, "angle_error": err,
                     "held": held, "protocol": PROTOCOL})
        if dropped:
            break
    return rows


def hold_on(run: Run, policy: Any, goal: np.ndarray, obs: np.ndarray, in_bar: int
            ) -> Generator[StepRequest, np.ndarray, tuple[bool, np.ndarray]]:
    """Hold ``goal`` with ``policy`` after a stage that has just been within its bar for
    ``in_bar`` steps: whether it then held the read-out's ``HOLD_STEPS`` in a row (those
    ``in_bar`` steps counted, as the read-out counts them), undropped, within
    ``HOLD_BUDGET`` steps; and the last observation."""
    run.target = goal
    run.hold = HoldCounter()
    run.hold.run = in_bar
    run.stop_when_held = True
    if run.done:
        return True, obs
    _, dropped, obs = yield from run.stage(policy, goal, HOLD_BUDGET, obs)
    return bool(run.done and not dropped), obs


# ------------------------------------------------------------------ workers
_WORKER: dict[str, Any] = {}


def _init_worker(model_dirs: dict[str, str], rules: dict[str, Any],
                 steps_per_stage: int) -> None:
    import torch

    from trainer.policy import Policy
    from trainer.stopping import leave_stop_to_parent

    leave_stop_to_parent()
    torch.set_num_threads(1)
    _WORKER["policies"] = {n: Policy.load(d) for n, d in model_dirs.items()}
    _WORKER["rules"] = ChainRules.coerce(rules)
    _WORKER["steps"] = steps_per_stage
    _WORKER["envs"] = []


def _run_chunk(probes: list[Probe]) -> list[dict[str, Any]]:
    from trainer.hand.env import make_env

    envs = _WORKER["envs"]
    while len(envs) < len(probes):
        envs.append(make_env(CHAIN_ENV_TASK))
    gens = [probe_episode(env, p, _WORKER["policies"], _WORKER["rules"], _WORKER["steps"])
            for env, p in zip(envs, probes, strict=False)]
    results: list[Any] = drive(gens)  # type: ignore[arg-type]
    return [row for rows in results for row in rows]


def _ready() -> bool:
    return True


@dataclass
class Measurement:
    """A measurement's settings: which models, how many probes, under which rules."""

    model_dirs: dict[str, Path]
    probes: int
    rules: ChainRules = DEFAULT_RULES
    steps_per_stage: int = 100
    workers: int = 1
    chunk: int = 16


def _journal_rows(path: Path, shas: Mapping[str, str]) -> dict[int, list[dict[str, Any]]]:
    """Probe index -> its rows, from a journal of these very models (others' are dropped)."""
    out: dict[int, list[dict[str, Any]]] = {}
    if not path.is_file():
        return out
    for line in path.read_text().splitlines():
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            continue  # a line cut by a stop mid-write
        if shas.get(row.get("model")) == row.get("sha256") \
                and row.get("protocol") == PROTOCOL:
            out.setdefault(int(row["probe"]), []).append(row)
    return out


def run_probes(m: Measurement, out_dir: Path, progress: bool = True,
               stop: StopRequest | None = None) -> list[dict[str, Any]]:
    """Every probe's rows, resuming from ``out_dir``'s journal."""
    from trainer.checkpoint import read_manifest

    manifests = {n: read_manifest(d) for n, d in m.model_dirs.items()}
    shas = {n: str(man["sha256"]) for n, man in manifests.items()}
    axes = {n: str(man.get("axis") or TASKS[man["task"]].axis) for n, man in manifests.items()}
    out_dir.mkdir(parents=True, exist_ok=True)
    journal = out_dir / JOURNAL
    done = _journal_rows(journal, shas)
    probes = [draw_probe(i, axes, m.rules.min_stage_angle) for i in range(m.probes)]
    # a probe is redone whenever any model it draws is not the journal's
    todo = [p for p in probes if p.index not in done
            or len(done[p.index]) == 0]
    chunks = [todo[i:i + m.chunk] for i in range(0, len(todo), m.chunk)]
    log.info("stage-table: %d probes, %d journaled, %d to run on %d worker(s)",
             m.probes, m.probes - len(todo), len(todo), m.workers)
    bar = _bar(len(todo), progress)
    ctx = mp.get_context("spawn")
    with ProcessPoolExecutor(m.workers, mp_context=ctx, initializer=_init_worker,
                             initargs=({n: str(d) for n, d in m.model_dirs.items()},
                                       m.rules.as_dict(), m.steps_per_stage)) as pool, \
            journal.open("a") as fh:
        with stop_signals_blocked():
            for ready in [pool.submit(_ready) for _ in range(m.workers)]:
                ready.result()
        pending: dict[Future[list[dict[str, Any]]], int] = {}
        it: Iterator[list[Probe]] = iter(chunks)
        for chunk in it:
            pending[pool.submit(_run_chunk, chunk)] = len(chunk)
            if len(pending) >= 2 * m.workers:
                break
        while pending:
            finished, _ = wait(pending, return_when=FIRST_COMPLETED)
            for f in finished:
                n = pending.pop(f)
                for row in f.result():
                    fh.write(json.dumps(row) + "\n")
                    done.setdefault(int(row["probe"]), []).append(row)
                fh.flush()
                bar.update(n)
                if stop is None or not stop.requested:
                    nxt = next(it, None)
                    if nxt is not None:
                        pending[pool.submit(_run_chunk, nxt)] = len(nxt)
        bar.close()
    missing = [p.index for p in probes if p.index not in done]
    if missing:
        raise SystemExit(f"stage-table stopped with {len(missing)} of {m.probes} probes to "
                         f"run; run the same command again to resume")
    return [row for p in probes for row in done[p.index]]


def _bar(total: int, progress: bool) -> Any:
    from tqdm import tqdm

    return tqdm(total=total, unit="probe", disable=not progress, file=sys.stderr)


# ------------------------------------------------------------------ outputs
def tables_of(rows: Sequence[Mapping[str, Any]], m: Measurement, command: str = ""
              ) -> dict[str, StageTable]:
    """model name -> its table from the probes' rows."""
    from trainer.checkpoint import read_manifest

    out = {}
    for name, d in sorted(m.model_dirs.items()):
        sha = str(read_manifest(d)["sha256"])
        mine = [r for r in rows if r["model"] == name]
        meta = {"measured": {"probes": m.probes, "seed_base": SEED_BASE,
                             "stages": len(mine), "steps_per_stage": m.steps_per_stage,
                             "env": CHAIN_ENV_TASK, "rules": m.rules.as_dict(),
                             "models": {n: str(read_manifest(p)["sha256"])
                                        for n, p in sorted(m.model_dirs.items())}},
                "readout": (f"stage goal within the success bar for "
                            f"{m.rules.stage_hold_steps} steps in a row, undropped, within "
                            f"{m.steps_per_stage} steps; held: then {HOLD_STEPS} in a row "
                            f"within {HOLD_BUDGET} more, undropped"),
                "protocol": PROTOCOL,
                "versions": versions(), "command": command}
        out[name] = tally(mine, name, sha, meta)
    return out


def markdown(tables: Mapping[str, StageTable], m: Measurement) -> str:
    """Per model: predicted success (its shrunk estimate) by start and signed angle, with
    the raw count of each cell."""
    k = m.rules.prior_strength
    lines = ["# Stage tables", "",
             f"{m.probes} probes of {STAGES_PER_PROBE} stages (seeds {SEED_BASE}+), "
             f"{m.steps_per_stage} steps a stage, hold {m.rules.stage_hold_steps}. "
             f"Each cell: the planner's estimate (shrunk with strength {k:g}), then "
             f"successes / stages measured. Written by `trainer stage-table`.", ""]
    bins = [f"{SIGNED_EDGES[i]:+.2f}..{SIGNED_EDGES[i + 1]:+.2f}" for i in range(N_ANGLE)]
    for name, table in tables.items():
        lines += [f"## {name}", "", f"weights `{table.sha256[:12]}`, table `{table.digest[:12]}`",
                  ""]
        for axis in table.axes:
            est = table.estimates(axis, k)
            assert est is not None
            lines += ["| start | " + " | ".join(bins) + " |",
                      "|---|" + "---|" * N_ANGLE]
            for c, ctx in enumerate(CONTEXTS):
                for t in range(N_TIPPED):
                    cells = []
                    for a in range(N_ANGLE):
                        cnt = table.cells.get((axis, ctx, t, a))
                        raw = f"{cnt.succeeded}/{cnt.stages}" if cnt else "0/0"
                        cells.append(f"{100 * est[c, t, a]:.0f}% ({raw})")
                    lines.append(f"| {ctx}, {TIPPED_LABELS[t]} | " + " | ".join(cells) + " |")
            lines.append("")
            if table.measures_holds:
                lines += _hold_lines(table, axis, bins)
    return "\n".join(lines)


def _hold_lines(table: StageTable, axis: str, bins: Sequence[str]) -> list[str]:
    """The hold trials of ``axis``'s stages: held / trials by start tilt and signed angle
    (contexts pooled, as the planner reads them)."""
    lines = [f"Held {HOLD_STEPS} steps after reaching the goal (hold trials, both contexts):",
             "", "| start | " + " | ".join(bins) + " |", "|---|" + "---|" * N_ANGLE]
    for t in range(N_TIPPED):
        cells = []
        for a in range(N_ANGLE):
            c = [table.cells.get((axis, ctx, t, a)) for ctx in CONTEXTS]
            held = sum(x.held for x in c if x)
            trials = sum(x.hold_trials for x in c if x)
            cells.append(f"{100 * held / trials:.0f}% ({held}/{trials})" if trials else "-")
        lines.append(f"| {TIPPED_LABELS[t]} | " + " | ".join(cells) + " |")
    return [*lines, ""]


def plot(tables: Mapping[str, StageTable], m: Measurement, path: Path) -> None:
    """Predicted success against the signed angle, one panel per model, one line per start."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(tables)
    fig, axes = plt.subplots(1, n, figsize=(4.2 * n, 3.4), squeeze=False, sharey=True)
    mids = [(SIGNED_EDGES[i] + SIGNED_EDGES[i + 1]) / 2 for i in range(N_ANGLE)]
    for ax, (name, table) in zip(axes[0], tables.items(), strict=True):
        for axis in table.axes:
            est = table.estimates(axis, m.rules.prior_strength)
            assert est is not None
            for c, ctx in enumerate(CONTEXTS):
                for t in range(N_TIPPED):
                    if ctx == FIRST and t > 0:
                        continue  # a first stage starts upright
                    ax.plot(mids, est[c, t], marker="o", ms=3, lw=1,
                            label=f"{ctx}" + ("" if ctx == FIRST else f", {TIPPED_LABELS[t]}"))
        ax.set_title(name, fontsize=9)
        ax.set_xlabel("stage angle (rad)")
        ax.set_xlim(-math.pi, math.pi)
        ax.set_ylim(0, 1.02)
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("predicted stage success")
    axes[0][-1].legend(fontsize=7, loc="lower left")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def measure(m: Measurement, out_dir: str | Path, progress: bool = True,
            command: str = "", stop: StopRequest | None = None) -> dict[str, StageTable]:
    """Run (or resume) the probes, write each model's table beside its manifest and the
    summary under ``out_dir``; the tables."""
    out = Path(out_dir)
    rows = run_probes(m, out, progress, stop)
    tables = tables_of(rows, m, command)
    for name, table in tables.items():
        write_stage_table(m.model_dirs[name], table)
    (out / "stage_tables.md").write_text(markdown(tables, m))
    (out / "stage_tables.json").write_text(json.dumps(
        {name: {**t.document(), "digest": t.digest} for name, t in tables.items()},
        indent=1) + "\n")
    if tables:
        plot(tables, m, out / "stage_tables.png")
    return tables


def cmd_stage_table(args: argparse.Namespace) -> int:
    from trainer.checkpoint import read_manifest
    from trainer.evaluation.runners import model_dirs

    found = model_dirs(args.models)
    names = [n.strip() for n in args.only.split(",")] if args.only else sorted(found)
    unknown = sorted(set(names) - set(found))
    if unknown or not names:
        raise SystemExit(f"--only names models under {args.models}: "
                         f"{', '.join(sorted(found)) or 'none there'}; not {args.only!r}")
    chosen = {n: found[n] for n in names}
    kinds = measurable({n: _Manifest(read_manifest(d)) for n, d in chosen.items()})
    skipped = sorted(set(chosen) - set(kinds))
    if skipped:
        print(f"not measured (not one-axis models): {', '.join(skipped)}", file=sys.stderr)
    if not kinds:
        raise SystemExit("stage-table: no one-axis model to measure")
    try:
        rules = ChainRules.coerce(json.loads(args.rules) if args.rules else None)
    except (ValueError, TypeError) as exc:  # RequestError and JSONDecodeError among them
        raise SystemExit(f"--rules: {exc}") from None
    m = Measurement({n: chosen[n] for n in kinds}, args.probes, rules, args.steps_per_stage,
                    args.workers, args.chunk)
    with StopRequest("finishing the probes in flight, then keeping them") as stop:
        tables = measure(m, args.out, not args.no_progress, " ".join(sys.argv), stop)
    for name, t in tables.items():
        n = sum(c.stages for c in t.cells.values())
        s = sum(c.succeeded for c in t.cells.values())
        trials = sum(c.hold_trials for c in t.cells.values())
        held = sum(c.held for c in t.cells.values())
        print(f"{name}: {n} stages, {100 * s / max(n, 1):.1f}% reached their goal; "
              f"{100 * held / max(trials, 1):.1f}% of {trials} then held {HOLD_STEPS} steps; "
              f"wrote {m.model_dirs[name] / 'stage_table.json'}")
    print(f"summary: {Path(args.out) / 'stage_tables.md'}")
    return 0


@dataclass(frozen=True)
class _Manifest:
    """What ``measurable`` reads of a model, from its manifest alone (no torch)."""

    manifest: Mapping[str, Any]

    @property
    def task(self) -> str:
        return str(self.manifest["task"])

    @property
    def axis(self) -> str | None:
        return self.manifest.get("axis")


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``stage-table`` on ``trainer.cli``'s parser."""
    p = subparsers.add_parser("stage-table", help="measure each model's stage table "
                              "(what the planner scores plans from)",
                              description=__doc__.split("\n\n")[0])
    p.add_argument("--models", default="models", help="directory of model folders")
    p.add_argument("--only", default=None, help="comma-separated model names to measure")
    p.add_argument("--probes", type=int, default=3000, help="two-stage probes in all")
    p.add_argument("--steps-per-stage", type=int, default=100)
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--chunk", type=int, default=16, help="probes per worker call")
    p.add_argument("--rules", default=None, help="JSON object of rule overrides "
                   "(trainer.chain.rules.ChainRules' fields)")
    p.add_argument("--out", default="runs/stage-tables",
                   help="journal and summary directory (outside the committed results)")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_stage_table)
    return p
