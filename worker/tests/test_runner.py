"""The runner's contract: results only under the lease, clean failure, release, cancel."""

from __future__ import annotations

import threading
import time

import pytest
from sqlalchemy import select, update

from app.core.config import Settings
from app.schema import artefacts, jobs
from app.storage import record
from stereotwin.errors import ParameterError
from worker.errors import InputCorrupt, InputMissing
from worker.runner import JobOutcome, Worker


@pytest.fixture
def settings(tmp_path):
    return Settings(data_dir=tmp_path / "data", lease_seconds=2, heartbeat_seconds=0.2, poll_seconds=0.02,
                    retry_backoff_seconds=0, enable_test_jobs=True)


def make_worker(settings, handler):
    return Worker(settings, handlers={"t": handler}, worker_id="test-worker")


def enqueue(worker, **params):
    with worker.services.db.write() as conn:
        return worker.services.queue.enqueue(conn, "t", params)


def job(worker, job_id):
    return worker.services.queue.get(job_id)


def artefact_rows(worker):
    with worker.services.db.read() as conn:
        return conn.execute(select(artefacts)).all()


def files_in_store(worker):
    store = worker.services.store
    return [p for p in store.root.rglob("*") if p.is_file() and store.tmp_dir not in p.parents]


def storing_handler(ctx):
    stored = ctx.store_bytes(b"result bytes", ".bin")
    ctx.progress(0.5, "half", force=True)

    def write(conn):
        record(conn, stored, owner_type="test", owner_id=ctx.job_id, name="out.bin", media_type="application/octet-stream")

    return JobOutcome(result={"ok": True}, write=write)


def test_success_commits_result_and_files_together(settings):
    w = make_worker(settings, storing_handler)
    job_id = enqueue(w)
    assert w.run_one(w.services.queue.claim(w.worker_id)) == "succeeded"
    row = job(w, job_id)
    assert row.state == "succeeded" and row.result == {"ok": True} and row.progress == 1.0
    assert [a.owner_id for a in artefact_rows(w)] == [job_id] and len(files_in_store(w)) == 1


def test_lost_lease_writes_nothing_and_removes_files(settings):
    def thief(ctx):
        out = storing_handler(ctx)
        with ctx.services.db.write() as conn:  # another worker took the job meanwhile
            conn.execute(update(jobs).where(jobs.c.id == ctx.job_id).values(lease_token="someone-else"))
        return out

    w = make_worker(settings, thief)
    job_id = enqueue(w)
    assert w.run_one(w.services.queue.claim(w.worker_id)) == "lease_lost"
    assert job(w, job_id).result is None and artefact_rows(w) == [] and files_in_store(w) == []


def test_failed_result_write_rolls_back(settings):
    def bad_write(ctx):
        stored = ctx.store_bytes(b"x", ".bin")

        def write(conn):
            record(conn, stored, owner_type="test", owner_id=ctx.job_id, name="a", media_type="x")
            raise OSError("disk full")

        return JobOutcome(result={}, write=write)

    w = make_worker(settings, bad_write)
    job_id = enqueue(w)
    assert w.run_one(w.services.queue.claim(w.worker_id)) == "error"
    row = job(w, job_id)
    assert row.state == "queued" and "disk full" in row.error
    assert artefact_rows(w) == [] and files_in_store(w) == []


def test_errors_retry_and_input_errors_do_not(settings):
    def crash(ctx):
        raise RuntimeError("transient")

    def reject(ctx):
        raise ParameterError("steps must be positive")

    w = make_worker(settings, crash)
    a = enqueue(w)
    assert w.run_one(w.services.queue.claim(w.worker_id)) == "error->queued"
    assert job(w, a).error == "RuntimeError: transient"
    w.handlers["t"] = reject
    b = enqueue(w)
    w.services.queue.cancel(a)
    assert w.run_one(w.services.queue.claim(w.worker_id)) == "failed"
    row = job(w, b)
    assert row.state == "failed" and row.attempts == 1 and "steps must be positive" in row.error


