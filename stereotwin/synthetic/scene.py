"""Synthetic low-resolution scenes and high-resolution single-particle images.

:func:`render_lowres_scene` places many star-shaped bodies on a field of view,
with a known ground truth per particle, and renders a bright-field image
(:func:`stereotwin.synthetic.render.bright_field`). Every particle is one of

* ``isolated``: its silhouette keeps more than ``gap_px`` pixels (Euclidean,
  between pixel centres) from every other silhouette and from the image edge;
* ``touching``: one of a pair whose silhouettes are disjoint but 4-adjacent
  (at least one pair of edge-sharing pixels), the pair isolated from the rest;
* ``overlapping``: one of a pair whose silhouettes overlap; the overlap area is
  ``overlap_fraction`` (>= 0.1, typically 0.15-0.6) of the smaller silhouette;
* ``border``: cut by the image edge (>= 25% of its silhouette visible), kept
  ``gap_px`` from every other particle.

Placement: each unit (a single particle or a pair) is rasterised once at a random
sub-pixel position and then placed by integer shifts (so its silhouette is
exactly what is drawn), with rejection sampling against an occupancy raster of
the already placed silhouettes dilated by ``gap_px``; each test costs the unit's
bounding box only, so the whole placement is O(n), not O(n^2). Projected
thicknesses of overlapping particles add (both lie in the beam path). In
``labels`` overlapping pixels take the id of the particle drawn last (ids are
drawn in increasing order).

Default particles (the paper has no synthetic bodies; chosen to resemble its
Co3O4 particles): volume-equivalent diameter lognormal with median 25 nm and
log-sd 0.2 (``size_nm``), semi-axis ratios ``1 : U(0.7, 1) : U(0.7, 1)`` in
random order, multiplicative bumps of amplitude 0.06
(:func:`stereotwin.synthetic.bodies.perturbed_ellipsoid_radius_fn`), uniform
random 3D rotation.
"""

from __future__ import annotations

import base64
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import scipy.ndimage as ndi

from stereotwin.errors import ParameterError
from stereotwin.synthetic.bodies import (
    perturbed_ellipsoid_radius_fn,
    random_rotation,
    star_body_volume_nm3,
)
from stereotwin.synthetic.render import (
    DEFAULT_IMAGING,
    bright_field,
    projected_mask_from_voxels,
    rasterize_star,
    star_tables,
    thickness_from_voxels,
    write_label_tiff,
    write_tiff,
)

__all__ = [
    "ParticleTruth",
    "Scene",
    "HighResImage",
    "HIGHRES_IMAGING",
    "render_lowres_scene",
    "render_highres_particle",
    "render_highres_body",
]

KINDS = ("isolated", "touching", "overlapping", "border")

#: Imaging defaults of the high-resolution images (200 kV, 0.102 nm/px, paper §2.1):
#: longer mean free paths at 200 kV, a thinner (holey) carbon film, a sharper point
#: spread (sigma 0.15 nm) and 2000 e/px (~1900 e/A^2, a usual HRTEM exposure of a
#: beam-stable oxide; at 200 e/px the outline is too noisy for the §2.4 convex-run fit).
HIGHRES_IMAGING: dict = {
    "mean_free_path_nm": 80.0,
    "film_thickness_nm": 10.0,
    "film_mean_free_path_nm": 160.0,
    "film_variation": 0.1,
    "film_correlation_nm": 150.0,
    "dose_e_per_px": 2000.0,
    "blur_nm": 0.15,
    "illumination_gradient": 0.01,
    "noise": True,
}


# --------------------------------------------------------------------------------------
# data classes
# --------------------------------------------------------------------------------------


def _pack_mask(mask: np.ndarray) -> dict:
    m = np.asarray(mask, dtype=bool)
    return {"shape": list(m.shape), "bits": base64.b64encode(np.packbits(m.ravel())).decode("ascii")}


def _unpack_mask(d: dict) -> np.ndarray:
    shape = tuple(d["shape"])
    n = int(np.prod(shape))
    bits = np.unpackbits(np.frombuffer(base64.b64decode(d["bits"]), dtype=np.uint8))[:n]
    return bits.astype(bool).reshape(shape)


