"""Uniform random 3D rotations and the rotation of hull coefficients (paper Sec. 2.3.4).

The paper rotates every simulated hull uniformly in 3D before it is projected. A body with
radius function ``r`` rotated by ``R`` has the radius function ``r_R(u) = r(R^T u)``.

Two equivalent ways are offered:

* evaluate the basis at rotated directions, ``Y(R^T u) a`` (:func:`rotate_directions`), or
* rotate the coefficients, ``a_R = M(R) a`` with ``Y(u) a_R = Y(R^T u) a`` for every ``u``
  (:class:`CoefficientRotator`). Each degree ``l`` spans a rotation-invariant space, so
  ``M(R)`` is block diagonal (the real Wigner-D matrices). We obtain it without Wigner
  recursions by least squares on a fixed, well-spread point set ``U`` of ``Q`` directions:
  ``M(R) = pinv(Y(U)) Y(R^T U)``, exact (up to rounding) because ``Y(R^T .) a`` lies in the
  span of ``Y``. With ``Q = 64`` Fibonacci points the condition number of ``Y(U)`` is small
  (see :attr:`CoefficientRotator.condition_number`), and the off-block entries, zero in exact
  arithmetic, are set to zero.

Rotating coefficients costs ``Q`` basis evaluations per hull, after which projections on
any fixed grid are one matrix product with a precomputed basis: this is what makes the fit
(512 hulls per step, 2,560 per critic step) and the true projections fast.

Uniform rotations are drawn as normalised 4D Gaussian quaternions (Haar measure on SO(3)).
"""

from __future__ import annotations

import math

import torch

from .harmonics import L_MAX, n_coefficients, real_sph_harm

__all__ = ["random_rotations", "rotate_directions", "fibonacci_sphere", "CoefficientRotator",
           "EulerCoefficientRotator", "euler_matrix"]


def random_rotations(n: int, *, generator: torch.Generator | None = None,
                     dtype: torch.dtype = torch.float64, device=None) -> torch.Tensor:
    """``n`` independent uniformly distributed rotation matrices.

    Parameters
    ----------
    n : int
    generator : torch.Generator, optional
        A CPU generator; the draw is made on the CPU in float64 (so results do not depend
        on the device) and then moved.
    dtype, device
        Of the result.

    Returns
    -------
    (n, 3, 3) torch.Tensor
        Proper rotations (``det = +1``).
    """
    q = torch.randn(int(n), 4, generator=generator, dtype=torch.float64)
    q = q / torch.linalg.vector_norm(q, dim=1, keepdim=True)
    w, x, y, z = q.unbind(1)
    rot = torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
        2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
        2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
    ], dim=1).reshape(-1, 3, 3)
    return rot.to(dtype=dtype, device=device)


def rotate_directions(rotations: torch.Tensor, directions: torch.Tensor) -> torch.Tensor:
    """Directions ``R^T u`` at which a body rotated by ``R`` is looked up.

    Parameters
    ----------
    rotations : (n, 3, 3) torch.Tensor
    directions : (m, 3) torch.Tensor

    Returns
    -------
    (n, m, 3) torch.Tensor
        ``out[k, j] = R_k^T u_j``.
    """
    return torch.einsum("nji,mj->nmi", rotations, directions.to(rotations.dtype))


def fibonacci_sphere(q: int, dtype=torch.float64) -> torch.Tensor:
    """``q`` nearly uniform unit directions on a Fibonacci spiral, ``(q, 3)``."""
    i = torch.arange(q, dtype=torch.float64) + 0.5
    z = 1.0 - 2.0 * i / q
    phi = math.pi * (1.0 + math.sqrt(5.0)) * i
    s = torch.sqrt(1.0 - z * z)
    return torch.stack([s * torch.cos(phi), s * torch.sin(phi), z], dim=1).to(dtype)


class CoefficientRotator:
    """Rotation matrices ``M(R)`` acting on spherical-harmonic coefficient vectors.

    Parameters
    ----------
    l_max : int, default 6
    n_points : int, default 64
        Size ``Q`` of the least-squares point set (``>= (l_max+1)^2``).
    condon_shortley : bool, default False
        Basis convention (:func:`real_sph_harm`).
    dtype, device
        Of the matrices returned.
    """

    def __init__(self, l_max: int = L_MAX, n_points: int = 64, *, condon_shortley: bool = False,
                 dtype: torch.dtype = torch.float64, device=None):
        k = n_coefficients(l_max)
        if n_points < k:
            raise ValueError(f"n_points must be >= {k}")
        self.l_max = int(l_max)
        self.condon_shortley = bool(condon_shortley)
        self.dtype = dtype
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        pts = fibonacci_sphere(n_points)
        y = real_sph_harm(pts, self.l_max, condon_shortley=self.condon_shortley)
        sv = torch.linalg.svdvals(y)
        #: Condition number of the point-set basis matrix ``Y(U)`` (float64).
        self.condition_number = float(sv[0] / sv[-1])
        self._points = pts.to(dtype=dtype, device=self.device)
        self._pinv = torch.linalg.pinv(y).to(dtype=dtype, device=self.device)
        degree = torch.tensor([l for l in range(self.l_max + 1) for _ in range(2 * l + 1)])
        self._block = (degree[:, None] == degree[None, :]).to(dtype=dtype, device=self.device)

    def matrices(self, rotations: torch.Tensor) -> torch.Tensor:
        """``M(R)`` for each rotation: ``(n, 3, 3) -> (n, K, K)``, ``K = (l_max+1)^2``.

        The coefficients of the body rotated by ``R`` are ``M(R) @ a``.
        """
        rot = rotations.to(dtype=self.dtype, device=self.device)
        y_rot = real_sph_harm(rotate_directions(rot, self._points), self.l_max,
                              condon_shortley=self.condon_shortley, normalize=False)
        return torch.matmul(self._pinv, y_rot) * self._block

    def rotate(self, coefficients: torch.Tensor, rotations: torch.Tensor) -> torch.Tensor:
        """Coefficients of the rotated bodies: ``(n, K), (n, 3, 3) -> (n, K)``.

        Differentiable with respect to ``coefficients`` (the rotation matrices are treated
        as data).
        """
        with torch.no_grad():
            m = self.matrices(rotations)
        return torch.einsum("nij,nj->ni", m.to(coefficients.dtype), coefficients)


