"""A model's and a segmentation's warnings reach the API record (``warnings``)."""

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import update

from app import crud
from app.core.config import Settings
from app.main import create_app
from app.schema import images, models, segmentations
from app.schemas.models import model_warnings

EDGE = {"code": "delta_at_bracket_edge", "message": "delta = 19.9 nm ended at the upper end of [0, 20] nm",
        "delta_nm": 19.9, "bracket_nm": [0.0, 20.0]}
SHORT = {"code": "fit_steps_below_default", "message": "fitted for 40 steps, fewer than 6000", "source": "fit",
         "steps": 40, "default_steps": 6000}
SHAPE = {"code": "main_particle_shape", "message": "the main particle is used although not star-shaped",
         "flags": ["not_star_shaped"], "star_defect_px": 3.5}


@pytest.fixture
def client(tmp_path):
    with TestClient(create_app(Settings(data_dir=tmp_path / "data"))) as c:
        yield c


def _model(services, *, packing, provenance) -> str:
    with services.db.write() as conn:
        job_id = services.queue.enqueue(conn, "fit", {"model_id": "mdl_w"}, resource_type="model", resource_id="mdl_w")
        conn.execute(models.insert().values(id="mdl_w", parameters={"steps": 40}, job_id=job_id, created_at=crud.now(),
                                            r_sphere_nm=1.6, delta_nm=19.9, packing=packing, provenance=provenance))
    return "mdl_w"


def test_a_model_shows_its_packing_warnings(client):
    services = client.app.state.services
    packing = {"r_sphere_nm": 1.6, "delta_nm": 19.9, "warnings": [EDGE]}
    model_id = _model(services, packing=packing, provenance=None)  # a record without gathered warnings
    body = client.get(f"/api/v1/models/{model_id}").json()
    assert body["warnings"] == [{"source": "calibration", **EDGE}]
    assert body["packing"]["warnings"] == [EDGE] and body["r_sphere_nm"] == 1.6  # the old fields stay
    listed = client.get("/api/v1/models").json()["data"]
    assert [m["warnings"] for m in listed] == [body["warnings"]]


def test_gathered_warnings_come_first_without_duplicates(client):
    services = client.app.state.services
    gathered = [dict(SHAPE, source="segmentation", segmentation_id="seg_h"), SHORT, dict(EDGE, source="calibration")]
    model_id = _model(services, packing={"r_sphere_nm": 1.6, "delta_nm": 19.9, "warnings": [EDGE]},
                      provenance={"warnings": gathered})
    body = client.get(f"/api/v1/models/{model_id}").json()
    assert body["warnings"] == gathered
    assert model_warnings({"warnings": []}, None) == [] and model_warnings(None, {}) == []


def test_a_model_without_warnings_has_an_empty_list(client):
    model_id = _model(client.app.state.services, packing={"r_sphere_nm": 1.6, "delta_nm": 0.8}, provenance={})
    assert client.get(f"/api/v1/models/{model_id}").json()["warnings"] == []


def test_a_segmentation_shows_its_warnings(client):
    services = client.app.state.services
    with services.db.write() as conn:
        conn.execute(images.insert().values(
            id="img_h", kind="highres", display_name="p.tif", format="tiff", width=64, height=64, dtype="float32",
            pixel_size_nm=0.102, pixel_size_source="metadata", sha256="0" * 64, size_bytes=1, created_at=crud.now()))
        job_id = services.queue.enqueue(conn, "segmentation", {"segmentation_id": "seg_h"})
        conn.execute(segmentations.insert().values(id="seg_h", image_id="img_h", kind="highres", parameters={},
                                                   job_id=job_id, created_at=crud.now()))
    assert client.get("/api/v1/segmentations/seg_h").json()["warnings"] == []
    with services.db.write() as conn:
        conn.execute(update(segmentations).where(segmentations.c.id == "seg_h").values(
            summary={"kind": "highres", "warnings": [SHAPE]}))
    assert client.get("/api/v1/segmentations/seg_h").json()["warnings"] == [SHAPE]
    assert client.get("/api/v1/segmentations").json()["data"][0]["warnings"] == [SHAPE]
