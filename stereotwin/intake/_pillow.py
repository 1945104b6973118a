"""PNG and JPEG: own header parsers (size, pHYs, frames), decoding by Pillow."""

from __future__ import annotations

import struct
import warnings

import numpy as np

from stereotwin.errors import (
    ImageError,
    ImageTooLargeError,
    TruncatedImageError,
    UnsupportedFormatError,
)

from ._source import _Header, _Stream
from ._types import ImageInfo
from ._validate import _check_dims, _corrupt, _pixel_size_from, _reject_stack, _truncated

# ---- PNG -------------------------------------------------------------------


def _probe_png(st: _Stream, max_pixels: int, min_side_px: int) -> _Header:
    head = st.read_at(8, 25)
    if len(head) < 25:
        raise _truncated(33, st.size)
    length, ctype = struct.unpack(">I4s", head[:8])
    if ctype != b"IHDR" or length != 13:
        raise _corrupt("png", "the first chunk is not IHDR")
    width, height, depth, colour = struct.unpack(">IIBB", head[8:18])
    _check_dims(width, height, max_pixels, min_side_px)
    if colour not in (0, 2, 3, 4, 6) or depth not in (1, 2, 4, 8, 16):
        raise _corrupt("png", f"invalid colour type {colour} / bit depth {depth}")
    px_note: tuple[float | None, str] = (None, "")
    frames = 1
    pos = 33
    for _ in range(100_000):
        hdr = st.read_at(pos, 8)
        if len(hdr) < 8:
            raise TruncatedImageError("The PNG is truncated: the file ends before its image data.")
        length, ctype = struct.unpack(">I4s", hdr)
        if pos + 12 + length > st.size:
            raise _truncated(pos + 12 + length, st.size)
        if ctype in (b"IDAT", b"IEND"):
            break
        if ctype == b"pHYs" and length == 9:
            ppx, ppy, unit = struct.unpack(">IIB", st.read_at(pos + 8, 9))
            if unit == 1 and ppx > 0:
                px_note = _pixel_size_from(1e9 / ppx, 1e9 / ppy if ppy > 0 else None, "PNG pHYs chunk")
        elif ctype == b"acTL" and length == 8:
            frames = struct.unpack(">I", st.read_at(pos + 8, 4))[0]
        pos += 12 + length
    _reject_stack(frames)
    dtype = "uint16" if depth == 16 else "uint8"
    samples = {0: 1, 2: 3, 3: 4, 4: 2, 6: 4}[colour]  # palette images expand to RGBA
    info = ImageInfo("png", int(width), int(height), dtype, px_note[0], samples)
    return _Header(info, px_note[1], _read_pillow)


# ---- JPEG ------------------------------------------------------------------

_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


def _probe_jpeg(st: _Stream, max_pixels: int, min_side_px: int) -> _Header:
    pos = 2
    for _ in range(100_000):
        b = st.read_at(pos, 2)
        if len(b) < 2:
            raise TruncatedImageError("The JPEG is truncated: the file ends before its frame header.")
        if b[0] != 0xFF:
            raise _corrupt("jpeg", f"expected a marker at byte {pos}")
        marker = b[1]
        if marker == 0xFF:  # fill byte
            pos += 1
            continue
        if marker in (0x01,) or 0xD0 <= marker <= 0xD7:
            pos += 2
            continue
        if marker in (0xD9, 0xDA):
            raise _corrupt("jpeg", "no frame header before the scan data")
        seg = st.read_at(pos + 2, 2)
        if len(seg) < 2:
            raise TruncatedImageError("The JPEG is truncated: the file ends inside a marker segment.")
        length = struct.unpack(">H", seg)[0]
        if marker in _SOF:
            sof = st.read_at(pos + 4, 6)
            if len(sof) < 6:
                raise TruncatedImageError("The JPEG is truncated: the file ends inside its frame header.")
            precision, height, width, ncomp = struct.unpack(">BHHB", sof)
            break
        pos += 2 + length
    else:  # pragma: no cover - 100 000 empty segments
        raise _corrupt("jpeg", "too many marker segments")
    if height == 0:
        raise UnsupportedFormatError(
            "The JPEG declares its height later in the file (DNL marker), which StereoTwin cannot read."
        )
    _check_dims(width, height, max_pixels, min_side_px)
    if precision != 8:
        raise UnsupportedFormatError(
            f"The JPEG uses {precision}-bit samples; only 8-bit JPEG is supported (save as 16-bit TIFF)."
        )
    _pillow_frames(st, "jpeg")
    # JFIF/EXIF density is dots per inch for printing, never a TEM calibration.
    info = ImageInfo("jpeg", int(width), int(height), "uint8", None, 1 if ncomp == 1 else 3)
    return _Header(info, "JPEG files carry no calibration", _read_pillow)


def _pillow_frames(st: _Stream, fmt: str) -> None:
    """Reject multi-frame files (MPO) using Pillow's lazy header parse."""
    from PIL import Image

    st.fh.seek(0)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            with Image.open(st.fh) as img:
                n = int(getattr(img, "n_frames", 1) or 1)
    except Exception as e:
        raise _map_pillow_error(fmt, e) from e
    _reject_stack(n)


def _map_pillow_error(fmt: str, e: BaseException) -> ImageError:
    from PIL import Image

    if isinstance(e, Image.DecompressionBombError):
        return ImageTooLargeError(f"The {fmt.upper()} image is too large to decode safely ({e}).")
    msg = str(e).lower()
    if "truncat" in msg or isinstance(e, EOFError) or "unexpected end" in msg:
        return TruncatedImageError(
            f"The {fmt.upper()} file is truncated: it ends before all of its pixel data."
        )
    return _corrupt(fmt, e)


def _read_pillow(st: _Stream) -> np.ndarray:
    from PIL import Image

    st.fh.seek(0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with Image.open(st.fh) as img:
            img.load()
            mode = img.mode
            if mode == "P" or mode == "PA":
                img = img.convert("RGBA")
            elif mode == "1":
                img = img.convert("L")
            elif mode in ("CMYK", "YCbCr", "LAB", "HSV"):
                img = img.convert("RGB")
            elif mode == "LA" or mode == "La":
                img = img.getchannel(0)
            return _pillow_array(img)


def _pillow_array(img, strip_bytes: int = 4 << 20) -> np.ndarray:
    """``np.asarray(img)`` without a second full-size copy.

    ``np.asarray`` goes through ``img.tobytes()``, which joins a list of chunks: three
    image-sized buffers at once (Pillow's, the chunks, the joined bytes). Copying row
    strips into the array holds two (Pillow's and the array) plus one strip.
    """
    width, height = img.size
    rows = max(1, strip_bytes // max(1, width * 4))
    first = np.asarray(img.crop((0, 0, width, min(rows, height))))
    out = np.empty((height,) + first.shape[1:], dtype=first.dtype)
    out[: first.shape[0]] = first
    for r0 in range(first.shape[0], height, rows):
        r1 = min(r0 + rows, height)
        out[r0:r1] = np.asarray(img.crop((0, r0, width, r1)))
    return out
