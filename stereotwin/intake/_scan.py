"""Validating an upload without a float copy of it: :func:`scan_image`, :func:`decode_cost_bytes`.

The API must accept and reject exactly the files the worker's :func:`read_image` does,
but it needs neither the float32 image nor the full-size temporaries of a whole-image
conversion. :func:`scan_image` keeps the samples in their stored type and runs
:func:`read_image`'s grey conversion and checks on row blocks of a few MB (see
``_gray``), accumulating a box-binned preview on the way. Its peak is the reader's
buffers plus one block, which :func:`decode_cost_bytes` bounds from the header alone, so
a caller can reserve the memory before the decode starts.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ._api import _decode
from ._constants import DEFAULT_MAX_PIXELS, MIN_SIDE_PX
from ._gray import BLOCK_BYTES, ValueCheck, block_rows, check_shape, gray_plan, row_blocks, to_gray_float32
from ._types import ImageInfo
from ._validate import _validate_positive_int

#: Decoders that build their own image buffer before numpy copies it out (Pillow).
_OWN_BUFFER_FORMATS = ("png", "jpeg")
#: Float32 temporaries of one block's grey conversion (three channels and their sum) plus slack.
_WORK_BYTES = 6 * BLOCK_BYTES


@dataclass(frozen=True, eq=False)
class ImageScan:
    """What :func:`scan_image` learned: the header, the pixel size and a preview.

    Attributes
    ----------
    info : ImageInfo
        What the header declared.
    pixel_size_nm : float
        Side of one pixel, nm.
    pixel_size_source : str
        ``'metadata'`` or ``'override'``, as in :class:`TEMImage`.
    preview : numpy.ndarray, shape (ceil(H / bin_px), ceil(W / bin_px)), float32
        The grey image averaged over ``bin_px`` x ``bin_px`` boxes (edge boxes over the
        pixels they hold).
    bin_px : int
        Side of one preview box, px of the image.
    """

    info: ImageInfo
    pixel_size_nm: float
    pixel_size_source: str
    preview: np.ndarray
    bin_px: int


def decode_cost_bytes(info: ImageInfo) -> int:
    """Upper estimate of the memory :func:`scan_image` holds at its peak for this header, bytes.

    The decoded samples (``width * height * samples_per_pixel`` of ``dtype``), plus the
    reader's own buffers: Pillow keeps its image (4 bytes per pixel in any colour mode, 5
    with a palette image's indices) until numpy has copied it out in strips; the other
    readers hold at most one more array of samples. Plus the work blocks. An 8000 x 8000
    grey PNG: 146 MiB estimated, 126 MiB measured (RGB: 512 / 440 MiB; docs/service.md).

    Parameters
    ----------
    info : ImageInfo
        From :func:`probe_image`.

    Returns
    -------
    int
        Bytes.
    """
    pixels = int(info.width) * int(info.height)
    itemsize = np.dtype(info.dtype).itemsize
    samples = pixels * int(info.samples_per_pixel) * itemsize
    if info.format in _OWN_BUFFER_FORMATS and info.samples_per_pixel > 1:
        reader = pixels * 5 * itemsize  # the 4-byte colour buffer, and a palette image's indices
    else:
        reader = samples
    return reader + samples + _WORK_BYTES


def scan_image(
    source: Any,
    *,
    pixel_size_nm: float | None = None,
    max_pixels: int = DEFAULT_MAX_PIXELS,
    min_side_px: int = MIN_SIDE_PX,
    preview_side_px: int = 256,
) -> ImageScan:
    """Check an image as :func:`read_image` does and return a small preview instead of it.

    Accepts and rejects exactly the files :func:`read_image` accepts and rejects (same
    errors, same messages): the samples are converted and checked in row blocks with
    the same functions. The float32 image is never held whole.

    Parameters
    ----------
    source : str, os.PathLike, bytes or binary file object
        The file.
    pixel_size_nm : float, optional
        Side of one pixel, nm; overrides the metadata.
    max_pixels : int
        Largest accepted ``width * height``, px.
    min_side_px : int
        Smallest accepted width and height, px.
    preview_side_px : int
        The preview's longer side is at least this (or the image's), px: the box side is
        ``max(1, max(H, W) // preview_side_px)``.

    Returns
    -------
    ImageScan

    Raises
    ------
    The errors of :func:`read_image`.
    """
    preview_side_px = _validate_positive_int("preview_side_px", preview_side_px)
    decoded = _decode(source, pixel_size_nm, max_pixels, min_side_px)
    raw, info = decoded.raw, decoded.info
    plan = gray_plan(raw)
    height, width = raw.shape[:2]
    check_shape((height, width), info)
    bin_px = max(1, max(height, width) // preview_side_px)
    col_starts = np.arange(0, width, bin_px)
    check = ValueCheck(raw.dtype)
    sums = []
    for rows in row_blocks(height, block_rows(width, bin_px)):
        block = to_gray_float32(raw[rows], plan)
        check.add(block, raw[rows])
        if not check.n_bad:  # the preview is only wanted for an image that passes
            sums.append(np.add.reduceat(_bin_rows(block, bin_px), col_starts, axis=1))
        del block
    check.finish()
    px, src = decoded.pixel_size_nm, decoded.pixel_size_source
    del raw, decoded  # the samples are not needed for the division below
    row_counts = np.diff(np.append(np.arange(0, height, bin_px), height))
    col_counts = np.diff(np.append(col_starts, width))
    preview = (np.concatenate(sums) / np.outer(row_counts, col_counts)).astype(np.float32)
    return ImageScan(info=info, pixel_size_nm=px, pixel_size_source=src, preview=preview, bin_px=bin_px)


def _bin_rows(block: np.ndarray, bin_px: int) -> np.ndarray:
    """Sums of ``bin_px`` consecutive rows of a (h, W) block (the last group may be shorter), float64."""
    n_full = block.shape[0] // bin_px * bin_px
    parts = []
    if n_full:
        parts.append(block[:n_full].reshape(-1, bin_px, block.shape[1]).sum(axis=1, dtype=np.float64))
    if n_full < block.shape[0]:
        parts.append(block[n_full:].sum(axis=0, keepdims=True, dtype=np.float64))
    return np.concatenate(parts) if len(parts) > 1 else parts[0]
