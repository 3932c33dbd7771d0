"""``python -m trainer paper-tables``: Tables II and III of the paper, measured on our models.

Runs the chained method (open loop, each of the six proper sequences on its own
cases; optionally the large-rotation split and ``converge``) and the end-to-end
baselines (the rotate-xyz model on the xyz suite, rotate-parallel on the
parallel suite, with the chain's budget of 3 stages and with one stage's) on
the stored test set (``trainer.evaluation.testset``), then writes into ``--out``:

- ``paper_tables.md``: Tables II and III, our success beside the paper's, and where the
  chain loses (``trainer.evaluation.losses``: the failures of the best and worst
  sequence by stage);
- ``paper_tables.json``: the tables, the loss breakdown and run metadata;
- ``paper_tables.cases.jsonl.gz``: every per-case record, one JSON line each (gzipped:
  the full set is hundreds of thousands of rows);
- ``paper_tables.png``: a grouped bar plot of the same.

The core, ``run_jobs``, takes an *episode runner* (``runners.Runner``: a
callable ``list[EpisodeRequest] -> list[dict]``) and calls it on chunks of
requests from a few threads, so worker processes, Ray actors or an HTTP client
(on the service side; ``trainer`` imports nothing from ``service``) all plug
in. Per-case records are keyed by (variant, case_id) and sorted, and every
episode is bitwise the same whichever worker ran it, so the outputs do not
depend on the backend or the number of workers.

Cost: the full set is 58,800 cases; the chained open loop alone is about 15M
env steps and each end-to-end variant 6-18M, so use ``--limit`` (the first N
cases of each cell) for anything short of the real run. Such a run spans sessions:
every finished chunk goes to ``paper_tables.journal.jsonl`` in ``--out`` at once, and
the next run (or one with a larger ``--limit``) reuses every episode whose digest
still matches (``trainer.evaluation.journal``: request, model hashes, episode code,
versions) and runs the rest; ``--fresh`` runs everything again. SIGTERM stops a run
with nothing lost: the chunks in flight finish, and the outputs are written from what ran,
marked partial, so the committed cases file carries the run to another machine. Episodes
that another row's episode already is (``twins``: the one-stage end-to-end row, split-large
plans with no large stage) are not run again. Through the service
(``python -m service paper-tables``) the digest names the server's models but this
checkout's code, so use ``--fresh`` against a server that runs other code.
"""

from __future__ import annotations

import argparse
import json
import logging
import shlex
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from trainer.backends import BACKENDS, default_workers
from trainer.chain.planner import TILTED_FALLBACK
from trainer.chain.request import (
    AUTO_TILTED,
    AWARE_TILTED,
    CHAINED,
    PLAIN_TILTED,
    EpisodeRequest,
)
from trainer.evaluation import journal, losses, twins
from trainer.evaluation.intervals import wilson
from trainer.evaluation.lineage import spent_env_steps
from trainer.evaluation.runners import (
    ModelSet,
    Runner,
    Stopped,
    available_models,
    make_runner,
    model_dirs,
    run_requests,
)
from trainer.evaluation.testset import (
    DEFAULT_PATH,
    DRAWS,
    PROPER,
    SUITES,
    Case,
    load_testset,
    testset_path,
)
from trainer.files import sha256_file, versions
from trainer.hand.constants import PRIMITIVE_AXES, is_chain_aware
from trainer.readout import HOLD_STEPS, READOUT
from trainer.stopping import EXIT_STOPPED, StopRequest

log = logging.getLogger(__name__)

PAPER: dict[str, dict[str, tuple[float, float, float]]] = {
    # Table II: comparable to RotateXYZ
    "xyz": {"end-to-end": (57.5, 47.25, 43.85),
            "zxz": (96.16, 82.21, 51.68), "zyz": (96.16, 88.89, 51.80),
            "xyx": (93.0, 71.13, 48.75), "xzx": (93.0, 80.35, 49.07),
            "yxy": (90.50, 73.10, 45.65), "yzy": (90.50, 79.65, 49.42)},
    # Table III: comparable to RotateParallel
    "parallel": {"end-to-end": (69.0, 63.4, 47.15),
                 "zxz": (97.5, 88.40, 66.05), "zyz": (97.5, 89.30, 68.20),
                 "xyx": (92.0, 80.10, 62.65), "xzx": (92.0, 83.60, 62.90),
                 "yxy": (94.0, 82.90, 60.65), "yzy": (94.0, 85.20, 62.30)},
}
"""Success (%) per 1/2/3 rotations, copied from the paper's Tables II and III."""
TABLE_TITLE = {"xyz": "Table II: comparable to RotateXYZ",
               "parallel": "Table III: comparable to RotateParallel"}
