"""TEM image intake: detect, probe, validate and read one 2D micrograph.

The API validates every upload with this module before a job is queued, and
the worker reads the image with it, so both sides accept and reject exactly
the same files. Only numpy, tifffile, Pillow, mrcfile, h5py and RosettaSciIO
are imported (never torch).

Formats are recognised by their magic bytes, never by the file name:

======  ==========================================  =============================
format  recognised by                               read with
======  ==========================================  =============================
tiff    ``II*\\0`` / ``MM\\0*`` (and BigTIFF)        tifffile
png     the 8-byte PNG signature                     own header parser + Pillow
jpeg    ``FF D8 FF``                                 own header parser + Pillow
dm3     big-endian version 3 + byte-order word      RosettaSciIO's DM tag parser
dm4     big-endian version 4 + byte-order word      RosettaSciIO's DM tag parser
emd     the HDF5 signature (offset 0/512/1024/2048)  h5py + RosettaSciIO EMD readers
mrc     ``MAP `` at byte 208 (MRC2014), or an old   mrcfile
        header whose size matches the file exactly
======  ==========================================  =============================

Every check that can be made from the header is made before any pixel data is
read or any pixel buffer allocated: empty file, unknown format, declared size
over ``max_pixels`` (this is what stops decompression bombs: Pillow's own
``MAX_IMAGE_PIXELS`` is not relied on), declared size under ``min_side_px``,
stacks, and (TIFF, MRC, DM) declared data running past the end of the file.
Errors raised by third-party readers are re-raised as the matching
:mod:`stereotwin.errors` class with the original as ``__cause__``.

Choices the paper leaves open (see also ``docs/intake.md``):

* **Minimum side, 16 px** (``MIN_SIDE_PX``). A particle must be separated from
  the border by background and have an outline of several pixels for the
  radial function to mean anything; 16 px leaves at most a ~14 px particle with
  a one-pixel margin, already coarser than any useful radial sampling. 1 x 1,
  16 x 8 and similar images are clearly not micrographs. Callers may pass
  another ``min_side_px``.
* **Pixel-size range 1e-3 .. 1e3 nm** (``MIN_PIXEL_SIZE_NM``,
  ``MAX_PIXEL_SIZE_NM``): 1 pm is finer than any TEM sampling, 1 um per pixel
  coarser than any nanoparticle micrograph. An explicit value outside it is a
  :class:`~stereotwin.errors.ParameterError`. A *metadata* value outside it
  (typically the 72 or 96 dpi a desktop program writes into TIFF/PNG) is not a
  calibration: it is ignored (``metadata_pixel_size_nm`` is ``None``) and the
  caller must give ``pixel_size_nm``; the error message names the ignored value.
* **Non-square pixels** in the metadata (x and y sizes differ by more than
  0.1 %) are treated the same way: the metadata is ignored, never silently
  halved, and the caller must decide.
* **Colour.** RGB(A) images whose three colour channels are identical are
  grey images saved as colour and become that channel exactly. Other colour
  images are converted by ITU-R BT.601 luma, ``0.299 R + 0.587 G + 0.114 B``
  (the weights Pillow's ``convert('L')`` uses, so a PNG gives the same grey
  image here and in any Pillow-based tool). Alpha is ignored. Palette images
  are expanded through their palette first.
* **Stacks.** Only a single 2D frame is accepted. A TIFF/MRC/DM/EMD stack or a
  multi-frame PNG/JPEG (APNG, MPO) raises
  :class:`~stereotwin.errors.UnsupportedFormatError`: picking a frame silently
  (the first? the sum?) would analyse something the user did not choose; the
  user can export the frame they mean. Singleton axes (1 x H x W) are fine.
  Files holding several separate images (e.g. Velox HAADF + BF) are rejected
  the same way.
* **Intensity.** Values are converted to float32 without rescaling (counts
  stay counts). Integers above 2**24 lose precision in float32, which is far
  below detector noise. TIFF ``MinIsWhite`` integer images are inverted
  (``max - value``) so that larger is always brighter.
* **Orientation.** Arrays are ``(row, col)`` as stored in the file; no format
  is flipped (MRC's y-up display convention is not applied).
* **File objects** are read from their start (``seek(0)``); non-seekable
  streams are read into memory first.
"""

