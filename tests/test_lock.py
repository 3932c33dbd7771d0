"""The hashed locks that ``make setup`` and the image install from, and their pins.

``make lock`` writes requirements-dev.lock (everything ``make setup`` installs) and
requirements.lock (the image's runtime); both must keep satisfying pyproject.toml, or a
fresh machine installs something other than what was tested. ``make setup``'s ``pip check``
catches a missing runtime dependency at install time; this catches the rest (extras, stale
pins) in the suite.
"""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

ROOT = Path(__file__).resolve().parent.parent
DEV_LOCK = ROOT / "requirements-dev.lock"
RUN_LOCK = ROOT / "requirements.lock"


def pins(path: Path) -> dict[str, tuple[str, int]]:
    """name -> (version, number of hashes) for every pin of a ``--generate-hashes`` lock."""
    out: dict[str, tuple[str, int]] = {}
    name = None
    for line in path.read_text().splitlines():
        if line and not line[0].isspace() and not line.startswith("#"):
            spec = line.split(" ", 1)[0]
            assert "==" in spec, f"{path.name}: {line!r} is not pinned"
            pkg, _, version = spec.partition("==")
            name = canonicalize_name(pkg)
            out[name] = (version, 0)
        elif "--hash=sha256:" in line and name is not None:
            version, n = out[name]
            out[name] = (version, n + 1)
    return out


def requirements() -> tuple[list[Requirement], list[Requirement]]:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    runtime = [Requirement(r) for r in project["dependencies"]]
    extras = [Requirement(r) for e in ("dev", "ray")
              for r in project["optional-dependencies"][e]]
    return runtime, extras


@pytest.mark.parametrize("lock", [DEV_LOCK, RUN_LOCK], ids=lambda p: p.name)
def test_every_pin_is_hashed_and_torch_is_the_cpu_build(lock):
    locked = pins(lock)
    assert all(n >= 1 for _, n in locked.values()), [k for k, (_, n) in locked.items() if not n]
    assert locked["torch"][0] == "2.13.0+cpu"
    assert not [k for k in locked if k.startswith("nvidia-")], "a CUDA build crept in"
    assert {"pip", "setuptools"} <= set(locked)  # the installer and the build backend too


def test_locks_satisfy_pyproject():
    runtime, extras = requirements()
    dev, run = pins(DEV_LOCK), pins(RUN_LOCK)
    for lock_name, locked, reqs in (("requirements.lock", run, runtime),
                                    ("requirements-dev.lock", dev, runtime + extras)):
        for req in reqs:
            name = canonicalize_name(req.name)
            assert name in locked, f"{req} is not in {lock_name}: run `make lock`"
            version = locked[name][0]
            assert req.specifier.contains(version, prereleases=True), \
                f"{lock_name} pins {name}=={version}, outside {req}: run `make lock`"
    shared = set(run) & set(dev)
    assert {k: run[k][0] for k in shared} == {k: dev[k][0] for k in shared}
    assert set(run) <= set(dev)


def test_make_and_the_image_install_from_the_locks():
    makefile = (ROOT / "Makefile").read_text()
    assert "--require-hashes -r $(DEV_LOCK)" in makefile and "DEV_LOCK := requirements-dev.lock" \
        in makefile
    assert "--no-deps --no-build-isolation -e ." in makefile
    dockerfile = (ROOT / "Dockerfile").read_text()
    assert re.search(r"^FROM python:3\.11-slim@sha256:[0-9a-f]{64}$", dockerfile, re.M)
    assert "--require-hashes -r requirements.lock" in dockerfile
    assert "--no-deps --no-build-isolation ." in dockerfile
    assert not re.search(r"pip install[^\n]*torch", dockerfile), "torch only from the lock"
