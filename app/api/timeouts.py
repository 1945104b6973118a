"""Slow clients: a header timeout in the HTTP server, a body timeout in ASGI.

Uvicorn closes idle keep-alive connections but has no limit on how long a client may
take to send its request line and headers, so 300 connections that send a header byte
now and then (slowloris) are held forever. :class:`HeaderTimeoutProtocol` is uvicorn's
HTTP protocol (httptools where installed, like ``--http auto``, else h11) with a timer
from the first byte a request could start with (connection made, or the first byte
after a finished response) to its complete headers; past
``STEREOTWIN_HEADER_TIMEOUT_SECONDS`` it answers 408 and closes. Select it with
``uvicorn app.main:app --http app.api.timeouts:HeaderTimeoutProtocol`` (``app.serve``
does). Headers cannot be timed in ASGI: the application sees a request only once they
are complete.

:class:`BodyTimeoutMiddleware` bounds the pause between two chunks of a request body
(``STEREOTWIN_BODY_TIMEOUT_SECONDS``), the rule of nginx's ``client_body_timeout``: a
slow but steady upload of 512 MB is fine, a stalled one is answered 408 problem+json
with ``Connection: close``. Once the body is complete, ``receive`` is passed through
untouched (it then only waits for a disconnect, e.g. under an event stream).
"""

from __future__ import annotations

import asyncio

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from app.problems import Problem

try:  # the protocol `--http auto` would pick
    from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol as _ServerProtocol
except ImportError:  # pragma: no cover - uvicorn without its [standard] extras
    from uvicorn.protocols.http.h11_impl import H11Protocol as _ServerProtocol

_TIMEOUT_408 = b"the request headers were not received in time\n"
_RESPONSE_408 = (
    b"HTTP/1.1 408 Request Timeout\r\ncontent-type: text/plain; charset=utf-8\r\n"
    b"content-length: " + str(len(_TIMEOUT_408)).encode() + b"\r\nconnection: close\r\n\r\n" + _TIMEOUT_408
)


class RequestBodyTimeout(Problem):
    def __init__(self, timeout_s: float) -> None:
        super().__init__(
            408, "request_timeout",
            f"the request body stalled: no data for {timeout_s:g} s (STEREOTWIN_BODY_TIMEOUT_SECONDS)",
            headers={"Connection": "close"},
        )


class BodyTimeoutMiddleware:
    """408 when the next body chunk does not arrive within ``timeout_s`` seconds."""

    def __init__(self, app: ASGIApp, *, timeout_s: float) -> None:
        self.app = app
        self.timeout_s = timeout_s

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        body_done = False

        async def timed_receive() -> Message:
            nonlocal body_done
            if body_done:
                return await receive()
            try:
                message = await asyncio.wait_for(receive(), self.timeout_s)
            except TimeoutError:
                raise RequestBodyTimeout(self.timeout_s) from None
            if message["type"] != "http.request" or not message.get("more_body", False):
                body_done = True
            return message

        await self.app(scope, timed_receive, send)


def _header_timeout_s() -> float:
    from app.core.config import get_settings

    return get_settings().header_timeout_seconds


class HeaderTimeoutProtocol(_ServerProtocol):
    """Uvicorn's HTTP protocol, closing connections whose headers take too long (408).

    ``header_timeout_s`` defaults to ``STEREOTWIN_HEADER_TIMEOUT_SECONDS``.
    """

    header_timeout_s: float | None = None

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        if self.header_timeout_s is None:
            type(self).header_timeout_s = _header_timeout_s()
        self._header_timer: asyncio.TimerHandle | None = None
        self._cycle_before = None

    def connection_made(self, transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self._arm_header_timer()

    def data_received(self, data: bytes) -> None:
        if self._header_timer is None and (self.cycle is None or self.cycle.response_complete):
            self._arm_header_timer()  # the first byte of the next request on a kept-alive connection
        super().data_received(data)
        if self._header_timer is not None and (
            self.cycle is not self._cycle_before  # a new request's headers are complete
            or self.transport.get_protocol() is not self  # upgraded (WebSocket): no longer ours
        ):
            self._disarm_header_timer()

    def connection_lost(self, exc: Exception | None) -> None:
        self._disarm_header_timer()
        super().connection_lost(exc)

    def _arm_header_timer(self) -> None:
        self._cycle_before = self.cycle
        self._header_timer = self.loop.call_later(self.header_timeout_s, self._on_header_timeout)

    def _disarm_header_timer(self) -> None:
        if self._header_timer is not None:
            self._header_timer.cancel()
            self._header_timer = None

    def _on_header_timeout(self) -> None:
        self._header_timer = None
        if self.cycle is self._cycle_before and not self.transport.is_closing():
            self.transport.write(_RESPONSE_408)
            self.transport.close()