@dataclass
class ParticleTruth:
    """Ground truth of one particle of a synthetic scene.

    Attributes
    ----------
    id : int
        Label id, >= 1.
    kind : str
        ``'isolated' | 'touching' | 'overlapping' | 'border'``.
    centre_px : (float, float)
        ``(row, col)`` of the projected star point (may lie outside the image for
        border particles).
    bbox : (int, int, int, int)
        ``(r0, c0, r1, c1)`` half-open, of the visible silhouette (inside the image).
    silhouette : (r1 - r0, c1 - c0) bool ndarray
        True silhouette within ``bbox`` (pixel centres inside the projection), also
        where another particle covers it.
    area_px : int
        Visible silhouette area, pixels.
    area_full_px : int
        Silhouette area before the image edge cut (``== area_px`` unless border).
    semi_axes_nm : tuple or None
        Semi-axes of the underlying ellipsoid (None for user-given bodies without it).
    volume_nm3 : float or None
        Body volume.
    rotation : (3, 3) ndarray
        Rotation applied to the body.
    partner_id : int or None
        The other particle of a touching / overlapping pair.
    overlap_fraction : float or None
        For overlapping pairs, ``|A cap B| / min(|A|, |B|)`` of the silhouettes.
    params : dict
        Further body parameters (e.g. ``bump_amplitude``, ``body_index``).
    """

    id: int
    kind: str
    centre_px: tuple
    bbox: tuple
    silhouette: np.ndarray
    area_px: int
    area_full_px: int = 0
    semi_axes_nm: tuple | None = None
    volume_nm3: float | None = None
    rotation: np.ndarray | None = None
    partner_id: int | None = None
    overlap_fraction: float | None = None
    params: dict = field(default_factory=dict)

    def full_mask(self, shape) -> np.ndarray:
        """The silhouette pasted into an image of ``shape`` (bool)."""
        out = np.zeros(shape, dtype=bool)
        r0, c0, r1, c1 = self.bbox
        out[r0:r1, c0:c1] = self.silhouette
        return out

    def to_dict(self) -> dict:
        return {
            "id": int(self.id),
            "kind": self.kind,
            "centre_px": [float(v) for v in self.centre_px],
            "bbox": [int(v) for v in self.bbox],
            "silhouette": _pack_mask(self.silhouette),
            "area_px": int(self.area_px),
            "area_full_px": int(self.area_full_px),
            "semi_axes_nm": None if self.semi_axes_nm is None else [float(v) for v in self.semi_axes_nm],
            "volume_nm3": None if self.volume_nm3 is None else float(self.volume_nm3),
            "rotation": None if self.rotation is None else np.asarray(self.rotation).tolist(),
            "partner_id": None if self.partner_id is None else int(self.partner_id),
            "overlap_fraction": None if self.overlap_fraction is None else float(self.overlap_fraction),
            "params": self.params,
        }

    @classmethod
    def from_dict(cls, d: dict) -> "ParticleTruth":
        return cls(
            id=int(d["id"]),
            kind=d["kind"],
            centre_px=tuple(d["centre_px"]),
            bbox=tuple(d["bbox"]),
            silhouette=_unpack_mask(d["silhouette"]),
            area_px=int(d["area_px"]),
            area_full_px=int(d.get("area_full_px", d["area_px"])),
            semi_axes_nm=None if d.get("semi_axes_nm") is None else tuple(d["semi_axes_nm"]),
            volume_nm3=d.get("volume_nm3"),
            rotation=None if d.get("rotation") is None else np.asarray(d["rotation"]),
            partner_id=d.get("partner_id"),
            overlap_fraction=d.get("overlap_fraction"),
            params=d.get("params", {}),
        )