from __future__ import annotations

import io
import math
import os
import re
import struct
import warnings
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any, BinaryIO, Callable, Iterator

import numpy as np

from stereotwin.errors import (
    ConstantImageError,
    CorruptImageError,
    EmptyFileError,
    ImageError,
    ImageTooLargeError,
    ImageTooSmallError,
    MissingPixelSizeError,
    NonFiniteImageError,
    NotAnImageError,
    ParameterError,
    StereoTwinError,
    TruncatedImageError,
    UnsupportedFormatError,
)

__all__ = [
    "DEFAULT_MAX_PIXELS",
    "MIN_SIDE_PX",
    "MIN_PIXEL_SIZE_NM",
    "MAX_PIXEL_SIZE_NM",
    "FORMATS",
    "ImageInfo",
    "TEMImage",
    "probe_image",
    "read_image",
    "validate_pixel_size_nm",
    "unit_to_nm",
]

#: Largest accepted ``width * height`` by default (8192 x 8192 = 67 108 864).
DEFAULT_MAX_PIXELS = 8192 * 8192
#: Smallest accepted side of an image, in pixels (see module docstring).
MIN_SIDE_PX = 16
#: Sane range of a pixel size in nm (see module docstring).
MIN_PIXEL_SIZE_NM = 1e-3
MAX_PIXEL_SIZE_NM = 1e3
#: Format names ``ImageInfo.format`` can take.
FORMATS = ("tiff", "png", "jpeg", "dm3", "dm4", "emd", "mrc")

# ITU-R BT.601 luma weights (those of Pillow's convert("L")).
_LUMA_RGB = (0.299, 0.587, 0.114)
# Relative difference between x and y pixel sizes above which pixels count as
# non-square (rational TIFF resolutions and float32 MRC cells round far below it).
_SQUARE_RTOL = 1e-3

_SUPPORTED_TEXT = "TIFF, PNG, JPEG, DM3, DM4, EMD or MRC"


# ----------------------------------------------------------------------------
# public data classes


@dataclass(frozen=True)
class ImageInfo:
    """What a file declares about its image, read from the header only.

    Attributes
    ----------
    format : str
        One of ``'tiff' | 'png' | 'jpeg' | 'dm3' | 'dm4' | 'emd' | 'mrc'``.
    width : int
        Number of columns, px.
    height : int
        Number of rows, px.
    dtype : str
        numpy name of the stored sample type (e.g. ``'uint16'``, ``'float32'``);
        for colour images the type of one channel.
    metadata_pixel_size_nm : float or None
        Pixel size the file's metadata gives, nm per pixel; ``None`` when the
        file has none, or one that is not a usable calibration (out of range,
        non-square, not a length unit).
    """

    format: str
    width: int
    height: int
    dtype: str
    metadata_pixel_size_nm: float | None


@dataclass(frozen=True, eq=False)
class TEMImage:
    """One grey-scale TEM image with its pixel size.

    ``eq=False`` because an element-wise array comparison has no single truth
    value (and a frozen, eq dataclass would try to hash the array).

    Attributes
    ----------
    data : numpy.ndarray, shape (H, W), float32, C-contiguous, read-only
        Intensities as stored (no rescaling), ``(row, col)``.
    pixel_size_nm : float
        Side of one pixel, nm.
    pixel_size_source : str
        ``'metadata'`` (from the file) or ``'override'`` (given by the caller).
    info : ImageInfo
        What the header declared.
    """

    data: np.ndarray
    pixel_size_nm: float
    pixel_size_source: str
    info: ImageInfo

    def __post_init__(self) -> None:
        data = self.data
        if not isinstance(data, np.ndarray) or data.ndim != 2:
            raise ParameterError("TEMImage.data must be a 2D numpy array.")
        if data.dtype != np.float32 or not data.flags.c_contiguous:
            raise ParameterError("TEMImage.data must be a C-contiguous float32 array.")
        if self.pixel_size_source not in ("metadata", "override"):
            raise ParameterError(
                "TEMImage.pixel_size_source must be 'metadata' or 'override', "
                f"not {self.pixel_size_source!r}."
            )
        object.__setattr__(self, "pixel_size_nm", validate_pixel_size_nm(self.pixel_size_nm))
        if data.flags.writeable:
            data = data.view()
            data.flags.writeable = False
            object.__setattr__(self, "data", data)

    @property
    def width(self) -> int:
        """Number of columns, px."""
        return int(self.data.shape[1])

    @property
    def height(self) -> int:
        """Number of rows, px."""
        return int(self.data.shape[0])


