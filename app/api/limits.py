"""Limits of what one request may cost: its body, and the memory and work of its job.

**Body size** (pure ASGI middleware): a declared ``Content-Length`` over the limit is
refused before any byte is read; a body without one (chunked) is counted as it arrives
and refused as soon as it passes the limit. Upload routes get ``max_upload_bytes`` plus
room for the multipart framing and form fields; every other route gets
``max_body_bytes``. The upload route itself counts the file's bytes again, exactly (see
``app.api.routes.images``).

**Job budgets** (:func:`check_budget`, called by the routes that enqueue fits and twin
sets before anything is enqueued): :mod:`stereotwin.budget` estimates the peak bytes of
one job process and the core-seconds of the job from the particle size
(:func:`particle_extent_nm`: the largest measured diameter of the fit's accepted
particles) and the request's parameters; over ``job_memory_budget_bytes`` or
``job_work_budget_s`` the answer is 422 ``memory_budget_exceeded`` /
``work_budget_exceeded`` naming the parameters, the estimate, the limit and a value that
fits (docs/service.md, "Work budget").
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Iterable, Mapping, Sequence

from sqlalchemy import select
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from app.problems import PROBLEM_MEDIA_TYPE, Problem, problem_body
from app.schema import particles, segmentations
from stereotwin.budget import Estimate

MULTIPART_SLACK_BYTES = 1 << 20


class BodyTooLarge(Problem):
    def __init__(self, limit: int) -> None:
        super().__init__(413, "payload_too_large", f"the request body exceeds the limit of {limit} bytes")


def upload_too_large(limit: int) -> Problem:
    return Problem(
        413, "payload_too_large",
        f"the file exceeds the upload limit of {limit} bytes (STEREOTWIN_MAX_UPLOAD_BYTES); "
        "crop or bin the image, or ask the operator to raise the limit",
    )


class BodyLimitMiddleware:
    def __init__(self, app: ASGIApp, *, max_upload_bytes: int, upload_paths: tuple[str, ...],
                 max_body_bytes: int = 2 << 20) -> None:
        self.app = app
        self.max_upload_bytes = max_upload_bytes
        self.upload_paths = upload_paths
        self.max_body_bytes = max_body_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["method"] in ("GET", "HEAD", "OPTIONS", "DELETE"):
            await self.app(scope, receive, send)
            return
        is_upload = scope["path"].rstrip("/") in self.upload_paths
        limit = self.max_upload_bytes + MULTIPART_SLACK_BYTES if is_upload else self.max_body_bytes
        declared = None
        for name, value in scope.get("headers", ()):
            if name == b"content-length":
                try:
                    declared = int(value)
                except ValueError:
                    declared = None
        if declared is not None and declared > limit:
            shown = self.max_upload_bytes if is_upload else limit
            exc = upload_too_large(shown) if is_upload else BodyTooLarge(limit)
            await _send_problem(scope, send, exc)
            return

        received = 0
        started = False

        async def limited_receive() -> Message:
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > limit:
                    # A Problem (an HTTPException) passes FastAPI's body parsing untouched.
                    raise upload_too_large(self.max_upload_bytes) if is_upload else BodyTooLarge(limit)
            return message

        async def tracking_send(message: Message) -> None:
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, limited_receive, tracking_send)
        except Problem as exc:
            if started or exc.status_code != 413:
                raise
            await _send_problem(scope, send, exc)


async def _send_problem(scope: Scope, send: Send, exc: Problem) -> None:
    body = json.dumps(problem_body(exc.status_code, exc.code, exc.detail, scope["path"])).encode()
    await send({
        "type": "http.response.start",
        "status": exc.status_code,
        "headers": [(b"content-type", PROBLEM_MEDIA_TYPE.encode()), (b"content-length", str(len(body)).encode()),
                    (b"connection", b"close")],
    })
    await send({"type": "http.response.body", "body": body})


# ------------------------------------------------------------------------ job budgets
#: Range searched for a voxel size that fits the budgets (nm).
_VOXEL_SEARCH_NM = (1e-4, 1e3)


def _particle_diameter_nm(row) -> float | None:
    """The largest diameter of one particle row: ``d_max_nm`` of its descriptors, else twice
    its largest radius, else the diameter of the disc of its area."""
    d = (row.descriptors or {}).get("d_max_nm")
    if d is None and row.radius_function_nm:
        d = 2.0 * max(row.radius_function_nm)
    if d is None and row.area_nm2:
        d = 2.0 * math.sqrt(row.area_nm2 / math.pi)
    return float(d) if d is not None and math.isfinite(d) and d > 0 else None


def particle_extent_nm(conn, lowres: Mapping[str, Sequence[int]]) -> float | None:
    """Largest diameter (nm) of the given particles of each low-resolution segmentation.

    Parameters
    ----------
    lowres : mapping of segmentation id -> particle ids
        The fit's accepted particles (the job's snapshot for a fitted model).

    Returns
    -------
    float or None
        None when no particle has a usable size.
    """
    wanted = {(seg_id, int(i)) for seg_id, ids in lowres.items() for i in ids}
    rows = conn.execute(select(particles.c.segmentation_id, particles.c.particle_id, particles.c.descriptors,
                               particles.c.radius_function_nm, particles.c.area_nm2)
                        .where(particles.c.segmentation_id.in_(list(lowres))))
    sizes = [_particle_diameter_nm(r) for r in rows if (r.segmentation_id, r.particle_id) in wanted]
    sizes = [d for d in sizes if d is not None]
    return max(sizes) if sizes else None


def highres_r_sphere_nm(conn, seg_ids: Iterable[str]) -> float | None:
    """Median sphere radius (nm) of the high-resolution segmentations' outlines (the
    calibration's starting radius), None when none has one."""
    ids = list(seg_ids)
    radii = sorted(r for (r,) in conn.execute(select(segmentations.c.r_sphere_nm)
                                               .where(segmentations.c.id.in_(ids)))
                   if r is not None and math.isfinite(r) and r > 0)
    if not radii:
        return None
    mid = len(radii) // 2
    return radii[mid] if len(radii) % 2 else 0.5 * (radii[mid - 1] + radii[mid])