@dataclass
class Scene:
    """A synthetic low-resolution TEM image with its ground truth.

    Attributes
    ----------
    image : (H, W) float32
        Bright-field intensity, electrons per pixel.
    pixel_size_nm : float
    labels : (H, W) int32
        0 = background, else the id of the particle drawn last at that pixel.
    particles : list of ParticleTruth
        In id order (``particles[i].id == i + 1``).
    seed : int or None
    thickness_nm : (H, W) float32 or None
        Total projected particle thickness (no film).
    imaging : dict
        The imaging parameters used.
    """

    image: np.ndarray
    pixel_size_nm: float
    labels: np.ndarray
    particles: list
    seed: object = None
    thickness_nm: np.ndarray | None = None
    imaging: dict = field(default_factory=dict)

    @property
    def isolated_ids(self) -> set:
        """Ids of the isolated particles."""
        return {p.id for p in self.particles if p.kind == "isolated"}

    def ids_of_kind(self, kind: str) -> set:
        """Ids of the particles of one kind."""
        if kind not in KINDS:
            raise ParameterError(f"kind must be one of {KINDS}, got {kind!r}")
        return {p.id for p in self.particles if p.kind == kind}

    def particle(self, pid: int) -> ParticleTruth:
        """The truth of particle ``pid``."""
        p = self.particles[pid - 1]
        if p.id != pid:
            p = next(q for q in self.particles if q.id == pid)
        return p

    def truth_dict(self) -> dict:
        return {
            "pixel_size_nm": float(self.pixel_size_nm),
            "shape": list(self.image.shape),
            "seed": self.seed if isinstance(self.seed, (int, type(None))) else str(self.seed),
            "imaging": {k: (list(v) if isinstance(v, tuple) else v) for k, v in self.imaging.items()},
            "counts": {k: len(self.ids_of_kind(k)) for k in KINDS},
            "particles": [p.to_dict() for p in self.particles],
        }

    def save(self, path, *, labels_path=None, truth_path=None) -> dict:
        """Write image TIFF, label TIFF and truth JSON.

        Parameters
        ----------
        path : str or Path
            A directory (existing, or ending in ``/``): writes ``scene.tif``,
            ``scene_labels.tif``, ``scene_truth.json`` in it. A path ending in
            ``.tif``/``.tiff``: the image there, labels and truth beside it as
            ``<stem>_labels.tif`` and ``<stem>_truth.json``. Anything else is a prefix:
            ``<prefix>.tif``, ``<prefix>_labels.tif``, ``<prefix>_truth.json``.
        labels_path, truth_path : str or Path, optional
            Override where labels / truth go.

        Returns
        -------
        dict
            ``{"image": Path, "labels": Path, "truth": Path}``.
        """
        p = Path(path)
        if str(path).endswith(("/", "\\")) or p.is_dir():
            p.mkdir(parents=True, exist_ok=True)
            img, stem = p / "scene.tif", p / "scene"
        elif p.suffix.lower() in (".tif", ".tiff"):
            img, stem = p, p.with_suffix("")
        else:
            img, stem = p.with_name(p.name + ".tif"), p
        lab = Path(labels_path) if labels_path else stem.with_name(stem.name + "_labels.tif")
        tru = Path(truth_path) if truth_path else stem.with_name(stem.name + "_truth.json")
        meta = {"generator": "stereotwin.synthetic", "seed": self.seed,
                "n_particles": len(self.particles)}
        write_tiff(img, self.image, self.pixel_size_nm, extra_metadata=meta)
        write_label_tiff(lab, self.labels, self.pixel_size_nm, extra_metadata=meta)
        tru.parent.mkdir(parents=True, exist_ok=True)
        tru.write_text(json.dumps(self.truth_dict()))
        return {"image": img, "labels": lab, "truth": tru}

    @classmethod
    def load(cls, image_path, labels_path, truth_path) -> "Scene":
        """Read a scene written by :meth:`save` (``thickness_nm`` is not stored)."""
        import tifffile

        d = json.loads(Path(truth_path).read_text())
        return cls(
            image=tifffile.imread(image_path).astype(np.float32),
            pixel_size_nm=float(d["pixel_size_nm"]),
            labels=tifffile.imread(labels_path).astype(np.int32),
            particles=[ParticleTruth.from_dict(q) for q in d["particles"]],
            seed=d.get("seed"),
            imaging=d.get("imaging", {}),
        )


@dataclass
class HighResImage:
    """A high-resolution single-particle image.

    Attributes
    ----------
    image : (H, W) float32
        Bright-field intensity, electrons per pixel.
    pixel_size_nm : float
    silhouette : (H, W) bool
        True silhouette (pixel centres inside the projection).
    thickness_nm : (H, W) float64
        Projected thickness.
    """

    image: np.ndarray
    pixel_size_nm: float
    silhouette: np.ndarray
    thickness_nm: np.ndarray | None = None

    def save(self, path, *, extra_metadata=None):
        """Write the image as an ImageJ TIFF (see :func:`render.write_tiff`)."""
        return write_tiff(path, self.image, self.pixel_size_nm, extra_metadata=extra_metadata)


