"""A fuzz pass over the whole OpenAPI document: no generated request gets a 5xx (issue 10).

Schemathesis (v4) builds requests for every operation of ``app.main``'s schema and
sends them to the ASGI app in-process (no network), in two passes: its coverage cases
(each parameter at and beyond its declared bounds, wrong types, missing and unknown
fields; at most ``MAX_COVERAGE_CASES`` per operation) and random ones, valid (positive
mode) and schema-breaking (negative mode), ``MAX_EXAMPLES`` per operation and mode with
no shrinking, no example database and derandomised so a failure reproduces. The app runs
on a fresh data directory with test jobs disabled, so only the documented API is reached.
"""

import pytest
import schemathesis
from hypothesis import HealthCheck, Phase, given, settings
from schemathesis import GenerationMode
from schemathesis.generation.drivers import CoverageGenerator
from schemathesis.generation.feedback import FeedbackSources
from schemathesis.generation.overrides import Override
from schemathesis.python.asgi import shutdown_lifespans

from app.core.config import Settings
from app.main import create_app

MAX_EXAMPLES = 8
MAX_COVERAGE_CASES = 30
MODES = [GenerationMode.POSITIVE, GenerationMode.NEGATIVE]

_SCHEMA = schemathesis.openapi.from_dict(create_app(Settings(data_dir="unused")).openapi())
OPERATIONS = [result.ok() for result in _SCHEMA.get_all_operations()]


@pytest.fixture(scope="module")
def app(tmp_path_factory):
    application = create_app(Settings(data_dir=tmp_path_factory.mktemp("fuzz") / "data", min_free_disk_bytes=0))
    yield application  # the first request starts its lifespan (schemathesis' in-process client)
    shutdown_lifespans()


def test_the_schema_lists_every_route():
    paths = {op.path for op in OPERATIONS}
    assert {"/api/v1/jobs/{job_id}/events", "/api/v1/images", "/api/v1/models/{model_id}/twinsets", "/readyz"} <= paths


def assert_no_server_error(app, case) -> None:
    response = case.call(app=app, timeout=10)
    assert response.status_code < 500, (
        f"{case.method} {case.formatted_path} -> {response.status_code}\n"
        f"{case.as_curl_command()}\n{response.text[:2000]}"
    )


_IDS = {"ids": lambda op: f"{op.method.upper()} {op.path}"}


@pytest.mark.parametrize("operation", OPERATIONS, **_IDS)
def test_no_server_errors_at_the_boundaries(app, operation):
    generator = CoverageGenerator(
        operation=operation, generation_modes=MODES, auth_storage=None, override=Override(),
        generation_config=_SCHEMA.config.generation_for(operation=operation, phase="coverage"),
        feedback=FeedbackSources(),
    )
    for n, case in enumerate(generator):
        if n == MAX_COVERAGE_CASES:
            break
        assert_no_server_error(app, case)


@pytest.mark.parametrize("operation", OPERATIONS, **_IDS)
def test_no_server_errors_on_random_requests(app, operation):
    strategy = operation.as_strategy(MODES[0]) | operation.as_strategy(MODES[1])

    @settings(max_examples=2 * MAX_EXAMPLES, deadline=None, database=None, derandomize=True,
              phases=[Phase.explicit, Phase.generate], suppress_health_check=list(HealthCheck))
    @given(case=strategy)
    def check(case):
        assert_no_server_error(app, case)

    check()
