"""Synthetic phase-contrast HRTEM images of one crystalline nanoparticle with exact truth.

The particle is the paper's particle model made real (§2.2.2): a union of balls of a
known radius ``r_sphere_nm`` packed into a hull (:func:`stereotwin.twins.pack_spheres`)
and closed with a known ``delta_nm`` (:func:`stereotwin.twins.close_packing`), on an
ellipsoid, a prolate (elongated) ellipsoid or a faceted truncated octahedron; or any
voxel body a caller passes. The beam runs along ``z`` (voxel axis 0, design.md).

Image formation (projection approximation, one slice, 200 kV by default)::

    T(r)   = exp(i sigma V_p(r) - mu(r) / 2)                       transmission
    V_p    = V0 t + t_eff(t) sum_g V_g cos(2 pi g.r + phi_g)       particle, V nm
             + V_C t_C (1 + s G(r))                                amorphous carbon film
    t_eff  = t_sat (1 - exp(-t / t_sat))                           fringe amplitude, saturating
    psi    = F^-1[ F[T] A(k) E_t(k) E_s(k) exp(-i chi(k)) ]        objective lens
    chi    = pi lambda df k^2 + (pi / 2) Cs lambda^3 k^4           (df < 0: underfocus)
    E_t    = exp(-(pi lambda Delta)^2 k^4 / 2)                     focus spread Delta
    E_s    = exp(-(pi alpha / lambda)^2 (df lambda k + Cs lambda^3 k^3)^2)   convergence alpha
    I      = Poisson(dose * MTF * bin(|psi|^2))

``t`` is the particle's projected thickness, ``mu = t / lambda_abs + t_C / lambda_C``
the loss of electrons scattered outside the simulated beams (absorption), ``G`` a
unit-RMS Gaussian random field of correlation length ``film_correlation_nm`` (the
amorphous carbon's projected-potential fluctuation), ``A`` the objective aperture.
The crystal sits in a zone axis (default ``[110]`` of the Co3O4 spinel, a = 0.8084 nm,
reflections ``(1-11)``, ``(-111)`` at 0.467 nm and ``(2-20)`` at 0.286 nm) with a random
in-plane orientation and a random origin; the reflection phases are those of one
lattice (``phi_g = -2 pi g.f`` for a common fractional offset ``f``). The wave is
computed on a grid ``oversample`` times finer than the pixels and padded by more than
the lens' delocalisation ``lambda |df| k + Cs lambda^3 k^3`` (no wrap-around into the
field of view), in float64 FFTs; the intensity is averaged over each pixel (the pixel's
own MTF), blurred by a Gaussian detector MTF and recorded with Poisson noise.
The envelopes are applied to the wave (the usual linear-imaging approximation of
partial coherence). Defaults and what is not modelled: ``docs/synthetic.md``.
"""

from __future__ import annotations

import json
import math
import numbers
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import scipy.fft as sfft
import scipy.ndimage as ndi

from stereotwin.errors import ParameterError
from stereotwin.synthetic.bodies import random_rotation
from stereotwin.synthetic.render import (
    _json_default,
    projected_mask_from_voxels,
    thickness_from_voxels,
    write_label_tiff,
    write_tiff,
)

__all__ = [
    "HRTEM_IMAGING",
    "HULL_KINDS",
    "HighResPhaseContrast",
    "electron_wavelength_nm",
    "interaction_constant",
    "hrtem_hull_voxels",
    "hrtem_particle_voxels",
    "hull_radius_fn",
    "hrtem_image",
    "render_hrtem_particle",
]

#: Hull shapes of :func:`hrtem_hull_voxels` (``"faceted"`` is an alias of the octahedron).
HULL_KINDS = ("ellipsoid", "prolate", "truncated_octahedron", "faceted")

#: Semi-axes of each hull kind as fractions of ``size_nm / 2`` (body frame x, y, z).
_HULL_SHAPE = {
    "ellipsoid": (1.0, 0.85, 0.75),
    "prolate": (1.0, 0.55, 0.5),
    "truncated_octahedron": (1.0, 1.0, 1.0),
}

#: Imaging defaults (200 kV FEG, uncorrected Cs = 1 mm, Co3O4 on a thin carbon film);
#: reasons in docs/synthetic.md.
HRTEM_IMAGING: dict = {
    "voltage_kv": 200.0,
    "defocus_nm": -60.0,
    "cs_mm": 1.0,
    "focus_spread_nm": 4.0,
    "convergence_mrad": 0.2,
    "aperture_mrad": 12.0,
    "astigmatism_nm": 0.0,
    "astigmatism_angle_deg": 0.0,
    "mean_inner_potential_v": 20.0,
    "absorption_mean_free_path_nm": 80.0,
    "lattice_constant_nm": 0.8084,
    "zone_axis": (1, 1, 0),
    "reflections": ((1, -1, 1), (-1, 1, 1), (2, -2, 0)),
    "lattice_potential_v": (2.0, 2.0, 1.5),
    "lattice_saturation_nm": 8.0,
    "film_thickness_nm": 3.0,
    "film_inner_potential_v": 10.0,
    "film_variation": 0.2,
    "film_correlation_nm": 0.3,
    "film_mean_free_path_nm": 160.0,
    "dose_e_per_px": 1000.0,
    "detector_blur_px": 0.4,
    "oversample": 2,
    "noise": True,
}

