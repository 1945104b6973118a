"""A known random field of hulls with correlated coefficients, for recovery tests.

Stereological recovery (docs/hull.md) needs a ground truth the fit never sees directly:
hulls are drawn from this field, rendered, segmented and fitted, and the fitted model is
compared with held-out truth hulls.

The field (all lengths in nm):

    a_00 = sqrt(4 pi) R,          log R ~ N(log median_radius_nm, sigma_log^2)
    (a_lm / a_00)_{l >= 1} = S C^(1/2) Z,      Z ~ N(0, I_48)

with a fixed degree-dependent scale ``S = diag(s_l)`` (default ``s_1..s_6 = 0.015, 0.08,
0.015, 0.005, 0.002, 0.001``: elongated ellipsoid-like bodies, mean projected elongation
0.73, with small bumps) and a fixed, non-diagonal
correlation matrix ``C`` built from ``n_factors`` seeded random factors (``C = normalise(W W^T +
I)``), so the coefficients are neither independent nor identically distributed. Shape
scales with size (higher-order coefficients are proportional to ``a_00``), so the field is
scale-mixture-like and size and absolute roughness are correlated. 0.05 % of the hulls
have a (tiny) region of negative radius.

Why these scales: the hull model includes the roughness penalty ``l5`` (``rou.los.ter``,
2 LR px), i.e. the paper's hull class is smooth and fine surface detail belongs to the
sphere-packing stage. A truth with stronger high degrees (``0.02, 0.09, 0.045, 0.022, 0.011,
0.007``) has ``l5 = 3.8`` on its own (26 % of the grid points above the threshold); fitted
to it, the generator removed degrees 3-6 (17x less power at l = 3), inflated ``a_00`` by 8 %
and overestimated volumes by 20-35 % (docs/hull.md). The default field has ``l5 = 0.28``,
inside the model's class.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .harmonics import L_MAX, N_COEFFS

__all__ = ["CorrelatedHullField"]


@dataclass(frozen=True)
class CorrelatedHullField:
    """A lognormal-size, correlated-shape random field of hull coefficients.

    Attributes
    ----------
    median_radius_nm : float
        Median of ``R = a_00 / sqrt(4 pi)`` (the radius of the ball with the same ``a_00``).
    sigma_log : float
        Standard deviation of ``log R``.
    degree_scales : tuple of 6 float
        ``s_1..s_6``, standard deviations of ``a_lm / a_00`` per degree.
    n_factors : int
        Rank of the random factor part of the correlation matrix.
    structure_seed : int
        Seeds the correlation matrix (fixed per field, not per draw).
    """

    median_radius_nm: float = 12.0
    sigma_log: float = 0.2
    degree_scales: tuple = (0.015, 0.08, 0.015, 0.005, 0.002, 0.001)
    n_factors: int = 6
    structure_seed: int = 20241212

    def scale_vector(self) -> np.ndarray:
        """``s_l`` for each of the 48 coefficients with ``l >= 1``, in basis order."""
        return np.array([self.degree_scales[l - 1] for l in range(1, L_MAX + 1)
                         for _ in range(2 * l + 1)])

    def correlation(self) -> np.ndarray:
        """The fixed ``(48, 48)`` correlation matrix ``C``."""
        rng = np.random.default_rng(self.structure_seed)
        w = rng.standard_normal((N_COEFFS - 1, self.n_factors))
        cov = w @ w.T + np.eye(N_COEFFS - 1)
        d = np.sqrt(np.diag(cov))
        return cov / np.outer(d, d)

    def covariance_shape(self) -> np.ndarray:
        """Covariance ``S C S`` of ``a_lm / a_00`` (``l >= 1``), ``(48, 48)``."""
        s = self.scale_vector()
        return self.correlation() * np.outer(s, s)

    def sample_coefficients_nm(self, n: int, seed: int) -> np.ndarray:
        """``n`` coefficient vectors in nm, ``(n, 49)`` float64, deterministic by seed."""
        rng = np.random.default_rng(seed)
        radius = self.median_radius_nm * np.exp(self.sigma_log * rng.standard_normal(n))
        chol = np.linalg.cholesky(self.covariance_shape())
        shape = rng.standard_normal((n, N_COEFFS - 1)) @ chol.T
        a00 = math.sqrt(4.0 * math.pi) * radius
        out = np.empty((n, N_COEFFS))
        out[:, 0] = a00
        out[:, 1:] = shape * a00[:, None]
        return out
