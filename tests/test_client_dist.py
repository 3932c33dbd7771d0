"""The light client as its own distribution (``client/``, ``davenport-client``).

What it declares (httpx alone), what its wheel holds (the client's package alone, the same
file ``service.client`` re-exports), and that it installs and drives a real server in a
fresh venv that holds nothing but it and httpx's own dependencies: no torch, MuJoCo or
numpy can even be found there. All offline: the wheel is built here without an index or
build isolation, and httpx's dependencies are copied from this venv, file by file from
their installed records, so ``pip check`` in the fresh venv judges the declared
dependencies against exactly what is there.
"""

from __future__ import annotations

import ast
import email.parser
import importlib.metadata
import json
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

ROOT = Path(__file__).resolve().parent.parent
CLIENT = ROOT / "client"
PACKAGE = "davenport_client"
HEAVY = ("torch", "mujoco", "numpy", "scipy", "gymnasium", "gymnasium_robotics", "fastapi",
         "trainer", "service")
"""Modules the client must not load (nor, in its own venv, be able to find)."""
HEAVY_DISTS = {"torch", "mujoco", "numpy", "scipy", "gymnasium", "gymnasium-robotics",
               "fastapi", "pydantic", "davenport-hrl"}


def run(*cmd: str | Path, **kw) -> subprocess.CompletedProcess[str]:
    return subprocess.run([str(c) for c in cmd], capture_output=True, text=True, timeout=300,
                          **kw)


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    """``pip wheel`` of a copy of client/ (a build in place would leave build/ in it)."""
    tmp = tmp_path_factory.mktemp("client-dist")
    src = tmp / "src"
    shutil.copytree(CLIENT, src, ignore=shutil.ignore_patterns(
        "__pycache__", "build", "dist", "*.egg-info"))
    out = run(sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "--no-index",
              "--no-build-isolation", src, "-w", tmp / "wheels")
    assert out.returncode == 0, out.stdout + out.stderr
    (built,) = (tmp / "wheels").glob(f"{PACKAGE}-*.whl")
    return built


def test_service_client_is_a_re_export_not_a_copy():
    tree = ast.parse((ROOT / "service" / "client.py").read_text())
    body = [n for n in tree.body if not (isinstance(n, ast.Expr)
                                         and isinstance(n.value, ast.Constant))]
    assert body and all(isinstance(n, ast.ImportFrom) and n.module == PACKAGE for n in body)
    import davenport_client
    import service.client

    assert service.client.Client is davenport_client.Client
    assert service.client.__all__ == davenport_client.__all__
    assert all(hasattr(service.client, name) for name in davenport_client.__all__)


def test_importing_the_client_loads_no_numerics():
    """``-I``: neither the checkout nor PYTHONPATH on the path, only what is installed."""
    code = (f"import sys, {PACKAGE}; print(sorted(m for m in {HEAVY!r} if m in sys.modules))")
    out = run(sys.executable, "-I", "-c", code, cwd=ROOT.parent)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]", out.stdout


@pytest.mark.slow
def test_the_wheel_declares_httpx_alone_and_holds_only_the_client(wheel):
    with zipfile.ZipFile(wheel) as z:
        names = z.namelist()
        (metadata,) = [n for n in names if n.endswith(".dist-info/METADATA")]
        meta = email.parser.Parser().parsestr(z.read(metadata).decode())
        code = z.read(f"{PACKAGE}/__init__.py")
    assert meta["Name"] == "davenport-client"
    requires = [Requirement(r) for r in meta.get_all("Requires-Dist") or []]
    assert [canonicalize_name(r.name) for r in requires] == ["httpx"], requires
    assert {n.split("/")[0] for n in names} == {PACKAGE, metadata.split("/")[0]}
    assert sorted(n for n in names if not n.startswith(metadata.split("/")[0])) == [
        f"{PACKAGE}/__init__.py", f"{PACKAGE}/py.typed"]
    assert code == (CLIENT / PACKAGE / "__init__.py").read_bytes()  # the one copy of the code