_HC_EV_NM = 1239.841984  # h c
_MC2_EV = 510998.95  # electron rest energy


def electron_wavelength_nm(voltage_kv: float) -> float:
    """Relativistic electron wavelength ``h c / sqrt(eU (2 m c^2 + eU))`` in nm."""
    e_u = float(voltage_kv) * 1e3
    return _HC_EV_NM / math.sqrt(e_u * (2.0 * _MC2_EV + e_u))


def interaction_constant(voltage_kv: float) -> float:
    """``sigma = 2 pi / (lambda U) (m c^2 + eU) / (2 m c^2 + eU)`` in rad / (V nm)."""
    e_u = float(voltage_kv) * 1e3
    lam = electron_wavelength_nm(voltage_kv)
    return 2.0 * math.pi / (lam * e_u) * (_MC2_EV + e_u) / (2.0 * _MC2_EV + e_u)


@dataclass
class HighResPhaseContrast:
    """A synthetic phase-contrast HRTEM image of one particle with its truth.

    Attributes
    ----------
    image : (H, W) float32
        Recorded electrons per pixel (Poisson counts unless ``noise=False``).
    pixel_size_nm : float
    silhouette : (H, W) bool
        True projected particle: pixels whose centre lies in a non-empty voxel column.
    thickness_nm : (H, W) float32
        Projected particle thickness (pixel mean), nm; the film is not included.
    truth : dict
        JSON-ready generating parameters: ``r_sphere_nm``, ``delta_nm``, ``hull``
        (kind, semi-axes, rotation), ``voxel_size_nm``, ``n_spheres``, ``volume_nm3``,
        ``area_px``, ``body_offset_px``, ``imaging`` (every optics parameter and the
        derived wavelength, interaction constant, aperture cut-off), ``lattice``
        (reflections with d, g vector and phase), ``seed``, ``timings_s``.
    body_voxels : (nz, ny, nx) bool or None
        The particle's voxels; its column ``(j, i)`` projects onto the image at
        ``truth["body_offset_px"]`` (when ``voxel_size_nm == pixel_size_nm``,
        pixel ``(j + r0, i + c0)``).
    """

    image: np.ndarray
    pixel_size_nm: float
    silhouette: np.ndarray
    thickness_nm: np.ndarray
    truth: dict = field(default_factory=dict)
    body_voxels: np.ndarray | None = None

    def write(self, path, truth_path=None, *, silhouette_path=None) -> dict:
        """Write the image (ImageJ float32 TIFF with the pixel size), the truth JSON and
        optionally the silhouette (uint16 TIFF).

        ``truth_path`` defaults to ``<stem>_truth.json`` next to the image. Returns the
        written paths ``{"image", "truth"[, "silhouette"]}``.
        """
        path = Path(path)
        truth_path = Path(truth_path) if truth_path else path.with_name(path.stem + "_truth.json")
        meta = {"generator": "stereotwin.synthetic.hrtem", **_small_truth(self.truth)}
        out = {"image": write_tiff(path, self.image, self.pixel_size_nm, extra_metadata=meta)}
        truth_path.parent.mkdir(parents=True, exist_ok=True)
        truth_path.write_text(json.dumps(self.truth, indent=1, default=_json_default))
        out["truth"] = truth_path
        if silhouette_path:
            out["silhouette"] = write_label_tiff(silhouette_path, self.silhouette.astype(np.uint16),
                                                 self.pixel_size_nm, extra_metadata=meta)
        return out


def _small_truth(truth: dict) -> dict:
    keep = ("r_sphere_nm", "delta_nm", "seed", "voxel_size_nm", "pixel_size_nm")
    d = {k: truth[k] for k in keep if k in truth}
    if "hull" in truth:
        d["hull"] = truth["hull"].get("kind")
    im = truth.get("imaging", {})
    for k in ("defocus_nm", "dose_e_per_px", "cs_mm", "voltage_kv"):
        if k in im:
            d[k] = im[k]
    return d


# --------------------------------------------------------------------------------------
# the particle
# --------------------------------------------------------------------------------------


def _canonical_kind(kind: str) -> str:
    k = str(kind).lower()
    if k == "faceted":
        return "truncated_octahedron"
    if k not in _HULL_SHAPE:
        raise ParameterError(f"hull must be one of {HULL_KINDS}, got {kind!r}")
    return k


