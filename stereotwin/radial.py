"""Radial representation of segmented particle projections (paper ``eq:rtwod_measured``).

For a binary particle mask ``zeta`` on the pixel grid the paper defines

    r(phi) = sup{ r >= 0 : zeta(r (cos phi, sin phi) + c) = 1 }        (eq:rtwod_measured)

with ``c`` the centre of mass of the particle and ``zeta`` extended from the pixel grid to
the plane by rounding each coordinate to the nearest integer. In this project's axes
(``docs/design.md``) the direction of ``phi`` is ``(d_row, d_col) = (sin phi, cos phi)``,
and pixel ``(i, j)`` has its centre at ``(i, j)``, so the extension makes ``zeta`` constant
on the unit square ``[i - 1/2, i + 1/2] x [j - 1/2, j + 1/2]`` of each pixel.

How the supremum is computed (exactly, not by marching)
-------------------------------------------------------
Because the extended ``zeta`` is piecewise constant on pixel squares, the supremum along a
ray is the largest *exit distance* of the ray from a foreground square it meets. Only
*boundary* pixels (foreground pixels with a 4-neighbour that is background, another label,
or outside the image) can attain it: the exit point of the supremum lies on the boundary of
the union of foreground squares, and every such point lies on a square of a boundary pixel.
For every boundary pixel we compute the angular interval its square subtends as seen from
``c`` (from the four corner angles), enumerate the sampled angles ``phi_i`` inside it, and
compute the ray's exit from the square with the slab formula
``t_exit = min(far_row / d_row, far_col / d_col)``. A scatter-maximum over (particle, angle)
gives ``r(phi_i)``. The result is exact up to floating-point rounding (tested against a
brute-force fine march). The work is ``sum over boundary pixels of the angles each
subtends``, about ``1.15 kappa`` exit computations per convex particle whatever its size
(measured 1,166-1,171 at kappa = 1024 for discs of radius 10-40 px), with no Python loop
over particles or pixels.

Choices where the paper is silent
---------------------------------
* **Ties of the rounding.** A point with a half-integer coordinate lies on the common edge of
  two pixel squares. We treat pixel squares as *closed*: such a point counts as foreground
  when either square is foreground. This only changes the result for rays that run exactly
  along a grid line or exactly through a corner (e.g. ``phi = 0`` from a centre with a
  half-integer row, common for symmetric particles); the closed reading is symmetric under
  the grid's reflections, whereas ``floor(x + 1/2)`` ("round half up") would make the result
  depend on the orientation of the image.
* **Empty rays.** If a ray meets no foreground square (possible only when ``c`` lies outside
  the particle, e.g. for a C-shaped mask), the supremum of the empty set is taken as 0.
* **Which pixels belong to the particle.** All pixels of the mask (or of the label in a label
  image) count, connected or not; the centre of mass is the mean of their pixel centres.
* **Base resolution and rotations.** Radius functions are stored at ``BASE_KAPPA = 1024``
  angles and resampled by periodic linear interpolation (:meth:`RadialSet.sample`). 1024 is
  a multiple of 16 (training, paper Sec. 2.3.1) and 128 (evaluation, Sec. 3), so those
  resolutions are exact lookups at phase 0. The uniform 2D rotation of measured radius
  functions before discretisation (Sec. 2.3.4) is a random phase of this interpolation
  (:meth:`RadialSet.random_batch`), which needs no image at training time. The literal
  version, ``eq:rtwod_measured`` evaluated exactly at the rotated angles, is
  :func:`radius_functions_at`. Measured on 1,024 ellipses of mean radius 22 px at
  kappa = 16 and 128: |interpolated - literal| is 0.004 px on average, 0.07 px at the 99th
  percentile and below 0.9 px at worst (rays next to a pixel corner); d1, d2, d_min, d_max
  and the area differ by < 0.2 % on average, d3 (a small number) by ~1.5-1.8 %.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from stereotwin.errors import ParameterError

__all__ = [
    "BASE_KAPPA",
    "RadialSet",
    "centre_of_mass",
    "radius_function",
    "radius_functions",
    "radius_functions_at",
]

#: Base angular resolution of stored radius functions (multiple of 16 and 128).
BASE_KAPPA = 1024

_TWO_PI = 2.0 * np.pi
# Angular slack (rad) added to each pixel's subtended interval so that rays through a
# corner are not lost to rounding; a ray that misses a square by this much has an exit
# distance within R * 1e-12 px of the corner's.
_ANGLE_EPS = 1e-12
# Direction components below this are set to exactly 0 (sin(pi) = 1.2e-16 in floating
# point), so rays along a grid line are treated as parallel to it.
_DIR_EPS = 1e-12
# Tolerance (px) for "the centre lies in this pixel's closed square".
_INSIDE_TOL = 1e-9


# ---------------------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------------------
def _check_kappa(kappa) -> int:
    if isinstance(kappa, bool) or not isinstance(kappa, (int, np.integer)) or kappa < 1:
        raise ParameterError(f"kappa must be a positive integer, got {kappa!r}.")
    return int(kappa)


def _as_2d(image, what: str) -> np.ndarray:
    arr = np.asarray(image)
    if arr.ndim != 2:
        raise ParameterError(f"{what} must be a 2D (row, col) array, got shape {arr.shape}.")
    return arr


def _directions(phi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(d_row, d_col) = (sin phi, cos phi)`` with tiny components set to exactly 0."""
    d_row = np.sin(phi)
    d_col = np.cos(phi)
    d_row[np.abs(d_row) < _DIR_EPS] = 0.0
    d_col[np.abs(d_col) < _DIR_EPS] = 0.0
    return d_row, d_col