def _rz(angle: torch.Tensor) -> torch.Tensor:
    c, s = torch.cos(angle), torch.sin(angle)
    o, z = torch.ones_like(c), torch.zeros_like(c)
    return torch.stack([c, -s, z, s, c, z, z, z, o], dim=-1).reshape(angle.shape + (3, 3))


_QUARTER_X = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]],
                          dtype=torch.float64)  # Rx(pi/2)


def euler_matrix(alpha: torch.Tensor, beta: torch.Tensor, gamma: torch.Tensor) -> torch.Tensor:
    """``R = Rz(alpha) X Rz(beta) X^T Rz(gamma)`` with ``X = Rx(pi/2)``, shape ``(..., 3, 3)``."""
    x = _QUARTER_X.to(alpha.dtype)
    return _rz(alpha) @ x @ _rz(beta) @ x.t() @ _rz(gamma)


class _AzimuthalRotation(torch.autograd.Function):
    """``a' = c a - s a[:, p]``: a rotation about z on ``(m, -m)`` coefficient pairs.

    ``p`` pairs ``(l, m)`` with ``(l, -m)`` and is its own inverse, so the gradient is
    ``c g - (s g)[:, p]``: a gather again, where autograd would scatter-add into zeros.
    """

    @staticmethod
    def forward(ctx, a, cos, sin, partner):  # noqa: D102
        ctx.save_for_backward(cos, sin, partner)
        return cos * a - sin * a.index_select(1, partner)

    @staticmethod
    def backward(ctx, grad):  # noqa: D102
        cos, sin, partner = ctx.saved_tensors
        return cos * grad - (sin * grad).index_select(1, partner), None, None, None


class EulerCoefficientRotator:
    """Uniformly random rotations applied to coefficient vectors through Euler angles.

    Parameters
    ----------
    l_max : int, default 6
    condon_shortley : bool, default False
    dtype, device
        Of the computation.
    """

    def __init__(self, l_max: int = L_MAX, *, condon_shortley: bool = False,
                 dtype: torch.dtype = torch.float64, device=None):
        lm = [(l, m) for l in range(l_max + 1) for m in range(-l, l + 1)]
        self.dtype = dtype
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        exact = CoefficientRotator(l_max, condon_shortley=condon_shortley)
        j = exact.matrices(_QUARTER_X[None])[0]
        self._j_t = j.t().contiguous().to(dtype=dtype, device=self.device)
        self._j = j.contiguous().to(dtype=dtype, device=self.device)
        self._abs_m = torch.tensor([abs(m) for _, m in lm], dtype=dtype, device=self.device)
        self._sign = torch.tensor([(1.0 if m > 0 else -1.0) if m else 0.0 for _, m in lm],
                                  dtype=dtype, device=self.device)
        self._partner = torch.tensor([l * l + l - m for l, m in lm], device=self.device)

    def _z(self, a: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
        ang = angle[:, None] * self._abs_m
        return _AzimuthalRotation.apply(a, torch.cos(ang), self._sign * torch.sin(ang),
                                        self._partner)

    @staticmethod
    def draw(n: int, generator: torch.Generator | None = None):
        """Euler angles of ``n`` uniform rotations (float64, CPU): ``alpha, beta, gamma``."""
        u = torch.rand(int(n), 3, generator=generator, dtype=torch.float64)
        return (2.0 * math.pi * u[:, 0], torch.arccos(1.0 - 2.0 * u[:, 1]),
                2.0 * math.pi * u[:, 2])

    def rotate(self, coefficients: torch.Tensor, alpha, beta, gamma) -> torch.Tensor:
        """Coefficients of the bodies rotated by ``euler_matrix(alpha, beta, gamma)``.

        Parameters
        ----------
        coefficients : (n, K) torch.Tensor
        alpha, beta, gamma : (n,) torch.Tensor (rad)

        Returns
        -------
        (n, K) torch.Tensor, differentiable in ``coefficients``.
        """
        kw = dict(dtype=coefficients.dtype, device=coefficients.device)
        al, be, ga = (torch.as_tensor(v).to(**kw) for v in (alpha, beta, gamma))
        a = self._z(coefficients, ga)
        a = a @ self._j.to(**kw)  # row form of J^T a
        a = self._z(a, be)
        a = a @ self._j_t.to(**kw)  # row form of J a
        return self._z(a, al)