def hrtem_hull_voxels(kind: str, semi_axes_nm, rotation, voxel_size_nm: float):
    """Voxelise a convex hull on a lattice centred at the origin.

    Parameters
    ----------
    kind : {"ellipsoid", "prolate", "truncated_octahedron", "faceted"}
        Ellipsoids: ``sum (q_i / a_i)^2 <= 1``. Truncated octahedron:
        ``max |q_i / a_i| <= 1`` and ``sum |q_i / a_i| <= 3 / 2`` (6 square and 8
        hexagonal faces, Archimedean for equal ``a_i``); ``q`` in the body frame.
    semi_axes_nm : (3,) array_like
        ``a_i`` along the body's x, y, z axes, nm.
    rotation : (3, 3) array_like
        Body to lab: ``p = R q`` (x, y, z); the beam is lab z.
    voxel_size_nm : float

    Returns
    -------
    voxels : (nz, ny, nx) bool
        Voxel centres inside the hull, with an empty border.
    origin_nm : (3,) float64
        Centre of voxel ``(0, 0, 0)`` in ``(z, y, x)``; voxel centres are integer
        multiples of ``voxel_size_nm`` (the hull's centre is a voxel centre).
    """
    kind = _canonical_kind(kind)
    ax = np.asarray(semi_axes_nm, dtype=np.float64).reshape(-1)
    if ax.size != 3 or not np.all(ax > 0):
        raise ParameterError(f"semi_axes_nm must be three positive numbers, got {semi_axes_nm!r}")
    rot = np.asarray(rotation, dtype=np.float64)
    v = float(voxel_size_nm)
    if kind == "truncated_octahedron":  # vertices: permutations of (+-1, +-1/2, 0) a
        base = np.array([[1.0, 0.5, 0.0], [1.0, 0.0, 0.5], [0.5, 1.0, 0.0], [0.0, 1.0, 0.5],
                         [0.5, 0.0, 1.0], [0.0, 0.5, 1.0]])
        signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
        verts = (base[:, None, :] * signs[None, :, :]).reshape(-1, 3) * ax
        half = np.abs(verts @ rot.T).max(axis=0)  # lab (x, y, z)
    else:  # support function of a rotated ellipsoid along each lab axis
        half = np.sqrt(((rot * ax[None, :]) ** 2).sum(axis=1))
    n = np.ceil(half / v).astype(int) + 2  # (x, y, z)
    cz, cy, cx = (np.arange(-n[i], n[i] + 1) * v for i in (2, 1, 0))
    out = np.empty((cz.size, cy.size, cx.size), dtype=bool)
    y = cy[None, :, None]
    x = cx[None, None, :]
    for z0 in range(0, cz.size, 16):
        z = cz[z0:z0 + 16][:, None, None]
        # body frame q = R^T p, scaled by the semi-axes
        s = [(rot[0, m] * x + rot[1, m] * y + rot[2, m] * z) / ax[m] for m in range(3)]
        if kind == "truncated_octahedron":
            a = [np.abs(si) for si in s]
            inside = (np.maximum(np.maximum(a[0], a[1]), a[2]) <= 1.0) & (a[0] + a[1] + a[2] <= 1.5)
        else:
            inside = s[0] ** 2 + s[1] ** 2 + s[2] ** 2 <= 1.0
        out[z0:z0 + 16] = inside
    return out, -n[::-1].astype(np.float64) * v


def hull_radius_fn(kind: str, semi_axes_nm, rotation):
    """Star-point radius function of a generator hull (centre at 0), lab frame.

    Returns a callable ``directions (..., 3) xyz -> radii_nm`` (the hull of
    :func:`hrtem_hull_voxels`: ``1 / sqrt(sum (q_i / a_i)^2)`` for ellipsoids,
    ``1 / max(max |q_i / a_i|, sum |q_i / a_i| / 1.5)`` for the truncated octahedron,
    ``q = R^T u``), for the twins' packing domain.
    """
    kind = _canonical_kind(kind)
    ax = np.asarray(semi_axes_nm, dtype=np.float64).reshape(3)
    rot = np.asarray(rotation, dtype=np.float64)

    def radius(directions):
        u = np.asarray(directions, dtype=np.float64)
        u = u / np.linalg.norm(u, axis=-1, keepdims=True)
        s = np.abs(u @ rot) / ax  # body frame q = R^T u, scaled
        if kind == "truncated_octahedron":
            return 1.0 / np.maximum(s.max(axis=-1), s.sum(axis=-1) / 1.5)
        return 1.0 / np.sqrt((s**2).sum(axis=-1))

    return radius


def _crystal_frame(zone_axis, first_reflection, angle_rad: float) -> np.ndarray:
    """Crystal to lab rotation ``M``: zone axis along lab z, first reflection at
    ``angle_rad`` from lab x towards lab y."""
    u = np.asarray(zone_axis, dtype=np.float64)
    u = u / np.linalg.norm(u)
    g = np.asarray(first_reflection, dtype=np.float64)
    e1 = g - (g @ u) * u
    if np.linalg.norm(e1) < 1e-9:
        raise ParameterError("the first reflection is parallel to the zone axis")
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(u, e1)
    ca, sa = math.cos(angle_rad), math.sin(angle_rad)
    rz = np.array([[ca, -sa, 0.0], [sa, ca, 0.0], [0.0, 0.0, 1.0]])
    return rz @ np.stack([e1, e2, u])


