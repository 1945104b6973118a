"""Digital dilation of a union of balls, painted from the centres (no distance transform).

The closing of a packing (:func:`stereotwin.twins.closing.close_packing`) dilates the
rasterised balls ``B = U_i B_i`` (``B_i`` the voxel centres in the closed ball ``i``,
:func:`~stereotwin.twins.closing.rasterize_balls`) by the digital ball
``D = {k in Z^3 : |k|^2 <= K}``, ``K = floor(delta^2)`` (voxel units). Dilation
distributes over unions, ``B + D = U_i (B_i + D)``, and each ``B_i + D`` is computed
row by row, exactly, from the ball's own rows:

* ``B_i`` holds, on each ``(z, y)`` row ``p``, the interval ``[x0(p), x1(p)]``;
* ``D`` holds, on each row ``k = (kz, ky)``, ``[-w(k), w(k)]``, ``w = isqrt(K - |k|^2)``;
* a voxel ``X`` is in ``B_i + D`` iff some row ``p = X_zy - k`` has
  ``[x0(p), x1(p)]`` meeting ``[X_x - w(k), X_x + w(k)]``, i.e.
  ``x0(p) - w(k) <= X_x <= x1(p) + w(k)``.

Every row interval of ``B_i`` contains ``floor(cx)`` or ``floor(cx) + 1`` (it is
``[ceil(cx - h), floor(cx + h)]``), so the intervals of one output row overlap or touch
and their union is the single interval ``[min (x0 - w), max (x1 + w)]``: an integer
max-plus combination of two small 2D tables per ball, then one run of ``True`` per row.
The result equals the squared-EDT dilation ``EDT^2(~B) <= K`` of
:func:`~stereotwin.twins.closing.dilate_voxels` voxel for voxel (tested; the row bounds
repeat ``rasterize_balls``' floating-point operations). The continuous dilation
``U_i B(p_i, r + delta)`` is *not* this set (it is up to a voxel larger where ``D``'s
lattice points miss the ball's), which is why the closing paints the digital one.

Cost: ``(2 ceil(r) + 3)^2 (2 isqrt(K) + 1)^2`` integer min/max per ball, against a
distance transform of the whole padded grid (docs/twins.md has the measurements).
"""

from __future__ import annotations

import math

import numpy as np

from stereotwin.errors import ParameterError
from stereotwin.twins._jit import KERNEL_LOCK

try:
    from stereotwin.twins import _closing_numba as _nb
except ImportError:  # pragma: no cover - numba is a declared dependency
    _nb = None

_BIG = 1 << 28
ENGINES = ("auto", "numba", "numpy")


def digital_ball_widths(k_sq: int) -> np.ndarray:
    """Row half-widths of ``D = {|k|^2 <= K}``: int32 ``(2q + 1, 2q + 1)``, ``q = isqrt(K)``,
    entry ``[kz + q, ky + q] = isqrt(K - kz^2 - ky^2)``, ``-2**28`` where the row is empty."""
    k_sq = int(k_sq)
    if k_sq < 0:
        raise ParameterError("K must be >= 0")
    q = math.isqrt(k_sq)
    off = np.arange(-q, q + 1)
    rest = k_sq - off[:, None] ** 2 - off[None, :] ** 2
    w = np.full(rest.shape, -_BIG, dtype=np.int32)
    ok = rest >= 0
    w[ok] = [math.isqrt(int(t)) for t in rest[ok]]
    return w


