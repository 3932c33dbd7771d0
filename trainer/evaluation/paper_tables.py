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

This module is the run itself: the jobs (a row family on a case, ``build_jobs``), running
them (``run_jobs``) and writing the outputs (``run_paper_tables``). What it is told and
what it writes live beside it: the row families in ``variants``, the per-case row in
``case_rows``, the tables and their printing in ``table_report``, the command line (shared
with ``budget-curves`` and ``handovers``) in ``paper_args``.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from trainer.chain.planner import TILTED_FALLBACK
from trainer.chain.request import AUTO_TILTED, AWARE_TILTED, CHAINED, EpisodeRequest
from trainer.evaluation import journal, losses, twins
from trainer.evaluation.case_rows import CaseRow, rows_for
from trainer.evaluation.runners import Runner, Stopped, run_requests
from trainer.evaluation.table_report import markdown, plot, summarize
from trainer.evaluation.testset import PROPER, SUITES, Case, load_testset, testset_path
from trainer.evaluation.variants import BY_E2E, SUITE_E2E_TASK, Variant, choose_variants
from trainer.files import sha256_file
from trainer.hand.constants import PRIMITIVE_AXES, is_chain_aware
from trainer.readout import READOUT

log = logging.getLogger(__name__)

DEFAULT_CHUNK = 32
"""Episodes per runner call: stepped side by side, one batched actor call per step."""
CASES = "paper_tables.cases.jsonl.gz"
"""Every per-case row of the last run (committed: it also resumes the next run)."""
JOURNAL = "paper_tables.journal.jsonl"
"""Finished episodes, appended as they come (``journal``); not committed."""


@dataclass(frozen=True)
class Job:
    """One episode to run: a row family on a test-set case, as its request and digest."""

    variant: Variant
    case: Case
    request: EpisodeRequest
    digest: str = ""
    """What decides the episode, hashed (``journal.job_digest``): equal digests, equal rows."""

    @property
    def key(self) -> tuple[str, str]:
        """(variant, case_id), as its row's ``CaseRow.key``."""
        return self.variant.name, self.case.case_id

    def row(self, record: dict[str, Any]) -> CaseRow:
        """The per-case row of this job's episode record (``CaseRow.from_record``)."""
        return CaseRow.from_record(record, variant=self.variant.name, case=self.case,
                                   digest=self.digest)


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


def run_jobs(jobs: list[Job], runner: Runner, parallel: int = 1, chunk: int = DEFAULT_CHUNK,
             progress: bool = True, desc: str = "paper-tables",
             store: journal.Journal | None = None,
             done: Mapping[str, CaseRow] | None = None,
             stop: Callable[[], bool] | None = None) -> list[CaseRow]:
    """Run every job through ``runner``, ``parallel`` chunks at a time; rows sorted by key.

    A job whose digest is in ``done`` (digest -> row: ``case_rows.rows_for``) is not run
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
    got: dict[tuple[str, str], CaseRow] = {}

    def keep(batch: list[Job]) -> Callable[[int, list[dict[str, Any]]], None]:
        def on_chunk(start: int, records: list[dict[str, Any]]) -> None:
            new: list[CaseRow] = []
            for job, record in zip(batch[start:], records, strict=False):
                new.append(job.row(record))
                new += [short.row(twins.cut(record, short.request.total_budget))
                        for short in prefixes.get(job.key, ())]
            got.update((r.key, r) for r in new)
            if store is not None:
                store.append([r.to_json() for r in new])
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
    followed: list[CaseRow] = []
    second: list[Job] = []
    for twin_key, splits in waiting.items():
        twin = kept.get(twin_key) or got[twin_key]
        for job in splits:
            if twins.split_follows(twin.to_json()):
                followed.append(replace(twin, variant=job.variant.name, digest=job.digest))
            else:
                second.append(job)
    got.update((r.key, r) for r in followed)
    if store is not None:
        store.append([r.to_json() for r in followed])
    run(second, f"the split-large ones whose open-loop twin had a stage beyond pi/2 "
                f"({len(followed)} others are their twins' episodes)")
    rows = list(got.values())
    rows += [replace(kept[j.key], variant=j.variant.name) for j in jobs if j.key in kept]
    return sorted(rows, key=lambda r: r.key)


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
    store, found = journal.Journal.open(out / JOURNAL, resume, previous if resume else ())
    done = rows_for(found, (j.digest for j in jobs))
    t0 = time.monotonic()
    partial = None
    try:
        rows = run_jobs(jobs, runner, parallel, chunk, progress, store=store, done=done,
                        stop=stop)
    except Stopped:  # keep what ran, as a table of it and a cases file the next run reuses
        have = rows_for(store.load(previous), (j.digest for j in jobs))
        rows = sorted((replace(have[j.digest], variant=j.variant.name) for j in jobs
                       if j.digest in have), key=lambda r: r.key)
        partial = {"jobs": len(jobs)}
    # a run that only assembles its parts points at their files instead of copying them
    in_parts = {r["digest"] for r in parts if "digest" in r}
    assembled = bool(reuse) and partial is None and all(j.digest in in_parts for j in jobs)
    tables = summarize(rows, variants, steps_per_stage, models)
    written = [r.to_json() for r in rows]  # as the files hold them
    if partial:
        for suite, table in tables.items():
            for row in table:
                row["jobs"] = sum(j.case.suite == suite and j.variant.name == row["variant"]
                                  and row["sequence"] in ("end-to-end", j.case.sequence)
                                  for j in jobs)
    loss_entries = losses.breakdown(written, [v.name for v in variants if v.policy == CHAINED])
    meta = {"testset": path.name, "testset_sha256": sha256_file(path), "cases": len(cases),
            "limit": limit, "sequences": list(sequences), "suites": list(suites),
            "steps_per_stage": steps_per_stage, "readout": READOUT,
            "variants": [v.name for v in variants], "models": models, "notes": notes,
            "episodes": len(rows), "env_steps": sum(r.steps for r in rows),
            "reused": sum(j.digest in done for j in jobs),
            "episode_code": journal.episode_code_digest(),
            "platform": journal.cpu_platform(),
            "wall_s": round(time.monotonic() - t0, 1), "partial": partial,
            "cases_in": [str(d) for d in reuse] if assembled else None, **(extra_meta or {})}
    doc = {"meta": meta, "tables": tables, "losses": loss_entries, "cases": written}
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
        journal.write_rows(out / CASES, written)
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