# --------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------


class _Body:
    """One particle being placed: tables, local rasterisation, metadata."""

    def __init__(self, index, fn, rotation, frac, pixel_size_nm, supersample, method="table"):
        self.method = method
        self.index = index
        self.fn = fn
        self.rotation = rotation
        self.tables = star_tables(fn, rotation=rotation)
        self.frac = frac  # local star point (row, col) in [0, 1)^2
        self.pixel_size_nm = pixel_size_nm
        self.supersample = supersample
        self.rmax_px = self.tables.r_max_nm / pixel_size_nm
        self.local_centre = frac
        self.thick = self.sil = self.off = None

    def raster(self, centre, want_thickness):
        return rasterize_star(self.tables, centre, self.pixel_size_nm,
                              supersample=self.supersample, want_thickness=want_thickness,
                              method=self.method)

    def finalise(self):
        self.thick, self.sil, self.off = self.raster(self.local_centre, True)


def _overlap_count(ma, oa, mb, ob) -> int:
    r0 = max(oa[0], ob[0])
    c0 = max(oa[1], ob[1])
    r1 = min(oa[0] + ma.shape[0], ob[0] + mb.shape[0])
    c1 = min(oa[1] + ma.shape[1], ob[1] + mb.shape[1])
    if r0 >= r1 or c0 >= c1:
        return 0
    a = ma[r0 - oa[0] : r1 - oa[0], c0 - oa[1] : c1 - oa[1]]
    b = mb[r0 - ob[0] : r1 - ob[0], c0 - ob[1] : c1 - ob[1]]
    return int(np.count_nonzero(a & b))


_CROSS = ndi.generate_binary_structure(2, 1)


def _adjacent4(ma, oa, mb, ob) -> int:
    """Number of pixels of B 4-adjacent to A (A, B disjoint)."""
    pad = np.pad(ma, 1)
    dil = ndi.binary_dilation(pad, structure=_CROSS) & ~pad
    return _overlap_count(dil, (oa[0] - 1, oa[1] - 1), mb, ob)


def _union(masks_offsets):
    r0 = min(o[0] for _, o in masks_offsets)
    c0 = min(o[1] for _, o in masks_offsets)
    r1 = max(o[0] + m.shape[0] for m, o in masks_offsets)
    c1 = max(o[1] + m.shape[1] for m, o in masks_offsets)
    u = np.zeros((r1 - r0, c1 - c0), dtype=bool)
    for m, o in masks_offsets:
        u[o[0] - r0 : o[0] - r0 + m.shape[0], o[1] - c0 : o[1] - c0 + m.shape[1]] |= m
    # crop to the set pixels
    rows = np.flatnonzero(u.any(axis=1))
    cols = np.flatnonzero(u.any(axis=0))
    u = u[rows[0] : rows[-1] + 1, cols[0] : cols[-1] + 1]
    return u, (r0 + rows[0], c0 + cols[0])


def _dilate_disk(mask, radius_px):
    g = int(math.floor(radius_px))
    pad = np.pad(mask, g + 1)
    d = ndi.distance_transform_edt(~pad) <= radius_px
    return d, g + 1


def _slice_any(occ, mask, off) -> bool:
    """Does ``mask`` placed at ``off`` hit ``occ`` (clipped to the image)?"""
    h, w = occ.shape
    r0, c0 = off
    a0, b0 = max(r0, 0), max(c0, 0)
    a1, b1 = min(r0 + mask.shape[0], h), min(c0 + mask.shape[1], w)
    if a0 >= a1 or b0 >= b1:
        return False
    return bool(np.any(occ[a0:a1, b0:b1] & mask[a0 - r0 : a1 - r0, b0 - c0 : b1 - c0]))


