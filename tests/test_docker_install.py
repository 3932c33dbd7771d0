"""The Dockerfile's install, performed for real in a fresh virtual environment.

No container engine runs here, so this reads the Dockerfile and does what it
says: stages the files its COPY lines copy (minus .dockerignore), runs its
``pip install`` steps with a new venv's pip (the locked step without its
``--extra-index-url``: the CPU wheel of torch==2.13.0 is on this machine's disk),
checks that exactly the lock was installed,
then starts ``python -m service serve`` from that venv, outside the checkout,
with the image's environment, and runs the image's HEALTHCHECK command.

Slow: a full install, about 70 s here with the wheels on local disk; set
SKIP_DOCKER_INSTALL_TEST=1 to skip it.
"""

from __future__ import annotations

import fnmatch
import os
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import httpx
import pytest

from service.testing import serve

ROOT = Path(__file__).resolve().parent.parent
DOCKERFILE = ROOT / "Dockerfile"

pytestmark = [
    pytest.mark.slow,
    pytest.mark.heavy,
    pytest.mark.skipif(os.environ.get("SKIP_DOCKER_INSTALL_TEST") == "1",
                       reason="SKIP_DOCKER_INSTALL_TEST=1"),
]


def instructions(text: str) -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) with continuation lines joined and comments dropped."""
    out, buf = [], ""
    for raw in text.splitlines():
        line = raw.strip()
        if not buf and (not line or line.startswith("#")):
            continue
        if line.endswith("\\"):
            buf += line[:-1] + " "
            continue
        buf += line
        word, _, rest = buf.partition(" ")
        out.append((word.upper(), rest.strip()))
        buf = ""
    return out


def ignored(rel: str, patterns: list[str]) -> bool:
    return any(fnmatch.fnmatch(rel, p) or fnmatch.fnmatch(rel, p.removeprefix("**/"))
               or fnmatch.fnmatch(Path(rel).name, p.removeprefix("**/")) for p in patterns)


def stage(src: Path, dest: Path, patterns: list[str]) -> None:
    """Copy ``src`` to ``dest`` as ``COPY`` would, skipping .dockerignore'd paths."""
    rel = src.relative_to(ROOT).as_posix()
    if ignored(rel, patterns):
        return
    if src.is_file():
        dest.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(src, dest)
        return
    for child in src.iterdir():
        stage(child, dest / child.name, patterns)


INDEX_FLAGS = ("--index-url", "--extra-index-url")
"""Dropped here: this machine reaches no such index; its pip finds the same files locally."""


def pip_steps(run_args: str) -> list[list[str]]:
    """The ``pip install`` commands of a RUN line, with any ``--(extra-)index-url URL`` removed."""
    steps = []
    for part in run_args.split("&&"):
        words = shlex.split(part)
        if words[:2] != ["pip", "install"]:
            continue
        kept, skip = [], False
        for w in words[2:]:
            if skip:
                skip = False
            elif w in INDEX_FLAGS:
                skip = True
            elif not w.startswith(tuple(f + "=" for f in INDEX_FLAGS)):
                kept.append(w)
        steps.append(kept)
    return steps


def locked(path: Path) -> dict[str, str]:
    """name -> version of every pin in a hashed lock file."""
    pins = {}
    for line in path.read_text().splitlines():
        if line and not line[0].isspace() and not line.startswith("#") and "==" in line:
            name, _, version = line.split(" ", 1)[0].partition("==")
            pins[name.lower().replace("_", "-")] = version
    return pins


