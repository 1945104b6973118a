"""Bearer-token check before the request body is read (pure ASGI middleware).

Every path under ``/api/v1`` needs ``Authorization: Bearer <token>`` when
``STEREOTWIN_API_TOKEN`` is set; ``/healthz``, ``/readyz``, ``/docs``, the OpenAPI
document and the page stay public. The check runs on the request headers, before routing
and before a single body byte is received, so an unauthenticated 500 MB upload is
answered 401 at once (with ``Connection: close``, so that the client stops sending and
nothing is spooled), and malformed JSON without a token gets 401, not 422. This is the
only place the token is checked.
"""

from __future__ import annotations

import json
import secrets

from pydantic import SecretStr
from starlette.types import ASGIApp, Receive, Scope, Send

from app.problems import PROBLEM_MEDIA_TYPE, problem_body

PROTECTED_PREFIX = "/api/v1"
_CHALLENGE = b'Bearer realm="stereotwin"'


def token_accepted(token: SecretStr | None, header: str) -> bool:
    """Whether an ``Authorization`` header value passes the bearer-token check.

    ``token`` is the configured secret, or None (no token: everything passes). An empty
    credential (``Bearer`` with nothing after it) never passes.
    """
    if token is None:
        return True
    scheme, _, credential = header.strip().partition(" ")
    credential = credential.strip()
    if scheme.lower() != "bearer" or not credential:
        return False
    return secrets.compare_digest(credential.encode(), token.get_secret_value().encode())


def is_protected(scope: Scope) -> bool:
    """Whether the request's route path (without the ASGI ``root_path``) lies under ``/api/v1``."""
    path = scope["path"]
    root = scope.get("root_path", "")
    if root and path.startswith(root):
        path = path[len(root):]
    return path == PROTECTED_PREFIX or path.startswith(PROTECTED_PREFIX + "/")


class BearerTokenMiddleware:
    """401 problem+json for a protected path without the right token, before the body is read."""

    def __init__(self, app: ASGIApp, *, token: SecretStr | None) -> None:
        self.app = app
        self.token = token

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if self.token is None or scope["type"] != "http" or not is_protected(scope):
            await self.app(scope, receive, send)
            return
        header = ""
        for name, value in scope.get("headers", ()):
            if name == b"authorization":
                header = value.decode("latin-1")
                break
        if token_accepted(self.token, header):
            await self.app(scope, receive, send)
            return
        detail = ("the bearer token is not valid" if header else
                  "this API needs 'Authorization: Bearer <token>' with the token the service was started with")
        body = json.dumps(problem_body(401, "unauthorized", detail, scope["path"])).encode()
        await send({
            "type": "http.response.start",
            "status": 401,
            "headers": [(b"content-type", PROBLEM_MEDIA_TYPE.encode()), (b"content-length", str(len(body)).encode()),
                        (b"www-authenticate", _CHALLENGE), (b"connection", b"close")],
        })
        await send({"type": "http.response.body", "body": body})
