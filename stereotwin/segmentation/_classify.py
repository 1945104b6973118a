"""The classification of all components at once: the per-component measures, vectorised."""

from __future__ import annotations

import math

import numpy as np
from scipy import ndimage as ndi

from ._measures import _neck_ratio
from ._records import ParticleRecord


def _pack_boxes(heights: np.ndarray, widths: np.ndarray) -> tuple[np.ndarray, np.ndarray, int, int]:
    """Shelf packing of boxes (tallest first) into one canvas; returns (row0, col0, H, W)."""
    n = heights.size
    row0 = np.zeros(n, dtype=np.int64)
    col0 = np.zeros(n, dtype=np.int64)
    if n == 0:
        return row0, col0, 1, 1
    canvas_w = int(max(widths.max(), math.ceil(1.25 * math.sqrt(float((heights * widths).sum())))))
    x = y = shelf = 0
    for k in np.argsort(-heights, kind="stable").tolist():
        wk = int(widths[k])
        if x + wk > canvas_w and x > 0:
            y, x, shelf = y + shelf, 0, 0
        row0[k], col0[k] = y, x
        x += wk
        shelf = max(shelf, int(heights[k]))
    return row0, col0, y + shelf, canvas_w


def _montage(labels, pids, r0, r1, c0, c1, pad=1):
    """Each component's bounding box, holding only that component, packed into one canvas.

    Box ``k`` (``labels[r0:r1, c0:c1] == pids[k]``) is placed with a frame of ``pad`` zero
    pixels at ``(row0[k] + pad, col0[k] + pad)``; boxes do not overlap, so two components are
    at least ``2 pad`` background pixels apart in the canvas. With ``pad >= 1`` every
    neighbourhood operation of radius 1 (8-connectivity, 3 x 3 filters) and the Euclidean
    distance to the background give, on each component's pixels, exactly what they give on
    that component alone padded with background (its nearest background pixel lies in its
    own frame). One Python iteration per component copies its box (a slice assignment);
    every measurement then runs on the canvas at once.
    """
    hh = (r1 - r0) + 2 * pad
    ww = (c1 - c0) + 2 * pad
    row0, col0, H, W = _pack_boxes(hh, ww)
    canvas = np.zeros((H, W), dtype=np.int32)
    for k in range(pids.size):
        a, b, c, d = int(r0[k]), int(r1[k]), int(c0[k]), int(c1[k])
        ra, ca = int(row0[k]) + pad, int(col0[k]) + pad
        dst = canvas[ra:ra + b - a, ca:ca + d - c]
        dst[labels[a:b, c:d] == pids[k]] = pids[k]
    return canvas, row0, col0


def _lower_hull_chains(x: np.ndarray, y: np.ndarray, n_valid: np.ndarray):
    """Lower convex hulls of many point sequences at once (Andrew's monotone chain, lockstep).

    Parameters
    ----------
    x, y : (n, L) float64
        Points of sequence ``k`` are ``(x[k, j], y[k, j])``, ``j < n_valid[k]``, with ``x``
        strictly increasing along ``j``.
    n_valid : (n,) int

    Returns
    -------
    integral : (n,) float64
        Integral of the lower hull over ``[x_first, x_last]`` (trapezoids).
    length : (n,) float64
        Length of the lower hull polyline.
    """
    n, L = x.shape
    hx = np.zeros((n, max(L, 1)))
    hy = np.zeros((n, max(L, 1)))
    size = np.zeros(n, dtype=np.int64)
    for j in range(L):
        act = np.flatnonzero(n_valid > j)
        px, py = x[act, j], y[act, j]
        while True:
            sz = size[act]
            can = sz >= 2
            if not can.any():
                break
            i1 = np.maximum(sz - 1, 0)
            i2 = np.maximum(sz - 2, 0)
            ax, ay = hx[act, i2], hy[act, i2]
            bx, by = hx[act, i1], hy[act, i1]
            pop = can & ((bx - ax) * (py - ay) - (by - ay) * (px - ax) <= 0)
            if not pop.any():
                break
            size[act[pop]] -= 1
        sz = size[act]
        hx[act, sz] = px
        hy[act, sz] = py
        size[act] = sz + 1
    valid = np.arange(hx.shape[1])[None, :] < (size - 1)[:, None]  # segment j -> j + 1
    dx = np.diff(hx, axis=1)
    dy = np.diff(hy, axis=1)
    v = valid[:, :-1]
    integral = np.where(v, dx * (hy[:, :-1] + hy[:, 1:]) * 0.5, 0.0).sum(axis=1)
    length = np.where(v, np.sqrt(dx * dx + dy * dy), 0.0).sum(axis=1)
    return integral, length


