"""Long steps in a killable child (worker/child.py): stopped within a second, errors carried."""

from __future__ import annotations

import threading
import time

import pytest

from worker.child import run_in_child
from worker.errors import ChildKilled, permanent_reason
from worker.runner import JobInterrupted
from worker.tests.slow_steps import failing_measurement, slow_measurement, stubborn_measurement


class Ctx:
    job_id = "job_child"

    def __init__(self):
        self.stop = threading.Event()
        self.reports = []

    def progress(self, fraction, message=None, *, force=False):
        self.reports.append((round(fraction, 3), message, force))

    def should_stop(self):
        return self.stop.is_set()


def test_a_stop_kills_the_step_within_a_second():
    ctx = Ctx()
    run_in_child(ctx, slow_measurement, 0.0)  # the fork server is up: time the stop only
    threading.Timer(1.0, ctx.stop.set).start()
    t0 = time.monotonic()
    with pytest.raises(JobInterrupted):
        run_in_child(ctx, slow_measurement, 600.0, lo=0.2, hi=0.8)
    assert time.monotonic() - t0 < 1.0 + 1.5
    assert (0.26, "started", True) in ctx.reports  # 0.1 of the child's share, a milestone


def test_the_result_and_the_errors_come_back():
    ctx = Ctx()
    assert run_in_child(ctx, slow_measurement, 0.0) == "finished"
    with pytest.raises(MemoryError) as info:
        run_in_child(ctx, failing_measurement, "memory")
    assert permanent_reason(info.value).startswith("out_of_memory:")
    with pytest.raises(ValueError, match="bad value"):
        run_in_child(ctx, failing_measurement, "bad value")
    with pytest.raises(ChildKilled, match="killed by SIGKILL") as info:
        run_in_child(ctx, failing_measurement, "kill", what="segmentation")
    assert permanent_reason(info.value).startswith("worker_process_killed: the segmentation process")


def test_an_input_error_that_does_not_unpickle_stays_an_input_error():
    with pytest.raises(Exception) as info:
        run_in_child(Ctx(), stubborn_measurement)
    assert permanent_reason(info.value) == "stubborn_input: smoothing_sigma_px = 10000000.0 cannot be used"
