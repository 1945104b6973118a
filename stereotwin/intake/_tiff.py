"""TIFF: header probe (tifffile), pixel size from ImageJ metadata or resolution tags, reader."""

from __future__ import annotations

import math
import struct
import warnings
from typing import Any

import numpy as np

from stereotwin.errors import (
    StereoTwinError,
    TruncatedImageError,
    UnsupportedFormatError,
)

from ._source import _Header, _Stream
from ._types import ImageInfo
from ._validate import _check_dims, _corrupt, _pixel_size_from, _reject_stack, _truncated, unit_to_nm


def _probe_tiff(st: _Stream, max_pixels: int, min_side_px: int) -> _Header:
    import tifffile

    ifd = _tiff_first_ifd(st)
    if ifd is not None and ifd + 2 > st.size:
        raise _truncated(ifd + 2, st.size)
    st.fh.seek(0)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            tif = tifffile.TiffFile(st.fh)
    except Exception as e:  # tifffile raises TiffFileError, struct.error, ValueError...
        raise _corrupt("tiff", e) from e
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            page = tif.pages.first
            width, height = int(page.imagewidth), int(page.imagelength)
            _check_dims(width, height, max_pixels, min_side_px)
            n_page = int(np.prod(page.shape))
            try:
                n_series = int(np.prod(tif.series[0].shape))
            except Exception:
                n_series = n_page
            n_frames = max(1, n_series // max(n_page, 1)) * max(1, int(page.imagedepth))
            if tif.is_imagej and tif.imagej_metadata:
                n_frames = max(n_frames, int(tif.imagej_metadata.get("images", 1) or 1))
            _reject_stack(n_frames)
            dtype = page.dtype
            if dtype is None or dtype.kind == "c":
                raise UnsupportedFormatError(
                    "The TIFF stores its pixels in a sample format StereoTwin cannot read "
                    f"(bits per sample {page.bitspersample}, sample format {int(page.sampleformat)}); "
                    "save it as 8/16/32-bit integer or float."
                )
            # declared strips/tiles must lie inside the file
            offsets = np.asarray(page.dataoffsets, dtype=np.int64)
            counts = np.asarray(page.databytecounts, dtype=np.int64)
            if offsets.size and counts.size == offsets.size:
                end = int((offsets + counts).max())
                if end > st.size:
                    raise _truncated(end, st.size)
                if int(page.compression) == 1 and page.bitspersample % 8 == 0:
                    expected = width * height * int(page.samplesperpixel) * page.bitspersample // 8
                    if int(counts.sum()) < expected:
                        raise TruncatedImageError(
                            f"The TIFF is truncated: it declares {expected:,} bytes of "
                            f"uncompressed pixels but its strips hold only {int(counts.sum()):,}."
                        )
            px, note = _tiff_pixel_size(tif, page)
            samples = 3 if int(page.photometric) == 3 else int(page.samplesperpixel)  # palette: RGB
            info = ImageInfo("tiff", width, height, str(dtype), px, samples)
    except StereoTwinError:
        tif.close()
        raise
    except Exception as e:
        tif.close()
        raise _corrupt("tiff", e) from e
    tif.close()
    return _Header(info, note, _read_tiff)


def _tiff_first_ifd(st: _Stream) -> int | None:
    head = st.read_at(0, 16)
    bo = "<" if head[:2] == b"II" else ">"
    try:
        if head[2:4] in (b"*\x00", b"\x00*"):
            return struct.unpack(bo + "I", head[4:8])[0]
        return struct.unpack(bo + "Q", head[8:16])[0]
    except struct.error:
        return None


def _tiff_pixel_size(tif: Any, page: Any) -> tuple[float | None, str]:
    """Pixel size of a TIFF page from ImageJ metadata or resolution tags.

    ImageJ writes ``unit=...`` in its description and XResolution as pixels
    per that unit (ResolutionUnit NONE). Otherwise ResolutionUnit says the unit
    (INCH, the TIFF default when the tag is absent; CENTIMETER; tifffile's
    non-standard MILLIMETER=4 and MICROMETER=5; NONE means no physical unit).
    """
    tags = page.tags

    def res(name: str) -> float | None:
        tag = tags.get(name)
        if tag is None:
            return None
        v = tag.value
        try:
            num, den = (v if isinstance(v, tuple) else (v, 1))[:2]
            r = float(num) / float(den)
        except (TypeError, ValueError, ZeroDivisionError):
            return None
        return r if math.isfinite(r) and r > 0 else None

    xres, yres = res("XResolution"), res("YResolution")
    if xres is None:
        return None, ""
    ij = tif.imagej_metadata if tif.is_imagej else None
    if ij and ij.get("unit") not in (None, ""):
        xf = unit_to_nm(ij.get("unit"))
        yf = unit_to_nm(ij.get("yunit", ij.get("unit")))
        if xf is None:
            return None, f"the ImageJ unit {ij.get('unit')!r} is not a length unit"
        where = "ImageJ metadata"
    else:
        tag = tags.get("ResolutionUnit")
        code = int(tag.value) if tag is not None else 2
        xf = {2: 2.54e7, 3: 1e7, 4: 1e6, 5: 1e3}.get(code)
        yf = xf
        if xf is None:
            return None, ""
        where = "TIFF resolution tags"
    x_nm = xf / xres
    y_nm = yf / yres if (yres is not None and yf is not None) else None
    return _pixel_size_from(x_nm, y_nm, where)


def _read_tiff(st: _Stream) -> np.ndarray:
    import tifffile

    st.fh.seek(0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with tifffile.TiffFile(st.fh) as tif:
            page = tif.pages.first
            data = page.asarray()
            axes = page.axes
            photometric = int(page.photometric)
            colormap = page.colormap if photometric == 3 else None
    if "S" in axes:
        data = np.moveaxis(data, axes.index("S"), -1)
    data = np.squeeze(data)
    if colormap is not None and data.ndim == 2:
        cmap = np.asarray(colormap).T  # (2**bps, 3)
        data = cmap[data]
    elif photometric == 0 and data.dtype.kind in "ui":  # MinIsWhite
        data = np.iinfo(data.dtype).max - data
    return data
