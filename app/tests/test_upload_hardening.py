"""Issue 10 rows 3, 4, 6 and 16 in-process: decode budget, scan = read, auth first, one write, timeouts.

The same rows against a real server process (slowloris, a 401 before a 500 MB body,
refusal to start): ``api_tests/test_upload_hardening.py``.
"""

from __future__ import annotations

import asyncio
import io
import os
import re

import numpy as np
import pytest
from fastapi.testclient import TestClient
from pydantic import SecretStr, ValidationError

from app.api import uploads
from app.api.auth import token_accepted
from app.api.decode_budget import DecodeBudget
from app.api.timeouts import BodyTimeoutMiddleware, RequestBodyTimeout
from app.core.config import Settings
from app.main import create_app
from app.problems import Problem
from app.storage import ArtefactStore
from stereotwin import intake
from stereotwin.intake import _gray

TOKEN = "in-process-token-0123456789"


# ---- row 4: tokens ----------------------------------------------------------


@pytest.mark.parametrize("environment", ["development", "production"])
@pytest.mark.parametrize("token", ["", "   ", "\t", "fifteen-chars-x", "sixteen chars ok", "tok\u00e9n-0123456789ab"])
def test_weak_or_malformed_tokens_are_refused(environment, token):
    with pytest.raises(ValidationError, match="STEREOTWIN_API_TOKEN") as err:
        Settings(environment=environment, api_token=token)
    if token.strip():
        assert token not in str(err.value)  # never echoed into a log


def test_empty_token_from_the_environment_is_refused(monkeypatch):
    monkeypatch.setenv("STEREOTWIN_API_TOKEN", "")
    with pytest.raises(ValidationError, match="empty"):
        Settings()
    monkeypatch.setenv("STEREOTWIN_API_TOKEN", "aB3-._~+/aB3-._~+/==")  # RFC 6750 token68, with padding
    assert Settings(environment="production").api_token.get_secret_value() == "aB3-._~+/aB3-._~+/=="


@pytest.mark.parametrize(("header", "ok"), [
    (f"Bearer {TOKEN}", True), (f"bearer  {TOKEN} ", True), ("Bearer", False), ("Bearer ", False),
    ("Bearer \t ", False), ("", False), (TOKEN, False), (f"Basic {TOKEN}", False), (f"Bearer {TOKEN}x", False),
])
def test_token_accepted(header, ok):
    assert token_accepted(SecretStr(TOKEN), header) is ok
    assert token_accepted(None, header) is True  # no token configured: open (development)


# ---- row 6: auth before the body -------------------------------------------


def _call_asgi(app, method: str, path: str, headers=()) -> tuple[int, dict, bytes]:
    """Run one request through ``app`` with a ``receive`` that fails if the body is read."""
    sent = []

    async def receive():
        raise AssertionError(f"{method} {path}: the body was read before the token check")

    async def send(message):
        sent.append(message)

    scope = {"type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1", "method": method, "path": path,
             "raw_path": path.encode(), "root_path": "", "scheme": "http", "query_string": b"",
             "headers": [(b"host", b"test"), (b"content-type", b"application/json"),
                         (b"content-length", b"500000000"), *headers],
             "client": ("127.0.0.1", 1), "server": ("test", 80)}
    asyncio.run(app(scope, receive, send))
    start = next(m for m in sent if m["type"] == "http.response.start")
    body = b"".join(m.get("body", b"") for m in sent if m["type"] == "http.response.body")
    return start["status"], dict(start["headers"]), body


def test_every_api_route_is_401_without_token_and_without_reading_the_body(tmp_path):
    app = create_app(Settings(data_dir=tmp_path / "data", api_token=TOKEN, enable_test_jobs=True))
    checked = 0
    for template, operations in app.openapi()["paths"].items():
        if not template.startswith("/api/v1"):
            continue
        path = re.sub(r"\{[^}]+\}", "0", template)
        for method in (m.upper() for m in operations):
            for headers in ((), ((b"authorization", b"Bearer"),), ((b"authorization", b"Bearer wrong-token"),)):
                status, head, body = _call_asgi(app, method, path, headers)
                assert status == 401, (method, path, status)
                assert head[b"connection"] == b"close" and head[b"www-authenticate"].startswith(b"Bearer")
                assert b"urn:stereotwin:problem:unauthorized" in body
            checked += 1
    assert checked >= 25  # every operation of the API (29 on 2026-12-17), not a few routes
    status, _, _ = _call_asgi(app, "GET", "/api/v1/no-such-route")
    assert status == 401  # unknown paths under /api/v1 do not reveal what exists


# ---- row 16: body timeout ----------------------------------------------------


