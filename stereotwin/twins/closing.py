"""Morphological closing ``c_delta = e_delta(d_delta(B))`` on voxels (paper §2.2.2).

The paper defines, for ``delta >= 0``,

    d_delta(B) = {x : there is a y in B with |x - y| <= delta}
    e_delta(B) = {x in B : there is no y outside B with |x - y| < delta}

(no equation labels; "closing" in §2.2.2). Both are thresholds of Euclidean
distance transforms (READING item 8), so no structuring-element loop is
needed whatever ``delta`` (200 voxels at 20 nm and 0.102 nm):

* dilation: ``d_delta(B) = B  u  {x : EDT_to_B(x) <= delta}`` (the EDT of the
  complement, distance to the nearest voxel centre of ``B``);
* erosion: ``e_delta(X) = {x in X : EDT_to_complement(x) >= delta}``. "No y
  outside with ``|x - y| < delta``" is "the nearest outside voxel centre is at
  distance ``>= delta``": the strict inequality of the paper becomes a
  non-strict threshold of the EDT.

On the voxel grid the dilation uses the closed ball ``{|k| <= delta}`` and the
paper's erosion the open ball ``{|k| < delta}``. The two differ only when some
lattice vector has ``|k| = delta`` exactly (``(delta/v)^2`` a sum of three
squares); then the paper's closing keeps voxels the adjunct erosion (closed
ball, ``EDT > delta``) would remove, so ``c`` is still extensive (``B`` is
contained in ``c_delta(B)``) but not exactly idempotent. ``erosion="paper"`` is
the default; ``erosion="adjunct"`` gives the morphological closing by the
closed digital ball. Lattice distances are ``sqrt(k)`` for integers ``k``;
thresholds are placed between consecutive ``sqrt(k)`` so that float32 EDT
values are classified exactly.

Implementation: the thresholds are applied to *squared* EDTs (``edt.edtsq``),
which on the unit lattice are integers held exactly in float32, so
``EDT^2 <= floor(delta^2)`` (dilation) and ``EDT^2 > k`` (erosion) are exact
integer tests, equivalent to the ``sqrt(k)`` thresholds above (tested) and
free of the square roots; the masks are passed as uint8 views (the package's
fastest input) with ``parallel`` threads.

The grid is padded by ``ceil(delta / v) + 1`` voxels (READING item 9) so that
the dilation is not clipped; the result is cropped back (the closing lies in
the convex hull of ``B``).

For a sphere packing ``B = U_i B(p_i, r)``, :func:`close_packing` rasterises
``B`` exactly (row intervals plus a cumulative sum) and closes the voxels. The
continuous dilation ``U_i B(p_i, r + delta)`` would save one EDT, but it was
measured to break the monotonicity in ``delta`` badly (up to 8% of the volume
on 10-voxel spheres): a continuous dilation followed by a lattice erosion
erodes by ``sqrt(floor(delta^2))`` voxels rather than ``delta``, a lag that
jumps with ``delta``. Dilating and eroding with the same digital ball keeps
the closed volume monotone up to lattice fluctuations (~0.2%, digital balls of
different radii are not compatible, so digital closings form no exact
granulometry).

Lattice ties. With ``erosion="paper"`` and ``delta`` exactly a lattice
distance (e.g. one voxel), voxels at distance exactly ``delta`` from the
outside survive, which at ``delta = v`` leaves ``d_delta(B)`` uneroded. This is
the printed inequality taken literally on the lattice; ``erosion="adjunct"``
avoids it. Calibrated ``delta`` values come from a bisection and are never
exact ties in practice.
"""

from __future__ import annotations

import math

import numpy as np

from stereotwin.errors import ParameterError

try:
    import edt as _edt
except ImportError:  # pragma: no cover
    _edt = None


