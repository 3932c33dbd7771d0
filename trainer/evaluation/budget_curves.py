"""``python -m trainer budget-curves``: test-set success against total training env steps.

The paper compares the chain (RotateX 4M + RotateY 4M + RotateZ 2M env steps) with
end-to-end HER at one budget, 10M. This measures both at every budget the kept
checkpoints allow, on the same held-out cases, so the comparison holds (or not) at every
budget. It writes into ``--out``:

- ``budget_curves.json``: every point (its checkpoints with env steps, kind and sha256,
  success and drops per suite and rotation count, per-case outcomes), the checkpoints
  that were available, and ``hashes``: every model hash that ran;
- ``budget_curves.png``: success against the summed env steps, one line per method, a
  row of panels per suite (all cases, then 1, 2, 3 rotations).

**Checkpoints.** The run of a task is ``<models>/<task>/``: its ``snapshots/<env_steps>/``,
the snapshots of the runs it was fine-tuned from (``lineage/``, copied there by
``--init-from``), its ``candidate/`` and its shipped policy, each with ``env_steps`` in its
manifest (or ``budget_env_steps``, where the run started from another's learner: what it
used in all), so a fine-tuned primitive has points from its lineage's first snapshot on. One per
weight hash and one per env-step count are kept; on a tie the snapshot wins (snapshots are
the run's plain record; the candidate and the shipped policy fill in between).

**A point of the chain** takes one checkpoint per primitive the measured sequences use
(``--choice``):

- ``shares`` (default): the paper's split of a total T, x:y:z = 4:4:2 (``--shares``); each
  primitive takes its checkpoint with the most env steps *not above* its share of T, so a
  point never spends more than T. The totals are ``--budgets``, or by default every T at
  which some primitive's share lands exactly on one of its checkpoints, so every kept
  checkpoint enters some point; totals that pick the same checkpoints are measured once,
  and a total below some primitive's first checkpoint has no point.
- ``grid``: every combination of one checkpoint per primitive (the product of their
  counts: costly); the figure shows the best and the mean combination at each total,
  which says how the budget is best split.

Either way a point stands at the *sum of its checkpoints' env steps*, not at the nominal
T: a primitive whose run is shorter than its share stays at its last checkpoint, and the
point shows the smaller total it really spent.

**Chain-aware** (``--variant open+aware`` or ``converge+aware``): every chained point also
holds the shipped chain-aware variants of the axes it chains (``rotate-z-tilted`` on the
stages that start tilted, ``rotate-y-handover`` on the y stages after an episode's first),
the same at every point, and stands at its models' env steps with
shared ancestry counted once (``lineage.spent_env_steps``): the variant was forked from the
plain z run, so a point on that run's 1M snapshot is charged the run to the fork once.

**End to end**: every checkpoint of ``rotate-xyz`` (on the xyz suite) and of
``rotate-parallel`` (parallel suite), at its own env steps, run through the same
executor as one stage with the chain's budget of 3 stages (300 steps), as paper-tables'
end-to-end rows (``variants.E2E_FULL``).

**Cases**: the first ``--limit`` cases of every (suite, sequence, n) cell of the test set
(``testset.subset``), the same for every point of every method; a sequence that needs a
primitive with no run is left out for all methods. A point's "all" is the mean over its
suite's measured cases, so with ``--limit`` the three rotation counts weigh alike (the
full test set has 600/2000/4000 per sequence).

**How it runs**: each point gets its own runner (``runners.make_runner``: this process,
a local process pool or Ray actors) given the point's checkpoints by task (task ->
checkpoint directory, no directory of links), so the executor chains exactly them; jobs
are ``paper_tables``' (``build_jobs``, ``run_jobs``) and rows ``case_rows.CaseRow``. Every
record's model hashes are checked against the point's, so the JSON's hashes are what ran,
not what was meant to. Every finished episode also goes to ``budget_curves.journal.jsonl`` in
``--out``, and a later run reuses the ones whose digest matches
(``trainer.evaluation.journal``), so a run with a new snapshot measures only the points
that changed (``--fresh``: all of them).
"""

from __future__ import annotations