def _boundary_mask(labels: np.ndarray) -> np.ndarray:
    """Foreground pixels with a 4-neighbour of another value (or outside the image)."""
    diff = np.zeros(labels.shape, dtype=bool)
    ne_r = labels[1:, :] != labels[:-1, :]
    diff[1:, :] |= ne_r
    diff[:-1, :] |= ne_r
    ne_c = labels[:, 1:] != labels[:, :-1]
    diff[:, 1:] |= ne_c
    diff[:, :-1] |= ne_c
    diff[0, :] = True
    diff[-1, :] = True
    diff[:, 0] = True
    diff[:, -1] = True
    diff &= labels != 0
    return diff


def _slab_exit(rel_lo_r, rel_hi_r, rel_lo_c, rel_hi_c, d_row, d_col):
    """Exit distance of rays from ``c`` along ``(d_row, d_col)`` out of axis-aligned squares.

    ``rel_*`` are the square's bounds relative to ``c`` (px). Returns ``(t_enter, t_exit)``;
    a ray meets the closed square iff ``t_enter <= t_exit``.
    """
    with np.errstate(divide="ignore", invalid="ignore"):
        safe_r = np.where(d_row == 0.0, 1.0, d_row)
        safe_c = np.where(d_col == 0.0, 1.0, d_col)
        t_r1 = rel_lo_r / safe_r
        t_r2 = rel_hi_r / safe_r
        t_c1 = rel_lo_c / safe_c
        t_c2 = rel_hi_c / safe_c
    in_r = (rel_lo_r <= 0.0) & (rel_hi_r >= 0.0)
    in_c = (rel_lo_c <= 0.0) & (rel_hi_c >= 0.0)
    par_r = d_row == 0.0
    par_c = d_col == 0.0
    far_r = np.where(par_r, np.where(in_r, np.inf, -np.inf), np.maximum(t_r1, t_r2))
    near_r = np.where(par_r, np.where(in_r, -np.inf, np.inf), np.minimum(t_r1, t_r2))
    far_c = np.where(par_c, np.where(in_c, np.inf, -np.inf), np.maximum(t_c1, t_c2))
    near_c = np.where(par_c, np.where(in_c, -np.inf, np.inf), np.minimum(t_c1, t_c2))
    return np.maximum(near_r, near_c), np.minimum(far_r, far_c)