def hrtem_particle_voxels(
    *,
    r_sphere_nm: float,
    delta_nm: float,
    hull: str = "ellipsoid",
    size_nm: float = 20.0,
    semi_axes_nm=None,
    rotation=None,
    voxel_size_nm: float = 0.102,
    n_spheres: int | None = None,
    n_scale: float = 1.0,
    max_iterations: int = 3000,
    seed=0,
    count_rule: str | None = None,
):
    """A closed union of balls in a hull: ``c_delta(U_i B(p_i, r))`` (§2.2.2).

    Parameters
    ----------
    r_sphere_nm, delta_nm : float
        Ball radius and closing magnitude, nm (the truth an HR calibration recovers).
    hull : str
        One of :data:`HULL_KINDS`.
    size_nm : float
        Largest extent along a body axis: ``2 max(a_i)``; semi-axes ``size_nm / 2`` times
        ``(1, 0.85, 0.75)`` (ellipsoid), ``(1, 0.55, 0.5)`` (prolate, aspect 1.9) or
        ``(1, 1, 1)`` (truncated octahedron).
    semi_axes_nm : (3,) array_like, optional
        Overrides ``size_nm``.
    rotation : (3, 3) array_like, optional
        Body to lab rotation; default a random (Haar) rotation from ``seed``.
    voxel_size_nm : float
    n_spheres : int, optional
        Number of balls; default ``round(n_scale * 3 V / (4 pi r^3))`` with ``V`` the
        voxel-counted volume of the packing domain.
    n_scale : float
        See ``n_spheres``; 1 is the twins' count (the particle is then a member of the
        family the HR calibration fits, docs/outline.md §8); the generator used 1.5 with
        ``count_rule="paper"`` before 2026-12-17.
    count_rule : {"silhouette", "paper"}, optional
        Packing domain, as for the twins (:func:`stereotwin.twins.packing.packing_domain`):
        default :data:`stereotwin.twins.packing.DEFAULT_COUNT_RULE` (the hull grown by a
        margin, so that the particle's projections match the hull's); ``"paper"`` packs
        into the hull itself.
    max_iterations : int
        Packing cap; the packing also stops on a stalled overlap.
    seed : int or numpy.random.Generator

    Returns
    -------
    voxels : (nz, ny, nx) bool
    origin_nm : (3,) float64
        Centre of voxel ``(0, 0, 0)``, ``(z, y, x)``, nm; the hull's centre is at 0.
    info : dict
        ``hull`` (kind, semi_axes_nm, rotation, volume_nm3), ``n_spheres``,
        ``packing`` (:meth:`Packing.summary`), ``volume_nm3`` of the closed body.
    """
    from stereotwin.twins import close_packing, pack_spheres  # no import cycle at load

    if not (r_sphere_nm > 0) or not (delta_nm >= 0):
        raise ParameterError("r_sphere_nm must be > 0 and delta_nm >= 0")
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    kind = _canonical_kind(hull)
    if semi_axes_nm is None:
        if not (size_nm > 0):
            raise ParameterError("size_nm must be positive")
        semi = 0.5 * float(size_nm) * np.asarray(_HULL_SHAPE[kind])
    else:
        semi = np.asarray(semi_axes_nm, dtype=np.float64).reshape(-1)
    if np.min(semi) < r_sphere_nm + voxel_size_nm:
        raise ParameterError(
            f"the hull's smallest semi-axis {np.min(semi):.3g} nm must exceed r_sphere_nm "
            f"({r_sphere_nm} nm) by a voxel")
    rot = random_rotation(rng) if rotation is None else np.asarray(rotation, dtype=np.float64)
    from stereotwin.twins.packing import DEFAULT_COUNT_RULE, check_count_rule, packing_domain, sphere_count

    rule = check_count_rule(DEFAULT_COUNT_RULE if count_rule is None else count_rule)
    hull_vox, origin = hrtem_hull_voxels(kind, semi, rot, voxel_size_nm)
    v = float(voxel_size_nm)
    hull_volume = float(np.count_nonzero(hull_vox)) * v**3
    margin = 0.0
    if rule != "paper":  # the twins' packing domain: the hull grown along its normals
        hull_vox, origin, margin = packing_domain(
            hull_radius_fn(kind, semi, rot), r_sphere_nm=float(r_sphere_nm),
            voxel_size_nm=v, count_rule=rule)
    domain_volume = float(np.count_nonzero(hull_vox)) * v**3
    if n_spheres is None:  # §2.4's count on the packing domain
        n_spheres = max(1, sphere_count(domain_volume, float(r_sphere_nm), n_scale))
    packing = pack_spheres(hull_vox, voxel_size_nm=v, r_sphere_nm=float(r_sphere_nm),
                           n_spheres=int(n_spheres), max_iterations=int(max_iterations),
                           seed=rng, origin_nm=origin, stop_on_stall=True)
    del hull_vox
    vox, origin_b = close_packing(packing.centres_nm, float(r_sphere_nm), float(delta_nm),
                                  voxel_size_nm=v)
    info = {
        "hull": {"kind": kind, "semi_axes_nm": semi.tolist(), "rotation": rot.tolist(),
                 "volume_nm3": hull_volume},
        "n_spheres": int(n_spheres),
        "count_rule": rule, "n_scale": float(n_scale), "packing_margin_nm": margin,
        "packing_domain_volume_nm3": domain_volume,
        "packing": packing.summary(),
        "volume_nm3": float(np.count_nonzero(vox)) * v**3,
    }
    return vox, origin_b, info


# --------------------------------------------------------------------------------------
# image formation
# --------------------------------------------------------------------------------------