# ----------------------------------------------------------------------------
# validation helpers


def validate_pixel_size_nm(value: Any) -> float:
    """Check a pixel size and return it as a float.

    Parameters
    ----------
    value : float
        Side of one pixel, nm.

    Returns
    -------
    float
        ``value`` as a Python float, nm.

    Raises
    ------
    ParameterError
        If ``value`` is not a real number, not finite, not positive, or outside
        ``MIN_PIXEL_SIZE_NM .. MAX_PIXEL_SIZE_NM``.
    """
    if isinstance(value, (bool, np.bool_)) or not isinstance(
        value, (int, float, np.integer, np.floating)
    ):
        raise ParameterError(
            f"pixel_size_nm must be a number of nanometres per pixel, not {value!r}."
        )
    v = float(value)
    if not math.isfinite(v) or v <= 0:
        raise ParameterError(
            f"pixel_size_nm must be a positive finite number of nanometres, not {value!r}."
        )
    if not (MIN_PIXEL_SIZE_NM <= v <= MAX_PIXEL_SIZE_NM):
        raise ParameterError(
            f"pixel_size_nm = {v:g} nm is outside the accepted range "
            f"{MIN_PIXEL_SIZE_NM:g} to {MAX_PIXEL_SIZE_NM:g} nm per pixel."
        )
    return v


def _validate_positive_int(name: str, value: Any) -> int:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ParameterError(f"{name} must be a positive integer, not {value!r}.")
    return int(value)


_UNIT_NM = {
    "pm": 1e-3, "picometer": 1e-3, "picometers": 1e-3, "picometre": 1e-3, "picometres": 1e-3,
    "a": 0.1, "å": 0.1, "\u212b": 0.1, "angstrom": 0.1, "angstroms": 0.1,
    "ångström": 0.1, "ångströms": 0.1, "angstroem": 0.1,
    "nm": 1.0, "nanometer": 1.0, "nanometers": 1.0, "nanometre": 1.0, "nanometres": 1.0,
    "µm": 1e3, "μm": 1e3, "um": 1e3, "micron": 1e3, "microns": 1e3,
    "micrometer": 1e3, "micrometers": 1e3, "micrometre": 1e3, "micrometres": 1e3,
    "mm": 1e6, "millimeter": 1e6, "millimeters": 1e6, "millimetre": 1e6, "millimetres": 1e6,
    "cm": 1e7, "centimeter": 1e7, "centimeters": 1e7, "centimetre": 1e7, "centimetres": 1e7,
    "m": 1e9, "meter": 1e9, "meters": 1e9, "metre": 1e9, "metres": 1e9,
    "in": 2.54e7, "inch": 2.54e7, "inches": 2.54e7,
}