def _radii_from_boundary(
    rows: np.ndarray,
    cols: np.ndarray,
    pidx: np.ndarray,
    centres: np.ndarray,
    n_particles: int,
    kappa: int,
    phase,
) -> np.ndarray:
    """Exact ``eq:rtwod_measured`` for many particles from their boundary pixels.

    Parameters
    ----------
    rows, cols : (B,) int
        Boundary pixel coordinates.
    pidx : (B,) int
        Particle index (0..n_particles-1) of each boundary pixel.
    centres : (n_particles, 2) float
        Ray origins ``c`` (row, col) in px.
    n_particles, kappa : int
    phase : float or (n_particles,) float
        Angle (rad) of ray 0, for all particles or per particle.

    Returns
    -------
    (n_particles, kappa) float64
        Radii in px; 0 where a ray meets no foreground square.
    """
    out = np.zeros(n_particles * kappa, dtype=np.float64)
    if rows.size == 0:
        return out.reshape(n_particles, kappa)
    ph = np.broadcast_to(np.asarray(phase, dtype=np.float64), (n_particles,))
    per_particle = bool(np.any(ph != ph[0])) if n_particles else False
    steps = _TWO_PI * np.arange(kappa) / kappa
    if per_particle:
        def dirs(p, ray):  # directions of (particle, ray) pairs
            return _directions(ph[p] + steps[ray])
    else:
        d_row_tab, d_col_tab = _directions(ph[0] + steps)

        def dirs(p, ray):
            return d_row_tab[ray], d_col_tab[ray]

    cr = centres[pidx, 0]
    cc = centres[pidx, 1]
    lo_r = rows - 0.5 - cr
    hi_r = rows + 0.5 - cr
    lo_c = cols - 0.5 - cc
    hi_c = cols + 0.5 - cc

    inside = (
        (lo_r <= _INSIDE_TOL) & (hi_r >= -_INSIDE_TOL)
        & (lo_c <= _INSIDE_TOL) & (hi_c >= -_INSIDE_TOL)
    )
    out_idx = np.flatnonzero(~inside)

    # Generic case: c lies outside the square, which then subtends an angle < pi.
    if out_idx.size:
        lr, hr, lc, hc = lo_r[out_idx], hi_r[out_idx], lo_c[out_idx], hi_c[out_idx]
        a0 = np.arctan2(0.5 * (lr + hr), 0.5 * (lc + hc))  # direction of the pixel centre
        corners = np.arctan2(
            np.stack([lr, lr, hr, hr]), np.stack([lc, hc, lc, hc])
        )
        delta = np.mod(corners - a0 + np.pi, _TWO_PI) - np.pi
        p_out = pidx[out_idx]
        lo_ang = a0 + delta.min(axis=0) - _ANGLE_EPS - ph[p_out]
        hi_ang = a0 + delta.max(axis=0) + _ANGLE_EPS - ph[p_out]
        scale = kappa / _TWO_PI
        i_start = np.ceil(lo_ang * scale).astype(np.int64)
        i_stop = np.floor(hi_ang * scale).astype(np.int64)
        counts = np.maximum(i_stop - i_start + 1, 0)
        total = int(counts.sum())
        if total:
            rep = np.repeat(np.arange(out_idx.size), counts)
            first = np.cumsum(counts) - counts
            ray = (i_start[rep] + (np.arange(total) - first[rep])) % kappa
            # The ray is known to meet the square: t_exit = min over axes of the far
            # bound / direction (+inf for an axis the ray is parallel to).
            p_rep = p_out[rep]
            d_r, d_c = dirs(p_rep, ray)
            t_exit = np.full(total, np.inf)
            np.divide(np.where(d_r > 0.0, hr[rep], lr[rep]), d_r, out=t_exit, where=d_r != 0.0)
            t_col = np.full(total, np.inf)
            np.divide(np.where(d_c > 0.0, hc[rep], lc[rep]), d_c, out=t_col, where=d_c != 0.0)
            np.minimum(t_exit, t_col, out=t_exit)
            np.maximum.at(out, p_rep * kappa + ray, t_exit)

    # Degenerate case: c lies in (or on the edge of) the square: test all rays.
    in_idx = np.flatnonzero(inside)
    if in_idx.size:
        rep = np.repeat(in_idx, kappa)
        ray = np.tile(np.arange(kappa), in_idx.size)
        t_enter, t_exit = _slab_exit(
            lo_r[rep], hi_r[rep], lo_c[rep], hi_c[rep], *dirs(pidx[rep], ray)
        )
        ok = (t_enter <= t_exit) & (t_exit >= 0.0)
        np.maximum.at(out, pidx[rep[ok]] * kappa + ray[ok], t_exit[ok])
    return out.reshape(n_particles, kappa)


# ---------------------------------------------------------------------------------------
# public API
# ---------------------------------------------------------------------------------------
def centre_of_mass(mask) -> tuple[float, float]:
    """Centre of mass of a binary mask, the ray origin ``c`` of ``eq:rtwod_measured``.

    Parameters
    ----------
    mask : (H, W) array_like
        Nonzero pixels belong to the particle.

    Returns
    -------
    (row, col) : tuple of float
        Mean of the foreground pixel centres, in px (pixel ``(i, j)`` is centred at
        ``(i, j)``).

    Raises
    ------
    ParameterError
        If the mask is not 2D or has no foreground pixel.
    """
    m = _as_2d(mask, "mask") != 0
    rr, cc = np.nonzero(m)
    if rr.size == 0:
        raise ParameterError("The mask has no foreground pixel: no particle to describe.")
    return float(rr.mean()), float(cc.mean())


