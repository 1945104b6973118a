"""Errors as ``application/problem+json`` (RFC 9457).

Every error response carries ``type``, ``title``, ``status``, ``detail`` and
``instance`` (the request path), plus ``code`` (stable, machine readable) and, for
validation errors, ``errors`` (the offending fields). Bad input is a 4xx with a detail a
person can act on. Infrastructure faults are not bugs: a busy, unreachable or corrupted
database and a read-only data directory answer 503 (with ``Retry-After`` where waiting
helps), a full disk 507, a stored file that is gone 410, each naming the fault. Only a
real bug reaches the catch-all handler, which logs the traceback and answers 500 without
internals. No detail carries a server path (:func:`redact_paths` is the last guard).
"""

from __future__ import annotations

import logging
import sqlite3
from http import HTTPStatus

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from sqlalchemy.exc import SQLAlchemyError
from starlette.exceptions import HTTPException as StarletteHTTPException

from app.core.db import DatabaseFault, classify_fault
from app.redact import redact_paths
from app.storage import StorageFault, StoredFileMissing, storage_fault
from stereotwin.errors import (
    ImageTooLargeError,
    NotAnImageError,
    StereoTwinError,
    UnsupportedFormatError,
)

log = logging.getLogger("stereotwin.api")

PROBLEM_MEDIA_TYPE = "application/problem+json"
PROBLEM_TYPE_BASE = "urn:stereotwin:problem:"


class ProblemResponse(JSONResponse):
    media_type = PROBLEM_MEDIA_TYPE


class Problem(StarletteHTTPException):
    """An HTTP error with a stable ``code`` and a human ``detail``."""

    def __init__(self, status: int, code: str, detail: str, *, headers: dict | None = None, **extra) -> None:
        super().__init__(status_code=status, detail=detail, headers=headers)
        self.code = code
        self.extra = extra


def problem_body(status: int, code: str, detail: str, instance: str, **extra) -> dict:
    try:
        title = HTTPStatus(status).phrase
    except ValueError:
        title = "Error"
    return {
        "type": PROBLEM_TYPE_BASE + code,
        "title": title,
        "status": status,
        "detail": detail,
        "instance": instance,
        "code": code,
        **extra,
    }


def problem_response(request: Request, status: int, code: str, detail: str, *, headers=None, **extra) -> ProblemResponse:
    return ProblemResponse(problem_body(status, code, detail, request.url.path, **extra), status_code=status, headers=headers)


def status_for_science_error(exc: StereoTwinError) -> int:
    """413 too large, 415 not an image / unsupported, 422 any other rejection."""
    if isinstance(exc, ImageTooLargeError):
        return 413
    if isinstance(exc, (NotAnImageError, UnsupportedFormatError)):
        return 415
    return 422


_DEFAULT_CODES = {
    400: "bad_request", 401: "unauthorized", 403: "forbidden", 404: "not_found",
    405: "method_not_allowed", 409: "conflict", 413: "payload_too_large",
    410: "gone", 415: "unsupported_media_type", 422: "validation_error", 503: "unavailable",
    507: "insufficient_storage",
}


def database_problem(request: Request, fault: DatabaseFault) -> ProblemResponse:
    """503 ``database_<kind>`` (507 ``database_full``), ``Retry-After`` where waiting helps."""
    log.error("database fault on %s %s: %s", request.method, request.url.path, fault)
    status = 507 if fault.kind == "full" else 503
    headers = None if fault.retry_after_s is None else {"Retry-After": str(fault.retry_after_s)}
    return problem_response(request, status, f"database_{fault.kind}", str(fault), headers=headers)


def storage_problem(request: Request, fault: StorageFault) -> ProblemResponse:
    """507 ``storage_full`` for a full disk, 503 ``storage_read_only`` otherwise."""
    log.error("storage fault on %s %s: %s (%s)", request.method, request.url.path, fault.strerror,
              fault.__cause__ or fault)
    if fault.full:
        return problem_response(request, 507, "storage_full", fault.strerror)
    return problem_response(request, 503, "storage_read_only", fault.strerror, headers={"Retry-After": "60"})


def missing_file_problem(request: Request, exc: StoredFileMissing) -> ProblemResponse:
    """410 ``file_missing``: the row is there, the file is not (logged: data was lost)."""
    log.error("%s (%s %s)", exc, request.method, request.url.path)
    return problem_response(request, 410, "file_missing",
                            f"{exc}; it cannot be served. The fault has been logged for the operator.")


def infrastructure_problem(request: Request, exc: BaseException) -> ProblemResponse | None:
    """The 503/507/410 answer to an infrastructure fault, or None when ``exc`` is a bug."""
    if isinstance(exc, StoredFileMissing):
        return missing_file_problem(request, exc)
    fault = classify_fault(exc)
    if fault is not None:
        return database_problem(request, fault)
    stored = storage_fault(exc)
    if stored is not None:
        return storage_problem(request, stored)
    return None


def _loc(loc) -> str:
    parts = [str(p) for p in loc if p not in ("body",)] or [str(p) for p in loc]
    return ".".join(parts)


def install(app: FastAPI) -> None:
    """Register the problem+json handlers on ``app``."""

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException):
        code = getattr(exc, "code", None) or _DEFAULT_CODES.get(exc.status_code, "http_error")
        detail = exc.detail if isinstance(exc.detail, str) else str(exc.detail)
        if exc.status_code == 404 and detail == "Not Found":
            detail = f"nothing at {request.url.path}; see /docs for the routes"
        if exc.status_code == 405 and detail == "Method Not Allowed":
            detail = f"{request.method} is not allowed on {request.url.path}; see /docs"
        return problem_response(request, exc.status_code, code, detail, headers=getattr(exc, "headers", None),
                                **getattr(exc, "extra", {}))

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError):
        errors = []
        for err in exc.errors():
            errors.append({"field": _loc(err.get("loc", ())), "message": err.get("msg", "invalid"), "type": err.get("type")})
        summary = "; ".join(f"{e['field']}: {e['message']}" for e in errors[:5]) or "invalid request"
        return problem_response(request, 422, "validation_error", f"the request is not valid: {summary}", errors=errors)

    @app.exception_handler(StereoTwinError)
    async def _science(request: Request, exc: StereoTwinError):
        return problem_response(request, status_for_science_error(exc), exc.code, redact_paths(str(exc)))

    @app.exception_handler(DatabaseFault)
    async def _database(request: Request, exc: DatabaseFault):
        return database_problem(request, exc)

    @app.exception_handler(StorageFault)
    async def _storage(request: Request, exc: StorageFault):
        return storage_problem(request, exc)

    @app.exception_handler(StoredFileMissing)
    async def _missing(request: Request, exc: StoredFileMissing):
        return missing_file_problem(request, exc)

    async def _unexpected(request: Request, exc: Exception):
        # Last guard: a driver error or OSError that escaped the translation in
        # app.core.db / app.storage is still an infrastructure fault, not a bug.
        answer = infrastructure_problem(request, exc)
        if answer is not None:
            return answer
        log.error("unhandled error on %s %s", request.method, request.url.path, exc_info=exc)
        return problem_response(
            request, 500, "internal_error",
            "the server hit an unexpected error; it has been logged. Please report it with the time of the request.",
        )

    # Registered by class so that they are answered inside the routing layer (no
    # re-raise to the server as the catch-all does); ``Exception`` catches the rest.
    for cls in (OSError, sqlite3.Error, SQLAlchemyError, Exception):
        app.add_exception_handler(cls, _unexpected)