def test_a_stalled_body_times_out_and_a_finished_one_is_never_timed():
    async def reads_everything(scope, receive, send):
        while (await receive()).get("more_body"):
            pass
        await receive()  # then waits for the disconnect, as an event stream does

    async def run(messages, hang_s):
        queue = list(messages)

        async def receive():
            if queue:
                return queue.pop(0)
            await asyncio.sleep(hang_s)
            return {"type": "http.disconnect"}

        app = BodyTimeoutMiddleware(reads_everything, timeout_s=0.2)
        await app({"type": "http"}, receive, None)

    with pytest.raises(RequestBodyTimeout) as err:
        asyncio.run(run([{"type": "http.request", "body": b"x", "more_body": True}], hang_s=5))
    assert err.value.status_code == 408 and err.value.headers["Connection"] == "close"
    asyncio.run(run([{"type": "http.request", "body": b"x", "more_body": False}], hang_s=0.5))  # no timeout


# ---- row 3: decode budget ------------------------------------------------------


def test_decode_budget_is_first_come_and_answers_413_and_503():
    async def scenario():
        budget = DecodeBudget(100, wait_s=2.0, max_decodes=8)
        with pytest.raises(Problem) as err:
            async with budget.reserve(101):
                pass
        assert err.value.status_code == 413 and err.value.code == "image_too_large_to_decode"
        order, release_a = [], asyncio.Event()

        async def hold(name, nbytes, until, budget=budget):
            async with budget.reserve(nbytes):
                order.append(name)
                await until.wait()

        release_b, release_c = asyncio.Event(), asyncio.Event()
        a = asyncio.create_task(hold("a", 50, release_a))
        await asyncio.sleep(0.01)
        b = asyncio.create_task(hold("b", 95, release_b))
        await asyncio.sleep(0.01)
        c = asyncio.create_task(hold("c", 10, release_c))  # fits, but queues behind b
        await asyncio.sleep(0.05)
        assert order == ["a"] and budget.available_bytes == 50
        release_a.set()
        await asyncio.sleep(0.05)
        assert order == ["a", "b"] and budget.available_bytes == 5
        release_b.set()
        await asyncio.sleep(0.05)
        assert order == ["a", "b", "c"]
        release_c.set()
        await asyncio.gather(a, b, c)
        assert budget.available_bytes == 100

        busy = DecodeBudget(100, wait_s=0.1)
        hold_all = asyncio.Event()
        holder = asyncio.create_task(hold("h", 100, hold_all, busy))
        await asyncio.sleep(0.01)
        with pytest.raises(Problem) as err:
            async with busy.reserve(1):
                pass
        assert err.value.status_code == 503 and err.value.headers["Retry-After"] == "1"
        waiter = asyncio.create_task(hold("w", 30, asyncio.Event(), busy))
        await asyncio.sleep(0.01)
        waiter.cancel()  # a client that goes away while waiting takes nothing with it
        with pytest.raises(asyncio.CancelledError):
            await waiter
        hold_all.set()
        await holder
        assert busy.available_bytes == 100 and not busy._waiters

        one_at_a_time = DecodeBudget(100, wait_s=2.0, max_decodes=1)  # a decode per CPU, whatever the bytes
        first, second = asyncio.Event(), asyncio.Event()
        order.clear()
        tasks = [asyncio.create_task(hold(n, 10, e, one_at_a_time)) for n, e in (("1", first), ("2", second))]
        await asyncio.sleep(0.05)
        assert order == ["1"] and one_at_a_time.in_flight == 1
        first.set()
        await asyncio.sleep(0.05)
        assert order == ["1", "2"]
        second.set()
        await asyncio.gather(*tasks)
        assert one_at_a_time.in_flight == 0 and one_at_a_time.available_bytes == 100

    asyncio.run(scenario())


def test_decode_cost_bounds_the_decoded_samples():
    grey = intake.ImageInfo("png", 8000, 8000, "uint8", None, 1)
    rgb = intake.ImageInfo("png", 8000, 8000, "uint8", None, 3)
    tiff = intake.ImageInfo("tiff", 8000, 8000, "float32", None, 1)
    assert 2 * 64e6 < intake.decode_cost_bytes(grey) < 200e6  # native samples, never float32 / float64 copies
    assert intake.decode_cost_bytes(rgb) > 5 * 64e6  # Pillow's 4-byte colour buffer + the RGB array
    assert 2 * 256e6 < intake.decode_cost_bytes(tiff) < 600e6


# ---- row 3: scan_image accepts and rejects what read_image does -------------------


def _png(arr: np.ndarray, mode: str | None = None) -> bytes:
    from PIL import Image

    img = Image.fromarray(arr) if mode is None else Image.fromarray(arr).convert(mode)
    buf = io.BytesIO()
    img.save(buf, format="PNG")
    return buf.getvalue()


