"""The thickness edge: each particle's edge from its projected-thickness profile.

In mass-thickness bright field ``I = I0 exp(-t / lambda)`` (Beer-Lambert), and the projected
thickness of a smooth body falls to zero at its silhouette like the square root of the
distance to it, ``t^2 ~ 8 R_c d`` (``R_c``: the rim's radius of curvature), so the outer rim
is below the noise and any grey-level threshold cuts inside. Per particle, ``t^2`` is fitted
as a straight line of the signed distance from the threshold edge in a band around it, and
the line's zero is the edge: a sub-pixel outward offset with its standard error. The
particle's mask is then grown by the area of the parallel curve at that offset, nearest
pixels first (Euclidean distance), each added pixel going to the nearest particle only,
with a one-pixel gap kept between particles. Measurements: docs/segmentation.md.

``_edge_fit_one`` is the per-particle definition (one crop, scipy's distance transform);
``_thickness_edges`` computes the same for all particles at once on a canvas of their boxes.
``edge_profile='rim'`` replaces the straight line of ``t^2`` by a fit of the thickness itself
with a linear rim and the point spread (:mod:`._edge_rim`), for rough, faceted and lumpy
bodies whose thin rim the line stops short of.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import ndimage as ndi

#: ring of background pixels (distance from the threshold edge, px) whose thickness values
#: give each particle's local background offset and noise variance
RING_PX = (4.0, 8.0)
#: fewer fitted pixels than this: no fit (the offset falls back to the median of the fits)
MIN_FIT_PX = 20
#: fewer ring pixels than this: the pooled ring statistics of all particles
MIN_RING_PX = 20


def _margin_px(max_offset_px: float) -> int:
    """Box margin around each particle: the ring and the growth must see every neighbour."""
    return int(math.ceil(max(max_offset_px + 0.5, RING_PX[1]) + 4.0))


def _thickness(raw, bg, model):
    """Projected thickness in units of the mean free path (Beer-Lambert) or relative contrast."""
    raw = np.asarray(raw, dtype=np.float64)
    bg = np.asarray(bg, dtype=np.float64)
    if model == "beer_lambert":
        return -np.log(np.clip(raw / bg, 1e-6, None))
    return (bg - raw) / np.abs(bg)


def _ring_stats(tau):
    """(median, 1.4826 MAD) of a ring's thickness values."""
    eps = float(np.median(tau))
    return eps, 1.4826 * float(np.median(np.abs(tau - eps)))


def _line_zero(x, y):
    """Least-squares line ``y = my + b (x - mx)``: its zero ``x0``, standard error, slope."""
    n = x.size
    mx, my = float(x.mean()), float(y.mean())
    xc, yc = x - mx, y - my
    sxx = float((xc * xc).sum())
    if n < 3 or not sxx > 0:
        return math.nan, math.nan, math.nan
    b = float((xc * yc).sum()) / sxx
    if b == 0:
        return math.nan, math.nan, b
    s2 = float(((yc - b * xc) ** 2).sum()) / (n - 2)
    x0 = mx - my / b
    se = math.sqrt(s2 / (b * b) * (1.0 / n + (x0 - mx) ** 2 / sxx))
    return x0, se, b