def _edt_vox(mask: np.ndarray, parallel: int = 1, outside_false: bool = True) -> np.ndarray:
    """EDT (voxel units, float32): distance of each True voxel to the nearest False voxel
    centre. ``outside_false``: voxels beyond the array count as False (else as True)."""
    if _edt is not None:
        return _edt.edt(_as_u8(mask), black_border=outside_false, parallel=parallel)
    from scipy.ndimage import distance_transform_edt

    padded = np.pad(mask, 1, constant_values=not outside_false)
    return distance_transform_edt(padded)[1:-1, 1:-1, 1:-1].astype(np.float32)


def _as_u8(mask: np.ndarray) -> np.ndarray:
    """A C-contiguous uint8 view (no copy for a contiguous bool array): the ``edt``
    package's fastest input (measured ~25% faster than bool, which it converts)."""
    m = np.ascontiguousarray(mask)
    if m.dtype == bool:
        return m.view(np.uint8)
    return (m != 0).view(np.uint8)


def _edtsq_vox(mask: np.ndarray, parallel: int = 1, outside_false: bool = True) -> np.ndarray:
    """Squared EDT (voxel units^2, float32) of ``mask``, like :func:`_edt_vox`.

    On the unit lattice the squared distances are integers (< 2**24 for any grid that
    fits in memory, so float32 holds them exactly); thresholds on them are exact and
    need no square root."""
    if _edt is not None:
        return _edt.edtsq(_as_u8(mask), black_border=outside_false, parallel=parallel)
    from scipy.ndimage import distance_transform_edt

    padded = np.pad(mask, 1, constant_values=not outside_false)
    d = distance_transform_edt(padded)[1:-1, 1:-1, 1:-1]
    return np.rint(d * d).astype(np.float32)


def dilation_threshold_sq(delta_vox: float) -> int:
    """Squared-EDT threshold ``k``: ``EDT^2 <= k  <=>  |k| <= delta`` on the lattice
    (equivalent to :func:`dilation_threshold_vox` on the EDT)."""
    return int(math.floor(delta_vox * delta_vox + 1e-9))


def erosion_threshold_sq(delta_vox: float, erosion: str = "paper") -> int:
    """Squared-EDT threshold ``k``: a voxel survives iff ``EDT^2 > k`` (equivalent to
    :func:`erosion_threshold_vox` on the EDT); ``-1`` keeps every voxel."""
    d2 = delta_vox * delta_vox
    if erosion == "paper":
        return int(math.ceil(d2 - 1e-9)) - 1  # survive iff EDT^2 >= ceil(delta^2)
    if erosion == "adjunct":
        return int(math.floor(d2 + 1e-9))  # survive iff EDT^2 > floor(delta^2)
    raise ParameterError("erosion must be 'paper' or 'adjunct'")


def _lattice_threshold(k: int) -> float:
    """A value strictly between ``sqrt(k)`` and ``sqrt(k + 1)`` (just above ``sqrt(k)``)."""
    return math.sqrt(k) + 0.25 * (math.sqrt(k + 1) - math.sqrt(k))


def dilation_threshold_vox(delta_vox: float) -> float:
    """EDT threshold ``t`` with ``EDT <= t  <=>  |k| <= delta`` on the lattice."""
    return _lattice_threshold(int(math.floor(delta_vox * delta_vox + 1e-9)))


def erosion_threshold_vox(delta_vox: float, erosion: str = "paper") -> float:
    """EDT threshold ``t`` with ``EDT > t  <=>  |k| >= delta`` (paper) or ``|k| > delta`` (adjunct)."""
    d2 = delta_vox * delta_vox
    if erosion == "paper":
        k = int(math.ceil(d2 - 1e-9))  # smallest lattice |k|^2 >= delta^2
        return _lattice_threshold(k - 1) if k >= 1 else -1.0
    if erosion == "adjunct":
        k = int(math.floor(d2 + 1e-9))  # largest lattice |k|^2 <= delta^2
        return _lattice_threshold(k)
    raise ParameterError("erosion must be 'paper' or 'adjunct'")