import argparse
import itertools
import json
import logging
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from fractions import Fraction
from pathlib import Path
from typing import Any

from trainer.backends import connect_ray
from trainer.chain.request import AWARE_TILTED, CHAINED
from trainer.evaluation import journal
from trainer.evaluation.case_rows import CaseRow, rows_for
from trainer.evaluation.lineage import manifest_lineage, spent_env_steps
from trainer.evaluation.paper_args import add_run_arguments, check_run_args, parse_sequences
from trainer.evaluation.paper_tables import build_jobs, run_jobs
from trainer.evaluation.runners import Runner, Stopped, make_runner
from trainer.evaluation.table_report import TABLE_TITLE, cell
from trainer.evaluation.testset import DEFAULT_PATH, PROPER, SUITES, Case, load_testset
from trainer.evaluation.variants import (
    CONVERGE,
    CONVERGE_AWARE,
    CONVERGE_SPLIT,
    E2E_FULL,
    OPEN,
    OPEN_AWARE,
    SPLIT,
    SUITE_E2E_TASK,
    Variant,
)
from trainer.files import sha256_file, versions
from trainer.hand.constants import PRIMITIVE_AXES, TASKS, is_chain_aware
from trainer.her.run_dir import CANDIDATE, LINEAGE, SNAPSHOTS
from trainer.policy import MANIFEST, read_manifest
from trainer.stopping import EXIT_STOPPED, StopRequest

log = logging.getLogger(__name__)

JOURNAL = "budget_curves.journal.jsonl"
"""Finished episodes of every point, appended as they come (``journal``); not committed."""
PRIMITIVE_TASKS = {axis: task for task, axis in PRIMITIVE_AXES.items()}
"""axis -> the primitive task that chains it."""
CHAINED_VARIANTS = {v.name: v for v in (OPEN, SPLIT, CONVERGE, CONVERGE_SPLIT, OPEN_AWARE,
                                         CONVERGE_AWARE)}
CHOICES = ("shares", "grid")
PAPER_SHARES = "4:4:2"
"""x:y:z of the paper's budget: RotateX 4M, RotateY 4M, RotateZ 2M."""
PAPER_BUDGET = 10_000_000
DEFAULT_LIMIT = 10
COLUMNS = ("all", "1", "2", "3")


@dataclass(frozen=True)
class Checkpoint:
    """One kept policy of a run: where it is, how long it had trained, its weights' hash."""

    task: str
    path: Path
    env_steps: int
    sha256: str
    kind: str
    """"snapshot", "lineage" (a parent run's snapshot, ``run_dir.LINEAGE``), "candidate",
    "shipped", or several joined by "+" (one file, two roles)."""
    untrained: bool = False
    lineage: dict[str, Any] | None = field(default=None, compare=False)
    """Where it stands on its run (``lineage.manifest_lineage``), so checkpoints that share
    an ancestor are charged it once."""

    def to_dict(self, root: Path) -> dict[str, Any]:
        path = self.path.resolve()
        rel = path.relative_to(root.resolve()) if path.is_relative_to(root.resolve()) else path
        return {"task": self.task, "path": str(rel), "env_steps": self.env_steps,
                "sha256": self.sha256, "kind": self.kind, "untrained": self.untrained}


@dataclass(frozen=True)
class Point:
    """What one point of a curve measures: a method with one checkpoint per model it runs."""

    method: str
    """"chained", or the end-to-end task ("rotate-xyz", "rotate-parallel")."""
    checkpoints: tuple[Checkpoint, ...]
    budget: int | None = None
    """The nominal total T of a shares point (None: grid or end to end)."""
    spent: int | None = None
    """Its checkpoints' env steps with shared ancestry counted once (``with_spent``)."""

    @property
    def env_steps(self) -> int:
        """Where the point stands: what its checkpoints trained, an ancestor two of them share
        counted once (``spent``; a chain-aware variant holds its parent's run), else summed."""
        return self.spent if self.spent is not None else sum(
            c.env_steps for c in self.checkpoints)


