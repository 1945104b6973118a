"""Liveness and readiness (open without a token)."""

from __future__ import annotations

import os
import tempfile

from fastapi import APIRouter
from sqlalchemy import text

from app.api.deps import ServicesDep
from app.problems import Problem
from app.schema import SCHEMA_VERSION, current_version

router = APIRouter(tags=["health"])


@router.get("/healthz", summary="Liveness: the process answers")
async def healthz():
    return {"status": "ok"}


@router.get("/readyz", summary="Readiness: database reachable, data directory writable, schema current")
def readyz(services: ServicesDep):
    checks: dict[str, str] = {}
    try:
        with services.db.read() as conn:
            conn.execute(text("SELECT 1"))
            version = current_version(conn)
        checks["database"] = "ok"
        checks["schema"] = "ok" if version == SCHEMA_VERSION else f"version {version}, expected {SCHEMA_VERSION}"
    except Exception as exc:  # readiness reports, it does not raise
        checks["database"] = f"unreachable: {type(exc).__name__}"
        checks["schema"] = "unknown"
    try:
        fd, path = tempfile.mkstemp(dir=services.settings.tmp_dir, prefix=".ready-")
        os.close(fd)
        os.unlink(path)
        checks["data_dir"] = "ok"
    except OSError as exc:
        checks["data_dir"] = f"not writable: {exc.strerror}"
    if any(v != "ok" for v in checks.values()):
        failing = ", ".join(f"{k}: {v}" for k, v in checks.items() if v != "ok")
        raise Problem(503, "not_ready", f"not ready ({failing})", checks=checks)
    return {"status": "ready", "checks": checks, "schema_version": SCHEMA_VERSION}