def _edge_fit_one(own, other, valid, raw, bg, model, band_px, max_offset_px, pooled_ring,
                  extra=False):
    """Edge offset of one particle on its crop (the per-particle definition).

    Parameters
    ----------
    own, other, valid : (h, w) bool
        The particle's threshold mask, the pixels of other particles, the pixels inside the
        image. The crop is the particle's bounding box grown by :func:`_margin_px` on each
        side (parts outside the image are not ``valid``).
    raw, bg : (h, w) float
        Unsmoothed grey values (particles dark) and the local background level.
    model : {'beer_lambert', 'linear'}
    band_px : (lo, hi)
        Band of signed distance from the threshold edge (px, positive inside; the edge lies
        half a pixel beyond the outermost pixel centres) whose pixels are fitted.
    max_offset_px : float
        Pixels farther than ``max_offset_px + 0.5`` outside are never fitted or added.
    pooled_ring : (eps, sd)
        Background offset and noise used when the ring has fewer than ``MIN_RING_PX`` pixels.
    extra : bool
        Also return a dict: ``ring`` (the ring's thickness values, for the pooled
        statistics), ``n_ring``, and the candidate growth pixels ``grow_rc`` ((m, 2) crop
        coordinates) with their distance ``grow_d`` to the mask and thickness ``grow_tau``.

    Returns
    -------
    offset_px, se_px, slope, n_fit : float, float, float, int
        Outward offset of the fitted edge from the threshold edge (``nan`` without a fit),
        its standard error, the slope of ``t^2`` per px and the number of fitted pixels.
    """
    d_in = ndi.distance_transform_edt(own)
    d_out = ndi.distance_transform_edt(~own)
    d_oth = ndi.distance_transform_edt(~other) if other.any() else np.full(own.shape, np.inf)
    delta = np.where(own, d_in - 0.5, 0.5 - d_out)
    bgnd = valid & ~own & ~other
    free = valid & (own | (bgnd & (d_oth > d_out) & (d_out <= max_offset_px + 0.5)))
    tau = np.zeros(own.shape)
    tau[valid] = _thickness(raw[valid], bg[valid], model)
    ring = bgnd & (d_out >= RING_PX[0]) & (d_out <= RING_PX[1]) & (d_oth > d_out + 2.0)
    eps, sd = _ring_stats(tau[ring]) if int(ring.sum()) >= MIN_RING_PX else pooled_ring
    sel = free & (delta >= band_px[0]) & (delta <= band_px[1])
    n_fit = int(sel.sum())
    if n_fit < MIN_FIT_PX:
        out = (math.nan, math.nan, math.nan, n_fit)
    else:
        y = (tau[sel] - eps) ** 2 - sd * sd  # eq:projection, t^2 ~ linear in the rim distance
        x0, se, b = _line_zero(delta[sel], y)
        out = (-x0, se, b, n_fit)
    if not extra:
        return out
    cand = free & bgnd
    return out + ({"ring": tau[ring], "n_ring": int(ring.sum()),
                   "grow_rc": np.argwhere(cand), "grow_d": d_out[cand], "grow_tau": tau[cand]},)


def _noise_correlation_area(raw, bg, labels, row_step=7):
    """Number of pixels over which the image noise is correlated (>= 1), from the background.

    The fit's standard error treats pixels as independent; blur correlates the noise of
    neighbouring pixels, so the error is ``sqrt(c)`` times larger. With Gaussian-correlated
    noise, ``corr(dx, dy) = rho1^(dx^2 + dy^2)`` and ``c = (sum_k rho1^(k^2))^2``; ``rho1``
    (the lag-1 correlation along rows) is ``1 - var(diff) / (2 var)`` of background pixel
    pairs (robust variances, 1.4826 MAD) on every ``row_step``-th row.
    """
    r = np.asarray(raw[::row_step], dtype=np.float64)
    b = np.asarray(bg[::row_step], dtype=np.float64)
    free = labels[::row_step] == 0
    x = r - b
    pair = free[:, 1:] & free[:, :-1]
    if int(pair.sum()) < 100:
        return 1.0
    x0, x1 = x[:, :-1][pair], x[:, 1:][pair]
    s0 = 1.4826 * float(np.median(np.abs(x0 - np.median(x0))))
    d = x1 - x0
    sd = 1.4826 * float(np.median(np.abs(d - np.median(d))))
    if not s0 > 0:
        return 1.0
    rho = 1.0 - sd * sd / (2.0 * s0 * s0)
    if not 0.0 < rho < 1.0:
        return 1.0
    k = np.arange(-30, 31)
    return float(min(max(np.sum(rho ** (k * k)) ** 2, 1.0), 100.0))


