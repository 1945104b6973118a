"""The rim profile of the thickness edge (edge_profile='rim'): bodies whose thickness does not
fall to zero like a square root (faceted: linear; lumpy unions of balls) against drawn truth."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import ndimage as ndi

from stereotwin.errors import ParameterError
from stereotwin.segmentation import segment_lowres
from stereotwin.segmentation._edge_rim import _Z, RIM_C, fit_rim_profiles, rim_profile, rim_tables

PX = 0.678
LAMBDA_NM = 50.0
BLUR_NM = 0.5


def _image(thickness_nm, seed, dose=1000.0):
    """Bright field of a thickness map (nm): Beer-Lambert, Gaussian blur, shot noise."""
    ideal = ndi.gaussian_filter(np.exp(-thickness_nm / LAMBDA_NM - 0.1), BLUR_NM / PX)
    return np.random.default_rng(seed).poisson(dose * ideal).astype(np.float32)


def _grid(n_side=3, cell=130):
    yy, xx = np.mgrid[:n_side * cell, :n_side * cell].astype(float)
    return yy, xx, [(cell * (i + 0.5), cell * (j + 0.5)) for i in range(n_side) for j in range(n_side)]


def _faceted_scene(seed=0):
    """Nine convex polygons (5-8 sides, radius 22-32 px) whose thickness rises linearly from
    every side (``t = 3.5 nm per px`` of distance to the silhouette, capped at 25 nm): the
    projection of a faceted body near its silhouette edges."""
    rng = np.random.default_rng(seed)
    yy, xx, centres = _grid()
    t = np.zeros_like(yy)
    for cy, cx in centres:
        m = int(rng.integers(5, 9))
        ang = np.linspace(0, 2 * np.pi, m, endpoint=False) + rng.uniform(0, 2 * np.pi) \
            + rng.uniform(-0.25, 0.25, m) * (2 * np.pi / m)
        r = rng.uniform(22, 32)
        inside = np.full(yy.shape, np.inf)
        for a in ang:   # distance inside every side's half-plane (px)
            nrm = np.array([math.sin(a), math.cos(a)])
            inside = np.minimum(inside, r * math.cos(math.pi / m) - ((yy - cy) * nrm[0] + (xx - cx) * nrm[1]))
        t = np.maximum(t, np.clip(3.5 * inside, 0.0, 25.0))
    return t


def _ball_union_scene(seed=0):
    """Nine unions of an 11-16 px ball and 6-12 balls of 0.3-0.5 of its radius centred on its
    surface: the exact projected length of the union of the chords through each pixel."""
    rng = np.random.default_rng(seed)
    yy, xx, centres = _grid()
    t = np.zeros_like(yy)
    for cy, cx in centres:
        R = rng.uniform(11, 16)
        k = int(rng.integers(6, 13))
        d = rng.standard_normal((k, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        balls = [(0.0, 0.0, 0.0, R)] + [(*(R * v), R * rng.uniform(0.3, 0.5)) for v in d]
        sl = (slice(int(cy - 60), int(cy + 60)), slice(int(cx - 60), int(cx + 60)))
        dy, dx = yy[sl] - cy, xx[sl] - cx
        lo, hi = [], []
        for by, bx, bz, rb in balls:
            h = np.sqrt(np.clip(rb * rb - (dy - by) ** 2 - (dx - bx) ** 2, 0, None))
            lo.append(np.where(h > 0, bz - h, np.inf))
            hi.append(np.where(h > 0, bz + h, -np.inf))
        lo, hi = np.array(lo), np.array(hi)
        order = np.argsort(lo, axis=0)   # union length of the intervals, swept in order
        lo, hi = np.take_along_axis(lo, order, 0), np.take_along_axis(hi, order, 0)
        total, reach = np.zeros(dy.shape), np.full(dy.shape, -np.inf)
        for a, b in zip(lo, hi):
            ok = np.isfinite(a)
            total += np.where(ok, np.clip(b - np.maximum(a, reach), 0, None), 0.0)
            reach = np.where(ok, np.maximum(reach, b), reach)
        t[sl] = np.maximum(t[sl], total * PX)
    return t


def _area_ratios(seg, truth_labels):
    """Accepted area / true silhouette area of the particle under each centroid."""
    areas = np.bincount(truth_labels.ravel())
    out = []
    for p in seg.particles:
        if p.accepted:
            lab = truth_labels[int(round(p.centroid_px[0])), int(round(p.centroid_px[1]))]
            if lab:
                out.append(p.area_px / areas[lab])
    return np.array(out)


@pytest.fixture(scope="module", params=["faceted", "ball_union"])
def family_scene(request):
    t = _faceted_scene(1) if request.param == "faceted" else _ball_union_scene(2)
    labels, n = ndi.label(t > 0)
    return request.param, _image(t, seed=3), labels, n


def test_rim_profile_matches_true_silhouettes(family_scene):
    name, img, labels, n = family_scene
    rim = segment_lowres(img, PX, edge_profile="rim", edge_psf_nm=BLUR_NM)
    line = segment_lowres(img, PX)                 # the default t^2 line
    r_rim, r_line = _area_ratios(rim, labels), _area_ratios(line, labels)
    assert r_rim.size >= 7 and r_line.size == r_rim.size
    # measured: faceted 0.984 (t^2 line 0.855), ball unions 1.025 (t^2 line 0.894); a
    # gentler linear rise (1.4 nm per px, Otsu 7 px inside) gives 0.938: beyond the band
    assert 0.97 <= np.median(r_rim) <= 1.03, (name, np.median(r_rim))
    assert np.all(np.abs(r_rim - 1) < 0.09), (name, r_rim)
    assert np.median(r_line) < 0.96, (name, np.median(r_line))
    # the decisions are Otsu's; the records carry the rim fit
    assert [p.auto_reason for p in rim.particles] == [p.auto_reason for p in line.particles]
    prm = rim.parameters
    assert prm["edge_profile"] == "rim" and prm["edge_psf_nm"] == BLUR_NM
    assert prm["edge_fallback"] == 0 and prm["edge_rim_width_median_px"] > 0
    unc = np.array([p.edge_uncertainty_px for p in rim.particles if p.accepted])
    assert np.all((unc > 0) & (unc < 0.5))


def test_rim_fit_recovers_a_drawn_profile():
    """Samples of the blurred rim model itself: the offset, c and the amplitude come back,
    and the standard error matches the scatter over noise realisations."""
    rng = np.random.default_rng(0)
    xs = np.repeat(np.sqrt(np.arange(0, 50)) - 0.5, 30)           # EDT-like distances
    x = np.concatenate([-xs[xs < 4], xs[xs < 3]])
    n, true_off, c, a, psf = 40, 1.7, RIM_C[4], 0.09, 0.8
    g = np.interp(x + true_off, _Z, rim_tables(psf)[4])
    k = np.repeat(np.arange(n), x.size)
    tau = np.tile(a * g, n) + rng.normal(0, 0.03, k.size)
    off, se, amp, rc, cnt = fit_rim_profiles(k, np.tile(x, n), tau, np.zeros(n), n, psf_px=psf,
                                             max_offset_px=6.0, min_fit_px=20)
    assert np.all(cnt == x.size)
    assert abs(np.mean(off) - true_off) < 0.05
    assert 0.6 < np.std(off) / np.median(se) < 1.6
    assert np.median(rc) == pytest.approx(c, abs=0.31)
    assert np.median(amp) == pytest.approx(a, rel=0.1)
    # the unblurred model: zero outside, sqrt(d) - c deep inside
    assert rim_profile(-1.0, 1.2) == 0.0
    assert rim_profile(100.0, 0.0) == pytest.approx(10.0)


@pytest.mark.parametrize("kwargs", [dict(edge_profile="square"), dict(edge_psf_nm=-0.1),
                                    dict(edge_psf_nm=float("nan"))])
def test_bad_rim_parameters_raise(kwargs):
    img = np.random.default_rng(0).random((40, 40)).astype(np.float32)
    with pytest.raises(ParameterError):
        segment_lowres(img, PX, **kwargs)


def test_grouped_rim_fit_equals_one_particle_at_a_time():
    """All components in one call (grouped sums) against one call per component."""
    rng = np.random.default_rng(4)
    xs = np.sqrt(np.arange(0, 40)) - 0.5
    parts = []
    for i in range(6):
        x = np.concatenate([-xs[xs < 4], xs[xs < 3]])
        x = np.repeat(x, rng.integers(5, 30, x.size))
        g = np.interp(x + rng.uniform(0.5, 3.0), _Z, rim_tables(0.7)[rng.integers(0, len(RIM_C))])
        parts.append((x, 0.1 * g + rng.normal(0, 0.02, x.size) + 0.01 * i))
    k = np.concatenate([np.full(p[0].size, i) for i, p in enumerate(parts)])
    eps = 0.01 * np.arange(6)
    kw = dict(psf_px=0.7, max_offset_px=6.0, min_fit_px=20)
    together = fit_rim_profiles(k, np.concatenate([p[0] for p in parts]),
                                np.concatenate([p[1] for p in parts]), eps, 6, **kw)
    for i, (x, tau) in enumerate(parts):
        alone = fit_rim_profiles(np.zeros(x.size, int), x, tau, eps[i:i + 1], 1, **kw)
        for a, b in zip(together, alone):
            assert a[i] == pytest.approx(b[0], rel=1e-9, abs=1e-12), i