def radius_function(mask, *, kappa: int = BASE_KAPPA, centre=None, phase: float = 0.0):
    """Radius function ``r(phi_i)`` of one particle mask (``eq:rtwod_measured``), exactly.

    Parameters
    ----------
    mask : (H, W) array_like
        Nonzero pixels belong to the particle (all of them, connected or not).
    kappa : int, default BASE_KAPPA
        Number of equidistant angles.
    centre : (2,) array_like of float, optional
        Ray origin ``(row, col)`` in px; default the centre of mass (:func:`centre_of_mass`).
    phase : float, default 0
        Angle of the first ray (rad); ``phi_i = phase + 2 pi i / kappa``, measured from
        ``+col`` towards ``+row``.

    Returns
    -------
    (kappa,) float64
        Radii in px: the largest distance from ``centre`` along direction
        ``(sin phi_i, cos phi_i)`` at which the ray is in a (closed) foreground pixel square;
        0 if the ray meets none.
    """
    kappa = _check_kappa(kappa)
    m = _as_2d(mask, "mask") != 0
    if centre is None:
        c = np.array(centre_of_mass(m), dtype=np.float64)
    else:
        c = np.asarray(centre, dtype=np.float64).reshape(-1)
        if c.shape != (2,) or not np.all(np.isfinite(c)):
            raise ParameterError(f"centre must be a finite (row, col) pair, got {centre!r}.")
        if not m.any():
            raise ParameterError("The mask has no foreground pixel: no particle to describe.")
    rows, cols = np.nonzero(_boundary_mask(m.view(np.uint8)))
    pidx = np.zeros(rows.size, dtype=np.int64)
    return _radii_from_boundary(rows, cols, pidx, c[None, :], 1, kappa, float(phase))[0]