def _group_median(k, v, n):
    """Median of ``v`` per group ``k`` in ``0..n-1`` (nan for an empty group).

    One float sort of ``k + u(v)`` with ``u`` an increasing map of ``v`` into ``[0, 0.5]``
    (the group's values in order; ~3x faster than ``np.lexsort``).
    """
    if v.size == 0:
        return np.full(n, math.nan)
    lo_v, hi_v = float(v.min()), float(v.max())
    u = (v - lo_v) * (0.5 / (hi_v - lo_v)) if hi_v > lo_v else np.zeros_like(v)
    order = np.argsort(k + u, kind="quicksort")
    vs = v[order]
    cnt = np.bincount(k, minlength=n)
    start = np.r_[0, np.cumsum(cnt)[:-1]]
    out = np.full(n, math.nan)
    has = cnt > 0
    lo = start + (cnt - 1) // 2
    hi = start + cnt // 2
    out[has] = 0.5 * (vs[lo[has]] + vs[hi[has]])
    return out


def _edge_samples(labels, raw, bg, model, *, band_px, max_offset_px, bboxes=None):
    """Per-pixel samples of every component's edge zone, all components at once.

    Every component's crop (its bounding box grown by ``M = _margin_px``) is copied into one
    canvas, crops ``M`` pixels apart (so each sees only its own crop within the distances
    used); three exact distance transforms of the canvas (``edt``) give, for each crop, the
    distances to its particle (inside and outside) and to the other particles in it; every
    per-pixel quantity is then a flat array with the component index of its crop, and the
    per-component medians are grouped reductions.

    ``bboxes`` ((n, 4) int, ``(r0, c0, r1, c1)`` half-open, in label order of the present
    labels), when given, saves the ``find_objects`` pass.

    Returns
    -------
    dict
        ``pids`` (n,); ``eps``, ``sd`` (n,): each particle's ring background offset and noise
        of the thickness; ``pooled_ring`` (eps, sd); the fit band: ``band_k`` (component
        index), ``band_x`` (signed distance from the threshold edge, px, positive inside),
        ``band_tau`` (thickness), ``band_flat`` (flat image index); and the candidate growth
        pixels: ``grow_k``, ``grow_flat`` (flat image index), ``grow_d`` (distance to the
        particle's threshold mask, px), ``grow_tau`` (thickness there).
    """
    import edt as _edt

    from ._classify import _pack_boxes

    h, w = labels.shape
    M = _margin_px(max_offset_px)
    if bboxes is None:
        slices = ndi.find_objects(labels)
        present = [k for k, sl in enumerate(slices) if sl is not None]
        bboxes = np.array([(sl[0].start, sl[1].start, sl[0].stop, sl[1].stop)
                           for sl in (slices[k] for k in present)], dtype=np.int64).reshape(-1, 4)
        pids = np.array(present, dtype=np.int64) + 1
    else:
        bboxes = np.asarray(bboxes, dtype=np.int64).reshape(-1, 4)
        pids = np.arange(1, bboxes.shape[0] + 1, dtype=np.int64)
    n = pids.size
    if n == 0:
        none_i, none_f = np.zeros(0, dtype=np.int64), np.zeros(0)
        return dict(pids=pids, eps=none_f, sd=none_f, pooled_ring=(0.0, 0.0), band_k=none_i,
                    band_x=none_f, band_tau=none_f, band_flat=none_i, grow_k=none_i,
                    grow_flat=none_i,
                    grow_d=none_f, grow_tau=none_f)
    r0, c0 = bboxes[:, 0] - M, bboxes[:, 1] - M
    r1, c1 = bboxes[:, 2] + M, bboxes[:, 3] + M
    # crops GAP px apart: a crop's pixels within RING_PX[1] of its particle see no pixel of
    # another crop within the distances compared (another crop's particle is >= 2 M away,
    # another particle in it >= M - RING_PX[1] + GAP > RING_PX[1] + 2)
    gap = int(math.ceil(2.0 * RING_PX[1] + 3.0 - M))
    row0, col0, H, W = _pack_boxes(r1 - r0 + max(gap, 0), c1 - c0 + max(gap, 0))
    can = np.full((H, W), -1, dtype=np.int32)      # image label in each crop, -1 elsewhere
    owner = np.full((H, W), -1, dtype=np.int32)    # component index of the crop
    for k in range(n):  # one slice assignment per component
        a, b, c, d = int(r0[k]), int(r1[k]), int(c0[k]), int(c1[k])
        ra, ca = int(row0[k]), int(col0[k])
        owner[ra:ra + b - a, ca:ca + d - c] = k
        aa, bb, cc, dd = max(a, 0), min(b, h), max(c, 0), min(d, w)
        can[ra + aa - a:ra + bb - a, ca + cc - c:ca + dd - c] = labels[aa:bb, cc:dd]
    own_c = (owner >= 0) & (can == pids[np.maximum(owner, 0)])
    oth_c = (can > 0) & ~own_c
    d_in2 = _edt.edtsq(own_c, black_border=False, parallel=1)
    d_out2 = _edt.edtsq(~own_c, black_border=False, parallel=1)
    # only the pixels any stage uses: the band inside, the growth zone and the ring outside
    reach_in = (band_px[1] + 0.5) ** 2
    reach_out = max(max_offset_px + 0.5, RING_PX[1], 0.5 - band_px[0]) ** 2
    need = np.where(own_c, d_in2 <= reach_in, (d_out2 <= reach_out) & (can >= 0))
    flat_c = np.flatnonzero(need)
    del need
    cr, cc = np.divmod(flat_c, W)
    k = owner.ravel()[flat_c].astype(np.int64)
    gflat = (cr - row0[k] + r0[k]) * w + (cc - col0[k] + c0[k])
    lab = can.ravel()[flat_c]
    own = own_c.ravel()[flat_c]
    del can, owner, cr, cc
    d_in = np.sqrt(d_in2.ravel()[flat_c].astype(np.float64))
    d_out = np.sqrt(d_out2.ravel()[flat_c].astype(np.float64))
    del d_in2, d_out2
    if oth_c.any():
        d_oth = np.sqrt(_edt.edtsq(~oth_c, black_border=False, parallel=1).ravel()[flat_c]
                        .astype(np.float64))
    else:
        d_oth = np.full(flat_c.size, np.inf)
    del own_c, oth_c, flat_c
    delta = np.where(own, d_in - 0.5, 0.5 - d_out)
    bgnd = lab == 0
    near = d_out <= max_offset_px + 0.5
    free = own | (bgnd & (d_oth > d_out) & near)
    tau = _thickness(raw.ravel()[gflat], bg.ravel()[gflat], model)

    # local background offset and noise from each particle's ring (pooled where too few)
    ring = bgnd & (d_out >= RING_PX[0]) & (d_out <= RING_PX[1]) & (d_oth > d_out + 2.0)
    kr, tr = k[ring], tau[ring]
    n_ring = np.bincount(kr, minlength=n)
    pooled = _ring_stats(tr) if tr.size else (0.0, 0.0)
    eps = _group_median(kr, tr, n)
    mad = _group_median(kr, np.abs(tr - np.nan_to_num(eps)[kr]), n)
    okr = n_ring >= MIN_RING_PX
    eps = np.where(okr, eps, pooled[0])
    sd = np.where(okr, 1.4826 * mad, pooled[1])

    sel = free & (delta >= band_px[0]) & (delta <= band_px[1])
    gsel = free & bgnd
    return dict(pids=pids, eps=eps, sd=sd, pooled_ring=pooled, band_k=k[sel],
                band_x=delta[sel], band_tau=tau[sel], band_flat=gflat[sel],
                grow_k=k[gsel], grow_flat=gflat[gsel],
                grow_d=d_out[gsel], grow_tau=tau[gsel])


