"""EMD (NCEM or Velox HDF5): signals via h5py and RosettaSciIO, header probe, reader."""

from __future__ import annotations

import warnings
from contextlib import contextmanager
from typing import Iterator

import numpy as np

from stereotwin.errors import (
    NotAnImageError,
    StereoTwinError,
    TruncatedImageError,
    UnsupportedFormatError,
)

from ._source import _Header, _Stream
from ._types import ImageInfo
from ._validate import _check_dims, _corrupt, _pixel_size_from, _reject_stack, unit_to_nm


@contextmanager
def _emd_signals(st: _Stream) -> Iterator[list[dict]]:
    """Lazy RosettaSciIO signal dictionaries of an EMD file (NCEM or Velox)."""
    try:
        import h5py
    except ImportError as e:  # pragma: no cover - h5py is a dependency
        raise UnsupportedFormatError("Reading EMD files needs the h5py package, which is not installed.") from e
    from rsciio.emd._api import is_EMD_NCEM, is_EMD_Velox

    st.fh.seek(0)
    try:
        f = h5py.File(st.fh, "r")
    except Exception as e:
        if "truncat" in str(e).lower() or "eof" in str(e).lower():
            raise TruncatedImageError("The EMD (HDF5) file is truncated: it ends before its declared end.") from e
        raise _corrupt("emd", e) from e
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            try:
                if is_EMD_Velox(f):
                    from rsciio.emd._emd_velox import FeiEMDReader

                    reader = FeiEMDReader(lazy=True, select_type="image")
                    reader.read_file(f)
                elif is_EMD_NCEM(f):
                    from rsciio.emd._emd_ncem import EMD_NCEM

                    reader = EMD_NCEM()
                    reader.read_file(f, lazy=True)
                else:
                    raise NotAnImageError(
                        "The file is an HDF5 file but not an EMD (NCEM or Velox) file with an image."
                    )
            except StereoTwinError:
                raise
            except Exception as e:
                raise _corrupt("emd", e) from e
            yield list(reader.dictionaries)
    finally:
        f.close()


def _probe_emd(st: _Stream, max_pixels: int, min_side_px: int) -> _Header:
    with _emd_signals(st) as sigs:
        images = [d for d in sigs if len([s for s in d["data"].shape if s != 1]) >= 2]
        if not images:
            raise NotAnImageError("The EMD file contains no 2D image.")
        if len(images) > 1:
            titles = ", ".join(
                str(d.get("metadata", {}).get("General", {}).get("title", "?")) for d in images
            )
            _reject_stack(len(images), f"separate images ({titles})")
        d = images[0]
        shape = tuple(int(s) for s in d["data"].shape)
        h, w = shape[-2], shape[-1]
        _check_dims(w, h, max_pixels, min_side_px)
        _reject_stack(int(np.prod(shape)) // max(w * h, 1))
        dtype = np.dtype(d["data"].dtype)
        if dtype.kind == "c":
            raise UnsupportedFormatError("The EMD image stores complex numbers, not an image.")
        px, note = None, ""
        axes = d.get("axes", [])
        if len(axes) >= 2:
            ay, ax = axes[-2], axes[-1]
            fx, fy = unit_to_nm(str(ax.get("units", ""))), unit_to_nm(str(ay.get("units", "")))
            if fx is None:
                note = f"the EMD axis unit {ax.get('units')!r} is not a length"
            else:
                sx = abs(float(ax.get("scale", 0) or 0)) * fx
                sy = abs(float(ay.get("scale", 0) or 0)) * fy if fy else None
                px, note = _pixel_size_from(sx if sx > 0 else None, sy, "EMD axis calibration")
    index = sigs.index(d)

    def reader(s: _Stream) -> np.ndarray:
        with _emd_signals(s) as sigs2:
            return np.squeeze(np.asarray(sigs2[index]["data"]))

    return _Header(ImageInfo("emd", w, h, str(dtype), px), note, reader)