def with_spent(point: Point, known: Sequence[Checkpoint]) -> Point:
    """``point`` with ``spent`` from its checkpoints' lineages (``lineage.spent_env_steps``),
    parents followed through every ``known`` checkpoint: beside a chain-aware variant forked
    from the plain z run at 3.08M, a point on that run's 1M snapshot is charged the run once,
    to the fork."""
    def key(c: Checkpoint) -> str:
        return f"{c.task}@{c.sha256}"

    models = {key(c): {**(c.lineage or {}), "env_steps": c.env_steps, "sha256": c.sha256}
              for c in (*known, *point.checkpoints)}
    return replace(point, spent=spent_env_steps(models, [key(c) for c in point.checkpoints]))


def run_checkpoints(run: Path, task: str) -> list[Checkpoint]:
    """Every checkpoint ``run`` keeps, one per hash and per env-step count, by env steps.

    Snapshots come first, so a tie keeps the snapshot; a hash kept in two places (the
    shipped policy is its candidate) is one checkpoint of both kinds.
    """
    def kept(sub: str) -> list[Path]:
        return sorted(d for d in (run / sub).iterdir() if d.is_dir()) \
            if (run / sub).is_dir() else []

    places = [*(("snapshot", d) for d in kept(SNAPSHOTS)),
              *(("lineage", d) for d in kept(LINEAGE)),
              ("candidate", run / CANDIDATE), ("shipped", run)]
    found: dict[str, tuple[list[str], Path, dict[str, Any]]] = {}
    for kind, d in places:
        if not (d / MANIFEST).is_file():
            continue
        m = read_manifest(d)
        if m["task"] != task:
            raise ValueError(f"{d}: a {m['task']} checkpoint in the run of {task}")
        steps = m.get("budget_env_steps", m.get("env_steps"))
        if isinstance(steps, bool) or not isinstance(steps, int) or steps < 0:
            raise ValueError(f"{d / MANIFEST}: env_steps must be a count, got {steps!r}")
        if m["sha256"] in found:
            found[m["sha256"]][0].append(kind)
        else:
            found[m["sha256"]] = ([kind], d, m)
    by_steps: dict[int, Checkpoint] = {}
    for sha, (kinds, d, m) in found.items():
        steps = m.get("budget_env_steps", m["env_steps"])
        by_steps.setdefault(steps, Checkpoint(
            task, d, steps, sha, "+".join(kinds), bool(m.get("untrained", False)),
            manifest_lineage(m)))
    return sorted(by_steps.values(), key=lambda c: c.env_steps)


def find_runs(models_dir: str | Path, tasks: Sequence[str]) -> dict[str, list[Checkpoint]]:
    """task -> the checkpoints of ``<models_dir>/<task>/``, for each task whose run keeps any."""
    root = Path(models_dir)
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: no models directory")
    out = {}
    for task in tasks:
        found = run_checkpoints(root / task, task) if (root / task).is_dir() else []
        if found:
            out[task] = found
    return out


def parse_shares(text: str) -> dict[str, Fraction]:
    """"x:y:z" weights ("4:4:2", "0.4:0.4:0.2") -> primitive task -> share of the total."""
    parts = text.split(":")
    try:
        weights = [Fraction(p.strip()) for p in parts]
    except (ValueError, ZeroDivisionError) as exc:
        raise ValueError(f"--shares must be x:y:z weights such as {PAPER_SHARES}, "
                         f"got {text!r}") from exc
    if len(weights) != 3 or any(w < 0 for w in weights) or not sum(weights):
        raise ValueError(f"--shares must be three non-negative x:y:z weights such as "
                         f"{PAPER_SHARES}, got {text!r}")
    total = sum(weights)
    return {PRIMITIVE_TASKS[a]: w / total for a, w in zip("xyz", weights, strict=True)}


def parse_steps(text: str) -> int:
    """An env-step count: "10000000", "10M", "2.5M" or "500k"."""
    t = text.strip()
    scale = {"k": 10**3, "m": 10**6}.get(t[-1:].lower(), 1)
    try:
        value = Fraction(t[:-1] if scale > 1 else t) * scale
    except (ValueError, ZeroDivisionError) as exc:
        raise ValueError(f"not an env-step count: {text!r} (e.g. 10M, 2.5M, 500k)") from exc
    if value < 0 or value.denominator != 1:
        raise ValueError(f"not an env-step count: {text!r}")
    return int(value)


