"""Tests of stereotwin.radial (eq:rtwod_measured) against analytic answers and brute force.

Geometry used for the tolerances. The nearest-pixel extension of a mask is the union U of
the closed unit squares of its foreground pixels (pixel (i, j) centred at (i, j)). Let a
mask be the digitisation of a convex set E (pixel in the mask iff its centre lies in E),
and rho = sqrt(2)/2 the half-diagonal of a pixel. Then

* U is contained in the dilation E + B(rho): every point of a square is within rho of the
  square's centre, which lies in E;
* U contains the erosion E - B(rho): a point whose rho-ball lies in E rounds to a pixel
  centre within rho of it, hence in E.

For an ellipse E with semi-axes a >= b (and a disc, a = b = R), B(rho) is inside
(rho / b) E, so (1 - rho/b) E  is inside  E - B(rho)  and  E + B(rho)  is inside
(1 + rho/b) E (convexity: lam E + (1 - lam) E = E). Hence, for a ray origin c inside the
inner ellipse, the radius function of U about c lies between the (exact, quadratic-root)
radius functions about c of the two scaled ellipses. For a disc these are discs of radius
R -+ rho: the bound is r in [R - rho - |c - c0|, R + rho + |c - c0|]. Note that R - 0.5 is
*not* a valid lower bound: on a diagonal ray the sup can stop at a pixel corner
sqrt(2)/2 inside R (``test_lower_bound_is_tight_on_diagonal``).
"""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from stereotwin.errors import ParameterError
from stereotwin.radial import (
    BASE_KAPPA,
    RadialSet,
    centre_of_mass,
    radius_function,
    radius_functions,
    radius_functions_at,
)

RHO = np.sqrt(2.0) / 2.0


# ---------------------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------------------
def ellipse_mask(shape, centre, a, b, theta):
    """Pixels whose centre lies in the closed ellipse (semi-axes a, b; major axis at
    angle theta from +col towards +row)."""
    rr, cc = np.mgrid[: shape[0], : shape[1]].astype(float)
    dr, dc = rr - centre[0], cc - centre[1]
    u = dc * np.cos(theta) + dr * np.sin(theta)
    v = -dc * np.sin(theta) + dr * np.cos(theta)
    return (u / a) ** 2 + (v / b) ** 2 <= 1.0


def ellipse_ray_radius(origin, centre, a, b, theta, phi):
    """Exact distance from ``origin`` (inside) to the ellipse boundary along phi."""
    d_row, d_col = np.sin(phi), np.cos(phi)
    pr, pc = origin[0] - centre[0], origin[1] - centre[1]
    # coordinates along the axes
    pu = pc * np.cos(theta) + pr * np.sin(theta)
    pv = -pc * np.sin(theta) + pr * np.cos(theta)
    du = d_col * np.cos(theta) + d_row * np.sin(theta)
    dv = -d_col * np.sin(theta) + d_row * np.cos(theta)
    qa = (du / a) ** 2 + (dv / b) ** 2
    qb = 2 * (pu * du / a**2 + pv * dv / b**2)
    qc = (pu / a) ** 2 + (pv / b) ** 2 - 1.0
    assert np.all(qc < 0)
    return (-qb + np.sqrt(qb**2 - 4 * qa * qc)) / (2 * qa)


def brute_force(mask, centre, phis, step=1e-3, r_max=None):
    """Fine march with half-up rounding: last r on the ray (step ``step``) in the mask."""
    if r_max is None:
        r_max = float(np.hypot(*mask.shape)) + 2
    t = np.arange(0.0, r_max, step)
    out = np.zeros(len(phis))
    for k, phi in enumerate(phis):
        r = np.floor(centre[0] + t * np.sin(phi) + 0.5).astype(int)
        c = np.floor(centre[1] + t * np.cos(phi) + 0.5).astype(int)
        ok = (r >= 0) & (r < mask.shape[0]) & (c >= 0) & (c < mask.shape[1])
        z = np.zeros(t.size, bool)
        z[ok] = mask[r[ok], c[ok]]
        hit = np.flatnonzero(z)
        out[k] = t[hit[-1]] if hit.size else 0.0
    return out


# ---------------------------------------------------------------------------------------
# radius_function
# ---------------------------------------------------------------------------------------
def test_centre_of_mass_of_rectangle():
    m = np.zeros((20, 30), bool)
    m[3:8, 10:21] = True  # rows 3..7, cols 10..20
    assert centre_of_mass(m) == (5.0, 15.0)
    with pytest.raises(ParameterError):
        centre_of_mass(np.zeros((4, 4)))


