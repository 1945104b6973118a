"""A fuzz pass over the whole OpenAPI document: no generated request gets a 5xx (issue 10).

Schemathesis (v4) builds requests for every operation of ``app.main``'s schema and
sends them to the ASGI app in-process (no network), in two passes: its coverage cases
(each parameter at and beyond its declared bounds, wrong types, missing and unknown
fields; at most ``MAX_COVERAGE_CASES`` per operation) and random ones, valid (positive
mode) and schema-breaking (negative mode), ``MAX_EXAMPLES`` per operation and mode with
no shrinking, no example database, derandomised so a failure reproduces, and a per-request
deadline. Every request carries the API token, so the auth middleware is in the path.

The database is seeded (rows written directly, no science run) with a low- and a
high-resolution image, a succeeded segmentation of each, a fitted model, its fit job and
a twin set, and most cases have their id path parameters and the string ids of their
request bodies (``image_id``, ``lowres_segmentation_ids``, ...) replaced by those ids, so
POST /segmentations, POST /models and POST /models/{id}/twinsets get past the 404 into
the typed parameters and the budgets; the rest keep schemathesis' own ids. Ids of the
wrong type are left alone: a negative case stays negative. No worker runs, so the
enqueued jobs stay queued.
"""

from datetime import timedelta

import pytest
import schemathesis
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st
from schemathesis import GenerationMode
from schemathesis.generation.drivers import CoverageGenerator
from schemathesis.generation.feedback import FeedbackSources
from schemathesis.generation.overrides import Override
from schemathesis.python.asgi import shutdown_lifespans
from sqlalchemy import update

from app import crud
from app.core.config import Settings
from app.main import create_app
from app.problems import PROBLEM_TYPE_BASE
from app.schema import images, jobs, models, particles, segmentations

MAX_EXAMPLES = 8
MAX_COVERAGE_CASES = 30
MODES = [GenerationMode.POSITIVE, GenerationMode.NEGATIVE]
TOKEN = "fuzz-token-0123456789abcdef"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
#: 503 answers that are the design, not a fault: a full decode budget, a busy database.
DELIBERATE_5XX = {(503, "decode_busy"), (503, "database_busy")}
PACKING = {"r_sphere_nm": 1.6, "delta_nm": 1.0, "n_scale": 1.0, "max_iterations": 10_000, "stop_on_stall": True}
IMAGES = {
    "lowres": {"id": "img_lr", "width": 512, "height": 384, "pixel_size_nm": 0.678},
    "highres": {"id": "img_hr", "width": 128, "height": 128, "pixel_size_nm": 0.102},
}
D_MAX_NM = {"lowres": 30.0, "highres": 12.0}

_SCHEMA = schemathesis.openapi.from_dict(create_app(Settings(data_dir="unused")).openapi())
OPERATIONS = [result.ok() for result in _SCHEMA.get_all_operations()]


def _succeeded_job(conn, services, kind: str, params: dict, resource: str) -> str:
    job_id = services.queue.enqueue(conn, kind, params, resource_type=kind, resource_id=resource)
    conn.execute(update(jobs).where(jobs.c.id == job_id).values(state="succeeded"))
    return job_id


def _seed_segmentation(conn, services, kind: str) -> str:
    """An image row (no file) and a succeeded segmentation of it with two accepted particles."""
    image, seg_id = IMAGES[kind], f"seg_{kind}"
    conn.execute(images.insert().values(
        **image, kind=kind, display_name="x.tif", format="tiff", dtype="float32", pixel_size_source="metadata",
        sha256="0" * 64, size_bytes=1, created_at=crud.now()))
    job_id = _succeeded_job(conn, services, "segmentation", {"segmentation_id": seg_id}, seg_id)
    conn.execute(segmentations.insert().values(
        id=seg_id, image_id=image["id"], kind=kind, parameters={}, job_id=job_id, created_at=crud.now(),
        r_sphere_nm=1.6 if kind == "highres" else None))
    for pid, d in ((1, D_MAX_NM[kind]), (2, 0.5 * D_MAX_NM[kind])):
        conn.execute(particles.insert().values(
            segmentation_id=seg_id, particle_id=pid, accepted=True, centroid_row=10.0, centroid_col=10.0,
            area_nm2=0.6 * d * d, descriptors={"d_max_nm": d}))
    return seg_id


def _seed(client) -> dict[str, list[str]]:
    """Write the rows; return the ids to use, by path parameter or body field name."""
    services = client.app.state.services
    with services.db.write() as conn:
        seg_lr, seg_hr = _seed_segmentation(conn, services, "lowres"), _seed_segmentation(conn, services, "highres")
        fit_job = _succeeded_job(conn, services, "fit", {"model_id": "mdl_f", "lowres_particles": {seg_lr: [1, 2]},
                                                         "highres_particles": {seg_hr: [1]}}, "mdl_f")
        conn.execute(models.insert().values(id="mdl_f", parameters={}, job_id=fit_job, created_at=crud.now(),
                                            r_sphere_nm=1.6, delta_nm=1.0, packing=PACKING))
    r = client.post("/api/v1/models/mdl_f/twinsets", json={"count": 1}, headers=AUTH)
    assert r.status_code == 202, r.text  # the fixture itself reaches the budget and the enqueue
    twinset_id = r.json()["id"]
    return {
        "image_id": [IMAGES["lowres"]["id"], IMAGES["highres"]["id"]], "segmentation_id": [seg_lr, seg_hr],
        "lowres_segmentation_ids": [seg_lr], "highres_segmentation_ids": [seg_hr], "model_id": ["mdl_f"],
        "job_id": [fit_job], "twinset_id": [twinset_id],
    }