def test_dockerfile_install_serves(tmp_path):
    patterns = [p.strip() for p in (ROOT / ".dockerignore").read_text().splitlines()
                if p.strip() and not p.startswith("#")]
    app = tmp_path / "app"
    app.mkdir()
    env_vars: dict[str, str] = {}
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=120)
    python = str(venv / "bin" / "python")
    pip_runs = 0
    for word, args in instructions(DOCKERFILE.read_text()):
        if word == "COPY":
            parts = [p for p in shlex.split(args) if not p.startswith("--")]
            *sources, dest = parts
            for s in sources:
                target = app / dest
                if dest.endswith("/") or len(sources) > 1:
                    target = target / Path(s).name
                stage(ROOT / s, target, patterns)
        elif word == "ENV":
            for item in shlex.split(args):
                key, _, value = item.partition("=")
                env_vars[key] = value
        elif word == "RUN":
            for step in pip_steps(args):
                subprocess.run([python, "-m", "pip", "install", "--quiet", *step], cwd=app,
                               check=True, timeout=900)
                pip_runs += 1
    assert pip_runs == 2, "expected the locked step and the package step"
    check = subprocess.run([python, "-m", "pip", "check"], capture_output=True, text=True)
    assert check.returncode == 0, check.stdout + check.stderr
    freeze = subprocess.run([python, "-m", "pip", "freeze", "--all"], capture_output=True,
                            text=True, check=True).stdout
    installed = {n.lower().replace("_", "-"): v for n, _, v in
                 (line.partition("==") for line in freeze.splitlines() if "==" in line)}
    installed.pop("davenport-hrl", None)
    # exactly the lock: nothing resolved at install time, torch the CPU build
    assert installed == locked(ROOT / "requirements.lock")
    assert installed["torch"] == "2.13.0+cpu"
    assert (app / "models").is_dir() and not list(app.glob("models/*/resume"))

    # Served from the venv, outside the checkout, so only the installed package is importable.
    shutil.rmtree(app / "trainer")
    shutil.rmtree(app / "service")
    shutil.rmtree(app / "client")
    assert env_vars["HOST"] == "0.0.0.0" and env_vars["PORT"] == "8000"
    env = {k: v for k, v in env_vars.items() if k not in ("HOST", "PORT")}  # a free loopback port
    env.update(MODELS_DIR=str(app / "models"), PYTHONPATH="")
    with serve(env, python=python, cwd=tmp_path) as server:
        with httpx.Client(base_url=server.url, trust_env=False, timeout=60) as c:
            ready = c.get("/readyz")
            assert ready.status_code == 200, ready.text + server.log()
            names = [m["name"] for m in c.get("/models").json()["models"]]
            assert names == sorted(p.name for p in (app / "models").iterdir()
                                   if (p / "manifest.json").is_file())
            page = c.get("/ui/")  # the page's files are package data: here from the wheel
            assert page.status_code == 200 and "app.js" in page.text, page.text[:200]
            assert c.get("/ui/app.js").status_code == 200
            dec = c.post("/decompose", json={"target": {"rotvec": [0.0, 0.0, 1.0]}})
            assert dec.status_code == 200 and dec.json()["n_rotations"] == 1
            # one shipped model, run end to end, so this needs no full set of primitives
            ep = c.post("/episode", json={"rotation": {"rotvec": [0.0, 0.0, 0.5]},
                                          "policy": names[0], "budget": 3})
            assert ep.status_code == 200 and ep.json()["steps"] <= 3, ep.text
        port = server.url.rsplit(":", 1)[1]
        check = subprocess.run([python, "-m", "service.healthcheck"], cwd=tmp_path,
                               env={**os.environ, "PORT": port}, timeout=30)
        assert check.returncode == 0
        installed = subprocess.run(
            [python, "-c", "import service, trainer, davenport_client, service.client; "
                           "print(service.__file__, davenport_client.__file__); "
                           "assert service.client.Client is davenport_client.Client"],
            cwd=tmp_path, capture_output=True, text=True, check=True)
        assert installed.stdout.count(str(venv)) == 2, installed.stdout
        # the paper's test set is package data: the image can run paper-tables too
        testset = subprocess.run(
            [python, "-c", "from trainer.evaluation.testset import DEFAULT_PATH, read_arrays; "
                           "print(DEFAULT_PATH, len(read_arrays()['seed']))"],
            cwd=tmp_path, capture_output=True, text=True, check=True)
        assert str(venv) in testset.stdout and testset.stdout.split()[-1] == "58800"