def test_shutdown_releases_and_cancel_acknowledges(settings):
    started = threading.Event()

    def slow(ctx):
        started.set()
        ctx.sleep(30)
        return JobOutcome()

    w = make_worker(settings, slow)
    job_id = enqueue(w)
    lease = w.services.queue.claim(w.worker_id)
    threading.Timer(0.2, w.stop).start()
    t0 = time.monotonic()
    assert w.run_one(lease) == "released" and time.monotonic() - t0 < 2
    assert job(w, job_id).state == "queued" and job(w, job_id).attempts == 0

    w.shutdown.clear()
    lease = w.services.queue.claim(w.worker_id)
    threading.Timer(0.2, w.services.queue.cancel, args=(job_id,)).start()
    t0 = time.monotonic()
    assert w.run_one(lease) == "cancelled"
    assert time.monotonic() - t0 < 1.5  # one heartbeat (0.2 s) after the request
    assert job(w, job_id).state == "cancelled"


def test_run_loop_drains_queue_and_stops(settings):
    w = make_worker(settings, storing_handler)
    ids = [enqueue(w) for _ in range(5)]
    t = threading.Thread(target=w.run)
    t.start()
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline and any(job(w, i).state != "succeeded" for i in ids):
        time.sleep(0.05)
    w.stop()
    t.join(10)
    assert not t.is_alive()
    assert all(job(Worker(settings, handlers={}), i).state == "succeeded" for i in ids)


def test_result_finished_during_shutdown_is_committed(settings):
    def finishes_late(ctx):
        out = storing_handler(ctx)
        ctx._shutdown.set()  # SIGTERM arrives after the work is done
        return out

    w = make_worker(settings, finishes_late)
    job_id = enqueue(w)
    assert w.run_one(w.services.queue.claim(w.worker_id)) == "succeeded"
    assert job(w, job_id).state == "succeeded" and len(artefact_rows(w)) == 1


@pytest.mark.parametrize("raised, words", [
    (MemoryError("Unable to allocate 1.61 TiB"), "out_of_memory: the job needs more memory"),
    (InputMissing("the stored file 'radial.npz' of segmentation seg_1 is missing from the store"), "input_missing"),
    (InputCorrupt("the stored file 'original' of image img_1 no longer matches its SHA-256"), "input_corrupt"),
])
def test_deterministic_errors_fail_at_once_and_keep_no_files(settings, raised, words):
    def doomed(ctx):
        ctx.store_bytes(b"partial result", ".bin")
        ctx.checkpoint_path.write_bytes(b"checkpoint")
        raise raised

    w = make_worker(settings, doomed)
    job_id = enqueue(w)
    assert w.run_one(w.services.queue.claim(w.worker_id)) == "failed"
    row = job(w, job_id)
    assert row.state == "failed" and row.attempts == 1 and row.error.startswith(words)
    assert "not retried" in row.message
    assert files_in_store(w) == [] and not (settings.checkpoint_dir / job_id).exists()


def test_time_limit_stops_the_job_and_fails_it_in_words(tmp_path):
    settings = Settings(data_dir=tmp_path / "data", lease_seconds=2, heartbeat_seconds=0.2, poll_seconds=0.02,
                        noop_time_limit_s=0.5)

    def endless(ctx):
        ctx.checkpoint_path.write_bytes(b"checkpoint")
        ctx.sleep(60)

    w = Worker(settings, handlers={"noop": endless}, worker_id="test-worker")
    with w.services.db.write() as conn:
        job_id = w.services.queue.enqueue(conn, "noop", {})
    t0 = time.monotonic()
    assert w.run_one(w.services.queue.claim(w.worker_id)) == "failed"
    assert time.monotonic() - t0 < 2
    row = job(w, job_id)
    assert row.state == "failed" and row.attempts == 1
    assert row.error.startswith("time_limit_exceeded: stopped after")
    assert "noop jobs may run for at most 0.5 s (STEREOTWIN_NOOP_TIME_LIMIT_S)" in row.error
    assert not (settings.checkpoint_dir / job_id).exists()


def test_job_folder_stays_while_the_job_may_run_again(settings):
    def crash(ctx):
        ctx.checkpoint_path.write_bytes(b"checkpoint")
        raise RuntimeError("the database went away")

    w = make_worker(settings, crash)
    job_id = enqueue(w)
    assert w.run_one(w.services.queue.claim(w.worker_id)) == "error->queued"
    assert (settings.checkpoint_dir / job_id / "checkpoint.pt").exists()  # the retry resumes from it
    w.services.queue.cancel(job_id)
    assert job(w, job_id).state == "cancelled"  # ended while queued: --remove-orphans takes it
