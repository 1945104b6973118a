"""The built-in ``noop`` job kind, for tests and the bench (never in the public API).

Parameters: ``sleep_s`` (total time), ``progress_steps`` (progress writes spread over
it), ``fail_attempts`` (raise on the first n attempts, to exercise retries), ``twins``
and ``twin_sleep_s`` (that many stand-in twins of that duration built in the twin-set
job's :class:`~worker.twinpool.TwinPool`, kept across attempts as real twins are: the
process tests kill and stop it without fitting a model first). Each
execution appends one line ``job_id attempt lease_token worker_id`` to
``<data_dir>/noop-runs/<pid>.log`` before it starts, an independent record of how
often a job really ran (the exactly-once tests count these lines).
"""

from __future__ import annotations

import os
import time
from concurrent.futures import as_completed
from pathlib import Path

from worker.runner import JobContext, JobOutcome
from worker.twinpool import TwinPartials, TwinPool


def stand_in_twin(spec: dict) -> dict:
    """A twin-shaped task (spec -> record, a GLB file in ``out_dir``) that only sleeps."""
    time.sleep(spec["sleep_s"])
    name = f"twin_{spec['index']:04d}.glb"
    (Path(spec["out_dir"]) / name).write_bytes(f"stand-in twin {spec['index']}".encode())
    return {"index": spec["index"], "seed": spec["twin_seed"], "glb": name, "pid": os.getpid()}


def build_stand_in_twins(ctx: JobContext, count: int, sleep_s: float) -> tuple[list[dict], list[int]]:
    """``count`` stand-in twins through the twin-set job's pool; (records by index, reused indices)."""
    out_dir = ctx.scratch_dir / "twins"
    out_dir.mkdir(parents=True, exist_ok=True)
    pool = TwinPool(min(count, 2), ctx.should_stop, TwinPartials(ctx.job_dir / "twins"))
    try:
        futures = [pool.submit(stand_in_twin, {"index": i, "twin_seed": i, "out_dir": str(out_dir), "sleep_s": sleep_s})
                   for i in range(count)]
        records = []
        for future in as_completed(futures):
            records.append(future.result())
            ctx.progress(len(records) / count, f"twin {len(records)}/{count}", force=True)
    finally:
        pool.shutdown()  # kills the processes instead when the job must stop
    return sorted(records, key=lambda r: r["index"]), sorted(pool.restored)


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
    if twins := int(ctx.params.get("twins", 0)):
        records, reused = build_stand_in_twins(ctx, twins, float(ctx.params.get("twin_sleep_s", 0.0)))
        return JobOutcome(result={"attempt": ctx.lease.attempts, "twins": records, "reused_twins": reused})
    if steps:
        for i in range(steps):
            ctx.sleep(sleep_s / steps)
            ctx.progress((i + 1) / steps, f"step {i + 1}/{steps}", force=True)
    elif sleep_s:
        ctx.sleep(sleep_s)
    return JobOutcome(result={"slept_s": sleep_s, "attempt": ctx.lease.attempts, "worker_id": ctx.worker_id})