def _convex_lattice_counts(comp, mrow, lrow, col, n, area):
    """Vectorised :func:`_convex_lattice_count` for every component at once.

    ``comp, mrow, lrow, col`` list every pixel in the raster order of the canvas of
    :func:`_montage` (component index, canvas row, row and column in the component's frame),
    so the pixels of one component in one row are consecutive. The hull of the pixel centres
    is that of the first and last pixel of each row: its left side is the convex minorant of
    ``first(row)``, its right side the concave majorant of ``last(row)`` (one lower hull
    each, computed for all components in lockstep), so area = integral(majorant - minorant)
    (exact: half-integers) and perimeter = both chains + the top and bottom widths. Lattice
    count = area + perimeter / 2 + 1 (Pick); a degenerate hull (zero area: one row, or
    collinear points) counts the pixels, as Qhull refusing a flat hull does in the
    per-component version.
    """
    brk = np.flatnonzero((comp[1:] != comp[:-1]) | (mrow[1:] != mrow[:-1]))
    start = np.r_[0, brk + 1]
    stop = np.r_[brk, comp.size - 1]
    order = np.lexsort((lrow[start], comp[start]))  # runs by component, then row
    start, stop = start[order], stop[order]
    rk = comp[start]
    rrow = lrow[start].astype(np.float64)
    first = col[start].astype(np.float64)
    last = col[stop].astype(np.float64)
    nrow = np.bincount(rk, minlength=n)
    offs = np.r_[0, np.cumsum(nrow)[:-1]]
    j = np.arange(rk.size) - offs[rk]
    L = int(nrow.max()) if n else 0
    X = np.zeros((n, L))
    X[rk, j] = rrow
    Yl = np.zeros((n, L))
    Yl[rk, j] = first
    Yr = np.zeros((n, L))
    Yr[rk, j] = -last
    i_left, p_left = _lower_hull_chains(X, Yl, nrow)
    i_right, p_right = _lower_hull_chains(X, Yr, nrow)
    hull_area = -i_right - i_left
    top = offs
    bot = offs + nrow - 1
    widths = (last[top] - first[top]) + (last[bot] - first[bot])
    perim = p_left + p_right + widths
    counts = hull_area + perim / 2.0 + 1.0
    return np.where(hull_area > 0, counts, area.astype(np.float64))


