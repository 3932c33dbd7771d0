"""Per-case rows of an evaluation, kept as they finish, so a stopped evaluation resumes.

The full test set is tens of millions of env steps: days on two cores, spread over
sessions that end. So every finished chunk's rows go to a JSON-lines *journal* beside
the outputs, and a later run reuses each row whose *digest* matches one of its jobs and
runs only the rest. A run killed halfway loses at most the chunks in flight, and a
larger ``--limit`` reuses the smaller one's cases (the first N of every cell).

A row is reused only when nothing that decides its episode changed. Its digest covers:

- the request (rotation, seed, sequence, mode, split, budgets) and the case id;
- the sha256 of every model the executor could choose from (a chained plan picks among
  all loaded primitives, so a new or retrained one re-runs every chained row; an
  end-to-end row depends on its one model), with its stage table's digest and, for a
  "auto" ``converge`` row, the sequence table's;
- the code of every ``trainer`` module the episode path imports (found by reading
  their imports, so an edit to the planner re-runs rows, an edit to the learner does not),
  as its syntax tree without docstrings (``code_form``: rewording or re-wrapping keeps rows);
- the pinned versions (mujoco, torch, ...), since trajectories differ between them;
- the CPU's arithmetic (``cpu_platform``): the same episode, code and models on an AVX-512
  Intel machine and an AVX2 AMD one parted after three stages of a z-y-z case (rounding
  in the policy's products, grown through the contacts), so rows are reused on their own
  kind of CPU only. Tables are alike across kinds in distribution, not row for row.

Rows also carry their digest into the committed per-case file (``write_rows``), which a
run reads like a journal, so a finished evaluation resumes on a machine that never had
the journal.
"""

from __future__ import annotations

import ast
import functools
import gzip
import hashlib
import importlib.util
import json
import logging
import os
import sys
from collections.abc import Iterable, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from trainer.files import cpuinfo_field, versions

log = logging.getLogger(__name__)

EPISODE_ENTRY_MODULES = ("trainer.chain.driver", "trainer.chain.executor", "trainer.policy")
"""What a runner imports to run an episode; their ``trainer`` imports are followed."""


def _module_path(name: str) -> Path | None:
    try:
        spec = importlib.util.find_spec(name)
    except (ModuleNotFoundError, ValueError):  # ``from m import f``: f is no module
        return None
    return Path(spec.origin) if spec is not None and spec.origin else None


def _trainer_imports(path: Path, module: str) -> set[str]:
    """The ``trainer.*`` modules a source file imports, anywhere in it (lazy ones too)."""
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")
                base = ".".join(parts[:len(parts) - node.level + 1] + ([base] if base else []))
            # ``from a import b`` may name a submodule b: keep it when it is one
            names = [base] + [f"{base}.{a.name}" for a in node.names]
        else:
            continue
        out.update(n for n in names if n == "trainer" or n.startswith("trainer."))
    return out


def episode_modules(entries: Sequence[str] = EPISODE_ENTRY_MODULES) -> dict[str, Path]:
    """Module name -> source of everything the episode path imports from ``trainer``.

    Packages count too: importing ``trainer.chain.driver`` runs ``trainer/__init__.py``.
    """
    found: dict[str, Path] = {}
    todo = list(entries)
    while todo:
        name = todo.pop()
        if name in found:
            continue
        path = _module_path(name)
        if path is None or path.suffix != ".py":
            continue
        found[name] = path
        parents = {name.rsplit(".", k)[0] for k in range(1, name.count(".") + 1)}
        todo.extend((_trainer_imports(path, name) | parents) - found.keys())
    return dict(sorted(found.items()))


@functools.cache
def cpu_platform() -> dict[str, str]:
    """The machine's arithmetic: architecture, CPU vendor, and the SIMD level torch's
    kernels dispatch to (``AVX2``, ``AVX512``...)."""
    import platform

    import torch

    return {"machine": platform.machine(), "vendor": cpuinfo_field("vendor_id") or "unknown",
            "simd": torch.backends.cpu.get_cpu_capability()}


class _NoDocstrings(ast.NodeTransformer):
    """Drops every statement that is a bare string: docstrings, attribute docstrings."""

    def visit_Expr(self, node: ast.Expr) -> ast.Expr | None:
        is_text = isinstance(node.value, ast.Constant) and isinstance(node.value.value, str)
        return None if is_text else node


def code_form(source: str) -> str:
    """A module's code without what cannot change an episode: its syntax tree with the
    bare strings (docstrings) taken out; comments, blank lines and line breaks are not
    in the tree.

    So a reworded docstring or a re-wrapped line keeps every journal row; anything that
    parses differently (a renamed function, a changed constant) re-runs them.
    """
    return ast.dump(_NoDocstrings().visit(ast.parse(source)), annotate_fields=False)


