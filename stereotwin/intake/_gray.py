"""Grey conversion and value checks, applicable to a whole image or to its row blocks.

:func:`read_image` converts the whole decoded array at once; :func:`scan_image` runs the
same functions on row blocks of a few MB. Both give the same grey values and raise the
same errors for the same file, because every step is element-wise except the choice of
conversion (:func:`gray_plan`, decided once for the whole image) and the checks'
reductions (:class:`ValueCheck`, accumulated over the blocks).
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from stereotwin.errors import ConstantImageError, CorruptImageError, NonFiniteImageError, UnsupportedFormatError

from ._constants import _LUMA_RGB
from ._types import ImageInfo

#: Float32 bytes of one work block (the blocks' rows are a multiple of the preview bin).
BLOCK_BYTES = 4 << 20

AS_IS, FIRST_CHANNEL, LUMA = "as_is", "first_channel", "luma"


def row_blocks(n_rows: int, rows_per_block: int) -> Iterator[slice]:
    """Consecutive row slices of at most ``rows_per_block`` rows covering ``n_rows``."""
    for r0 in range(0, n_rows, rows_per_block):
        yield slice(r0, min(r0 + rows_per_block, n_rows))


def block_rows(width_px: int, multiple_of: int = 1) -> int:
    """Rows per block so that a float32 block is about :data:`BLOCK_BYTES` (a multiple of ``multiple_of``)."""
    rows = max(1, BLOCK_BYTES // (4 * max(1, width_px)))
    return max(multiple_of, rows // multiple_of * multiple_of)


def gray_plan(raw: np.ndarray) -> str:
    """How the decoded samples become grey: ``AS_IS``, ``FIRST_CHANNEL`` or ``LUMA``.

    Parameters
    ----------
    raw : numpy.ndarray, shape (H, W) or (H, W, C)
        Decoded samples in their stored type.

    Raises
    ------
    UnsupportedFormatError
        Not a 2D image, or a channel count other than 1-4.
    """
    if raw.ndim == 3:
        channels = raw.shape[-1]
        if channels in (3, 4):
            return FIRST_CHANNEL if _channels_identical(raw) else LUMA
        if channels == 2:  # grey + alpha
            return FIRST_CHANNEL
        raise UnsupportedFormatError(
            f"The image has {channels} channels per pixel; only grey, RGB and RGBA are supported."
        )
    if raw.ndim != 2:
        raise UnsupportedFormatError(f"The image data has shape {raw.shape}, not a single 2D image.")
    return AS_IS


def _channels_identical(raw: np.ndarray) -> bool:
    """Whether R, G and B are equal everywhere (a grey image saved as colour), block by block."""
    for rows in row_blocks(raw.shape[0], block_rows(raw.shape[1])):
        block = raw[rows]
        if not (np.array_equal(block[..., 0], block[..., 1]) and np.array_equal(block[..., 1], block[..., 2])):
            return False
    return True


def to_gray_float32(raw: np.ndarray, plan: str) -> np.ndarray:
    """(h, W[, C]) samples -> (h, W) C-contiguous float32 grey by ``plan`` (BT.601 luma for colour)."""
    if raw.dtype == np.bool_:
        raw = raw.astype(np.uint8)
    if plan == FIRST_CHANNEL:
        raw = raw[..., 0]
    elif plan == LUMA:
        wr, wg, wb = _LUMA_RGB
        r, g, b = raw[..., 0], raw[..., 1], raw[..., 2]
        raw = wr * r.astype(np.float32) + wg * g.astype(np.float32) + wb * b.astype(np.float32)
    return np.ascontiguousarray(raw, dtype=np.float32)


def check_shape(gray_shape: tuple[int, ...], info: ImageInfo) -> None:
    """The decoded grey shape must be the one the header declared."""
    if tuple(gray_shape) != (info.height, info.width):
        raise CorruptImageError(
            f"The {info.format.upper()} file decodes to {gray_shape[1]} x {gray_shape[0]} pixels "
            f"but its header declares {info.width} x {info.height}."
        )


class ValueCheck:
    """NaN/Inf and constant-image checks, accumulated over row blocks of the grey image."""

    def __init__(self, raw_dtype: np.dtype) -> None:
        self._raw_is_float = np.dtype(raw_dtype).kind == "f"
        self.size = 0
        self.n_bad = 0
        self._raw_finite = True
        self.lo, self.hi = np.inf, -np.inf

    def add(self, gray: np.ndarray, raw: np.ndarray) -> None:
        """Account for one block: ``gray`` (h, W) float32 and the ``raw`` samples it came from."""
        self.size += gray.size
        finite = np.isfinite(gray)
        n_bad = gray.size - int(np.count_nonzero(finite))
        if n_bad:
            self.n_bad += n_bad
            # a finite raw sample stays finite unless it overflows float32
            if self._raw_is_float and not np.isfinite(raw).all():
                self._raw_finite = False
        elif not self.n_bad and gray.size:
            self.lo = min(self.lo, float(gray.min()))
            self.hi = max(self.hi, float(gray.max()))

    def finish(self) -> None:
        """Raise what :func:`read_image` raises for these values, if anything."""
        if self.n_bad:
            overflow = self._raw_is_float and self._raw_finite
            why = " because their values exceed the float32 range" if overflow else ""
            raise NonFiniteImageError(
                f"{self.n_bad:,} of {self.size:,} pixels are NaN or infinite{why}; "
                "replace them with finite values before uploading."
            )
        if self.lo == self.hi:
            raise ConstantImageError(
                f"Every pixel has the same value ({self.lo:g}), so there is nothing to segment."
            )
