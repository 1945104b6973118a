"""``python -m app.serve``: API + one worker as subprocesses, graceful stop on Ctrl-C."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import httpx

from api_tests.conftest import REPO, TEST_ENV, free_port, wait_ready
from app.core.db import Database
from app.queue import Queue


def test_serve_runs_api_and_worker_and_stops_gracefully(tmp_path):
    port = free_port()
    env = {**os.environ, **TEST_ENV, "STEREOTWIN_DATA_DIR": str(tmp_path), "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen([sys.executable, "-m", "app.serve", "--port", str(port)], cwd=REPO, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    base = f"http://127.0.0.1:{port}"
    try:
        wait_ready(base, proc)
        [job_id] = httpx.post(base + "/api/v1/jobs/noop", json={"sleep_s": 60, "progress_steps": 600}).json()["data"]
        deadline = time.monotonic() + 20
        while httpx.get(f"{base}/api/v1/jobs/{job_id}").json()["state"] != "running":
            assert time.monotonic() < deadline, "the worker did not take the job"
            time.sleep(0.1)
        t0 = time.monotonic()
        proc.send_signal(signal.SIGINT)  # what Ctrl-C sends
        assert proc.wait(timeout=20) == 0
        assert time.monotonic() - t0 < 10
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert "1 worker(s)" in proc.stdout.read().decode()
    job = Queue(Database(f"sqlite:///{tmp_path / 'stereotwin.db'}")).get(job_id)
    assert job.state == "queued" and job.attempts == 0  # released, not left running
    try:
        httpx.get(base + "/healthz", timeout=1)
        raise AssertionError("the API still answers after the stop")
    except httpx.TransportError:
        pass