@dataclass
class RadialSet:
    """Radius functions of many particles at the base resolution.

    Attributes
    ----------
    ids : (P,) int64
        Particle labels (as in the label image they came from).
    centres_px : (P, 2) float64
        Centres of mass ``(row, col)`` in px of the particle's own image.
    radii_px : (P, K) float64
        ``r(phi_k)`` in px at ``phi_k = 2 pi k / K`` (``K`` usually ``BASE_KAPPA``).
    pixel_size_nm : float or None
        Size of one px in nm (the unit of ``radii_px``); None if unknown.
    source : (P,) int64 or None
        Index of the input set each row came from (set by :meth:`concat`); None for a
        single image.
    """

    ids: np.ndarray
    centres_px: np.ndarray
    radii_px: np.ndarray
    pixel_size_nm: float | None = None
    source: np.ndarray | None = field(default=None)

    def __post_init__(self):
        self.ids = np.asarray(self.ids, dtype=np.int64).reshape(-1)
        self.radii_px = np.asarray(self.radii_px, dtype=np.float64)
        if self.radii_px.ndim != 2:
            raise ParameterError(f"radii_px must be (P, K), got shape {self.radii_px.shape}.")
        p = self.radii_px.shape[0]
        self.centres_px = np.asarray(self.centres_px, dtype=np.float64).reshape(p, 2)
        if self.ids.shape != (p,):
            raise ParameterError(f"ids must have shape ({p},), got {self.ids.shape}.")
        if self.pixel_size_nm is not None:
            self.pixel_size_nm = float(self.pixel_size_nm)
            if not (np.isfinite(self.pixel_size_nm) and self.pixel_size_nm > 0):
                raise ParameterError(
                    f"pixel_size_nm must be positive and finite, got {self.pixel_size_nm!r}."
                )
        if self.source is not None:
            self.source = np.asarray(self.source, dtype=np.int64).reshape(p)

    # -- basic -------------------------------------------------------------------------
    def __len__(self) -> int:
        return self.radii_px.shape[0]

    @property
    def kappa(self) -> int:
        """Base resolution ``K`` (number of stored angles)."""
        return self.radii_px.shape[1]

    # -- resampling --------------------------------------------------------------------
    def sample(self, kappa: int, phase=None) -> np.ndarray:
        """Radius functions at ``kappa`` angles by periodic linear interpolation of the base.

        Parameters
        ----------
        kappa : int
            Number of equidistant output angles.
        phase : float or (P,) array_like of float, optional
            Angle (rad) of output ray 0 per particle; default 0. Output ``i`` is
            ``r(phase + 2 pi i / kappa)``.

        Returns
        -------
        (P, kappa) float64
            Radii in px. Exact base entries (no interpolation) at phase 0 when
            ``K % kappa == 0``.
        """
        return self._sample_rows(np.arange(len(self)), kappa, phase)

    def _sample_rows(self, rows: np.ndarray, kappa: int, phase) -> np.ndarray:
        kappa = _check_kappa(kappa)
        big_k = self.kappa
        n = rows.size
        if phase is None:
            ph = np.zeros((n, 1))
        else:
            ph = np.asarray(phase, dtype=np.float64)
            if ph.ndim == 0:
                ph = np.full((n, 1), float(ph))
            elif ph.shape == (n,):
                ph = ph[:, None]
            else:
                raise ParameterError(
                    f"phase must be a scalar or have shape ({n},), got {ph.shape}."
                )
        # Position in base-index units; the integer part i*K/kappa is exact when
        # kappa divides K, so phase 0 reproduces base entries exactly.
        u = ph * (big_k / _TWO_PI) + (np.arange(kappa, dtype=np.float64) * big_k) / kappa
        u = np.mod(u, big_k)
        i0 = np.floor(u)
        w = u - i0
        i0 = i0.astype(np.int64) % big_k
        i1 = (i0 + 1) % big_k
        # flat gather: no copy of the drawn rows' K base radii (the fit draws 512 per step)
        flat = self.radii_px.reshape(-1)
        offset = rows[:, None] * big_k
        v0 = flat[offset + i0]
        v1 = flat[offset + i1]
        return v0 + w * (v1 - v0)

    def random_batch(self, n: int, kappa: int, rng, *, return_draws: bool = False):
        """Draw ``n`` uniformly rotated radius functions (paper Sec. 2.3.4), vectorised.

        Particles are drawn uniformly with replacement; each draw is rotated by an angle
        ``alpha ~ U[0, 2 pi)``, i.e. ``r_alpha(phi) = r(phi - alpha)``, and then discretised
        at ``phi_i = 2 pi i / kappa`` (``sample`` with phase ``-alpha``).

        Parameters
        ----------
        n : int
            Batch size.
        kappa : int
            Number of angles.
        rng : numpy.random.Generator or int
            Source of randomness (an int is used as a seed). Draws ``n`` particle indices,
            then ``n`` angles.
        return_draws : bool, default False
            Also return the drawn row indices and rotation angles.

        Returns
        -------
        radii : (n, kappa) float64
            Rotated radius functions in px.
        rows, alpha : (n,) int64, (n,) float64
            Only with ``return_draws``: row indices into this set, rotation angles (rad).
        """
        if len(self) == 0:
            raise ParameterError("Cannot draw from an empty RadialSet.")
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 0:
            raise ParameterError(f"n must be a non-negative integer, got {n!r}.")
        gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
        rows = gen.integers(0, len(self), size=int(n))
        alpha = gen.uniform(0.0, _TWO_PI, size=int(n))
        radii = self._sample_rows(rows, kappa, -alpha)
        if return_draws:
            return radii, rows, alpha
        return radii

    # -- units and combination ---------------------------------------------------------
    def to_nm(self) -> np.ndarray:
        """Radii in nm, ``(P, K)`` float64 (``radii_px * pixel_size_nm``)."""
        if self.pixel_size_nm is None:
            raise ParameterError(
                "This RadialSet has no pixel_size_nm; set it to convert radii to nm."
            )
        return self.radii_px * self.pixel_size_nm

    @classmethod
    def concat(cls, sets, reference_pixel_size_nm: float) -> "RadialSet":
        """Combine sets from images of different pixel sizes into one reference unit.

        Radii are rescaled to px of size ``reference_pixel_size_nm`` (READING item 1: the
        hull fit needs one unit), ``r_ref = r_px * pixel_size_nm / reference_pixel_size_nm``.
        Centres stay in each image's own px (they are positions in that image); ``source``
        tells which input set each row came from.

        Parameters
        ----------
        sets : sequence of RadialSet
            All with a ``pixel_size_nm`` and the same base resolution ``K``.
        reference_pixel_size_nm : float
            The px size of the result (nm).

        Returns
        -------
        RadialSet
        """
        sets = list(sets)
        ref = float(reference_pixel_size_nm)
        if not (np.isfinite(ref) and ref > 0):
            raise ParameterError(
                f"reference_pixel_size_nm must be positive and finite, got {ref!r}."
            )
        if not sets:
            return cls(np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros((0, BASE_KAPPA)),
                       ref, np.zeros(0, np.int64))
        ks = {s.kappa for s in sets}
        if len(ks) != 1:
            raise ParameterError(
                f"All sets must share one base resolution, got {sorted(ks)}; resample with "
                "RadialSet.sample first."
            )
        for k, s in enumerate(sets):
            if s.pixel_size_nm is None:
                raise ParameterError(f"Set {k} has no pixel_size_nm; cannot convert its unit.")
        return cls(
            ids=np.concatenate([s.ids for s in sets]),
            centres_px=np.concatenate([s.centres_px for s in sets]),
            radii_px=np.concatenate([s.radii_px * (s.pixel_size_nm / ref) for s in sets]),
            pixel_size_nm=ref,
            source=np.concatenate(
                [np.full(len(s), k, dtype=np.int64) for k, s in enumerate(sets)]
            ),
        )

    def select(self, ids) -> "RadialSet":
        """Rows with the given particle ids, in the order given.

        Raises ParameterError for an unknown id, or if this set's ids are not unique
        (e.g. after :meth:`concat`; then index ``source`` and ``ids`` yourself).
        """
        want = np.asarray(ids, dtype=np.int64).reshape(-1)
        order = np.argsort(self.ids, kind="stable")
        sorted_ids = self.ids[order]
        if sorted_ids.size > 1 and np.any(sorted_ids[1:] == sorted_ids[:-1]):
            raise ParameterError("ids of this RadialSet are not unique; select by position.")
        pos = np.searchsorted(sorted_ids, want)
        found = pos < sorted_ids.size
        found[found] = sorted_ids[pos[found]] == want[found]
        if not np.all(found):
            raise ParameterError(f"Unknown particle ids: {want[~found].tolist()}.")
        rows = order[pos]
        return RadialSet(
            ids=self.ids[rows],
            centres_px=self.centres_px[rows],
            radii_px=self.radii_px[rows],
            pixel_size_nm=self.pixel_size_nm,
            source=None if self.source is None else self.source[rows],
        )

    # -- persistence -------------------------------------------------------------------
    def save(self, path) -> None:
        """Write to an ``.npz`` file (``numpy.savez_compressed``)."""
        np.savez_compressed(
            Path(path),
            ids=self.ids,
            centres_px=self.centres_px,
            radii_px=self.radii_px,
            pixel_size_nm=np.float64(np.nan if self.pixel_size_nm is None else self.pixel_size_nm),
            source=np.zeros(0, np.int64) if self.source is None else self.source,
            has_source=np.bool_(self.source is not None),
        )

    @classmethod
    def load(cls, path) -> "RadialSet":
        """Read a file written by :meth:`save`."""
        with np.load(Path(path), allow_pickle=False) as z:
            ps = float(z["pixel_size_nm"])
            return cls(
                ids=z["ids"],
                centres_px=z["centres_px"],
                radii_px=z["radii_px"],
                pixel_size_nm=None if np.isnan(ps) else ps,
                source=z["source"] if bool(z["has_source"]) else None,
            )


