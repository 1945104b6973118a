"""Whole-image stages: input checks, background flattening, Otsu, polarity, local background, holes."""

from __future__ import annotations

import math

import numpy as np
from scipy import ndimage as ndi

from ..errors import ConstantImageError, ImageError, NonFiniteImageError, ParameterError


def _positive(name, value, *, allow_zero=False, allow_none=False):
    if value is None and allow_none:
        return None
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ParameterError(f"{name} must be a number, got {value!r}")
    value = float(value)
    if not math.isfinite(value) or value < 0 or (value == 0 and not allow_zero):
        bound = ">= 0" if allow_zero else "> 0"
        raise ParameterError(f"{name} must be finite and {bound}, got {value!r}")
    return value


def _check_image(image) -> np.ndarray:
    a = np.asarray(image)
    if a.ndim != 2:
        raise ImageError(f"image must be 2-D (H, W), got shape {a.shape}")
    if a.shape[0] < 3 or a.shape[1] < 3:
        raise ImageError(f"image of shape {a.shape} is too small to segment")
    if not (np.issubdtype(a.dtype, np.number) or a.dtype == bool) or np.iscomplexobj(a):
        raise ImageError(f"image must be real-valued, got dtype {a.dtype}")
    a = a.astype(np.float32, copy=False)
    if not np.isfinite(a).all():
        raise NonFiniteImageError("image has NaN or infinite pixels")
    if float(a.max()) == float(a.min()):
        raise ConstantImageError("all pixels have the same value: nothing to segment")
    return a


def _otsu(values: np.ndarray) -> float:
    """Otsu's threshold (Otsu 1979, paper §2.1) of a set of grey values (256 bins)."""
    from skimage.filters import threshold_otsu

    return float(threshold_otsu(values, nbins=256))


def _border_pixels(a: np.ndarray) -> np.ndarray:
    return np.concatenate([a[0, :], a[-1, :], a[1:-1, 0], a[1:-1, -1]])