def _check(delta_nm, voxel_size_nm):
    if not (voxel_size_nm > 0):
        raise ParameterError("voxel_size_nm must be positive")
    if not (delta_nm >= 0) or not np.isfinite(delta_nm):
        raise ParameterError("delta_nm must be a finite number >= 0")


def dilate_voxels(voxels: np.ndarray, delta_nm: float, *, voxel_size_nm: float,
                  parallel: int = 1) -> np.ndarray:
    """``d_delta`` on a grid that already has a margin of ``delta`` (same shape)."""
    _check(delta_nm, voxel_size_nm)
    x = np.asarray(voxels, dtype=bool)
    if delta_nm == 0:
        return x.copy()
    # squared distance to the nearest voxel of B (0 on B itself, so B is included)
    sq = _edtsq_vox(~x, parallel, outside_false=False)
    return sq <= dilation_threshold_sq(delta_nm / voxel_size_nm)


def erode_voxels(voxels: np.ndarray, delta_nm: float, *, voxel_size_nm: float,
                 erosion: str = "paper", parallel: int = 1) -> np.ndarray:
    """``e_delta``: voxels whose nearest outside voxel centre is at ``>= delta`` (same shape)."""
    _check(delta_nm, voxel_size_nm)
    x = np.asarray(voxels, dtype=bool)
    k = erosion_threshold_sq(delta_nm / voxel_size_nm, erosion)
    if k < 0:
        return x.copy()
    return _edtsq_vox(x, parallel) > k


def close_voxels(voxels: np.ndarray, delta_nm: float, *, voxel_size_nm: float,
                 erosion: str = "paper", parallel: int = 1) -> np.ndarray:
    """Closing ``c_delta(B) = e_delta(d_delta(B))`` of a voxel set by distance transforms.

    Parameters
    ----------
    voxels : ndarray of bool, shape (nz, ny, nx)
        ``B``.
    delta_nm : float
        Closing magnitude ``delta >= 0`` in nm.
    voxel_size_nm : float
        Voxel side length in nm.
    erosion : {"paper", "adjunct"}
        ``"paper"``: the printed strict inequality (``EDT >= delta``);
        ``"adjunct"``: erosion by the closed ball (``EDT > delta``).
    parallel : int
        Threads for the ``edt`` package.

    Returns
    -------
    ndarray of bool, same shape as ``voxels``. The grid is padded internally by
    ``ceil(delta / v) + 1`` voxels, so nothing is clipped.
    """
    _check(delta_nm, voxel_size_nm)
    b = np.asarray(voxels, dtype=bool)
    if b.ndim != 3:
        raise ParameterError("voxels must be a 3D array")
    if delta_nm == 0:
        return b.copy()  # c_0(B) = B
    pad = int(math.ceil(delta_nm / voxel_size_nm)) + 1
    x = np.pad(b, pad)
    d = dilate_voxels(x, delta_nm, voxel_size_nm=voxel_size_nm, parallel=parallel)
    e = erode_voxels(d, delta_nm, voxel_size_nm=voxel_size_nm, erosion=erosion, parallel=parallel)
    return np.ascontiguousarray(e[pad:-pad, pad:-pad, pad:-pad])


