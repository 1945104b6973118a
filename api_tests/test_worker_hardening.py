"""The worker against real process faults: kill -9 and SIGTERM during a twin set, cancel
and time limits inside long steps (issue 10, rows 1, 2, 14, 15).

The twin-set tests use the ``noop`` kind's stand-in twins (``twins``, ``twin_sleep_s``):
they run in the twin-set job's own pool (worker/twinpool.py) and are kept across attempts
as real twins are, without fitting a model first. The segmentation test runs a worker
whose measurement step sleeps for a day (worker/tests/slow_steps.py), in the same killable
child that real segmentations use.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from api_tests.conftest import REPO, wait_job
from api_tests.images import lowres_scene_tiff
from app.core.db import Database
from app.queue import Queue

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc; parent-death signal")


@pytest.fixture(scope="module")
def svc(service_factory):
    s = service_factory(workers=0)
    yield s
    s.stop()


def enqueue_noop(svc, **params) -> str:
    """A noop job with parameters the HTTP route does not take (``twins``)."""
    db = Database(svc.database_url)
    try:
        with db.write() as conn:
            return Queue(db).enqueue(conn, "noop", params)
    finally:
        db.dispose()


def descendants(pid: int) -> set[int]:
    """Living (non-zombie) processes below ``pid``, from /proc."""
    parents = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text()
            except OSError:
                continue
            fields = stat[stat.rindex(")") + 2:].split()
            if fields[0] != "Z":
                parents[int(entry.name)] = int(fields[1])
    out, frontier = set(), {pid}
    while frontier:
        frontier = {p for p, parent in parents.items() if parent in frontier} - out
        out |= frontier
    return out


def alive(pids: set[int]) -> set[int]:
    living = set()
    for pid in pids:
        try:
            state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
        except OSError:
            continue
        if state != "Z":
            living.add(pid)
    return living


def kept_twins(svc, job_id: str) -> list[int]:
    folder = svc.data_dir / "checkpoints" / job_id / "twins"
    return sorted(int(p.stem.split("_")[1]) for p in folder.glob("twin_*.json"))


def wait_progress(client, job_id: str, fraction: float, timeout: float = 60) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        job = client.get(f"/api/v1/jobs/{job_id}").json()
        if job["state"] == "running" and job["progress"] >= fraction:
            return job
        time.sleep(0.05)
    raise AssertionError(f"job {job_id} did not reach progress {fraction}: {job}")


def job_folder_removed(svc, job_id: str, timeout: float = 5) -> bool:
    """The job's checkpoint folder is gone (the worker removes it just after the job's end)."""
    folder = svc.data_dir / "checkpoints" / job_id
    deadline = time.monotonic() + timeout
    while folder.exists() and time.monotonic() < deadline:
        time.sleep(0.05)
    return not folder.exists()


def noop_runs(svc, job_id: str) -> list[int]:
    """The attempts that really started ``job_id``, from the noop kind's own run log."""
    logs = (svc.data_dir / "noop-runs").glob("*.log")
    lines = [line.split() for log in logs for line in log.read_text().splitlines()]
    return sorted(int(fields[1]) for fields in lines if fields[0] == job_id)


def test_kill_9_during_a_twin_set_takes_its_pool_children_along_and_loses_nothing(svc):
    with svc.client() as client:
        worker = svc.start_worker()
        job_id = enqueue_noop(svc, twins=4, twin_sleep_s=3.0)
        wait_job(client, job_id, states=("running",), timeout=60)
        deadline = time.monotonic() + 60
        while len(descendants(worker.pid)) < 3 and time.monotonic() < deadline:
            time.sleep(0.1)  # the fork server, and the pool's two processes
        children = descendants(worker.pid)
        assert len(children) >= 3, children
        worker.send_signal(signal.SIGKILL)
        worker.wait()
        svc.workers.remove(worker)
        deadline = time.monotonic() + 5
        while alive(children) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert alive(children) == set(), "children outlived their worker"

        successor = svc.start_worker()  # claims the job once the dead worker's lease runs out
        job = wait_job(client, job_id, timeout=60)
        assert job["state"] == "succeeded" and job["attempts"] == 2, job
        records = job["result"]["twins"]
        assert [r["index"] for r in records] == list(range(4))  # every twin, none lost to the kill ...
        assert all(r["pid"] not in children for r in records if r["index"] not in job["result"]["reused_twins"])
        assert noop_runs(svc, job_id) == [1, 2]  # ... and the job ran exactly twice
        assert job_folder_removed(svc, job_id)
        assert svc.stop_worker(successor, signal.SIGTERM, timeout=20) == 0


