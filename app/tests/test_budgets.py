"""Fits and twin sets over the memory or work budget get 422 at POST, before anything is enqueued.

The rows are written directly (a succeeded segmentation pair, a fitted model): the budget
reads the particles' measured sizes, the high-resolution radius and the model's packing.
"""

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import func, select, update

from app import crud
from app.core.config import Settings
from app.main import create_app
from app.schema import images, jobs, models, particles, segmentations
from stereotwin import budget

GIB = 1 << 30
D_MAX_NM = 30.0  # the largest accepted particle
PACKING = {"r_sphere_nm": 1.6, "delta_nm": 1.0, "n_scale": 1.0, "max_iterations": 10_000, "stop_on_stall": True}
BUDGETS = {"job_memory_budget_bytes": 16 * GIB, "job_work_budget_s": 12 * 3600.0}


def _succeeded(conn, services, kind: str, params: dict, resource: str) -> str:
    job_id = services.queue.enqueue(conn, kind, params, resource_type=kind, resource_id=resource)
    conn.execute(update(jobs).where(jobs.c.id == job_id).values(state="succeeded"))
    return job_id


def _segmentation(conn, services, seg_id: str, kind: str, *, d_max_nm: float, r_sphere_nm=None) -> None:
    px = 0.678 if kind == "lowres" else 0.102
    conn.execute(images.insert().values(
        id=f"img_{seg_id}", kind=kind, display_name="x.tif", format="tiff", width=512, height=512, dtype="float32",
        pixel_size_nm=px, pixel_size_source="metadata", sha256="0" * 64, size_bytes=1, created_at=crud.now()))
    job_id = _succeeded(conn, services, "segmentation", {"segmentation_id": seg_id}, seg_id)
    conn.execute(segmentations.insert().values(id=seg_id, image_id=f"img_{seg_id}", kind=kind, parameters={},
                                               job_id=job_id, r_sphere_nm=r_sphere_nm, created_at=crud.now()))
    for pid, d in ((1, d_max_nm), (2, 0.5 * d_max_nm)):
        conn.execute(particles.insert().values(
            segmentation_id=seg_id, particle_id=pid, accepted=True, centroid_row=10.0, centroid_col=10.0,
            area_nm2=0.6 * d * d, descriptors={"d_max_nm": d}))


@pytest.fixture(scope="module")
def client(tmp_path_factory):
    app = create_app(Settings(data_dir=tmp_path_factory.mktemp("budgets") / "data", **BUDGETS))
    with TestClient(app, raise_server_exceptions=False) as c:
        services = c.app.state.services
        with services.db.write() as conn:
            _segmentation(conn, services, "seg_lr", "lowres", d_max_nm=D_MAX_NM)
            _segmentation(conn, services, "seg_hr", "highres", d_max_nm=12.0, r_sphere_nm=1.6)
            fit_job = _succeeded(conn, services, "fit", {"model_id": "mdl_b", "lowres_particles": {"seg_lr": [1, 2]},
                                                         "highres_particles": {"seg_hr": [1]}}, "mdl_b")
            conn.execute(models.insert().values(id="mdl_b", parameters={}, job_id=fit_job, created_at=crud.now(),
                                                r_sphere_nm=1.6, delta_nm=1.0, packing=PACKING))
        yield c


def _jobs(client, kind: str) -> int:
    with client.app.state.services.db.read() as conn:
        return conn.execute(select(func.count()).select_from(jobs).where(jobs.c.kind == kind)).scalar_one()


def _refused(client, path: str, body: dict, kind: str, code: str, parameter: str) -> dict:
    before = _jobs(client, kind)
    r = client.post(path, json=body)
    assert r.status_code == 422, r.text
    assert r.headers["content-type"].startswith("application/problem+json")
    problem = r.json()
    assert problem["type"] == f"urn:stereotwin:problem:{code}" and problem["code"] == code
    assert parameter in problem["parameters"] and parameter in problem["detail"]
    assert problem["estimate"] > problem["limit"] > 0
    assert _jobs(client, kind) == before  # nothing enqueued
    return problem


