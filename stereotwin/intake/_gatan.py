"""DM3 / DM4 (Gatan DigitalMicrograph): header probe via RosettaSciIO's tag parser, raw reader."""

from __future__ import annotations

import struct
import warnings

import numpy as np

from stereotwin.errors import (
    NotAnImageError,
    StereoTwinError,
    TruncatedImageError,
    UnsupportedFormatError,
)

from ._source import _Header, _Stream
from ._types import ImageInfo
from ._validate import _check_dims, _corrupt, _pixel_size_from, _reject_stack, _truncated, unit_to_nm


def _probe_dm(st: _Stream, max_pixels: int, min_side_px: int, fmt: str) -> _Header:
    from rsciio.digitalmicrograph._api import DigitalMicrographReader, ImageObject

    st.fh.seek(0)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            dm = DigitalMicrographReader(st.fh)
            dm.parse_file()
            dicts = dm.get_image_dictionaries() or []
            images = [ImageObject(d, st.fh) for d in dicts]
    except (struct.error, EOFError) as e:
        raise TruncatedImageError(
            f"The {fmt.upper()} file is truncated: it ends inside its tag directory."
        ) from e
    except Exception as e:
        raise _corrupt(fmt, e) from e
    if not images:
        raise NotAnImageError(f"The {fmt.upper()} file contains no image.")
    _reject_stack(len(images), "separate images")
    im = images[0]
    try:
        shape = tuple(int(s) for s in im.shape)  # (..., rows, cols)
        if len(shape) < 2:
            raise UnsupportedFormatError(
                f"The {fmt.upper()} file holds 1D data (a spectrum?), not an image."
            )
        h, w = shape[-2], shape[-1]
        _check_dims(w, h, max_pixels, min_side_px)
        _reject_stack(int(np.prod(shape)) // max(w * h, 1))
        data_tag = im.imdict.ImageData.Data
        if not isinstance(data_tag, dict) or "offset" not in data_tag:
            raise _corrupt(fmt, "the image data tag has no offset")
        end = int(data_tag["offset"]) + int(data_tag["size_bytes"])
        if end > st.size:
            raise _truncated(end, st.size)
        try:
            dtype = np.dtype(im.dtype)
        except (NotImplementedError, TypeError, KeyError) as e:
            raise UnsupportedFormatError(
                f"The {fmt.upper()} image has a data type StereoTwin cannot read "
                f"(DM type {im.imdict.ImageData.DataType})."
            ) from e
        if dtype.kind == "c" or im.imdict.ImageData.DataType in (5, 27, 28):
            raise UnsupportedFormatError(
                f"The {fmt.upper()} file holds complex (FFT) data, not an image; export the real-space image."
            )
        if int(data_tag["size"]) != int(np.prod(shape)):
            raise _corrupt(fmt, "the data size does not match the image dimensions")
        px, note = None, ""
        try:
            scales, units = list(im.scales), list(im.units)
            sy, sx = float(scales[-2]), float(scales[-1])
            fy, fx = unit_to_nm(units[-2]), unit_to_nm(units[-1])
            if not str(units[-1]).strip():
                note = f"the {fmt.upper()} image is not spatially calibrated"
            elif fx is None:
                note = f"the {fmt.upper()} calibration unit {units[-1]!r} is not a length"
            else:
                px, note = _pixel_size_from(abs(sx) * fx, abs(sy) * fy if fy else None,
                                            f"{fmt.upper()} calibration")
        except Exception:
            px, note = None, ""
        dtype_name = "uint8" if dtype.names else str(dtype)
        endian = "<" if dm.endian == "little" else ">"
        offset, nbytes = int(data_tag["offset"]), int(data_tag["size_bytes"])
    except StereoTwinError:
        raise
    except Exception as e:
        raise _corrupt(fmt, e) from e

    def reader(s: _Stream) -> np.ndarray:
        buf = s.read_at(offset, nbytes)
        if len(buf) < nbytes:
            raise _truncated(offset + nbytes, s.size)
        if dtype.names:  # B, G, R, A bytes
            arr = np.frombuffer(buf, dtype=np.uint8).reshape(h, w, 4)[..., [2, 1, 0]]
        else:
            arr = np.frombuffer(buf, dtype=dtype.newbyteorder(endian)).reshape(h, w)
        return arr

    return _Header(ImageInfo(fmt, w, h, dtype_name, px, 3 if dtype.names else 1), note, reader)
