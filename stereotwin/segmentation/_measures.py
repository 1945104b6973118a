"""Per-component reference measures, on one component's crop.

Convex lattice count (solidity), h-maxima cores, neck ratio, thickness misfit, star
defect and the neighbour ring; ``_classify._measure`` computes the same measures for all components at once.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import ndimage as ndi
from scipy.spatial import ConvexHull, QhullError


def _convex_lattice_count(m: np.ndarray) -> float:
    """Lattice points of the convex hull of a mask's pixel centres, ~ A + P/2 + 1 (Pick).

    The hull of the pixel centres is the hull of the first and last pixel of every row.
    """
    rows = np.flatnonzero(m.any(axis=1))
    sub = m[rows]
    first = np.argmax(sub, axis=1)
    last = sub.shape[1] - 1 - np.argmax(sub[:, ::-1], axis=1)
    pts = np.concatenate([np.column_stack([rows, first]), np.column_stack([rows, last])])
    pts = np.unique(pts, axis=0).astype(np.float64)
    if len(pts) < 3:
        return float(m.sum())
    try:
        hull = ConvexHull(pts)
    except (QhullError, ValueError):
        return float(m.sum())  # collinear (a line of pixels): the hull is the pixels
    # in 2-D, hull.volume is the area and hull.area the perimeter
    return float(hull.volume + hull.area / 2.0 + 1.0)


def _h_maxima_count(dist: np.ndarray, h: float) -> int:
    """Number of maxima of ``dist`` with dynamic (depth) >= h.

    The h-maxima transform: ``rec`` = morphological reconstruction by dilation of
    ``dist - h`` under ``dist``; every dome of depth >= h becomes one flat regional maximum
    of ``rec``, so the count is the number of regional maxima (8-connected plateaus) of
    ``rec``. (Labelling ``skimage.morphology.h_maxima`` instead would count two equal peaks
    of one dome that are not adjacent, common on distance transforms, as two cores.)
    """
    from skimage.measure import label as sklabel
    from skimage.morphology import local_maxima, reconstruction

    if float(dist.max()) <= h:
        return 1
    # one 8-connected plateau of local maxima: one core, no reconstruction needed
    peaks = (dist == ndi.maximum_filter(dist, size=3, mode="constant")) & (dist > 0)
    if int(sklabel(peaks, connectivity=2).max()) <= 1:
        return 1
    rec = reconstruction(dist - h, dist, method="dilation")
    lm = local_maxima(rec, connectivity=2, allow_borders=True) & (dist > h)
    return max(1, int(sklabel(lm, connectivity=2).max()))


def _neck_ratio(dist: np.ndarray, h: float) -> float:
    """How deep the neck between distance-transform cores is, relative to the cores.

    The cores are those of :func:`_h_maxima_count` (regional maxima of the reconstruction
    of ``dist - h`` under ``dist``, 8-connected). For each core but the highest, with peak
    ``p`` (largest ``dist`` on it), the saddle ``s`` is the highest level ``t`` at which the
    core and a higher (or an equal, earlier) core lie in one 8-connected component of
    ``dist >= t``. Returns ``min s / p`` over those cores (1.0 for fewer than two cores).

    Two touching or barely overlapping particles meet at a neck: ``s / p`` is the neck's
    half-width over the smaller particle's inscribed radius (measured < 0.6). Along one
    elongated or irregular particle the distance transform has several maxima on a ridge
    whose saddles stay near the peaks (measured 0.79-0.95 on isolated bodies of the hull
    reference field), as does an overlap of more than about half of the smaller particle
    (two discs of radius R at distance d: ``s / p = sqrt(1 - d^2 / 4 R^2)``), which the
    thickness test catches instead.

    Parameters
    ----------
    dist : (h, w) float ndarray
        Distance transform of one component (0 outside), px.
    h : float
        Core depth, px.

    Returns
    -------
    float
        In (0, 1].
    """
    from skimage.morphology import local_maxima, reconstruction

    struct = np.ones((3, 3), dtype=bool)
    if float(dist.max()) <= h:
        return 1.0
    rec = reconstruction(dist - h, dist, method="dilation")
    lm = local_maxima(rec, connectivity=2, allow_borders=True) & (dist > h)
    lab, n = ndi.label(lm, structure=struct)
    if n < 2:
        return 1.0
    peaks = np.asarray(ndi.maximum(dist, lab, index=np.arange(1, n + 1)), dtype=np.float64)
    order = np.argsort(-peaks, kind="stable")
    levels = np.unique(dist[dist > 0])
    ratio = 1.0
    for rank in range(1, n):
        i = int(order[rank])
        mine = lab == i + 1
        higher = np.isin(lab, order[:rank] + 1)
        lv = levels[levels <= peaks[i]]
        lo, hi = 0, lv.size - 1   # at lv[0] the whole component is one set: connected
        while lo < hi:            # largest level index at which they are connected
            mid = (lo + hi + 1) // 2
            cl, _ = ndi.label(dist >= lv[mid], structure=struct)
            own = cl[mine]
            own = own[own > 0]
            if own.size and np.isin(cl[higher], own).any():
                lo = mid
            else:
                hi = mid - 1
        ratio = min(ratio, float(lv[lo] / peaks[i]))
    return ratio


def _thickness_misfit(mask, dist, work, bg, model, min_depth_px=2.0) -> float:
    """How far a component's projected thickness is from that of one convex particle.

    For an ellipsoid the squared projected thickness is a quadratic function of the image
    position, ``t^2 = t0^2 (1 - q(x))`` with ``q`` a positive quadratic form, and smooth
    convex particles are close to it; two particles on top of each other add their
    thicknesses, which no single quadratic matches. The thickness is estimated from the
    (smoothed, particle-dark) image and the local background level: Beer-Lambert
    ``t ~ -ln(I / I_bg)`` (bright field) or linear ``t ~ (I_bg - I) / |I_bg|`` (the
    orientation-corrected grey values, e.g. for dark field). The fit uses the pixels at
    least ``min_depth_px`` inside (the blurred rim is excluded) and returns
    RMS(residual) / mean(t^2); ``nan`` if fewer than 12 such pixels.
    """
    inner = mask & (dist >= min_depth_px + 1.0)  # dist is measured on the padded crop
    if int(inner.sum()) < 12:
        return math.nan
    w = work[inner].astype(np.float64)
    b = bg[inner].astype(np.float64)
    if model == "beer_lambert":
        a = -np.log(np.clip(w / b, 1e-6, None))
    else:
        a = (b - w) / np.abs(b)
    y = a * a
    my = float(y.mean())
    if not my > 0:
        return math.nan
    rr, cc = np.nonzero(inner)
    rr = rr - rr.mean()
    cc = cc - cc.mean()
    x = np.column_stack([np.ones_like(rr, dtype=np.float64), rr, cc, rr * rr, rr * cc, cc * cc])
    try:
        coef = np.linalg.solve(x.T @ x, x.T @ y)
    except np.linalg.LinAlgError:
        coef, *_ = np.linalg.lstsq(x, y, rcond=None)
    return float(np.sqrt(np.mean((x @ coef - y) ** 2)) / my)


def _star_defect(mask: np.ndarray, centre: np.ndarray, n_rays: int, step_px: float) -> float:
    """Largest re-entry distance of rays from ``centre`` (crop coordinates), vectorised.

    Samples each ray at ``s = 0, step, 2 step, ...`` with the paper's nearest-pixel lookup
    (``eq:rtwod_measured``) and returns max over rays of (last inside s - first outside s), or
    0 when every ray leaves the mask once; inf when the centre's pixel is outside the mask.
    """
    h, w = mask.shape
    ci, cj = int(np.rint(centre[0])), int(np.rint(centre[1]))
    if not (0 <= ci < h and 0 <= cj < w) or not mask[ci, cj]:
        return math.inf
    corners = np.array([[0, 0], [0, w - 1], [h - 1, 0], [h - 1, w - 1]], dtype=float)
    rmax = float(np.sqrt(((corners - centre) ** 2).sum(1)).max()) + 1.0
    s = np.arange(0.0, rmax + step_px, step_px)
    phi = 2.0 * np.pi * np.arange(n_rays) / n_rays
    rows = np.rint(centre[0] + np.sin(phi)[:, None] * s[None, :]).astype(np.intp)
    cols = np.rint(centre[1] + np.cos(phi)[:, None] * s[None, :]).astype(np.intp)
    inside = (rows >= 0) & (rows < h) & (cols >= 0) & (cols < w)
    vals = np.zeros(rows.shape, dtype=bool)
    vals[inside] = mask[rows[inside], cols[inside]]
    ns = s.size
    last_in = ns - 1 - np.argmax(vals[:, ::-1], axis=1)
    first_out = np.argmax(~vals, axis=1)  # exists: the ray ends outside the crop
    excess = np.maximum(last_in - first_out + 1, 0) * step_px
    return float(excess.max())


def _has_neighbour_within(lab: np.ndarray, pid: int, gap_px: float) -> bool:
    """Whether another component lies within ``gap_px`` (Euclidean disc) of component ``pid``.

    ``lab`` is a label crop holding the component with a margin of at least ``ceil(gap_px)``.
    """
    gap = int(math.ceil(gap_px))
    if gap <= 0:
        return False
    yy, xx = np.mgrid[-gap:gap + 1, -gap:gap + 1]
    others = lab[ndi.binary_dilation(lab == pid, structure=(yy ** 2 + xx ** 2) <= gap_px ** 2)]
    return bool(np.any((others != 0) & (others != pid)))
