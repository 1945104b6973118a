"""Infrastructure faults against the real API process (issue 10, rows 5, 7, 8).

The in-process suites (app/tests/test_db_faults.py, app/tests/test_storage_faults.py)
cover every route; these tests make the same faults for a uvicorn process started by
``service_factory``: an exclusive SQLite lock held by another process, a corrupted
database file, and a data directory on a small tmpfs that is full. Each checks the
status, the problem type, that ``/healthz`` answers, and that nothing was lost or left
half-written.
"""

from __future__ import annotations

import os
import shutil
import signal
import sqlite3
import subprocess
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import httpx
import pytest

from api_tests import conftest
from api_tests.conftest import assert_problem
from api_tests.images import lowres_scene_tiff

BUSY_TIMEOUT_MS = 2000
HEALTHZ_BOUND_S = BUSY_TIMEOUT_MS / 2000  # an event loop blocked on the lock would take the whole timeout
MiB = 1 << 20


def problem(r: httpx.Response, status: int, code: str) -> dict:
    body = assert_problem(r, status)
    assert body["code"] == code and body["type"].endswith(code), body
    return body


def stop_api(svc) -> None:
    svc.api.send_signal(signal.SIGTERM)
    svc.api.wait(timeout=15)


def wait_live(base_url: str, proc: subprocess.Popen, *, timeout_s: float = 30.0, log: Path | None = None) -> None:
    """Poll ``/healthz`` (the process is up) where ``/readyz`` cannot be 200 (the database is at fault)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        assert proc.poll() is None, (log.read_text()[-3000:] if log is not None else "the API exited")
        try:
            if httpx.get(base_url + "/healthz", timeout=1).status_code == 200:
                return
        except httpx.TransportError:
            pass
        time.sleep(0.1)
    raise AssertionError(f"the API did not answer /healthz in {timeout_s:.0f} s")


def start_api_degraded(svc, monkeypatch) -> None:
    """Start the service's API process and wait until it is live, not until it is ready."""
    with monkeypatch.context() as m:
        m.setattr(conftest, "wait_ready", wait_live)
        svc.start_api()


@contextmanager
def exclusive_lock(db_file: Path):
    """Hold SQLite's exclusive file lock from another process's connection (as a stuck
    writer or a backup tool in exclusive locking mode would); WAL readers then wait out
    their busy timeout. The lock can only be taken while no other connection is open."""
    conn = sqlite3.connect(db_file, isolation_level=None, timeout=5)
    try:
        conn.execute("PRAGMA locking_mode=EXCLUSIVE")
        conn.execute("BEGIN EXCLUSIVE")
        conn.execute("UPDATE jobs SET message = message")
        yield
        conn.execute("ROLLBACK")
    finally:
        conn.close()


def test_locked_database_gives_503_with_retry_after_while_healthz_stays_live(service_factory, monkeypatch):
    svc = service_factory(workers=0, STEREOTWIN_SQLITE_BUSY_TIMEOUT_MS=BUSY_TIMEOUT_MS)
    with svc.client() as c:
        job_id = c.post("/api/v1/jobs/noop", json={"count": 1}).json()["data"][0]
        before = c.get(f"/api/v1/jobs/{job_id}").json()
    # The API's idle pooled connections hold SQLite's shared lock: take the lock while it is
    # down, then start it again (a restart during a backup); it starts degraded.
    stop_api(svc)
    answer = {}
    with exclusive_lock(svc.data_dir / "stereotwin.db"):
        start_api_degraded(svc, monkeypatch)
        with svc.client() as c:

            def get_job():
                t0 = time.perf_counter()
                answer["r"] = c.get(f"/api/v1/jobs/{job_id}")
                answer["s"] = time.perf_counter() - t0

            stalled = threading.Thread(target=get_job)
            stalled.start()
            time.sleep(0.3)  # the request now waits on the lock in the API's thread pool
            health_s = []
            for _ in range(5):
                t0 = time.perf_counter()
                assert c.get("/healthz").status_code == 200
                health_s.append(time.perf_counter() - t0)
            stalled.join(10)
    assert max(health_s) < HEALTHZ_BOUND_S, health_s  # the event loop was free while the GET waited
    body = problem(answer["r"], 503, "database_busy")
    assert answer["r"].headers["retry-after"] == "1" and "locked" in body["detail"]
    assert answer["s"] >= 0.8 * BUSY_TIMEOUT_MS / 1000  # it waited out the configured timeout, no longer
    with svc.client() as c:  # the lock is gone: the same process serves again, the job as it was
        assert c.get(f"/api/v1/jobs/{job_id}").json() == before
        assert c.get("/readyz").status_code == 200