@functools.cache
def episode_code_digest() -> str:
    """sha256 over the episode path's code (module names and ``code_form``), the Python
    version whose syntax trees those are, the pinned versions and the CPU platform."""
    h = hashlib.sha256()
    h.update(f"python {sys.version_info[0]}.{sys.version_info[1]}".encode())
    for name, path in episode_modules().items():
        h.update(name.encode() + b"\0" + code_form(path.read_text()).encode() + b"\0")
    h.update(json.dumps(versions(), sort_keys=True).encode())
    h.update(json.dumps(cpu_platform(), sort_keys=True).encode())
    return h.hexdigest()


def _plain(value: Any) -> Any:
    """JSON-ready and exact: arrays and tuples to lists, numpy scalars to Python ones."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, tuple | list):
        return [_plain(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


def job_digest(request: Any, case_id: str, model_hashes: Iterable[str]) -> str:
    """What decides one evaluation episode, hashed (see the module docstring). A model's
    ``+sequences:`` part (``runners.available_models``) counts only for a request whose
    first plan the sequence table can rank (``sequence_table.ranks_first_plan``): a fixed
    sequence's episode is the same with or without one."""
    from trainer.chain.sequence_table import SEQUENCES_KEY, ranks_first_plan

    hashes = [str(h) for h in model_hashes]
    if not ranks_first_plan(request):
        hashes = [h.split(SEQUENCES_KEY)[0] for h in hashes]
    body = {"request": _plain(asdict(request)), "case": case_id,
            "models": sorted(hashes), "code": episode_code_digest()}
    return hashlib.sha256(json.dumps(body, sort_keys=True).encode()).hexdigest()


class Journal:
    """An append-only JSON-lines file of finished rows, each with its ``digest``.

    ``path=None`` keeps nothing: for a caller that must not touch the disk.
    """

    def __init__(self, path: str | Path | None) -> None:
        self.path = Path(path) if path is not None else None

    @classmethod
    def open(cls, path: str | Path, resume: bool,
             extra: Iterable[dict[str, Any]] = ()) -> tuple[Journal, dict[str, dict[str, Any]]]:
        """The journal at ``path`` and the rows a run may reuse (none, and the file
        removed, without ``resume``)."""
        store = cls(path)
        if not resume:
            Path(path).unlink(missing_ok=True)
            return store, {}
        return store, store.load(extra)

    def load(self, extra: Iterable[dict[str, Any]] = ()) -> dict[str, dict[str, Any]]:
        """digest -> row, from the journal and ``extra`` rows (a previous output's).

        A line that does not parse (the tail of a run killed mid-write) is skipped with
        a warning; the rest stand.
        """
        rows = {r["digest"]: r for r in extra if "digest" in r}
        if self.path is None or not self.path.exists():
            return rows
        bad = 0
        with self.path.open() as f:
            for line in f:
                try:
                    row = json.loads(line)
                    rows[row["digest"]] = row
                except (json.JSONDecodeError, KeyError, TypeError):
                    bad += 1
        if bad:
            log.warning("%s: skipped %d unreadable line(s)", self.path, bad)
        return rows

    def append(self, rows: Sequence[dict[str, Any]]) -> None:
        """Add rows and flush them to disk before returning: a kill after this loses none."""
        if self.path is None or not rows:
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with self.path.open("a") as f:
            for row in rows:
                f.write(json.dumps(row, separators=(",", ":")) + "\n")
            f.flush()
            os.fsync(f.fileno())


def write_rows(path: str | Path, rows: Sequence[dict[str, Any]]) -> None:
    """Rows as gzipped JSON lines, byte-identical for identical rows (no timestamp)."""
    p = Path(path)
    tmp = p.with_name(p.name + ".tmp")
    with tmp.open("wb") as raw, gzip.GzipFile(filename="", mode="wb", fileobj=raw,
                                              mtime=0) as f:
        for row in rows:
            f.write((json.dumps(row, separators=(",", ":")) + "\n").encode())
    tmp.replace(p)


def read_rows(path: str | Path) -> list[dict[str, Any]]:
    """The rows of a ``write_rows`` file; none if it is absent or unreadable (with a warning)."""
    p = Path(path)
    if not p.exists():
        return []
    try:
        with gzip.open(p, "rt") as f:
            rows = [json.loads(line) for line in f]
    except (OSError, EOFError, json.JSONDecodeError):
        log.warning("%s does not read; its rows are not reused", p)
        return []
    return [r for r in rows if isinstance(r, dict)]