def ball_row_bounds(centres_vox: np.ndarray, radius_vox: float, k_sq: int):
    """Row bounds of each ``B_i + D`` (numpy reference of the compiled kernel).

    Parameters
    ----------
    centres_vox : ndarray, shape (n, 3)
        Ball centres, voxel index units ``(z, y, x)``.
    radius_vox : float
        Ball radius, voxels.
    k_sq : int
        ``K``: the digital ball ``{|k|^2 <= K}``.

    Returns
    -------
    lo, hi : ndarray of int32, shape (n, M, M)
        Row ``(a, b)`` of ball ``i`` is ``(z, y) = (fz_i - kb - q + a, fy_i - kb - q + b)``
        and holds ``[lo, hi]`` (empty where ``hi < lo``); ``M = 2 kb + 1 + 2 q``.
    corner : ndarray of int64, shape (n, 2)
        ``(z, y)`` of row ``(0, 0)`` of each ball.
    """
    c = np.asarray(centres_vox, dtype=float).reshape(-1, 3)
    R = float(radius_vox)
    widths = digital_ball_widths(k_sq)
    q = widths.shape[0] // 2
    kb = int(math.ceil(R)) + 1
    off = np.arange(-kb, kb + 1)
    L = off.size
    fz = np.floor(c[:, 0]).astype(np.int64)
    fy = np.floor(c[:, 1]).astype(np.int64)
    dz = (fz[:, None] + off[None]) - c[:, 0:1]  # (n, L), as rasterize_balls
    dy = (fy[:, None] + off[None]) - c[:, 1:2]
    rem = R * R - dz[:, :, None] ** 2 - dy[:, None, :] ** 2
    half = np.sqrt(np.where(rem >= 0, rem, 0.0))
    cx = c[:, 2, None, None]
    x0 = np.ceil(cx - half)
    x1 = np.floor(cx + half)
    ok = (rem >= 0) & (x1 >= x0)
    a0 = np.where(ok, x0, _BIG).astype(np.int32)
    a1 = np.where(ok, x1, -_BIG).astype(np.int32)
    M = L + 2 * q
    lo = np.full((c.shape[0], M, M), _BIG, dtype=np.int32)
    hi = np.full((c.shape[0], M, M), -_BIG, dtype=np.int32)
    for kz, ky in zip(*np.nonzero(widths > -_BIG)):
        w = widths[kz, ky]
        sub = (slice(None), slice(kz, kz + L), slice(ky, ky + L))
        np.minimum(lo[sub], a0 - w, out=lo[sub])
        np.maximum(hi[sub], a1 + w, out=hi[sub])
    corner = np.stack([fz - kb - q, fy - kb - q], axis=1)
    return lo, hi, corner


def _paint_numpy(centres_vox, radius_vox, k_sq, shape, chunk=256):
    """Reference painting: :func:`ball_row_bounds` per chunk of balls, then an int16
    difference array along x and its cumulative sum (as ``rasterize_balls``)."""
    nz, ny, nx = shape
    diff = np.zeros((nz, ny, nx + 1), dtype=np.int16)
    flat = diff.reshape(-1)
    c = np.asarray(centres_vox, dtype=float).reshape(-1, 3)
    for s in range(0, c.shape[0], chunk):
        lo, hi, corner = ball_row_bounds(c[s:s + chunk], radius_vox, k_sq)
        M = lo.shape[1]
        z = corner[:, 0, None, None] + np.arange(M)[None, :, None]
        y = corner[:, 1, None, None] + np.arange(M)[None, None, :]
        z, y = np.broadcast_arrays(z, y)
        x0 = np.clip(lo, 0, nx)
        x1 = np.clip(hi, -1, nx - 1)
        ok = (x1 >= x0) & (z >= 0) & (z < nz) & (y >= 0) & (y < ny)
        base = (z[ok] * ny + y[ok]) * (nx + 1)
        ones = np.ones(base.size, dtype=np.int16)
        np.add.at(flat, base + x0[ok], ones)
        np.add.at(flat, base + x1[ok] + 1, -ones)
    out = np.empty(shape, dtype=bool)
    for z0 in range(0, nz, 32):
        out[z0:z0 + 32] = np.cumsum(diff[z0:z0 + 32, :, :nx], axis=2, dtype=np.int16) > 0
    return out


def dilate_balls(centres_vox: np.ndarray, radius_vox: float, k_sq: int, shape, *,
                 engine: str = "auto") -> np.ndarray:
    """Voxels within the digital ball ``{|k|^2 <= K}`` of the rasterised union of balls.

    Parameters
    ----------
    centres_vox : ndarray, shape (n, 3)
        Ball centres, voxel index units ``(z, y, x)``.
    radius_vox : float
        Ball radius, voxels.
    k_sq : int
        ``K = floor(delta^2)`` in voxels^2 (:func:`~stereotwin.twins.closing.dilation_threshold_sq`).
    shape : tuple of 3 ints
        Output grid.
    engine : {"auto", "numba", "numpy"}
        ``"numba"``: the compiled kernel; ``"numpy"``: the vectorised reference (same
        voxels, slower); ``"auto"``: numba where installed.

    Returns
    -------
    ndarray of bool, ``shape``: ``rasterize_balls(...) + D``, the dilation of the full
    balls clipped to the grid (equal to the EDT dilation of the rasterised balls when they
    lie inside the grid, as in ``close_packing``).
    """
    if engine not in ENGINES:
        raise ParameterError(f"engine must be one of {ENGINES}")
    if engine == "numba" and _nb is None:  # pragma: no cover
        raise ParameterError("engine='numba' needs numba")
    shape = tuple(int(s) for s in shape)
    c = np.ascontiguousarray(np.asarray(centres_vox, dtype=np.float64).reshape(-1, 3))
    if engine == "numpy" or _nb is None:
        return _paint_numpy(c, float(radius_vox), k_sq, shape)
    out = np.zeros(shape, dtype=bool)
    with KERNEL_LOCK:
        _nb.paint_dilated_balls(c, float(radius_vox), digital_ball_widths(k_sq), out)
    return out
