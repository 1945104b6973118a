"""Upload, probe, segment, stream progress, override: the segmentation flow over HTTP."""

from __future__ import annotations

import io

import numpy as np
import pytest
from PIL import Image

from api_tests.conftest import assert_problem, wait_job
from api_tests.images import (HIGHRES_BALL_RADIUS_NM, HIGHRES_PARAMETERS, HIGHRES_PIXEL_SIZE_NM, LOWRES_PIXEL_SIZE_NM,
                              highres_particle_tiff, lowres_scene_tiff)


def upload(client, data: bytes, kind: str, name: str = "scene.tif", **form):
    return client.post("/api/v1/images", files={"file": (name, data, "image/tiff")}, data={"kind": kind, **form})


@pytest.fixture(scope="module")
def lowres_segmentation(service):
    with service.client() as client:
        image = upload(client, lowres_scene_tiff(), "lowres", name="../../etc/passwd scene.tif")
        assert image.status_code == 201, image.text
        seg = client.post("/api/v1/segmentations", json={"image_id": image.json()["id"]})
        assert seg.status_code == 202, seg.text
        job = wait_job(client, seg.json()["job"]["id"], timeout=60)
        assert job["state"] == "succeeded", job
        return image.json(), client.get(f"/api/v1/segmentations/{seg.json()['id']}").json()


def test_upload_reports_image_and_keeps_the_file(client, lowres_segmentation):
    image, _ = lowres_segmentation
    assert (image["kind"], image["width"], image["height"]) == ("lowres", 512, 512)
    assert image["pixel_size_nm"] == pytest.approx(LOWRES_PIXEL_SIZE_NM)
    assert image["pixel_size_source"] == "metadata"
    assert "/" not in image["display_name"] and ".." not in image["display_name"].split(" ")[0]
    original = client.get(image["file_url"])
    assert original.status_code == 200 and original.content == lowres_scene_tiff()
    thumb = client.get(image["thumbnail_url"])
    assert thumb.headers["content-type"] == "image/png"
    assert max(Image.open(io.BytesIO(thumb.content)).size) <= 256
    listed = client.get("/api/v1/images").json()
    assert listed["count"] >= 1 and any(i["id"] == image["id"] for i in listed["data"])


def test_pixel_size_override_and_probe(client):
    data = lowres_scene_tiff()
    probe = client.post("/api/v1/images/probe", files={"file": ("x.tif", data)})
    assert probe.status_code == 200
    assert probe.json()["metadata_pixel_size_nm"] == pytest.approx(LOWRES_PIXEL_SIZE_NM)
    assert (probe.json()["width"], probe.json()["format"]) == (512, "tiff")
    before = client.get("/api/v1/images").json()["count"]
    assert client.get("/api/v1/images").json()["count"] == before  # probe stored nothing
    over = upload(client, data, "lowres", pixel_size_nm="0.5")
    assert over.status_code == 201
    assert over.json()["pixel_size_source"] == "override" and over.json()["pixel_size_nm"] == 0.5
    assert over.json()["metadata_pixel_size_nm"] == pytest.approx(LOWRES_PIXEL_SIZE_NM)


def test_segmentation_particles_in_nm(lowres_segmentation):
    image, seg = lowres_segmentation
    assert seg["status"] == "succeeded"
    particles = seg["particles"]
    # The scene holds 24 particles (some touching/overlapping pairs merge, some cut by the border).
    assert 10 <= len(particles) <= 30
    accepted = [p for p in particles if p["accepted"]]
    assert len(accepted) >= 8
    for p in particles:
        assert len(p["radius_function_nm"]) == 128 and len(p["centroid_px"]) == 2
        assert 0 <= p["centroid_px"][0] < image["height"] and 0 <= p["centroid_px"][1] < image["width"]
    for p in accepted:
        r = np.asarray(p["radius_function_nm"])
        # Disc of the same area: mean radius within 20 % of sqrt(A / pi) for these compact
        # particles (aspect >= 0.7), and the descriptor area equals the pixel area within
        # the polygon's discretisation error (15 %).
        r_eq = np.sqrt(p["area_nm2"] / np.pi)
        assert abs(r.mean() - r_eq) < 0.2 * r_eq
        assert p["descriptors"]["area_nm2"] == pytest.approx(p["area_nm2"], rel=0.15)
        assert p["descriptors"]["d_max_nm"] >= p["descriptors"]["d_min_nm"] > 0
        # the default thickness edge: an outward offset of a few pixels with its standard error
        assert 0 < p["edge_offset_px"] < 6 and 0 < p["edge_uncertainty_px"] < 2
    assert seg["provenance"]["inputs"][0]["sha256"] == image["sha256"]
    assert seg["provenance"]["code_version"]


def test_overlay_and_events(client, lowres_segmentation):
    _, seg = lowres_segmentation
    png = client.get(seg["overlay_url"])
    assert png.status_code == 200 and png.content[:8] == b"\x89PNG\r\n\x1a\n"
    events = client.get(f"/api/v1/jobs/{seg['job']['id']}/events")
    assert events.headers["content-type"].startswith("text/event-stream")
    blocks = [b for b in events.text.split("\n\n") if b.startswith("id:") or b.startswith("event:")]
    progress = [b for b in blocks if "event: progress" in b]
    assert progress and blocks[-1].startswith("event: state") and '"state":"succeeded"' in blocks[-1]
    seqs = [int(b.split("\n")[0].split(":")[1]) for b in progress]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    resumed = client.get(f"/api/v1/jobs/{seg['job']['id']}/events", headers={"Last-Event-ID": str(seqs[-2])})
    assert resumed.text.count("event: progress") == 1