SUITE_E2E_TASK = {"xyz": "rotate-xyz", "parallel": "rotate-parallel"}
DEFAULT_CHUNK = 32
"""Episodes per runner call: stepped side by side, one batched actor call per step."""
CASES = "paper_tables.cases.jsonl.gz"
"""Every per-case row of the last run (committed: it also resumes the next run)."""
JOURNAL = "paper_tables.journal.jsonl"
"""Finished episodes, appended as they come (``journal``); not committed."""
BY_E2E = "e2e"
"""``Variant.tilted`` of a hybrid row: the suite's end-to-end model runs the tilted stages."""


@dataclass(frozen=True)
class Variant:
    """One row family: how every case is run (chained rows split by the case's sequence)."""

    name: str
    policy: str = CHAINED
    """"chained", or "e2e": then the suite's end-to-end model."""
    mode: str = "open_loop"
    split_large: bool = False
    stages: int = 3
    """End-to-end budget in stage budgets (3 = the chain's total, 1 = one stage's)."""
    tilted: str = PLAIN_TILTED
    """Who runs a chained stage that starts tilted or after the first
    (``EpisodeRequest.tilted_stages``): "plain" (the paper's chain), "aware" (the loaded
    chain-aware variants, #12), "auto"
    (those, else ``rotate-xyz``: what ``/episode`` does by default) or ``BY_E2E`` (the
    suite's end-to-end model: a hybrid, charged its budget too)."""
    plan: str | None = None
    """The first plan's sequence in place of the case's: "auto" lets the planner choose it
    (``planner.measured_rule``); the case's sequence then only names the cell its goal is
    drawn for. None: the case's own sequence, as the paper's rows run."""

    def label(self, sequence: str, steps_per_stage: int) -> str:
        if self.policy != CHAINED:
            return f"End-to-end HER ({self.stages * steps_per_stage} steps)"
        extras = [t for t, on in (("converging", self.mode == "converge"),
                                  ("split large", self.split_large),
                                  ("chain-aware on tilted stages",
                                   self.tilted == AWARE_TILTED),
                                  ("auto on tilted stages", self.tilted == AUTO_TILTED),
                                  ("e2e on tilted stages", self.tilted == BY_E2E),
                                  ("planner's sequence", self.plan == "auto")) if on]
        name = "-".join(sequence)
        return f"{name} ({', '.join(extras)})" if extras else name


OPEN = Variant("open")
SPLIT = Variant("split", split_large=True)
CONVERGE = Variant("converge", mode="converge")
CONVERGE_SPLIT = Variant("converge+split", mode="converge", split_large=True)
OPEN_AWARE = Variant("open+aware", tilted=AWARE_TILTED)
CONVERGE_AWARE = Variant("converge+aware", mode="converge", tilted=AWARE_TILTED)
CONVERGE_AUTO = Variant("converge+auto", mode="converge", tilted=AUTO_TILTED)
"""Chain-aware variants, and rotate-xyz where its stage table measured the axis."""
CONVERGE_PLANNED = Variant("converge+aware+planned", mode="converge", tilted=AWARE_TILTED,
                           plan="auto")
"""``converge+aware`` with ``sequence: auto``: the planner's choice of the first plan's
sequence against the case's fixed one."""
OPEN_HYBRID = Variant("open+e2e", tilted=BY_E2E)
CONVERGE_HYBRID = Variant("converge+e2e", mode="converge", tilted=BY_E2E)
E2E_FULL = Variant("e2e-3", policy="e2e", stages=3)
E2E_ONE = Variant("e2e-1", policy="e2e", stages=1)
VARIANTS = {v.name: v for v in (OPEN, SPLIT, CONVERGE, CONVERGE_SPLIT, OPEN_AWARE,
                                CONVERGE_AWARE, CONVERGE_AUTO, CONVERGE_PLANNED, OPEN_HYBRID,
                                CONVERGE_HYBRID, E2E_FULL, E2E_ONE)}
"""Every row family by name, for ``--rows``."""