def rasterize_balls(centres_vox: np.ndarray, radius_vox: float, shape, *,
                    chunk: int = 256) -> np.ndarray:
    """Voxels whose centres lie in the union of closed balls (exact).

    Parameters
    ----------
    centres_vox : ndarray, shape (n, 3)
        Ball centres in voxel index units, ``(z, y, x)``.
    radius_vox : float
        Ball radius in voxels.
    shape : tuple of 3 ints
        Output grid shape.

    Returns
    -------
    ndarray of bool, ``shape``: ``True`` where ``min_i |x - c_i| <= radius``.

    Each ball contributes one x-interval per (z, y) row (``|x - c| <= R``
    solved for x); intervals are accumulated in an int16 difference array
    (+1 at the first voxel, -1 after the last) whose cumulative sum along x
    counts the covering balls.
    """
    nz, ny, nx = (int(s) for s in shape)
    c = np.asarray(centres_vox, dtype=float).reshape(-1, 3)
    R = float(radius_vox)
    diff = np.zeros((nz, ny, nx + 1), dtype=np.int16)
    flat = diff.reshape(-1)
    K = int(math.ceil(R)) + 1
    off = np.arange(-K, K + 1)
    oz, oy = np.meshgrid(off, off, indexing="ij")
    oz = oz.reshape(-1)
    oy = oy.reshape(-1)
    R2 = R * R
    for s in range(0, c.shape[0], chunk):
        cc = c[s:s + chunk]
        iz = np.floor(cc[:, 0])[:, None].astype(np.int64) + oz[None]
        iy = np.floor(cc[:, 1])[:, None].astype(np.int64) + oy[None]
        rem = R2 - (iz - cc[:, 0:1]) ** 2 - (iy - cc[:, 1:2]) ** 2
        ok = (rem >= 0) & (iz >= 0) & (iz < nz) & (iy >= 0) & (iy < ny)
        half = np.sqrt(np.where(ok, rem, 0.0))
        cx = np.broadcast_to(cc[:, 2:3], half.shape)
        x0 = np.ceil(cx - half).astype(np.int64)
        x1 = np.floor(cx + half).astype(np.int64)
        np.clip(x0, 0, nx, out=x0)
        np.clip(x1, -1, nx - 1, out=x1)
        ok &= x1 >= x0
        base = (iz[ok] * ny + iy[ok]) * (nx + 1)
        # a value array of the target dtype takes numpy's fast ufunc.at path (~15x)
        ones = np.ones(base.size, dtype=np.int16)
        np.add.at(flat, base + x0[ok], ones)
        np.add.at(flat, base + x1[ok] + 1, -ones)
    out = np.empty((nz, ny, nx), dtype=bool)
    for z0 in range(0, nz, 32):
        z1 = min(nz, z0 + 32)
        out[z0:z1] = np.cumsum(diff[z0:z1, :, :nx], axis=2, dtype=np.int16) > 0
    return out


def packing_grid(centres_nm: np.ndarray, radius_nm: float, voxel_size_nm: float,
                 margin_vox: int = 1):
    """Lattice-aligned grid (shape, origin_nm) holding balls of ``radius_nm`` plus a margin.

    The grid points are integer multiples of ``voxel_size_nm`` (the same lattice
    as :func:`voxelize_hull`), so that a closed twin and its hull share voxels.
    """
    c = np.asarray(centres_nm, float).reshape(-1, 3)
    v = float(voxel_size_nm)
    lo = np.floor((c.min(axis=0) - radius_nm) / v).astype(int) - margin_vox
    hi = np.ceil((c.max(axis=0) + radius_nm) / v).astype(int) + margin_vox
    return tuple(int(s) for s in hi - lo + 1), lo * v