FIT = {"lowres_segmentation_ids": ["seg_lr"], "highres_segmentation_ids": ["seg_hr"]}


@pytest.mark.parametrize(("parameters", "code", "parameter"), [
    ({"voxel_size_nm": 0.001}, "memory_budget_exceeded", "voxel_size_nm"),
    ({"n_calibration_hulls": 10_000}, "work_budget_exceeded", "n_calibration_hulls"),
    ({"steps": 1_000_000, "batch_size": 65_536}, "work_budget_exceeded", "steps"),
])
def test_a_fit_over_budget_is_refused(client, parameters, code, parameter):
    problem = _refused(client, "/api/v1/models", FIT | {"parameters": parameters}, "fit", code, parameter)
    assert "fits with" in problem["detail"]


def test_the_default_fit_is_within_budget(client):
    before = _jobs(client, "fit")
    r = client.post("/api/v1/models", json=FIT)
    assert r.status_code == 202, r.text
    assert _jobs(client, "fit") == before + 1


TWINS = "/api/v1/models/mdl_b/twinsets"


@pytest.mark.parametrize(("body", "code", "parameter"), [
    ({"count": 2, "voxel_size_nm": 0.001}, "memory_budget_exceeded", "voxel_size_nm"),
    ({"count": 2, "voxel_size_nm": 0.02}, "memory_budget_exceeded", "voxel_size_nm"),
    ({"count": 2, "voxel_size_nm": 0.05, "scenario": {"delta_nm": 50.0}}, "memory_budget_exceeded",
     "scenario.delta_nm"),
    ({"count": 10_000}, "work_budget_exceeded", "count"),
])
def test_a_twin_set_over_budget_is_refused(client, body, code, parameter):
    problem = _refused(client, TWINS, body, "twinset", code, parameter)
    if body.get("voxel_size_nm") == 0.001:
        assert problem["estimate"] > 1 << 40  # the 1.6 TiB request, seen before it runs
    assert problem["estimate_detail"]["closing_voxels"] > 0


def test_the_suggested_values_fit(client):
    problem = _refused(client, TWINS, {"count": 10_000}, "twinset", "work_budget_exceeded", "count")
    count = int(problem["detail"].split("count <= ")[1].split()[0])
    assert client.post(TWINS, json={"count": count}).status_code == 202
    assert client.post(TWINS, json={"count": count + 1}).status_code == 422
    problem = _refused(client, TWINS, {"count": 2, "voxel_size_nm": 0.02}, "twinset", "memory_budget_exceeded",
                       "voxel_size_nm")
    voxel = float(problem["detail"].split("voxel_size_nm >= ")[1].split()[0])
    assert client.post(TWINS, json={"count": 2, "voxel_size_nm": voxel}).status_code == 202


def test_default_twin_sets_are_within_budget_and_match_the_estimate(client):
    before = _jobs(client, "twinset")
    r = client.post(TWINS, json={})
    assert r.status_code == 202, r.text
    est = budget.twin_set_estimate(100, D_MAX_NM, 0.102, **PACKING)
    assert est.peak_bytes < BUDGETS["job_memory_budget_bytes"] and est.work_s < BUDGETS["job_work_budget_s"]
    assert _jobs(client, "twinset") == before + 1


def test_budgets_are_settings(tmp_path):
    tight = Settings(data_dir=tmp_path / "d", job_memory_budget_bytes=1 << 20, job_work_budget_s=1.0)
    assert tight.job_memory_budget_bytes == 1 << 20 and tight.job_work_budget_s == 1.0
    default = Settings(data_dir=tmp_path / "e")
    assert default.job_memory_budget_bytes > 0 and default.job_work_budget_s > 0
