"""Spherical harmonics, rotations, hull radii and volumes against analytic answers."""

import math

import numpy as np
import pytest
import scipy.special as sp
import torch

from stereotwin.hull.harmonics import LM, N_COEFFS, directions_from_angles, real_sph_harm, sh_index
from stereotwin.hull.hulls import (SphereQuadrature, ball_coefficients, enclosed_volume,
                                   negative_radius_fraction, radius_from_coefficients)
from stereotwin.hull.rotations import (CoefficientRotator, EulerCoefficientRotator, euler_matrix,
                                       fibonacci_sphere, random_rotations, rotate_directions)


def _random_angles(n, seed=0):
    rng = np.random.default_rng(seed)
    return rng.uniform(0, 2 * np.pi, n), np.arccos(rng.uniform(-1, 1, n))


def test_orthonormal_by_quadrature_float64():
    # Products of two degree-<=6 harmonics have degree <= 12: a 16 x 32 Gauss-Legendre x
    # uniform rule integrates them exactly, so only rounding (~1e-15) remains.
    q = SphereQuadrature(16, 32)
    gram = (q.basis * q.weights[:, None]).t() @ q.basis
    assert gram.dtype == torch.float64
    assert torch.allclose(gram, torch.eye(N_COEFFS, dtype=torch.float64), atol=1e-8, rtol=0)


def test_matches_scipy_with_condon_shortley_phase():
    phi, theta = _random_angles(200)
    d = directions_from_angles(torch.tensor(phi), torch.tensor(theta))
    ours_cs = real_sph_harm(d, condon_shortley=True).numpy()
    ours = real_sph_harm(d).numpy()
    for k, (l, m) in enumerate(LM):
        c = sp.sph_harm_y(l, abs(m), theta, phi)  # complex, with the (-1)^m phase
        ref = c.real if m == 0 else math.sqrt(2) * (c.real if m > 0 else c.imag)
        np.testing.assert_allclose(ours_cs[:, k], ref, atol=1e-12)
        # default: no Condon-Shortley phase, i.e. odd |m| flips sign
        np.testing.assert_allclose(ours[:, k], ref * (-1) ** abs(m), atol=1e-12)


def test_printed_formula_low_degrees():
    # def.sph.har without the (-1)^m phase: P_1^1 = sin(theta) >= 0.
    phi, theta = _random_angles(50, 1)
    d = directions_from_angles(torch.tensor(phi), torch.tensor(theta))
    y = real_sph_harm(d).numpy()
    np.testing.assert_allclose(y[:, sh_index(0, 0)], 1 / math.sqrt(4 * math.pi), atol=1e-15)
    np.testing.assert_allclose(y[:, sh_index(1, 1)],
                               math.sqrt(3 / (4 * math.pi)) * np.sin(theta) * np.cos(phi), atol=1e-14)
    np.testing.assert_allclose(y[:, sh_index(2, -2)],
                               math.sqrt(15 / (16 * math.pi)) * np.sin(theta) ** 2 * np.sin(2 * phi),
                               atol=1e-14)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_dtype_device_batching_and_poles(dtype):
    devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    ref = real_sph_harm(fibonacci_sphere(30).reshape(5, 6, 3))
    for dev in devices:
        d = fibonacci_sphere(30, dtype).reshape(5, 6, 3).to(dev)
        y = real_sph_harm(d)
        assert y.shape == (5, 6, N_COEFFS) and y.dtype == dtype and y.device.type == dev
        tol = 1e-6 if dtype == torch.float32 else 1e-13
        assert torch.allclose(y.cpu().double(), ref, atol=tol)
    # at the poles only m = 0 survives, with value sqrt((2l+1)/4pi) (+-1)^l
    y = real_sph_harm(torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]], dtype=torch.float64))
    for k, (l, m) in enumerate(LM):
        want = math.sqrt((2 * l + 1) / (4 * math.pi)) if m == 0 else 0.0
        assert abs(y[0, k] - want) < 1e-13 and abs(y[1, k] - want * (-1) ** l) < 1e-13


def test_negative_theta_is_the_point_across_the_pole():
    phi = torch.tensor([0.3, 2.0], dtype=torch.float64)
    a = directions_from_angles(phi, torch.tensor(-math.pi / 8, dtype=torch.float64))
    b = directions_from_angles(phi + math.pi, torch.tensor(math.pi / 8, dtype=torch.float64))
    assert torch.allclose(a, b, atol=1e-15)