def _fit_t2_lines(ks, x, tau, eps, sd, n):
    """Straight-line fits of ``(t - eps)^2 - sd^2`` against ``x`` per component, and zeros.

    Returns
    -------
    offset_px, se_px, slope : (n,) float
        ``-x0`` (the line's zero, outward positive), its standard error, the slope
        (``nan`` without a fit: fewer than ``MIN_FIT_PX`` pixels or a zero slope).
    n_fit : (n,) int
    """
    y = (tau - eps[ks]) ** 2 - (sd * sd)[ks]   # eq:projection, t^2 ~ linear near the rim
    cnt = np.bincount(ks, minlength=n)
    safe = np.maximum(cnt, 1)
    mx = np.bincount(ks, weights=x, minlength=n) / safe
    my = np.bincount(ks, weights=y, minlength=n) / safe
    xc, yc = x - mx[ks], y - my[ks]
    sxx = np.bincount(ks, weights=xc * xc, minlength=n)
    b = np.bincount(ks, weights=xc * yc, minlength=n) / np.where(sxx > 0, sxx, np.nan)
    fit = (cnt >= MIN_FIT_PX) & (sxx > 0) & np.isfinite(b) & (b != 0)
    s2 = (np.bincount(ks, weights=(yc - np.nan_to_num(b)[ks] * xc) ** 2, minlength=n)
          / np.maximum(cnt - 2, 1))
    with np.errstate(divide="ignore", invalid="ignore"):
        x0 = mx - my / b
        se = np.sqrt(s2 / (b * b) * (1.0 / safe + (x0 - mx) ** 2 / sxx))
    return (np.where(fit, -x0, math.nan), np.where(fit, se, math.nan),
            np.where(fit, b, math.nan), cnt.astype(np.int64))


