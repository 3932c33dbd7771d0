"""The committed openapi.yaml is the app's schema (``tests/test_service_fuzz.py`` checks the
app honours it). If this fails, regenerate the file with ``python -m service openapi``."""

from __future__ import annotations

import pytest

pytest.importorskip("yaml", reason="PyYAML (a dev dependency) reads openapi.yaml")

from service import openapi as spec


def test_openapi_yaml_matches_the_app():
    assert spec.DEFAULT_PATH.is_file(), "run `python -m service openapi`"
    assert spec.load() == spec.openapi_schema(), \
        "openapi.yaml is out of date: run `python -m service openapi`"


def test_cli_check_agrees(capsys):
    from service.__main__ import main

    assert main(["openapi", "--check"]) == 0
    assert "up to date" in capsys.readouterr().out