def _slice_or(occ, mask, off) -> None:
    h, w = occ.shape
    r0, c0 = off
    a0, b0 = max(r0, 0), max(c0, 0)
    a1, b1 = min(r0 + mask.shape[0], h), min(c0 + mask.shape[1], w)
    if a0 < a1 and b0 < b1:
        occ[a0:a1, b0:b1] |= mask[a0 - r0 : a1 - r0, b0 - c0 : b1 - c0]


def _touch_distance(a: _Body, b: _Body, direction) -> float | None:
    """Smallest centre distance (px) along ``direction`` at which B's silhouette leaves A's."""
    lo, hi = 0.0, a.rmax_px + b.rmax_px + 3.0
    ca = a.local_centre
    _, sa, oa = a.raster(ca, False)

    def overlaps(s):
        _, sb, ob = b.raster((ca[0] + s * direction[0], ca[1] + s * direction[1]), False)
        return _overlap_count(sa, oa, sb, ob) > 0

    if overlaps(hi) or not overlaps(lo):
        return None
    for _ in range(16):
        mid = 0.5 * (lo + hi)
        if overlaps(mid):
            lo = mid
        else:
            hi = mid
    return hi


def _make_pair(a: _Body, b: _Body, kind: str, rng, max_tries=30):
    """Position B relative to A (both local); returns overlap fraction or None on failure."""
    for _ in range(max_tries):
        ang = rng.uniform(0, 2 * np.pi)
        d = (math.sin(ang), math.cos(ang))
        s = _touch_distance(a, b, d)
        if s is None:
            continue
        ca = a.local_centre
        if kind == "touching":
            b.local_centre = (ca[0] + s * d[0], ca[1] + s * d[1])
            _, sa, oa = a.raster(ca, False)
            _, sb, ob = b.raster(b.local_centre, False)
            if _overlap_count(sa, oa, sb, ob) == 0 and _adjacent4(sa, oa, sb, ob) > 0:
                return None  # success; no overlap fraction
            continue
        # overlapping: pull B towards A by a random factor of the touching distance
        for _inner in range(8):
            f = rng.uniform(0.35, 0.75)
            b.local_centre = (ca[0] + f * s * d[0], ca[1] + f * s * d[1])
            _, sa, oa = a.raster(ca, False)
            _, sb, ob = b.raster(b.local_centre, False)
            ov = _overlap_count(sa, oa, sb, ob)
            frac = ov / max(1, min(int(sa.sum()), int(sb.sum())))
            if 0.1 <= frac < 0.95:
                return frac
    raise ParameterError(
        f"could not build a {kind} pair from bodies {a.index} and {b.index} in {max_tries} "
        "tries; are the bodies star-shaped with a positive radius everywhere?"
    )


def _default_bodies(n, rng, size_nm, aspect_range, bump_amplitude):
    median, sd_log = size_nm
    out = []
    for _ in range(n):
        d = float(median) * math.exp(float(sd_log) * rng.standard_normal())
        ratios = np.array([1.0, rng.uniform(*aspect_range), rng.uniform(*aspect_range)])
        rng.shuffle(ratios)
        ax = (d / 2.0) * ratios / np.prod(ratios) ** (1.0 / 3.0)
        fn = perturbed_ellipsoid_radius_fn(ax, bump_amplitude, rng)
        out.append(fn)
    return out


# --------------------------------------------------------------------------------------
# low resolution scene
# --------------------------------------------------------------------------------------