def unit_to_nm(unit: Any) -> float | None:
    """Nanometres in one ``unit``, or ``None`` when it is not a length unit.

    Accepts the spellings TEM software and ImageJ write: ``nm``, ``Å``/``A``/
    ``angstrom``, ``µm``/``μm``/``um``/``micron``, ``pm``, ``mm``, ``cm``, ``m``,
    ``inch``, and ImageJ's ``\\u00B5m``-style escapes.

    Parameters
    ----------
    unit : str or bytes

    Returns
    -------
    float or None
        nm per ``unit``.
    """
    if isinstance(unit, bytes):
        unit = unit.decode("utf-8", "replace")
    if not isinstance(unit, str):
        return None
    s = re.sub(r"\\u([0-9a-fA-F]{4})", lambda m: chr(int(m.group(1), 16)), unit)
    s = s.strip().replace(" ", "")
    # "A" (angstrom) and "m" are case-sensitive in principle; no other unit
    # collides after lower-casing, and "Mm" is not a microscope unit.
    return _UNIT_NM.get(s.lower())


def _pixel_size_from(x_nm: float | None, y_nm: float | None, where: str) -> tuple[float | None, str]:
    """Apply the square-pixel and range rules to metadata sizes.

    Returns ``(size_nm or None, note)``; the note explains an ignored value.
    """
    if x_nm is None or not math.isfinite(x_nm) or x_nm <= 0:
        return None, ""
    if y_nm is not None and math.isfinite(y_nm) and y_nm > 0:
        if abs(x_nm - y_nm) > _SQUARE_RTOL * max(x_nm, y_nm):
            return None, (
                f"the {where} gives non-square pixels ({x_nm:.6g} nm x {y_nm:.6g} nm), "
                "which StereoTwin does not use"
            )
    if not (MIN_PIXEL_SIZE_NM <= x_nm <= MAX_PIXEL_SIZE_NM):
        return None, (
            f"the {where} gives {x_nm:.6g} nm per pixel, outside "
            f"{MIN_PIXEL_SIZE_NM:g} to {MAX_PIXEL_SIZE_NM:g} nm (likely a screen or print "
            "resolution, not a calibration)"
        )
    return float(x_nm), ""


# ----------------------------------------------------------------------------
# sources


class _Stream:
    """A seekable binary stream over the source, with its size in bytes."""

    def __init__(self, fh: BinaryIO, size: int, name: str):
        self.fh = fh
        self.size = size
        self.name = name

    def read_at(self, offset: int, n: int) -> bytes:
        self.fh.seek(offset)
        return self.fh.read(n)


@contextmanager
def _open_source(source: Any) -> Iterator[_Stream]:
    if isinstance(source, (bytes, bytearray, memoryview)):
        data = bytes(source)
        yield _Stream(io.BytesIO(data), len(data), "")
        return
    if isinstance(source, (str, os.PathLike)):
        path = os.fspath(source)
        if isinstance(path, bytes):
            path = os.fsdecode(path)
        try:
            fh = open(path, "rb")
        except FileNotFoundError as e:
            raise ParameterError(f"There is no file at {path!r}.") from e
        except IsADirectoryError as e:
            raise ParameterError(f"{path!r} is a directory, not an image file.") from e
        except OSError as e:
            raise ParameterError(f"The file {path!r} cannot be opened ({e.strerror}).") from e
        with fh:
            fh.seek(0, os.SEEK_END)
            size = fh.tell()
            fh.seek(0)
            yield _Stream(fh, size, path)
        return
    if isinstance(source, io.TextIOBase):
        raise ParameterError("The image must be opened in binary mode ('rb'), not text mode.")
    if hasattr(source, "read"):
        seekable = False
        try:
            seekable = bool(source.seekable())
        except (AttributeError, OSError, ValueError):
            seekable = False
        if seekable:
            source.seek(0, os.SEEK_END)
            size = source.tell()
            source.seek(0)
            yield _Stream(source, size, "")
            return
        data = source.read()
        if not isinstance(data, (bytes, bytearray)):
            raise ParameterError("The image file object must return bytes (open it in binary mode).")
        yield _Stream(io.BytesIO(bytes(data)), len(data), "")
        return
    raise ParameterError(
        "The image source must be a path, bytes or a binary file object, "
        f"not {type(source).__name__}."
    )


# ----------------------------------------------------------------------------
# header probing


@dataclass
class _Header:
    """Internal probe result: the public info plus what reading needs."""

    info: ImageInfo
    note: str = ""  # why metadata_pixel_size_nm is None despite some metadata
    reader: Callable[[_Stream], np.ndarray] | None = field(default=None, repr=False)


