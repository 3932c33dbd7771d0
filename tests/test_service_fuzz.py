"""Schemathesis against the committed openapi.yaml: the app honours its schema.

Generated requests, valid and invalid, go to an in-process app; every answer
must be documented (status, content type, body schema), invalid requests must
be refused, and nothing may be a server error. ``SERVICE_FUZZ_EXAMPLES`` raises
the examples per operation for a deeper one-off run.
"""

from __future__ import annotations

import atexit
import os
import shutil
import tempfile
from pathlib import Path

import pytest

schemathesis = pytest.importorskip("schemathesis", reason="schemathesis (a dev dependency)")

from hypothesis import HealthCheck, settings  # noqa: E402
from schemathesis.checks import not_a_server_error  # noqa: E402
from schemathesis.specs.openapi.checks import (  # noqa: E402
    content_type_conformance,
    negative_data_rejection,
    response_schema_conformance,
    status_code_conformance,
)

from service import openapi as spec  # noqa: E402
from service.app import create_app  # noqa: E402
from service.config import Settings  # noqa: E402
from service.testing import write_models  # noqa: E402

MAX_EXAMPLES = int(os.environ.get("SERVICE_FUZZ_EXAMPLES", "15"))
"""Generated requests per operation; raise it for a deeper one-off run."""


# The app is built at import (schemathesis' lazy fixture loader does not work with pytest 9),
# but it reads its models only when its lifespan starts, at the first request: by then the
# fixture below has written them.
FUZZ_ROOT = tempfile.mkdtemp(prefix="fuzz-models-")
atexit.register(shutil.rmtree, FUZZ_ROOT, ignore_errors=True)
FUZZ_MODELS = Path(FUZZ_ROOT) / "models"
# Small video caps keep generated videos cheap; steps stay at the default 100 (a lower cap
# would refuse every body that leaves steps_per_stage out); a long deadline keeps a slow CI
# box from turning a valid request into a 504.
FUZZ_APP = create_app(Settings(models_dir=FUZZ_MODELS, pool_threads=2, queue_size=64,
                               max_batch=4, max_steps_per_stage=100, video_max_size=48,
                               video_max_frames=3, request_deadline_s=120))
schema = schemathesis.openapi.from_path(spec.DEFAULT_PATH)
schema.app = FUZZ_APP


@pytest.fixture(scope="module")
def fuzz_models():
    return write_models(FUZZ_MODELS)


@pytest.mark.slow
@schema.parametrize()
@settings(max_examples=MAX_EXAMPLES, deadline=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much,
                                 HealthCheck.function_scoped_fixture])
def test_api_conforms_to_openapi_yaml(case, fuzz_models):
    case.call_and_validate(checks=[not_a_server_error, status_code_conformance,
                                   content_type_conformance, response_schema_conformance,
                                   negative_data_rejection])