def _thickness_edges(labels, raw, bg, model, *, band_px, max_offset_px, bboxes=None,
                     profile="t2_line", psf_px=0.0):
    """The edge fit of every component at once (:func:`_edge_samples`, then
    :func:`_fit_t2_lines`, the vectorised :func:`_edge_fit_one`, or for ``profile='rim'``
    :func:`._edge_rim.fit_rim_profiles` on the band :data:`._edge_rim.RIM_BAND_PX` with the
    point spread ``psf_px``), and the pixels each may grow into.

    Returns
    -------
    dict
        ``pids`` (n,), ``offset_px, ``se_px``, ``slope`` (for ``'rim'``: the amplitude),
        ``n_fit`` (n,) as :func:`_edge_fit_one`; ``rim_c`` (n,) for ``'rim'``;
        ``pooled_ring`` (eps, sd); and the candidate growth pixels: ``grow_k`` (component
        index), ``grow_flat`` (flat image index), ``grow_d`` (distance to the particle's
        threshold mask, px), ``grow_tau`` (thickness there).
    """
    from ._edge_rim import RIM_BAND_PX, fit_rim_profiles

    band = RIM_BAND_PX if profile == "rim" else band_px
    smp = _edge_samples(labels, raw, bg, model, band_px=band, max_offset_px=max_offset_px,
                        bboxes=bboxes)
    n = smp["pids"].size
    extra = {}
    if profile == "rim":
        offset, se, slope, rim_c, cnt = fit_rim_profiles(
            smp["band_k"], smp["band_x"], smp["band_tau"], smp["eps"], n, psf_px=psf_px,
            max_offset_px=max_offset_px, min_fit_px=MIN_FIT_PX)
        extra["rim_c"] = rim_c
    else:
        offset, se, slope, cnt = _fit_t2_lines(smp["band_k"], smp["band_x"], smp["band_tau"],
                                               smp["eps"], smp["sd"], n)
    return dict(pids=smp["pids"], offset_px=offset, se_px=se, slope=slope, n_fit=cnt,
                pooled_ring=smp["pooled_ring"], **extra, **{k: smp[k] for k in
                                                            ("grow_k", "grow_flat", "grow_d",
                                                             "grow_tau")})


def _choose_offsets(offset_px, se_px, slope, max_offset_px):
    """The offsets used: fitted ones clipped to ``[0, max_offset_px]``; the others (no fit,
    a falling ``t^2``, or beyond ``max_offset_px``) the median of the good fits.

    Returns
    -------
    used, uncertainty : (n,) float
        Offsets and their standard errors in px (for a fallback: 1.4826 MAD of the good
        offsets, the spread between particles).
    fallback : (n,) bool
    """
    good = np.isfinite(offset_px) & np.isfinite(se_px) & (slope > 0) & (offset_px <= max_offset_px)
    if good.any():
        med = float(np.median(offset_px[good]))
        spread = 1.4826 * float(np.median(np.abs(offset_px[good] - med)))
    else:
        med, spread = 0.0, 0.0
    used = np.where(good, np.clip(offset_px, 0.0, max_offset_px), min(max(med, 0.0), max_offset_px))
    unc = np.where(good, se_px, spread)
    return used, unc, ~good


