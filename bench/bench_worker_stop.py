"""How fast a worker lets go: SIGTERM during a twin set, cancel inside a long segmentation step.

Starts uvicorn (``app.main:app``) on a temporary SQLite data directory with the process
tests' settings (lease 2 s, heartbeat 0.4 s) and measures, as wall time seen from outside:

* SIGTERM -> worker exit while a twin set runs (the ``noop`` kind's stand-in twins, built
  in the twin-set job's pool, worker/twinpool.py): once with the pool up (two of six
  1.5 s twins done), once right after the job started (20 s twins, the worker's fork
  server possibly still starting);
* cancel -> ``cancelled`` for a segmentation inside a step that would last a day (the
  measurement replaced by a sleep, worker/tests/slow_steps.py), killed in its child.

Before this work the first took 62 s (the twins in flight were awaited) and the second
never happened (checks ran only between steps). Exit status 1 if a step fails.

    python bench/bench_worker_stop.py
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from api_tests.conftest import TEST_ENV, Service, free_port, wait_job  # noqa: E402
from api_tests.images import lowres_scene_tiff  # noqa: E402
from api_tests.test_worker_hardening import enqueue_noop, wait_progress  # noqa: E402


def sigterm_release_s(svc: Service, client, twin_sleep_s: float, wait_fraction: float) -> float:
    worker = svc.start_worker()
    job_id = enqueue_noop(svc, twins=6, twin_sleep_s=twin_sleep_s)
    wait_progress(client, job_id, wait_fraction, timeout=120)
    time.sleep(0.5)
    t0 = time.monotonic()
    svc.stop_worker(worker, signal.SIGTERM, timeout=120)
    elapsed = time.monotonic() - t0
    client.post(f"/api/v1/jobs/{job_id}/cancel")
    return elapsed


def cancel_segmentation_s(svc: Service, client) -> float:
    worker = subprocess.Popen(
        [sys.executable, "-c", "from worker.tests.slow_steps import run_worker_with_slow_segmentation as r; r()"],
        cwd=REPO, env=svc.env)
    svc.workers.append(worker)
    image = client.post("/api/v1/images", files={"file": ("lr.tif", lowres_scene_tiff())},
                        data={"kind": "lowres"}).json()
    seg = client.post("/api/v1/segmentations", json={"image_id": image["id"], "parameters": {}}).json()
    wait_progress(client, seg["job"]["id"], 0.2, timeout=120)
    t0 = time.monotonic()
    client.post(f"/api/v1/jobs/{seg['job']['id']}/cancel")
    state = wait_job(client, seg["job"]["id"], timeout=60)["state"]
    elapsed = time.monotonic() - t0
    if state != "cancelled":
        raise RuntimeError(f"the segmentation ended {state}, not cancelled")
    return elapsed


def main() -> int:
    data = Path(tempfile.mkdtemp(prefix="bench-worker-stop-"))
    env = {**os.environ, **TEST_ENV, "STEREOTWIN_DATA_DIR": str(data), "PYTHONPATH": str(REPO)}
    svc = Service(data_dir=data, port=free_port(), env=env)
    svc.start_api()
    try:
        with svc.client() as client:
            up = sigterm_release_s(svc, client, 1.5, 2 / 6)
            print(f"SIGTERM -> exit, pool up, 1.5 s twins in flight:        {up:6.2f} s  (before: 62 s)")
            fresh = sigterm_release_s(svc, client, 20.0, 0.0)
            print(f"SIGTERM -> exit, just started, 20 s twins:               {fresh:6.2f} s")
            cancel = cancel_segmentation_s(svc, client)
            print(f"cancel -> cancelled, segmentation in a day-long step:    {cancel:6.2f} s  (before: never)")
    except Exception as exc:  # noqa: BLE001 - reported, exit 1
        print(f"failed: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    finally:
        svc.stop()
    with open("/proc/loadavg") as fh:
        print(f"load average: {fh.read().split()[0]} (2 cores)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