@pytest.fixture(scope="module")
def seeded(tmp_path_factory):
    """The app's settings (a seeded data directory, a token set), the app for schemathesis and the ids."""
    config = Settings(data_dir=tmp_path_factory.mktemp("fuzz") / "data", min_free_disk_bytes=0, api_token=TOKEN)
    with TestClient(create_app(config)) as client:
        ids = _seed(client)
    application = create_app(config)  # a fresh app on the same database for schemathesis
    yield config, application, ids  # the first request starts its lifespan (schemathesis' in-process client)
    shutdown_lifespans()


def _use_seeded_ids(case, ids: dict[str, list[str]], pick: int) -> None:
    """Replace string ids in the path and the JSON body by seeded ones; ``pick`` chooses among them."""
    for name, value in (case.path_parameters or {}).items():
        if name in ids and isinstance(value, str):
            case.path_parameters[name] = ids[name][pick % len(ids[name])]
    if isinstance(case.body, dict):
        for name, value in case.body.items():
            if name not in ids:
                continue
            if isinstance(value, str):
                case.body[name] = ids[name][pick % len(ids[name])]
            elif isinstance(value, list) and value and all(isinstance(v, str) for v in value):
                case.body[name] = list(ids[name])


def _content_type(response) -> str:
    """The Content-Type of a schemathesis response (its headers hold lists of values)."""
    return (response.headers.get("content-type") or [""])[0]


def assert_no_server_error(app, case) -> None:
    response = case.call(app=app, headers=AUTH, timeout=10)
    if response.status_code < 500:
        return
    problem_type = ""
    if _content_type(response).startswith("application/problem+json"):
        problem_type = response.json().get("type", "").removeprefix(PROBLEM_TYPE_BASE)
    assert (response.status_code, problem_type) in DELIBERATE_5XX, (
        f"{case.method} {case.formatted_path} -> {response.status_code}\n"
        f"{case.as_curl_command()}\n{response.text[:2000]}"
    )


def test_the_schema_lists_every_route():
    paths = {op.path for op in OPERATIONS}
    assert {"/api/v1/jobs/{job_id}/events", "/api/v1/images", "/api/v1/models/{model_id}/twinsets", "/readyz"} <= paths


def test_the_seeded_ids_reach_the_parameters_and_the_budgets(seeded):
    """Without this the POSTs below would stop at a 404 and fuzz nothing past it."""
    config, _, ids = seeded
    with TestClient(create_app(config), headers=AUTH) as client:
        assert client.get("/api/v1/models/mdl_f").status_code == 200
        r = client.post("/api/v1/segmentations", json={"image_id": "img_lr", "parameters": {"star_rays": 10**9}})
        assert r.status_code == 422 and "star_rays" in r.text
        r = client.post("/api/v1/models/mdl_f/twinsets", json={"count": 2, "voxel_size_nm": 0.001})
        assert r.status_code == 422 and r.json()["code"] == "memory_budget_exceeded"
        r = client.post("/api/v1/models", json={k: ids[k] for k in ("lowres_segmentation_ids",
                                                                      "highres_segmentation_ids")})
        assert r.status_code == 202, r.text
        assert client.get("/api/v1/models", headers={"Authorization": "Bearer "}).status_code == 401


_IDS = {"ids": lambda op: f"{op.method.upper()} {op.path}"}


@pytest.mark.parametrize("operation", OPERATIONS, **_IDS)
def test_no_server_errors_at_the_boundaries(seeded, operation):
    _, app, ids = seeded
    generator = CoverageGenerator(
        operation=operation, generation_modes=MODES, auth_storage=None, override=Override(),
        generation_config=_SCHEMA.config.generation_for(operation=operation, phase="coverage"),
        feedback=FeedbackSources(),
    )
    for n, case in enumerate(generator):
        if n == MAX_COVERAGE_CASES:
            break
        if n % 4:  # one case in four keeps schemathesis' own ids
            _use_seeded_ids(case, ids, pick=n)
        assert_no_server_error(app, case)


@pytest.mark.parametrize("operation", OPERATIONS, **_IDS)
def test_no_server_errors_on_random_requests(seeded, operation):
    _, app, ids = seeded
    strategy = operation.as_strategy(MODES[0]) | operation.as_strategy(MODES[1])

    @settings(max_examples=2 * MAX_EXAMPLES, deadline=timedelta(seconds=5), database=None, derandomize=True,
              phases=[Phase.explicit, Phase.generate], suppress_health_check=list(HealthCheck))
    @given(case=strategy, pick=st.integers(-1, 1))
    def check(case, pick):
        if pick >= 0:
            _use_seeded_ids(case, ids, pick=pick)
        assert_no_server_error(app, case)

    check()