def _grow(labels, grow_k, grow_flat, grow_d, grow_tau, pids, offset_px):
    """Labels with each particle grown to ``offset_px`` outside its threshold mask.

    The grown area is the area enclosed by the parallel curve at ``offset`` (Steiner:
    ``A + P off + pi off^2``), with the perimeter ``P`` of the threshold edge read from the
    candidate pixels within 4 px of it (``#{d < 4.5} = 4 P + 16 pi``); that many candidate
    pixels (background, nearer to this particle than to any other, see
    :func:`_thickness_edges`) join, nearest to the mask first, and among pixels at the same
    distance the thicker first. (Adding whole distance shells, ``d < offset + 1/2``, moves
    the edge in steps of up to 0.6 px: pixel-centre distances near 1.5 px are 1.41 and 2.) Added
    pixels that would touch another particle (8-neighbours) are left out, so particles stay
    one pixel apart.

    Returns
    -------
    grown : (H, W) int32
    add_k, add_flat : (m,) int
        Component index and flat image index of the added pixels.
    """
    h, w = labels.shape
    n = pids.size
    perim = np.maximum(np.bincount(grow_k[grow_d < 4.5], minlength=n) - 16.0 * math.pi, 0.0) / 4.0
    target = np.rint(perim * offset_px + math.pi * offset_px ** 2).astype(np.int64)
    order = np.lexsort((grow_flat, -grow_tau, grow_d, grow_k))
    ks = grow_k[order]
    cnt = np.bincount(ks, minlength=n)
    rank = np.arange(ks.size) - np.r_[0, np.cumsum(cnt)[:-1]][ks]
    take = order[rank < target[ks]]
    kk, g = grow_k[take], grow_flat[take]
    out = labels.copy()
    of = out.ravel()
    of[g] = pids[kk]
    if g.size:
        rr, cc = np.divmod(g, w)
        me = pids[kk]
        bad = np.zeros(g.size, dtype=bool)
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                if dy == 0 and dx == 0:
                    continue
                tr, tc = rr + dy, cc + dx
                ok = np.flatnonzero((tr >= 0) & (tr < h) & (tc >= 0) & (tc < w))
                o = of[tr[ok] * w + tc[ok]]
                bad[ok[(o != 0) & (o != me[ok])]] = True
        of[g[bad]] = 0
        kk, g = kk[~bad], g[~bad]
    return out, kk, g