def _tiff(arr: np.ndarray) -> bytes:
    import tifffile

    buf = io.BytesIO()
    tifffile.imwrite(buf, arr)
    return buf.getvalue()


def _cases() -> dict[str, bytes]:
    rng = np.random.default_rng(0)
    u8 = rng.integers(0, 255, (61, 53), dtype=np.uint8)
    rgb = rng.integers(0, 255, (61, 53, 3), dtype=np.uint8)
    f32 = rng.normal(size=(61, 53)).astype(np.float32)
    nan_late = f32.copy()
    nan_late[50:, 3] = np.nan  # only in a late block
    big = rng.normal(size=(61, 53))
    big[40, 7] = 1e39  # finite in float64, infinite in float32
    almost_constant = np.ones((61, 53))
    almost_constant[30, 30] += 1e-12  # distinct in float64, equal in float32
    return {
        "u8 png": _png(u8), "u16 tiff": _tiff(rng.integers(0, 60000, (61, 53), dtype=np.uint16)),
        "grey as rgb png": _png(np.repeat(u8[..., None], 3, axis=2)), "rgb png": _png(rgb),
        "rgba palette png": _png(rgb, "P"), "grey+alpha png": _png(u8, "LA"), "f32 tiff": _tiff(f32),
        "nan in a late block": _tiff(nan_late), "float32 overflow": _tiff(big),
        "constant": _png(np.full((61, 53), 7, np.uint8)), "constant in float32": _tiff(almost_constant),
        "5-channel tiff": _tiff(rng.integers(0, 255, (61, 53, 5), dtype=np.uint8)),
    }


@pytest.mark.parametrize("case", list(_cases()))
def test_scan_image_agrees_with_read_image(case, monkeypatch):
    monkeypatch.setattr(_gray, "BLOCK_BYTES", 4 * 53 * 8)  # blocks of 8 rows: many blocks
    data = _cases()[case]
    try:
        expected = intake.read_image(data, pixel_size_nm=0.5)
    except Exception as exc:
        expected = exc
    try:
        scan = intake.scan_image(data, pixel_size_nm=0.5, preview_side_px=16)
    except Exception as exc:
        assert isinstance(expected, Exception), f"{case}: scan refused what read accepts: {exc}"
        assert type(exc) is type(expected) and str(exc) == str(expected)
        return
    assert not isinstance(expected, Exception), f"{case}: scan accepted what read refuses: {expected}"
    assert scan.info == expected.info and scan.pixel_size_nm == expected.pixel_size_nm
    k = scan.bin_px
    assert k == 61 // 16
    ref = np.array([[expected.data[i:i + k, j:j + k].mean(dtype=np.float64) for j in range(0, 53, k)]
                    for i in range(0, 61, k)])
    np.testing.assert_allclose(scan.preview, ref, rtol=1e-6)


@pytest.mark.parametrize("samples", [1, 3], ids=["grey 16-bit", "rgb 8-bit"])
def test_scan_image_peak_memory_is_bounded_by_decode_cost(samples):
    """The traced peak of a 2000 x 2000 scan: within the budget and far from a float copy.

    tracemalloc sees numpy's buffers (the decoded samples, the row blocks, the preview),
    not Pillow's own C buffer, which :func:`decode_cost_bytes` also counts. The old path
    held the samples, a float32 image and a float64 copy of it (> 3 x the samples here).
    """
    import tracemalloc

    rng = np.random.default_rng(1)
    if samples == 1:
        data = _png(rng.integers(0, 60000, (2000, 2000), dtype=np.uint16))
    else:
        data = _png(rng.integers(0, 255, (2000, 2000, 3), dtype=np.uint8))
    info = intake.probe_image(data)
    assert (info.dtype, info.samples_per_pixel) == ("uint16" if samples == 1 else "uint8", samples)
    sample_bytes = 2000 * 2000 * samples * np.dtype(info.dtype).itemsize
    float32_image_bytes = 2000 * 2000 * 4
    tracemalloc.start()
    try:
        scan = intake.scan_image(data, pixel_size_nm=1.0, preview_side_px=250)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert scan.preview.shape == (250, 250)
    assert peak <= intake.decode_cost_bytes(info)
    assert peak < 3 * sample_bytes
    assert peak < sample_bytes + float32_image_bytes  # read_image's floor: never a whole float32 image


# ---- row 16: one write, off the loop; row 3: a thumbnail from the preview --------


def _on_event_loop() -> bool:
    try:
        asyncio.get_running_loop()
    except RuntimeError:
        return False
    return True