def _sniff(st: _Stream) -> str:
    head = st.read_at(0, 1024)
    if head[:4] in (b"II*\x00", b"MM\x00*", b"II+\x00", b"MM\x00+"):
        return "tiff"
    if head[:8] == b"\x89PNG\r\n\x1a\n":
        return "png"
    if head[:3] == b"\xff\xd8\xff":
        return "jpeg"
    hdf5 = b"\x89HDF\r\n\x1a\n"
    if head[:8] == hdf5 or any(st.read_at(off, 8) == hdf5 for off in (512, 1024, 2048)):
        return "emd"
    if len(head) >= 16:
        version = struct.unpack(">I", head[:4])[0]
        if version == 3 and struct.unpack(">I", head[8:12])[0] in (0, 1):
            return "dm3"
        if version == 4 and struct.unpack(">I", head[12:16])[0] in (0, 1):
            return "dm4"
    if len(head) >= 212 and head[208:212] == b"MAP ":
        return "mrc"
    if len(head) >= 1024 and _old_mrc_matches(head, st.size):
        return "mrc"
    kind = "text" if _looks_like_text(head) else "data"
    raise NotAnImageError(
        f"The file is not an image in a supported format ({_SUPPORTED_TEXT}); "
        f"its first bytes look like {kind}."
    )


def _looks_like_text(head: bytes) -> bool:
    try:
        head[:512].decode("utf-8")
    except UnicodeDecodeError:
        return False
    return True


_MRC_MODE_BYTES = {0: 1.0, 1: 2.0, 2: 4.0, 3: 4.0, 4: 8.0, 6: 2.0, 12: 2.0, 16: 3.0, 101: 0.5}


def _mrc_fields(head: bytes) -> tuple[str, int, int, int, int, int] | None:
    """(byte order, nx, ny, nz, mode, nsymbt) of an MRC header, or None."""
    stamp = head[212:214]
    orders = ["<"] if stamp in (b"\x44\x44", b"\x44\x41") else [">"] if stamp == b"\x11\x11" else ["<", ">"]
    for bo in orders:
        nx, ny, nz, mode = struct.unpack(bo + "4i", head[:16])
        nsymbt = struct.unpack(bo + "i", head[92:96])[0]
        if mode in _MRC_MODE_BYTES and nx > 0 and ny > 0 and nz > 0 and nsymbt >= 0:
            return bo, nx, ny, nz, mode, nsymbt
    return None


def _mrc_data_bytes(nx: int, ny: int, nz: int, mode: int) -> int:
    if mode == 101:
        return (nx + 1) // 2 * ny * nz
    return int(nx * ny * nz * _MRC_MODE_BYTES[mode])


def _old_mrc_matches(head: bytes, size: int) -> bool:
    f = _mrc_fields(head)
    return f is not None and size == 1024 + f[5] + _mrc_data_bytes(f[1], f[2], f[3], f[4])


def _check_dims(width: int, height: int, max_pixels: int, min_side_px: int) -> None:
    n = int(width) * int(height)
    if n > max_pixels:
        side = math.isqrt(max_pixels)
        limit = f"{max_pixels:,} pixels" + (f" ({side} x {side})" if side * side == max_pixels else "")
        raise ImageTooLargeError(
            f"The image declares {width} x {height} = {n:,} pixels, more than the limit of "
            f"{limit}; crop or bin it before uploading."
        )
    if min(width, height) < min_side_px:
        raise ImageTooSmallError(
            f"The image is {width} x {height} pixels, but both sides must be at least "
            f"{min_side_px} pixels to hold a particle."
        )


def _reject_stack(n_frames: int, what: str = "frames") -> None:
    if n_frames > 1:
        raise UnsupportedFormatError(
            f"The file holds {n_frames} {what}, but StereoTwin reads a single 2D image; "
            "export the one you want to analyse as its own file."
        )