def _label_radii(labels, ids, kappa, phase):
    """Shared body of :func:`radius_functions` and :func:`radius_functions_at`."""
    kappa = _check_kappa(kappa)
    lab = _as_2d(labels, "labels")
    if lab.dtype == bool:
        lab = lab.view(np.uint8)
    elif not np.issubdtype(lab.dtype, np.integer):
        raise ParameterError(f"labels must be an integer or boolean image, got {lab.dtype}.")
    width = lab.shape[1]
    flat = lab.ravel()
    fg = np.flatnonzero(flat)
    fg_lab = flat[fg].astype(np.int64)

    if ids is None:
        id_arr = np.unique(fg_lab)
    else:
        id_arr = np.asarray(ids, dtype=np.int64).reshape(-1)
        if np.any(id_arr == 0):
            raise ParameterError("Label 0 is background and cannot be described.")
        if np.unique(id_arr).size != id_arr.size:
            raise ParameterError("ids must not repeat.")
    n = id_arr.size
    order = np.argsort(id_arr, kind="stable")
    sorted_ids = id_arr[order]

    def _to_index(lbl: np.ndarray) -> np.ndarray:
        """Particle index of each label, -1 if not requested."""
        if n == 0:
            return np.full(lbl.shape, -1, np.int64)
        pos = np.minimum(np.searchsorted(sorted_ids, lbl), n - 1)
        return np.where(sorted_ids[pos] == lbl, order[pos], -1)

    p_fg = _to_index(fg_lab)
    keep = p_fg >= 0
    p_fg = p_fg[keep]
    fg = fg[keep]
    counts = np.bincount(p_fg, minlength=n).astype(np.float64)
    if np.any(counts == 0):
        missing = id_arr[counts == 0].tolist()
        raise ParameterError(f"Labels not present in the image: {missing}.")
    rows_fg, cols_fg = np.divmod(fg, width)
    centres = np.empty((n, 2))
    centres[:, 0] = np.bincount(p_fg, weights=rows_fg, minlength=n) / counts
    centres[:, 1] = np.bincount(p_fg, weights=cols_fg, minlength=n) / counts

    b = np.flatnonzero(_boundary_mask(lab))
    p_b = _to_index(flat[b].astype(np.int64))
    sel = p_b >= 0
    b_rows, b_cols = np.divmod(b[sel], width)
    if phase is not None:
        phase = np.asarray(phase, dtype=np.float64)
        if phase.ndim and phase.shape != (n,):
            raise ParameterError(f"phase must be a scalar or have shape ({n},), got {phase.shape}.")
        if not np.all(np.isfinite(phase)):
            raise ParameterError("phase must be finite.")
    radii = _radii_from_boundary(
        b_rows.astype(np.float64), b_cols.astype(np.float64), p_b[sel], centres, n, kappa,
        0.0 if phase is None else phase,
    )
    return id_arr, centres, radii


