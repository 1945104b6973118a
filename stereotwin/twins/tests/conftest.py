"""Shared helpers for the twins tests: analytic hulls and a duck-typed hull model."""

import numpy as np
import pytest


def ellipsoid_radius_fn(a, b, c):
    """Radius function of the ellipsoid x^2/a^2 + y^2/b^2 + z^2/c^2 = 1 (nm), directions xyz."""

    def fn(d):
        d = np.asarray(d, float)
        return 1.0 / np.sqrt(d[..., 0] ** 2 / a**2 + d[..., 1] ** 2 / b**2 + d[..., 2] ** 2 / c**2)

    return fn


def bumpy_radius_fn(r0=3.0, amp=0.15):
    """A smooth, non-convex star-shaped body (low-order harmonics), nm."""

    def fn(d):
        x, y, z = d[..., 0], d[..., 1], d[..., 2]
        return r0 * (1.0 + amp * (x * x - y * y) + amp * 3.0 * x * y * z + 0.5 * amp * z)

    return fn


class EllipsoidHullModel:
    """Duck-typed hull model: random ellipsoids, coefficients (n, 49) with the three
    semi-axes (nm) in the first three entries (the rest zero). Radii by ``radius_fn``."""

    pixel_size_nm = 0.678

    def __init__(self, mean_radius_nm=3.0, spread=0.12):
        self.mean_radius_nm = mean_radius_nm
        self.spread = spread

    def sample_coefficients_nm(self, n, seed):
        rng = np.random.default_rng(seed)
        c = np.zeros((n, 49))
        c[:, :3] = self.mean_radius_nm * np.exp(self.spread * rng.standard_normal((n, 3)))
        return c

    def radius_fn(self, coefficients_nm):
        a, b, c = np.asarray(coefficients_nm)[:3]
        return ellipsoid_radius_fn(a, b, c)

    def radius_nm(self, coefficients_nm, directions):
        co = np.atleast_2d(coefficients_nm)
        return np.stack([self.radius_fn(ci)(directions) for ci in co])


@pytest.fixture
def hull_model():
    return EllipsoidHullModel()