def render_lowres_scene(
    *,
    shape=(2048, 2048),
    n_particles: int = 300,
    pixel_size_nm: float = 0.678,
    seed=0,
    touching_fraction: float = 0.1,
    overlapping_fraction: float = 0.1,
    include_border: bool = True,
    border_fraction: float = 0.05,
    size_nm=(25.0, 0.2),
    aspect_range=(0.7, 1.0),
    bump_amplitude: float = 0.06,
    bodies: Sequence[Callable] | None = None,
    rotate: bool = True,
    gap_px: float = 3.0,
    supersample: int = 4,
    thickness_method: str = "table",
    max_attempts: int = 2000,
    **imaging_kwargs,
) -> Scene:
    """Render a low-resolution bright-field scene of many particles with ground truth.

    Parameters
    ----------
    shape : (H, W)
        Image shape, pixels.
    n_particles : int
        Number of particles (ignored when ``bodies`` is given: one per body).
    pixel_size_nm : float
        Pixel size, nm (paper §2.1: 0.678).
    seed : int or numpy.random.Generator
        Everything is deterministic by seed.
    touching_fraction, overlapping_fraction : float
        Fractions of particles in touching / overlapping pairs (rounded to pairs).
    include_border : bool
        Place ``round(border_fraction * n)`` particles cut by the image edge.
    border_fraction : float
    size_nm : (median_nm, sigma_log)
        Lognormal volume-equivalent diameter of the default bodies.
    aspect_range : (lo, hi)
        Range of the two minor-to-major semi-axis ratios of the default bodies.
    bump_amplitude : float
        Surface bump amplitude of the default bodies.
    bodies : sequence of callables, optional
        Radius functions (nm) to place instead of the default bodies, in this order.
    rotate : bool
        Give each body a uniform random 3D rotation.
    gap_px : float
        Minimum clearance (pixel-centre distance > gap_px) of isolated particles, pairs
        and border particles from every other silhouette; also of isolated particles and
        pairs from the image edge.
    supersample : int
        Beam lines per pixel and axis for the thickness.
    thickness_method : {"table", "lines"}
        See :func:`stereotwin.synthetic.render.rasterize_star`; ``"lines"`` is exact per
        beam line for strongly non-convex bodies, ~20x slower.
    max_attempts : int
        Rejection-sampling attempts per unit before giving up.
    **imaging_kwargs
        Passed to :func:`bright_field` (defaults ``render.DEFAULT_IMAGING``).

    Returns
    -------
    Scene

    Raises
    ------
    ParameterError
        If the fractions do not add up or the scene is too dense to place everything.
    """
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    h, w = int(shape[0]), int(shape[1])
    if h < 16 or w < 16:
        raise ParameterError("shape must be at least 16 x 16 pixels")
    if bodies is not None:
        bodies = list(bodies)
        n = len(bodies)
    else:
        n = int(n_particles)
    if n < 0:
        raise ParameterError("n_particles must be >= 0")
    def _round(x):  # half up (Python's round() rounds half to even)
        return int(math.floor(x + 0.5))

    n_touch = 2 * _round(touching_fraction * n / 2.0)
    n_over = 2 * _round(overlapping_fraction * n / 2.0)
    n_border = _round(border_fraction * n) if include_border else 0
    n_iso = n - n_touch - n_over - n_border
    if n_iso < 0 or min(touching_fraction, overlapping_fraction, border_fraction) < 0:
        raise ParameterError(
            "touching_fraction + overlapping_fraction + border_fraction must be in [0, 1]"
        )
    imaging = {**DEFAULT_IMAGING, **imaging_kwargs}
    unknown = set(imaging) - set(DEFAULT_IMAGING)
    if unknown:
        raise ParameterError(f"unknown imaging parameters: {sorted(unknown)}")

    fns = bodies if bodies is not None else _default_bodies(n, rng, size_nm, aspect_range, bump_amplitude)
    plan = ["touching"] * n_touch + ["overlapping"] * n_over + ["border"] * n_border + ["isolated"] * n_iso
    body_objs = []
    for i, fn in enumerate(fns):
        rot = random_rotation(rng) if rotate else np.eye(3)
        frac = (float(rng.uniform()), float(rng.uniform()))
        body_objs.append(_Body(i, fn, rot if rotate else None, frac, pixel_size_nm, supersample,
                               thickness_method))

    occ = np.zeros((h, w), dtype=bool)
    placed = []  # (body, kind, shift, partner_index, overlap_fraction)
    i = 0
    while i < n:
        kind = plan[i]
        members = [body_objs[i]] if kind in ("isolated", "border") else [body_objs[i], body_objs[i + 1]]
        ov_frac = None
        if len(members) == 2:
            ov_frac = _make_pair(members[0], members[1], kind, rng)
        for m in members:
            m.finalise()
        union, uoff = _union([(m.sil, m.off) for m in members])
        dil, dpad = _dilate_disk(union, gap_px)
        doff = (uoff[0] - dpad, uoff[1] - dpad)
        uh, uw = union.shape
        ok = False
        for _ in range(max_attempts):
            if kind == "border":
                full_area = int(union.sum())
                edge = rng.choice(4, p=np.array([w, w, h, h], float) / (2 * (h + w)))
                # star point at a signed distance t from the edge (negative: outside)
                rmax = members[0].rmax_px
                t = rng.uniform(-0.4, 0.6) * rmax
                along = rng.uniform(0, w if edge < 2 else h)
                lc = members[0].local_centre
                if edge == 0:  # top
                    target = (t, along)
                elif edge == 1:  # bottom
                    target = (h - 1 - t, along)
                elif edge == 2:  # left
                    target = (along, t)
                else:  # right
                    target = (along, w - 1 - t)
                shift = (int(round(target[0] - lc[0])), int(round(target[1] - lc[1])))
                r0, c0 = uoff[0] + shift[0], uoff[1] + shift[1]
                a0, b0, a1, b1 = max(r0, 0), max(c0, 0), min(r0 + uh, h), min(c0 + uw, w)
                if a0 >= a1 or b0 >= b1:
                    continue
                vis = int(union[a0 - r0 : a1 - r0, b0 - c0 : b1 - c0].sum())
                if vis == full_area or vis < 0.25 * full_area:
                    continue
            else:
                lo_r, hi_r = -uoff[0] + math.ceil(gap_px), h - math.ceil(gap_px) - uh - uoff[0]
                lo_c, hi_c = -uoff[1] + math.ceil(gap_px), w - math.ceil(gap_px) - uw - uoff[1]
                if hi_r < lo_r or hi_c < lo_c:
                    break
                shift = (int(rng.integers(lo_r, hi_r + 1)), int(rng.integers(lo_c, hi_c + 1)))
            if _slice_any(occ, union, (uoff[0] + shift[0], uoff[1] + shift[1])):
                continue
            ok = True
            break
        if not ok:
            raise ParameterError(
                f"scene too dense: could place only {len(placed)} of {n} particles "
                f"(a {kind} unit failed {max_attempts} times); enlarge shape, reduce "
                "n_particles or the particle size"
            )
        _slice_or(occ, dil, (doff[0] + shift[0], doff[1] + shift[1]))
        base = len(placed)
        for j, m in enumerate(members):
            partner = None if len(members) == 1 else base + (1 - j)
            placed.append((m, kind, shift, partner, ov_frac))
        i += len(members)

    thick = np.zeros((h, w), dtype=np.float64)
    labels = np.zeros((h, w), dtype=np.int32)
    truths = []
    for k, (m, kind, shift, partner, ov_frac) in enumerate(placed):
        pid = k + 1
        r0, c0 = m.off[0] + shift[0], m.off[1] + shift[1]
        ph, pw = m.sil.shape
        a0, b0, a1, b1 = max(r0, 0), max(c0, 0), min(r0 + ph, h), min(c0 + pw, w)
        sub_t = m.thick[a0 - r0 : a1 - r0, b0 - c0 : b1 - c0]
        sub_s = m.sil[a0 - r0 : a1 - r0, b0 - c0 : b1 - c0]
        thick[a0:a1, b0:b1] += sub_t
        labels[a0:a1, b0:b1][sub_s] = pid
        rows = np.flatnonzero(sub_s.any(axis=1))
        cols = np.flatnonzero(sub_s.any(axis=0))
        bb = (a0 + rows[0], b0 + cols[0], a0 + rows[-1] + 1, b0 + cols[-1] + 1)
        sil = sub_s[rows[0] : rows[-1] + 1, cols[0] : cols[-1] + 1].copy()
        fn = m.fn
        semi = getattr(fn, "semi_axes_nm", None)
        vol = getattr(fn, "volume_nm3", None)
        if vol is None:
            vol = star_body_volume_nm3(fn)
        params = {"body_index": m.index}
        if hasattr(fn, "bump_amplitude"):
            params["bump_amplitude"] = fn.bump_amplitude
        truths.append(
            ParticleTruth(
                id=pid,
                kind=kind,
                centre_px=(m.local_centre[0] + shift[0], m.local_centre[1] + shift[1]),
                bbox=tuple(int(v) for v in bb),
                silhouette=sil,
                area_px=int(sil.sum()),
                area_full_px=int(m.sil.sum()),
                semi_axes_nm=None if semi is None else tuple(float(v) for v in semi),
                volume_nm3=float(vol),
                rotation=np.eye(3) if m.rotation is None else np.asarray(m.rotation),
                partner_id=None if partner is None else partner + 1,
                overlap_fraction=ov_frac,
                params=params,
            )
        )
    image = bright_field(thick, pixel_size_nm=pixel_size_nm, rng=rng, **imaging)
    return Scene(
        image=image,
        pixel_size_nm=float(pixel_size_nm),
        labels=labels,
        particles=truths,
        seed=seed if not isinstance(seed, np.random.Generator) else None,
        thickness_nm=thick.astype(np.float32),
        imaging=imaging,
    )


