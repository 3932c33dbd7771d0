"""The committed openapi.yaml is the app's schema, and the app honours it (schemathesis).

If the drift test fails, regenerate the file with ``python -m service openapi``.
The fuzz run sends schemathesis' generated requests (valid and invalid) to an
in-process app and requires: no 5xx, statuses and bodies as documented.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

import pytest
import schemathesis
from hypothesis import HealthCheck, settings
from schemathesis.checks import not_a_server_error
from schemathesis.specs.openapi.checks import (
    content_type_conformance,
    negative_data_rejection,
    response_schema_conformance,
    status_code_conformance,
)

from service import openapi as spec
from service.app import create_app
from service.config import Settings
from service.testing import write_models

MAX_EXAMPLES = int(os.environ.get("SERVICE_FUZZ_EXAMPLES", "15"))
"""Generated requests per operation; raise it for a deeper one-off run."""


def test_openapi_yaml_matches_the_app():
    assert spec.DEFAULT_PATH.is_file(), "run `python -m service openapi`"
    assert spec.load() == spec.openapi_schema(), \
        "openapi.yaml is out of date: run `python -m service openapi`"


# The app is built at import (schemathesis' lazy fixture loader does not work with pytest 9),
# but it reads its models only when its lifespan starts, at the first request: by then the
# fixture below has written them.
FUZZ_MODELS = Path(tempfile.mkdtemp(prefix="fuzz-models-")) / "models"
# Small caps keep every generated episode and video cheap; a long deadline keeps a slow CI
# box from turning a valid request into a 504.
FUZZ_APP = create_app(Settings(models_dir=FUZZ_MODELS, pool_threads=2, queue_size=64,
                               max_batch=4, max_steps_per_stage=3, video_max_size=48,
                               video_max_frames=3, request_deadline_s=120))
schema = schemathesis.openapi.from_path(spec.DEFAULT_PATH)
schema.app = FUZZ_APP


@pytest.fixture(scope="module")
def fuzz_models():
    write_models(FUZZ_MODELS)
    yield FUZZ_MODELS
    shutil.rmtree(FUZZ_MODELS.parent, ignore_errors=True)


@schema.parametrize()
@settings(max_examples=MAX_EXAMPLES, deadline=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much,
                                 HealthCheck.function_scoped_fixture])
def test_api_conforms_to_openapi_yaml(case, fuzz_models):
    case.call_and_validate(checks=[not_a_server_error, status_code_conformance,
                                   content_type_conformance, response_schema_conformance,
                                   negative_data_rejection])