def _measure(labels, img, pixel_size_nm, params, *, n_touch, work, bg_map, thickness_model,
             thickness_misfit_max, min_area_nm2, solidity_min,
             core_depth_frac, core_depth_min_px, star_tolerance_px, star_rays,
             neighbour_gap_px, core_neck_ratio_max=None) -> list[ParticleRecord]:
    """Per-component measures, vectorised over all components.

    Every measure is the one of the per-component definitions (:func:`_convex_lattice_count`,
    :func:`_h_maxima_count`, :func:`_star_defect`, :func:`_thickness_misfit`, the neighbour
    ring), computed for all components at once: reductions over a list of all component
    pixels (``np.bincount`` / ``np.maximum.at``), one distance transform and one 3 x 3
    maximum filter of a canvas holding every component's bounding box (:func:`_montage`),
    one h-maxima reconstruction of a canvas of the components that need it (two or more
    plateaus of distance maxima), the star-shape rays of many components per array
    operation on the label image, and the thickness fits as a batch of 6 x 6 normal
    equations from per-component moments. The regression test checks every field against
    the per-component functions.
    """
    import edt as _edt
    from skimage.measure import label as sklabel
    from skimage.morphology import local_maxima, reconstruction

    h, w = labels.shape
    slices = ndi.find_objects(labels)
    present = [k for k, sl in enumerate(slices) if sl is not None]
    n = len(present)
    if n == 0:
        return []
    pids = np.array(present, dtype=np.int64) + 1
    r0 = np.array([slices[k][0].start for k in present], dtype=np.int64)
    r1 = np.array([slices[k][0].stop for k in present], dtype=np.int64)
    c0 = np.array([slices[k][1].start for k in present], dtype=np.int64)
    c1 = np.array([slices[k][1].stop for k in present], dtype=np.int64)
    gap = int(math.ceil(neighbour_gap_px))
    # frame of the per-component definitions: the bounding box padded by 1 + gap (clipped)
    pr0 = np.maximum(r0 - 1 - gap, 0)
    pc0 = np.maximum(c0 - 1 - gap, 0)
    pr1 = np.minimum(r1 + 1 + gap, h)
    pc1 = np.minimum(c1 + 1 + gap, w)
    index_of = np.zeros(int(pids.max()) + 1, dtype=np.int64)
    index_of[pids] = np.arange(n)

    canvas, row0, col0 = _montage(labels, pids, r0, r1, c0, c1, pad=1)
    H, W = canvas.shape
    mrow, mcol = np.nonzero(canvas)
    flat = mrow * W + mcol
    comp = index_of[canvas.ravel()[flat]]               # component index of every pixel
    grow = mrow - (row0[comp] + 1) + r0[comp]           # image coordinates
    gcol = mcol - (col0[comp] + 1) + c0[comp]
    gflat = grow * w + gcol
    lrow = grow - pr0[comp]                              # per-component frame
    lcol = gcol - pc0[comp]

    area = np.bincount(comp, minlength=n)
    cen_r = np.bincount(comp, weights=lrow, minlength=n) / area   # exact sums of integers
    cen_c = np.bincount(comp, weights=lcol, minlength=n) / area
    mean_int = np.bincount(comp, weights=img.ravel()[gflat].astype(np.float64), minlength=n) / area
    touches = (r0 == 0) | (c0 == 0) | (r1 == h) | (c1 == w)

    # solidity (hull of the row extremes, all components in lockstep)
    lattice = _convex_lattice_counts(comp, mrow, lrow, lcol, n, area)
    solidity = np.where(area > 2, np.minimum(1.0, area / lattice), 1.0)

    # distance to the background: one exact EDT of the canvas (squared distances are
    # integers, exact in float32; the square root in float64 as scipy's EDT)
    d2 = _edt.edtsq(canvas > 0, black_border=True, parallel=1)
    dist_px = np.sqrt(d2.ravel()[flat].astype(np.float64))
    del d2
    dmax = np.zeros(n)
    np.maximum.at(dmax, comp, dist_px)
    hdepth = np.maximum(core_depth_min_px, core_depth_frac * dmax)

    # cores: 8-connected plateaus of 3 x 3 maxima of the distance (no reconstruction needed
    # for one plateau), then h-maxima of the reconstruction for the others
    D = np.zeros(H * W)
    D[flat] = dist_px
    D = D.reshape(H, W)
    peaks = (D == ndi.maximum_filter(D, size=3, mode="constant")) & (D > 0)
    plab, n_pl = ndi.label(peaks, structure=np.ones((3, 3), dtype=bool))
    comp_of_plateau = np.zeros(n_pl + 1, dtype=np.int64)
    comp_of_plateau[plab[peaks]] = index_of[canvas[peaks]]
    plateaus = np.bincount(comp_of_plateau[1:], minlength=n)
    del plab, peaks
    n_cores = np.ones(n, dtype=np.int64)
    cand = np.flatnonzero((dmax > hdepth) & (plateaus >= 2))
    if cand.size:
        # Every regional maximum of the reconstruction contains a regional maximum of the
        # distance (the highest pixel of the plateau lies in one), and when the distance has
        # a single one and dmax > 2 h, the reconstruction's only maximum lies at levels
        # > h, so it is one core: only the others need the reconstruction.
        lmd = local_maxima(D, connectivity=2, allow_borders=True) & (D > 0)
        rlab, n_r = ndi.label(lmd, structure=np.ones((3, 3), dtype=bool))
        comp_of_rmax = np.zeros(n_r + 1, dtype=np.int64)
        comp_of_rmax[rlab[lmd]] = index_of[canvas[lmd]]
        n_regmax = np.bincount(comp_of_rmax[1:], minlength=n)
        del lmd, rlab
        cand = cand[(n_regmax[cand] >= 2) | (dmax[cand] <= 2.0 * hdepth[cand])]
    if cand.size:
        hh = (r1 - r0 + 2)[cand]
        ww = (c1 - c0 + 2)[cand]
        q0, s0, H2, W2 = _pack_boxes(hh, ww)
        D2 = np.zeros((H2, W2))
        hpix = np.full((H2, W2), float(hdepth[cand].max()))
        owner = np.zeros((H2, W2), dtype=np.int64)  # component index + 1
        for i, k in enumerate(cand.tolist()):
            a, b = int(row0[k]), int(col0[k])
            qa, qb = int(q0[i]), int(s0[i])
            dh, dw = int(hh[i]), int(ww[i])
            D2[qa:qa + dh, qb:qb + dw] = D[a:a + dh, b:b + dw]
            hpix[qa:qa + dh, qb:qb + dw] = hdepth[k]
            owner[qa:qa + dh, qb:qb + dw] = k + 1
        rec = reconstruction(D2 - hpix, D2, method="dilation")
        lm = local_maxima(rec, connectivity=2, allow_borders=True) & (D2 > hpix)
        mlab, n_m = ndi.label(lm, structure=np.ones((3, 3), dtype=bool))
        comp_of_max = np.zeros(n_m + 1, dtype=np.int64)
        comp_of_max[mlab[lm]] = owner[lm]
        per = np.bincount(comp_of_max[1:], minlength=n + 1)[1:]
        n_cores[cand] = np.maximum(1, per[cand])
        del D2, hpix, owner, rec, lm, mlab
    # neck between the cores: per component, on its own box of the distance canvas (the
    # padded crop of the per-component definition); only the few with two or more cores
    neck = np.ones(n)
    for k in np.flatnonzero(n_cores >= 2).tolist():
        a, b = int(row0[k]), int(col0[k])
        box = D[a:a + int(r1[k] - r0[k]) + 2, b:b + int(c1[k] - c0[k]) + 2]
        neck[k] = _neck_ratio(np.where(canvas[a:a + box.shape[0], b:b + box.shape[1]] == pids[k],
                                       box, 0.0), float(hdepth[k]))
    del D

    # another component within neighbour_gap_px: only pixels at most that far from the
    # background can have one (the nearest pixel of another label is never nearer than the
    # nearest background pixel)
    near = np.zeros(n, dtype=bool)
    if gap > 0:
        lab_flat = labels.ravel()
        rim = np.flatnonzero(dist_px <= neighbour_gap_px)
        rr_, cc_, own, kk = grow[rim], gcol[rim], pids[comp[rim]], comp[rim]
        for dy in range(0, gap + 1):
            for dx in range(-gap, gap + 1):
                if (dy == 0 and dx <= 0) or dy * dy + dx * dx > neighbour_gap_px ** 2:
                    continue
                tr_, tc_ = rr_ + dy, cc_ + dx
                inb = np.flatnonzero((tr_ < h) & (tc_ >= 0) & (tc_ < w))
                other = lab_flat[tr_[inb] * w + tc_[inb]]
                hit = (other != 0) & (other != own[inb])
                near[kk[inb][hit]] = True
                near[index_of[other[hit]]] = True
    star = _star_defects(canvas > 0, row0, col0, r1 - r0 + 2, c1 - c0 + 2, r0, c0, pr0, pc0,
                         cen_r, cen_c, comp, lrow, lcol, star_rays, 0.5)

    misfit = np.full(n, math.nan)
    if thickness_model is not None:
        misfit = _thickness_misfits(comp, dist_px, lrow, lcol, gflat, work, bg_map,
                                    thickness_model, n)

    records = []
    area_nm2_all = area * pixel_size_nm ** 2
    for k in range(n):
        pid = int(pids[k])
        flags = []
        if touches[k]:
            flags.append("border")
        if area_nm2_all[k] < min_area_nm2:
            flags.append("too_small")
        touching = int(n_touch[pid - 1])
        mis = float(misfit[k])
        stacked = thickness_misfit_max is not None and mis > thickness_misfit_max
        nr = float(neighbour_gap_px) if near[k] else None
        # two cores are an agglomerate only with a neck between them (None: any two cores)
        cores = n_cores[k] >= 2 and (core_neck_ratio_max is None
                                     or neck[k] < core_neck_ratio_max)
        if (solidity[k] < solidity_min or cores or nr is not None or touching > 0
                or stacked):
            flags.append("agglomerate")
        if star[k] > star_tolerance_px:
            flags.append("not_star_shaped")
        reason = flags[0] if flags else None
        area_nm2 = float(area_nm2_all[k])
        records.append(ParticleRecord(
            id=pid, accepted=reason is None, reason=reason,
            auto_accepted=reason is None, auto_reason=reason, overridden=False,
            flags=tuple(flags), centroid_px=(float(cen_r[k] + pr0[k]), float(cen_c[k] + pc0[k])),
            area_px=int(area[k]), area_nm2=area_nm2,
            equivalent_radius_nm=float(math.sqrt(area_nm2 / math.pi)),
            bbox=(int(r0[k]), int(c0[k]), int(r1[k]), int(c1[k])), touches_border=bool(touches[k]),
            solidity=float(solidity[k]), n_cores=int(n_cores[k]), core_depth_px=float(hdepth[k]),
            max_distance_px=float(dmax[k]), star_defect_px=float(star[k]), neighbour_gap_px=nr,
            touching_components=touching, thickness_misfit=mis,
            mean_intensity=float(mean_int[k]), neck_ratio=float(neck[k]),
        ))
    return records