def _truncated(declared: int, size: int) -> TruncatedImageError:
    return TruncatedImageError(
        f"The file is truncated: its header declares data up to byte {declared:,}, "
        f"but the file has only {size:,} bytes."
    )


_ARTICLE = {"mrc": "an", "emd": "an"}


def _corrupt(fmt: str, e: BaseException | str) -> CorruptImageError:
    detail = str(e).strip().rstrip(".") or type(e).__name__
    detail = (detail.splitlines() or [type(e).__name__])[0][:200]
    return CorruptImageError(
        f"The file starts like {_ARTICLE.get(fmt, 'a')} {fmt.upper()} image but cannot be "
        f"decoded ({detail})."
    )


# ---- TIFF ------------------------------------------------------------------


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
            info = ImageInfo("tiff", width, height, str(dtype), px)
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
    info = ImageInfo("png", int(width), int(height), dtype, px_note[0])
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
    info = ImageInfo("jpeg", int(width), int(height), "uint8", None)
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
            data = np.asarray(img)
    return data


# ---- MRC -------------------------------------------------------------------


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
    return _Header(ImageInfo("mrc", nx, ny, dtype, px), note, _read_mrc)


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


# ---- DM3 / DM4 ---------------------------------------------------------------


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

    return _Header(ImageInfo(fmt, w, h, dtype_name, px), note, reader)


# ---- EMD -------------------------------------------------------------------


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


# ----------------------------------------------------------------------------
# public API


def _probe(st: _Stream, max_pixels: int, min_side_px: int) -> _Header:
    if st.size == 0:
        raise EmptyFileError("The file is empty (0 bytes).")
    fmt = _sniff(st)
    try:
        if fmt == "tiff":
            return _probe_tiff(st, max_pixels, min_side_px)
        if fmt == "png":
            return _probe_png(st, max_pixels, min_side_px)
        if fmt == "jpeg":
            return _probe_jpeg(st, max_pixels, min_side_px)
        if fmt == "mrc":
            return _probe_mrc(st, max_pixels, min_side_px)
        if fmt in ("dm3", "dm4"):
            return _probe_dm(st, max_pixels, min_side_px, fmt)
        return _probe_emd(st, max_pixels, min_side_px)
    except (StereoTwinError, MemoryError):
        raise
    except Exception as e:  # last guard: no third-party exception escapes raw
        raise _corrupt(fmt, e) from e


def probe_image(
    source: Any, *, max_pixels: int = DEFAULT_MAX_PIXELS, min_side_px: int = MIN_SIDE_PX
) -> ImageInfo:
    """Read what an image file declares, from its header only.

    No pixel data is read or allocated, so this is safe to call on any upload
    (the web page shows the file's pixel size before the upload is committed).

    Parameters
    ----------
    source : str, os.PathLike, bytes or binary file object
        The file; a file object is read from its start.
    max_pixels : int
        Largest accepted ``width * height``, px.
    min_side_px : int
        Smallest accepted width and height, px.

    Returns
    -------
    ImageInfo

    Raises
    ------
    EmptyFileError, NotAnImageError, CorruptImageError, UnsupportedFormatError,
    TruncatedImageError, ImageTooLargeError, ImageTooSmallError, ParameterError
        See ``docs/intake.md``.
    """
    max_pixels = _validate_positive_int("max_pixels", max_pixels)
    min_side_px = _validate_positive_int("min_side_px", min_side_px)
    with _open_source(source) as st:
        return _probe(st, max_pixels, min_side_px).info


def _to_gray_float32(raw: np.ndarray) -> np.ndarray:
    """(H, W) or (H, W, C) samples -> (H, W) float32 (BT.601 luma for colour)."""
    raw = np.asarray(raw)
    if raw.dtype == np.bool_:
        raw = raw.astype(np.uint8)
    if raw.ndim == 3:
        if raw.shape[-1] in (3, 4):
            rgb = raw[..., :3]
            r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
            if np.array_equal(r, g) and np.array_equal(g, b):
                raw = r
            else:
                wr, wg, wb = _LUMA_RGB
                raw = wr * r.astype(np.float32) + wg * g.astype(np.float32) + wb * b.astype(np.float32)
        elif raw.shape[-1] == 2:  # grey + alpha
            raw = raw[..., 0]
        else:
            raise UnsupportedFormatError(
                f"The image has {raw.shape[-1]} channels per pixel; only grey, RGB and RGBA are supported."
            )
    if raw.ndim != 2:
        raise UnsupportedFormatError(
            f"The image data has shape {raw.shape}, not a single 2D image."
        )
    return np.ascontiguousarray(raw, dtype=np.float32)


