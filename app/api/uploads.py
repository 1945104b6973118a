"""Receiving an uploaded file: chunked copy with an exact byte limit, hashing on the way."""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from fastapi import UploadFile

from app.api.limits import upload_too_large
from app.storage import ArtefactStore

CHUNK_BYTES = 1 << 20


@dataclass
class ReceivedFile:
    path: Path
    sha256: str
    size_bytes: int

    def discard(self) -> None:
        self.path.unlink(missing_ok=True)


async def receive_upload(file: UploadFile, store: ArtefactStore, max_bytes: int) -> ReceivedFile:
    """Copy ``file`` to a temporary file in the store, refusing it past ``max_bytes`` (413)."""
    if file.size is not None and file.size > max_bytes:
        raise upload_too_large(max_bytes)
    digest, size = hashlib.sha256(), 0
    tmp = store.temp_file(suffix=".upload")
    path = Path(tmp.name)
    try:
        with tmp:
            while chunk := await file.read(CHUNK_BYTES):
                size += len(chunk)
                if size > max_bytes:
                    raise upload_too_large(max_bytes)
                digest.update(chunk)
                tmp.write(chunk)
            tmp.flush()
            os.fsync(tmp.fileno())
    except BaseException:
        path.unlink(missing_ok=True)
        raise
    finally:
        await file.close()
    return ReceivedFile(path, digest.hexdigest(), size)


def thumbnail_png(data: np.ndarray, max_side_px: int = 256) -> bytes:
    """A grey PNG preview: 0.5-99.5 percentile stretch, area-averaged down to ``max_side_px``."""
    from io import BytesIO

    from PIL import Image

    arr = np.asarray(data, dtype=np.float64)
    if arr.ndim > 2:
        arr = arr.reshape(arr.shape[-2:]) if arr.size == np.prod(arr.shape[-2:]) else arr[..., 0]
    lo, hi = np.nanpercentile(arr, [0.5, 99.5])
    if not np.isfinite(lo) or not np.isfinite(hi) or hi <= lo:
        lo, hi = float(np.nanmin(arr)), float(np.nanmax(arr)) + 1e-12
    scaled = np.clip((arr - lo) / (hi - lo), 0, 1)
    img = Image.fromarray((scaled * 255).astype(np.uint8), mode="L")
    img.thumbnail((max_side_px, max_side_px), Image.Resampling.BOX)
    buf = BytesIO()
    img.save(buf, format="PNG", optimize=True)
    return buf.getvalue()