def _star_defects(inside, row0, col0, hh, ww, r0, c0, pr0, pc0, cen_r, cen_c, comp, lrow,
                  lcol, n_rays, step_px, max_samples=2_000_000):
    """Vectorised :func:`_star_defect` of every component, on the canvas of :func:`_montage`.

    The rays are those of the per-component version (same origin ``centroid + 1`` in its
    padded frame, same float operations, same nearest-pixel rounding). They are sampled in
    each component's box of the canvas (``inside``: the canvas is non-zero), a sample
    beyond the box being clipped onto the box's background frame, i.e. outside as in the
    per-component version. Samples farther than any pixel of the component (+1 px) are all
    outside, so each component's rays stop there; components are processed in groups of
    similar ray length, a few million samples per array operation.
    """
    n = r0.size
    Hc, Wc = inside.shape
    in_flat = inside.ravel()
    c1r = cen_r + 1.0   # the per-component version works on its crop padded by 1
    c1c = cen_c + 1.0
    # canvas row = (padded-crop row) + shift (padded crop row 1 = image row pr0)
    shift_r = pr0 - r0 + row0
    shift_c = pc0 - c0 + col0
    star = np.zeros(n)
    ci = np.rint(c1r).astype(np.int64) + shift_r
    cj = np.rint(c1c).astype(np.int64) + shift_c
    ok = in_flat[ci * Wc + cj]      # the centroid's pixel must belong to the component
    star[~ok] = math.inf
    # farthest pixel from the centre; a sample can be inside only within 1/sqrt(2) of it
    d2 = (lrow + 1.0 - c1r[comp]) ** 2 + (lcol + 1.0 - c1c[comp]) ** 2
    far2 = np.zeros(n)
    np.maximum.at(far2, comp, d2)
    ns = (np.floor((np.sqrt(far2) + 1.5) / step_px) + 2).astype(np.int64)
    phi = 2.0 * np.pi * np.arange(n_rays) / n_rays
    s = np.arange(0.0, (int(ns.max()) + 1) * step_px, step_px)
    tr = np.sin(phi)[:, None] * s[None, :]
    tc = np.cos(phi)[:, None] * s[None, :]
    idx = np.flatnonzero(ok)
    idx = idx[np.argsort(ns[idx], kind="stable")]
    i = 0
    while i < idx.size:
        # as many components as fit in max_samples at the group's largest length
        j = i + 1
        while j < idx.size and (j + 1 - i) * n_rays * int(ns[idx[j]]) <= max_samples:
            j += 1
        grp = idx[i:j]
        m = int(ns[grp[-1]])
        g3 = (slice(None), None, None)
        rows = c1r[grp][g3] + tr[None, :, :m]
        np.rint(rows, out=rows)
        rows += shift_r[grp][g3]
        np.clip(rows, row0[grp][g3], (row0[grp] + hh[grp] - 1)[g3], out=rows)
        cols = c1c[grp][g3] + tc[None, :, :m]
        np.rint(cols, out=cols)
        cols += shift_c[grp][g3]
        np.clip(cols, col0[grp][g3], (col0[grp] + ww[grp] - 1)[g3], out=cols)
        rows *= Wc
        rows += cols
        del cols
        vals = in_flat[rows.astype(np.intp)]
        del rows
        last_in = m - 1 - np.argmax(vals[:, :, ::-1], axis=2)
        first_out = np.argmin(vals, axis=2)
        excess = np.maximum(last_in - first_out + 1, 0) * step_px
        star[grp] = excess.max(axis=1)
        i = j
    return star