def _corrupt(db_file: Path) -> None:
    with open(db_file, "r+b") as fh:
        fh.write(os.urandom(100))  # the header: "file is not a database"
    for suffix in ("-wal", "-shm"):
        db_file.with_name(db_file.name + suffix).unlink(missing_ok=True)


ROUTES = [("GET", "/api/v1/jobs"), ("GET", "/api/v1/jobs/{job}"), ("POST", "/api/v1/jobs/{job}/cancel"),
          ("GET", "/api/v1/images"), ("GET", "/api/v1/models/mdl_x"), ("POST", "/api/v1/jobs/noop")]


def test_corrupted_database_gives_503_naming_the_fault_and_healthz_200(service_factory, monkeypatch):
    svc = service_factory(workers=0)
    with svc.client() as c:
        job_id = c.post("/api/v1/jobs/noop", json={"count": 1}).json()["data"][0]
    stop_api(svc)
    db_file = svc.data_dir / "stereotwin.db"
    pristine = db_file.read_bytes()
    _corrupt(db_file)
    corrupted = db_file.read_bytes()
    start_api_degraded(svc, monkeypatch)
    with svc.client() as c:
        assert c.get("/healthz").status_code == 200
        assert problem(c.get("/readyz"), 503, "not_ready")["checks"]["database"].startswith("corrupt")
        for method, path in ROUTES:
            r = c.request(method, path.format(job=job_id), json={"count": 1} if method == "POST" else None)
            body = problem(r, 503, "database_corrupt")
            assert "corrupted" in body["detail"] and "file is not a database" in body["detail"]
            assert "retry-after" not in r.headers  # waiting does not help; restoring does
            assert str(svc.data_dir) not in r.text
    stop_api(svc)
    assert db_file.read_bytes() == corrupted  # nothing was written over the evidence
    db_file.write_bytes(pristine)  # restored from the "backup": the job is there again
    svc.start_api()
    with svc.client() as c:
        assert c.get(f"/api/v1/jobs/{job_id}").json()["state"] == "queued"


def files_under(path: Path) -> list[str]:
    return sorted(p.relative_to(path).as_posix() for p in path.rglob("*") if p.is_file())


def upload(c: httpx.Client, name: str, content: bytes) -> httpx.Response:
    return c.post("/api/v1/images", files={"file": (name, content, "image/tiff")},
                  data={"kind": "lowres", "pixel_size_nm": "1.0"})


def test_upload_to_a_full_data_dir_is_507_and_leaves_nothing(service_factory, tmp_path):
    data = tmp_path / "data"
    data.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=8m", "tmpfs", str(data)], capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here (needs root or CAP_SYS_ADMIN): {r.stderr.strip()}")
    svc = None
    try:
        # the whole data directory (database included) on the tmpfs; no free-space floor, so the
        # upload meets the real ENOSPC instead of the readiness check
        svc = service_factory(workers=0, STEREOTWIN_DATA_DIR=data, STEREOTWIN_MIN_FREE_DISK_BYTES=0)
        with svc.client() as c:
            assert upload(c, "first.tif", lowres_scene_tiff(shape=(128, 128), n_particles=2)).status_code == 201
            images_before = c.get("/api/v1/images").json()["count"]
            artefacts_before = files_under(data / "artefacts")
            filler = data / "filler"
            filler.write_bytes(b"\0" * (shutil.disk_usage(data).free - 1 * MiB))

            body = problem(upload(c, "big.tif", b"\x01" * (3 * MiB)), 507, "storage_full")
            assert "full" in body["detail"] and str(data) not in body["detail"]
            assert files_under(data / "tmp") == []  # the partial upload is gone ...
            assert files_under(data / "artefacts") == artefacts_before  # ... nothing half-stored
            assert c.get("/api/v1/images").json()["count"] == images_before  # and no row
            assert c.get("/healthz").status_code == 200

            filler.unlink()  # space is back: the service works without cleaning up by hand
            assert upload(c, "again.tif", lowres_scene_tiff(shape=(128, 128), n_particles=2)).status_code == 201
            assert c.get("/api/v1/images").json()["count"] == images_before + 1
    finally:
        if svc is not None:
            svc.stop()
        subprocess.run(["umount", "-l", str(data)], check=False)
