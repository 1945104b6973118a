"""Database faults answered as 503 problem+json, never 500, with nothing lost (issue 10 rows 5, 8, 10).

A lock held by another process (an exclusive SQLite lock), a corrupted file, and integers
beyond what SQL stores; plus the classification of the drivers' error codes.
"""

import os
import sqlite3
import threading
import time
from types import SimpleNamespace

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import exc as sa_exc

from app.core.config import Settings
from app.core.db import Database, DatabaseFault, classify_fault
from app.main import create_app

BUSY_TIMEOUT_MS = 3000
HEALTHZ_BOUND_S = BUSY_TIMEOUT_MS / 3000  # a loop blocked on the lock would take the whole timeout


def problem(r, status: int, code: str) -> dict:
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith("application/problem+json")
    body = r.json()
    assert body["code"] == code and body["type"].endswith(code) and body["status"] == status
    return body


@pytest.fixture
def client(tmp_path):
    settings = Settings(data_dir=tmp_path / "data", enable_test_jobs=True, sqlite_busy_timeout_ms=BUSY_TIMEOUT_MS)
    with TestClient(create_app(settings), raise_server_exceptions=False) as c:
        yield c


def _lock_exclusively(db_file, release: threading.Event, locked: threading.Event) -> None:
    """Another connection takes SQLite's exclusive file lock (as a stuck writer or a
    backup tool in exclusive locking mode would) and keeps it until ``release`` is set;
    readers then wait out the busy timeout, WAL mode or not."""
    conn = sqlite3.connect(db_file, isolation_level=None)
    conn.execute("PRAGMA locking_mode=EXCLUSIVE")
    conn.execute("BEGIN EXCLUSIVE")
    conn.execute("UPDATE jobs SET message = message")
    locked.set()
    release.wait(30)
    conn.execute("ROLLBACK")
    conn.close()


def test_locked_database_gives_503_while_healthz_stays_live(client):
    job_id = client.post("/api/v1/jobs/noop", json={"count": 1}).json()["data"][0]
    before = client.get(f"/api/v1/jobs/{job_id}").json()
    db_file = client.app.state.services.settings.data_dir / "stereotwin.db"
    release, locked = threading.Event(), threading.Event()
    # The exclusive lock needs no other open connection (as when the API's pool has
    # been recycled); the API's next requests open new ones and wait on the lock.
    client.app.state.services.db.engine.dispose()
    locker = threading.Thread(target=_lock_exclusively, args=(db_file, release, locked))
    locker.start()
    try:
        assert locked.wait(5)
        answers = {}

        def call(name, method, path):
            t0 = time.perf_counter()
            answers[name] = (client.request(method, path), time.perf_counter() - t0)

        stalled = [threading.Thread(target=call, args=("get", "GET", f"/api/v1/jobs/{job_id}")),
                   threading.Thread(target=call, args=("cancel", "POST", f"/api/v1/jobs/{job_id}/cancel"))]
        for t in stalled:
            t.start()
        time.sleep(0.3)  # both requests now wait on the lock in the thread pool
        health_s = []
        for _ in range(5):
            t0 = time.perf_counter()
            assert client.get("/healthz").status_code == 200
            health_s.append(time.perf_counter() - t0)
        for t in stalled:
            t.join(10)
    finally:
        release.set()
        locker.join(10)
    assert max(health_s) < HEALTHZ_BOUND_S, health_s  # the loop was free while both routes waited
    for name in ("get", "cancel"):
        r, elapsed = answers[name]
        body = problem(r, 503, "database_busy")
        assert r.headers["retry-after"] == "1"
        assert "locked" in body["detail"] and elapsed >= 0.8 * BUSY_TIMEOUT_MS / 1000
    after = client.get(f"/api/v1/jobs/{job_id}").json()
    assert after == before  # the refused cancel changed nothing
    assert client.post(f"/api/v1/jobs/{job_id}/cancel").json()["state"] == "cancelled"


def test_event_stream_reads_off_the_loop_and_ends_with_an_error_event_on_a_lock(client):
    job_id = client.post("/api/v1/jobs/noop", json={"count": 1}).json()["data"][0]
    db_file = client.app.state.services.settings.data_dir / "stereotwin.db"
    release, locked = threading.Event(), threading.Event()
    out = {}

    def stream():
        with client.stream("GET", f"/api/v1/jobs/{job_id}/events") as r:
            out["status"] = r.status_code
            out["text"] = "".join(r.iter_text())

    reader = threading.Thread(target=stream)
    reader.start()
    time.sleep(0.5)  # the stream polls a queued job
    client.app.state.services.db.engine.dispose()  # see the test above
    locker = threading.Thread(target=_lock_exclusively, args=(db_file, release, locked))
    locker.start()
    try:
        assert locked.wait(5)
        t0 = time.perf_counter()
        assert client.get("/healthz").status_code == 200
        assert time.perf_counter() - t0 < HEALTHZ_BOUND_S
        reader.join(10)
    finally:
        release.set()
        locker.join(10)
    assert out["status"] == 200
    assert "event: error" in out["text"] and "database_busy" in out["text"] and "retry: 1000" in out["text"]


def _corrupt(db_file) -> None:
    with open(db_file, "r+b") as fh:
        fh.write(os.urandom(100))  # the header: "file is not a database"
    for suffix in ("-wal", "-shm"):
        db_file.with_name(db_file.name + suffix).unlink(missing_ok=True)


