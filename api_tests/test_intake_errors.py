"""Every bad input of the intake table gets a 4xx problem+json, and the server stays healthy."""

from __future__ import annotations

import os

import httpx
import pytest

from api_tests.conftest import assert_problem
from api_tests.images import bad_inputs, lowres_scene_tiff, png_without_pixel_size

BAD = bad_inputs()


@pytest.mark.parametrize("name", list(BAD))
@pytest.mark.parametrize("route", ["/api/v1/images", "/api/v1/images/probe"])
def test_bad_file_is_a_4xx_problem(service, client, name, route):
    data, filename, status = BAD[name]
    before = client.get("/api/v1/images").json()["count"]
    r = client.post(route, files={"file": (filename, data, "image/tiff")}, data={"kind": "lowres"})
    if route.endswith("probe") and name in ("nan pixels", "constant image"):
        # The probe reads the header only; pixel values are judged on upload.
        assert r.status_code == 200, r.text
    else:
        body = assert_problem(r, status)
        assert body["code"] != "internal_error"
    assert client.get("/api/v1/images").json()["count"] == before  # nothing stored
    assert service.healthy()


def test_missing_pixel_size_then_override(client):
    png = png_without_pixel_size()
    r = client.post("/api/v1/images", files={"file": ("a.png", png)}, data={"kind": "lowres"})
    assert assert_problem(r, 422)["code"] == "missing_pixel_size"
    ok = client.post("/api/v1/images", files={"file": ("a.png", png)}, data={"kind": "lowres", "pixel_size_nm": "0.7"})
    assert ok.status_code == 201 and ok.json()["pixel_size_source"] == "override"


@pytest.mark.parametrize("form, field", [
    ({"kind": "medium"}, "kind"),
    ({"kind": "lowres", "pixel_size_nm": "-1"}, None),
    ({"kind": "lowres", "pixel_size_nm": "nan"}, None),
    ({"kind": "lowres", "pixel_size_nm": "abc"}, "pixel_size_nm"),
    ({}, "kind"),
])
def test_bad_form_fields_are_422(client, form, field):
    r = client.post("/api/v1/images", files={"file": ("s.tif", lowres_scene_tiff())}, data=form)
    body = assert_problem(r, 422)
    if field:
        assert any(field in e["field"] for e in body["errors"])


def test_no_file_part_is_422(client):
    assert_problem(client.post("/api/v1/images", data={"kind": "lowres"}), 422)


def test_upload_over_the_limit_is_413_while_streaming(service, client):
    limit = int(service.env["STEREOTWIN_MAX_UPLOAD_BYTES"])
    blob = os.urandom(limit + 10)
    # Chunked (no Content-Length): refused as the bytes arrive.
    def chunks():
        for i in range(0, len(blob), 1 << 20):
            yield blob[i:i + (1 << 20)]
    boundary = "stereotwinboundary"
    head = (f"--{boundary}\r\nContent-Disposition: form-data; name=\"kind\"\r\n\r\nlowres\r\n"
            f"--{boundary}\r\nContent-Disposition: form-data; name=\"file\"; filename=\"big.tif\"\r\n"
            "Content-Type: application/octet-stream\r\n\r\n").encode()
    tail = f"\r\n--{boundary}--\r\n".encode()

    def body():
        yield head
        yield from chunks()
        yield tail

    r = client.post("/api/v1/images", content=body(), headers={"content-type": f"multipart/form-data; boundary={boundary}"})
    assert assert_problem(r, 413)["code"] == "payload_too_large"
    # Declared Content-Length over the limit: refused before the body is read.
    try:
        r = client.post("/api/v1/images", files={"file": ("big.tif", blob + os.urandom(2 << 20))}, data={"kind": "lowres"})
        assert_problem(r, 413)
    except httpx.WriteError:
        pass  # the server may close the connection before the client has finished sending
    assert service.healthy()


def test_unknown_route_and_method_are_problems(client):
    assert_problem(client.get("/api/v1/nothing-here"), 404)
    assert_problem(client.delete("/api/v1/images"), 405)
    assert_problem(client.get("/api/v1/images/img_missing"), 404)
    assert_problem(client.get("/api/v1/images?limit=0"), 422)


def test_bearer_token(service_factory):
    svc = service_factory(workers=0, STEREOTWIN_API_TOKEN="s3cret-token-0123456789")
    with svc.client() as c:
        r = c.get("/api/v1/images")
        assert_problem(r, 401)
        assert r.headers["www-authenticate"].startswith("Bearer")
        assert_problem(c.get("/api/v1/images", headers={"Authorization": "Bearer wrong"}), 401)
        assert c.get("/api/v1/images", headers={"Authorization": "Bearer s3cret-token-0123456789"}).status_code == 200
        assert c.get("/healthz").status_code == 200 and c.get("/readyz").status_code == 200
    svc.stop()
