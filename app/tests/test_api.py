"""In-process checks of the HTTP layer: problem+json everywhere, auth, limits, readiness."""

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import delete

from app.core.config import Settings
from app.main import create_app
from app.schema import SCHEMA_VERSION, schema_version


def make_client(tmp_path, **overrides):
    settings = Settings(data_dir=tmp_path / "data", **overrides)
    app = create_app(settings)

    @app.get("/boom", include_in_schema=False)
    def boom():
        raise RuntimeError("a real bug")

    app.router.routes.insert(0, app.router.routes.pop())  # before the static mount at /

    return TestClient(app, raise_server_exceptions=False)


def is_problem(r, status):
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith("application/problem+json")
    body = r.json()
    assert {"type", "title", "status", "detail", "instance"} <= set(body)
    assert body["status"] == status and body["instance"] == r.request.url.path
    return body


def test_errors_are_problems(tmp_path):
    with make_client(tmp_path) as c:
        is_problem(c.get("/api/v1/jobs/job_nope"), 404)
        body = is_problem(c.post("/api/v1/segmentations", json={"image_id": 3}), 422)
        assert body["errors"][0]["field"] == "image_id"
        is_problem(c.put("/api/v1/jobs"), 405)
        body = is_problem(c.get("/boom"), 500)
        assert "a real bug" not in body["detail"]  # no internals leak


def test_noop_jobs_only_when_enabled(tmp_path):
    with make_client(tmp_path) as c:
        is_problem(c.post("/api/v1/jobs/noop", json={}), 404)
    with make_client(tmp_path / "b", enable_test_jobs=True) as c:
        r = c.post("/api/v1/jobs/noop", json={"count": 3})
        assert r.status_code == 202 and r.json()["count"] == 3
        jobs = c.get("/api/v1/jobs", params={"state": "queued"}).json()
        assert jobs["count"] == 3 and {j["kind"] for j in jobs["data"]} == {"noop"}
        job = c.get(f"/api/v1/jobs/{jobs['data'][0]['id']}").json()
        assert job["state"] == "queued" and job["attempts"] == 0 and job["cancel_requested"] is False
        assert c.post(f"/api/v1/jobs/{job['id']}/cancel").json()["state"] == "cancelled"


def test_token_protects_api_but_not_health(tmp_path):
    with make_client(tmp_path, api_token="tok-0123456789abcdef") as c:
        r = c.get("/api/v1/jobs")
        is_problem(r, 401)
        assert r.headers["www-authenticate"].startswith("Bearer")
        is_problem(c.get("/api/v1/jobs", headers={"Authorization": "Basic dG9rOg=="}), 401)
        assert c.get("/api/v1/jobs", headers={"Authorization": "Bearer tok-0123456789abcdef"}).status_code == 200
        assert c.get("/healthz").status_code == 200
        assert c.get("/readyz").status_code == 200
        assert c.get("/", follow_redirects=False).status_code in (200, 307)


def test_json_body_limit(tmp_path):
    with make_client(tmp_path) as c:
        big = {"image_id": "x" * (3 << 20)}
        is_problem(c.post("/api/v1/segmentations", json=big), 413)


def test_readyz_reports_an_old_schema(tmp_path):
    with make_client(tmp_path) as c:
        assert c.get("/readyz").json()["checks"] == {"database": "ok", "schema": "ok", "data_dir": "ok"}
        db = c.app.state.services.db
        with db.write() as conn:
            conn.execute(delete(schema_version).where(schema_version.c.version == SCHEMA_VERSION))
        body = is_problem(c.get("/readyz"), 503)
        assert "schema" in body["detail"]


@pytest.mark.parametrize("path", ["/api/v1/models/mdl_x", "/api/v1/twinsets/tws_x", "/api/v1/images/img_x/file",
                                  "/api/v1/twinsets/tws_x/twins/0.glb", "/api/v1/segmentations/seg_x/overlay.png"])
def test_unknown_resources_are_404(tmp_path, path):
    with make_client(tmp_path) as c:
        is_problem(c.get(path), 404)


def test_model_and_twinset_validation(tmp_path):
    with make_client(tmp_path) as c:
        body = is_problem(c.post("/api/v1/models", json={"lowres_segmentation_ids": ["seg_x"],
                                                         "highres_segmentation_ids": ["seg_y"]}), 422)
        assert "seg_x" in body["detail"]
        is_problem(c.post("/api/v1/models", json={"lowres_segmentation_ids": [], "highres_segmentation_ids": ["a"]}), 422)
        is_problem(c.post("/api/v1/models", json={"lowres_segmentation_ids": ["a"], "highres_segmentation_ids": ["b"],
                                                  "parameters": {"batch_size": 0}}), 422)
        is_problem(c.post("/api/v1/models/mdl_x/twinsets", json={"count": 2}), 404)
        is_problem(c.post("/api/v1/models/mdl_x/twinsets", json={"count": 0}), 422)
        spec = c.get("/openapi.json").json()
        params = spec["components"]["schemas"]["ModelParameters"]["properties"]
        assert params["batch_size"]["default"] == 512 and params["lr_generator"]["default"] == 0.01
        assert params["lr_discriminator"]["default"] == 1e-4 and params["kappa"]["default"] == 16
        assert params["voxel_size_nm"]["default"] == 0.102
