"""Receiving an upload: the multipart file streamed once to its temporary file, hashed on the way.

FastAPI's ``UploadFile`` lets Starlette spool the part to a temporary file of its own,
which the route then copies into the store: two writes, and the copy, its fsync and the
hash ran on the event loop. :func:`receive_form` parses the multipart body itself
(python-multipart's push parser, as Starlette does) and writes the file part straight
to a temporary file in the store's directory, hashing it in the same pass; writes,
hashing and the fsync run in the thread pool in chunks of :data:`CHUNK_BYTES`. The
store then only renames the file into place (:meth:`ArtefactStore.adopt_file`). The
small form fields are kept in memory with a size and count limit.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path

import numpy as np
from fastapi import Request
from fastapi.concurrency import run_in_threadpool
from python_multipart.exceptions import FormParserError
from python_multipart.multipart import MultipartParser, parse_options_header
from starlette.requests import ClientDisconnect

from app.api.limits import upload_too_large
from app.problems import Problem
from app.storage import ArtefactStore

CHUNK_BYTES = 1 << 20
MAX_FIELD_BYTES = 4096
MAX_PARTS = 16


@dataclass
class ReceivedFile:
    """The uploaded file in the store's temporary directory, written and hashed once."""

    path: Path
    sha256: str
    size_bytes: int
    filename: str | None = None

    def discard(self) -> None:
        self.path.unlink(missing_ok=True)


