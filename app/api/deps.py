"""Typed dependencies, so route signatures stay short."""

from __future__ import annotations

import secrets
from collections.abc import Iterator
from typing import Annotated

from fastapi import Depends, Request
from sqlalchemy import Connection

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


def token_accepted(token, header: str) -> bool:
    """Whether an ``Authorization`` header value passes the bearer-token check.

    ``token`` is the configured ``SecretStr`` or None (no token: everything passes).
    """
    if token is None:
        return True
    scheme, _, credential = header.partition(" ")
    expected = token.get_secret_value().encode()
    return scheme.lower() == "bearer" and secrets.compare_digest(credential.strip().encode(), expected)


async def require_token(request: Request) -> None:
    """Bearer-token check, active only when ``STEREOTWIN_API_TOKEN`` is set."""
    token = request.app.state.services.settings.api_token
    if token is None:
        return
    header = request.headers.get("authorization", "")
    if not token_accepted(token, header):
        raise Problem(
            401, "unauthorized",
            "this API needs 'Authorization: Bearer <token>' with the token the service was started with"
            if not header else "the bearer token is not valid",
            headers={"WWW-Authenticate": 'Bearer realm="stereotwin"'},
        )


def not_found(what: str, ident: str) -> Problem:
    return Problem(404, "not_found", f"no {what} with id {ident!r}")