def radius_functions(labels, ids=None, *, kappa: int = BASE_KAPPA,
                     pixel_size_nm: float | None = None) -> RadialSet:
    """Radius functions (``eq:rtwod_measured``) of many particles of a label image at once.

    Each label is one particle; pixels of other labels are background for it. Work is a few
    whole-image array passes plus, per particle, ``O(#boundary pixels x kappa / perimeter)``
    exact ray-square exits (see the module docstring); there is no Python loop over
    particles or pixels.

    Parameters
    ----------
    labels : (H, W) int array_like
        Label image, 0 = background. A boolean mask is one particle with id 1.
    ids : sequence of int, optional
        Labels to describe (in this order); default all nonzero labels, ascending.
    kappa : int, default BASE_KAPPA
        Number of angles ``phi_k = 2 pi k / kappa`` stored.
    pixel_size_nm : float, optional
        Stored on the result.

    Returns
    -------
    RadialSet
        ``radii_px`` (P, kappa) in px, ``centres_px`` the centres of mass (row, col).
    """
    id_arr, centres, radii = _label_radii(labels, ids, kappa, None)
    return RadialSet(ids=id_arr, centres_px=centres, radii_px=radii, pixel_size_nm=pixel_size_nm)


def radius_functions_at(labels, phase, ids=None, *, kappa: int = 16) -> np.ndarray:
    """Exact radius functions of many particles at per-particle rotated angles.

    The literal reading of "rotate, then discretise" (paper Sec. 2.3.4): ``eq:rtwod_measured``
    evaluated exactly at ``phi_i = phase_p + 2 pi i / kappa`` for each particle ``p``,
    without the base-resolution interpolation of :meth:`RadialSet.sample`. A uniformly
    rotated radius function ``r(phi - alpha)`` is obtained with ``phase = -alpha``. Used to
    measure the interpolation of :meth:`RadialSet.random_batch` against the literal version
    (``docs/radial.md``).

    Parameters
    ----------
    labels : (H, W) int array_like
        Label image, 0 = background.
    phase : float or (P,) array_like of float
        Angle (rad) of ray 0, for all particles or per particle (in the order of ``ids``).
    ids : sequence of int, optional
        Labels to describe; default all nonzero labels, ascending.
    kappa : int, default 16
        Number of angles.

    Returns
    -------
    (P, kappa) float64
        Radii in px.
    """
    return _label_radii(labels, ids, kappa, phase)[2]
