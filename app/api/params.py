"""Bounded query parameters shared by the list and stream routes.

Every integer that reaches SQL must fit the databases' 64-bit ``BIGINT`` (SQLite's
``INTEGER``, PostgreSQL's ``OFFSET``/``bigint``); an unbounded ``int`` lets ``?offset=``
above 2**63 - 1 through to the driver, which fails with a 500. These types answer 422
instead, from the validation that also documents the bounds in the OpenAPI schema.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import Query

from app.core.db import MAX_SQL_INT

MAX_PAGE_SIZE = 1000
"""Most rows one list request returns."""

Limit = Annotated[int, Query(ge=1, le=MAX_PAGE_SIZE, description=f"Rows per page (1..{MAX_PAGE_SIZE}).")]
Offset = Annotated[int, Query(ge=0, le=MAX_SQL_INT, description="Rows to skip (0..2**63-1).")]
EventSeq = Annotated[int, Query(ge=0, le=MAX_SQL_INT, description="Send progress events after this sequence number.")]


def parse_event_id(value: str) -> int | None:
    """A ``Last-Event-ID`` header as a progress sequence number, or None if it is not one.

    Only plain decimal digits within 0..2**63-1 are accepted (at most 19 digits, so a
    huge header costs nothing to reject).
    """
    text = value.strip()
    if not text.isascii() or not text.isdigit() or len(text) > len(str(MAX_SQL_INT)):
        return None
    number = int(text)
    return number if number <= MAX_SQL_INT else None