def choose_variants(split_large: bool = False, all_variants: bool = False,
                    converge: bool = False, hybrid: bool = False,
                    aware: bool = False) -> list[Variant]:
    """Open loop and both end-to-end budgets always; the rest when flagged."""
    out = [OPEN]
    if split_large or all_variants:
        out.append(SPLIT)
    if converge or all_variants:
        out.append(CONVERGE)
    if all_variants:
        out.append(CONVERGE_SPLIT)
    if aware or all_variants:
        out += [OPEN_AWARE, CONVERGE_AWARE, CONVERGE_AUTO]
    if hybrid or all_variants:
        out += [OPEN_HYBRID, CONVERGE_HYBRID]
    return [*out, E2E_FULL, E2E_ONE]


def parse_rows(text: str) -> list[Variant]:
    """``--rows``: comma-separated row family names, exactly those and in that order."""
    names = [n.strip() for n in text.split(",") if n.strip()]
    bad = [n for n in names if n not in VARIANTS]
    if bad or not names:
        raise ValueError(f"--rows takes some of {', '.join(VARIANTS)}, not {text!r}")
    return [VARIANTS[n] for n in dict.fromkeys(names)]


def variants_from_args(args: argparse.Namespace) -> list[Variant]:
    """The rows ``paper-tables`` (here or through the service) was asked for: ``--rows``
    exactly, else the flags' families."""
    if args.rows is not None:
        return parse_rows(args.rows)
    return choose_variants(args.split_large, args.all_variants, args.converge, args.hybrid,
                           args.aware)


@dataclass(frozen=True)
class Job:
    variant: Variant
    case: Case
    request: EpisodeRequest
    digest: str = ""
    """What decides the episode, hashed (``journal.job_digest``): equal digests, equal rows."""

    @property
    def key(self) -> tuple[str, str]:
        return self.variant.name, self.case.case_id


def _e2e_model(models: dict[str, dict[str, Any]], suite: str) -> str | None:
    task = SUITE_E2E_TASK[suite]
    names = sorted(n for n, m in models.items() if m["task"] == task)
    return task if task in names else (names[0] if names else None)


def _key(model: dict[str, Any]) -> str:
    """What a row's digest names a model by (``runners.available_models``' digest_key:
    its weights and its stage table), its weights alone where the caller has no table."""
    return str(model.get("digest_key", model["sha256"]))


def build_jobs(cases: list[Case], variants: list[Variant], models: dict[str, dict[str, Any]],
               steps_per_stage: int = 100) -> tuple[list[Job], list[str]]:
    """Every (variant, case) the loaded models can run, and notes on what they cannot."""
    axes = {PRIMITIVE_AXES[m["task"]] for m in models.values() if m["task"] in PRIMITIVE_AXES}
    # a row's digest names the models it can run: a plain chained row the primitives only,
    # so loading a chain-aware variant or an end-to-end model re-runs none of it
    primitive_hashes = [_key(m) for m in models.values() if m["task"] in PRIMITIVE_AXES]
    aware_hashes = [_key(m) for name, m in models.items()  # used when named after the task
                    if is_chain_aware(m["task"]) and name == m["task"]]
    fallback = models.get(TILTED_FALLBACK)
    auto_hashes = aware_hashes + ([_key(fallback)] if fallback is not None
                                  and fallback["task"] == TILTED_FALLBACK else [])
    jobs, notes = [], []
    for variant in variants:
        if variant.tilted in (AWARE_TILTED, AUTO_TILTED) and not aware_hashes:
            notes.append(f"no chain-aware model (e.g. rotate-z-tilted): {variant.name} rows "
                         f"skipped")
            continue
        for suite in sorted({c.suite for c in cases}):
            needs_e2e = variant.policy != CHAINED or variant.tilted == BY_E2E
            suite_e2e = _e2e_model(models, suite) if needs_e2e else None
            if needs_e2e and suite_e2e is None:
                note = (f"no {SUITE_E2E_TASK[suite]} model: end-to-end and hybrid rows of "
                        f"{suite} skipped")
                if note not in notes:
                    notes.append(note)
                continue
            e2e = suite_e2e if variant.policy != CHAINED else None
            for case in (c for c in cases if c.suite == suite):
                if variant.policy == CHAINED and not set(case.sequence) <= axes:
                    note = (f"no primitive for {', '.join(sorted(set(case.sequence) - axes))}: "
                            f"{case.sequence} skipped")
                    if note not in notes:
                        notes.append(note)
                    continue
                request = EpisodeRequest(
                    rotation=case.rotation, seed=case.seed,
                    sequence=variant.plan or case.sequence,
                    policy=e2e or CHAINED, mode=variant.mode, split_large=variant.split_large,
                    steps_per_stage=steps_per_stage, record="summary",
                    budget=variant.stages * steps_per_stage if e2e else None,
                    tilted_stages=(suite_e2e if variant.tilted == BY_E2E and suite_e2e
                                   else variant.tilted if variant.policy == CHAINED
                                   else AUTO_TILTED))
                request.validate()  # here, not in a worker halfway through the run
                hashes = ([_key(models[e2e])] if e2e else primitive_hashes
                          + {AWARE_TILTED: aware_hashes, AUTO_TILTED: auto_hashes}.get(
                              variant.tilted, [])
                          + ([_key(models[suite_e2e])] if suite_e2e else []))
                jobs.append(Job(variant, case, request,
                                journal.job_digest(request, case.case_id, hashes)))
    return jobs, notes


