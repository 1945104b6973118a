"""High-resolution outline analysis (paper §2.4, ``sec:sphere_packing_fitting``).

From a boolean particle mask of a high-resolution TEM image this module builds

1. the outline ``O = (o_1, ..., o_k)``: the closed sequence of outline pixels
   (:func:`trace_outline`),
2. the convex/concave label ``l(o_i) = sign(o_i^+ x o_i^-)`` with offsets of 10
   pixels (:func:`curvature_labels`),
3. the inclusion-maximum sequences of convex pixels (:func:`convex_runs`),
4. a geometric least-squares circle per sequence (:func:`fit_circle`) and the
   run-length-weighted mean radius ``r_sphere`` (:func:`sphere_radius`),
5. the outline roughness ``gamma_O`` (``ew:roughness``, :func:`roughness`),

and bundles them in :func:`analyse_outline` / :class:`OutlineAnalysis`.
Everything is computed in pixels of the input mask; ``r_sphere_nm`` is
``r_sphere_px * pixel_size_nm``. ``gamma_O`` is dimensionless.

Choices where the paper is silent (see ``docs/outline.md`` for the full
reasoning and measurements):

* **Tracing.** Moore-neighbour boundary following (8-connected steps) of the
  largest 8-connected component (holes ignored), stopped by Jacob's
  criterion (a state ``(pixel, backtrack direction)`` seen twice). Every pixel
  it visits is a particle pixel with a 4-neighbour outside (the backtrack pixel
  is a 4-neighbour of the pixel entered), consecutive pixels are at max-norm
  distance 1, and it stays on the pixel lattice (``find_contours`` would give
  sub-pixel crack points that must be mapped back to pixels, with duplicates
  and gaps). The per-pixel 8-neighbour configuration is computed vectorised
  and the walk is a table lookup per step. A one-pixel-wide neck or spur is
  walked twice (its pixels occur twice in ``O``), as any 8-boundary follower
  does.
* **Traversal direction.** The outline is traversed in the direction of
  increasing ``phi`` of ``docs/design.md`` (from ``+col`` towards ``+row``),
  which is clockwise on screen (row axis pointing down). With points as
  ``(row, col)`` and ``a x b = a_row b_col - a_col b_row`` this makes
  ``o^+ x o^-`` positive on convex stretches, i.e. label ``+1`` = convex as the
  paper requires (READING.md item 10). The outline starts at the first
  particle pixel in raster order.
* **Indexing.** Cyclic by default (the outline is closed); ``cyclic=False``
  gives the paper's clamped reading (``o_i = o_1`` for ``i < 1``,
  ``o_i = o_k`` for ``i > k``; ``l(o_0) = l(o_{k+1}) != 1``; the sum of
  ``ew:roughness`` over ``i = 1..k-1`` with ``nu(i) <= k``).
* **Run weight.** ``#I = m`` as printed: a sequence ``(o_l, ..., o_{l+m})``
  of ``m + 1`` pixels has weight ``m`` (the number of steps it spans).
* **Minimum run length.** Runs with fewer than ``min_run_length`` pixels
  (default :data:`DEFAULT_MIN_RUN_LENGTH_PX` = 10, the label offset) are not
  fitted. The relative curvature error of a circle fitted to ``L`` unit-spaced
  points with staircase noise ``sigma ~ 0.3 px`` is about
  ``27 sigma r / L^2.5``: for ``r ~ 16 px`` (paper: 1.6 nm at 0.102 nm/px) it
  exceeds 100% below ``L ~ 7`` and 40% below ``L = 10``.
* **Flat facets** (``max_run_radius='feret'``). Every sphere of the packing
  lies inside the particle, so the disc it projects to lies inside the
  silhouette and its radius is at most the silhouette's maximum Feret radius
  (:func:`feret_radius_px`). A run whose fitted circle is larger is a nearly
  straight stretch (on noisy outlines, mostly pixel noise; radii of thousands
  of pixels), not a sphere: it is left out of the weighted mean and reported
  with the reason ``'facet'`` (short and collinear runs are reported too). On
  clean union-of-balls silhouettes it rarely acts: 0 of 196 fitted runs of 20
  silhouettes of 2.5 nm balls, 1 of 204 for 1.6 nm balls (a 315 px circle on
  a particle of Feret radius 60 px, which alone had pulled that particle's
  ``r_sphere`` from 1.22 to 1.95 ball radii). ``None`` restores the formula
  without exclusion. No run left raises :class:`NoSphereRunError`.
* **h.** ``h = r_sphere`` in pixels, as the paper says; any ``h_px`` can be
  given. In the cyclic reading an ``h`` no pixel pair reaches
  (above :func:`max_roughness_h_px`) is clipped to that bound by
  :func:`analyse_outline` and reported (``h_clipped``); :func:`roughness`
  itself still rejects it.
* **Splitting runs** (``split_rms_px``, off by default: not in the paper).
  Shallow cusps between two spheres do not turn the offset-10 labels
  concave, so one run can span two arcs and read large. With
  ``split_rms_px`` a run whose circle fits with an RMS residual above it is
  split at its interior pixel deepest inside the fitted circle. It removes
  most of the bias on clean silhouettes but lowers ``r_sphere`` on noisy
  segmented outlines, so it stays an option (numbers in ``docs/outline.md``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage
from scipy.spatial import ConvexHull, QhullError

from stereotwin.errors import ImageError, ParameterError

__all__ = [
    "DEFAULT_MIN_RUN_LENGTH_PX",
    "EXCLUSION_REASONS",
    "NoSphereRunError",
    "OutlineAnalysis",
    "PAPER_RUN_OPTIONS",
    "RunFits",
    "analyse_outline",
    "convex_runs",
    "curvature_labels",
    "feret_radius_px",
    "fit_circle",
    "fit_convex_runs",
    "max_roughness_h_px",
    "roughness",
    "roughness_terms",
    "sphere_radius",
    "trace_outline",
]

#: Shortest convex run (in pixels, ``m + 1``) that :func:`sphere_radius` fits.
DEFAULT_MIN_RUN_LENGTH_PX = 10

# The 8 neighbour offsets (d_row, d_col) in order of increasing phi (from +col
# towards +row, docs/design.md): index 0 = +col, 2 = +row, 4 = -col, 6 = -row.
_DIRS = np.array(
    [(0, 1), (1, 1), (1, 0), (1, -1), (0, -1), (-1, -1), (-1, 0), (-1, 1)],
    dtype=np.int64,
)
_DIR_INDEX = {(int(r), int(c)): i for i, (r, c) in enumerate(_DIRS)}


def _build_moore_table() -> tuple[list[int], list[int]]:
    """Transition table of the Moore walk for every neighbour configuration.

    For ``code`` (bit ``d`` set when the neighbour in direction ``d`` is a
    particle pixel) and backtrack direction ``b`` (a background neighbour),
    the ring is swept ``b+1, b+2, ...``; the first particle neighbour ``d`` is
    the next pixel, and the last background neighbour swept (``d-1``), seen
    from the next pixel, is the new backtrack direction. Sweeping with
    increasing index keeps the background at ``phi - 90 deg`` of the motion,
    i.e. the walk runs in the direction of increasing phi.

    Returns flat lists ``step[code * 8 + b]`` and ``back[code * 8 + b]``;
    ``step`` is -1 for an isolated pixel.
    """
    step = [-1] * (256 * 8)
    back = [-1] * (256 * 8)
    for code in range(256):
        for b in range(8):
            for s in range(1, 8):
                d = (b + s) % 8
                if code >> d & 1:
                    q = _DIRS[(d - 1) % 8] - _DIRS[d]
                    step[code * 8 + b] = d
                    back[code * 8 + b] = _DIR_INDEX[(int(q[0]), int(q[1]))]
                    break
    return step, back


_STEP, _BACK = _build_moore_table()


def _largest_component(mask: np.ndarray) -> np.ndarray:
    """Largest 8-connected component of ``mask`` (holes left as they are).

    Holes need no filling: the outer Moore walk only ever sweeps background
    pixels that form a 4-connected chain from the exterior backtrack pixel
    (consecutive ring positions are 4-neighbours), so hole pixels are never
    seen, and the traced outline equals that of the filled component.
    """
    lab, n = ndimage.label(mask, structure=np.ones((3, 3), dtype=bool))
    if n == 0:
        raise ImageError("the mask holds no particle pixel; nothing to trace")
    if n > 1:
        sizes = np.bincount(lab.ravel())
        sizes[0] = 0
        comp = lab == int(np.argmax(sizes))
    else:
        comp = lab > 0
    return comp


def trace_outline(mask: np.ndarray) -> np.ndarray:
    """Ordered closed outline of the largest particle in a mask.

    Moore-neighbour tracing with Jacob's stopping criterion of the largest
    8-connected component (holes ignored: never reached by the outer walk), in the direction of increasing
    ``phi`` (clockwise on screen), so that :func:`curvature_labels` gives
    ``+1`` on convex stretches.

    Parameters
    ----------
    mask : (H, W) array_like of bool
        Particle mask; nonzero = particle.

    Returns
    -------
    outline : (k, 2) ndarray of int64
        Outline pixels ``(row, col)`` in pixel units of ``mask``. Every pixel
        belongs to the particle and has a 4-neighbour outside it; consecutive
        pixels (cyclically, ``outline[-1]`` to ``outline[0]``) are at max-norm
        distance 1; the first pixel is not repeated at the end and is the first
        particle pixel in raster order. Pixels of one-pixel-wide necks occur
        twice. A single-pixel particle gives ``k = 1``.

    Raises
    ------
    ImageError
        If the mask is not 2D or holds no particle pixel.
    """
    m = np.asarray(mask)
    if m.ndim != 2:
        raise ImageError(f"the mask must be a 2D array, got shape {m.shape}")
    comp = _largest_component(m != 0)
    rows = np.flatnonzero(comp.any(axis=1))
    cols = np.flatnonzero(comp.any(axis=0))
    r0, c0 = rows[0], cols[0]
    # Crop to the bounding box with a one-pixel background frame.
    sub = np.pad(comp[r0 : rows[-1] + 1, c0 : cols[-1] + 1], 1)
    H, W = sub.shape
    # Vectorised neighbour configuration of every pixel (bit d: neighbour d).
    pad = np.pad(sub, 1)
    code = np.zeros((H, W), dtype=np.uint8)
    for d, (dr, dc) in enumerate(_DIRS):
        code |= pad[1 + dr : 1 + dr + H, 1 + dc : 1 + dc + W].astype(np.uint8) << d
    codes = code.tobytes()
    offs = [int(dr) * W + int(dc) for dr, dc in _DIRS]

    start = int(np.flatnonzero(sub.ravel())[0])  # first pixel in raster order
    # Its left neighbour (direction 4) is background: the initial backtrack.
    d = _STEP[codes[start] * 8 + 4]
    if d < 0:
        return np.array([[start // W - 1 + r0, start % W - 1 + c0]], dtype=np.int64)
    # Walk from the first arrival state (p1, b1) until it recurs (Jacob's
    # criterion on arrival states: the Moore walk is a permutation of them).
    pos = start + offs[d]
    b = _BACK[codes[start] * 8 + 4]
    first = (pos, b)
    path = [pos]
    limit = 4 * int(sub.sum()) + 8
    step, back = _STEP, _BACK
    while True:
        t = codes[pos] * 8 + b
        d = step[t]
        b = back[t]
        pos += offs[d]
        if pos == first[0] and b == first[1]:
            break
        path.append(pos)
        if len(path) > limit:  # pragma: no cover - guards a logic error
            raise RuntimeError("outline tracing did not close")
    lin = np.asarray(path, dtype=np.int64)
    # Begin at the raster-first pixel: rotate its last occurrence (the pixel
    # the walk arrives from before p1) to the front.
    where = np.flatnonzero(lin == start)
    if where.size:
        lin = np.roll(lin, -int(where[-1]))
    out = np.empty((lin.size, 2), dtype=np.int64)
    out[:, 0] = lin // W - 1 + r0
    out[:, 1] = lin % W - 1 + c0
    return out


def _as_outline(outline) -> np.ndarray:
    o = np.asarray(outline)
    if o.ndim != 2 or o.shape[1] != 2 or o.shape[0] < 1:
        raise ParameterError(f"outline must have shape (k, 2) with k >= 1, got {o.shape}")
    return o


def curvature_labels(outline, offset: int = 10, *, cyclic: bool = True) -> np.ndarray:
    """Convex/concave label of every outline pixel (§2.4).

    ``l(o_i) = sign(o_i^+ x o_i^-)`` with ``o_i^- = o_i - o_{i-offset}`` and
    ``o_i^+ = o_{i+offset} - o_i``; ``a x b = a_row b_col - a_col b_row``.
    With the traversal of :func:`trace_outline` ``+1`` means convex and
    ``-1`` concave; ``0`` marks collinear windows (e.g. straight staircases).

    Parameters
    ----------
    outline : (k, 2) array_like
        Outline points ``(row, col)`` in pixels, ordered as by
        :func:`trace_outline`.
    offset : int, default 10
        Index offset (the paper's 10 pixels).
    cyclic : bool, default True
        Cyclic indexing (closed outline, READING.md item 10). ``False`` gives
        the paper's clamped reading ``o_i = o_1`` for ``i < 1`` and
        ``o_i = o_k`` for ``i > k``.

    Returns
    -------
    labels : (k,) ndarray of int8
        Values in ``{-1, 0, 1}``.
    """
    o = _as_outline(outline).astype(np.float64)
    if int(offset) != offset or offset < 1:
        raise ParameterError(f"offset must be a positive integer, got {offset!r}")
    offset = int(offset)
    k = o.shape[0]
    i = np.arange(k)
    if cyclic:
        prev, nxt = (i - offset) % k, (i + offset) % k
    else:
        prev, nxt = np.clip(i - offset, 0, k - 1), np.clip(i + offset, 0, k - 1)
    om = o - o[prev]
    op = o[nxt] - o
    cross = op[:, 0] * om[:, 1] - op[:, 1] * om[:, 0]
    return np.sign(cross).astype(np.int8)


def convex_runs(labels, *, cyclic: bool = True) -> list[tuple[int, int]]:
    """Maximal runs of label 1: the inclusion-maximum sequences (§2.4).

    Parameters
    ----------
    labels : (k,) array_like of int
        Labels from :func:`curvature_labels`.
    cyclic : bool, default True
        A run through the end and the start of a closed outline is one run
        (counted once, starting at its first index before the end). ``False``
        gives the paper's reading with ``l(o_0) = l(o_{k+1}) != 1``.

    Returns
    -------
    runs : list of (start, length)
        0-based start index and number of pixels (``m + 1``) of each run,
        ordered by start. The run covers indices ``(start + j) % k`` for
        ``j < length``. An all-convex outline gives ``[(0, k)]``.
    """
    lab = np.asarray(labels).ravel() == 1
    k = lab.size
    if k == 0:
        return []
    if lab.all():
        return [(0, k)]
    x = np.concatenate(([False], lab, [False])).astype(np.int8)
    dx = np.diff(x)
    starts = np.flatnonzero(dx == 1)
    ends = np.flatnonzero(dx == -1)  # exclusive
    runs = [(int(s), int(e - s)) for s, e in zip(starts, ends)]
    if cyclic and len(runs) > 1 and lab[0] and lab[-1]:
        s0, l0 = runs.pop(0)
        s1, l1 = runs.pop(-1)
        runs.append((s1, l1 + l0))
    return runs


def _run_indices(start: int, length: int, k: int) -> np.ndarray:
    return (start + np.arange(length)) % k


def fit_circle(points) -> tuple[np.ndarray, float]:
    """Geometric least-squares circle through points (§2.4).

    ``(c, r) = argmin sum_i (|o_i - c| - r)^2``, solved by Levenberg-Marquardt
    started from the algebraic (Kasa) fit, on points centred and scaled to
    unit spread for conditioning. Robust on short arcs, where the algebraic
    fit alone is biased towards small radii.

    Parameters
    ----------
    points : (N, 2) array_like
        Points ``(row, col)``, any unit (the result is in the same unit).

    Returns
    -------
    centre : (2,) ndarray of float64
        Circle centre ``(row, col)``.
    radius : float
        Circle radius, ``>= 0``.

    Raises
    ------
    ParameterError
        Fewer than 3 points, non-finite points, or all points (nearly)
        collinear, where no finite circle is defined.
    """
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2:
        raise ParameterError(f"points must have shape (N, 2), got {p.shape}")
    if p.shape[0] < 3:
        raise ParameterError(f"a circle fit needs at least 3 points, got {p.shape[0]}")
    if not np.isfinite(p).all():
        raise ParameterError("points must be finite")
    mean = p.mean(axis=0)
    q = p - mean
    sv = np.linalg.svd(q, compute_uv=False)
    if sv[0] == 0 or sv[1] <= 1e-9 * sv[0]:
        raise ParameterError("the points are collinear: no circle fits them")
    scale = sv[0] / np.sqrt(p.shape[0])
    q = q / scale
    # Algebraic (Kasa) fit: x^2 + y^2 = 2 a x + 2 b y + e, r^2 = e + a^2 + b^2.
    A = np.column_stack((2 * q, np.ones(len(q))))
    z = (q**2).sum(axis=1)
    sol, *_ = np.linalg.lstsq(A, z, rcond=None)
    c = sol[:2]
    r = float(np.sqrt(max(sol[2] + c @ c, 0.0)))
    if not np.isfinite(r) or r == 0:
        r = float(np.linalg.norm(q - c, axis=1).mean())

    def cost(c, r):
        d = np.linalg.norm(q - c, axis=1)
        return d, float(((d - r) ** 2).sum())

    d, f = cost(c, r)
    lam = 1e-3
    for _ in range(200):
        dd = np.where(d > 0, d, 1.0)
        u = (q - c) / dd[:, None]
        J = np.column_stack((-u, -np.ones(len(q))))  # d(res)/d(c, r)
        res = d - r
        JtJ = J.T @ J
        g = J.T @ res
        improved = False
        for _ in range(30):
            delta = np.linalg.solve(JtJ + lam * np.diag(np.diag(JtJ) + 1e-12), -g)
            c_new, r_new = c + delta[:2], r + delta[2]
            d_new, f_new = cost(c_new, r_new)
            if f_new <= f:
                improved = True
                break
            lam *= 10.0
        if not improved:
            break
        step = float(np.abs(delta).max())
        c, r, d, f_old, f = c_new, r_new, d_new, f, f_new
        lam = max(lam / 10.0, 1e-12)
        if step < 1e-12 * (1 + abs(r)) or f_old - f <= 1e-15 * max(f_old, 1e-300):
            break
    if r < 0:  # a circle with negative radius is the same circle mirrored
        r = -r
    return c * scale + mean, float(r * scale)


class NoSphereRunError(ParameterError):
    """No convex run of the outline yields a sphere radius.

    Every inclusion-maximum sequence was shorter than ``min_run_length``,
    collinear, or a flat facet (fitted radius above the particle's own size).
    """

    code = "no_sphere_run"


#: Reasons a convex run can be left out of the weighted mean of ``r_sphere``.
EXCLUSION_REASONS = ("short", "collinear", "facet")

#: The runs of the paper's ``r_sphere`` as printed (sec:sphere_packing_fitting), for
#: :func:`fit_convex_runs` / :func:`sphere_radius`: clamped ends (``o_i = o_1`` for
#: ``i < 1``, ``l(o_0) = l(o_{k+1}) != 1``), no facet bound, and every run that defines a
#: circle (3 pixels; the paper sets no minimum, a 2-pixel run fits no circle). With the
#: weights ``#I = m`` this is the literal estimator; the defaults of this module differ
#: (cyclic, facet bound, 10 px minimum; docs/outline.md).
PAPER_RUN_OPTIONS = {"cyclic": False, "max_run_radius": None, "min_run_length": 3}


def _hull_vertices(o: np.ndarray) -> np.ndarray:
    """Points of ``o`` that are vertices of its convex hull (all points if degenerate)."""
    u = np.unique(o, axis=0)
    if len(u) < 4:
        return u
    try:
        return u[ConvexHull(u).vertices]
    except QhullError:  # collinear points: the two extremes along the line suffice
        d = u - u.mean(axis=0)
        t = d @ np.linalg.svd(d, full_matrices=False)[2][0]
        return u[[int(np.argmin(t)), int(np.argmax(t))]]


def feret_radius_px(outline) -> float:
    """Maximum Feret radius of the outline's pixel set, pixels.

    Half the maximum Feret diameter of the union of the outline's unit pixel
    squares, measured along the direction of the farthest pair of pixel
    centres: ``(max_ij |o_i - o_j| + 1) / 2``. A disc contained in the
    particle has a radius of at most this value.

    Parameters
    ----------
    outline : (k, 2) array_like
        Outline ``(row, col)`` in pixels.

    Returns
    -------
    float
        Radius in pixels (``0.5`` for a single pixel).
    """
    v = _hull_vertices(_as_outline(outline).astype(np.float64))
    d = np.linalg.norm(v[:, None, :] - v[None, :, :], axis=2)
    return float((d.max() + 1.0) / 2.0)


def max_roughness_h_px(outline) -> float:
    """Largest ``h_px`` the cyclic ``ew:roughness`` admits on this outline.

    ``min_i max_j |o_i - o_j|``: for larger ``h`` some pixel has no other
    pixel at distance ``>= h`` and ``nu(i)`` of the cyclic reading does not
    exist. It is at least half the largest pixel-centre distance, so any
    ``h <= feret_radius_px(outline) - 0.5`` is admissible.

    Parameters
    ----------
    outline : (k, 2) array_like
        Outline ``(row, col)`` in pixels.

    Returns
    -------
    float
        Bound in pixels (``0`` for a single pixel).
    """
    o = _as_outline(outline).astype(np.float64)
    v = _hull_vertices(o)  # the farthest point from any o_i is a hull vertex
    far = np.zeros(len(o))
    for a in range(0, len(o), 4096):
        far[a : a + 4096] = np.linalg.norm(o[a : a + 4096, None, :] - v[None], axis=2).max(axis=1)
    return float(far.min())


def _resolve_max_radius(o: np.ndarray, max_run_radius) -> float:
    if max_run_radius is None:
        return float("inf")
    if isinstance(max_run_radius, str):
        if max_run_radius == "feret":
            return feret_radius_px(o)
        raise ParameterError(
            f"max_run_radius must be 'feret', a number of pixels or None, "
            f"got {max_run_radius!r}"
        )
    v = float(max_run_radius)
    if not np.isfinite(v) or v <= 0:
        raise ParameterError(f"max_run_radius must be a positive number of pixels, got {max_run_radius!r}")
    return v


def _circle_rms(points: np.ndarray) -> tuple[float, float, np.ndarray]:
    c, r = fit_circle(points)
    e = np.linalg.norm(points - c, axis=1) - r
    return r, float(np.sqrt(np.mean(e**2))), e


@dataclass
class RunFits:
    """Convex runs of one outline: what entered the weighted mean and what did not.

    Attributes
    ----------
    runs : list of (start, length)
        Runs (or, with splitting, pieces of runs) in the weighted mean.
        ``start`` indexes the outline, ``length`` counts pixels; pieces of one
        run share their split pixel.
    radii_px : (len(runs),) ndarray of float64
        Fitted circle radius of each, pixels.
    rms_px : (len(runs),) ndarray of float64
        Root-mean-square geometric residual of each fit, pixels.
    excluded_runs : list of (start, length)
        Runs left out of the mean.
    excluded_reasons : list of str
        One of :data:`EXCLUSION_REASONS` per excluded run: ``'short'`` (fewer
        than ``min_run_length`` pixels), ``'collinear'`` (no finite circle),
        ``'facet'`` (fitted radius above ``max_run_radius_px``).
    excluded_radii_px : (len(excluded_runs),) ndarray of float64
        Fitted radius (NaN where no circle was fitted).
    max_run_radius_px : float
        Largest radius accepted as a sphere (``inf``: no bound).
    n_split : int
        Number of splits made (0 without ``split_rms_px``).
    """

    runs: list
    radii_px: np.ndarray
    rms_px: np.ndarray
    excluded_runs: list
    excluded_reasons: list
    excluded_radii_px: np.ndarray
    max_run_radius_px: float
    n_split: int

    @property
    def weights(self) -> np.ndarray:
        """``#I = m`` (pixels minus one) of each run in the mean."""
        return np.array([length - 1 for _, length in self.runs], dtype=np.float64)

    @property
    def n_excluded(self) -> dict:
        """Number of excluded runs by reason."""
        return {why: self.excluded_reasons.count(why) for why in EXCLUSION_REASONS}

    def mean_radius_px(self) -> float:
        """Weighted mean radius ``r_sphere`` (§2.4), pixels.

        Raises
        ------
        NoSphereRunError
            If no run is left.
        """
        if not self.runs:
            n = self.n_excluded
            raise NoSphereRunError(
                "no convex run of the outline gives a sphere radius: of "
                f"{len(self.excluded_runs)} convex runs, "
                f"{n['short']} shorter than the minimum run length, {n['collinear']} collinear, "
                f"{n['facet']} flat facets (fitted radius above {self.max_run_radius_px:.4g} px, "
                "the particle's own size); use a finer or less noisy image, a smaller "
                "min_run_length, or max_run_radius=None"
            )
        w = self.weights
        return float((self.radii_px * w).sum() / w.sum())


def fit_convex_runs(
    outline,
    offset: int = 10,
    *,
    min_run_length: int = DEFAULT_MIN_RUN_LENGTH_PX,
    cyclic: bool = True,
    max_run_radius="feret",
    split_rms_px: float | None = None,
) -> RunFits:
    """Fit a circle to every inclusion-maximum sequence and sort out the unusable ones (§2.4).

    Parameters
    ----------
    outline : (k, 2) array_like
        Outline ``(row, col)`` in pixels, as from :func:`trace_outline`.
    offset : int, default 10
        Label offset of :func:`curvature_labels`.
    min_run_length : int, default DEFAULT_MIN_RUN_LENGTH_PX (10)
        Runs with fewer pixels are not fitted (reason ``'short'``); >= 3.
    cyclic : bool, default True
        Cyclic indexing of labels and runs; ``False`` is the paper's clamped
        reading.
    max_run_radius : 'feret', float or None, default 'feret'
        Largest fitted radius that counts as a sphere of the packing. Every
        sphere lies inside the particle, so the disc it projects to lies in
        the silhouette and its diameter cannot exceed the silhouette's; a
        larger fitted circle is a flat facet (a nearly straight run, mostly
        pixel noise), reason ``'facet'``. ``'feret'``: the maximum Feret
        radius (:func:`feret_radius_px`); a number: that bound in pixels;
        ``None``: no bound (the paper's formula without exclusion).
    split_rms_px : float, optional
        Not in the paper; default ``None`` (off). When given, a run whose circle
        fit has a root-mean-square residual above ``split_rms_px`` and that
        is long enough for two pieces of ``min_run_length`` pixels is split at
        its interior pixel farthest inside the fitted circle (where two arcs
        meet in a cusp too shallow for the offset-10 label), both pieces
        keeping that pixel; pieces are examined again. See ``docs/outline.md``
        for the measurements.

    Returns
    -------
    RunFits
    """
    o = _as_outline(outline)
    if int(min_run_length) != min_run_length or min_run_length < 3:
        raise ParameterError(f"min_run_length must be an integer >= 3, got {min_run_length!r}")
    min_len = int(min_run_length)
    if split_rms_px is not None:
        split_rms_px = float(split_rms_px)
        if not np.isfinite(split_rms_px) or split_rms_px <= 0:
            raise ParameterError(f"split_rms_px must be a positive number of pixels, got {split_rms_px!r}")
    bound = _resolve_max_radius(o, max_run_radius)
    k = o.shape[0]
    of = o.astype(np.float64)
    labels = curvature_labels(o, offset, cyclic=cyclic)
    used, radii, rms = [], [], []
    excl, why, excl_r = [], [], []
    n_split = 0

    def exclude(run, reason, radius):
        excl.append(run)
        why.append(reason)
        excl_r.append(radius)

    for start, length in convex_runs(labels, cyclic=cyclic):
        if length < min_len:
            exclude((start, length), "short", np.nan)
            continue
        pts = of[_run_indices(start, length, k)]
        stack = [(0, length)]
        pieces = []
        while stack:
            a, n = stack.pop()
            try:
                r, s, e = _circle_rms(pts[a : a + n])
            except ParameterError:  # collinear: no finite circle
                pieces.append((a, n, None, None))
                continue
            if split_rms_px is not None and s > split_rms_px and n >= 2 * min_len - 1:
                lo, hi = min_len - 1, n - min_len  # both pieces keep >= min_len pixels
                cut = lo + int(np.argmin(e[lo : hi + 1]))
                stack.append((a + cut, n - cut))
                stack.append((a, cut + 1))
                n_split += 1
                continue
            pieces.append((a, n, r, s))
        for a, n, r, s in sorted(pieces, key=lambda t: t[0]):
            run = ((start + a) % k, n)
            if r is None:
                exclude(run, "collinear", np.nan)
            elif r > bound:
                exclude(run, "facet", r)
            else:
                used.append(run), radii.append(r), rms.append(s)
    return RunFits(
        runs=used,
        radii_px=np.asarray(radii, dtype=np.float64),
        rms_px=np.asarray(rms, dtype=np.float64),
        excluded_runs=excl,
        excluded_reasons=why,
        excluded_radii_px=np.asarray(excl_r, dtype=np.float64),
        max_run_radius_px=bound,
        n_split=n_split,
    )


def sphere_radius(
    outline,
    offset: int = 10,
    *,
    min_run_length: int = DEFAULT_MIN_RUN_LENGTH_PX,
    cyclic: bool = True,
    max_run_radius="feret",
    split_rms_px: float | None = None,
) -> tuple[float, list[tuple[int, int]], np.ndarray]:
    """Sphere radius ``r_sphere`` from the convex runs of an outline (§2.4).

    ``r_sphere = sum_I r_I #I / sum_I #I`` over the inclusion-maximum
    sequences ``I = (o_l, ..., o_{l+m})``, ``r_I`` the geometric least-squares
    circle radius of ``I`` (:func:`fit_circle`) and ``#I = m`` as printed (the
    run's pixel count minus one, i.e. the number of steps it spans). Runs that
    are too short, collinear or flat facets are left out
    (:func:`fit_convex_runs`, which also reports them).

    Parameters
    ----------
    outline : (k, 2) array_like
        Outline ``(row, col)`` in pixels, as from :func:`trace_outline`.
    offset : int, default 10
        Label offset of :func:`curvature_labels`.
    min_run_length : int, default DEFAULT_MIN_RUN_LENGTH_PX (10)
        Runs with fewer pixels are not fitted (their sagitta is below the
        pixel staircase, so the fitted radius is undetermined); must be >= 3.
    cyclic : bool, default True
        Cyclic indexing of labels and runs; ``False`` is the paper's clamped
        reading.
    max_run_radius : 'feret', float or None, default 'feret'
        Facet bound, see :func:`fit_convex_runs`.
    split_rms_px : float, optional
        Split runs that one circle fits badly, see :func:`fit_convex_runs`.

    Returns
    -------
    r_sphere_px : float
        Weighted mean radius in pixels.
    runs : list of (start, length)
        The runs in the mean (see :func:`convex_runs`).
    run_radii_px : (len(runs),) ndarray of float64
        Fitted radius of each of those runs, in pixels.

    Raises
    ------
    NoSphereRunError
        (a :class:`ParameterError`) if no run is left.
    """
    fits = fit_convex_runs(outline, offset, min_run_length=min_run_length, cyclic=cyclic,
                           max_run_radius=max_run_radius, split_rms_px=split_rms_px)
    return fits.mean_radius_px(), fits.runs, fits.radii_px


def roughness_terms(outline, h_px, *, cyclic: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Per-pixel terms of ``ew:roughness`` and the end indices ``nu(i)``.

    Term ``i`` is ``(polyline length from o_i to o_nu(i)) / |o_i - o_nu(i)|``
    with ``nu(i) = min{j > i : |o_i - o_j| >= h or j = k}``. Vectorised: a
    cumulative arc-length array gives a lower bound of ``nu(i)`` (a chord is
    never longer than its arc) by ``searchsorted``; the remaining candidates
    are scanned in vectorised blocks.

    Parameters
    ----------
    outline : (k, 2) array_like
        Outline ``(row, col)`` in pixels.
    h_px : float
        Resolution parameter ``h`` in pixels (the paper's ``h = r_sphere``), > 0.
    cyclic : bool, default True
        ``True``: ``nu(i)`` is searched forward around the closed outline
        (indices modulo ``k``) and all ``k`` pixels get a term.
        ``False``: the literal print, terms for ``i = 1..k-1`` (0-based
        ``0..k-2``) and ``nu(i) <= k``.

    Returns
    -------
    terms : (k,) or (k-1,) ndarray of float64
        Ratio of each pixel (>= 1 up to rounding).
    nu : same shape, ndarray of int64
        0-based end index; in the cyclic case unwrapped (``i < nu < i + k``).

    Raises
    ------
    ParameterError
        If ``h_px <= 0``, ``k < 2``, or (cyclic) ``h_px`` exceeds the distance
        from some pixel to every other one (above :func:`max_roughness_h_px`),
        or a chord is zero.
    """
    o = _as_outline(outline).astype(np.float64)
    h = float(h_px)
    if not np.isfinite(h) or h <= 0:
        raise ParameterError(f"h_px must be a positive number of pixels, got {h_px!r}")
    k = o.shape[0]
    if k < 2:
        raise ParameterError("roughness needs an outline of at least 2 pixels")
    if cyclic:
        ext = np.concatenate((o, o[:-1]))  # indices 0 .. 2k-2
        n_i = k
        last = np.arange(k) + k - 1  # the last admissible j for each i
    else:
        ext = o
        n_i = k - 1
        last = np.full(n_i, k - 1)
    seg = np.linalg.norm(np.diff(ext, axis=0), axis=1)
    cum = np.concatenate(([0.0], np.cumsum(seg)))
    i = np.arange(n_i)
    # Chord <= arc: nu(i) >= first j with arc(i, j) >= h.
    lo = np.searchsorted(cum, cum[i] + h * (1 - 1e-12), side="left")
    lo = np.clip(np.maximum(lo, i + 1), None, last)
    nu = np.empty(n_i, dtype=np.int64)
    active = np.arange(n_i)
    pos = lo.copy()
    block = 16
    while active.size:
        cand = pos[active, None] + np.arange(block)[None, :]
        cand = np.minimum(cand, last[active, None])
        dist = np.linalg.norm(ext[cand] - ext[active, None, :], axis=2)
        hit = (dist >= h) | (cand == last[active, None])
        found = hit.any(axis=1)
        first = np.argmax(hit, axis=1)
        nu[active[found]] = cand[found, first[found]]
        active = active[~found]
        pos[active] += block
    if cyclic:
        chord_last = np.linalg.norm(ext[nu] - o, axis=1)
        if np.any((nu == last) & (chord_last < h)):
            raise ParameterError(
                f"h_px = {h:g} exceeds the distance from some outline pixel to every other one "
                f"(at most {max_roughness_h_px(o):.4g} px on this outline); choose a smaller h_px"
            )
    chord = np.linalg.norm(ext[nu] - ext[i], axis=1)
    if np.any(chord == 0):
        raise ParameterError("a roughness chord has zero length (outline revisits a pixel at nu(i))")
    return (cum[nu] - cum[i]) / chord, nu


def roughness(outline, h_px, *, cyclic: bool = True) -> float:
    """Outline roughness ``gamma_O`` (``ew:roughness``).

    ``gamma_O = (1/k) sum_{i=1}^{k-1} L(o_i, o_nu(i)) / |o_i - o_nu(i)|`` with
    ``L`` the polyline length along the outline and
    ``nu(i) = min{j in {i+1..k} : |o_i - o_j| >= h or j = k}``.

    Parameters
    ----------
    outline : (k, 2) array_like
        Outline ``(row, col)`` in pixels.
    h_px : float
        Resolution parameter ``h`` in pixels (``h = r_sphere_px`` in the paper), > 0.
    cyclic : bool, default True
        ``True``: ``nu`` searched forward around the closed outline, every
        pixel counted, mean over ``k`` terms. ``False``: the literal print
        (``i = 1..k-1``, ``nu <= k``, divided by ``k``).

    Returns
    -------
    gamma_O : float
        Dimensionless, ``>= 1`` for the cyclic reading (a polyline is never
        shorter than its chord).
    """
    terms, _ = roughness_terms(outline, h_px, cyclic=cyclic)
    return float(terms.sum() / _as_outline(outline).shape[0])




@dataclass
class OutlineAnalysis:
    """Result of :func:`analyse_outline`.

    Attributes
    ----------
    outline : (k, 2) ndarray of int64
        Outline pixels ``(row, col)``.
    labels : (k,) ndarray of int8
        Convex (+1) / concave (-1) / collinear (0) labels.
    runs : list of (start, length)
        Convex runs in the weighted mean of ``r_sphere`` (pieces of runs when
        ``split_rms_px`` is given).
    run_radii_px : (len(runs),) ndarray of float64
        Circle radius of each of those runs, pixels.
    r_sphere_px, r_sphere_nm : float
        Weighted mean radius, pixels and nm.
    roughness : float
        ``gamma_O`` (dimensionless) with ``h = h_px``.
    pixel_size_nm : float
        Pixel size of the mask, nm per pixel.
    offset : int
        Label offset in outline indices.
    h_px : float
        Resolution parameter used for ``roughness``, pixels.
    excluded_runs : list of (start, length)
        Convex runs left out of the mean.
    excluded_reasons : list of str
        Why, one of :data:`EXCLUSION_REASONS` per excluded run.
    excluded_run_radii_px : (len(excluded_runs),) ndarray of float64
        Their fitted radius, pixels (NaN where none was fitted).
    max_run_radius_px : float
        Largest radius accepted as a sphere, pixels (``inf``: no bound).
    h_requested_px : float
        ``h`` asked for (``r_sphere_px`` or the given ``h_px``), pixels.
    h_clipped : bool
        True when ``h_requested_px`` exceeded :func:`max_roughness_h_px` and
        ``h_px`` is that bound instead.
    run_rms_px : (len(runs),) ndarray of float64
        Root-mean-square residual of each circle fit, pixels.
    n_split : int
        Splits made by ``split_rms_px`` (0 when off).
    """

    outline: np.ndarray
    labels: np.ndarray
    runs: list
    run_radii_px: np.ndarray
    r_sphere_px: float
    r_sphere_nm: float
    roughness: float
    pixel_size_nm: float
    offset: int
    h_px: float
    excluded_runs: list = field(default_factory=list)
    excluded_reasons: list = field(default_factory=list)
    excluded_run_radii_px: np.ndarray = field(default_factory=lambda: np.zeros(0))
    max_run_radius_px: float = float("inf")
    h_requested_px: float = float("nan")
    h_clipped: bool = False
    run_rms_px: np.ndarray = field(default_factory=lambda: np.zeros(0))
    n_split: int = 0

    @property
    def n_excluded(self) -> dict:
        """Number of excluded runs by reason (keys :data:`EXCLUSION_REASONS`)."""
        return {why: self.excluded_reasons.count(why) for why in EXCLUSION_REASONS}


def analyse_outline(
    mask,
    pixel_size_nm: float,
    *,
    offset: int = 10,
    h_px: float | None = None,
    min_run_length: int = DEFAULT_MIN_RUN_LENGTH_PX,
    cyclic: bool = True,
    max_run_radius="feret",
    split_rms_px: float | None = None,
) -> OutlineAnalysis:
    """Full §2.4 outline analysis of the largest particle in a mask.

    Parameters
    ----------
    mask : (H, W) array_like of bool
        Particle mask.
    pixel_size_nm : float
        Pixel size, nm per pixel (> 0).
    offset : int, default 10
        Label offset.
    h_px : float, optional
        Roughness resolution in pixels; default ``r_sphere_px`` (paper). A value
        above :func:`max_roughness_h_px` of the outline (no pixel that far from
        some other) is clipped to it in the cyclic reading and reported in
        ``h_clipped``; the literal reading (``cyclic=False``) needs no clip.
    min_run_length : int, default 10
        See :func:`sphere_radius`.
    cyclic : bool, default True
        Cyclic indexing throughout; ``False`` is the paper's clamped print.
    max_run_radius : 'feret', float or None, default 'feret'
        Facet bound in pixels, see :func:`fit_convex_runs`.
    split_rms_px : float, optional
        Split badly fitted runs, see :func:`fit_convex_runs` (default off).

    Returns
    -------
    OutlineAnalysis

    Raises
    ------
    ImageError
        Empty or non-2D mask.
    NoSphereRunError
        No convex run gives a sphere radius (all short, collinear or facets).
    ParameterError
        Invalid parameters.
    """
    ps = float(pixel_size_nm)
    if not np.isfinite(ps) or ps <= 0:
        raise ParameterError(f"pixel_size_nm must be a positive number, got {pixel_size_nm!r}")
    o = trace_outline(mask)
    labels = curvature_labels(o, offset, cyclic=cyclic)
    fits = fit_convex_runs(o, offset, min_run_length=min_run_length, cyclic=cyclic,
                           max_run_radius=max_run_radius, split_rms_px=split_rms_px)
    r_px = fits.mean_radius_px()
    h_req = r_px if h_px is None else float(h_px)
    h = h_req
    if cyclic and np.isfinite(h_req) and h_req > 0:
        h = min(h_req, max_roughness_h_px(o))
    gamma = roughness(o, h, cyclic=cyclic)
    return OutlineAnalysis(
        outline=o,
        labels=labels,
        runs=fits.runs,
        run_radii_px=fits.radii_px,
        r_sphere_px=r_px,
        r_sphere_nm=r_px * ps,
        roughness=gamma,
        pixel_size_nm=ps,
        offset=int(offset),
        h_px=h,
        excluded_runs=fits.excluded_runs,
        excluded_reasons=fits.excluded_reasons,
        excluded_run_radii_px=fits.excluded_radii_px,
        max_run_radius_px=fits.max_run_radius_px,
        h_requested_px=h_req,
        h_clipped=bool(h < h_req),
        run_rms_px=fits.rms_px,
        n_split=fits.n_split,
    )