class _FileSink:
    """A temporary file in the store that hashes what it is given; used from the thread pool."""

    def __init__(self, store: ArtefactStore, durable: bool) -> None:
        self._store = store
        self._durable = durable
        self._fh = None
        self.path: Path | None = None
        self.digest = hashlib.sha256()
        self.size_bytes = 0

    def write(self, data: bytes) -> None:
        if self._fh is None:
            self._fh = self._store.temp_file(suffix=".upload")
            self.path = Path(self._fh.name)
        self.digest.update(data)
        self._fh.write(data)
        self.size_bytes += len(data)

    def finish(self) -> Path:
        if self._fh is None:  # an empty file part
            self.write(b"")
        self._fh.flush()
        if self._durable:
            os.fsync(self._fh.fileno())
        self._fh.close()
        return self.path

    def discard(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self.path.unlink(missing_ok=True)


@dataclass
class _Part:
    name: str | None = None
    filename: str | None = None
    headers: list = field(default_factory=list)
    data: bytearray = field(default_factory=bytearray)


@dataclass
class ReceivedForm:
    """The upload's file part and its other form fields (strings)."""

    file: ReceivedFile | None
    fields: dict[str, str]

    def discard(self) -> None:
        if self.file is not None:
            self.file.discard()


def _invalid(detail: str) -> Problem:
    return Problem(400, "invalid_multipart", f"the multipart/form-data body is not valid: {detail}")


class _FormReceiver:
    """Push-parser callbacks collecting fields and queueing file bytes for the sink."""

    def __init__(self, file_field: str, max_file_bytes: int) -> None:
        self.file_field = file_field
        self.max_file_bytes = max_file_bytes
        self.fields: dict[str, str] = {}
        self.file_name: str | None = None
        self.file_seen = False
        self.pending = bytearray()  # file bytes not yet handed to the sink
        self.file_bytes = 0
        self._part = _Part()
        self._header_name = bytearray()
        self._header_value = bytearray()
        self._parts = 0
        self.ended = False  # the closing boundary was seen

    def callbacks(self) -> dict:
        return {
            "on_part_begin": self.on_part_begin, "on_part_data": self.on_part_data,
            "on_part_end": self.on_part_end, "on_header_field": self.on_header_field,
            "on_header_value": self.on_header_value, "on_header_end": self.on_header_end,
            "on_headers_finished": self.on_headers_finished, "on_end": self.on_end,
        }

    def on_end(self) -> None:
        self.ended = True

    def on_part_begin(self) -> None:
        self._parts += 1
        if self._parts > MAX_PARTS:
            raise _invalid(f"more than {MAX_PARTS} parts")
        self._part = _Part()

    def on_header_field(self, data: bytes, start: int, end: int) -> None:
        self._header_name += data[start:end]

    def on_header_value(self, data: bytes, start: int, end: int) -> None:
        self._header_value += data[start:end]

    def on_header_end(self) -> None:
        self._part.headers.append((bytes(self._header_name).lower(), bytes(self._header_value)))
        self._header_name.clear()
        self._header_value.clear()

    def on_headers_finished(self) -> None:
        disposition = next((v for k, v in self._part.headers if k == b"content-disposition"), b"")
        _, options = parse_options_header(disposition)
        if b"name" not in options:
            raise _invalid('a part has no Content-Disposition "name"')
        self._part.name = options[b"name"].decode("utf-8", "replace")
        if self._part.name == self.file_field:
            if self.file_seen:
                raise _invalid(f"more than one {self.file_field!r} part")
            self.file_seen = True
            self.file_name = options[b"filename"].decode("utf-8", "replace") if b"filename" in options else None

    def on_part_data(self, data: bytes, start: int, end: int) -> None:
        if self._part.name == self.file_field:
            self.file_bytes += end - start
            if self.file_bytes > self.max_file_bytes:
                raise upload_too_large(self.max_file_bytes)
            self.pending += data[start:end]
        else:
            if len(self._part.data) + end - start > MAX_FIELD_BYTES:
                raise _invalid(f"the field {self._part.name!r} is longer than {MAX_FIELD_BYTES} bytes")
            self._part.data += data[start:end]

    def on_part_end(self) -> None:
        if self._part.name != self.file_field:
            self.fields[self._part.name] = self._part.data.decode("utf-8", "replace")


async def receive_form(request: Request, store: ArtefactStore, *, max_file_bytes: int,
                       file_field: str = "file", durable: bool = True) -> ReceivedForm:
    """Stream a multipart/form-data body: ``file_field`` to the store's temporary directory.

    Parameters
    ----------
    request : Request
        Its body is consumed.
    store : ArtefactStore
        Whose temporary directory receives the file (same filesystem as the store).
    max_file_bytes : int
        Largest accepted file part, bytes (413 beyond, counted while streaming).
    file_field : str
        Name of the file part.
    durable : bool
        fsync the file at the end (False for a probe, whose file is deleted at once).

    Returns
    -------
    ReceivedForm
        ``file`` is None when the body has no ``file_field`` part. On any error nothing
        is left in the store's temporary directory.
    """
    content_type, params = parse_options_header(request.headers.get("content-type"))
    if content_type != b"multipart/form-data":
        return ReceivedForm(None, {})
    if b"boundary" not in params:
        raise _invalid("the Content-Type has no boundary")
    receiver = _FormReceiver(file_field, max_file_bytes)
    sink = _FileSink(store, durable)
    try:
        parser = MultipartParser(params[b"boundary"], receiver.callbacks())
        async for chunk in request.stream():
            parser.write(chunk)
            if len(receiver.pending) >= CHUNK_BYTES:
                data = bytes(receiver.pending)
                receiver.pending.clear()
                await run_in_threadpool(sink.write, data)
        parser.finalize()
        if not receiver.ended:  # else a cut-off file would pass as a whole one
            raise _invalid("the body ends before its closing boundary")
        if not receiver.file_seen:
            await run_in_threadpool(sink.discard)
            return ReceivedForm(None, receiver.fields)
        await run_in_threadpool(sink.write, bytes(receiver.pending))
        path = await run_in_threadpool(sink.finish)
    except BaseException as exc:
        await run_in_threadpool(sink.discard)
        if isinstance(exc, FormParserError):
            raise _invalid(str(exc) or type(exc).__name__) from None
        if isinstance(exc, ClientDisconnect):  # nobody to answer; not a server error to log
            raise Problem(400, "incomplete_body", "the client disconnected before the body was complete") from None
        raise
    return ReceivedForm(ReceivedFile(path, sink.digest.hexdigest(), sink.size_bytes, receiver.file_name),
                        receiver.fields)


def thumbnail_png(preview: np.ndarray, max_side_px: int = 256) -> bytes:
    """A grey PNG of a (small) preview: 0.5-99.5 percentile stretch, area-averaged down to ``max_side_px``.

    ``preview`` is :attr:`stereotwin.intake.ImageScan.preview` (a box-binned image, a few
    hundred pixels a side), so the percentiles and the float temporaries here are small.
    """
    from PIL import Image

    arr = np.asarray(preview, dtype=np.float64)
    lo, hi = np.nanpercentile(arr, [0.5, 99.5])
    if not np.isfinite(lo) or not np.isfinite(hi) or hi <= lo:
        lo, hi = float(np.nanmin(arr)), float(np.nanmax(arr)) + 1e-12
    scaled = np.clip((arr - lo) / (hi - lo), 0, 1)
    img = Image.fromarray((scaled * 255).astype(np.uint8), mode="L")
    img.thumbnail((max_side_px, max_side_px), Image.Resampling.BOX)
    buf = BytesIO()
    img.save(buf, format="PNG", optimize=True)
    return buf.getvalue()