def _row(job: Job, record: dict[str, Any]) -> dict[str, Any]:
    """The per-case record kept in the JSON (stage goals left out: they follow from the case)."""
    stages = [{k: s[k] for k in ("axis", "angle", "steps", "success", "angle_error", "attempt")}
              for s in record["stages"]]
    return {"variant": job.variant.name, "case_id": job.case.case_id, "suite": job.case.suite,
            "sequence": job.case.sequence, "n_rotations": job.case.n_rotations,
            "seed": job.case.seed, "success": record["success"],
            "paper_success": record.get("paper_success"), "held_steps": record.get("held_steps"),
            "angle_error": record["angle_error"], "steps": record["steps"],
            "dropped": record["dropped"], "stages": stages, "models": dict(record["models"]),
            "digest": job.digest}


def run_jobs(jobs: list[Job], runner: Runner, parallel: int = 1, chunk: int = DEFAULT_CHUNK,
             progress: bool = True, desc: str = "paper-tables",
             store: journal.Journal | None = None,
             done: dict[str, dict[str, Any]] | None = None,
             stop: Callable[[], bool] | None = None) -> list[dict[str, Any]]:
    """Run every job through ``runner``, ``parallel`` chunks at a time; rows sorted by key.

    A job whose digest is in ``done`` (digest -> row: ``Journal.load``) is not run
    again; each finished chunk's new rows are appended to ``store`` at once. A job whose
    row follows from another's record (``twins``) is not run either: a one-budget
    end-to-end job is cut from its three-budget twin, and a split-large job waits for
    its open-loop twin and runs only where that one had a stage beyond pi/2. ``stop``:
    see ``run_requests`` (``Stopped`` is raised once the chunks in flight are kept).
    """
    done = done or {}
    kept = {j.key: done[j.digest] for j in jobs if j.digest and j.digest in done}
    todo = [j for j in jobs if j.key not in kept]
    if kept:
        log.info("%s: %d of %d episodes already done, %d to run", desc, len(kept), len(jobs),
                 len(todo))
    first, prefixes, waiting = _pair_twins(jobs, todo)
    got: dict[tuple[str, str], dict[str, Any]] = {}

    def keep(batch: list[Job]) -> Callable[[int, list[dict[str, Any]]], None]:
        def on_chunk(start: int, records: list[dict[str, Any]]) -> None:
            new = []
            for job, record in zip(batch[start:], records, strict=False):
                new.append(_row(job, record))
                new += [_row(short, twins.cut(record, short.request.total_budget))
                        for short in prefixes.get(job.key, ())]
            got.update((_row_key(r), r) for r in new)
            if store is not None:
                store.append(new)
        return on_chunk

    def run(batch: list[Job], what: str) -> None:
        requests = [replace(j.request, record=twins.TRAJECTORY) if j.key in prefixes
                    else j.request for j in batch]
        if prefixes or waiting:
            log.info("%s: %d episodes to run, %s", desc, len(batch), what)
        run_requests(requests, runner, parallel, chunk, progress, desc, on_chunk=keep(batch),
                     stop=stop)

    run(first, f"{sum(map(len, prefixes.values()))} more cut from their longer end-to-end "
               f"twins, {sum(map(len, waiting.values()))} split-large ones wait for their "
               f"open-loop twins")
    followed, second = [], []
    for twin_key, splits in waiting.items():
        twin = kept.get(twin_key) or got[twin_key]
        for job in splits:
            if twins.split_follows(twin):
                followed.append({**twin, "variant": job.variant.name, "digest": job.digest})
            else:
                second.append(job)
    got.update((_row_key(r), r) for r in followed)
    if store is not None:
        store.append(followed)
    run(second, f"the split-large ones whose open-loop twin had a stage beyond pi/2 "
                f"({len(followed)} others are their twins' episodes)")
    rows = list(got.values())
    rows += [{**kept[j.key], "variant": j.variant.name} for j in jobs if j.key in kept]
    return sorted(rows, key=lambda r: (r["variant"], r["case_id"]))


