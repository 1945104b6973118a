"""Run one long step of a job in a child process that the worker can kill at any moment.

A step of the science that is a single library call (a Gaussian filter with a huge sigma,
a distance transform of a huge image) cannot poll a cancel flag, and a thread cannot be
stopped from outside. So the segmentation runs in a child (:func:`run_in_child`): the
parent relays its progress to the job, polls ``ctx.should_stop()`` (cancellation, the
worker's SIGTERM, a lost lease, the time limit) every :data:`POLL_S` and kills the child
with SIGKILL when it is true, then raises :class:`~worker.runner.JobInterrupted`.

The function runs in the child as ``fn(*args, progress=report, **kwargs)``; it must be
importable by name (a module-level function) and its arguments and result picklable.
Its exception is re-raised in the parent (when it does not pickle, a stand-in with its words
that is retried or not as the original would be). A child that dies by a signal nobody sent raises :class:`ChildKilled` (SIGKILL
from the kernel's out-of-memory killer is the usual cause) and one that exits without an
answer a ``RuntimeError``.
"""

from __future__ import annotations

import logging
import pickle
import signal
import time
import traceback
from collections.abc import Callable

from worker.errors import ChildKilled, DeterministicError, permanent_reason
from worker.procs import context, init_child

log = logging.getLogger("stereotwin.worker")

#: Seconds between two looks at ``ctx.should_stop()`` while the child works.
POLL_S = 0.1


def _portable(exc: BaseException) -> BaseException:
    """``exc`` if it survives pickling both ways, else a stand-in that keeps its words and
    whether it may be retried (an exception with a custom ``__init__`` often does not)."""
    try:
        pickle.loads(pickle.dumps(exc))
        return exc
    except Exception:  # noqa: BLE001 - any failure to travel
        pass
    if permanent_reason(exc) is None:
        return RuntimeError(f"{type(exc).__name__}: {exc}")
    stand_in = DeterministicError(str(exc))
    stand_in.code = getattr(exc, "code", DeterministicError.code) if not isinstance(exc, MemoryError) else "out_of_memory"
    return stand_in


def _child_main(conn, fn: Callable, args: tuple, kwargs: dict) -> None:
    init_child()

    def report(fraction: float, message: str | None = None, *, milestone: bool = False) -> None:
        conn.send(("progress", float(fraction), message, bool(milestone)))

    try:
        result = fn(*args, progress=report, **kwargs)
    except BaseException as exc:  # noqa: BLE001 - everything goes back to the parent
        conn.send(("error", _portable(exc), traceback.format_exc()))
    else:
        conn.send(("result", result))
    finally:
        conn.close()


def run_in_child(ctx, fn: Callable, *args, lo: float = 0.0, hi: float = 1.0, what: str = "step", **kwargs):
    """``fn(*args, **kwargs)`` in a killable child; its result, or the job is interrupted.

    Parameters
    ----------
    ctx : worker.runner.JobContext
        The job (``progress`` and ``should_stop`` are used).
    fn : callable
        Module-level function, called as ``fn(*args, progress=..., **kwargs)``.
    lo, hi : float
        The part of the job's progress that the child's fraction 0..1 maps to.
    what : str
        The step's name in messages ("segmentation").

    Raises
    ------
    worker.runner.JobInterrupted
        ``ctx.should_stop()`` became true; the child was killed.
    ChildKilled, RuntimeError
        The child died without an answer.
    """
    from worker.runner import JobInterrupted

    mp = context()
    receiver, sender = mp.Pipe(duplex=False)
    proc = mp.Process(target=_child_main, args=(sender, fn, args, kwargs), name=f"{what}-{ctx.job_id}",
                      daemon=True)
    proc.start()
    sender.close()
    t0 = time.monotonic()
    try:
        while True:
            if ctx.should_stop():
                raise JobInterrupted()
            if not receiver.poll(POLL_S):
                continue
            try:
                message = receiver.recv()
            except EOFError:
                break  # the child is gone without an answer
            if message[0] == "progress":
                _, fraction, text, milestone = message
                ctx.progress(lo + (hi - lo) * fraction, text, force=milestone)
            elif message[0] == "result":
                log.debug("job %s: %s done in a child in %.2f s", ctx.job_id, what, time.monotonic() - t0)
                return message[1]
            else:
                _, exc, text = message
                log.debug("job %s: %s failed in its child:\n%s", ctx.job_id, what, text)
                raise exc
        proc.join(5)
        code = proc.exitcode
        if code is not None and code < 0:
            name = signal.Signals(-code).name
            why = "most likely by the kernel, for using too much memory" if name == "SIGKILL" else "it crashed"
            raise ChildKilled(f"the {what} process was killed by {name} while it ran ({why})")
        raise RuntimeError(f"the {what} process exited with status {code} without a result")
    finally:
        if proc.is_alive():
            proc.kill()
        proc.join(5)
        receiver.close()
