"""The built-in ``noop`` job kind, for tests and the bench (never in the public API).

Parameters: ``sleep_s`` (total time), ``progress_steps`` (progress writes spread over
it), ``fail_attempts`` (raise on the first n attempts, to exercise retries). Each
execution appends one line ``job_id attempt lease_token worker_id`` to
``<data_dir>/noop-runs/<pid>.log`` before it starts, an independent record of how
often a job really ran (the exactly-once tests count these lines).
"""

from __future__ import annotations

import os

from worker.runner import JobContext, JobOutcome


def run(ctx: JobContext) -> JobOutcome:
    sleep_s = float(ctx.params.get("sleep_s", 0.0))
    steps = int(ctx.params.get("progress_steps", 0))
    fail_attempts = int(ctx.params.get("fail_attempts", 0))
    log_dir = ctx.settings.data_dir / "noop-runs"
    log_dir.mkdir(parents=True, exist_ok=True)
    line = f"{ctx.job_id} {ctx.lease.attempts} {ctx.lease.token} {ctx.worker_id}\n".encode()
    fd = os.open(log_dir / f"{os.getpid()}.log", os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    try:
        os.write(fd, line)
        os.fsync(fd)
    finally:
        os.close(fd)
    if ctx.lease.attempts <= fail_attempts:
        raise RuntimeError(f"noop: failing attempt {ctx.lease.attempts} on purpose (fail_attempts={fail_attempts})")
    if steps:
        for i in range(steps):
            ctx.sleep(sleep_s / steps)
            ctx.progress((i + 1) / steps, f"step {i + 1}/{steps}", force=True)
    elif sleep_s:
        ctx.sleep(sleep_s)
    return JobOutcome(result={"slept_s": sleep_s, "attempt": ctx.lease.attempts, "worker_id": ctx.worker_id})