def _row_key(row: dict[str, Any]) -> tuple[str, str]:
    return row["variant"], row["case_id"]


def _pair_twins(jobs: list[Job], todo: list[Job]
                ) -> tuple[list[Job], dict[tuple[str, str], list[Job]],
                           dict[tuple[str, str], list[Job]]]:
    """(to run first, long job key -> short jobs cut from it, open-loop job key -> the
    split-large jobs that wait for it): ``twins``' pairs among the jobs still to run.

    A short end-to-end job is cut only from a twin that runs now (a journal's row keeps no
    trajectory); a split job waits for an open twin whether that one runs now or is done.
    """
    by_request = {(j.case.case_id, repr(j.request)): j for j in jobs}
    waiting: dict[tuple[str, str], list[Job]] = {}
    first = []
    for job in todo:
        open_request = twins.split_twin(job.request)
        twin = (by_request.get((job.case.case_id, repr(open_request)))
                if open_request is not None else None)
        if twin is not None:
            waiting.setdefault(twin.key, []).append(job)
        else:
            first.append(job)
    groups: dict[tuple[str, str], list[Job]] = {}
    for job in first:
        group = twins.prefix_group(job.request)
        if group is not None:
            groups.setdefault((job.case.case_id, group), []).append(job)
    prefixes: dict[tuple[str, str], list[Job]] = {}
    for same in groups.values():
        longest, *shorter = sorted(same, key=lambda j: -j.request.total_budget)
        if shorter:
            prefixes[longest.key] = shorter
    cut = {j.key for short in prefixes.values() for j in short}
    return [j for j in first if j.key not in cut], prefixes, waiting