def share_points(runs: dict[str, list[Checkpoint]], shares: dict[str, Fraction],
                 budgets: Sequence[int] | None = None) -> tuple[list[Point], list[str]]:
    """Chained points for the totals ``budgets`` (default: where a share meets a checkpoint).

    ``runs`` holds the primitives the points use (task -> checkpoints by env steps). Each
    takes its checkpoint with the most env steps not above its share of the total. Totals
    that pick the same checkpoints give one point (the smallest total); the notes say
    which given totals have no point.
    """
    for task in runs:
        if not shares.get(task):
            raise ValueError(f"--shares gives {task} no share of the budget, but the "
                             "measured sequences use it")
    if budgets is None:
        totals = sorted({Fraction(c.env_steps) / shares[t] for t, cks in runs.items()
                         for c in cks})
    else:
        totals = sorted({Fraction(b) for b in budgets})
    points, notes, seen = [], [], set()
    for total in totals:
        chosen = []
        for task, cks in runs.items():
            fit = [c for c in cks if c.env_steps <= total * shares[task]]
            if not fit:
                if budgets is not None:
                    notes.append(f"budget {round(total)}: no {task} checkpoint at or below its "
                                 f"share {round(total * shares[task])}")
                break
            chosen.append(fit[-1])
        else:
            key = tuple(c.sha256 for c in chosen)
            if key not in seen:
                seen.add(key)
                points.append(Point(CHAINED, tuple(chosen), round(total)))
    return points, notes


def grid_points(runs: dict[str, list[Checkpoint]]) -> list[Point]:
    """Every combination of one checkpoint per primitive, by summed env steps."""
    combos = itertools.product(*runs.values())
    return sorted((Point(CHAINED, tuple(c)) for c in combos), key=lambda p: p.env_steps)


def end_to_end_points(runs: dict[str, list[Checkpoint]]) -> list[Point]:
    """One point per checkpoint of each end-to-end run, at its own env steps."""
    return [Point(task, (c,)) for task, cks in runs.items() for c in cks]


@dataclass
class Plan:
    """What a budget-curves run measures: its points, and on which sequences."""

    points: list[Point]
    sequences: list[str]
    available: dict[str, list[Checkpoint]]
    notes: list[str]


def plan_points(models_dir: str | Path, suites: Sequence[str], sequences: Sequence[str],
                choice: str = "shares", shares: str = PAPER_SHARES,
                budgets: Sequence[int] | None = None, aware: bool = False) -> Plan:
    """The points to measure, from the runs under ``models_dir`` (no torch, no MuJoCo).

    With ``aware`` every chained point also holds the shipped chain-aware variants of the
    axes it chains (``rotate-z-tilted``), for a variant that runs them on the stages that
    start tilted; the point then stands at its models' env steps with the variant's
    lineage (which holds its parent's run to the fork) counted once."""
    if choice not in CHOICES:
        raise ValueError(f"--choice must be one of {', '.join(CHOICES)}, not {choice!r}")
    if budgets is not None and choice != "shares":
        raise ValueError("--budgets goes with --choice shares")
    e2e_tasks = [SUITE_E2E_TASK[s] for s in suites]
    available = find_runs(models_dir, [*PRIMITIVE_TASKS.values(), *e2e_tasks])
    notes = []
    have = {PRIMITIVE_AXES[t] for t in available if t in PRIMITIVE_AXES}
    if have:
        kept = [s for s in sequences if set(s) <= have]
        notes += [f"no {', '.join(PRIMITIVE_TASKS[a] for a in sorted(set(s) - have))} run: "
                  f"{s} left out for every method" for s in sequences if s not in kept]
    else:  # no chain at all: the baselines still run every asked sequence's cases
        kept = list(sequences)
        notes.append("no primitive runs: no chained curve")
    used = {PRIMITIVE_TASKS[a]: available[PRIMITIVE_TASKS[a]]
            for a in "xyz" if any(a in s for s in kept)}
    if choice == "shares":
        points, more = share_points(used, parse_shares(shares), budgets) if used else ([], [])
        notes += more
    else:
        points = grid_points(used) if used else []
    if aware and points:
        variants = aware_checkpoints(models_dir, {PRIMITIVE_AXES[t] for t in used})
        known = [c for cks in find_runs(models_dir, [*used, *(c.task for c in variants)]
                                        ).values() for c in cks]
        points = [with_spent(Point(p.method, (*p.checkpoints, *variants), p.budget), known)
                  for p in points]
    e2e = {t: available[t] for t in e2e_tasks if t in available}
    notes += [f"no {t} run: no end-to-end curve on {s}"
              for s, t in zip(suites, e2e_tasks, strict=True) if t not in e2e]
    points += end_to_end_points(e2e)
    if not kept:
        raise ValueError(f"no sequence of {', '.join(sequences)} can be chained with the "
                         f"primitive runs in {models_dir} (axes {', '.join(sorted(have))})")
    if not points:
        raise ValueError(f"{models_dir}: nothing to measure (no checkpoints of "
                         f"{', '.join([*PRIMITIVE_TASKS.values(), *e2e_tasks])} in "
                         "<models>/<task>/)")
    return Plan(points, kept, available, notes)