def close_packing(centres_nm: np.ndarray, r_sphere_nm: float, delta_nm: float, *,
                  voxel_size_nm: float, erosion: str = "paper", parallel: int = 1):
    """Closed sphere packing ``c_delta(U_i B(p_i, r))`` on a lattice-aligned grid.

    ``B`` is rasterised exactly (:func:`rasterize_balls`) on a grid padded by
    ``ceil(delta / v) + 1`` voxels and closed by :func:`close_voxels`'s two
    distance transforms.

    Parameters
    ----------
    centres_nm : ndarray, shape (n, 3)
        Sphere centres, nm, ``(z, y, x)``.
    r_sphere_nm, delta_nm : float
        Sphere radius and closing magnitude, nm.
    voxel_size_nm : float
    erosion : {"paper", "adjunct"}

    Returns
    -------
    voxels : ndarray of bool, shape (nz, ny, nx)
        Cropped to the bounding box of ``B`` plus one empty voxel (the closing
        lies in the convex hull of ``B``).
    origin_nm : ndarray (3,)
        Centre of voxel (0, 0, 0), nm, ``(z, y, x)``.
    """
    _check(delta_nm, voxel_size_nm)
    if not (r_sphere_nm > 0):
        raise ParameterError("r_sphere_nm must be positive")
    v = float(voxel_size_nm)
    shape_b, origin_b = packing_grid(centres_nm, r_sphere_nm, v, margin_vox=1)
    if delta_nm == 0:
        vox = rasterize_balls((np.asarray(centres_nm) - origin_b) / v, r_sphere_nm / v, shape_b)
        return vox, origin_b
    pad = int(math.ceil(delta_nm / v)) + 1
    shape_d = tuple(s + 2 * pad for s in shape_b)
    origin_d = origin_b - pad * v
    b = rasterize_balls((np.asarray(centres_nm) - origin_d) / v, r_sphere_nm / v, shape_d)
    d = dilate_voxels(b, delta_nm, voxel_size_nm=v, parallel=parallel)
    del b
    e = erode_voxels(d, delta_nm, voxel_size_nm=v, erosion=erosion, parallel=parallel)
    del d
    return np.ascontiguousarray(e[pad:-pad, pad:-pad, pad:-pad]), origin_b