def cell(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Episodes, success rate (None without episodes), its 95% interval, and drops of some
    per-case rows; also the paper's read-out where the rows carry it (``trainer.readout``)."""
    n = len(rows)
    wins = sum(bool(r["success"]) for r in rows)
    paper = [r.get("paper_success") for r in rows]
    return {"episodes": n,
            "success": wins / n if n else None,
            "interval": list(wilson(wins, n)) if n else None,
            "paper_success": (sum(map(bool, paper)) / n) if n and None not in paper else None,
            "dropped": sum(r["dropped"] for r in rows)}


def summarize(rows: list[dict[str, Any]], variants: list[Variant], steps_per_stage: int,
              models: dict[str, dict[str, Any]] | None = None
              ) -> dict[str, list[dict[str, Any]]]:
    """Per suite, one table row per (variant, sequence) with success, episodes and drops by n.

    With ``models`` (``available_models``), a row also says what the models its episodes
    ran cost to train together (``lineage.spent_env_steps``): the issues bound the
    budget, and a row that ran ``rotate-x`` in no episode did not spend its steps.
    """
    tables: dict[str, list[dict[str, Any]]] = {}
    e2e = [(v, "end-to-end") for v in variants if v.policy != CHAINED]
    chained = [(v, seq) for seq in PROPER for v in variants if v.policy == CHAINED]
    for suite in ("xyz", "parallel"):
        out = []
        for variant, seq in e2e + chained:
            mine = [r for r in rows if r["suite"] == suite and r["variant"] == variant.name
                    and (seq == "end-to-end" or r["sequence"] == seq)]
            if not mine:
                continue
            cells = {str(n): cell([r for r in mine if r["n_rotations"] == n]) for n in (1, 2, 3)}
            used = sorted({name for r in mine for name in r["models"]})
            out.append({"label": variant.label(seq, steps_per_stage), "variant": variant.name,
                        "sequence": seq, "cells": cells, "paper": list(PAPER[suite][seq]),
                        "models_used": used, "budget_env_steps":
                            None if models is None else spent_env_steps(models, used)})
        if out:
            tables[suite] = out
    return tables


def pct(x: float | None) -> str:
    """A success rate as the tables print it (here and in the README's, ``readme_tables``)."""
    return "-" if x is None else f"{100 * x:.1f}%"


def interval_text(interval: list[float] | None) -> str:
    """A cell's 95% interval as the tables print it, after its rate: " [97.1, 98.4]"."""
    return "" if not interval else f" [{100 * interval[0]:.1f}, {100 * interval[1]:.1f}]"


def millions(steps: int | None) -> str:
    """Env steps as the tables' "trained" column prints them."""
    return "-" if steps is None else f"{steps / 1e6:.2f}M"


def markdown(tables: dict[str, list[dict[str, Any]]], meta: dict[str, Any],
             loss_entries: list[dict[str, Any]] | None = None) -> str:
    """Tables II and III (ours / paper's), then where the chain loses (``losses``)."""
    lines = ["# Paper tables, measured", ""]
    lines.append(f"Test set `{meta['testset']}` ({meta['cases']} cases"
                 + (f", first {meta['limit']} per cell" if meta["limit"] else "") + "), "
                 f"{meta['steps_per_stage']} steps per stage; success = "
                 f"{meta.get('readout', 'theta < 0.1 rad at the end of the last stage')}: "
                 "within 0.1 rad of the target, not dropped, held for the episode's last "
                 f"{HOLD_STEPS} steps (`trainer.readout`). Cells: ours [95% interval] / "
                 "paper; the paper's own read-out (the angle alone at the last step) in the "
                 "last column, labelled.")
    if meta.get("command"):
        lines += ["", f"Reproduce: `{meta['command']}`"]
    if meta.get("cases_in"):
        lines += ["", "Every episode here is one of its parts': their per-case files "
                      f"({', '.join(f'`{d}`' for d in meta['cases_in'])}) hold the rows, "
                      "not copied here."]
    if meta.get("partial"):
        lines += ["", f"**Partial: {meta['episodes']} of {meta['partial']['jobs']} episodes**; "
                      "the run was stopped, and the same command runs the rest (its episodes "
                      "are reused from this directory's cases file)."]

    def trained(m: dict[str, Any]) -> str:
        steps = m.get("env_steps")
        return f" ({steps / 1e6:.2f}M env steps)" if isinstance(steps, int) else ""

    lines += ["", "Models: " + ", ".join(f"{name} `{m['sha256'][:12]}`{trained(m)}"
                                         for name, m in sorted(meta["models"].items())) + "."]
    if meta.get("platform"):
        cpu = meta["platform"]
        lines += ["", f"Measured on {cpu['vendor']} {cpu['machine']} ({cpu['simd']}): another kind "
                      "of CPU reproduces the rates, not every episode (``journal.cpu_platform``)."]
    untrained = sorted(n for n, m in meta["models"].items() if m.get("untrained"))
    if untrained:
        lines += ["", f"**Untrained models: {', '.join(untrained)}** (a smoke run, not results)."]
    for note in meta["notes"]:
        lines += ["", f"Note: {note}."]
    for suite, rows in tables.items():
        lines += ["", f"## {TABLE_TITLE[suite]}", "",
                  "| Method | 1 rotation | 2 rotations | 3 rotations | episodes | drops "
                  "| trained | paper's read-out 1 / 2 / 3 |", "|---|---|---|---|---|---|---|---|"]
        for row in rows:
            cells = [f"{pct(row['cells'][str(n)]['success'])}"
                     f"{interval_text(row['cells'][str(n)].get('interval'))}"
                     f" / {row['paper'][n - 1]:.2f}%" for n in (1, 2, 3)]
            paper_readout = " / ".join(pct(row["cells"][str(n)].get("paper_success"))
                                       for n in (1, 2, 3))
            eps = sum(c["episodes"] for c in row["cells"].values())
            drops = sum(c["dropped"] for c in row["cells"].values())
            jobs = row.get("jobs", eps)  # a stopped run's row says how far it got
            shown = f"{eps}" if eps == jobs else f"{eps} of {jobs}"
            lines.append(f"| {row['label']} | {' | '.join(cells)} | {shown} | {drops} "
                         f"| {millions(row.get('budget_env_steps'))} | {paper_readout} |")
    lines += ["", "Trained: the env steps the models a row's episodes ran were trained, a shared "
              "ancestor once (a fine-tuned variant holds its parent's steps; "
              "``lineage.spent_env_steps``). The paper's chain: 10M (4M + 4M + 2M)."]
    lines += ["", "Paper notes: its z-y-z 2-rotation 88.89% (Table II) is with the large-rotation "
              "split (67.05% without); the paper does not state the end-to-end step budget, "
              "so its number stands beside both of ours."]
    section = losses.markdown(loss_entries or [], TABLE_TITLE)
    return "\n".join([*lines, *([""] if section else []), *section, ""])


def plot(tables: dict[str, list[dict[str, Any]]], path: Path) -> None:
    """Grouped bars: one group per table row, one bar per rotation count; paper as markers."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    widest = max(len(rows) for rows in tables.values())
    fig, axes = plt.subplots(len(tables), 1, figsize=(max(8.0, 3 + 0.45 * widest),
                                                      4.5 * len(tables)), squeeze=False)
    width = 0.27
    for ax, (suite, rows) in zip(axes[:, 0], tables.items(), strict=True):
        for n in (1, 2, 3):
            xs = [i + (n - 2) * width for i in range(len(rows))]
            ours = [100 * (r["cells"][str(n)]["success"] or 0.0) for r in rows]
            ax.bar(xs, ours, width, label=f"{n} rotation{'s' if n > 1 else ''} (ours)",
                   color=f"C{n - 1}")
            ax.scatter(xs, [r["paper"][n - 1] for r in rows], marker="_", s=200, color="k",
                       zorder=3, label="paper" if n == 1 else None)
        ax.set_xticks(range(len(rows)))
        ax.set_xticklabels([r["label"] for r in rows], rotation=25, ha="right", fontsize=8)
        ax.set_ylim(0, 100)
        ax.set_ylabel("success (%)")
        ax.set_title(TABLE_TITLE[suite])
        ax.legend(fontsize=8, ncol=4)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def run_paper_tables(models: dict[str, dict[str, Any]], runner: Runner, out_dir: str | Path, *,
                     parallel: int = 1, testset: str | Path | None = None,
                     limit: int | None = None, variants: list[Variant] | None = None,
                     sequences: Sequence[str] = PROPER, suites: Sequence[str] = SUITES,
                     steps_per_stage: int = 100, chunk: int = DEFAULT_CHUNK,
                     progress: bool = True, extra_meta: dict[str, Any] | None = None,
                     resume: bool = True, reuse: Sequence[str | Path] = (),
                     stop: Callable[[], bool] | None = None) -> dict[str, Any]:
    """Plan, evaluate through ``runner``, write the three outputs; returns the JSON document.

    ``models`` is name -> {task, sha256} of what the runner can run (from the
    manifests here, or from a server's model list for a remote runner). Finished
    episodes go to ``JOURNAL`` in ``out_dir`` as they come; with ``resume`` the ones
    already there (or in the previous ``CASES`` file) with the same digest are
    not run again (``trainer.evaluation.journal``); without it the journal starts over.
    ``reuse``: other output directories whose ``CASES`` files count as done too, so an
    evaluation too long for one sitting runs as parts (a sequence each, say), each part's
    file committed, and a last run over all of them assembles the whole table, running
    nothing its parts ran; when every row is a part's, it writes no cases file of its own
    (``meta["cases_in"]`` names the parts'), so the repository holds each row once.
    ``stop`` (``trainer.stopping.StopRequest``: SIGTERM) ends the run once the episodes in
    flight are kept; the outputs then hold what ran, marked ``partial`` (``meta``), and the
    cases file carries it to the next run on any machine.
    """
    if reuse and not resume:
        raise ValueError("--reuse reuses episodes, --fresh runs them all again: not both")
    missing = [str(d) for d in reuse if not (Path(d) / CASES).is_file()]
    if missing:
        raise ValueError(f"--reuse takes directories holding a {CASES}: {', '.join(missing)}")
    variants = variants or choose_variants()
    path = testset_path(testset)
    cases = [c for c in load_testset(path, limit)
             if c.sequence in sequences and c.suite in suites]
    jobs, notes = build_jobs(cases, variants, models, steps_per_stage)
    for note in notes:
        log.warning(note)
    out = Path(out_dir)
    parts = [row for d in map(Path, reuse) for row in journal.read_rows(d / CASES)]
    previous = journal.read_rows(out / CASES) + parts
    store, done = journal.Journal.open(out / JOURNAL, resume, previous if resume else ())
    t0 = time.monotonic()
    partial = None
    try:
        rows = run_jobs(jobs, runner, parallel, chunk, progress, store=store, done=done,
                        stop=stop)
    except Stopped:  # keep what ran, as a table of it and a cases file the next run reuses
        have = store.load(previous)
        rows = sorted(({**have[j.digest], "variant": j.variant.name} for j in jobs
                       if j.digest in have), key=lambda r: (r["variant"], r["case_id"]))
        partial = {"jobs": len(jobs)}
    # a run that only assembles its parts points at their files instead of copying them
    in_parts = {r["digest"] for r in parts if "digest" in r}
    assembled = bool(reuse) and partial is None and all(j.digest in in_parts for j in jobs)
    tables = summarize(rows, variants, steps_per_stage, models)
    if partial:
        for suite, table in tables.items():
            for row in table:
                row["jobs"] = sum(j.case.suite == suite and j.variant.name == row["variant"]
                                  and row["sequence"] in ("end-to-end", j.case.sequence)
                                  for j in jobs)
    loss_entries = losses.breakdown(rows, [v.name for v in variants if v.policy == CHAINED])
    meta = {"testset": path.name, "testset_sha256": sha256_file(path), "cases": len(cases),
            "limit": limit, "sequences": list(sequences), "suites": list(suites),
            "steps_per_stage": steps_per_stage, "readout": READOUT,
            "variants": [v.name for v in variants], "models": models, "notes": notes,
            "episodes": len(rows), "env_steps": sum(r["steps"] for r in rows),
            "reused": sum(j.digest in done for j in jobs),
            "episode_code": journal.episode_code_digest(),
            "platform": journal.cpu_platform(),
            "wall_s": round(time.monotonic() - t0, 1), "partial": partial,
            "cases_in": [str(d) for d in reuse] if assembled else None, **(extra_meta or {})}
    doc = {"meta": meta, "tables": tables, "losses": loss_entries, "cases": rows}
    if meta["reused"] == len(jobs) and _outputs_hold(out, doc, assembled):
        log.info("%s already holds these %d episodes' tables: left as they are", out, len(rows))
        meta["unchanged"] = True
        return doc
    out.mkdir(parents=True, exist_ok=True)
    summary = {k: v for k, v in doc.items() if k != "cases"}
    (out / "paper_tables.json").write_text(json.dumps(summary, indent=1) + "\n")
    if assembled:
        (out / CASES).unlink(missing_ok=True)
    else:
        journal.write_rows(out / CASES, rows)
    (out / "paper_tables.md").write_text(markdown(tables, meta, loss_entries))
    if tables:
        plot(tables, out / "paper_tables.png")
    return doc


def _outputs_hold(out: Path, doc: dict[str, Any], assembled: bool) -> bool:
    """Whether ``out``'s written outputs are already what ``doc`` would write, but for the
    run's own details (its command line, wall time, reuse count).

    Re-reading a finished part (``make full-tables`` passes every part again) then leaves
    its committed files alone instead of dirtying them with a new command line.
    """
    try:
        old = json.loads((out / "paper_tables.json").read_text())
    except (OSError, ValueError):
        return False
    new = json.loads(json.dumps({k: v for k, v in doc.items() if k != "cases"}))
    same = ("testset_sha256", "cases", "limit", "sequences", "suites", "steps_per_stage",
            "variants", "models", "episode_code", "partial", "cases_in")
    # files written before --suite existed ran both tables
    was = {"suites": list(SUITES), **old.get("meta", {})}
    if (old.get("tables") != new["tables"] or old.get("losses") != new["losses"]
            or any(was.get(k) != new["meta"][k] for k in same)
            or not (out / "paper_tables.md").is_file()):
        return False
    if assembled:
        return not (out / CASES).exists()
    own = journal.read_rows(out / CASES) if (out / CASES).is_file() else []
    return sorted(r.get("digest", "") for r in own) == sorted(r.get("digest", "")
                                                              for r in doc["cases"])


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


def cmd_paper_tables(args: argparse.Namespace, runner_factory: Callable[..., Any] | None = None
                     ) -> int:
    """The CLI entry; ``runner_factory`` (same signature as ``make_runner``) swaps the backend."""
    check_run_args(args)
    sequences = parse_sequences(args.sequences)
    variants = variants_from_args(args)
    factory = runner_factory or make_runner
    chosen = only_models(args.models, args.only)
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
                              description=__doc__.split("\n\n")[0])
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
    p.add_argument("--suite", choices=("both", *SUITES), default="both",
                   help="one table's cases only (xyz: Table II, parallel: Table III); a later "
                        "run with both reuses them (--reuse)")
    add_run_arguments(p)
    p.set_defaults(func=cmd_paper_tables)
    return p