def _flatten_background(img: np.ndarray, sigma_px: float) -> tuple[np.ndarray, dict]:
    """Subtract a smooth background: median of blocks, Gaussian-smoothed, upsampled.

    The image is cut into blocks of ``~sigma_px / 2`` pixels; the median of each block is
    the background wherever particles cover less than half of it (either polarity, no
    threshold needed), then smoothed with a Gaussian of ``sigma_px`` and interpolated back.
    The global median of the background is added back, so grey levels keep their scale.
    """
    h, w = img.shape
    block = int(max(2, min(sigma_px / 2.0, h / 4.0, w / 4.0)))
    hb, wb = -(-h // block), -(-w // block)
    padded = np.pad(img, ((0, hb * block - h), (0, wb * block - w)), mode="edge")
    med = np.median(padded.reshape(hb, block, wb, block).transpose(0, 2, 1, 3)
                    .reshape(hb, wb, block * block), axis=2)
    med = ndi.gaussian_filter(med, sigma_px / block, mode="nearest")
    bg = ndi.zoom(med, block, order=1, mode="nearest", grid_mode=True)[:h, :w]
    out = (img - bg + float(np.median(med))).astype(np.float32)
    return out, {"background_block_px": block}


def _decide_polarity(img: np.ndarray, t: float) -> tuple[str, dict]:
    """'dark' if the background (majority of border pixels, else of all pixels) is above t."""
    border = _border_pixels(img)
    frac_border_above = float(np.mean(border > t))
    if abs(frac_border_above - 0.5) >= 0.1:
        pol = "dark" if frac_border_above > 0.5 else "bright"
        how = "border"
    else:
        frac_all_above = float(np.mean(img > t))
        pol = "dark" if frac_all_above > 0.5 else "bright"
        how = "all_pixels"
    return pol, {"polarity_from": how, "border_fraction_above_threshold": frac_border_above}


def _background_model(sm: np.ndarray, fg_otsu: np.ndarray, sigma_px: float, *,
                      margin_px: int) -> tuple[np.ndarray, float, dict]:
    """Local background level map and its noise, from pixels away from the Otsu phase.

    The level is a normalised Gaussian convolution (scale ``sigma_px``) of the pixels farther
    than ``margin_px`` from the Otsu particle phase, computed on a block-averaged image; the
    noise is 1.4826 x the median absolute deviation of (image - level) over those pixels.

    Returns
    -------
    level : (H, W) float32
    noise : float
    info : dict
    """
    h, w = sm.shape
    block = max(1, min(int(sigma_px // 4), 64))
    # exclusion zone around the particle phase
    far = ~ndi.binary_dilation(fg_otsu, iterations=int(margin_px))
    if far.sum() < 100:
        far = ~fg_otsu
    if block > 1:
        # block sums (float64) without padded whole-image copies; the last, partial blocks
        # sum what they hold (as zero padding would)
        starts_r, starts_c = np.arange(0, h, block), np.arange(0, w, block)
        v = np.where(far, sm, np.float32(0.0))
        # (along rows first: contiguous, ~7x faster than axis 0 first; the sums of float32
        # values in float64 are exact, so the order does not change them)
        vs = np.add.reduceat(np.add.reduceat(v, starts_c, axis=1, dtype=np.float64),
                             starts_r, axis=0)
        del v
        ms = np.add.reduceat(np.add.reduceat(far.view(np.uint8), starts_c, axis=1,
                                             dtype=np.int64), starts_r, axis=0).astype(np.float64)
    else:
        vs = np.where(far, sm, 0.0).astype(np.float64)
        ms = far.astype(np.float64)
    s = sigma_px / block
    num = ndi.gaussian_filter(vs, s, mode="reflect")
    den = ndi.gaussian_filter(ms, s, mode="reflect")
    fill = float(vs.sum() / max(ms.sum(), 1.0))
    small = np.where(den > 1e-6, num / np.maximum(den, 1e-6), fill)
    if block > 1:
        level = _upsample_linear(small, block, h, w)
    else:
        level = small.astype(np.float32)
    step = max(1, int(round(math.sqrt(sm.size / 1e6))))  # ~1e6 samples are plenty
    sub_far = far[::step, ::step]
    res = (sm[::step, ::step] - level[::step, ::step])[sub_far]
    med = float(np.median(res))
    noise = 1.4826 * float(np.median(np.abs(res - med)))
    if noise <= 0:  # noise-free image: any departure from the background counts
        noise = 1e-6 * max(float(np.abs(sm).max()), 1.0)
    return level, noise, {"background_level": float(np.median(level)),
                          "background_noise": noise, "background_block_px": block}


def _upsample_linear(small: np.ndarray, block: int, h: int, w: int) -> np.ndarray:
    """Linear interpolation of a block grid back to pixels, as float32 (h, w).

    The same operation as ``ndi.zoom(small, block, order=1, mode='nearest',
    grid_mode=True)[:h, :w]`` (block centres at ``(q + 1/2) block - 1/2``, constant beyond the
    outer block centres), computed separably: the output pixel ``q block + j`` lies at the
    fixed offset ``t_j = (j + 1/2) / block - 1/2`` from block centre ``q``, so each output
    row/column is one weighted sum of two neighbouring rows/columns of ``small``
    (|difference to zoom| ~1e-13 relative, zoom is ~5x slower on 4096^2).
    """
    hb, wb = small.shape
    t = (np.arange(block) + 0.5) / block - 0.5  # (block,) offsets in block units

    def along_first(a, dtype):
        # a: (n, m) -> (n * block, m) along axis 0, 'nearest' beyond the end centres; each
        # output row is computed in float64 and stored as dtype
        prev = np.concatenate([a[:1], a[:-1]], axis=0)
        nxt = np.concatenate([a[1:], a[-1:]], axis=0)
        k = int(np.count_nonzero(t < 0))  # offsets j < k point to the previous centre
        out = np.empty((a.shape[0], block, a.shape[1]), dtype=dtype)
        tmp = np.empty(a.shape)
        tmp2 = np.empty(a.shape)
        for j in range(block):  # block <= 64 slices, each a whole (n, m) weighted sum
            if j < k:
                np.multiply(prev, -t[j], out=tmp)
                np.multiply(a, 1.0 + t[j], out=tmp2)
            else:
                np.multiply(a, 1.0 - t[j], out=tmp)
                np.multiply(nxt, t[j], out=tmp2)
            np.add(tmp, tmp2, out=out[:, j, :], casting="same_kind")
        return out.reshape(a.shape[0] * block, a.shape[1])

    cols = along_first(np.ascontiguousarray(small.T), np.float64)[:w].T  # (hb, w)
    return along_first(np.ascontiguousarray(cols), np.float32)[:h]      # (h, w)


def _fill_holes(fg: np.ndarray, connectivity: int) -> np.ndarray:
    """Fill holes: background components (dual connectivity) that do not reach the border.

    Only the partition into background components matters (not their numbering), so the
    faster ``scipy.ndimage.label`` labels them (~1.8x skimage's on a mostly-background image).
    """
    dual = ndi.generate_binary_structure(2, 3 - connectivity)
    bl, n_bl = ndi.label(~fg, structure=dual)
    outside = np.zeros(int(n_bl) + 1, dtype=bool)
    outside[np.unique(_border_pixels(bl))] = True
    outside[0] = True  # label 0 is the foreground itself
    if outside.all():  # no hole: skip the whole-image lookup
        return fg
    return fg | ~outside[bl]