def read_image(
    source: Any,
    *,
    pixel_size_nm: float | None = None,
    max_pixels: int = DEFAULT_MAX_PIXELS,
    min_side_px: int = MIN_SIDE_PX,
) -> TEMImage:
    """Read one grey-scale TEM image and its pixel size.

    All header checks of :func:`probe_image` run before any pixel data is read.

    Parameters
    ----------
    source : str, os.PathLike, bytes or binary file object
        The file (TIFF, PNG, JPEG, DM3, DM4, EMD or MRC, detected by content).
    pixel_size_nm : float, optional
        Side of one pixel, nm. When given it overrides the file's metadata.
    max_pixels : int
        Largest accepted ``width * height``, px.
    min_side_px : int
        Smallest accepted width and height, px.

    Returns
    -------
    TEMImage
        ``data`` of shape (H, W), float32; ``pixel_size_source`` is
        ``'override'`` when ``pixel_size_nm`` was given, else ``'metadata'``.

    Raises
    ------
    MissingPixelSizeError
        Neither the file nor ``pixel_size_nm`` gives a usable pixel size.
    NonFiniteImageError, ConstantImageError
        After decoding: NaN/Inf pixels, or all pixels equal.
    ImageError subclasses, ParameterError
        As :func:`probe_image`; see ``docs/intake.md``.
    """
    override = None if pixel_size_nm is None else validate_pixel_size_nm(pixel_size_nm)
    max_pixels = _validate_positive_int("max_pixels", max_pixels)
    min_side_px = _validate_positive_int("min_side_px", min_side_px)
    with _open_source(source) as st:
        hdr = _probe(st, max_pixels, min_side_px)
        info = hdr.info
        if override is not None:
            px, src = override, "override"
        elif info.metadata_pixel_size_nm is not None:
            px, src = info.metadata_pixel_size_nm, "metadata"
        else:
            why = f" ({hdr.note})" if hdr.note else ""
            raise MissingPixelSizeError(
                f"The {info.format.upper()} file gives no usable pixel size{why}; pass it "
                "explicitly as pixel_size_nm, in nanometres per pixel (e.g. pixel_size_nm=0.25)."
            )
        assert hdr.reader is not None
        try:
            raw = hdr.reader(st)
        except (StereoTwinError, MemoryError):
            raise
        except Exception as e:
            if info.format in ("png", "jpeg"):
                raise _map_pillow_error(info.format, e) from e
            raise _corrupt(info.format, e) from e
    data = _to_gray_float32(raw)
    if data.shape != (info.height, info.width):
        raise CorruptImageError(
            f"The {info.format.upper()} file decodes to {data.shape[1]} x {data.shape[0]} pixels "
            f"but its header declares {info.width} x {info.height}."
        )
    finite = np.isfinite(data)
    if not finite.all():
        bad = int(data.size - np.count_nonzero(finite))
        overflow = raw.dtype.kind == "f" and bool(np.isfinite(raw).all())
        why = " because their values exceed the float32 range" if overflow else ""
        raise NonFiniteImageError(
            f"{bad:,} of {data.size:,} pixels are NaN or infinite{why}; "
            "replace them with finite values before uploading."
        )
    lo, hi = float(data.min()), float(data.max())
    if lo == hi:
        raise ConstantImageError(
            f"Every pixel has the same value ({lo:g}), so there is nothing to segment."
        )
    return TEMImage(data=data, pixel_size_nm=px, pixel_size_source=src, info=info)
