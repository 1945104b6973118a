"""Which failures of a job are worth another attempt, and the words for those that are not.

A retry helps when the fault lay outside the job: a database that went away, a full disk
that an operator frees, a worker host that was restarted. It cannot help when the job
itself is the cause, because the next attempt computes the same thing on the same inputs:

* a :class:`stereotwin.errors.StereoTwinError` (the science rejected its input),
* a :class:`MemoryError` (an allocation the job's parameters call for; the budgets at POST
  keep these rare, and a second attempt asks for the same bytes),
* a :class:`DeterministicError` raised by the worker: an input file that is missing or
  whose digest no longer matches its row, a time limit that was reached, a child process
  that the kernel killed for its memory,
* a :class:`pydantic.ValidationError` (stored parameters that no longer validate).

:func:`permanent_reason` names the first group in words; the runner then fails the job
with :meth:`app.queue.Queue.fail` ``(retryable=False)``. Messages never carry server paths.
"""

from __future__ import annotations


class DeterministicError(Exception):
    """A failure of the job itself: another attempt would fail the same way."""

    code = "job_failed"


class InputMissing(DeterministicError):
    """A stored input file that the job needs is gone from the store."""

    code = "input_missing"


class InputCorrupt(DeterministicError):
    """A stored input file no longer matches the SHA-256 recorded with it."""

    code = "input_corrupt"


class TimeLimitExceeded(DeterministicError):
    """The job ran longer than the time limit of its kind."""

    code = "time_limit_exceeded"

    def __init__(self, kind: str, limit_s: float, elapsed_s: float) -> None:
        self.kind, self.limit_s, self.elapsed_s = kind, float(limit_s), float(elapsed_s)
        setting = f"STEREOTWIN_{kind.upper()}_TIME_LIMIT_S"
        super().__init__(
            f"stopped after {elapsed_s:.1f} s: {kind} jobs may run for at most {limit_s:g} s "
            f"({setting}); a job this large would run as long again, so it is not retried")


class ChildKilled(DeterministicError):
    """A child process running a step of the job was killed by a signal we did not send."""

    code = "worker_process_killed"


def permanent_reason(exc: BaseException) -> str | None:
    """The message of a failure that must not be retried, or None for a retryable one.

    Parameters
    ----------
    exc : BaseException
        What the job's handler raised.

    Returns
    -------
    str or None
        ``"<code>: <words>"`` for a deterministic failure (stored as the job's error).
    """
    from pydantic import ValidationError

    from stereotwin.errors import StereoTwinError

    if isinstance(exc, StereoTwinError):
        return f"{exc.code}: {exc}"
    if isinstance(exc, DeterministicError):
        return f"{exc.code}: {exc}"
    if isinstance(exc, MemoryError):
        detail = f" ({exc})" if str(exc) else ""
        return (f"out_of_memory: the job needs more memory than this worker can allocate{detail}; "
                "it is not retried, since another attempt would ask for the same amount")
    if isinstance(exc, ValidationError):
        return f"invalid_parameters: the job's stored parameters do not validate: {exc.error_count()} error(s)"
    return None
