"""What ``--remove-orphans`` removes, judged by job state (worker/cleanup.py), and what a
job removes itself when it ends (worker/runner.py)."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from app.core.config import Settings
from app.services import Services
from app.storage import record
from worker.cleanup import remove_orphans
from worker.runner import STORED_MANIFEST, JobOutcome, Worker, job_dir, scratch_dir

REPO = Path(__file__).resolve().parents[2]
DAY_S = 24 * 3600.0


@pytest.fixture
def services(tmp_path):
    s = Services.open(Settings(data_dir=tmp_path / "data", lease_seconds=60, heartbeat_seconds=1))
    yield s
    s.close()


def age(path: Path, seconds: float) -> Path:
    """Set ``path`` and everything below it ``seconds`` into the past."""
    t = time.time() - seconds
    for p in [path, *path.rglob("*")] if path.is_dir() else [path]:
        os.utime(p, (t, t))
    return path


def enqueue(services, n=1):
    ids = []
    with services.db.write() as conn:
        for _ in range(n):
            ids.append(services.queue.enqueue(conn, "t", {}))
    return ids


def test_removes_what_ended_jobs_left_and_keeps_what_running_jobs_use(services):
    settings, store, queue = services.settings, services.store, services.queue
    running_id, queued_id, failed_id = enqueue(services, 3)
    lease = queue.claim("w")  # the oldest: running_id
    assert lease.job_id == running_id
    other = queue.claim("w")
    queue.release(other)  # queued_id: back in the queue, resumes from its job folder
    assert queue.fail(queue.claim("w"), "boom", retryable=False) == "failed"  # failed_id

    # a running attempt: its scratch folder, and a stored file whose row is not committed yet,
    # moved from scratch so that it carries an old modification time
    live = scratch_dir(settings, running_id, lease.attempts)
    live.mkdir(parents=True)
    (live / STORED_MANIFEST).write_text("art_0123456789abcdef0123456789abcdef\n")
    uncommitted = store.put_bytes(b"glb", suffix=".glb", artefact_id="art_0123456789abcdef0123456789abcdef")
    uncommitted = age(store.path(uncommitted.relpath), 2 * DAY_S)
    kept = [age(live, 2 * DAY_S), uncommitted]
    for job_id in (running_id, queued_id):
        d = job_dir(settings, job_id)
        d.mkdir(parents=True)
        (d / "checkpoint.pt").write_bytes(b"checkpoint")
        kept.append(age(d, 2 * DAY_S))
    committed = store.put_bytes(b"image", suffix=".png")
    with services.db.write() as conn:
        record(conn, committed, owner_type="image", owner_id="img_1", name="original", media_type="image/png")
    kept.append(age(store.path(committed.relpath), 2 * DAY_S))
    young_upload = store.temp_file(suffix=".upload")
    young_upload.close()
    kept.append(Path(young_upload.name))

    # what ended jobs and killed processes left
    dead_attempt = scratch_dir(settings, running_id, lease.attempts + 5)  # not the running attempt
    dead_attempt.mkdir(parents=True)
    (dead_attempt / "radial.npz").write_bytes(b"x")
    failed_dir = job_dir(settings, failed_id)
    (failed_dir / "twins").mkdir(parents=True)
    (failed_dir / "twins" / "twin_0000.glb").write_bytes(b"mesh")
    stale_upload = store.temp_file(suffix=".upload")
    stale_upload.close()
    orphan = store.put_bytes(b"orphan", suffix=".npz")
    doomed = [age(dead_attempt, 2 * DAY_S), age(failed_dir, 2 * DAY_S), age(Path(stale_upload.name), 2 * DAY_S),
              age(store.path(orphan.relpath), 2 * DAY_S)]

    removed = remove_orphans(services, older_than_s=DAY_S)
    assert sorted(p.resolve() for p in removed) == sorted(p.resolve() for p in doomed)
    assert all(not p.exists() for p in doomed) and all(p.exists() for p in kept)
    assert remove_orphans(services, older_than_s=DAY_S) == []  # nothing left to do


def test_nothing_younger_than_the_age_is_removed(services):
    [job_id] = enqueue(services)
    services.queue.cancel(job_id)  # ended while queued: nobody cleaned its folder
    d = job_dir(services.settings, job_id)
    d.mkdir(parents=True)
    (d / "checkpoint.pt").write_bytes(b"checkpoint")
    assert remove_orphans(services, older_than_s=3600) == []
    assert [p.name for p in remove_orphans(services, older_than_s=0)] == [job_id]


@pytest.mark.parametrize("end", ["succeeded", "failed", "cancelled", "queued", "released"])
def test_a_job_removes_its_folders_when_it_ends_and_only_then(services, end):
    settings = services.settings

    def handler(ctx):
        ctx.checkpoint_path.write_bytes(b"checkpoint")
        (ctx.scratch_dir / "work.npz").write_bytes(b"scratch")
        if end == "cancelled":
            ctx.services.queue.cancel(ctx.job_id)
            ctx.cancel_requested.set()
        if end == "released":
            ctx._shutdown.set()
            ctx.check()
        if end in ("failed", "queued"):
            raise (MemoryError("budget") if end == "failed" else RuntimeError("transient"))
        return JobOutcome()

    w = Worker(settings, handlers={"t": handler}, worker_id="w")
    [job_id] = enqueue(services)
    outcome = w.run_one(w.services.queue.claim("w"))
    assert outcome.endswith(end)
    assert not list(settings.tmp_dir.glob(f"job-{job_id}-*"))  # every attempt's scratch goes
    assert (job_dir(settings, job_id) / "checkpoint.pt").exists() == (end in ("queued", "released"))


def test_command_line_reports_what_it_removed(tmp_path):
    data = tmp_path / "data"
    s = Services.open(Settings(data_dir=data))
    leftover = scratch_dir(s.settings, "job_gone", 1)
    leftover.mkdir(parents=True)
    s.close()
    env = {**os.environ, "STEREOTWIN_DATA_DIR": str(data), "PYTHONPATH": str(REPO)}
    r = subprocess.run([sys.executable, "-m", "worker", "--remove-orphans", "0"], cwd=REPO, env=env,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "job-job_gone-1" in r.stdout and r.stdout.strip().endswith("1 orphan file(s) or folder(s) removed")
    assert not leftover.exists()
