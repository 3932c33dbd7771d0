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


def test_the_schemas_name_the_sequences_the_trainer_and_scipy_know():
    """The literals are written out for the type checker; they must stay the trainer's list."""
    from typing import get_args

    from service.rotation import EulerSequence
    from service.schemas import SequenceName
    from trainer.rotation.decompose import SEQUENCES

    assert get_args(SequenceName) == (*SEQUENCES, "auto", "davenport")
    triples = tuple(a + b + c for a in "xyz" for b in "xyz" for c in "xyz" if a != b != c)
    assert get_args(EulerSequence) == (*triples, *(t.upper() for t in triples))


def test_the_episode_schema_names_the_modes_and_records_the_executor_runs():
    from typing import get_args

    from service.schemas import EpisodeBody
    from trainer.chain.request import MODES, RECORDS

    fields = EpisodeBody.model_fields
    assert get_args(fields["mode"].annotation) == MODES
    assert get_args(fields["record"].annotation) == RECORDS
