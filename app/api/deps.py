"""Typed dependencies, so route signatures stay short."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Annotated

from fastapi import Depends, Request
from sqlalchemy import Connection

from app.api.decode_budget import DecodeBudget
from app.problems import Problem
from app.services import Services


async def get_services(request: Request) -> Services:
    # async: FastAPI would run a plain def in the thread pool, a hop on every request
    return request.app.state.services


ServicesDep = Annotated[Services, Depends(get_services)]


def get_session(services: ServicesDep) -> Iterator[Connection]:
    """A read transaction for the request (writes open their own, see app.core.db)."""
    with services.db.read() as conn:
        yield conn


SessionDep = Annotated[Connection, Depends(get_session)]


def not_found(what: str, ident: str) -> Problem:
    return Problem(404, "not_found", f"no {what} with id {ident!r}")


async def get_decode_budget(request: Request) -> DecodeBudget:
    return request.app.state.decode_budget


DecodeBudgetDep = Annotated[DecodeBudget, Depends(get_decode_budget)]