def aware_checkpoints(models_dir: str | Path, axes: set[str]) -> list[Checkpoint]:
    """The shipped policy of every chain-aware run of ``axes`` (at least one): the tilted
    and the hand-over variants, which the chain routes its stages to."""
    tasks = [t for t, spec in sorted(TASKS.items()) if is_chain_aware(t) and spec.axis in axes]
    found = []
    for cks in find_runs(models_dir, tasks).values():
        shipped = [c for c in cks if "shipped" in c.kind.split("+")]
        if shipped:
            found.append(shipped[-1])
    if not found:
        wanted = " or ".join(tasks) or "chain-aware"
        raise ValueError(f"a chain-aware variant needs a shipped {wanted} model in {models_dir}")
    return found


def _cases_for(point: Point, cases: list[Case]) -> list[Case]:
    if point.method == CHAINED:
        return cases
    return [c for c in cases if SUITE_E2E_TASK[c.suite] == point.method]


def measure(point: Point, cases: list[Case], variant: Variant, runner_factory: Callable[..., Any],
            backend: str, workers: int, address: str | None, steps_per_stage: int,
            chunk: int, progress: bool, store: journal.Journal | None = None,
            done: Mapping[str, Mapping[str, Any]] | None = None,
            stop: Callable[[], bool] | None = None
            ) -> tuple[list[CaseRow], list[str]]:
    """Run ``point`` on its cases; (per-case rows, the model hashes its rows name).

    The runner loads the point's checkpoints as ``<task> -> checkpoint directory``
    (``runners.ModelSet``), so it holds exactly the point's models; a record naming any
    other hash is an error. Rows in ``done`` (``Journal.load``'s JSON rows)
    with a job's digest (which covers the point's hashes) are reused, new ones go to
    ``store`` (``paper_tables.run_jobs``).
    """
    variant = variant if point.method == CHAINED else E2E_FULL
    models = {c.task: {"task": c.task, "sha256": c.sha256, "untrained": c.untrained}
              for c in point.checkpoints}
    jobs, notes = build_jobs(_cases_for(point, cases), [variant], models, steps_per_stage)
    if notes:
        raise RuntimeError(f"point at {point.env_steps} env steps cannot run: {notes[0]}")
    expected = {c.sha256 for c in point.checkpoints}
    loads = {c.task: c.path for c in point.checkpoints}
    if len(loads) != len(point.checkpoints):
        raise RuntimeError(f"point at {point.env_steps} env steps has two checkpoints of one "
                           f"task: {[c.task for c in point.checkpoints]}")
    with runner_factory(backend, loads, workers, address) as (runner, parallel):
        def checked(requests: list[Any], runner: Runner = runner) -> list[dict[str, Any]]:
            records = runner(requests)
            used = {h for r in records for h in r["models"].values()}
            if not used <= expected:
                raise RuntimeError(f"the runner ran models {sorted(used - expected)}, "
                                   f"not the point's {sorted(expected)}")
            return records

        rows = run_jobs(jobs, checked, parallel, chunk, progress,
                        desc=f"{point.method} @ {point.env_steps / 1e6:g}M",
                        store=store, done=rows_for(done or {}, (j.digest for j in jobs)),
                        stop=stop)
    return rows, sorted({h for r in rows for h in r.models.values()})


