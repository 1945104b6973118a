"""Simplified forced-bias packing of overlapping spheres in a hull (paper §2.2.2).

``n`` points are drawn uniformly in the hull ``P``; every iteration each centre
``p`` moves by the rule printed in §2.2.2 (no equation label; "sphere packing
move rule"):

    p -> p + (p - x) / 2    if |p - x| <  r                      (boundary push)
    p -> p + (p - p') / 4   if |p - x| >= r and |p - p'| < 2 r   (neighbour push)
    p -> p                  otherwise,

with ``x`` the closest point of the complement of ``P`` and ``p'`` the closest
other centre. As printed, ``p + (p - x)/2`` moves ``p`` *away* from ``x``, i.e.
inwards, and ``p + (p - p')/4`` moves it away from its neighbour: both reduce
overlap, which is the stated intent; the signs are implemented as printed.
The loop ends after ``max_iterations`` (10,000) or when nothing moves.
The sphere count is ``n = round(3 V / (4 pi r^3))`` (§2.4), V the volume of the
voxels packed into.

**Packing domain** (:func:`packing_domain`, ``count_rule``). The paper packs
into the hull itself (``count_rule="paper"``): the boundary push keeps every
centre at least ``r`` (measured: 1.19 r on average) inside, so the closed twin
lies inside the hull and its silhouettes are smaller (measured 0.78-0.97 of the
hull's projected area for 15-25 nm ellipsoids, r = 1-3 nm; docs/twins.md).
The default ``count_rule="silhouette"`` packs into the hull grown by a margin
``m = 0.25 r`` (:data:`SILHOUETTE_MARGIN_PER_RADIUS`, measured once) with the
same count rule on the grown volume, so that the twin's projections match the hull's, which is what the LR
images measure. The margin does not depend on ``delta``: the closing fills the
valleys between the outer spheres but hardly moves their peaks, which make the
silhouette (measured, docs/twins.md).

Choices where the paper is silent (READING item 7):

* **Jacobi update** (default, ``update="jacobi"``): all centres move at once,
  computed from the configuration at the start of the iteration. The paper's
  wording ("for each p ... are computed. Finally, the point p is moved")
  reads as simultaneous; a Jacobi step is independent of the order of the
  points (a Gauss-Seidel sweep depends on an arbitrary ordering) and is
  vectorised over all points. ``update="gauss_seidel"`` moves the centres one
  after another in index order (a Python loop, O(n^2) per sweep: small n only).
* **Closest outside point.** The Euclidean distance transform of ``P`` (the
  ``edt`` package, float32, computed once per hull) gives ``|p - x|`` at the
  voxel nearest to ``p``. ``x`` itself is taken along the EDT's gradient,
  ``x = c - d(c) grad d / |grad d|`` (``nearest_outside="gradient"``, 4 bytes
  per voxel), or from the exact feature transform of
  ``scipy.ndimage.distance_transform_edt(return_indices=True)``
  (``nearest_outside="feature"``, 12 bytes per voxel more: small hulls only).
  Distances are to background voxel *centres* (the EDT's convention).
* **Guard.** In exact arithmetic no centre leaves ``P``; on voxels it can
  (rounded distances, gradient direction). A move that would put a centre
  outside ``P`` (the hull voxel at its rounded position is empty) is
  rejected, the centre stays, and :attr:`Packing.guard_rejections` counts it.
* **Backends** (``backend=``, :attr:`Packing.backend`). ``"numba"``: the
  compiled Jacobi loop of :mod:`stereotwin.twins._packing_numba` (a cell list
  rebuilt every iteration, exact closest centre within ``2 r``, the same
  floating-point operations, identical trajectories: tested). ``"numpy"``: the
  vectorised loop below, the reference and the fallback where numba is missing
  or its JIT is disabled. ``"auto"`` (default) takes numba when it can.
* **Neighbours** (numpy) come from a ``scipy.spatial.cKDTree`` rebuilt every
  iteration and queried with ``k=2`` and ``distance_upper_bound=2 r`` (a
  nearest neighbour farther than ``2 r`` does not move a centre). A Verlet
  list was tried and dropped: in the jammed regime every centre moves by
  ~r/3 per iteration and ~r per 100 iterations, so the list was invalid after
  every step. A uniform cell grid (cell 2r, 27 cells) in numpy was estimated
  and not built: ~52 candidates per centre against ~8 true neighbours within
  2r, i.e. ~44k gathered pair distances per iteration, more than the tree's
  0.45-0.65 ms. The tree query is the floor of an iteration (3/4-4/5 of it); the rest
  of :func:`_jacobi` touches only the centres that move and carries their
  voxel index from the guard to the next iteration (bit-identical to the
  plain loop, tested).
* **Stopping.** The paper's rule (cap or nothing moves) is the default,
  ``stop_on_stall=False``. READING item 7 measured that the cap is always
  reached and that the overlap stalls early; ``stop_on_stall=True`` also ends
  the loop when the mean nearest-neighbour overlap of the last
  ``stall_window`` iterations has fallen by less than ``stall_tolerance``
  (relative) against the window before. Measured (docs/twins.md): it stopped
  after 300 iterations, 30x faster, with no significant shift of V, A, S or
  sphericity against the cap (paired over 18 packings); the service-level
  :class:`~stereotwin.twins.calibration.PackingParameters` default to it, this
  function keeps the paper's rule.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from stereotwin.errors import ParameterError
from stereotwin.twins._jit import KERNEL_LOCK
from stereotwin.twins.voxels import as_radius_table, offset_radius_table, voxelize_hull

try:  # the fast, multi-threaded EDT (float32)
    import edt as _edt
except ImportError:  # pragma: no cover - edt is a declared dependency
    _edt = None



@dataclass
class Packing:
    """Result of :func:`pack_spheres`.

    Attributes
    ----------
    centres_nm : ndarray, shape (n, 3), float64
        Sphere centres in nm, ``(z, y, x)`` order, in the hull's frame (the
        hull's star point at 0 when the hull came from :func:`voxelize_hull`).
    r_sphere_nm : float
        Sphere radius.
    iterations : int
        Iterations run.
    stopped : str
        ``"converged"`` (nothing moved), ``"max_iterations"`` or ``"stall"``.
    guard_rejections : int
        Moves rejected because they would have left ``P``.
    moved : ndarray of int32, shape (iterations,)
        Number of centres moved per iteration.
    overlap_nm : ndarray of float32, shape (iterations,)
        Summed nearest-neighbour overlap ``sum_i max(0, 2 r - |p_i - p_i'|)`` at
        the start of each iteration, nm.
    neighbour_rebuilds : int
        Neighbour structures built (one ``cKDTree`` or cell list per Jacobi iteration).
    backend : str
        What ran the iterations: ``"numba"`` (the compiled cell-list kernel) or
        ``"numpy"`` (the vectorised ``cKDTree`` loop, the reference).
    """

    centres_nm: np.ndarray
    r_sphere_nm: float
    iterations: int
    stopped: str
    guard_rejections: int
    moved: np.ndarray
    overlap_nm: np.ndarray
    neighbour_rebuilds: int = 0
    update: str = "jacobi"
    n_from_volume: float = field(default=float("nan"))
    backend: str = "numpy"

    @property
    def n_spheres(self) -> int:
        return int(self.centres_nm.shape[0])

    def pair_overlaps_nm(self) -> np.ndarray:
        """Overlap ``2 r - |p_i - p_j|`` of every overlapping pair (nm), shape (m,)."""
        if self.n_spheres < 2:
            return np.zeros(0)
        tree = cKDTree(self.centres_nm)
        pairs = tree.query_pairs(2.0 * self.r_sphere_nm, output_type="ndarray")
        if pairs.size == 0:
            return np.zeros(0)
        d = np.linalg.norm(self.centres_nm[pairs[:, 0]] - self.centres_nm[pairs[:, 1]], axis=1)
        return 2.0 * self.r_sphere_nm - d

    def summary(self) -> dict:
        ov = self.pair_overlaps_nm()
        return {
            "n_spheres": self.n_spheres,
            "r_sphere_nm": self.r_sphere_nm,
            "iterations": self.iterations,
            "stopped": self.stopped,
            "guard_rejections": self.guard_rejections,
            "neighbour_rebuilds": self.neighbour_rebuilds,
            "overlapping_pairs": int(ov.size),
            "summed_overlap_nm": float(ov.sum()),
            "update": self.update,
            "backend": self.backend,
        }


#: Packing-domain rules: ``"silhouette"`` (default, the hull grown by a margin so that the
#: twin's projections match the hull's) and ``"paper"`` (the hull itself, §2.4).
COUNT_RULES = ("silhouette", "paper")
DEFAULT_COUNT_RULE = "silhouette"
#: Margin of the silhouette rule in sphere radii, ``m = c r`` (measured once on ellipsoid
#: hulls of 15-25 nm, r = 1-3 nm, delta = 0.3-2 nm: docs/twins.md).
SILHOUETTE_MARGIN_PER_RADIUS = 0.25


def check_count_rule(count_rule: str) -> str:
    """Return ``count_rule`` or raise :class:`ParameterError` naming the valid ones."""
    if count_rule not in COUNT_RULES:
        raise ParameterError(f"count_rule must be one of {COUNT_RULES}, got {count_rule!r}")
    return count_rule


def domain_margin_nm(r_sphere_nm: float, hull_volume_nm3: float,
                     count_rule: str = DEFAULT_COUNT_RULE) -> float:
    """Margin (nm) by which the hull is grown before packing: 0 for ``"paper"``,
    ``c r`` for ``"silhouette"`` (``c`` = :data:`SILHOUETTE_MARGIN_PER_RADIUS`), capped at
    half the hull's volume-equivalent radius ``(3 V / 4 pi)^(1/3)`` (``hull_volume_nm3``)
    for spheres as large as the particle. A size-dependent term ``c1 r / R`` was fitted and
    dropped: within the noise of the measurement (docs/twins.md)."""
    check_count_rule(count_rule)
    if count_rule == "paper":
        return 0.0
    big_r = (3.0 * max(float(hull_volume_nm3), 0.0) / (4.0 * np.pi)) ** (1.0 / 3.0)
    return float(min(SILHOUETTE_MARGIN_PER_RADIUS * float(r_sphere_nm), 0.5 * big_r))


def packing_domain(radius, *, r_sphere_nm: float, voxel_size_nm: float,
                   count_rule: str = DEFAULT_COUNT_RULE):
    """Voxels the spheres are packed into, for a hull radius function.

    Parameters
    ----------
    radius : callable or RadiusTable
        The hull (``directions (..., 3) xyz -> radii_nm``).
    r_sphere_nm, voxel_size_nm : float
    count_rule : {"silhouette", "paper"}
        See the module docstring.

    Returns
    -------
    voxels : ndarray of bool, shape (nz, ny, nx)
        The hull grown along its normals by ``margin_nm`` (:func:`offset_radius_table`),
        voxelised like the hull (:func:`voxelize_hull`, star point at 0).
    origin_nm : ndarray (3,)
    margin_nm : float
    """
    table = as_radius_table(radius)
    margin = domain_margin_nm(r_sphere_nm, table.volume_nm3(), count_rule)
    if margin > 0:
        table = offset_radius_table(table, margin)
    vox, origin = voxelize_hull(table, voxel_size_nm=voxel_size_nm)
    return vox, origin, float(margin)


def sphere_count(volume_nm3: float, r_sphere_nm: float, n_scale: float = 1.0) -> int:
    """``n = round(n_scale * 3 V / (4 pi r^3))`` (§2.4; ``n_scale = 1`` is the paper's)."""
    return int(round(n_scale * 3.0 * volume_nm3 / (4.0 * np.pi * r_sphere_nm**3)))


def hull_distance_vox(hull_voxels: np.ndarray, parallel: int = 1) -> np.ndarray:
    """Euclidean distance (voxel units, float32) of each voxel centre of ``P`` to the
    nearest background voxel centre; 0 outside. Computed with the ``edt`` package."""
    if _edt is not None:
        # a uint8 view of the bool grid: the edt package's fastest input (no conversion)
        return _edt.edt(np.ascontiguousarray(hull_voxels, dtype=bool).view(np.uint8),
                        black_border=True, parallel=parallel)
    from scipy.ndimage import distance_transform_edt

    return distance_transform_edt(np.pad(hull_voxels, 1))[1:-1, 1:-1, 1:-1].astype(np.float32)


def _uniform_points(hull: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` points uniform on the union of the hull's voxel cubes (voxel index units)."""
    lo = np.array([np.flatnonzero(hull.any(axis=tuple(b for b in range(3) if b != a)))[[0, -1]]
                   for a in range(3)])
    out = np.empty((0, 3))
    fill = max(hull.sum() / np.prod(lo[:, 1] - lo[:, 0] + 1), 1e-3)
    while out.shape[0] < n:
        m = int(1.3 * (n - out.shape[0]) / fill) + 16
        p = rng.uniform(lo[:, 0] - 0.5, lo[:, 1] + 0.5, size=(m, 3))
        idx = np.rint(p).astype(np.intp)
        np.clip(idx, 0, np.array(hull.shape) - 1, out=idx)
        ok = hull[idx[:, 0], idx[:, 1], idx[:, 2]]
        out = np.concatenate([out, p[ok]])
    return out[:n]


def _sq_norm(v: np.ndarray) -> np.ndarray:
    """Row-wise ``(v0^2 + v1^2) + v2^2`` of an ``(m, 3)`` array, spelled out elementwise:
    the same operations in the same order on every platform (``einsum`` and ``norm`` may
    pair the terms differently under SIMD), so the compiled kernel can match it bit for bit."""
    return v[:, 0] * v[:, 0] + v[:, 1] * v[:, 1] + v[:, 2] * v[:, 2]


class _Geometry:
    """Distance-to-outside lookups on the hull grid (voxel units)."""

    def __init__(self, hull, dist, nearest_outside, star_vox):
        self.hull = np.ascontiguousarray(hull, dtype=bool)
        self.shape = np.array(hull.shape)
        self.dist = np.ascontiguousarray(dist, dtype=np.float32)
        self.dist_flat = self.dist.reshape(-1)
        self.hull_flat = self.hull.reshape(-1)
        self.strides = np.array([hull.shape[1] * hull.shape[2], hull.shape[2], 1], dtype=np.intp)
        self.mode = nearest_outside
        self.star = np.asarray(star_vox, float)
        self.feature = None
        if nearest_outside == "feature":
            from scipy.ndimage import distance_transform_edt

            _, ind = distance_transform_edt(np.pad(self.hull, 1), return_indices=True)
            self.feature = np.ascontiguousarray((ind[:, 1:-1, 1:-1, 1:-1] - 1).reshape(3, -1),
                                                dtype=np.int32)
        elif nearest_outside != "gradient":
            raise ParameterError("nearest_outside must be 'gradient' or 'feature'")
        # precomputed for the fast path (:meth:`flat_clipped`, :meth:`nearest_outside`)
        self.strides_f = self.strides.astype(np.float64)
        self.hi_f = (self.shape - 1).astype(np.float64)
        self.offsets6 = np.array([self.strides[0], -self.strides[0], self.strides[1],
                                  -self.strides[1], self.strides[2], -self.strides[2]],
                                 dtype=np.intp)

    def flat_clipped(self, p):
        """Flat index of the voxel nearest to each point, positions off the grid clipped
        onto its faces. The faces are empty voxels of ``P`` (:func:`pack_spheres` pads the
        hull otherwise), so ``hull_flat[flat_clipped(p)]`` equals :meth:`inside`."""
        q = np.rint(p)
        np.clip(q, 0.0, self.hi_f, out=q)
        return (q @ self.strides_f).astype(np.intp)  # exact: integers < 2**53

    def flat_index(self, p):
        idx = np.rint(p).astype(np.intp)
        return idx @ self.strides, idx

    def inside(self, p):
        idx = np.rint(p).astype(np.intp)
        ok = np.all((idx >= 0) & (idx < self.shape), axis=1)
        res = np.zeros(len(p), dtype=bool)
        res[ok] = self.hull_flat[idx[ok] @ self.strides]
        return res

    def nearest_outside(self, flat, idx):
        """Closest outside point (voxel units) of the voxel centres ``idx``."""
        if self.mode == "feature":
            return self.feature[:, flat].T.astype(np.float64)
        df = self.dist_flat
        # central differences in float32 (as the EDT), one gather for the six neighbours
        nb = df[flat[:, None] + self.offsets6]
        g = (nb[:, 0::2] - nb[:, 1::2]).astype(np.float64)
        gn = np.sqrt(_sq_norm(g))
        bad = gn < 1e-6
        if bad.any():  # on a ridge of the EDT: push towards the star point
            v = self.star - idx[bad]
            vn = np.sqrt(_sq_norm(v))
            vn[vn == 0] = 1.0
            g[bad] = v / vn[:, None]
            gn[bad] = 1.0
        d = df[flat]
        return idx - (d / gn)[:, None] * g


def pack_spheres(
    hull_voxels: np.ndarray,
    *,
    voxel_size_nm: float,
    r_sphere_nm: float,
    n_spheres: int | None = None,
    max_iterations: int = 10_000,
    seed=None,
    origin_nm=None,
    n_scale: float = 1.0,
    stop_on_stall: bool = False,
    stall_window: int = 100,
    stall_tolerance: float = 0.01,
    update: str = "jacobi",
    nearest_outside: str = "gradient",
    distance_vox: np.ndarray | None = None,
    parallel: int = 1,
    backend: str = "auto",
) -> Packing:
    """Pack ``n`` overlapping spheres of radius ``r_sphere_nm`` in the hull (§2.2.2).

    Parameters
    ----------
    hull_voxels : ndarray of bool, shape (nz, ny, nx)
        The hull ``P`` (e.g. from :func:`voxelize_hull`), with at least one
        empty voxel around it.
    voxel_size_nm : float
        Voxel side length, nm.
    r_sphere_nm : float
        Sphere radius ``r``, nm.
    n_spheres : int, optional
        Number of spheres; default ``round(n_scale * 3 V / (4 pi r^3))`` (§2.4)
        with ``V`` the voxel-counted hull volume.
    max_iterations : int
        Iteration cap (the paper's 10,000).
    seed : int, SeedSequence or Generator
        Randomness of the initial uniform points.
    origin_nm : array (3,), optional
        Centre of voxel (0, 0, 0) in nm, ``(z, y, x)`` (as returned by
        :func:`voxelize_hull`); default 0.
    stop_on_stall, stall_window, stall_tolerance
        Optional stall-based stopping rule (see module docstring).
    update : {"jacobi", "gauss_seidel"}
        (``"jacobi_plain"``: the first, slower implementation of the Jacobi loop with
        the same arithmetic; for the bit-identity test and the bench only.)
    nearest_outside : {"gradient", "feature"}
    distance_vox : ndarray, optional
        Precomputed :func:`hull_distance_vox` of the hull (reused across calls); it must
        be that of ``hull_voxels`` (the numba kernel reads ``P`` as ``distance > 0``).
    parallel : int
        Threads for the distance transform and the numba kernel (numba's threads are
        used from :data:`NUMBA_THREADED_MIN_CENTRES` centres on).
    backend : {"auto", "numba", "numpy"}
        Who runs the Jacobi iterations: the compiled cell-list kernel
        (:mod:`stereotwin.twins._packing_numba`, identical trajectories) or the
        vectorised ``cKDTree`` loop (the reference). ``"auto"``: numba when it is
        importable and compiling (not ``NUMBA_DISABLE_JIT``) and ``update="jacobi"``.
        :attr:`Packing.backend` records which ran.

    Returns
    -------
    Packing
    """
    hull = np.asarray(hull_voxels, dtype=bool)
    if hull.ndim != 3:
        raise ParameterError("hull_voxels must be a 3D boolean array")
    if not (voxel_size_nm > 0 and r_sphere_nm > 0):
        raise ParameterError("voxel_size_nm and r_sphere_nm must be positive")
    if max_iterations < 0:
        raise ParameterError("max_iterations must be >= 0")
    if update not in ("jacobi", "gauss_seidel", "jacobi_plain"):
        # (jacobi_plain is private: the reference loop)
        raise ParameterError("update must be 'jacobi' or 'gauss_seidel'")
    if stall_window < 1 or not (stall_tolerance >= 0):
        raise ParameterError("stall_window must be >= 1 and stall_tolerance >= 0")
    backend = _resolve_backend(backend, update)
    if not hull.any():
        raise ParameterError("the hull is empty")
    if hull[0].any() or hull[-1].any() or hull[:, 0].any() or hull[:, -1].any() \
            or hull[:, :, 0].any() or hull[:, :, -1].any():
        hull = np.pad(hull, 1)
        origin_shift = -1.0
        if distance_vox is not None:
            distance_vox = np.pad(distance_vox, 1)
    else:
        origin_shift = 0.0
    v = float(voxel_size_nm)
    origin = (np.zeros(3) if origin_nm is None else np.asarray(origin_nm, float)) + origin_shift * v
    volume = float(hull.sum()) * v**3
    n_from_volume = n_scale * 3.0 * volume / (4.0 * np.pi * r_sphere_nm**3)
    if n_spheres is None:
        n_spheres = int(round(n_from_volume))
    n = int(n_spheres)
    if n < 1:
        raise ParameterError(
            f"the hull (V = {volume:.3g} nm^3) holds fewer than one sphere of radius "
            f"{r_sphere_nm} nm; choose a smaller r_sphere_nm")
    rng = np.random.default_rng(seed)
    dist = hull_distance_vox(hull, parallel) if distance_vox is None else distance_vox
    star = -origin / v
    geo = _Geometry(hull, dist, nearest_outside, star)
    P = _uniform_points(hull, n, rng)
    r = r_sphere_nm / v
    if backend == "numba":
        P, it, stopped, guard, moved, overlap, rebuilds = _jacobi_numba(
            P, geo, r, max_iterations, stop_on_stall, stall_window, stall_tolerance,
            threads=int(parallel))
    else:
        runner = {"jacobi": _jacobi, "jacobi_plain": _jacobi_plain,
                  "gauss_seidel": _gauss_seidel}[update]
        P, it, stopped, guard, moved, overlap, rebuilds = runner(
            P, geo, r, max_iterations, stop_on_stall, stall_window, stall_tolerance)
    return Packing(
        centres_nm=origin + P * v,
        r_sphere_nm=float(r_sphere_nm),
        iterations=it,
        stopped=stopped,
        guard_rejections=guard,
        moved=np.asarray(moved, dtype=np.int32),
        overlap_nm=np.asarray(overlap, dtype=np.float32) * v,
        neighbour_rebuilds=rebuilds,
        update=update,
        n_from_volume=float(n_from_volume),
        backend=backend,
    )


#: Packing backends (``pack_spheres(backend=...)``).
BACKENDS = ("auto", "numba", "numpy")
#: From this many centres on, and with ``parallel > 1``, the numba kernel spreads them over
#: ``parallel`` threads. Measured slower than one thread at 913 and 7,019 centres (30 and
#: 60 nm) on the shared 2-core machine (bench_packing.py, docs/twins.md), hence above both.
NUMBA_THREADED_MIN_CENTRES = 20_000


def numba_available() -> bool:
    """Whether the compiled packing kernel can run: numba importable and compiling
    (``NUMBA_DISABLE_JIT`` would run the kernel as pure Python, far slower than numpy)."""
    return _numba_kernel() is not None


def _numba_kernel():
    """The :mod:`~stereotwin.twins._packing_numba` module, imported on first use (numba's
    import costs ~0.3 s, paid only by callers that pack), or ``None``."""
    global _NUMBA_KERNEL
    if _NUMBA_KERNEL is _UNSET:
        try:
            import numba

            if numba.config.DISABLE_JIT:
                raise ImportError("NUMBA_DISABLE_JIT is set")
            from stereotwin.twins import _packing_numba
        except ImportError:
            _packing_numba = None
        _NUMBA_KERNEL = _packing_numba
    return _NUMBA_KERNEL


_UNSET = object()
_NUMBA_KERNEL = _UNSET


def _resolve_backend(backend: str, update: str) -> str:
    if backend not in BACKENDS:
        raise ParameterError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if backend == "numpy":
        return backend
    if backend == "numba":
        if update != "jacobi":
            raise ParameterError(f"backend='numba' runs update='jacobi' only, not {update!r}")
        if _numba_kernel() is None:
            raise ParameterError("backend='numba' needs numba (importable, JIT enabled)")
        return backend
    return "numba" if update == "jacobi" and _numba_kernel() is not None else "numpy"


def _jacobi_numba(P, geo, r, max_it, stop_on_stall, window, tol, threads=1):
    """:func:`_jacobi` by the compiled kernel (same trajectory, tested). The kernel runs
    ``stall_window`` iterations per call when the stall rule is on (it is only tested at
    multiples of the window), else all of them in one call."""
    kern = _numba_kernel()
    import numba

    P = np.ascontiguousarray(P, dtype=np.float64)
    flat = geo.flat_clipped(P).astype(np.int64)
    moved_hist = np.zeros(max_it, dtype=np.int32)
    overlap_hist = np.zeros(max_it, dtype=np.float64)
    threaded = threads > 1 and P.shape[0] >= NUMBA_THREADED_MIN_CENTRES
    feature = geo.feature if geo.mode == "feature" else None
    chunk = window if stop_on_stall else max(max_it, 1)
    previous_threads = numba.get_num_threads()
    if threaded:
        numba.set_num_threads(max(1, min(threads, numba.config.NUMBA_NUM_THREADS)))
    guard = builds = it = 0
    stopped = "max_iterations"
    try:
        while it < max_it:
            with KERNEL_LOCK:
                done, converged, g, b = kern.run_jacobi(
                    P, flat, geo.dist_flat, geo.strides, geo.hi_f, geo.star, feature, r, it,
                    min(chunk, max_it - it), moved_hist, overlap_hist, threaded)
            it += done
            guard += g
            builds += b
            if converged:
                stopped = "converged"
                break
            if stop_on_stall and _stalled(overlap_hist, it, window, tol):
                stopped = "stall"
                break
    finally:
        numba.set_num_threads(previous_threads)
    return P, it, stopped, guard, moved_hist[:it], overlap_hist[:it], builds


def _stalled(overlap, it, window, tol):
    if it < 2 * window or it % window:
        return False
    cur = float(np.mean(overlap[it - window:it]))
    prev = float(np.mean(overlap[it - 2 * window:it - window]))
    return (prev - cur) <= tol * max(prev, 1e-12)


def _jacobi(P, geo, r, max_it, stop_on_stall, window, tol):
    """All centres move at once from the configuration at the start of the iteration.

    Per iteration: one ``cKDTree`` build + ``k=2`` query (the floor: 0.45-0.65 ms for
    843 centres, 3/4 to 4/5 of the iteration, bench), then only the centres that move are touched:
    the boundary rule on the candidates within ``r + 1`` voxels of the outside (~10% in
    the jammed regime), the neighbour rule on the rest, the guard and the flat voxel
    index of the new positions in one pass (the index is carried over to the next
    iteration instead of being recomputed). Same floating-point operations as
    :func:`_jacobi_plain`, so the trajectory is bit-identical (tested).
    """
    n = P.shape[0]
    two_r = 2.0 * r
    r2 = r * r
    moved_hist = np.zeros(max_it, dtype=np.int32)
    overlap_hist = np.zeros(max_it, dtype=np.float64)
    guard = 0
    builds = 0
    r_cand = r + 1.0  # a voxel-centre distance differs from |p - x| by < sqrt(3)/2
    stopped = "max_iterations"
    it = 0
    arange_n = np.arange(n)
    empty_i = np.zeros(0, dtype=np.intp)
    empty_p = np.zeros((0, 3))
    df = geo.dist_flat
    hull_flat = geo.hull_flat
    flat = geo.flat_clipped(P)  # voxel of each centre (all inside P)
    while it < max_it:
        # --- closest other centre p' (spatial tree, rebuilt every iteration) --
        if n > 1:
            tree = cKDTree(P, leafsize=16, balanced_tree=False, compact_nodes=False)
            dd, ii = tree.query(P, k=2, distance_upper_bound=two_r)
            builds += 1
            nn = ii[:, 1]
            nnd = dd[:, 1]
            swap = ii[:, 0] != arange_n  # a coincident centre listed before the point itself
            if swap.any():
                nn = np.where(swap, ii[:, 0], nn)
                nnd = np.where(swap, dd[:, 0], nnd)
            nn_close = nnd < two_r
        else:
            nn = np.zeros(n, dtype=np.intp)
            nnd = np.full(n, np.inf)
            nn_close = np.zeros(n, dtype=bool)
        overlap_hist[it] = float(np.sum(two_r - nnd[nn_close]))
        # --- closest outside point x (distance transform), candidates only ----
        cand = np.flatnonzero(df[flat] < r_cand)
        c = empty_i
        new_near = empty_p
        if cand.size:
            pc = P[cand]
            x = geo.nearest_outside(flat[cand], np.rint(pc).astype(np.intp))
            px = pc - x
            close = _sq_norm(px) < r2
            if close.any():
                c = cand[close]
                new_near = pc[close] + 0.5 * px[close]  # p + (p - x)/2
        if c.size:
            sel = nn_close.copy()
            sel[c] = False
            push = np.flatnonzero(sel)
        else:
            push = np.flatnonzero(nn_close)
        pp = P[push]
        new_push = pp + 0.25 * (pp - P[nn[push]])  # p + (p - p')/4
        if c.size == 0 and push.size == 0:
            stopped = "converged"
            break
        if c.size:
            mi = np.concatenate([c, push])
            newp = np.concatenate([new_near, new_push])
        else:
            mi, newp = push, new_push
        # --- guard: reject moves that leave P ----------------------------------
        nflat = geo.flat_clipped(newp)
        ok = hull_flat[nflat]
        n_ok = int(np.count_nonzero(ok))
        if n_ok == mi.size:
            P[mi] = newp
            flat[mi] = nflat
        else:
            guard += int(mi.size - n_ok)
            keep = mi[ok]
            P[keep] = newp[ok]
            flat[keep] = nflat[ok]
        moved_hist[it] = n_ok
        it += 1
        if stop_on_stall and _stalled(overlap_hist, it, window, tol):
            stopped = "stall"
            break
    return P, it, stopped, guard, moved_hist[:it], overlap_hist[:it], builds


def _jacobi_plain(P, geo, r, max_it, stop_on_stall, window, tol):
    """Reference Jacobi loop (the first implementation): the same arithmetic as
    :func:`_jacobi` with full-size temporaries; kept for the bit-identity test and
    the bench (``update="jacobi_plain"`` is not public)."""
    n = P.shape[0]
    two_r = 2.0 * r
    moved_hist = np.zeros(max_it, dtype=np.int32)
    overlap_hist = np.zeros(max_it, dtype=np.float64)
    guard = 0
    builds = 0
    r_cand = r + 1.0  # a voxel-centre distance differs from |p - x| by < sqrt(3)/2
    stopped = "max_iterations"
    it = 0
    arange_n = np.arange(n)
    while it < max_it:
        # --- closest other centre p' (spatial tree, rebuilt every iteration) --
        if n > 1:
            tree = cKDTree(P, leafsize=16, balanced_tree=False, compact_nodes=False)
            dd, ii = tree.query(P, k=2, distance_upper_bound=two_r)
            builds += 1
            first_is_self = ii[:, 0] == arange_n
            nn = np.where(first_is_self, ii[:, 1], ii[:, 0])
            nnd = np.where(first_is_self, dd[:, 1], dd[:, 0])
            nn_close = nnd < two_r
        else:
            nn = np.zeros(n, dtype=np.intp)
            nnd = np.full(n, np.inf)
            nn_close = np.zeros(n, dtype=bool)
        overlap_hist[it] = float(np.sum(two_r - nnd[nn_close]))
        # --- closest outside point x (distance transform) ---------------------
        flat, idx = geo.flat_index(P)
        d = geo.dist_flat[flat]
        cand = np.flatnonzero(d < r_cand)
        step = np.zeros_like(P)
        near = np.zeros(n, dtype=bool)
        if cand.size:
            x = geo.nearest_outside(flat[cand], idx[cand])
            px = P[cand] - x
            close = _sq_norm(px) < r * r
            c = cand[close]
            near[c] = True
            step[c] = 0.5 * px[close]  # p + (p - x)/2
        push = np.flatnonzero(nn_close & ~near)
        step[push] = 0.25 * (P[push] - P[nn[push]])  # p + (p - p')/4
        near_idx = np.flatnonzero(near)
        mi = np.concatenate([near_idx, push])
        if mi.size == 0:
            stopped = "converged"
            break
        newp = P[mi] + step[mi]
        ok = geo.inside(newp)
        guard += int(mi.size - np.count_nonzero(ok))
        P[mi[ok]] = newp[ok]
        moved_hist[it] = int(np.count_nonzero(ok))
        it += 1
        if stop_on_stall and _stalled(overlap_hist, it, window, tol):
            stopped = "stall"
            break
    return P, it, stopped, guard, moved_hist[:it], overlap_hist[:it], builds


def _gauss_seidel(P, geo, r, max_it, stop_on_stall, window, tol):
    """Centres move one after another (index order), each seeing the latest positions."""
    n = P.shape[0]
    moved_hist, overlap_hist = [], []
    guard = 0
    stopped = "max_iterations"
    it = 0
    while it < max_it:
        moved = 0
        attempted = 0
        overlap = 0.0
        for i in range(n):
            p = P[i]
            if n > 1:
                dv = p - P
                d2 = np.einsum("ij,ij->i", dv, dv)
                d2[i] = np.inf
                j = int(np.argmin(d2))
                nnd = np.sqrt(d2[j])
            else:
                nnd = np.inf
            if nnd < 2 * r:
                overlap += 2 * r - nnd
            flat, idx = geo.flat_index(p[None])
            step = None
            if geo.dist_flat[flat[0]] < r + 1.0:
                x = geo.nearest_outside(flat, idx)[0]
                if np.sum((p - x) ** 2) < r * r:
                    step = 0.5 * (p - x)  # p + (p - x)/2
            if step is None and nnd < 2 * r:
                step = 0.25 * (p - P[j])  # p + (p - p')/4
            if step is None:
                continue
            attempted += 1
            q = p + step
            if geo.inside(q[None])[0]:
                P[i] = q
                moved += 1
            else:
                guard += 1
        if attempted == 0:
            stopped = "converged"
            break
        overlap_hist.append(overlap)
        moved_hist.append(moved)
        it += 1
        if stop_on_stall and _stalled(np.asarray(overlap_hist), it, window, tol):
            stopped = "stall"
            break
    return P, it, stopped, guard, moved_hist, overlap_hist, 0