# --------------------------------------------------------------------------------------
# high resolution
# --------------------------------------------------------------------------------------


def _pad(arr, n, value=0):
    return np.pad(arr, n, constant_values=value)


def render_highres_particle(
    voxels,
    voxel_size_nm: float,
    *,
    pixel_size_nm: float = 0.102,
    padding_nm: float = 10.0,
    seed=0,
    axis: int = 0,
    **imaging_kwargs,
) -> HighResImage:
    """High-resolution bright-field image of one voxelised particle.

    Parameters
    ----------
    voxels : (z, y, x) bool ndarray
        Closed voxel set, e.g. from :func:`bodies.union_of_balls`.
    voxel_size_nm : float
    pixel_size_nm : float
        Output pixel size (paper §2.1: 0.102 nm).
    padding_nm : float
        Empty border added around the voxel grid's projection, nm.
    seed : int or numpy.random.Generator
    axis : int
        Beam axis of ``voxels`` (default 0 = z).
    **imaging_kwargs
        Passed to :func:`bright_field` (defaults ``HIGHRES_IMAGING``).

    Returns
    -------
    HighResImage
    """
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    t = thickness_from_voxels(voxels, voxel_size_nm, pixel_size_nm, axis=axis)
    sil = projected_mask_from_voxels(voxels, voxel_size_nm, pixel_size_nm, axis=axis)
    npad = int(math.ceil(padding_nm / pixel_size_nm))
    t, sil = _pad(t, npad), _pad(sil, npad, False)
    imaging = {**HIGHRES_IMAGING, **imaging_kwargs}
    img = bright_field(t, pixel_size_nm=pixel_size_nm, rng=rng, **imaging)
    return HighResImage(image=img, pixel_size_nm=float(pixel_size_nm), silhouette=sil, thickness_nm=t)


