"""Compiled kernels of the closing (numba): ball dilation and a capped distance threshold.

* :func:`paint_dilated_balls` paints ``U_i (B_i + D)`` from the ball centres, with the
  arithmetic of the numpy reference :func:`stereotwin.twins.dilation.ball_row_bounds`:
  each ball's rows ``[x0, x1]`` are those of
  :func:`stereotwin.twins.closing.rasterize_balls` (``rem = (R^2 - dz^2) - dy^2``,
  ``x0 = ceil(cx - sqrt(rem))``, ``x1 = floor(cx + sqrt(rem))``), combined with the digital
  ball's row half-widths by an integer max-plus (innermost loop over ``ky``, contiguous, so
  LLVM vectorises it); the rows are painted straight into the output grid.
* :func:`far_from_background` is the threshold ``EDT^2 > k`` of a mask (the erosion, or
  the complement of a dilation) by the separable squared distance transform *capped* at
  ``k + 1``: per plane the distance along x (two sweeps), then
  ``g2(y) = min_|j|<=q g1(y + j) + j^2`` and across planes the same with a ring buffer of
  ``2q + 1`` planes (``q = isqrt(k)``). Offsets with ``j^2 > k`` and values above ``k``
  cannot decide ``EDT^2 <= k``, so the capped transform takes the same decision as the
  full one (tested against the ``edt`` package); it needs ``2 (2q + 1)`` small-integer
  min-adds per voxel over the mask's row extents and two bytes per voxel of
  ``2q + 1`` planes, not a float32 grid.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

#: Sentinel of an empty row bound (far beyond any grid index).
BIG = 1 << 28


@njit(cache=True, nogil=True)
def paint_dilated_balls(centres, radius_vox, widths, out):
    """Paint ``U_i (B_i + D)`` into ``out`` (bool, (nz, ny, nx)), clipped to the grid.

    ``centres``: (n, 3) float64 voxel coordinates ``(z, y, x)``; ``radius_vox``: the
    ball radius; ``widths``: (2q + 1, 2q + 1) int32 row half-widths of the digital ball
    ``D`` (``-BIG`` where ``kz^2 + ky^2 > K``)."""
    nz, ny, nx = out.shape
    R2 = radius_vox * radius_vox
    kb = int(math.ceil(radius_vox)) + 1
    L = 2 * kb + 1
    nq = widths.shape[0]
    q = nq // 2
    M = L + 2 * q
    lo = np.empty((M, M), np.int32)
    hi = np.empty((M, M), np.int32)
    for i in range(centres.shape[0]):
        cz = centres[i, 0]
        cy = centres[i, 1]
        cx = centres[i, 2]
        fz = int(math.floor(cz))
        fy = int(math.floor(cy))
        lo[:, :] = BIG
        hi[:, :] = -BIG
        for a in range(L):
            dz = (fz - kb + a) - cz
            for b in range(L):
                dy = (fy - kb + b) - cy
                rem = R2 - dz * dz - dy * dy
                if rem < 0.0:
                    continue
                half = math.sqrt(rem)
                x0 = np.int32(math.ceil(cx - half))
                x1 = np.int32(math.floor(cx + half))
                if x1 < x0:
                    continue
                for kz in range(nq):
                    for ky in range(nq):
                        w = widths[kz, ky]
                        v0 = np.int32(x0 - w)
                        v1 = np.int32(x1 + w)
                        if v0 < lo[a + kz, b + ky]:
                            lo[a + kz, b + ky] = v0
                        if v1 > hi[a + kz, b + ky]:
                            hi[a + kz, b + ky] = v1
        for a in range(M):
            z = fz - kb - q + a
            if z < 0 or z >= nz:
                continue
            for b in range(M):
                y = fy - kb - q + b
                if y < 0 or y >= ny:
                    continue
                x0 = max(lo[a, b], 0)
                x1 = min(hi[a, b], nx - 1)
                for x in range(x0, x1 + 1):
                    out[z, y, x] = True


@njit(cache=True, nogil=True)
def _plane_g2(mask, z, invert, black_border, cap, q, g1, g2, ext):
    """Capped squared distance to the background within plane ``z`` (x, then y).

    ``ext[y] = (first, last + 1)`` receives the x extent of the foreground of row ``y``
    (``(0, 0)`` when empty); ``g1`` and ``g2`` are 0 outside the extents of non-empty
    rows (background) and ``g2`` is not written on empty rows (never read there). Loops
    run over row slices from 0 (views), which LLVM vectorises."""
    ny, nx = g1.shape
    qc = q + 1
    for y in range(ny):
        m = mask[z, y]
        first = 0
        while first < nx and m[first] == invert:
            first += 1
        last = nx - 1
        while last >= first and m[last] == invert:
            last -= 1
        g = g1[y]
        g[:] = 0
        if last < first:
            ext[y, 0] = 0
            ext[y, 1] = 0
            continue
        ext[y, 0] = first
        ext[y, 1] = last + 1
        f = 0 if (black_border or first > 0) else qc
        for x in range(first, last + 1):
            if m[x] != invert:
                f = min(f + 1, qc)
            else:
                f = 0
            g[x] = f
        f = 0 if (black_border or last < nx - 1) else qc
        for x in range(last, first - 1, -1):
            if m[x] != invert:
                f = min(f + 1, qc)
            else:
                f = 0
            t = min(f, g[x])
            g[x] = min(t * t, cap)
    for y in range(ny):
        x0 = ext[y, 0]
        n = ext[y, 1] - x0
        if n <= 0:
            continue
        init = cap
        if black_border:
            init = min(init, (y + 1) * (y + 1), (ny - y) * (ny - y))
        g2[y, :x0] = 0
        g2[y, x0 + n:] = 0
        row = g2[y, x0:x0 + n]
        row[:] = init
        for j in range(max(-q, -y), min(q, ny - 1 - y) + 1):
            jj = np.uint16(j * j)
            src = g1[y + j, x0:x0 + n]
            for x in range(n):
                v = np.uint16(src[x] + jj)
                if v < row[x]:
                    row[x] = v


@njit(cache=True, nogil=True)
def far_from_background(mask, k, q, invert, black_border, ring, out):
    """``out = fg & (EDT^2(fg) > k)`` with ``fg = (mask != invert)``, ``k >= 0``, ``q = isqrt(k)``.

    ``black_border``: voxels beyond the grid count as background (else they are
    ignored). ``ring``: uint16 scratch of shape ``(2q + 1, ny, nx)`` (``2k + 1 < 2**16``).
    ``out`` (bool, the mask's shape) is fully written."""
    nz, ny, nx = mask.shape
    cap = k + 1
    nr = 2 * q + 1
    g1 = np.zeros((ny, nx), np.uint16)
    ext = np.zeros((nr, ny, 2), np.int64)
    acc = np.empty(nx, np.uint16)
    done = -1  # last plane whose g2 is in the ring
    for z in range(nz):
        while done < min(z + q, nz - 1):
            done += 1
            _plane_g2(mask, done, invert, black_border, cap, q, g1, ring[done % nr],
                      ext[done % nr])
        init = cap
        if black_border:
            init = min(init, (z + 1) * (z + 1), (nz - z) * (nz - z))
        e = ext[z % nr]
        o = out[z]
        o[:, :] = False
        for y in range(ny):
            x0 = e[y, 0]
            x1 = e[y, 1]
            n = x1 - x0
            if n <= 0:
                continue
            a_ = acc[x0:x1]
            a_[:] = init
            for j in range(max(-q, -z), min(q, nz - 1 - z) + 1):
                jj = np.uint16(j * j)
                if ext[(z + j) % nr, y, 1] == 0:  # an empty row of plane z + j: g2 = 0
                    for x in range(n):
                        if jj < a_[x]:
                            a_[x] = jj
                    continue
                src = ring[(z + j) % nr, y, x0:x1]
                for x in range(n):
                    v = np.uint16(src[x] + jj)
                    if v < a_[x]:
                        a_[x] = v
            orow = o[y, x0:x1]
            for x in range(n):
                orow[x] = a_[x] > k
