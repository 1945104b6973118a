"""Tests of stereotwin.descriptors2d: analytic polygons, digitised shapes, numpy vs torch.

Tolerances for digitised shapes: by the argument in test_radial.py's docstring, the
radius function r of a digitised ellipse E (semi-axes a >= b) about its centre of mass c
lies pointwise between the radius functions about c of the scaled ellipses (1 -+ rho/b) E,
rho = sqrt(2)/2. d_min, d_max, area and the mean radius are monotone in r (for r >= 0), so
each descriptor of the measured r lies between the descriptor of those two analytic
radius functions. The test asserts that bracket (rigorous) and that the bracket itself is
close to the textbook value (2b, 2a, pi a b), so the statement "d_min ~ 2b" has a derived
tolerance.
"""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from stereotwin import descriptors2d as d2
from stereotwin.errors import ParameterError
from stereotwin.radial import centre_of_mass, radius_function
from stereotwin.tests.test_radial import RHO, ellipse_mask, ellipse_ray_radius

KEYS = ("mean_radius", "circumference", "centeredness", "d_min", "d_max", "elongation", "area")


def phis(kappa):
    return 2 * np.pi * np.arange(kappa) / kappa


# ---------------------------------------------------------------------------------------
# analytic radius functions
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("kappa", [4, 16, 128, 1024])
def test_circle_polygon(kappa):
    radius = 7.25
    r = np.full(kappa, radius)
    # regular kappa-gon inscribed in the circle: chord 2 R sin(pi/kappa) (the printed
    # 2R^2 (1 - cos(2 pi/kappa)) is the same number, written without cancellation)
    np.testing.assert_allclose(d2.circumference(r), 2 * kappa * radius * np.sin(np.pi / kappa), rtol=1e-12)
    np.testing.assert_allclose(
        d2.circumference(r, printed=True), kappa * (2 * radius * np.sin(np.pi / kappa)) ** 2, rtol=1e-12
    )
    np.testing.assert_allclose(d2.area(r), kappa / 2 * radius**2 * np.sin(2 * np.pi / kappa), rtol=1e-12)
    np.testing.assert_allclose(d2.mean_radius(r), radius, rtol=1e-12)
    assert d2.centeredness(r) == 0.0
    assert d2.min_diameter(r) == d2.max_diameter(r) == 2 * radius
    assert d2.elongation(r) == 1.0
    if kappa == 1024:  # the polygon converges to the circle
        np.testing.assert_allclose(d2.circumference(r), 2 * np.pi * radius, rtol=1e-5)
        np.testing.assert_allclose(d2.area(r), np.pi * radius**2, rtol=1e-5)


