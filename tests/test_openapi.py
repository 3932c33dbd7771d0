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


def test_a_stage_reply_is_the_executor_record_and_the_client_types_it_alike():
    """The service's stage, the trainer's record and the light client's TypedDict name the
    same fields (the client cannot import either, so this is where they are kept equal)."""
    from dataclasses import fields as dataclass_fields
    from typing import get_args, get_type_hints

    from davenport_client import EpisodeResult, StageResult
    from service.schemas import EpisodeResponse, EpisodeStage
    from trainer.chain.request import StageRecord
    from trainer.chain.rules import MOVES

    stage = list(EpisodeStage.model_fields)
    assert stage == [f.name for f in dataclass_fields(StageRecord)]
    assert sorted(get_type_hints(StageResult)) == sorted(stage)
    assert get_args(EpisodeStage.model_fields["move"].annotation) == (*MOVES, "hold")
    assert sorted(get_type_hints(EpisodeResult)) == sorted(EpisodeResponse.model_fields)