def test_sigterm_during_a_twin_set_releases_at_once_and_keeps_finished_twins(svc):
    with svc.client() as client:
        worker = svc.start_worker()
        job_id = enqueue_noop(svc, twins=6, twin_sleep_s=1.5)
        wait_progress(client, job_id, 2 / 6)  # two twins done, two in flight
        t0 = time.monotonic()
        assert svc.stop_worker(worker, signal.SIGTERM, timeout=20) == 0
        released_s = time.monotonic() - t0
        assert released_s < 5, f"released after {released_s:.1f} s"
        job = client.get(f"/api/v1/jobs/{job_id}").json()
        assert job["state"] == "queued" and job["attempts"] == 0
        kept = kept_twins(svc, job_id)
        assert len(kept) >= 2
        first = {i: json.loads((svc.data_dir / "checkpoints" / job_id / "twins" / f"twin_{i:04d}.json")
                               .read_text())["record"] for i in kept}

        svc.start_worker()
        job = wait_job(client, job_id, timeout=60)
        assert job["state"] == "succeeded" and job["attempts"] == 1
        assert job["result"]["reused_twins"] == kept  # not built again ...
        records = job["result"]["twins"]
        assert [r["index"] for r in records] == list(range(6))
        assert all(records[i] == first[i] for i in kept)  # ... the first attempt's twins, same processes
        assert job_folder_removed(svc, job_id)  # the job ended: its folder is gone


def test_cancel_reaches_a_segmentation_inside_its_long_step(svc):
    with svc.client() as client:
        for w in list(svc.workers):
            svc.stop_worker(w)
        log = open(svc.data_dir / "worker-slow.log", "ab")
        worker = subprocess.Popen(
            [sys.executable, "-c", "from worker.tests.slow_steps import run_worker_with_slow_segmentation as r; r()"],
            cwd=REPO, env=svc.env, stdout=log, stderr=subprocess.STDOUT)
        svc.workers.append(worker)
        image = client.post("/api/v1/images", files={"file": ("lr.tif", lowres_scene_tiff())},
                            data={"kind": "lowres"}).json()
        seg = client.post("/api/v1/segmentations", json={"image_id": image["id"], "parameters": {}}).json()
        job_id = seg["job"]["id"]
        wait_progress(client, job_id, 0.2)  # inside the day-long step
        t0 = time.monotonic()
        assert client.post(f"/api/v1/jobs/{job_id}/cancel").status_code == 200
        job = wait_job(client, job_id, timeout=15)
        assert job["state"] == "cancelled" and time.monotonic() - t0 < 3
        seg = client.get(f"/api/v1/segmentations/{seg['id']}").json()
        assert seg["status"] == "cancelled" and not seg["particles"]
        assert svc.stop_worker(worker, signal.SIGTERM, timeout=20) == 0


def test_a_job_over_its_time_limit_is_failed_for_good_in_words(svc):
    with svc.client() as client:
        env = {**svc.env, "STEREOTWIN_NOOP_TIME_LIMIT_S": "1"}
        worker = subprocess.Popen([sys.executable, "-m", "worker"], cwd=REPO, env=env,
                                  stdout=open(svc.data_dir / "worker-limit.log", "ab"), stderr=subprocess.STDOUT)
        svc.workers.append(worker)
        job_id = enqueue_noop(svc, sleep_s=60.0, progress_steps=600)
        job = wait_job(client, job_id, timeout=30)
        assert job["state"] == "failed" and job["attempts"] == 1, job
        assert job["error"].startswith("time_limit_exceeded: stopped after 1.")
        assert "noop jobs may run for at most 1 s (STEREOTWIN_NOOP_TIME_LIMIT_S)" in job["error"]
        assert "not retried" in job["message"]
        assert svc.stop_worker(worker, signal.SIGTERM, timeout=20) == 0
