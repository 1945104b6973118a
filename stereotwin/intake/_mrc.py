"""MRC: header probe, pixel size from cell / grid, reader (mrcfile, read-only)."""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np

from stereotwin.errors import UnsupportedFormatError

from ._source import _Header, _mrc_data_bytes, _mrc_fields, _Stream
from ._types import ImageInfo
from ._validate import _check_dims, _corrupt, _pixel_size_from, _reject_stack, _truncated


def _probe_mrc(st: _Stream, max_pixels: int, min_side_px: int) -> _Header:
    head = st.read_at(0, 1024)
    if len(head) < 1024:
        raise _truncated(1024, st.size)
    f = _mrc_fields(head)
    if f is None:
        raise _corrupt("mrc", "the header's dimensions or mode are invalid")
    _, nx, ny, nz, mode, nsymbt = f
    _check_dims(nx, ny, max_pixels, min_side_px)
    _reject_stack(nz, "sections (a stack or volume)")
    if mode in (3, 4):
        raise UnsupportedFormatError(
            f"The MRC file stores complex numbers (mode {mode}), not an image; export the real-space image."
        )
    end = 1024 + nsymbt + _mrc_data_bytes(nx, ny, nz, mode)
    if end > st.size:
        raise _truncated(end, st.size)
    mrc = _mrc_interpreter(st, header_only=True)
    try:
        vs = mrc.voxel_size
        x_nm, y_nm = float(vs.x) / 10.0, float(vs.y) / 10.0  # voxel_size is in angstrom
    except Exception:
        x_nm = y_nm = 0.0
    px, note = _pixel_size_from(x_nm if x_nm > 0 else None, y_nm, "MRC header (cell / grid)")
    dtype = {0: "int8", 1: "int16", 2: "float32", 6: "uint16", 12: "float16", 16: "uint8", 101: "uint8"}[mode]
    try:
        from mrcfile.utils import data_dtype_from_header

        dt = np.dtype(data_dtype_from_header(mrc.header))
        dtype = "uint8" if dt.names else str(dt.newbyteorder("="))
    except Exception:
        pass
    return _Header(ImageInfo("mrc", nx, ny, dtype, px, 3 if mode == 16 else 1), note, _read_mrc)


def _mrc_interpreter(st: _Stream, header_only: bool) -> Any:
    from mrcfile.mrcinterpreter import MrcInterpreter

    # Read-only on purpose: a plain MrcInterpreter flushes (rewrites and
    # truncates) its stream when garbage-collected, which would damage the
    # caller's file object.
    st.fh.seek(0)
    mrc = MrcInterpreter(permissive=True)
    mrc._read_only = True
    mrc._iostream = st.fh
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            mrc._read(header_only)
    except Exception as e:
        raise _corrupt("mrc", e) from e
    return mrc


def _read_mrc(st: _Stream) -> np.ndarray:
    mrc = _mrc_interpreter(st, header_only=False)
    if mrc.data is None:
        raise _corrupt("mrc", "mrcfile could not read the data block")
    data = np.asarray(mrc.data)
    if data.dtype.names:  # mode 16 RGB record array
        data = np.stack([data[n] for n in data.dtype.names], axis=-1)
    return np.squeeze(data)