def render_highres_body(
    radius_fn,
    *,
    pixel_size_nm: float = 0.102,
    padding_nm: float = 10.0,
    seed=0,
    rotation=None,
    supersample: int = 2,
    **imaging_kwargs,
) -> HighResImage:
    """High-resolution bright-field image of one star-shaped body.

    Parameters
    ----------
    radius_fn : callable
        Radius function in nm (see :mod:`stereotwin.synthetic.bodies`).
    pixel_size_nm, padding_nm, seed : see :func:`render_highres_particle`
    rotation : (3, 3) array_like, optional
        Rotation applied before projection.
    supersample : int
        Beam lines per pixel and axis.
    **imaging_kwargs
        Passed to :func:`bright_field` (defaults ``HIGHRES_IMAGING``).

    Returns
    -------
    HighResImage
        The star point projects onto the centre pixel ``(n // 2, n // 2)``.
    """
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    tables = star_tables(radius_fn, rotation=rotation)
    half = int(math.ceil((tables.r_max_nm + padding_nm) / pixel_size_nm)) + 2
    n = 2 * half + 1
    thick, sil, (r0, c0) = rasterize_star(tables, (half, half), pixel_size_nm, supersample=supersample)
    t = np.zeros((n, n))
    s = np.zeros((n, n), dtype=bool)
    t[r0 : r0 + thick.shape[0], c0 : c0 + thick.shape[1]] = thick
    s[r0 : r0 + sil.shape[0], c0 : c0 + sil.shape[1]] = sil
    imaging = {**HIGHRES_IMAGING, **imaging_kwargs}
    img = bright_field(t, pixel_size_nm=pixel_size_nm, rng=rng, **imaging)
    return HighResImage(image=img, pixel_size_nm=float(pixel_size_nm), silhouette=s, thickness_nm=t)