def _solve_batch(G: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """Solve ``G[i] x = rhs[i]`` for a batch; a singular system gets the least-squares one.

    One LAPACK call for the whole batch; when it meets an exactly singular matrix the batch is
    halved until the singular ones are alone (they get ``lstsq``, as the per-component fit).
    """
    try:
        return np.linalg.solve(G, rhs[:, :, None])[:, :, 0]
    except np.linalg.LinAlgError:
        if G.shape[0] == 1:
            return np.linalg.lstsq(G[0], rhs[0], rcond=None)[0][None, :]
        half = G.shape[0] // 2
        return np.concatenate([_solve_batch(G[:half], rhs[:half]),
                               _solve_batch(G[half:], rhs[half:])])


def _thickness_misfits(comp, dist_px, lrow, lcol, gflat, work, bg_map, model, n,
                       min_depth_px=2.0):
    """Vectorised :func:`_thickness_misfit`: batched least squares from per-component moments.

    ``comp, dist_px, lrow, lcol, gflat`` list every component pixel (component index,
    distance to the background, per-component coordinates, flat index in the image of
    ``work`` (grey values) and ``bg_map`` (background level)).
    For each component the 6 x 6 normal equations of the quadratic fit (moments of the
    centred coordinates up to degree 4, ``np.bincount``) are solved as one batch, and the
    residual is summed per pixel (not from the moments, which would cancel digits).
    """
    out = np.full(n, math.nan)
    inner = dist_px >= min_depth_px + 1.0   # distances measured as on the padded crop
    k = comp[inner]
    cnt = np.bincount(k, minlength=n)
    gi = gflat[inner]
    w_ = work.ravel()[gi].astype(np.float64)
    b_ = bg_map.ravel()[gi].astype(np.float64)
    if model == "beer_lambert":
        a = -np.log(np.clip(w_ / b_, 1e-6, None))
    else:
        a = (b_ - w_) / np.abs(b_)
    y = a * a
    safe = np.maximum(cnt, 1)
    my = np.bincount(k, weights=y, minlength=n) / safe
    good = (cnt >= 12) & (my > 0)
    if not good.any():
        return out
    sel = good[k]
    k, y = k[sel], y[sel]
    rr = lrow[inner][sel].astype(np.float64)
    cc = lcol[inner][sel].astype(np.float64)
    rr = rr - (np.bincount(k, weights=rr, minlength=n) / safe)[k]
    cc = cc - (np.bincount(k, weights=cc, minlength=n) / safe)[k]
    g = np.flatnonzero(good)
    # monomials r^a c^b, a + b <= 4
    rp = [np.ones_like(rr), rr, rr * rr]
    rp += [rp[2] * rr, rp[2] * rp[2]]
    cp_ = [np.ones_like(cc), cc, cc * cc]
    cp_ += [cp_[2] * cc, cp_[2] * cp_[2]]
    mom = {}
    for da in range(5):
        for db in range(5 - da):
            wts = rp[da] if db == 0 else (cp_[db] if da == 0 else rp[da] * cp_[db])
            mom[(da, db)] = np.bincount(k, weights=wts, minlength=n)[g]
    powers = [(0, 0), (1, 0), (0, 1), (2, 0), (1, 1), (0, 2)]   # 1, r, c, r^2, rc, c^2
    G = np.empty((g.size, 6, 6))
    for i, (a1, b1) in enumerate(powers):
        for j, (a2, b2) in enumerate(powers):
            G[:, i, j] = mom[(a1 + a2, b1 + b2)]
    rhs = np.empty((g.size, 6))
    for i, (a1, b1) in enumerate(powers):
        rhs[:, i] = np.bincount(k, weights=rp[a1] * cp_[b1] * y, minlength=n)[g]
    coef = _solve_batch(G, rhs)
    pos = np.zeros(n, dtype=np.int64)
    pos[g] = np.arange(g.size)
    cp = coef[pos[k]]
    pred = (cp[:, 0] + cp[:, 1] * rr + cp[:, 2] * cc + cp[:, 3] * rp[2] + cp[:, 4] * (rr * cc)
            + cp[:, 5] * cp_[2])
    rss = np.bincount(k, weights=(pred - y) ** 2, minlength=n)
    out[g] = np.sqrt(rss[g] / cnt[g]) / my[g]
    return out