def results(rows: Sequence[CaseRow]) -> dict[str, dict[str, Any]]:
    """suite -> {"all", "1", "2", "3"} -> episodes, success, drops (``table_report.cell``)."""
    out = {}
    for suite in SUITES:
        mine = [r for r in rows if r.suite == suite]
        if mine:
            out[suite] = {"all": cell(mine), **{str(n): cell(
                [r for r in mine if r.n_rotations == n]) for n in (1, 2, 3)}}
    return out


def _case(row: CaseRow) -> dict[str, Any]:
    """What a point keeps of each of its episodes in ``budget_curves.json``."""
    return {"case_id": row.case_id, "success": row.success, "angle_error": row.angle_error,
            "dropped": row.dropped, "steps": row.steps}


def _point_doc(point: Point, root: Path) -> dict[str, Any]:
    return {"method": point.method, "budget": point.budget, "env_steps": point.env_steps,
            "checkpoints": [c.to_dict(root) for c in point.checkpoints]}


@contextmanager
def _shared_ray(backend: str, address: str | None, workers: int) -> Iterator[None]:
    """One Ray session for all points (each point's runner joins it, none restarts it)."""
    if backend != "ray":
        yield
        return
    ray, started = connect_ray(address, workers)
    try:
        yield
    finally:
        if started:
            ray.shutdown()


def run_budget_curves(models_dir: str | Path, out_dir: str | Path, *,
                      suites: Sequence[str] = SUITES, sequences: Sequence[str] = PROPER,
                      limit: int | None = DEFAULT_LIMIT, choice: str = "shares",
                      shares: str = PAPER_SHARES, budgets: Sequence[int] | None = None,
                      variant: Variant = OPEN, steps_per_stage: int = 100,
                      backend: str = "local", workers: int = 1, address: str | None = None,
                      chunk: int = 32, testset: str | Path | None = None,
                      progress: bool = True, dry_run: bool = False,
                      runner_factory: Callable[..., Any] | None = None,
                      extra_meta: dict[str, Any] | None = None,
                      resume: bool = True, stop: Callable[[], bool] | None = None
                      ) -> dict[str, Any]:
    """Plan, measure every point, write ``budget_curves.{json,png}``; returns the JSON document.

    With ``dry_run`` nothing runs or is written: the document lists the points only.
    Episodes go to ``JOURNAL`` in ``out_dir`` as they finish; with ``resume`` those
    already there are reused, so a new snapshot costs only its own points. ``stop``
    (SIGTERM) raises ``runners.Stopped`` once the episodes in flight are in the journal.
    """
    root = Path(models_dir)
    plan = plan_points(root, suites, sequences, choice, shares, budgets,
                       aware=variant.tilted == AWARE_TILTED)
    for note in plan.notes:
        log.warning(note)
    path = Path(testset) if testset is not None else DEFAULT_PATH
    cases = [c for c in load_testset(path, limit)
             if c.suite in suites and c.sequence in plan.sequences]
    meta = {"testset": path.name, "testset_sha256": sha256_file(path), "limit": limit,
            "suites": list(suites), "sequences": plan.sequences, "choice": choice,
            "shares": shares if choice == "shares" else None,
            "budgets": list(budgets) if budgets is not None else None,
            "variant": variant.name, "steps_per_stage": steps_per_stage,
            "e2e_steps": E2E_FULL.stages * steps_per_stage, "cases": len(cases),
            "notes": plan.notes, **(extra_meta or {})}
    doc: dict[str, Any] = {
        "meta": meta,
        "available": {t: [c.to_dict(root) for c in cks] for t, cks in plan.available.items()},
        "points": [_point_doc(p, root) for p in plan.points]}
    if dry_run:
        return doc
    factory = runner_factory or make_runner
    out = Path(out_dir)
    store, done = journal.Journal.open(out / JOURNAL, resume)
    t0 = time.monotonic()
    hashes: set[str] = set()
    with _shared_ray(backend, address, workers):
        for point, entry in zip(plan.points, doc["points"], strict=True):
            rows, ran = measure(point, cases, variant, factory, backend, workers, address,
                                steps_per_stage, chunk, progress, store, done, stop)
            hashes.update(ran)
            entry.update(results=results(rows), measured_sha256=ran,
                         episodes=len(rows), env_steps_run=sum(r.steps for r in rows),
                         cases=[_case(r) for r in rows])
    meta.update(episodes=sum(p["episodes"] for p in doc["points"]),
                wall_s=round(time.monotonic() - t0, 1))
    doc["hashes"] = sorted(hashes)
    out.mkdir(parents=True, exist_ok=True)
    (out / "budget_curves.json").write_text(json.dumps(doc, indent=1) + "\n")
    plot(doc, out / "budget_curves.png")
    return doc