def _gaussian_random_field(shape, correlation_px: float, rng) -> np.ndarray:
    """Unit-RMS Gaussian random field with correlation ``exp(-d^2 / correlation_px^2)``.

    Complex Gaussian Fourier coefficients times the amplitude filter
    ``exp(-(pi l k)^2 / 2)`` (the square root of the field's spectrum), drawn only
    where the filter exceeds 1e-6, and one inverse real FFT (periodic on ``shape``).
    """
    h, w = (int(shape[0]), int(shape[1]))
    l = max(float(correlation_px), 1e-6)
    k_cut = math.sqrt(2.0 * math.log(1e6)) / (math.pi * l)  # cycles per pixel
    ky = sfft.fftfreq(h)
    kx = sfft.rfftfreq(w)
    iy = np.flatnonzero(np.abs(ky) <= k_cut)
    ix = np.flatnonzero(kx <= k_cut)
    filt = np.exp(-0.5 * (math.pi * l) ** 2 * (ky[iy, None] ** 2 + kx[None, ix] ** 2))
    coef = rng.standard_normal((iy.size, ix.size)) + 1j * rng.standard_normal((iy.size, ix.size))
    spec = np.zeros((h, w // 2 + 1), dtype=np.complex128)
    spec[np.ix_(iy, ix)] = coef * filt
    g = sfft.irfft2(spec, s=(h, w), workers=1, overwrite_x=True)
    g -= g.mean()
    sd = float(np.sqrt(np.mean(g * g)))
    return g / sd if sd > 0 else g


def _lattice(imaging: dict, rng, crystal_to_lab=None):
    """Reflections of the crystal in the image: list of dicts with ``hkl``, ``d_nm``,
    ``g_row_col_nm_inv``, ``angle_deg``, ``phase_rad``, ``potential_v``."""
    refl = [tuple(int(round(x)) for x in h) for h in imaging["reflections"]]
    pots = np.broadcast_to(np.asarray(imaging["lattice_potential_v"], dtype=np.float64),
                           (len(refl),))
    a = float(imaging["lattice_constant_nm"])
    zone = np.asarray(imaging["zone_axis"], dtype=np.float64)
    if crystal_to_lab is None:
        crystal_to_lab = _crystal_frame(zone, refl[0], rng.uniform(0.0, 2.0 * math.pi))
    frac = rng.uniform(0.0, 1.0, 3)  # the lattice origin, fractional coordinates
    out = []
    for hkl, pot in zip(refl, pots):
        h = np.asarray(hkl, dtype=np.float64)
        if abs(h @ zone) > 1e-9:
            raise ParameterError(
                f"reflection {hkl} is not in the zone {tuple(imaging['zone_axis'])}")
        g = crystal_to_lab @ h / a  # lab (x, y, z), nm^-1
        out.append({
            "hkl": list(hkl),
            "d_nm": float(1.0 / np.linalg.norm(h / a)),
            "g_row_col_nm_inv": [float(g[1]), float(g[0])],
            "angle_deg": float(np.degrees(np.arctan2(g[1], g[0]))),
            "phase_rad": float((-2.0 * math.pi * (h @ frac)) % (2.0 * math.pi)),
            "potential_v": float(pot),
        })
    return out, crystal_to_lab


def _transfer(ky, kx, im: dict, lam: float) -> np.ndarray:
    """Objective-lens transfer ``A E_t E_s exp(-i chi)`` at frequencies ``ky (m, 1)``,
    ``kx (1, n)`` (nm^-1), complex128 ``(m, n)``."""
    k2 = ky * ky + kx * kx
    df = float(im["defocus_nm"])
    cs = float(im["cs_mm"]) * 1e6
    chi = math.pi * lam * df * k2 + 0.5 * math.pi * cs * lam**3 * k2 * k2
    if im.get("astigmatism_nm", 0.0):
        phi_a = math.radians(float(im.get("astigmatism_angle_deg", 0.0)))
        # two-fold astigmatism: focus df +- A/2 along the axes at phi_a
        c2 = ((kx * kx - ky * ky) * math.cos(2 * phi_a) + 2 * kx * ky * math.sin(2 * phi_a))
        chi += 0.5 * math.pi * lam * float(im["astigmatism_nm"]) * c2
    k = np.sqrt(k2)
    env = np.exp(-0.5 * (math.pi * lam * float(im["focus_spread_nm"])) ** 2 * k2 * k2)
    alpha = float(im["convergence_mrad"]) * 1e-3
    if alpha > 0:
        env *= np.exp(-((math.pi * alpha / lam) ** 2) * (df * lam * k + cs * lam**3 * k**3) ** 2)
    k_ap = _aperture_nm_inv(im, lam)
    env[k > k_ap] = 0.0
    return env * np.exp(-1j * chi)


def _aperture_nm_inv(im: dict, lam: float) -> float:
    ap = im.get("aperture_mrad")
    return float(ap) * 1e-3 / lam if ap else math.inf


def hrtem_image(
    grid_shape,
    thickness_patch_nm: np.ndarray,
    patch_offset,
    *,
    fine_pixel_nm: float,
    imaging: dict,
    rng,
    lattice: list | None,
    origin_nm=(0.0, 0.0),
) -> np.ndarray:
    """Noise-free phase-contrast intensity on the (padded) pixel grid.

    Parameters
    ----------
    grid_shape : (N_r, N_c)
        Simulation grid (spacing ``fine_pixel_nm``), multiples of ``imaging["oversample"]``.
    thickness_patch_nm : (h, w) float64
        Particle thickness on the simulation grid, nm, placed at ``patch_offset``
        (rows, cols; inside the grid); zero elsewhere.
    fine_pixel_nm : float
        Simulation grid spacing (pixel size / oversample), nm.
    imaging : dict
        Complete imaging parameters (:data:`HRTEM_IMAGING` keys).
    rng : numpy.random.Generator
        The film's randomness.
    lattice : list of dict or None
        Reflections (``truth["lattice"]`` entries); None or empty: amorphous particle.
    origin_nm : (2,)
        Position of the lattice origin, nm from the grid's outer corner (row, col).

    Returns
    -------
    (N_r / os, N_c / os) float64
        Relative intensity (1 = unscattered beam) averaged over each pixel and blurred
        by the detector MTF; the film's mean absorption included.
    """
    im = imaging
    os_ = int(im["oversample"])
    lam = electron_wavelength_nm(im["voltage_kv"])
    sig = interaction_constant(im["voltage_kv"])
    nr, nc = (int(grid_shape[0]), int(grid_shape[1]))
    # --- amorphous carbon film: phase noise everywhere --------------------------------
    tf = float(im["film_thickness_nm"])
    if tf > 0 and im["film_variation"] > 0:
        phase = _gaussian_random_field((nr, nc), im["film_correlation_nm"] / fine_pixel_nm, rng)
        phase *= sig * float(im["film_inner_potential_v"]) * tf * float(im["film_variation"])
    else:  # a constant phase changes nothing
        phase = np.zeros((nr, nc))
    psi = np.empty((nr, nc), dtype=np.complex128)
    np.cos(phase, out=psi.real)
    np.sin(phase, out=psi.imag)
    # --- the particle: mean inner potential, lattice, absorption (its box only) -------
    t = np.asarray(thickness_patch_nm, dtype=np.float64)
    r0, c0 = (int(patch_offset[0]), int(patch_offset[1]))
    box = (slice(r0, r0 + t.shape[0]), slice(c0, c0 + t.shape[1]))
    vp = float(im["mean_inner_potential_v"]) * t
    if lattice:
        ts = float(im["lattice_saturation_nm"])
        teff = ts * -np.expm1(-t / ts) if ts > 0 else t
        # pixel centres, nm from the corner of the grid's first pixel minus ``origin_nm``
        y = (np.arange(r0, r0 + t.shape[0]) + 0.5) * fine_pixel_nm - origin_nm[0]
        x = (np.arange(c0, c0 + t.shape[1]) + 0.5) * fine_pixel_nm - origin_nm[1]
        lat = np.zeros_like(t)
        for g in lattice:
            gy, gx = g["g_row_col_nm_inv"]
            ey = np.exp(2j * math.pi * gy * y)
            ex = np.exp(2j * math.pi * gx * x + 1j * g["phase_rad"])
            lat += g["potential_v"] * np.real(ey[:, None] * ex[None, :])
        vp += teff * lat
    # eq: projection approximation, T = exp(i sigma V_p - mu / 2)
    psi[box] = np.exp(-0.5 * t / float(im["absorption_mean_free_path_nm"])
                      + 1j * (phase[box] + sig * vp))
    del phase, vp
    # --- objective lens: only frequencies inside the aperture are kept ---------------
    psi = sfft.fft2(psi, workers=1, overwrite_x=True)
    ky = sfft.fftfreq(nr, d=fine_pixel_nm)
    kx = sfft.fftfreq(nc, d=fine_pixel_nm)
    k_ap = _aperture_nm_inv(im, lam)
    iy = np.flatnonzero(np.abs(ky) <= k_ap)
    ix = np.flatnonzero(np.abs(kx) <= k_ap)
    sub = psi[np.ix_(iy, ix)] * _transfer(ky[iy, None], kx[None, ix], im, lam)
    psi.fill(0.0)
    psi[np.ix_(iy, ix)] = sub
    del sub
    psi = sfft.ifft2(psi, workers=1, overwrite_x=True)
    inten = psi.real**2 + psi.imag**2
    del psi
    if os_ > 1:  # mean over each pixel: the pixel's own area MTF
        inten = inten.reshape(nr // os_, os_, nc // os_, os_).mean(axis=(1, 3))
    if tf > 0:
        inten *= math.exp(-tf / float(im["film_mean_free_path_nm"]))
    blur = float(im["detector_blur_px"])
    if blur > 0:
        inten = ndi.gaussian_filter(inten, blur, mode="wrap")
    return inten


def _pad_px(im: dict, pixel_size_nm: float) -> int:
    """Padding (output pixels) beyond the lens' delocalisation ``lambda |df| k + Cs lambda^3 k^3``
    at the largest transferred frequency, with a floor of 16 px."""
    lam = electron_wavelength_nm(im["voltage_kv"])
    k_nyq = 0.5 * int(im["oversample"]) / pixel_size_nm
    k_max = min(k_nyq * math.sqrt(2), float(im["aperture_mrad"]) * 1e-3 / lam) \
        if im.get("aperture_mrad") else k_nyq * math.sqrt(2)
    r = lam * (abs(float(im["defocus_nm"])) + abs(float(im.get("astigmatism_nm", 0.0)))) * k_max \
        + float(im["cs_mm"]) * 1e6 * lam**3 * k_max**3
    return max(16, int(math.ceil(1.5 * r / pixel_size_nm)) + 8)


def render_hrtem_particle(
    *,
    r_sphere_nm: float = 1.6,
    delta_nm: float = 1.0,
    hull: str = "ellipsoid",
    size_nm: float = 20.0,
    pixel_size_nm: float = 0.102,
    shape_px=(1024, 1024),
    dose_e_per_px: float | None = HRTEM_IMAGING["dose_e_per_px"],
    defocus_nm: float = HRTEM_IMAGING["defocus_nm"],
    seed=0,
    voxel_size_nm: float | None = None,
    body_voxels=None,
    semi_axes_nm=None,
    body_orientation: str = "auto",
    n_spheres: int | None = None,
    n_scale: float = 1.0,
    count_rule: str | None = None,
    centre_px=None,
    lattice: bool = True,
    **imaging,
) -> HighResPhaseContrast:
    """Phase-contrast HRTEM image of one crystalline particle (see module docstring).

    Parameters
    ----------
    r_sphere_nm, delta_nm : float
        Ball radius and closing magnitude of the particle, nm (recorded in the truth;
        with ``body_voxels`` they are only recorded, the caller's body is used).
    hull : {"ellipsoid", "prolate", "truncated_octahedron", "faceted"}
    size_nm : float
        Largest hull extent, nm (see :func:`hrtem_particle_voxels`).
    pixel_size_nm : float
        Image pixel size (the paper's HR images: 0.102 nm).
    shape_px : (H, W)
        Image shape; the particle's projection is centred (or at ``centre_px``) and must fit.
    dose_e_per_px : float or None
        Incident electrons per pixel; None gives the noise-free relative intensity.
    defocus_nm : float
        ``df`` in ``chi = pi lambda df k^2 + ...``; negative is underfocus (a bright
        Fresnel fringe outside the edge); Scherzer focus at 200 kV, Cs = 1 mm is
        about -60 nm.
    seed : int
        Everything random (rotation, packing, lattice orientation, film, noise).
    voxel_size_nm : float, optional
        Default ``pixel_size_nm`` (voxel columns then fall on pixels).
    body_voxels : (nz, ny, nx) bool, optional
        Use this body (beam along axis 0) instead of building one; its voxel size is
        ``voxel_size_nm``.
    semi_axes_nm : (3,), optional
        Hull semi-axes (override ``size_nm``).
    body_orientation : {"auto", "random", "crystal"}
        ``"crystal"``: the hull's axes are the crystal's cube axes, so the
        octahedron's facets match the lattice (zone axis along the beam);
        ``"random"``: a random 3D rotation; ``"auto"``: crystal for the faceted hull.
    n_spheres, n_scale, count_rule : see :func:`hrtem_particle_voxels` (default: the
        twins' count rule, so the particle is of the family the HR calibration fits)
    centre_px : (row, col), optional
        Where the centre of the projection's bounding box goes (integer pixels).
    lattice : bool
        False: an amorphous particle (no lattice fringes).
    **imaging
        Any key of :data:`HRTEM_IMAGING` (``cs_mm``, ``focus_spread_nm``,
        ``convergence_mrad``, ``aperture_mrad``, ``film_thickness_nm``, ...).

    Returns
    -------
    HighResPhaseContrast
    """
    unknown = set(imaging) - set(HRTEM_IMAGING)
    if unknown:
        raise ParameterError(f"unknown imaging parameters: {sorted(unknown)}")
    if not (pixel_size_nm > 0):
        raise ParameterError("pixel_size_nm must be positive")
    im = {**HRTEM_IMAGING, **imaging, "defocus_nm": float(defocus_nm),
          "dose_e_per_px": None if dose_e_per_px is None else float(dose_e_per_px)}
    os_ = int(im["oversample"])
    if os_ < 1:
        raise ParameterError("oversample must be >= 1")
    if body_orientation not in ("auto", "random", "crystal"):
        raise ParameterError("body_orientation must be 'auto', 'random' or 'crystal'")
    h, w = (int(shape_px[0]), int(shape_px[1]))
    ss = np.random.SeedSequence(seed if not isinstance(seed, np.random.Generator)
                                else seed.integers(2**63))
    rng_body, rng_lat, rng_film, rng_noise = (np.random.default_rng(s) for s in ss.spawn(4))
    v = float(voxel_size_nm or pixel_size_nm)
    timings = {}
    t0 = time.perf_counter()
    lat, m_crystal = _lattice(im, rng_lat) if lattice else ([], None)
    truth = {"generator": "stereotwin.synthetic.hrtem",
             "seed": int(seed) if isinstance(seed, numbers.Integral) else None,
             "r_sphere_nm": float(r_sphere_nm), "delta_nm": float(delta_nm),
             "pixel_size_nm": float(pixel_size_nm), "voxel_size_nm": v}
    if body_voxels is None:
        kind = _canonical_kind(hull)
        crystal = body_orientation == "crystal" or (
            body_orientation == "auto" and kind == "truncated_octahedron")
        if crystal and m_crystal is None:
            m_crystal = _crystal_frame(im["zone_axis"], im["reflections"][0],
                                       rng_lat.uniform(0, 2 * math.pi))
        rot = m_crystal if crystal else None  # body (= crystal) frame to lab: p = M q
        vox, _, info = hrtem_particle_voxels(
            r_sphere_nm=r_sphere_nm, delta_nm=delta_nm, hull=kind, size_nm=size_nm,
            semi_axes_nm=semi_axes_nm, rotation=rot, voxel_size_nm=v, n_spheres=n_spheres,
            n_scale=n_scale, seed=rng_body, count_rule=count_rule)
        info["hull"]["orientation"] = "crystal" if crystal else "random"
        info["hull"]["size_nm"] = float(2 * max(info["hull"]["semi_axes_nm"]))
        truth.update(info)
    else:
        vox = np.asarray(body_voxels, dtype=bool)
        if vox.ndim != 3 or not vox.any():
            raise ParameterError("body_voxels must be a non-empty 3D array")
        truth.update({"hull": {"kind": "voxels"},
                      "volume_nm3": float(np.count_nonzero(vox)) * v**3})
    timings["body"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    # --- projection onto the output and simulation grids ----------------------------
    sil_b = projected_mask_from_voxels(vox, v, pixel_size_nm)
    rows, cols = np.nonzero(sil_b.any(axis=1))[0], np.nonzero(sil_b.any(axis=0))[0]
    cr, cc = (h // 2, w // 2) if centre_px is None else (int(centre_px[0]), int(centre_px[1]))
    r0 = cr - (rows[0] + rows[-1] + 1) // 2
    c0 = cc - (cols[0] + cols[-1] + 1) // 2
    t_b = thickness_from_voxels(vox, v, pixel_size_nm / os_)
    t_b[t_b < 1e-9] = 0.0  # area-weight rounding (~1e-14 nm) next to the voxel columns
    if r0 + rows[0] < 0 or c0 + cols[0] < 0 or r0 + rows[-1] >= h or c0 + cols[-1] >= w:
        raise ParameterError(
            f"the particle's projection ({rows[-1] - rows[0] + 1} x {cols[-1] - cols[0] + 1} px) "
            f"does not fit in shape_px {shape_px} at centre {(cr, cc)}")
    pad = _pad_px(im, pixel_size_nm)
    m_r = sfft.next_fast_len(h + 2 * pad)  # the fast length's extra rows go to the far side
    m_c = sfft.next_fast_len(w + 2 * pad)
    # the thickness patch on the simulation grid, trimmed to the image, whole pixels
    fr, fc = (pad + r0) * os_, (pad + c0) * os_
    a0, b0 = max(fr, pad * os_), max(fc, pad * os_)
    a1 = min(fr + t_b.shape[0], (pad + h) * os_)
    b1 = min(fc + t_b.shape[1], (pad + w) * os_)
    a1, b1 = a0 + -(-(a1 - a0) // os_) * os_, b0 + -(-(b1 - b0) // os_) * os_
    patch = np.zeros((a1 - a0, b1 - b0))
    src = t_b[a0 - fr:a1 - fr, b0 - fc:b1 - fc]
    patch[:src.shape[0], :src.shape[1]] = src
    del t_b, src
    silhouette = np.zeros((h, w), dtype=bool)
    _paste_clip(silhouette, sil_b, r0, c0)
    thickness = np.zeros((h, w), dtype=np.float32)
    _paste_clip(thickness, patch.reshape(patch.shape[0] // os_, os_, -1, os_).mean(axis=(1, 3)),
                a0 // os_ - pad, b0 // os_ - pad)
    timings["project"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    rel = hrtem_image((m_r * os_, m_c * os_), patch, (a0, b0), fine_pixel_nm=pixel_size_nm / os_,
                      imaging=im, rng=rng_film, lattice=lat,
                      origin_nm=(pad * pixel_size_nm, pad * pixel_size_nm))
    expected = rel[pad:pad + h, pad:pad + w]
    del rel, patch
    if im["dose_e_per_px"] is None:
        image = expected.astype(np.float32)
    else:
        expected = expected * im["dose_e_per_px"]
        image = (rng_noise.poisson(np.clip(expected, 0, None)) if im["noise"] else expected)
        image = image.astype(np.float32)
    timings["image"] = time.perf_counter() - t0
    lam = electron_wavelength_nm(im["voltage_kv"])
    im_truth = {k: (list(map(list, val)) if k == "reflections" else
                    list(val) if isinstance(val, tuple) else val) for k, val in im.items()}
    im_truth.update({
        "wavelength_nm": lam,
        "interaction_constant_rad_per_v_nm": interaction_constant(im["voltage_kv"]),
        "aperture_cutoff_nm_inv": _aperture_nm_inv(im, lam) if im["aperture_mrad"] else None,
        "scherzer_defocus_nm": (-1.2 * math.sqrt(float(im["cs_mm"]) * 1e6 * lam)
                                if im["cs_mm"] > 0 else 0.0),
        "underfocus": bool(im["defocus_nm"] < 0),
        "pad_px": pad,
    })
    truth.update({
        "imaging": im_truth,
        "lattice": lat,
        "lattice_convention": "V_lat = sum_g potential_v cos(2 pi (g_row y + g_col x) + phase_rad) "
                              "with (y, x) = ((row + 0.5) p, (col + 0.5) p) nm, p the pixel size",
        "shape_px": [h, w],
        "area_px": int(silhouette.sum()),
        "body_offset_px": [int(r0), int(c0)],
        "body_shape_vox": list(vox.shape),
        "timings_s": {k: round(val, 3) for k, val in timings.items()},
    })
    return HighResPhaseContrast(image=image, pixel_size_nm=float(pixel_size_nm),
                                silhouette=silhouette, thickness_nm=thickness, truth=truth,
                                body_voxels=vox)


def _paste_clip(dst, patch, r0, c0):
    h, w = dst.shape
    a0, b0 = max(r0, 0), max(c0, 0)
    a1, b1 = min(r0 + patch.shape[0], h), min(c0 + patch.shape[1], w)
    if a0 < a1 and b0 < b1:
        dst[a0:a1, b0:b1] = patch[a0 - r0:a1 - r0, b0 - c0:b1 - c0]