def _gib(n: float) -> str:
    return f"{n / 2**30:.3g} GiB" if n < 2**40 else f"{n / 2**40:.3g} TiB"


def _hours(s: float) -> str:
    return f"{s / 3600:.3g} core-hours"


def smallest_voxel_within(fits: Callable[[float], bool]) -> float | None:
    """The smallest voxel size (nm, 3 significant digits, rounded up) for which
    ``fits(voxel_size_nm)`` holds, by bisection in log scale (the estimates fall with the
    voxel size); None if even the coarsest searched does not fit."""
    lo, hi = _VOXEL_SEARCH_NM
    if not fits(hi):
        return None
    for _ in range(60):
        mid = math.sqrt(lo * hi)
        lo, hi = (lo, mid) if fits(mid) else (mid, hi)
    digits = 2 - math.floor(math.log10(hi))
    return math.ceil(hi * 10**digits) / 10**digits


def within(settings, estimate: Estimate) -> bool:
    """Whether ``estimate`` fits both budgets of ``settings``."""
    return (estimate.peak_bytes <= settings.job_memory_budget_bytes
            and estimate.work_s <= settings.job_work_budget_s)


def check_budget(settings, estimate: Estimate, *, what: str, basis: str, memory_parameters: Sequence[str],
                 work_parameters: Sequence[str], memory_hint: str = "", work_hint: str = "") -> None:
    """Raise a 422 Problem when ``estimate`` exceeds the memory or the work budget.

    Parameters
    ----------
    settings : app.core.config.Settings
        ``job_memory_budget_bytes`` and ``job_work_budget_s``.
    estimate : stereotwin.budget.Estimate
    what : str
        The job, in words ("the twin set").
    basis : str
        What the estimate was computed from, in words (the particle size, the voxel size).
    memory_parameters, work_parameters : sequence of str
        The request's fields that drive each estimate (named in the problem's
        ``parameters``).
    memory_hint, work_hint : str
        A value that fits, in words (appended to the detail).
    """
    checks = (
        ("memory_budget_exceeded", estimate.peak_bytes, settings.job_memory_budget_bytes, "bytes",
         memory_parameters, f"allocate about {_gib(estimate.peak_bytes)} in one process",
         f"the memory budget of {_gib(settings.job_memory_budget_bytes)} (STEREOTWIN_JOB_MEMORY_BUDGET_BYTES)",
         memory_hint),
        ("work_budget_exceeded", estimate.work_s, settings.job_work_budget_s, "core-seconds",
         work_parameters, f"take about {_hours(estimate.work_s)}",
         f"the work budget of {_hours(settings.job_work_budget_s)} (STEREOTWIN_JOB_WORK_BUDGET_S)", work_hint),
    )
    for code, value, limit, unit, names, needs, budget, hint in checks:
        if value > limit:
            raise Problem(
                422, code, f"{what} would {needs} ({basis}), over {budget}" + (f"; {hint}" if hint else ""),
                parameters=list(names), estimate=float(value), limit=float(limit), unit=unit,
                estimate_detail=dict(estimate.detail),
            )