def test_small_blocks_exact_values():
    # 1 x 3 bar centred on pixel (5, 5): closed squares span cols 3.5..6.5, rows 4.5..5.5
    m = np.zeros((11, 11), bool)
    m[5, 4:7] = True
    r = radius_function(m, kappa=4)
    np.testing.assert_allclose(r, [1.5, 0.5, 1.5, 0.5], atol=1e-12)
    # ray exactly through the corner (5.5, 6.5)
    phi = np.arctan2(0.5, 1.5)
    r = radius_function(m, kappa=1, phase=phi)
    np.testing.assert_allclose(r, [np.hypot(0.5, 1.5)], atol=1e-12)
    # rays along the bar's lower edge (row 5.5) from a centre on that edge: closed squares
    # count the edge as foreground, so both reach the bar's ends; sideways 0.5 and 0.0
    r = radius_function(m, kappa=4, centre=(5.5, 5.0))
    np.testing.assert_allclose(r, [1.5, 0.0, 1.5, 1.0], atol=1e-12)
    # 2 x 2 block: centre (5.5, 5.5) on the common corner; axis rays run along pixel edges
    m = np.zeros((11, 11), bool)
    m[5:7, 5:7] = True
    r = radius_function(m, kappa=8)
    expected = np.where(np.arange(8) % 2 == 0, 1.0, np.sqrt(2.0))
    np.testing.assert_allclose(r, expected, atol=1e-12)


def test_lower_bound_is_tight_on_diagonal():
    # Disc about an integer centre with R just below sqrt(2) (k + 1), k = 6: the diagonal
    # pixel (k+1, k+1) is outside, so the 45 degree ray stops at the corner
    # (k + 1/2, k + 1/2), a distance sqrt(2) (k + 1/2) = R - sqrt(2)/2 + eps.
    k, eps = 6, 1e-3
    radius = np.sqrt(2.0) * (k + 1) - eps
    m = ellipse_mask((41, 41), (20, 20), radius, radius, 0.0)
    r = radius_function(m, kappa=8)
    np.testing.assert_allclose(r[1], np.sqrt(2.0) * (k + 0.5), atol=1e-9)
    assert r[1] < radius - 0.5


@pytest.mark.parametrize(
    "radius, centre",
    [(3.0, (10.0, 10.0)), (7.3, (20.25, 19.6)), (12.5, (30.5, 30.5)), (20.7, (40.13, 41.71))],
)
def test_disc_bounds(radius, centre):
    shape = (int(2 * centre[0]) + 2, int(2 * centre[1]) + 2)
    m = ellipse_mask(shape, centre, radius, radius, 0.0)
    c = np.array(centre_of_mass(m))
    phi = 2 * np.pi * np.arange(BASE_KAPPA) / BASE_KAPPA
    r = radius_function(m)
    # bounds of the module docstring: radius functions about c of discs R -+ rho about c0
    lo = ellipse_ray_radius(c, centre, radius - RHO, radius - RHO, 0.0, phi)
    hi = ellipse_ray_radius(c, centre, radius + RHO, radius + RHO, 0.0, phi)
    assert np.all(r >= lo - 1e-9) and np.all(r <= hi + 1e-9)
    delta = np.hypot(*(c - np.asarray(centre)))
    assert np.all(np.abs(r - radius) <= RHO + delta + 1e-9)


@pytest.mark.parametrize(
    "a, b, theta, centre",
    [(14.0, 7.0, 0.3, (25.3, 24.8)), (20.0, 12.0, 1.9, (30.0, 30.5)), (9.5, 9.0, -0.7, (15.4, 16.2))],
)
def test_ellipse_pointwise_bounds(a, b, theta, centre):
    shape = (int(2 * centre[0]) + 2, int(2 * centre[1]) + 2)
    m = ellipse_mask(shape, centre, a, b, theta)
    c = np.array(centre_of_mass(m))
    kappa = 256
    phi = 2 * np.pi * np.arange(kappa) / kappa
    r = radius_function(m, kappa=kappa)
    lam, mu = 1 - RHO / b, 1 + RHO / b
    lo = ellipse_ray_radius(c, centre, lam * a, lam * b, theta, phi)
    hi = ellipse_ray_radius(c, centre, mu * a, mu * b, theta, phi)
    assert np.all(r >= lo - 1e-9) and np.all(r <= hi + 1e-9)


