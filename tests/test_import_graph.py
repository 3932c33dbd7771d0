"""The import graph of ``trainer/`` and ``service/``: no cycles, and the service on top.

Every import is read from the syntax tree, those inside functions and under
``TYPE_CHECKING`` included (a lazy import still ties the two modules together, it only
hides the knot until a call), so nothing is imported to draw the graph. Two levels:

- modules: no module reaches itself through imports;
- rooms: a subpackage (``trainer.her``, ``service.routers``) or a module directly in a
  top package (``trainer.policy``, ``service.app``) is one room, and the rooms form no
  cycle either, so a layer (``trainer.hand`` below ``trainer.her`` below ``trainer.chain``)
  never reaches back up;

and ``trainer`` never imports ``service`` (the service is built on the trainer).
"""

from __future__ import annotations

import ast
from collections.abc import Collection, Iterator
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("trainer", "service")


def module_files(root: Path) -> dict[str, Path]:
    """Dotted name -> file, for every module of the packages (``__init__`` as the package)."""
    out = {}
    for package in PACKAGES:
        for path in sorted((root / package).rglob("*.py")):
            parts = list(path.relative_to(root).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            out[".".join(parts)] = path
    return out


def imported_modules(path: Path, module: str, files: Collection[str]
                     ) -> Iterator[tuple[str, int]]:
    """(module of ours, line) for every import in ``path``, at any depth.

    ``import a.b.c`` and ``from a.b import c`` name ``a.b.c`` when that is a module, else
    the nearest package or module above it that is one of ours (``from trainer.policy
    import Policy`` names ``trainer.policy``). The parent packages an import runs on the
    way (``trainer/__init__.py`` for every ``trainer.*``) are not edges: every module
    would otherwise be in a cycle with its package's ``__init__``.
    """
    def ours(name: str) -> str | None:
        parts = name.split(".")
        return next((".".join(parts[:n]) for n in range(len(parts), 0, -1)
                     if ".".join(parts[:n]) in files), None)

    here = module.split(".") if path.name == "__init__.py" else module.split(".")[:-1]
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        names: list[str] = []
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # relative: from .x import y, from .. import z
                up = here[:len(here) - (node.level - 1)]
                base = ".".join([*up, base] if base else up)
            names = [base if alias.name == "*" else f"{base}.{alias.name}"
                     for alias in node.names]
        for name in names:
            target = ours(name)
            if target is not None:
                yield target, node.lineno


def import_graph() -> dict[str, dict[str, int]]:
    """module -> {module of ours it imports: the first line that does}."""
    files = module_files(ROOT)
    graph: dict[str, dict[str, int]] = {m: {} for m in files}
    for module, path in files.items():
        for target, line in imported_modules(path, module, files):
            if target != module:
                graph[module].setdefault(target, line)
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one node, or with a self-loop."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:  # Tarjan; the graphs are a few hundred nodes deep at most
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1 or v in graph.get(v, ()):
                found.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def describe(component: list[str], edges: dict[str, dict[str, str]]) -> str:
    inside = set(component)
    ties = [f"  {a} -> {b} ({edges[a][b]})" for a in component
            for b in sorted(edges.get(a, {})) if b in inside]
    return " <-> ".join(component) + "\n" + "\n".join(ties)


def room(module: str) -> str:
    """A subpackage, or a module directly in a top package, is one room."""
    parts = module.split(".")
    return ".".join(parts[:2])


def test_the_graph_sees_function_level_and_relative_imports():
    graph = import_graph()
    # trainer/__init__.py imports trainer.policy inside a module __getattr__ only
    assert "trainer.policy" in graph["trainer"]
    assert "trainer.her.rollout" in graph["trainer.her.ray_pool"]
    assert len(graph) == len(module_files(ROOT)) > 50


def test_no_module_imports_itself_through_others():
    graph, files = import_graph(), module_files(ROOT)
    where = {m: {t: f"{files[m].relative_to(ROOT)}:{line}" for t, line in out.items()}
             for m, out in graph.items()}
    found = cycles({m: set(out) for m, out in graph.items()})
    assert not found, "import cycles between modules:\n" + "\n".join(
        describe(c, where) for c in found)


def test_no_cycle_between_subpackages():
    graph = import_graph()
    rooms: dict[str, set[str]] = {}
    where: dict[str, dict[str, str]] = {}
    for module, out in graph.items():
        for target, line in out.items():
            a, b = room(module), room(target)
            if a != b:
                rooms.setdefault(a, set()).add(b)
                where.setdefault(a, {}).setdefault(b, f"{module} line {line} imports {target}")
    found = cycles(rooms)
    assert not found, "import cycles between subpackages:\n" + "\n".join(
        describe(c, where) for c in found)


def test_trainer_never_imports_service():
    upward = [f"{m} imports {t} (line {line})" for m, out in import_graph().items()
              if m.split(".")[0] == "trainer"
              for t, line in out.items() if t.split(".")[0] == "service"]
    assert not upward, "the trainer must not depend on the service:\n" + "\n".join(upward)


def test_cycle_finder_finds_a_lazy_cycle():
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert cycles({"a": {"a"}}) == [["a"]]
    assert cycles({"a": {"b"}, "b": set()}) == []