def curves(doc: dict[str, Any], suite: str, column: str
           ) -> list[tuple[str, list[int], list[float], str, str]]:
    """(label, env steps, success %, line style, colour) per line of one panel.

    Chained points at the same total (grid) give a mean line, and a best line where any
    total has more than one point.
    """
    meta = doc["meta"]
    out = []
    for method, color in ((CHAINED, "C0"), (SUITE_E2E_TASK[suite], "C1")):
        by_total: dict[int, list[float]] = {}
        for p in doc["points"]:
            c = p.get("results", {}).get(suite, {}).get(column)
            if p["method"] == method and c and c["success"] is not None:
                by_total.setdefault(p["env_steps"], []).append(100 * c["success"])
        if not by_total:
            continue
        xs = sorted(by_total)
        if method != CHAINED:
            out.append((f"end to end {method} ({meta['e2e_steps']} steps)", xs,
                        [by_total[x][0] for x in xs], "-", color))
            continue
        how = f"{meta['shares']} shares" if meta["choice"] == "shares" else "all combinations"
        label = f"chained, {meta['variant']} ({how})"
        if any(len(v) > 1 for v in by_total.values()):
            out.append((f"{label}: best", xs, [max(by_total[x]) for x in xs], "-", color))
            label += ": mean"
        out.append((label, xs, [sum(by_total[x]) / len(by_total[x]) for x in xs],
                    "--" if label.endswith("mean") else "-", color))
    return out


