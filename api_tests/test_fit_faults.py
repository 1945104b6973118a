"""kill -9 a worker during a fit: another worker resumes from the checkpoint; one result."""

from __future__ import annotations

import signal
import time

import pytest
from sqlalchemy import func, select

from api_tests.conftest import wait_job
from api_tests.images import HIGHRES_PARAMETERS, highres_particle_tiff, lowres_scene_tiff
from app.core.db import Database
from app.schema import artefacts


def segment(client, data: bytes, kind: str, parameters=None) -> str:
    image = client.post("/api/v1/images", files={"file": (f"{kind}.tif", data)}, data={"kind": kind}).json()
    seg = client.post("/api/v1/segmentations", json={"image_id": image["id"], "parameters": parameters or {}}).json()
    assert wait_job(client, seg["job"]["id"], timeout=90)["state"] == "succeeded"
    return seg["id"]


def test_fit_survives_kill_9_and_resumes(service_factory):
    svc = service_factory(workers=1)
    with svc.client() as client:
        lr = segment(client, lowres_scene_tiff(), "lowres")
        hr = segment(client, highres_particle_tiff(), "highres", HIGHRES_PARAMETERS)
        params = {"steps": 30, "batch_size": 128, "n_calibration_hulls": 2, "checkpoint_every": 5, "seed": 3,
                  "voxel_size_nm": 0.4}
        model = client.post("/api/v1/models", json={"lowres_segmentation_ids": [lr], "highres_segmentation_ids": [hr],
                                                    "parameters": params}).json()
        job_id = model["job"]["id"]
        # Wait until the fit has reported step 10 (progress comes every 10 steps; checkpoints every 5).
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            job = client.get(f"/api/v1/jobs/{job_id}").json()
            if job["state"] == "running" and job["progress"] >= 0.8 * 10 / 30:
                break
            time.sleep(0.1)
        else:
            pytest.fail(f"fit did not reach step 10: {job}")
        [victim] = svc.workers
        victim.send_signal(signal.SIGKILL)
        victim.wait()
        svc.workers.remove(victim)
        svc.start_worker()
        job = wait_job(client, job_id, timeout=240)
        assert job["state"] == "succeeded" and job["attempts"] == 2, job
        model = client.get(f"/api/v1/models/{model['id']}").json()
        assert model["provenance"]["job"]["attempt"] == 2
        assert model["provenance"]["fit"]["resumed_from_step"] >= 10  # resumed, not restarted
        assert model["provenance"]["fit"]["steps_done"] == 30
        db = Database(svc.database_url)
        with db.read() as conn:
            n = conn.execute(select(func.count()).select_from(artefacts).where(
                artefacts.c.owner_type == "model", artefacts.c.owner_id == model["id"])).scalar_one()
        db.dispose()
        assert n == 1  # exactly one result
    svc.stop()
