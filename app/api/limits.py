"""Request-size limits enforced while the body streams in (pure ASGI middleware).

A declared ``Content-Length`` over the limit is refused before any byte is read; a
body without one (chunked) is counted as it arrives and refused as soon as it
passes the limit. Upload routes get ``max_upload_bytes`` plus room for the multipart
framing and form fields; every other route gets ``max_body_bytes``. The upload route
itself counts the file's bytes again, exactly (see ``app.api.routes.images``).
"""

from __future__ import annotations

import json

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from app.problems import PROBLEM_MEDIA_TYPE, Problem, problem_body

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