def test_offset_circle():
    # circle of radius R seen from a point at distance e along +col:
    # r(phi) = e cos phi + sqrt(R^2 - e^2 sin^2 phi), r(phi) - r(phi + pi) = 2 e cos phi,
    # r(phi) + r(phi + pi) = 2 sqrt(R^2 - e^2 sin^2 phi)
    radius, e, kappa = 10.0, 2.5, 64
    p = phis(kappa)
    r = e * np.cos(p) + np.sqrt(radius**2 - (e * np.sin(p)) ** 2)
    np.testing.assert_allclose(d2.centeredness(r), 2 * e * np.abs(np.cos(p[: kappa // 2])).sum(), rtol=1e-12)
    np.testing.assert_allclose(d2.max_diameter(r), 2 * radius, rtol=1e-12)
    np.testing.assert_allclose(d2.min_diameter(r), 2 * np.sqrt(radius**2 - e**2), rtol=1e-12)
    np.testing.assert_allclose(d2.elongation(r), np.sqrt(radius**2 - e**2) / radius, rtol=1e-12)
    # the polygon's vertices lie on the circle: same chords as a polygon with these angles
    pts = np.stack([r * np.cos(p), r * np.sin(p)], axis=1)
    chords = np.linalg.norm(pts - np.roll(pts, -1, axis=0), axis=1)
    np.testing.assert_allclose(d2.circumference(r), chords.sum(), rtol=1e-12)
    shoelace = 0.5 * np.sum(pts[:, 0] * np.roll(pts[:, 1], -1) - np.roll(pts[:, 0], -1) * pts[:, 1])
    np.testing.assert_allclose(d2.area(r), shoelace, rtol=1e-12)


def test_analytic_ellipse_function():
    # centred ellipse with axes on sampled angles: d_min = 2b, d_max = 2a exactly
    a, b, kappa = 12.0, 5.0, 128
    p = phis(kappa) - 3 * 2 * np.pi / kappa  # major axis at a sampled angle
    r = a * b / np.sqrt((b * np.cos(p)) ** 2 + (a * np.sin(p)) ** 2)
    np.testing.assert_allclose(d2.max_diameter(r), 2 * a, rtol=1e-12)
    np.testing.assert_allclose(d2.min_diameter(r), 2 * b, rtol=1e-12)
    np.testing.assert_allclose(d2.centeredness(r), 0.0, atol=1e-12)
    # inscribed polygon area: pi a b minus O(kappa^-2); for kappa = 128 below 0.1 %
    np.testing.assert_allclose(d2.area(r), np.pi * a * b, rtol=1e-3)
    assert d2.area(r) < np.pi * a * b


def test_batched_shapes_and_errors():
    rng = np.random.default_rng(0)
    r = rng.uniform(1, 5, (3, 4, 16))
    out = d2.describe(r)
    assert tuple(out) == KEYS == d2.DESCRIPTOR_NAMES
    for k in KEYS:
        assert isinstance(out[k], np.ndarray) and out[k].shape == (3, 4)
        np.testing.assert_allclose(out[k][1, 2], d2.describe(r[1, 2])[k], rtol=1e-14)
    one = d2.describe(r[0, 0])
    assert all(isinstance(v, np.ndarray) and v.shape == () for v in one.values())
    nm = d2.describe_nm(r)
    assert tuple(nm) == d2.DESCRIPTOR_NAMES_NM
    assert tuple(nm) == ("mean_radius_nm", "circumference_nm", "centeredness_nm", "d_min_nm",
                         "d_max_nm", "elongation", "area_nm2")
    np.testing.assert_array_equal(nm["area_nm2"], out["area"])
    printed = d2.describe_nm(r, printed_circumference=True)
    assert "circumference_printed_nm2" in printed and "circumference_nm" not in printed
    np.testing.assert_allclose(printed["circumference_printed_nm2"], d2.circumference(r, printed=True))
    # integer and list input
    np.testing.assert_allclose(d2.mean_radius([1, 2, 3, 4]), 2.5)
    with pytest.raises(ParameterError):
        d2.centeredness(np.ones(15))
    with pytest.raises(ParameterError):
        d2.describe(np.ones(7))
    with pytest.raises(ParameterError):
        d2.area(np.ones((3, 0)))


# ---------------------------------------------------------------------------------------
# digitised shapes through the radial representation
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "a, b, theta, centre",
    [
        (10.0, 10.0, 0.0, (20.3, 21.7)),  # discs at sub-pixel offsets
        (18.4, 18.4, 0.0, (30.5, 30.5)),
        (6.2, 6.2, 0.0, (12.0, 12.8)),
        (16.0, 8.0, 0.6, (25.4, 24.9)),  # rotated ellipses
        (22.0, 11.0, 2.2, (30.1, 31.6)),
        (14.0, 10.5, -1.1, (20.0, 20.5)),
    ],
)
def test_digitised_shape_descriptors(a, b, theta, centre):
    shape = (int(2 * centre[0]) + 2, int(2 * centre[1]) + 2)
    m = ellipse_mask(shape, centre, a, b, theta)
    c = np.array(centre_of_mass(m))
    kappa = 128  # the paper's evaluation resolution (Sec. 3)
    r = radius_function(m, kappa=kappa)
    p = phis(kappa)
    lam, mu = 1 - RHO / b, 1 + RHO / b
    lo = ellipse_ray_radius(c, centre, lam * a, lam * b, theta, p)
    hi = ellipse_ray_radius(c, centre, mu * a, mu * b, theta, p)
    assert np.all(lo <= r + 1e-9) and np.all(r <= hi + 1e-9)
    got, d_lo, d_hi = d2.describe(r), d2.describe(lo), d2.describe(hi)
    for k in ("mean_radius", "d_min", "d_max", "area"):
        # monotone in r (the circumference is not: the pixel staircase makes the sampled
        # radius function rough, and its polyline longer than either bound's)
        assert d_lo[k] - 1e-9 <= got[k] <= d_hi[k] + 1e-9, k
    # elongation between d_min_lo / d_max_hi and d_min_hi / d_max_lo
    assert d_lo["d_min"] / d_hi["d_max"] <= got["elongation"] <= min(1.0, d_hi["d_min"] / d_lo["d_max"])
    # the brackets hold the textbook values within the derived relative width rho/b
    # (plus the offset of c from the true centre and the angular sampling)
    delta = float(np.hypot(*(c - np.asarray(centre))))
    tol = RHO / b + delta / b + 1e-3
    assert abs(got["d_min"] / (2 * b) - 1) <= tol
    assert abs(got["d_max"] / (2 * a) - 1) <= tol
    assert abs(got["elongation"] / (b / a) - 1) <= 2 * tol
    assert abs(got["area"] / (np.pi * a * b) - 1) <= 2 * tol + 1e-3
    # centeredness of a centrally symmetric set: only the digitisation (<= 2 rho per pair)
    assert got["centeredness"] <= kappa / 2 * 2 * (RHO + delta)


# ---------------------------------------------------------------------------------------
# torch
# ---------------------------------------------------------------------------------------
def test_numpy_and_torch_agree():
    rng = np.random.default_rng(5)
    r = rng.uniform(2, 9, (6, 32))
    t = torch.tensor(r, dtype=torch.float64)
    out_np, out_t = d2.describe(r), d2.describe(t)
    for k in KEYS:
        assert isinstance(out_t[k], torch.Tensor) and out_t[k].dtype == torch.float64
        np.testing.assert_allclose(out_t[k].numpy(), out_np[k], rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(
        d2.circumference(t, printed=True).numpy(), d2.circumference(r, printed=True), rtol=1e-13
    )
    # float32 stays float32; integer tensors become float
    assert d2.area(t.float()).dtype == torch.float32
    assert d2.mean_radius(torch.arange(4)).item() == 1.5


@pytest.mark.parametrize("name", ["mean_radius", "circumference", "centeredness", "min_diameter",
                                  "max_diameter", "elongation", "area"])
def test_torch_gradcheck(name):
    fn = getattr(d2, name)
    g = torch.Generator().manual_seed(1)
    r = (torch.rand(3, 8, generator=g, dtype=torch.float64) * 5 + 1).requires_grad_(True)
    assert torch.autograd.gradcheck(fn, (r,), eps=1e-6, atol=1e-6)


def test_torch_circumference_gradient_finite_at_zero():
    r = torch.zeros(8, dtype=torch.float64, requires_grad=True)
    d2.circumference(r).backward()
    assert torch.isfinite(r.grad).all()
    # analytic gradient for a circle: d/dR of 2 kappa R sin(pi/kappa), split evenly
    r = torch.full((16,), 3.0, dtype=torch.float64, requires_grad=True)
    d2.circumference(r).backward()
    np.testing.assert_allclose(r.grad.numpy(), 2 * np.sin(np.pi / 16), rtol=1e-12)


def test_numpy_path_does_not_import_torch():
    code = (
        "import sys, numpy as np; import stereotwin.descriptors2d as d;"
        "d.describe(np.ones((2, 16))); d.describe_nm([1.0, 2.0, 3.0, 4.0]);"
        "assert 'torch' not in sys.modules, 'torch was imported'"
    )
    root = Path(__file__).resolve().parents[2]
    env = {**os.environ, "PYTHONPATH": str(root)}
    subprocess.run([sys.executable, "-c", code], check=True, cwd=root, env=env)