def test_exact_against_brute_force_march():
    # Non-convex blobs with a hole and a detached piece, arbitrary centres and phases.
    rng = np.random.default_rng(7)
    step = 1e-3
    m = ellipse_mask((48, 52), (24.3, 25.1), 15.0, 10.0, 0.4)
    m &= ~ellipse_mask((48, 52), (22.0, 28.0), 4.0, 3.0, 0.0)  # hole
    m[5:9, 20:45] = True  # bar
    m[40:43, 3:6] = True  # detached piece
    m |= rng.random(m.shape) < 0.02  # speckle
    for centre, phase in [(None, 0.0), (None, 0.37), ((20.0, 20.0), 1.234), ((3.2, 47.9), 0.01)]:
        c = centre_of_mass(m) if centre is None else centre
        kappa = 96
        r = radius_function(m, kappa=kappa, centre=centre, phase=phase)
        phis = phase + 2 * np.pi * np.arange(kappa) / kappa
        bf = brute_force(m, c, phis, step=step)
        # the march finds the last sample on the ray inside U: sup - step < march <= sup
        # (the sup's final run of foreground is longer than step for all these rays)
        assert np.all(r - bf >= -1e-9), (r - bf).min()
        assert np.all(r - bf <= step + 1e-9), (r - bf).max()


def test_empty_ray_is_zero_and_errors():
    # C-shape whose centre of mass lies in the opening: rays through the gap that meet no
    # foreground give 0 by convention.
    m = np.zeros((21, 21), bool)
    m[2, 2:19] = True
    r = radius_function(m, kappa=4, centre=(10.0, 10.0))
    assert r[0] == 0.0 and r[1] == 0.0 and r[2] == 0.0  # +col, +row, -col miss the bar
    np.testing.assert_allclose(r[3], 10.0 - 1.5, atol=1e-12)  # -row reaches row 1.5
    with pytest.raises(ParameterError):
        radius_function(np.zeros((5, 5)))
    with pytest.raises(ParameterError):
        radius_function(m, kappa=0)
    with pytest.raises(ParameterError):
        radius_function(np.ones(5))


# ---------------------------------------------------------------------------------------
# radius_functions
# ---------------------------------------------------------------------------------------
def _scene():
    rng = np.random.default_rng(3)
    lab = np.zeros((90, 100), np.int32)
    k = 0
    for i, cy in enumerate((15.2, 45.7, 76.1)):
        for j, cx in enumerate((15.0, 48.3, 83.9)):
            k += 1
            a, b = rng.uniform(6, 13), rng.uniform(5, 9)
            lab[ellipse_mask(lab.shape, (cy, cx), max(a, b), min(a, b), rng.uniform(0, 3))] = 7 * k
    # two touching particles and one cut by the image border
    lab[40:50, 0:6] = 100
    lab[40:50, 6:9] = 101
    return lab


def test_radius_functions_match_single_particle():
    lab = _scene()
    kappa = 128
    rs = radius_functions(lab, kappa=kappa, pixel_size_nm=0.678)
    ids = np.unique(lab[lab > 0])
    np.testing.assert_array_equal(rs.ids, ids)
    assert rs.radii_px.shape == (ids.size, kappa) and rs.pixel_size_nm == 0.678
    for p, lbl in enumerate(ids):
        m = lab == lbl
        np.testing.assert_allclose(rs.centres_px[p], centre_of_mass(m), atol=1e-9)
        np.testing.assert_allclose(rs.radii_px[p], radius_function(m, kappa=kappa), atol=1e-9)
    sub = radius_functions(lab, ids=[101, 7], kappa=kappa)
    np.testing.assert_array_equal(sub.ids, [101, 7])
    np.testing.assert_allclose(sub.radii_px, rs.select([101, 7]).radii_px, atol=0)
    with pytest.raises(ParameterError):
        radius_functions(lab, ids=[5])  # not present
    with pytest.raises(ParameterError):
        radius_functions(lab.astype(float))