def dependency_closure(names: list[str]) -> dict[str, importlib.metadata.Distribution]:
    """Every distribution ``names`` need, transitively, as installed in this venv."""
    found: dict[str, importlib.metadata.Distribution] = {}
    todo = list(names)
    while todo:
        name = canonicalize_name(todo.pop())
        if name in found:
            continue
        found[name] = dist = importlib.metadata.distribution(name)
        for text in dist.requires or []:
            req = Requirement(text)
            if req.marker is None or req.marker.evaluate({"extra": ""}):
                todo.append(req.name)
    return found


def copy_distribution(dist: importlib.metadata.Distribution, site: Path) -> None:
    """An installed distribution's files (its RECORD's), into another venv's site-packages."""
    for f in dist.files or []:
        if f.parts[0] == ".." or "__pycache__" in f.parts:  # scripts in bin/, bytecode
            continue
        dest = site / f
        dest.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(Path(str(dist.locate_file(f))), dest)


@pytest.mark.slow
def test_installed_alone_it_drives_a_real_server(wheel, tmp_path):
    from service.testing import serve, write_models

    venv = tmp_path / "venv"
    out = run(sys.executable, "-m", "venv", "--without-pip", venv)
    assert out.returncode == 0, out.stderr
    python = venv / "bin" / "python"
    pip = (sys.executable, "-m", "pip", "--python", python)
    out = run(*pip, "install", "--quiet", "--no-deps", "--no-index", wheel)
    assert out.returncode == 0, out.stdout + out.stderr
    with zipfile.ZipFile(wheel) as z:
        (metadata,) = [n for n in z.namelist() if n.endswith(".dist-info/METADATA")]
        requires = email.parser.Parser().parsestr(z.read(metadata).decode()).get_all(
            "Requires-Dist") or []
    deps = dependency_closure([Requirement(r).name for r in requires])
    assert "httpx" in deps and not HEAVY_DISTS & set(deps), sorted(deps)
    site = Path(run(python, "-I", "-c", "import sysconfig; print(sysconfig.get_paths()"
                                        "['purelib'])").stdout.strip())
    for dist in deps.values():
        copy_distribution(dist, site)
    check = run(*pip, "check")
    assert check.returncode == 0, check.stdout + check.stderr  # what it declares is all there
    listed = json.loads(run(*pip, "list", "--format", "json").stdout)
    assert {canonicalize_name(d["name"]) for d in listed} == {"davenport-client", *deps}

    models = write_models(tmp_path / "models", end_to_end=False)
    script = f"""
import importlib.util, json, sys
from davenport_client import Client, ServiceError, euler
with Client(sys.argv[1]) as c:
    health = c.healthz()
    names = sorted(m["name"] for m in c.models())
    dec = c.decompose(euler("zyz", [0.4, 0.6, -0.3]), sequence="zyz")
    ep = c.episode(rotation=euler("zyz", [0.4, 0.6, -0.3]), budget=3, record="summary")
    try:
        c.episode(rotation=[1.0, 0.0, 0.0, 0.0], policy="rotate-w")
        refused = None
    except ServiceError as exc:
        refused = [exc.status, exc.field]
print(json.dumps({{
    "health": health, "names": names, "n_rotations": dec["n_rotations"],
    "steps": ep["steps"], "refused": refused,
    "loaded": sorted(m for m in {HEAVY!r} if m in sys.modules),
    "findable": sorted(m for m in {HEAVY!r} if importlib.util.find_spec(m) is not None),
    "file": sys.modules["davenport_client"].__file__}}))
"""
    with serve({"MODELS_DIR": str(models)}) as server:
        out = run(python, "-I", "-c", script, server.url, cwd=tmp_path)
        assert out.returncode == 0, out.stdout + out.stderr + server.log()
    got = json.loads(out.stdout)
    assert got["file"].startswith(str(venv))
    assert got["loaded"] == [] and got["findable"] == [], got
    assert got["names"] == ["rotate-x", "rotate-y", "rotate-z"]
    assert got["n_rotations"] == 3 and 1 <= got["steps"] <= 3
    assert got["refused"][0] == 422, got