def plot(doc: dict[str, Any], path: Path) -> None:
    """A row of panels per suite: all cases, then 1, 2, 3 rotations; success vs env steps."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    suites = doc["meta"]["suites"]
    fig, axes = plt.subplots(len(suites), len(COLUMNS), figsize=(4 * len(COLUMNS),
                                                                 3.6 * len(suites)),
                             squeeze=False, sharey=True)
    for row, suite in zip(axes, suites, strict=True):
        for ax, column in zip(row, COLUMNS, strict=True):
            for label, xs, ys, style, color in curves(doc, suite, column):
                ax.plot([x / 1e6 for x in xs], ys, style, marker="o", ms=3, label=label,
                        color=color)
            ax.axvline(PAPER_BUDGET / 1e6, color="grey", ls=":", lw=1)
            ax.set_ylim(0, 100)
            ax.set_title(f"{TABLE_TITLE[suite].split(': ')[1]}: "
                         + ("all cases" if column == "all" else f"{column} rotation"
                            + ("s" if column != "1" else "")), fontsize=9)
            ax.set_xlabel("training env steps (M), summed over a method's models", fontsize=8)
        row[0].set_ylabel("test-set success (%)")
        row[0].legend(fontsize=7, loc="upper left")
    limit = doc["meta"]["limit"]
    untrained = any(c["untrained"] for p in doc["points"] for c in p["checkpoints"])
    fig.suptitle(("UNTRAINED MODELS (a smoke run, not results). " if untrained else "")
                 + f"Equal-budget curves on {'all' if limit is None else f'the first {limit}'}"
                 " test-set cases per (suite, sequence, n) cell; dotted: the paper's 10M "
                 "(4M + 4M + 2M)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def format_points(doc: dict[str, Any]) -> str:
    """A text table of the points (and their success, once measured) for the terminal."""
    suites = doc["meta"]["suites"]
    lines = [f"{'method':<16} {'env steps':>10} " + " ".join(f"{s:>9}" for s in suites)
             + "  checkpoints (env steps)"]
    for p in doc["points"]:
        res = p.get("results", {})
        cells = [f"{100 * res[s]['all']['success']:>8.1f}%" if s in res else f"{'-':>9}"
                 for s in suites]
        picks = ", ".join(f"{c['task']} {c['env_steps'] / 1e6:g}M" for c in p["checkpoints"])
        lines.append(f"{p['method']:<16} {p['env_steps'] / 1e6:>9.3g}M " + " ".join(cells)
                     + f"  {picks}")
    return "\n".join(lines)


def cmd_budget_curves(args: argparse.Namespace,
                      runner_factory: Callable[..., Any] | None = None) -> int:
    """The CLI entry; ``runner_factory`` (same signature as ``make_runner``) swaps the backend."""
    check_run_args(args)
    budgets = [parse_steps(b) for b in args.budgets.split(",")] if args.budgets else None
    with StopRequest("keeping the episodes in flight in the journal") as stop:
        try:
            doc = _run_from_args(args, budgets, runner_factory, stop)
        except Stopped as exc:
            print(f"stopped: {exc}; the journal in {args.out} keeps them and the same "
                  "command runs the rest")
            return EXIT_STOPPED
    print(format_points(doc))
    meta = doc["meta"]
    if args.dry_run:
        print(f"{len(doc['points'])} points on {meta['cases']} cases (dry run: nothing ran)")
    else:
        print(f"{meta['episodes']} episodes in {meta['wall_s']} s; "
              f"wrote {Path(args.out) / 'budget_curves.json'}, .png")
    return 0


def _run_from_args(args: argparse.Namespace, budgets: list[int] | None,
                   runner_factory: Callable[..., Any] | None, stop: StopRequest
                   ) -> dict[str, Any]:
    return run_budget_curves(
        args.models, args.out, suites=SUITES if args.suite == "both" else (args.suite,),
        sequences=parse_sequences(args.sequences), limit=args.limit, choice=args.choice,
        shares=args.shares, budgets=budgets, variant=CHAINED_VARIANTS[args.variant],
        steps_per_stage=args.steps_per_stage, backend=args.backend, workers=args.workers,
        address=args.address, chunk=args.chunk, testset=args.testset,
        progress=not args.no_progress, dry_run=args.dry_run, runner_factory=runner_factory,
        resume=not args.fresh, stop=stop,
        extra_meta={"backend": args.backend, "workers": args.workers, "versions": versions()})


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``budget-curves`` on ``trainer.cli``'s parser."""
    p = subparsers.add_parser("budget-curves", help="success vs training env steps, chained "
                              "and end to end, on the same cases",
                              description=__doc__.split("\n\n")[0])
    p.add_argument("--limit", type=int, default=DEFAULT_LIMIT,
                   help="first N cases of every (suite, sequence, n) cell, for every point")
    p.add_argument("--suite", choices=("both", *SUITES), default="both")
    p.add_argument("--sequences", default="all",
                   help="comma-separated proper sequences (zyz,zxz) or all")
    p.add_argument("--choice", choices=CHOICES, default="shares",
                   help="shares: one point per total, each primitive its share of it; "
                        "grid: every combination of checkpoints")
    p.add_argument("--shares", default=PAPER_SHARES,
                   help=f"x:y:z shares of a total (default {PAPER_SHARES}, the paper's)")
    p.add_argument("--budgets", default=None,
                   help="totals for --choice shares, e.g. 5M,10M,15M (default: every total "
                        "at which a share meets a checkpoint)")
    p.add_argument("--variant", choices=sorted(CHAINED_VARIANTS), default=OPEN.name,
                   help="how the chain runs (paper-tables' row families)")
    p.add_argument("--dry-run", action="store_true", help="list the points, run nothing")
    add_run_arguments(p)
    p.set_defaults(func=cmd_budget_curves)
    return p