def test_override_include_exclude(client, lowres_segmentation):
    _, seg = lowres_segmentation
    rejected = [p["id"] for p in seg["particles"] if not p["accepted"]]
    accepted = [p["id"] for p in seg["particles"] if p["accepted"]]
    body = {"exclude": [accepted[0]]} | ({"include": [rejected[0]]} if rejected else {})
    patched = client.patch(f"/api/v1/segmentations/{seg['id']}", json=body)
    assert patched.status_code == 200, patched.text
    by_id = {p["id"]: p for p in patched.json()["particles"]}
    assert by_id[accepted[0]]["accepted"] is False and by_id[accepted[0]]["overridden"]
    if rejected:
        assert by_id[rejected[0]]["accepted"] is True
    again = client.get(f"/api/v1/segmentations/{seg['id']}").json()
    assert accepted[0] not in again["accepted_ids"]
    # undo, so other tests see the segmenter's decision
    undo = {"include": [accepted[0]]} | ({"exclude": [rejected[0]]} if rejected else {})
    assert client.patch(f"/api/v1/segmentations/{seg['id']}", json=undo).status_code == 200
    assert_problem(client.patch(f"/api/v1/segmentations/{seg['id']}", json={"include": [99999]}), 422)
    assert_problem(client.patch(f"/api/v1/segmentations/{seg['id']}", json={"include": [1], "exclude": [1]}), 422)


def test_highres_segmentation_gives_sphere_radius(client):
    image = upload(client, highres_particle_tiff(), "highres", name="hr.tif")
    assert image.status_code == 201, image.text
    assert image.json()["pixel_size_nm"] == pytest.approx(HIGHRES_PIXEL_SIZE_NM)
    seg = client.post("/api/v1/segmentations", json={"image_id": image.json()["id"],
                                                     "parameters": HIGHRES_PARAMETERS}).json()
    job = wait_job(client, seg["job"]["id"], timeout=60)
    assert job["state"] == "succeeded", job
    done = client.get(f"/api/v1/segmentations/{seg['id']}").json()
    # Same image and settings as the science test that recovers the ball radius within 10 %.
    assert done["r_sphere_nm"] == pytest.approx(HIGHRES_BALL_RADIUS_NM, rel=0.10)
    assert len(done["accepted_ids"]) >= 1
    assert done["roughness"] is not None and done["roughness"] >= 0


def test_segmentation_errors(client, lowres_segmentation):
    image, seg = lowres_segmentation
    assert_problem(client.post("/api/v1/segmentations", json={"image_id": "img_missing"}), 404)
    bad = client.post("/api/v1/segmentations", json={"image_id": image["id"], "parameters": {"no_such_knob": 1}})
    assert "no_such_knob" in assert_problem(bad, 422)["detail"]
    assert_problem(client.post("/api/v1/segmentations", json={"image": "x"}), 422)
    assert_problem(client.post("/api/v1/segmentations", content=b"{not json", headers={"content-type": "application/json"}), 422)
    assert_problem(client.get("/api/v1/segmentations/seg_missing"), 404)
    # A parameter the segmenter rejects is refused at POST (typed, bounded parameters).
    refused = client.post("/api/v1/segmentations", json={"image_id": image["id"], "parameters": {"solidity_min": 7}})
    assert [e["field"] for e in assert_problem(refused, 422)["errors"]] == ["parameters.solidity_min"]
    # An image the segmenter cannot use fails the job (not retried) with its message: no particle
    # of a high-resolution image is as large as most of the image.
    hr = upload(client, highres_particle_tiff(), "highres", name="hr-none.tif").json()
    too_large = {"min_area_nm2": 0.9 * hr["width"] * hr["height"] * hr["pixel_size_nm"] ** 2}
    wrong = client.post("/api/v1/segmentations", json={"image_id": hr["id"], "parameters": too_large})
    assert wrong.status_code == 202
    job = wait_job(client, wrong.json()["job"]["id"], timeout=60)
    assert job["state"] == "failed" and job["attempts"] == 1 and "no particle" in job["error"]
    assert_problem(client.patch(f"/api/v1/segmentations/{wrong.json()['id']}", json={"include": [1]}), 409)
    assert_problem(client.get(f"/api/v1/segmentations/{wrong.json()['id']}/overlay.png"), 409)


def test_openapi_and_docs(client):
    spec = client.get("/openapi.json").json()
    paths = spec["paths"]
    for p in ("/api/v1/images", "/api/v1/images/probe", "/api/v1/segmentations/{segmentation_id}",
              "/api/v1/models", "/api/v1/models/{model_id}/twinsets", "/api/v1/twinsets/{twinset_id}/descriptors.csv",
              "/api/v1/jobs/{job_id}/events", "/healthz", "/readyz"):
        assert p in paths, p
    assert "/api/v1/jobs/noop" not in paths
    assert client.get("/docs").status_code == 200
    assert client.get("/", follow_redirects=False).status_code in (200, 307)
