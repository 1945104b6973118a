"""Shapes shared by the resources: timestamps, the job summary, list pages."""

from __future__ import annotations

from datetime import datetime, timezone
from typing import Generic, TypeVar

from pydantic import BaseModel

T = TypeVar("T")


class Page(BaseModel, Generic[T]):
    """A list response: the items of this page and the total number matching."""

    data: list[T]
    count: int


def iso(t: float | None) -> str | None:
    """Epoch seconds as an ISO 8601 UTC string."""
    if t is None:
        return None
    return datetime.fromtimestamp(t, timezone.utc).isoformat().replace("+00:00", "Z")


class JobPublic(BaseModel):
    id: str
    kind: str
    state: str
    progress: float
    message: str | None
    attempts: int
    max_attempts: int
    cancel_requested: bool
    error: str | None
    resource_type: str | None
    resource_id: str | None
    result: dict | None = None
    created_at: str
    started_at: str | None
    finished_at: str | None
    updated_at: str
    events_url: str


def job_public_dict(row) -> dict:
    """A jobs row as the dict of :class:`JobPublic` (kept cheap: this is the hot route)."""
    return {
        "id": row.id,
        "kind": row.kind,
        "state": row.state,
        "progress": row.progress,
        "message": row.message,
        "attempts": row.attempts,
        "max_attempts": row.max_attempts,
        "cancel_requested": bool(row.cancel_requested),
        "error": row.error,
        "resource_type": row.resource_type,
        "resource_id": row.resource_id,
        "result": row.result,
        "created_at": iso(row.created_at),
        "started_at": iso(row.started_at),
        "finished_at": iso(row.finished_at),
        "updated_at": iso(row.updated_at),
        "events_url": f"/api/v1/jobs/{row.id}/events",
    }