def test_ball_radius_and_volume():
    radius = 7.5
    a = ball_coefficients(radius)
    r = radius_from_coefficients(a, fibonacci_sphere(100))
    assert torch.allclose(r, torch.full_like(r, radius), atol=1e-12)
    v = float(enclosed_volume(a))
    assert abs(v / (4 / 3 * math.pi * radius ** 3) - 1) < 1e-4
    assert float(negative_radius_fraction(a)) == 0.0


def test_volume_exact_for_positive_hull_and_clamped_rule():
    gen = torch.Generator().manual_seed(3)
    a = 0.3 * torch.randn(4, N_COEFFS, generator=gen, dtype=torch.float64)
    a[:, 0] = 20.0  # positive everywhere: r^3 has degree 18, integrated exactly
    fine = SphereQuadrature(96, 192)
    assert torch.allclose(enclosed_volume(a), enclosed_volume(a, quadrature=fine), rtol=1e-12)
    # r = A + B cos(theta) with A = c0 / sqrt(4 pi), B = c1 sqrt(3 / 4 pi): negative below
    # z0 = -A / B. Share of the sphere: (1 + z0) / 2; clamped volume:
    # (1/3) int max(r,0)^3 = (2 pi / 3) int_{z0}^{1} (A + B z)^3 dz = (2 pi / 3) (A + B)^4 / (4 B).
    c0, c1 = 10.0, 12.0
    coef = torch.zeros(N_COEFFS, dtype=torch.float64)
    coef[sh_index(0, 0)], coef[sh_index(1, 0)] = c0, c1
    A, B = c0 / math.sqrt(4 * math.pi), c1 * math.sqrt(3 / (4 * math.pi))
    z0 = -A / B
    # the share is resolved to the quadrature's node spacing in cos(theta) (~0.1 at 24 nodes)
    assert abs(float(negative_radius_fraction(coef, quadrature=fine)) - (1 + z0) / 2) < 0.01
    v_exact = 2 * math.pi / 3 * (A + B) ** 4 / (4 * B)
    # the clamped integrand has a kink at z0; 1e-4 relative is the volume accuracy
    assert abs(float(enclosed_volume(coef)) / v_exact - 1) < 1e-4


def test_rotations_are_proper_and_uniform():
    gen = torch.Generator().manual_seed(0)
    rot = random_rotations(20000, generator=gen)
    eye = torch.eye(3, dtype=torch.float64)
    assert torch.allclose(rot @ rot.transpose(1, 2), eye.expand_as(rot), atol=1e-12)
    assert torch.allclose(torch.linalg.det(rot), torch.ones(20000, dtype=torch.float64))
    z = rot[:, :, 2]  # image of e_z: uniform on the sphere, so E z = 0, E z_i^2 = 1/3
    # standard errors: sqrt(1/3 / n) = 0.004 and sqrt(4/45 / n) = 0.0021; 5 sigma
    assert z.mean(0).abs().max() < 0.02 and ((z ** 2).mean(0) - 1 / 3).abs().max() < 0.011
    al, be, ga = EulerCoefficientRotator.draw(20000, gen)
    ze = euler_matrix(al, be, ga)[:, :, 2]
    assert ze.mean(0).abs().max() < 0.02 and ((ze ** 2).mean(0) - 1 / 3).abs().max() < 0.011


def test_coefficient_rotation_equals_rotated_evaluation():
    gen = torch.Generator().manual_seed(1)
    a = torch.randn(6, N_COEFFS, generator=gen, dtype=torch.float64)
    u = fibonacci_sphere(300)
    rot = random_rotations(6, generator=gen)
    direct = torch.einsum("nmk,nk->nm", real_sph_harm(rotate_directions(rot, u)), a)
    cr = CoefficientRotator()
    assert cr.condition_number < 3.0
    assert torch.allclose(radius_from_coefficients(cr.rotate(a, rot), u), direct, atol=1e-11)
    er = EulerCoefficientRotator()
    al, be, ga = er.draw(6, gen)
    direct_e = torch.einsum("nmk,nk->nm",
                            real_sph_harm(rotate_directions(euler_matrix(al, be, ga), u)), a)
    assert torch.allclose(er.rotate(a, al, be, ga) @ real_sph_harm(u).t(), direct_e, atol=1e-11)