def test_upload_is_written_once_off_the_event_loop(tmp_path, monkeypatch):
    calls = {"write_bytes": 0, "on_loop": []}
    inode = {}
    real_write, real_finish, real_fsync = uploads._FileSink.write, uploads._FileSink.finish, os.fsync

    def write(self, data):
        calls["write_bytes"] += len(data)
        calls["on_loop"].append(_on_event_loop())
        real_write(self, data)

    def finish(self):
        path = real_finish(self)
        inode["tmp"] = os.stat(path).st_ino
        return path

    def fsync(fd):
        calls["on_loop"].append(_on_event_loop())
        real_fsync(fd)

    def no_copy(*args, **kwargs):
        raise AssertionError("the upload was copied instead of renamed")

    monkeypatch.setattr(uploads._FileSink, "write", write)
    monkeypatch.setattr(uploads._FileSink, "finish", finish)
    monkeypatch.setattr(os, "fsync", fsync)
    monkeypatch.setattr(ArtefactStore, "put_file", no_copy)
    monkeypatch.setattr("starlette.formparsers.MultiPartParser.parse", no_copy)  # no Starlette spooling
    rng = np.random.default_rng(1)
    png = _png(rng.integers(0, 255, (700, 900), dtype=np.uint8))
    settings = Settings(data_dir=tmp_path / "data")
    with TestClient(create_app(settings)) as c:
        r = c.post("/api/v1/images", files={"file": ("a.png", png, "image/png")},
                   data={"kind": "lowres", "pixel_size_nm": "0.5"})
        assert r.status_code == 201, r.text
        store = c.app.state.services.store
        image = r.json()
        thumb = c.get(image["thumbnail_url"])
    assert calls["write_bytes"] == len(png) and not any(calls["on_loop"])
    [original] = [p for p in store.root.rglob("*.png") if p.stat().st_size == len(png)]
    assert original.stat().st_ino == inode["tmp"]  # renamed into the store, not rewritten
    assert original.read_bytes() == png and image["sha256"] == __import__("hashlib").sha256(png).hexdigest()
    assert list(store.tmp_dir.iterdir()) == []
    from PIL import Image

    width, height = Image.open(io.BytesIO(thumb.content)).size
    assert width == 256 and abs(height - 700 * 256 / 900) <= 1  # binned edge boxes may add a row


def test_upload_form_errors(tmp_path):
    settings = Settings(data_dir=tmp_path / "data", max_upload_bytes=50_000)
    png = _png(np.add.outer(np.arange(300), np.arange(300)).astype(np.uint8))  # compresses to a few kB
    with TestClient(create_app(settings)) as c:
        tmp_dir = c.app.state.services.store.tmp_dir
        r = c.post("/api/v1/images", data={"pixel_size_nm": "0.5"})
        assert r.status_code == 422 and {e["field"] for e in r.json()["errors"]} == {"file", "kind"}
        r = c.post("/api/v1/images", files={"file": ("a.png", png)}, data={"kind": "sideways"})
        assert r.status_code == 422 and [e["field"] for e in r.json()["errors"]] == ["kind"]
        r = c.post("/api/v1/images", content=b"--b\r\ngarbage", headers={"Content-Type": "multipart/form-data; boundary=b"})
        assert r.status_code == 400 and r.json()["code"] == "invalid_multipart"
        body = (b'--b\r\nContent-Disposition: form-data; name="file"; filename="a"\r\n\r\nx\r\n'
                b'--b\r\nContent-Disposition: form-data; name="file"; filename="b"\r\n\r\ny\r\n--b--\r\n')
        r = c.post("/api/v1/images", content=body, headers={"Content-Type": "multipart/form-data; boundary=b"})
        assert r.status_code == 400 and "more than one" in r.json()["detail"]
        cut = b'--b\r\nContent-Disposition: form-data; name="file"; filename="a.png"\r\n\r\n' + png[:2000]
        r = c.post("/api/v1/images", content=cut, headers={"Content-Type": "multipart/form-data; boundary=b"})
        assert r.status_code == 400 and "closing boundary" in r.json()["detail"]  # not a silently cut file
        r = c.post("/api/v1/images", files={"file": ("big.bin", b"\0" * 60_000)}, data={"kind": "lowres"})
        assert r.status_code == 413 and r.json()["code"] == "payload_too_large"
        r = c.post("/api/v1/images/probe", files={"file": ("a.png", png)})
        assert r.status_code == 200 and r.json()["width"] == 300 and r.json()["size_bytes"] == len(png)
        assert list(tmp_dir.iterdir()) == []  # nothing half-written, whatever the error
        assert c.get("/api/v1/images").json()["count"] == 0