def fill_cavities(voxels: np.ndarray) -> tuple[np.ndarray, int, int]:
    """Fill the enclosed cavities of a voxel set (background not connected to the grid border).

    A TEM image cannot see a void inside a solid particle, and an enclosed void would add
    its walls to the surface area; twins fill them by default. The background is taken
    6-connected (the complement of a 26-connected solid), as in
    ``scipy.ndimage.binary_fill_holes`` with its default structure, whose result this
    equals (tested).

    Method (exact, two levels): the grid is cut into 4^3 blocks (four bools along x are
    one uint32 word, so block occupancy is 32 word operations per block); empty blocks
    connected through empty blocks to the border are exterior; only the other blocks
    that hold background (the surface layer and any void) are labelled, each on its own
    (one ``scipy.ndimage.label`` call on the stacked blocks), and the labels are joined
    across block faces and to the exterior blocks by a sparse graph's connected
    components. Measured 1.3-1.9x faster than one ``ndimage.label`` of the whole
    background (:func:`_fill_cavities_label`) and 4-7x faster than ``binary_fill_holes``
    (docs/twins.md).

    Parameters
    ----------
    voxels : ndarray of bool, shape (nz, ny, nx)

    Returns
    -------
    filled : ndarray of bool, same shape
    n_voxels : int
        Voxels added.
    n_cavities : int
        Enclosed background components filled.
    """
    from scipy import ndimage
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    x = np.asarray(voxels, dtype=bool)
    if x.ndim != 3:
        raise ParameterError("voxels must be a 3D array")
    s = 4
    # one empty block around the grid: every border block is exterior
    xp = np.pad(x, [(s, s + int(-n % s)) for n in x.shape])
    Z, Y, X = (int(n) // s for n in xp.shape)
    u = xp.view(np.uint32).reshape(Z, s, Y, s, X)  # one word = four voxels along x
    w_or = u[:, 0] | u[:, 1] | u[:, 2] | u[:, 3]
    w_or = w_or[:, :, 0] | w_or[:, :, 1] | w_or[:, :, 2] | w_or[:, :, 3]
    w_and = u[:, 0] & u[:, 1] & u[:, 2] & u[:, 3]
    w_and = w_and[:, :, 0] & w_and[:, :, 1] & w_and[:, :, 2] & w_and[:, :, 3]
    full = w_and == 0x01010101
    lab_c, _ = ndimage.label(w_or == 0)  # empty blocks, 6-connected
    border = np.unique(np.concatenate([lab_c[0].ravel(), lab_c[-1].ravel(),
                                       lab_c[:, 0].ravel(), lab_c[:, -1].ravel(),
                                       lab_c[:, :, 0].ravel(), lab_c[:, :, -1].ravel()]))
    ext = np.isin(lab_c, border[border > 0]).reshape(-1)
    idx = np.flatnonzero(~full.reshape(-1) & ~ext)  # blocks whose background is unknown
    m_blocks = idx.size
    if m_blocks == 0:
        return x.copy(), 0, 0
    bz, by, bx = np.unravel_index(idx, (Z, Y, X))
    o = np.arange(s)
    words = u[bz[:, None, None], o[None, :, None], by[:, None, None], o[None, None, :],
              bx[:, None, None]]
    blocks = np.ascontiguousarray(words).view(np.bool_).reshape(m_blocks, s, s, s)
    stack = np.zeros((m_blocks, s + 1, s, s), dtype=bool)  # a solid plane between blocks
    stack[:, :s] = ~blocks
    lab, n_lab = ndimage.label(stack.reshape(m_blocks * (s + 1), s, s))
    lab = lab.reshape(m_blocks, s + 1, s, s)[:, :s]
    pos = np.full(Z * Y * X, -1, dtype=np.int64)
    pos[idx] = np.arange(m_blocks)
    src, dst, seeds = [], [], []
    for a, stride in enumerate((Y * X, X, 1)):
        last = [slice(None)] * 4
        last[a + 1] = s - 1
        first = [slice(None)] * 4
        first[a + 1] = 0
        f_last = lab[tuple(last)].reshape(m_blocks, -1)
        f_first = lab[tuple(first)].reshape(m_blocks, -1)
        nb = pos[idx + stride]  # (active blocks never touch the padded border)
        both = nb >= 0
        fa, fb = f_last[both], f_first[nb[both]]
        ok = (fa > 0) & (fb > 0)
        src.append(fa[ok])
        dst.append(fb[ok])
        for face, nb_ext in ((f_last, ext[idx + stride]), (f_first, ext[idx - stride])):
            f = face[nb_ext]
            seeds.append(f[f > 0])
    src = np.concatenate(src)
    dst = np.concatenate(dst)
    graph = coo_matrix((np.ones(src.size, np.int8), (src, dst)), shape=(n_lab + 1, n_lab + 1))
    n_comp, comp = connected_components(graph, directed=False)
    exterior = np.zeros(n_comp, dtype=bool)
    exterior[comp[np.concatenate(seeds)]] = True
    cavity = ~exterior[comp]
    cavity[0] = False
    mb, i, j, k = np.nonzero(cavity[lab])
    if mb.size == 0:
        return x.copy(), 0, 0
    out = x.copy()
    out[bz[mb] * s + i - s, by[mb] * s + j - s, bx[mb] * s + k - s] = True
    n_cav = int(np.unique(comp[np.flatnonzero(cavity)]).size)
    return out, int(mb.size), n_cav


def _fill_cavities_label(voxels: np.ndarray) -> tuple[np.ndarray, int, int]:
    """Reference for :func:`fill_cavities`: one ``ndimage.label`` of the whole background."""
    from scipy import ndimage

    x = np.asarray(voxels, dtype=bool)
    labels, n = ndimage.label(~x)
    if n == 0:
        return x.copy(), 0, 0
    border = np.zeros(n + 1, dtype=bool)
    for face in (labels[0], labels[-1], labels[:, 0], labels[:, -1], labels[:, :, 0],
                 labels[:, :, -1]):
        border[np.unique(face)] = True
    border[0] = True
    enclosed = ~border[labels]
    k = int(np.count_nonzero(enclosed))
    return x | enclosed, k, int(n + 1 - np.count_nonzero(border))