def _apply_thickness_edge(labels, particles, *, raw, bg_map, model, band_px, max_offset_px,
                          img, pixel_size_nm, profile="t2_line", psf_nm=0.0):
    """Grow classified threshold components to their thickness edges; update the records.

    The decisions and the shape measures (solidity, cores, star defect, neighbours, thickness
    misfit) are those of the threshold components; area, centroid, bounding box, border
    contact and mean intensity are recomputed on the grown masks, and a component whose
    grown mask reaches the image edge is rejected as ``'border'``.

    Returns
    -------
    labels : (H, W) int32
    particles : list of ParticleRecord
        With ``edge_offset_px`` and ``edge_uncertainty_px``.
    info : dict
        Summary for ``Segmentation.parameters`` and a ``warnings`` list.
    """
    import dataclasses

    h, w = labels.shape
    bboxes = np.array([p.bbox for p in particles], dtype=np.int64).reshape(-1, 4)
    if [p.id for p in particles] != list(range(1, len(particles) + 1)):
        bboxes = None  # not the consecutive labels of the pipeline: find them
    res = _thickness_edges(labels, raw, bg_map, model, band_px=band_px,
                           max_offset_px=max_offset_px, bboxes=bboxes, profile=profile,
                           psf_px=psf_nm / pixel_size_nm)
    pids = res["pids"]
    n = pids.size
    corr = _noise_correlation_area(raw, bg_map, labels)
    used, unc, fallback = _choose_offsets(res["offset_px"], res["se_px"] * math.sqrt(corr),
                                          res["slope"], max_offset_px)
    warnings = []
    if n and fallback.all():
        unc = np.full(n, math.nan)
    grown, add_k, add_flat = _grow(labels, res["grow_k"], res["grow_flat"], res["grow_d"],
                                   res["grow_tau"], pids, used)
    added = np.bincount(add_k, minlength=n)
    ar, ac = np.divmod(add_flat, w)
    sum_r = np.bincount(add_k, weights=ar, minlength=n)
    sum_c = np.bincount(add_k, weights=ac, minlength=n)
    sum_i = np.bincount(add_k, weights=img.ravel()[add_flat].astype(np.float64), minlength=n)
    rmin = np.full(n, h, dtype=np.int64)
    rmax = np.full(n, -1, dtype=np.int64)
    cmin = np.full(n, w, dtype=np.int64)
    cmax = np.full(n, -1, dtype=np.int64)
    np.minimum.at(rmin, add_k, ar)
    np.maximum.at(rmax, add_k, ar)
    np.minimum.at(cmin, add_k, ac)
    np.maximum.at(cmax, add_k, ac)
    index = {int(p): k for k, p in enumerate(pids)}
    out = []
    for rec in particles:
        k = index[rec.id]
        a = int(added[k])
        r0, c0, r1, c1 = rec.bbox
        area = rec.area_px + a
        # the coordinate sums are integers: recovered exactly from the centroid, so the new
        # centroid is (integer sum) / area as a mean over the grown mask's pixels gives it
        cen = ((round(rec.centroid_px[0] * rec.area_px) + sum_r[k]) / area,
               (round(rec.centroid_px[1] * rec.area_px) + sum_c[k]) / area)
        mean = (rec.mean_intensity * rec.area_px + sum_i[k]) / area if a else rec.mean_intensity
        if a:
            r0, c0 = min(r0, int(rmin[k])), min(c0, int(cmin[k]))
            r1, c1 = max(r1, int(rmax[k]) + 1), max(c1, int(cmax[k]) + 1)
        touches = r0 == 0 or c0 == 0 or r1 == h or c1 == w
        flags, reason, accepted = rec.flags, rec.auto_reason, rec.auto_accepted
        if touches and "border" not in flags:  # the grown mask reaches the image edge
            flags, reason, accepted = ("border",) + tuple(flags), "border", False
        area_nm2 = area * pixel_size_nm ** 2
        out.append(dataclasses.replace(
            rec, accepted=accepted, reason=reason, auto_accepted=accepted, auto_reason=reason,
            overridden=False, flags=tuple(flags), centroid_px=(float(cen[0]), float(cen[1])),
            area_px=int(area), area_nm2=float(area_nm2),
            equivalent_radius_nm=float(math.sqrt(area_nm2 / math.pi)),
            bbox=(int(r0), int(c0), int(r1), int(c1)), touches_border=bool(touches),
            mean_intensity=float(mean), edge_offset_px=float(used[k]),
            edge_uncertainty_px=float(unc[k])))
    good = ~fallback
    if fallback.any():
        ids = [int(p) for p in pids[fallback]]
        warnings.append({
            "code": "edge_fit_fallback",
            "message": (f"{len(ids)} of {n} particles have no usable thickness-edge fit (fewer "
                        f"than {MIN_FIT_PX} pixels in the band, a thickness not rising inwards, or "
                        f"an offset beyond {max_offset_px} px): grown by the median offset of the "
                        "others, with the spread between particles as uncertainty"),
            "n_particles": len(ids), "particle_ids": ids[:1000],
            "offset_px": float(np.median(used[fallback])),
            "uncertainty_px": float(unc[fallback][0]) if n else math.nan,
        })
    info = {
        "edge_offset_median_px": float(np.median(used)) if n else math.nan,
        "edge_uncertainty_median_px": float(np.median(unc[good])) if good.any() else math.nan,
        "edge_fitted": int(good.sum()),
        "edge_noise_correlation_px": corr,
        "edge_fallback": int(fallback.sum()),
        "edge_ring_background": float(res["pooled_ring"][0]),
        "edge_ring_noise": float(res["pooled_ring"][1]),
        "warnings": warnings,
    }
    if "rim_c" in res:  # the rim model's median rim width c^2 (px) over the fitted particles
        info["edge_rim_width_median_px"] = (float(np.median(res["rim_c"][good] ** 2))
                                            if good.any() else math.nan)
    return grown, out, info