def test_radius_functions_at_per_particle_phase():
    lab = _scene()
    ids = np.unique(lab[lab > 0])
    rng = np.random.default_rng(4)
    phase = rng.uniform(-np.pi, np.pi, ids.size)
    got = radius_functions_at(lab, phase, kappa=16)
    for p, lbl in enumerate(ids):
        np.testing.assert_allclose(
            got[p], radius_function(lab == lbl, kappa=16, phase=phase[p]), atol=1e-9
        )
    # scalar phase; and the base set resampled at the same phase agrees to the
    # interpolation error (bounded by the radius variation over one base step, ~1 px at
    # a pixel corner; typically far below)
    rs = radius_functions(lab)
    lit = radius_functions_at(lab, 0.3, kappa=16)
    itp = rs.sample(16, phase=0.3)
    assert np.abs(itp - lit).max() < 1.0 and np.median(np.abs(itp - lit)) < 0.05
    with pytest.raises(ParameterError):
        radius_functions_at(lab, np.zeros(3))


def test_speed_many_particles():
    # ~200 particles of ~40 px diameter at kappa = 1024 (a short run; the full 4096^2
    # benchmark is in docs/radial.md). Target: >= 1,000 particles/s on one core; assert a
    # margin of 4x below it so a loaded shared machine does not fail the test.
    import time

    rng = np.random.default_rng(0)
    tile = 64
    n_side = 14
    lab = np.zeros((tile * n_side, tile * n_side), np.int32)
    rr, cc = np.mgrid[:tile, :tile]
    for k in range(n_side * n_side):
        i, j = divmod(k, n_side)
        rad = rng.uniform(16, 24)
        cy, cx = 32 + rng.uniform(-3, 3), 32 + rng.uniform(-3, 3)
        disc = (rr - cy) ** 2 + (cc - cx) ** 2 <= rad**2
        lab[i * tile:(i + 1) * tile, j * tile:(j + 1) * tile][disc] = k + 1
    radius_functions(lab[:tile, :tile])  # warm-up
    t0 = time.perf_counter()
    rs = radius_functions(lab)
    dt = time.perf_counter() - t0
    assert len(rs) == n_side * n_side
    assert len(rs) / dt > 250, f"{len(rs) / dt:.0f} particles/s"


# ---------------------------------------------------------------------------------------
# RadialSet
# ---------------------------------------------------------------------------------------
def _set(p=5, k=BASE_KAPPA, seed=0, pixel_size_nm=0.5):
    rng = np.random.default_rng(seed)
    return RadialSet(
        ids=np.arange(1, p + 1) * 3,
        centres_px=rng.uniform(0, 100, (p, 2)),
        radii_px=rng.uniform(5, 20, (p, k)),
        pixel_size_nm=pixel_size_nm,
    )


