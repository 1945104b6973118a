"""The rim-profile edge fit (``edge_profile='rim'`` of the thickness edge).

The straight line of ``t^2`` (:func:`._edge._fit_t2_lines`) assumes that the projected
thickness falls to zero like the square root of the distance to the silhouette all the way
out. A rough particle (crystallites, facets rounded by a closing, lumps) has a thin rim
where the thickness rises nearly linearly before the bulk's square root takes over, and the
point spread of the microscope spreads the rim outwards. Here, per particle, the thickness
itself (not its square) is fitted in a band reaching outside the threshold edge with

    t(delta) = a * [f_c * G_s](delta + offset),   f_c(d) = sqrt(max(d, 0) + c^2) - c,

``d`` the distance inside the true edge (px), ``f_c`` linear with slope ``1 / (2 c)`` over
a rim of width ~``c^2`` px and ``sqrt(d)`` beyond, ``G_s`` the Gaussian point spread of
sigma ``s`` px (a parameter: it cannot be told apart from the rim's width on the image
itself, docs/segmentation.md). ``a`` is linear (closed form); ``c`` and ``offset`` are
found on a grid (0.02 px, then a parabola), and the offset's standard error from the
curvature of the residual sum of squares minimised over ``c``.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
from scipy import ndimage as ndi

#: band of signed distance from the threshold edge (px, positive inside) fitted by the rim
#: model: far enough outside to hold the rim and the blur, shallow enough inside that the
#: bulk's square root (not its curvature, t^2 = 8 R d - 4 d^2) describes it
RIM_BAND_PX = (-4.0, 3.0)
#: the grid of rim parameters ``c`` (sqrt px): rim widths ``c^2`` from 0 to 6.25 px
RIM_C = (0.0, 0.3, 0.6, 0.9, 1.2, 1.5, 2.0, 2.5)
#: offset grid step (px) and the half-width of the standard error's curvature stencil
_STEP_PX, _SE_PX = 0.02, 0.2
#: the tabulated model's argument grid (px, step 0.01): offsets up to 32 px (the API's cap of
#: edge_max_offset_px) plus the band
_Z = np.linspace(-12.0, 48.0, 6001)


def rim_profile(d_px, c: float):
    """``f_c(d) = sqrt(max(d, 0) + c^2) - c``: zero outside, slope ``1 / (2 c)`` at the
    edge, ``sqrt(d) - c`` deep inside (for ``c = 0`` the smooth body's ``sqrt(d)``)."""
    return np.sqrt(np.clip(d_px, 0.0, None) + c * c) - c


@lru_cache(maxsize=8)
def rim_tables(psf_px: float) -> np.ndarray:
    """``f_c`` blurred by a Gaussian of sigma ``psf_px``, on :data:`_Z`, one row per
    :data:`RIM_C` value (shape ``(len(RIM_C), _Z.size)``, read-only; the grid's far end,
    where the edge grid never reaches, is extended by its last value)."""
    tab = np.stack([rim_profile(_Z, c) for c in RIM_C])
    if psf_px > 0:
        tab = ndi.gaussian_filter1d(tab, psf_px / (_Z[1] - _Z[0]), axis=1, mode="nearest",
                                    truncate=5.0)
    tab.setflags(write=False)
    return tab


def fit_rim_profiles(ks, x, tau, eps, n, *, psf_px, max_offset_px, min_fit_px):
    """The rim model fitted to every component's band samples.

    The signed distances are exact distance-transform values (square roots of integers, so
    a few dozen distinct values): the samples are summed per component and distance, and
    the residual sums of squares of all offsets of the grid follow from two matrix products
    per ``c``.

    Parameters
    ----------
    ks, x, tau : (m,) arrays
        Component index, signed distance from the threshold edge (px, positive inside) and
        thickness of the band pixels (:data:`RIM_BAND_PX`).
    eps : (n,) float
        Each component's background thickness offset (subtracted).
    n : int
    psf_px : float
        Gaussian point-spread sigma, px.
    max_offset_px : float
        The offset grid spans ``[-1, max_offset_px + 1]``; a best offset on its ends is no fit.
    min_fit_px : int
        Fewer band pixels: no fit.

    Returns
    -------
    offset_px, se_px, amplitude, rim_c : (n,) float
        Outward offset of the fitted edge from the threshold edge, its standard error
        (independent pixels), the amplitude ``a`` (> 0) and the rim parameter ``c``;
        ``nan`` without a fit.
    n_fit : (n,) int
    """
    ks = np.asarray(ks, dtype=np.int64)
    t = np.asarray(tau, dtype=np.float64) - np.asarray(eps, dtype=np.float64)[ks]
    xs, inv = np.unique(np.round(np.asarray(x, dtype=np.float64), 9), return_inverse=True)
    m = xs.size
    cnt = np.bincount(ks, minlength=n)
    nan = math.nan
    if m == 0 or n == 0:
        out = np.full(n, nan)
        return out, out.copy(), out.copy(), out.copy(), cnt.astype(np.int64)
    cell = ks * m + inv.ravel()
    T = np.bincount(cell, weights=t, minlength=n * m).reshape(n, m)
    N = np.bincount(cell, minlength=n * m).reshape(n, m).astype(np.float64)
    tt = np.bincount(ks, weights=t * t, minlength=n)
    lo, hi = -1.0, float(max_offset_px) + 1.0
    offs = np.arange(lo, hi + 0.5 * _STEP_PX, _STEP_PX)
    ssr = np.empty((len(RIM_C), offs.size, n))
    amp = np.empty((len(RIM_C), offs.size, n))
    for ci, tab in enumerate(rim_tables(float(psf_px))):
        g = np.interp(offs[:, None] + xs[None, :], _Z, tab)        # (offsets, m)
        stg = T @ g.T                                               # (n, offsets)
        sgg = N @ (g * g).T
        with np.errstate(divide="ignore", invalid="ignore"):
            a = stg / sgg
            s = tt[:, None] - stg * a
        ssr[ci] = np.where((sgg > 0) & (a > 0), s, np.inf).T
        amp[ci] = a.T
    flat = ssr.reshape(-1, n)
    arg = np.argmin(flat, axis=0)
    ci, j = np.divmod(arg, offs.size)
    cols = np.arange(n)
    s_min = flat[arg, cols]
    s_m = ssr[ci, np.maximum(j - 1, 0), cols]
    s_p = ssr[ci, np.minimum(j + 1, offs.size - 1), cols]
    # the minimum: a parabola through the three grid points around it (at the best c); the
    # standard error: the curvature of the profile min_c SSR(c, offset) over +-_SE_PX, so
    # that the freedom of c is part of it (the curvature at a fixed c is too sharp)
    prof = ssr.min(axis=0)                                           # (offsets, n)
    h = int(round(_SE_PX / _STEP_PX))
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        kappa = (s_m + s_p - 2.0 * s_min) / (2.0 * _STEP_PX ** 2)
        shift = np.clip(np.where(kappa > 0, -(s_p - s_m) / (4.0 * kappa * _STEP_PX), 0.0),
                        -_STEP_PX, _STEP_PX)
        off = offs[j] + shift
        p_m = prof[np.clip(j - h, 0, offs.size - 1), cols]
        p_p = prof[np.clip(j + h, 0, offs.size - 1), cols]
        kappa_prof = (p_m + p_p - 2.0 * s_min) / (2.0 * (h * _STEP_PX) ** 2)
        se = np.sqrt(s_min / np.maximum(cnt - 4, 1) / kappa_prof)
    ok = ((cnt >= min_fit_px) & np.isfinite(s_min) & (kappa > 0) & np.isfinite(se) & (se > 0)
          & (j >= h) & (j < offs.size - h))
    a = amp[ci, j, cols]
    return (np.where(ok, off, nan), np.where(ok, se, nan), np.where(ok, a, nan),
            np.where(ok, np.asarray(RIM_C)[ci], nan), cnt.astype(np.int64))