ROUTES = [("GET", "/api/v1/jobs"), ("GET", "/api/v1/jobs/job_x"), ("GET", "/api/v1/jobs/job_x/events"),
          ("POST", "/api/v1/jobs/job_x/cancel"), ("GET", "/api/v1/images"), ("GET", "/api/v1/images/img_x/file"),
          ("GET", "/api/v1/segmentations"), ("GET", "/api/v1/models/mdl_x"), ("GET", "/api/v1/twinsets/tws_x"),
          ("POST", "/api/v1/jobs/noop")]


def test_corrupted_database_gives_503_naming_the_fault_on_every_route(tmp_path):
    settings = Settings(data_dir=tmp_path / "data", enable_test_jobs=True)
    with TestClient(create_app(settings)) as c:  # creates and migrates the database
        job_id = c.post("/api/v1/jobs/noop", json={"count": 1}).json()["data"][0]
    db_file = settings.data_dir / "stereotwin.db"
    pristine = db_file.read_bytes()
    _corrupt(db_file)
    corrupted = db_file.read_bytes()
    with TestClient(create_app(settings), raise_server_exceptions=False) as c:  # starts, degraded
        assert c.get("/healthz").status_code == 200
        body = problem(c.get("/readyz"), 503, "not_ready")
        assert body["checks"]["database"].startswith("corrupt")
        for method, path in ROUTES:
            body = problem(c.request(method, path, json={} if method == "POST" else None), 503, "database_corrupt")
            assert "corrupted" in body["detail"] and "file is not a database" in body["detail"]
            assert str(tmp_path) not in body["detail"]
    assert db_file.read_bytes() == corrupted  # nothing was written over the evidence
    db_file.write_bytes(pristine)  # restored from the "backup": everything is there again
    with TestClient(create_app(settings)) as c:
        assert c.get(f"/api/v1/jobs/{job_id}").json()["state"] == "queued"
        assert c.get("/readyz").status_code == 200


def test_malformed_pages_are_classified_as_corrupt(tmp_path):
    path = tmp_path / "m.db"
    conn = sqlite3.connect(path, isolation_level=None)
    conn.execute("CREATE TABLE t (x TEXT)")
    conn.execute("BEGIN")
    conn.executemany("INSERT INTO t VALUES (?)", [("x" * 100,)] * 2000)
    conn.execute("COMMIT")
    conn.close()
    with open(path, "r+b") as fh:
        fh.seek(4096)
        fh.write(os.urandom(16384))
    db = Database(f"sqlite:///{path}")
    try:
        with pytest.raises(DatabaseFault) as info:
            with db.read() as c:
                c.exec_driver_sql("SELECT count(*) FROM t").all()
        assert info.value.kind == "corrupt" and "malformed" in info.value.reason
        assert info.value.retry_after_s is None
    finally:
        db.dispose()


class _PgError(Exception):
    def __init__(self, sqlstate):
        super().__init__("postgres said no")
        self.sqlstate = sqlstate


@pytest.mark.parametrize("sqlstate, kind", [("55P03", "busy"), ("57014", "busy"), ("40P01", "busy"),
                                            ("53100", "full"), ("08006", "unavailable"), ("57P01", "unavailable"),
                                            ("XX001", "corrupt"), ("23505", None), ("42P01", None)])
def test_postgres_sqlstates(sqlstate, kind):
    wrapped = sa_exc.OperationalError("SELECT 1", {}, _PgError(sqlstate))
    fault = classify_fault(wrapped)
    assert (fault.kind if fault else None) == kind


def test_bugs_are_not_faults():
    syntax = sqlite3.connect(":memory:")
    with pytest.raises(sqlite3.OperationalError) as info:
        syntax.execute("SELEC 1")
    assert classify_fault(info.value) is None
    assert classify_fault(ValueError("x")) is None
    assert classify_fault(sa_exc.TimeoutError("QueuePool limit")).kind == "busy"
    assert classify_fault(SimpleNamespace()) is None


@pytest.mark.parametrize("query", ["offset=9223372036854775808", "offset=-1", "limit=0", "limit=1001",
                                   "offset=" + "9" * 40])
def test_out_of_range_paging_is_422(client, query):
    problem(client.get(f"/api/v1/jobs?{query}"), 422, "validation_error")


def test_largest_offset_is_an_empty_page(client):
    r = client.get("/api/v1/jobs?offset=9223372036854775807")
    assert r.status_code == 200 and r.json()["data"] == []


@pytest.mark.parametrize("last_event_id", ["9" * 30, "9223372036854775808", "-1", "abc", "1e3", "0x10", " 12 3"])
def test_bad_last_event_id_is_422(client, last_event_id):
    job_id = client.post("/api/v1/jobs/noop", json={"count": 1}).json()["data"][0]
    r = client.get(f"/api/v1/jobs/{job_id}/events", headers={"Last-Event-ID": last_event_id})
    assert r.status_code == 422 and r.json()["code"] in ("bad_last_event_id", "validation_error")


def test_huge_after_is_422_and_a_valid_id_streams(client):
    job_id = client.post("/api/v1/jobs/noop", json={"count": 1}).json()["data"][0]
    problem(client.get(f"/api/v1/jobs/{job_id}/events?after=9223372036854775808"), 422, "validation_error")
    client.post(f"/api/v1/jobs/{job_id}/cancel")
    r = client.get(f"/api/v1/jobs/{job_id}/events", headers={"Last-Event-ID": "9223372036854775807"})
    assert r.status_code == 200 and "event: state" in r.text