def test_sample_phase_zero_is_exact_lookup():
    rs = _set()
    for kappa in (16, 128, 1024):
        s = rs.sample(kappa)
        np.testing.assert_array_equal(s, rs.radii_px[:, :: BASE_KAPPA // kappa])


def test_sample_interpolates_periodically():
    rs = _set(p=3, k=64)
    step = 2 * np.pi / 64
    # a phase of whole base steps is a cyclic shift
    s = rs.sample(64, phase=5 * step)
    np.testing.assert_allclose(s, np.roll(rs.radii_px, -5, axis=1), atol=1e-12)
    # half a step is the mean of neighbours, including across the wrap-around
    s = rs.sample(64, phase=np.array([0.5, -0.5, 63.5]) * step)
    base = rs.radii_px
    np.testing.assert_allclose(s[0], 0.5 * (base[0] + np.roll(base[0], -1)), atol=1e-12)
    np.testing.assert_allclose(s[1], 0.5 * (base[1] + np.roll(base[1], 1)), atol=1e-12)
    np.testing.assert_allclose(s[2], 0.5 * (np.roll(base[2], 1) + base[2]), atol=1e-12)
    # a smooth function is reproduced to the linear-interpolation error h^2 max|r''| / 8
    k = BASE_KAPPA
    phi = 2 * np.pi * np.arange(k) / k
    smooth = RadialSet([1], [[0, 0]], (10 + 2 * np.cos(3 * phi))[None], None)
    ph = 0.1234
    got = smooth.sample(50, phase=ph)[0]
    want = 10 + 2 * np.cos(3 * (ph + 2 * np.pi * np.arange(50) / 50))
    assert np.abs(got - want).max() <= (2 * np.pi / k) ** 2 * 18 / 8 + 1e-12
    with pytest.raises(ParameterError):
        rs.sample(16, phase=np.zeros(2))


def test_random_batch_deterministic_and_uniform_rotation():
    k = BASE_KAPPA
    phi = 2 * np.pi * np.arange(k) / k
    # particle whose rotation can be read off its first Fourier coefficient
    rs = RadialSet([1, 2], [[0, 0], [0, 0]], np.stack([10 + np.cos(phi), 10 + np.cos(phi)]), 1.0)
    a = rs.random_batch(2000, 32, np.random.default_rng(11))
    b = rs.random_batch(2000, 32, np.random.default_rng(11))
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, rs.random_batch(2000, 32, np.random.default_rng(12)))
    radii, rows, alpha = rs.random_batch(2000, 32, np.random.default_rng(11), return_draws=True)
    np.testing.assert_array_equal(radii, a)
    # rotated function r(phi - alpha) = 10 + cos(phi - alpha): its first DFT coefficient
    # has argument -alpha (numpy's sign convention) -> recover alpha from the output
    alpha_hat = np.mod(-np.angle(np.fft.rfft(radii, axis=1)[:, 1]), 2 * np.pi)
    err = np.angle(np.exp(1j * (alpha_hat - alpha)))
    assert np.abs(err).max() < 1e-4  # interpolation error of the base only
    # KS test against U[0, 2 pi) with a fixed seed (deterministic); p > 0.01
    assert stats.kstest(alpha_hat / (2 * np.pi), "uniform").pvalue > 0.01
    # particles drawn uniformly with replacement
    assert set(np.unique(rows)) == {0, 1}
    assert stats.binomtest(int((rows == 0).sum()), rows.size, 0.5).pvalue > 0.01


def test_units_concat_select_save_load(tmp_path):
    s1 = _set(p=3, seed=1, pixel_size_nm=0.5)
    s2 = _set(p=2, seed=2, pixel_size_nm=1.0)
    np.testing.assert_allclose(s1.to_nm(), s1.radii_px * 0.5)
    both = RadialSet.concat([s1, s2], reference_pixel_size_nm=0.25)
    assert both.pixel_size_nm == 0.25 and len(both) == 5
    np.testing.assert_allclose(both.radii_px[:3], s1.radii_px * 2.0)
    np.testing.assert_allclose(both.radii_px[3:], s2.radii_px * 4.0)
    np.testing.assert_allclose(both.to_nm(), np.concatenate([s1.to_nm(), s2.to_nm()]))
    np.testing.assert_array_equal(both.source, [0, 0, 0, 1, 1])
    with pytest.raises(ParameterError):
        both.select([3])  # ids repeat across images
    with pytest.raises(ParameterError):
        RadialSet.concat([s1, _set(p=1, pixel_size_nm=None)], 1.0)
    with pytest.raises(ParameterError):
        RadialSet.concat([s1, _set(p=1, k=16)], 1.0)
    with pytest.raises(ParameterError):
        _set(pixel_size_nm=None).to_nm()

    sel = s1.select([9, 3])
    np.testing.assert_array_equal(sel.ids, [9, 3])
    np.testing.assert_array_equal(sel.radii_px, s1.radii_px[[2, 0]])
    with pytest.raises(ParameterError):
        s1.select([4])

    for obj in (both, _set(p=2, pixel_size_nm=None)):
        path = tmp_path / "set.npz"
        obj.save(path)
        back = RadialSet.load(path)
        np.testing.assert_array_equal(back.ids, obj.ids)
        np.testing.assert_array_equal(back.radii_px, obj.radii_px)
        np.testing.assert_array_equal(back.centres_px, obj.centres_px)
        assert back.pixel_size_nm == obj.pixel_size_nm
        if obj.source is None:
            assert back.source is None
        else:
            np.testing.assert_array_equal(back.source, obj.source)


def test_radial_does_not_import_torch():
    code = (
        "import sys, numpy as np; import stereotwin.radial as r;"
        "m = np.zeros((9, 9), bool); m[3:6, 3:6] = True; r.radius_function(m, kappa=16);"
        "r.radius_functions(m.astype(int)).random_batch(4, 16, 0);"
        "assert 'torch' not in sys.modules"
    )
    root = Path(__file__).resolve().parents[2]
    env = {**os.environ, "PYTHONPATH": str(root)}
    subprocess.run([sys.executable, "-c", code], check=True, cwd=root, env=env)
