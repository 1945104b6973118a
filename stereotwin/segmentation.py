"""Segmentation of low- and high-resolution TEM images into particles (paper §2.1).

The paper segments the particle phase of the low-resolution image "using thresholding
[Otsu]" and then removes overlapping particles by hand. A service must do the second step
automatically, say why each particle was rejected and let a person override every decision
(READING.md item 11). This module does both:

1. optional background flattening, then Gaussian smoothing;
2. Otsu's threshold (§2.1; the default edge) or an edge-accurate threshold (``edge='local'``);
3. automatic polarity (bright field: particles darker than the background);
4. holes filled, connected components (``skimage.measure.label``);
5. one :class:`ParticleRecord` per component, accepted or rejected with a reason.

Choices where the paper is silent (each one a parameter):

- **Polarity** ``'auto'``: the background is the phase that holds most of the image-border
  pixels (particles that touch the border are a minority of it on any usable LR image); when
  the border is ambiguous (40-60 %), the phase holding most pixels of the whole image is the
  background. ``'dark'`` (bright field) / ``'bright'`` (dark field, HAADF) override it.
- **Background flattening** ``background_sigma_nm=None`` (off). Otsu's threshold in the paper
  is global, and the generator's background (film variation and illumination gradient of
  ~2 %) is far below the particle contrast (~40 %), so the default keeps the paper's
  operation. For an uneven illumination give a scale larger than the particle spacing:
  the background is the median of blocks of ~sigma/2 pixels (robust to particles covering
  less than half of a block, for either polarity, no threshold needed), Gaussian-smoothed
  with ``sigma``, interpolated back and subtracted (the global median is added back).
  Independently of this, the local edge and the touching test use their own local
  background level map (``local_background_nm``).
- **Connectivity** 8 (``connectivity=2``): two particles meeting diagonally form one
  component, which is then rejected as an agglomerate rather than accepted as two particles.
- **Rejection reasons**, first match wins: ``'border'`` (bounding box touches the image edge:
  the projection is cut), ``'too_small'`` (area below ``min_area_nm2``), ``'agglomerate'``
  (any of: solidity below ``solidity_min``; two or more distance-transform maxima of depth
  >= ``max(core_depth_min_px, core_depth_frac * max distance)`` (h-maxima) joined by a neck,
  i.e. a saddle of the distance transform below ``core_neck_ratio_max`` (0.7) of the lower
  core's peak (``neck_ratio``, :func:`_neck_ratio`; without a neck, several cores are the
  ridge of one elongated or irregular particle: two cores alone, with the old thickness
  cutoff 0.16, rejected 5-13 % of isolated hull-field bodies, the most elongated, a bias
  towards round projections); another component
  closer than ``neighbour_gap_px``; another component joined to it by pixels that depart
  from the local background by more than ``touch_k_sigma`` noise sigmas, i.e. particles
  that touch in the specimen but were split by the threshold; a projected thickness that
  no single convex particle has, ``thickness_misfit > thickness_misfit_max``: stacked
  particles add their thicknesses, see :func:`_thickness_misfit`), ``'not_star_shaped'``
  (a ray from the centre of mass leaves the mask and re-enters it more than
  ``star_tolerance_px`` further out; the radius function ``eq:rtwod_measured`` is a
  supremum and would jump there). Every criterion that fires is kept in
  ``ParticleRecord.flags``. Shape alone cannot see an overlap of 10-60 % of the smaller
  particle (solidity stays at 0.93-0.98, the distance transform often keeps one maximum);
  the thickness test is what separates them on mass-thickness images (measured on the
  synthetic generator: misfit <= 0.09 for every isolated default particle, up to 0.26 for
  isolated non-ellipsoidal bodies of the hull reference field, >= 0.195 for overlapping
  pairs; threshold 0.185). Defaults were chosen on the synthetic generator and the hull
  reference field and are reported with their measured effect in ``docs/segmentation.md``.
- **Edge** (READING.md item 13): in bright field the thin rim of a particle is faint, so the
  global Otsu threshold, halfway between particle and background grey levels, puts the
  outline inside the true edge (measured: -1.8 px in radius, -19 % in area at 0.678 nm/px).
  ``edge='local'`` grows every Otsu component (hysteresis) into the pixels that depart from
  the *local* background level by more than ``local_k_sigma`` (default 5) times the
  background noise; the level is a normalised Gaussian convolution (scale
  ``local_background_nm``) of pixels well away from the Otsu phase, the noise 1.4826 x MAD of
  the residual. The level of the edge depends on blur and noise: k = 5 is within 0.6 px of
  the true edge for doses 300-3000 e/px and blur 0.3-1 nm (docs/segmentation.md). The
  default stays Otsu, as in the paper.
- **Polarity symmetry**: a bright-particle image is negated and thresholded in the same
  "dark particle" orientation, so an inverted image gives the same components.

Implementation: the per-component measures are defined on each component's crop (the
functions ``_convex_lattice_count``, ``_h_maxima_count``, ``_star_defect``,
``_thickness_misfit``) and computed for all components at once (``_measure``: pixel-list
reductions, one distance transform of a canvas of all bounding boxes, batched hull chains,
rays and least squares); the tests check every field against the per-component functions.

Overrides never lose the automatic decision: ``auto_accepted`` / ``auto_reason`` stay on each
record, ``Segmentation.with_overrides`` returns a new object and overriding a particle back to
its automatic decision restores it exactly.
"""

from __future__ import annotations

import dataclasses
import io
import math
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np
from scipy import ndimage as ndi
from scipy.spatial import ConvexHull, QhullError

from .errors import ConstantImageError, ImageError, NonFiniteImageError, ParameterError
from .jsonable import to_jsonable

__all__ = [
    "REASONS",
    "ParticleRecord",
    "Segmentation",
    "segment_lowres",
    "segment_highres",
    "overlay_png",
]

#: automatic rejection reasons, in the order in which they are tested
REASONS = ("border", "too_small", "agglomerate", "not_star_shaped")
#: reason of a particle a person excluded
EXCLUDED_BY_USER = "excluded_by_user"


@dataclass(frozen=True)
class ParticleRecord:
    """One connected component of the segmented particle phase.

    Attributes
    ----------
    id : int
        Label of the component in ``Segmentation.labels`` (1..N).
    accepted : bool
        Current decision (automatic, or a person's override).
    reason : str or None
        Why it is rejected: one of :data:`REASONS` or ``'excluded_by_user'``; ``None`` when
        accepted (automatically or included by a person).
    auto_accepted, auto_reason : bool, str or None
        The automatic decision, kept so that overrides are reversible.
    overridden : bool
        True when ``accepted`` comes from a person's override that differs from the
        automatic decision.
    flags : tuple of str
        Every automatic criterion that fired (the reason is the first of them).
    centroid_px : (float, float)
        Centre of mass ``(row, col)`` of the component's pixels, in pixels.
    area_px : int
        Number of pixels.
    area_nm2 : float
        ``area_px * pixel_size_nm**2``.
    equivalent_radius_nm : float
        Radius of the disc of the same area, ``sqrt(area_nm2 / pi)``.
    bbox : (int, int, int, int)
        ``(r0, c0, r1, c1)``, half-open, in pixels.
    touches_border : bool
        The bounding box reaches the image edge.
    solidity : float
        ``area_px`` over the number of lattice points of the convex hull of the pixel centres
        (Pick: ``A + B/2 + 1``), at most 1; ~1 for a digitised convex set.
    n_cores : int
        Number of maxima of the distance transform of depth >= ``core_depth_px`` (h-maxima).
    core_depth_px : float
        The depth ``h`` used for this component, in pixels.
    max_distance_px : float
        Largest distance from a pixel of the component to the background (inscribed radius).
    star_defect_px : float
        Largest, over rays from the centroid, of (last inside sample - first outside sample):
        how far a ray leaving the mask re-enters it. 0 for a star-shaped mask; ``inf`` when the
        centroid lies outside the mask.
    neighbour_gap_px : float or None
        ``None`` when no other component lies within ``neighbour_gap_px`` of this one,
        otherwise that parameter's value (the component has a close neighbour).
    touching_components : int
        Number of other components joined to this one by pixels that differ from the local
        background by more than ``local_k_sigma`` times its noise (particles that touch in
        the specimen but that the threshold split apart); > 0 makes it an agglomerate.
    thickness_misfit : float
        Relative RMS residual of a quadratic fit to the squared projected thickness over the
        component's interior (``nan`` when not computed): ~0.05 for one convex particle,
        0.25-0.4 for two stacked (overlapping) ones; see :func:`_thickness_misfit`.
    mean_intensity : float
        Mean grey value of the (unsmoothed) image over the component (summed in float64).
    neck_ratio : float
        For two or more cores: min over the cores but the highest of (distance-transform level
        of the saddle through which the core joins a higher one) / (the core's own peak
        distance), see :func:`_neck_ratio`; 1.0 for one core. Low (< 0.5) at the neck of two
        touching particles, 0.8-0.95 along one elongated particle.
    """

    id: int
    accepted: bool
    reason: str | None
    auto_accepted: bool
    auto_reason: str | None
    overridden: bool
    flags: tuple[str, ...]
    centroid_px: tuple[float, float]
    area_px: int
    area_nm2: float
    equivalent_radius_nm: float
    bbox: tuple[int, int, int, int]
    touches_border: bool
    solidity: float
    n_cores: int
    core_depth_px: float
    max_distance_px: float
    star_defect_px: float
    neighbour_gap_px: float | None
    touching_components: int
    thickness_misfit: float
    mean_intensity: float
    neck_ratio: float = 1.0

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (plain Python numbers, lists for tuples, ``None`` for inf)."""
        out = {}
        for f in dataclasses.fields(self):
            out[f.name] = to_jsonable(getattr(self, f.name))
        return out


@dataclass(frozen=True)
class Segmentation:
    """Result of :func:`segment_lowres` / :func:`segment_highres`.

    Attributes
    ----------
    labels : ndarray, shape (H, W), int32
        Component labels, 0 = background; ``particles[k].id`` indexes it.
    particles : list of ParticleRecord
        One record per component, in label order.
    pixel_size_nm : float
        Pixel size in nm.
    threshold : float
        Grey-level threshold that defines the edge (Otsu's, or the local one), on the
        flattened, smoothed image.
    polarity : {'dark', 'bright'}
        ``'dark'``: particles darker than the background (bright field).
    parameters : dict
        Every parameter used and the derived levels (Otsu threshold, background level and
        noise, ...), JSON-ready.
    main_id : int or None
        For :func:`segment_highres`: the id of the main particle.
    """

    labels: np.ndarray
    particles: list[ParticleRecord]
    pixel_size_nm: float
    threshold: float
    polarity: str
    parameters: dict = field(default_factory=dict)
    main_id: int | None = None

    @property
    def accepted_ids(self) -> list[int]:
        """Ids of the accepted particles, ascending."""
        return [p.id for p in self.particles if p.accepted]

    @property
    def rejected_ids(self) -> list[int]:
        """Ids of the rejected particles, ascending."""
        return [p.id for p in self.particles if not p.accepted]

    def record(self, particle_id: int) -> ParticleRecord:
        """The record of one particle; raises ParameterError for an unknown id."""
        index = self._index()
        if particle_id not in index:
            raise ParameterError(f"no particle with id {particle_id!r} in this segmentation")
        return self.particles[index[particle_id]]

    def _index(self) -> dict[int, int]:
        return {p.id: k for k, p in enumerate(self.particles)}

    def with_overrides(self, overrides: Mapping[int, bool]) -> "Segmentation":
        """A copy in which a person's decisions replace the automatic ones.

        Parameters
        ----------
        overrides : mapping int -> bool
            Particle id -> accept (True) or exclude (False). Applied on top of the current
            decisions. Including a particle sets ``reason=None``; excluding one sets
            ``reason='excluded_by_user'``. Overriding a particle to its automatic decision
            restores the automatic record (reason included), so every override is reversible.

        Raises
        ------
        ParameterError
            For an id that is not a particle of this segmentation or a value that is not a bool.
        """
        if not isinstance(overrides, Mapping):
            raise ParameterError("overrides must be a mapping of particle id -> bool")
        index = self._index()
        particles = list(self.particles)
        for pid, accept in overrides.items():
            if isinstance(pid, (bool, np.bool_)) or not isinstance(pid, (int, np.integer)):
                raise ParameterError(f"particle id must be an int, got {pid!r}")
            if int(pid) not in index:
                raise ParameterError(
                    f"no particle with id {int(pid)} in this segmentation "
                    f"(ids are 1..{len(self.particles)})"
                )
            if not isinstance(accept, (bool, np.bool_)):
                raise ParameterError(f"override of particle {int(pid)} must be True or False")
            k = index[int(pid)]
            rec = particles[k]
            accept = bool(accept)
            if accept == rec.auto_accepted:
                new = dataclasses.replace(
                    rec, accepted=rec.auto_accepted, reason=rec.auto_reason, overridden=False
                )
            else:
                new = dataclasses.replace(
                    rec,
                    accepted=accept,
                    reason=None if accept else EXCLUDED_BY_USER,
                    overridden=True,
                )
            particles[k] = new
        return dataclasses.replace(self, particles=particles)

    def without_overrides(self) -> "Segmentation":
        """A copy with every automatic decision restored."""
        return self.with_overrides({p.id: p.auto_accepted for p in self.particles})

    def accepted_mask(self) -> np.ndarray:
        """Boolean (H, W) mask of the accepted particles."""
        lut = np.zeros(len(self.particles) + 1, dtype=bool)
        for p in self.particles:
            lut[p.id] = p.accepted
        return lut[self.labels]

    def to_records(self) -> list[dict[str, Any]]:
        """JSON-ready list of the particle records (one dict each)."""
        return [p.to_dict() for p in self.particles]


# --------------------------------------------------------------------------- helpers


def _positive(name, value, *, allow_zero=False, allow_none=False):
    if value is None and allow_none:
        return None
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ParameterError(f"{name} must be a number, got {value!r}")
    value = float(value)
    if not math.isfinite(value) or value < 0 or (value == 0 and not allow_zero):
        bound = ">= 0" if allow_zero else "> 0"
        raise ParameterError(f"{name} must be finite and {bound}, got {value!r}")
    return value


def _check_image(image) -> np.ndarray:
    a = np.asarray(image)
    if a.ndim != 2:
        raise ImageError(f"image must be 2-D (H, W), got shape {a.shape}")
    if a.shape[0] < 3 or a.shape[1] < 3:
        raise ImageError(f"image of shape {a.shape} is too small to segment")
    if not (np.issubdtype(a.dtype, np.number) or a.dtype == bool) or np.iscomplexobj(a):
        raise ImageError(f"image must be real-valued, got dtype {a.dtype}")
    a = a.astype(np.float32, copy=False)
    if not np.isfinite(a).all():
        raise NonFiniteImageError("image has NaN or infinite pixels")
    if float(a.max()) == float(a.min()):
        raise ConstantImageError("all pixels have the same value: nothing to segment")
    return a


def _otsu(values: np.ndarray) -> float:
    """Otsu's threshold (Otsu 1979, paper §2.1) of a set of grey values (256 bins)."""
    from skimage.filters import threshold_otsu

    return float(threshold_otsu(values, nbins=256))


def _border_pixels(a: np.ndarray) -> np.ndarray:
    return np.concatenate([a[0, :], a[-1, :], a[1:-1, 0], a[1:-1, -1]])


def _flatten_background(img: np.ndarray, sigma_px: float) -> tuple[np.ndarray, dict]:
    """Subtract a smooth background: median of blocks, Gaussian-smoothed, upsampled.

    The image is cut into blocks of ``~sigma_px / 2`` pixels; the median of each block is
    the background wherever particles cover less than half of it (either polarity, no
    threshold needed), then smoothed with a Gaussian of ``sigma_px`` and interpolated back.
    The global median of the background is added back, so grey levels keep their scale.
    """
    h, w = img.shape
    block = int(max(2, min(sigma_px / 2.0, h / 4.0, w / 4.0)))
    hb, wb = -(-h // block), -(-w // block)
    padded = np.pad(img, ((0, hb * block - h), (0, wb * block - w)), mode="edge")
    med = np.median(padded.reshape(hb, block, wb, block).transpose(0, 2, 1, 3)
                    .reshape(hb, wb, block * block), axis=2)
    med = ndi.gaussian_filter(med, sigma_px / block, mode="nearest")
    bg = ndi.zoom(med, block, order=1, mode="nearest", grid_mode=True)[:h, :w]
    out = (img - bg + float(np.median(med))).astype(np.float32)
    return out, {"background_block_px": block}


def _decide_polarity(img: np.ndarray, t: float) -> tuple[str, dict]:
    """'dark' if the background (majority of border pixels, else of all pixels) is above t."""
    border = _border_pixels(img)
    frac_border_above = float(np.mean(border > t))
    if abs(frac_border_above - 0.5) >= 0.1:
        pol = "dark" if frac_border_above > 0.5 else "bright"
        how = "border"
    else:
        frac_all_above = float(np.mean(img > t))
        pol = "dark" if frac_all_above > 0.5 else "bright"
        how = "all_pixels"
    return pol, {"polarity_from": how, "border_fraction_above_threshold": frac_border_above}


def _background_model(sm: np.ndarray, fg_otsu: np.ndarray, sigma_px: float, *,
                      margin_px: int) -> tuple[np.ndarray, float, dict]:
    """Local background level map and its noise, from pixels away from the Otsu phase.

    The level is a normalised Gaussian convolution (scale ``sigma_px``) of the pixels farther
    than ``margin_px`` from the Otsu particle phase, computed on a block-averaged image; the
    noise is 1.4826 x the median absolute deviation of (image - level) over those pixels.

    Returns
    -------
    level : (H, W) float32
    noise : float
    info : dict
    """
    h, w = sm.shape
    block = max(1, min(int(sigma_px // 4), 64))
    # exclusion zone around the particle phase
    far = ~ndi.binary_dilation(fg_otsu, iterations=int(margin_px))
    if far.sum() < 100:
        far = ~fg_otsu
    if block > 1:
        # block sums (float64) without padded whole-image copies; the last, partial blocks
        # sum what they hold (as zero padding would)
        starts_r, starts_c = np.arange(0, h, block), np.arange(0, w, block)
        v = np.where(far, sm, np.float32(0.0))
        # (along rows first: contiguous, ~7x faster than axis 0 first; the sums of float32
        # values in float64 are exact, so the order does not change them)
        vs = np.add.reduceat(np.add.reduceat(v, starts_c, axis=1, dtype=np.float64),
                             starts_r, axis=0)
        del v
        ms = np.add.reduceat(np.add.reduceat(far.view(np.uint8), starts_c, axis=1,
                                             dtype=np.int64), starts_r, axis=0).astype(np.float64)
    else:
        vs = np.where(far, sm, 0.0).astype(np.float64)
        ms = far.astype(np.float64)
    s = sigma_px / block
    num = ndi.gaussian_filter(vs, s, mode="reflect")
    den = ndi.gaussian_filter(ms, s, mode="reflect")
    fill = float(vs.sum() / max(ms.sum(), 1.0))
    small = np.where(den > 1e-6, num / np.maximum(den, 1e-6), fill)
    if block > 1:
        level = _upsample_linear(small, block, h, w)
    else:
        level = small.astype(np.float32)
    step = max(1, int(round(math.sqrt(sm.size / 1e6))))  # ~1e6 samples are plenty
    sub_far = far[::step, ::step]
    res = (sm[::step, ::step] - level[::step, ::step])[sub_far]
    med = float(np.median(res))
    noise = 1.4826 * float(np.median(np.abs(res - med)))
    if noise <= 0:  # noise-free image: any departure from the background counts
        noise = 1e-6 * max(float(np.abs(sm).max()), 1.0)
    return level, noise, {"background_level": float(np.median(level)),
                          "background_noise": noise, "background_block_px": block}


def _upsample_linear(small: np.ndarray, block: int, h: int, w: int) -> np.ndarray:
    """Linear interpolation of a block grid back to pixels, as float32 (h, w).

    The same operation as ``ndi.zoom(small, block, order=1, mode='nearest',
    grid_mode=True)[:h, :w]`` (block centres at ``(q + 1/2) block - 1/2``, constant beyond the
    outer block centres), computed separably: the output pixel ``q block + j`` lies at the
    fixed offset ``t_j = (j + 1/2) / block - 1/2`` from block centre ``q``, so each output
    row/column is one weighted sum of two neighbouring rows/columns of ``small``
    (|difference to zoom| ~1e-13 relative, zoom is ~5x slower on 4096^2).
    """
    hb, wb = small.shape
    t = (np.arange(block) + 0.5) / block - 0.5  # (block,) offsets in block units

    def along_first(a, dtype):
        # a: (n, m) -> (n * block, m) along axis 0, 'nearest' beyond the end centres; each
        # output row is computed in float64 and stored as dtype
        prev = np.concatenate([a[:1], a[:-1]], axis=0)
        nxt = np.concatenate([a[1:], a[-1:]], axis=0)
        k = int(np.count_nonzero(t < 0))  # offsets j < k point to the previous centre
        out = np.empty((a.shape[0], block, a.shape[1]), dtype=dtype)
        tmp = np.empty(a.shape)
        tmp2 = np.empty(a.shape)
        for j in range(block):  # block <= 64 slices, each a whole (n, m) weighted sum
            if j < k:
                np.multiply(prev, -t[j], out=tmp)
                np.multiply(a, 1.0 + t[j], out=tmp2)
            else:
                np.multiply(a, 1.0 - t[j], out=tmp)
                np.multiply(nxt, t[j], out=tmp2)
            np.add(tmp, tmp2, out=out[:, j, :], casting="same_kind")
        return out.reshape(a.shape[0] * block, a.shape[1])

    cols = along_first(np.ascontiguousarray(small.T), np.float64)[:w].T  # (hb, w)
    return along_first(np.ascontiguousarray(cols), np.float32)[:h]      # (h, w)


def _fill_holes(fg: np.ndarray, connectivity: int) -> np.ndarray:
    """Fill holes: background components (dual connectivity) that do not reach the border.

    Only the partition into background components matters (not their numbering), so the
    faster ``scipy.ndimage.label`` labels them (~1.8x skimage's on a mostly-background image).
    """
    dual = ndi.generate_binary_structure(2, 3 - connectivity)
    bl, n_bl = ndi.label(~fg, structure=dual)
    outside = np.zeros(int(n_bl) + 1, dtype=bool)
    outside[np.unique(_border_pixels(bl))] = True
    outside[0] = True  # label 0 is the foreground itself
    if outside.all():  # no hole: skip the whole-image lookup
        return fg
    return fg | ~outside[bl]


def _convex_lattice_count(m: np.ndarray) -> float:
    """Lattice points of the convex hull of a mask's pixel centres, ~ A + P/2 + 1 (Pick).

    The hull of the pixel centres is the hull of the first and last pixel of every row.
    """
    rows = np.flatnonzero(m.any(axis=1))
    sub = m[rows]
    first = np.argmax(sub, axis=1)
    last = sub.shape[1] - 1 - np.argmax(sub[:, ::-1], axis=1)
    pts = np.concatenate([np.column_stack([rows, first]), np.column_stack([rows, last])])
    pts = np.unique(pts, axis=0).astype(np.float64)
    if len(pts) < 3:
        return float(m.sum())
    try:
        hull = ConvexHull(pts)
    except (QhullError, ValueError):
        return float(m.sum())  # collinear (a line of pixels): the hull is the pixels
    # in 2-D, hull.volume is the area and hull.area the perimeter
    return float(hull.volume + hull.area / 2.0 + 1.0)


def _h_maxima_count(dist: np.ndarray, h: float) -> int:
    """Number of maxima of ``dist`` with dynamic (depth) >= h.

    The h-maxima transform: ``rec`` = morphological reconstruction by dilation of
    ``dist - h`` under ``dist``; every dome of depth >= h becomes one flat regional maximum
    of ``rec``, so the count is the number of regional maxima (8-connected plateaus) of
    ``rec``. (Labelling ``skimage.morphology.h_maxima`` instead would count two equal peaks
    of one dome that are not adjacent, common on distance transforms, as two cores.)
    """
    from skimage.measure import label as sklabel
    from skimage.morphology import local_maxima, reconstruction

    if float(dist.max()) <= h:
        return 1
    # one 8-connected plateau of local maxima: one core, no reconstruction needed
    peaks = (dist == ndi.maximum_filter(dist, size=3, mode="constant")) & (dist > 0)
    if int(sklabel(peaks, connectivity=2).max()) <= 1:
        return 1
    rec = reconstruction(dist - h, dist, method="dilation")
    lm = local_maxima(rec, connectivity=2, allow_borders=True) & (dist > h)
    return max(1, int(sklabel(lm, connectivity=2).max()))


def _neck_ratio(dist: np.ndarray, h: float) -> float:
    """How deep the neck between distance-transform cores is, relative to the cores.

    The cores are those of :func:`_h_maxima_count` (regional maxima of the reconstruction
    of ``dist - h`` under ``dist``, 8-connected). For each core but the highest, with peak
    ``p`` (largest ``dist`` on it), the saddle ``s`` is the highest level ``t`` at which the
    core and a higher (or an equal, earlier) core lie in one 8-connected component of
    ``dist >= t``. Returns ``min s / p`` over those cores (1.0 for fewer than two cores).

    Two touching or barely overlapping particles meet at a neck: ``s / p`` is the neck's
    half-width over the smaller particle's inscribed radius (measured < 0.6). Along one
    elongated or irregular particle the distance transform has several maxima on a ridge
    whose saddles stay near the peaks (measured 0.79-0.95 on isolated bodies of the hull
    reference field), as does an overlap of more than about half of the smaller particle
    (two discs of radius R at distance d: ``s / p = sqrt(1 - d^2 / 4 R^2)``), which the
    thickness test catches instead.

    Parameters
    ----------
    dist : (h, w) float ndarray
        Distance transform of one component (0 outside), px.
    h : float
        Core depth, px.

    Returns
    -------
    float
        In (0, 1].
    """
    from skimage.morphology import local_maxima, reconstruction

    struct = np.ones((3, 3), dtype=bool)
    if float(dist.max()) <= h:
        return 1.0
    rec = reconstruction(dist - h, dist, method="dilation")
    lm = local_maxima(rec, connectivity=2, allow_borders=True) & (dist > h)
    lab, n = ndi.label(lm, structure=struct)
    if n < 2:
        return 1.0
    peaks = np.asarray(ndi.maximum(dist, lab, index=np.arange(1, n + 1)), dtype=np.float64)
    order = np.argsort(-peaks, kind="stable")
    levels = np.unique(dist[dist > 0])
    ratio = 1.0
    for rank in range(1, n):
        i = int(order[rank])
        mine = lab == i + 1
        higher = np.isin(lab, order[:rank] + 1)
        lv = levels[levels <= peaks[i]]
        lo, hi = 0, lv.size - 1   # at lv[0] the whole component is one set: connected
        while lo < hi:            # largest level index at which they are connected
            mid = (lo + hi + 1) // 2
            cl, _ = ndi.label(dist >= lv[mid], structure=struct)
            own = cl[mine]
            own = own[own > 0]
            if own.size and np.isin(cl[higher], own).any():
                lo = mid
            else:
                hi = mid - 1
        ratio = min(ratio, float(lv[lo] / peaks[i]))
    return ratio


def _thickness_misfit(mask, dist, work, bg, model, min_depth_px=2.0) -> float:
    """How far a component's projected thickness is from that of one convex particle.

    For an ellipsoid the squared projected thickness is a quadratic function of the image
    position, ``t^2 = t0^2 (1 - q(x))`` with ``q`` a positive quadratic form, and smooth
    convex particles are close to it; two particles on top of each other add their
    thicknesses, which no single quadratic matches. The thickness is estimated from the
    (smoothed, particle-dark) image and the local background level: Beer-Lambert
    ``t ~ -ln(I / I_bg)`` (bright field) or linear ``t ~ (I_bg - I) / |I_bg|`` (the
    orientation-corrected grey values, e.g. for dark field). The fit uses the pixels at
    least ``min_depth_px`` inside (the blurred rim is excluded) and returns
    RMS(residual) / mean(t^2); ``nan`` if fewer than 12 such pixels.
    """
    inner = mask & (dist >= min_depth_px + 1.0)  # dist is measured on the padded crop
    if int(inner.sum()) < 12:
        return math.nan
    w = work[inner].astype(np.float64)
    b = bg[inner].astype(np.float64)
    if model == "beer_lambert":
        a = -np.log(np.clip(w / b, 1e-6, None))
    else:
        a = (b - w) / np.abs(b)
    y = a * a
    my = float(y.mean())
    if not my > 0:
        return math.nan
    rr, cc = np.nonzero(inner)
    rr = rr - rr.mean()
    cc = cc - cc.mean()
    x = np.column_stack([np.ones_like(rr, dtype=np.float64), rr, cc, rr * rr, rr * cc, cc * cc])
    try:
        coef = np.linalg.solve(x.T @ x, x.T @ y)
    except np.linalg.LinAlgError:
        coef, *_ = np.linalg.lstsq(x, y, rcond=None)
    return float(np.sqrt(np.mean((x @ coef - y) ** 2)) / my)


def _star_defect(mask: np.ndarray, centre: np.ndarray, n_rays: int, step_px: float) -> float:
    """Largest re-entry distance of rays from ``centre`` (crop coordinates), vectorised.

    Samples each ray at ``s = 0, step, 2 step, ...`` with the paper's nearest-pixel lookup
    (``eq:rtwod_measured``) and returns max over rays of (last inside s - first outside s), or
    0 when every ray leaves the mask once; inf when the centre's pixel is outside the mask.
    """
    h, w = mask.shape
    ci, cj = int(np.rint(centre[0])), int(np.rint(centre[1]))
    if not (0 <= ci < h and 0 <= cj < w) or not mask[ci, cj]:
        return math.inf
    corners = np.array([[0, 0], [0, w - 1], [h - 1, 0], [h - 1, w - 1]], dtype=float)
    rmax = float(np.sqrt(((corners - centre) ** 2).sum(1)).max()) + 1.0
    s = np.arange(0.0, rmax + step_px, step_px)
    phi = 2.0 * np.pi * np.arange(n_rays) / n_rays
    rows = np.rint(centre[0] + np.sin(phi)[:, None] * s[None, :]).astype(np.intp)
    cols = np.rint(centre[1] + np.cos(phi)[:, None] * s[None, :]).astype(np.intp)
    inside = (rows >= 0) & (rows < h) & (cols >= 0) & (cols < w)
    vals = np.zeros(rows.shape, dtype=bool)
    vals[inside] = mask[rows[inside], cols[inside]]
    ns = s.size
    last_in = ns - 1 - np.argmax(vals[:, ::-1], axis=1)
    first_out = np.argmax(~vals, axis=1)  # exists: the ray ends outside the crop
    excess = np.maximum(last_in - first_out + 1, 0) * step_px
    return float(excess.max())


# --------------------------------------------------------------------------- core


def _segment(image, pixel_size_nm, **parameters) -> Segmentation:
    """The whole pipeline; ``parameters`` are the keyword arguments of :func:`_prepare`
    (all of them: it has no defaults)."""
    prep = _prepare(image, pixel_size_nm, **parameters)
    return _finish(prep, _measure(**prep["measure"]))


def _finish(prep: dict, particles: list[ParticleRecord]) -> Segmentation:
    """The Segmentation of prepared labels and their classified records."""
    return Segmentation(
        labels=prep["labels"],
        particles=particles,
        pixel_size_nm=prep["pixel_size_nm"],
        threshold=prep["threshold"],
        polarity=prep["polarity"],
        parameters=to_jsonable(prep["params"]),
    )


def _prepare(image, pixel_size_nm, *, smoothing_sigma_px, background_sigma_nm, polarity,
             min_area_nm2, solidity_min, core_depth_frac, core_depth_min_px, star_tolerance_px,
             star_rays, neighbour_gap_px, edge, local_k_sigma, touch_k_sigma,
             local_background_nm, thickness_model, thickness_misfit_max, connectivity,
             fill_holes, core_neck_ratio_max=None) -> dict:
    """Validation and the whole-image stages: smoothing, threshold, polarity, local background,
    edge, holes, labels and the touching test. Returns the labels, threshold, polarity,
    parameters and the keyword arguments of :func:`_measure` (the per-component stage).
    """
    img = _check_image(image)
    pixel_size_nm = _positive("pixel_size_nm", pixel_size_nm)
    smoothing_sigma_px = _positive("smoothing_sigma_px", smoothing_sigma_px, allow_zero=True)
    background_sigma_nm = _positive("background_sigma_nm", background_sigma_nm, allow_none=True)
    min_area_nm2 = _positive("min_area_nm2", min_area_nm2, allow_zero=True)
    solidity_min = _positive("solidity_min", solidity_min, allow_zero=True)
    if solidity_min > 1:
        raise ParameterError(f"solidity_min must be in [0, 1], got {solidity_min}")
    core_depth_frac = _positive("core_depth_frac", core_depth_frac, allow_zero=True)
    if core_depth_frac >= 1:
        raise ParameterError(f"core_depth_frac must be in [0, 1), got {core_depth_frac}")
    core_depth_min_px = _positive("core_depth_min_px", core_depth_min_px)
    core_neck_ratio_max = _positive("core_neck_ratio_max", core_neck_ratio_max, allow_zero=True,
                                    allow_none=True)
    if core_neck_ratio_max is not None and core_neck_ratio_max > 1:
        raise ParameterError(f"core_neck_ratio_max must be in [0, 1] or None, got {core_neck_ratio_max}")
    star_tolerance_px = _positive("star_tolerance_px", star_tolerance_px, allow_zero=True)
    if isinstance(star_rays, bool) or not isinstance(star_rays, (int, np.integer)) or star_rays < 8:
        raise ParameterError(f"star_rays must be an int >= 8, got {star_rays!r}")
    neighbour_gap_px = _positive("neighbour_gap_px", neighbour_gap_px, allow_zero=True)
    local_k_sigma = _positive("local_k_sigma", local_k_sigma)
    local_background_nm = _positive("local_background_nm", local_background_nm)
    touch_k_sigma = _positive("touch_k_sigma", touch_k_sigma, allow_zero=True)
    if thickness_model not in ("auto", "beer_lambert", "linear", None):
        raise ParameterError(
            f"thickness_model must be 'auto', 'beer_lambert', 'linear' or None, got {thickness_model!r}"
        )
    thickness_misfit_max = _positive("thickness_misfit_max", thickness_misfit_max, allow_none=True)
    if polarity not in ("auto", "dark", "bright"):
        raise ParameterError(f"polarity must be 'auto', 'dark' or 'bright', got {polarity!r}")
    if edge not in ("otsu", "local"):
        raise ParameterError(f"edge must be 'otsu' or 'local', got {edge!r}")
    if connectivity not in (1, 2):
        raise ParameterError(f"connectivity must be 1 (4-neighbours) or 2 (8-neighbours), got {connectivity!r}")

    params: dict[str, Any] = dict(
        smoothing_sigma_px=smoothing_sigma_px,
        background_sigma_nm=background_sigma_nm,
        polarity_requested=polarity,
        min_area_nm2=min_area_nm2,
        solidity_min=solidity_min,
        core_depth_frac=core_depth_frac,
        core_depth_min_px=core_depth_min_px,
        core_neck_ratio_max=core_neck_ratio_max,
        star_tolerance_px=star_tolerance_px,
        star_rays=int(star_rays),
        neighbour_gap_px=neighbour_gap_px,
        edge=edge,
        local_k_sigma=local_k_sigma,
        local_background_nm=local_background_nm,
        touch_k_sigma=touch_k_sigma,
        thickness_model=thickness_model,
        thickness_misfit_max=thickness_misfit_max,
        connectivity=connectivity,
        fill_holes=bool(fill_holes),
    )

    from skimage.measure import label as sklabel

    work = img
    if background_sigma_nm is not None:
        work, info = _flatten_background(work, background_sigma_nm / pixel_size_nm)
        params["flatten_block_px"] = info["background_block_px"]
    if smoothing_sigma_px > 0:
        work = ndi.gaussian_filter(work, smoothing_sigma_px, mode="nearest")
    t_otsu = _otsu(work)
    params["otsu_threshold"] = t_otsu
    if polarity == "auto":
        pol, info = _decide_polarity(work, t_otsu)
        params.update(info)
    else:
        pol = polarity
    params["polarity"] = pol
    # work in "dark particle" orientation: a bright-particle image is negated and its Otsu
    # threshold recomputed there, so an inverted image gives the same segmentation
    sign = 1.0 if pol == "dark" else -1.0
    if sign < 0:
        work = -work
        t_otsu = _otsu(work)
        params["otsu_threshold"] = -t_otsu
    fg_otsu = work < t_otsu
    # local background level and noise; the lenient mask is everything that differs from
    # the local background by more than local_k_sigma * noise (towards the particle side)
    bg_map, noise, info = _background_model(
        work, fg_otsu, local_background_nm / pixel_size_nm,
        margin_px=max(3, int(math.ceil(3 * smoothing_sigma_px)) + 2),
    )
    info["background_level"] *= sign  # in the image's own grey values
    params.update(info)
    resid = work - bg_map
    lab_len = None
    if touch_k_sigma > 0:
        lenient = resid < -touch_k_sigma * noise
        lenient |= fg_otsu  # never stricter than Otsu (very noisy images)
        lab_len = sklabel(lenient, connectivity=connectivity)
        del lenient
    if edge == "local":
        # hysteresis: the components of the local-threshold mask that contain an Otsu pixel
        low = (resid < -local_k_sigma * noise) | fg_otsu
        lab_low = sklabel(low, connectivity=connectivity)
        keep = np.zeros(int(lab_low.max()) + 1, dtype=bool)
        keep[lab_low[fg_otsu]] = True
        keep[0] = False
        fg = keep[lab_low]
        del lab_low, low
        threshold = sign * float(np.mean(bg_map) - local_k_sigma * noise)
    else:
        fg = fg_otsu
        threshold = sign * t_otsu
    if fill_holes:
        fg = _fill_holes(fg, connectivity)

    labels = sklabel(fg, connectivity=connectivity).astype(np.int32, copy=False)
    n = int(labels.max())
    # components that share one lenient component touch at the background-noise level
    if n and lab_len is not None:
        lf, ll = labels.ravel(), lab_len.ravel()
        sel = np.flatnonzero((lf > 0) & (ll > 0))
        len_of = np.zeros(n + 1, dtype=np.int64)
        len_of[lf[sel]] = ll[sel]  # any pixel: a component lies in one lenient component
        len_of = len_of[1:]
        per_len = np.bincount(len_of, minlength=int(lab_len.max()) + 1)
        n_touch = per_len[len_of] - 1
        n_touch[len_of == 0] = 0
    else:
        n_touch = np.zeros(n, dtype=np.int64)
    if thickness_model == "auto":
        thickness_model = "beer_lambert" if (pol == "dark" and float(bg_map.min()) > 0) else "linear"
    params["thickness_model_used"] = thickness_model
    measure = dict(
        labels=labels, img=img, pixel_size_nm=pixel_size_nm, params=params, n_touch=n_touch,
        work=work, bg_map=bg_map, thickness_model=thickness_model,
        thickness_misfit_max=thickness_misfit_max, min_area_nm2=min_area_nm2,
        solidity_min=solidity_min, core_depth_frac=core_depth_frac,
        core_depth_min_px=core_depth_min_px, star_tolerance_px=star_tolerance_px,
        star_rays=int(star_rays), neighbour_gap_px=neighbour_gap_px,
        core_neck_ratio_max=core_neck_ratio_max,
    )
    return dict(labels=labels, pixel_size_nm=pixel_size_nm, threshold=float(threshold),
                polarity=pol, params=params, measure=measure)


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


def segment_lowres(
    image,
    pixel_size_nm: float,
    *,
    smoothing_sigma_px: float = 1.0,
    background_sigma_nm: float | None = None,
    polarity: str = "auto",
    min_area_nm2: float = 20.0,
    solidity_min: float = 0.90,
    core_depth_frac: float = 0.0,
    core_depth_min_px: float = 0.75,
    core_neck_ratio_max: float | None = 0.7,
    star_tolerance_px: float = 1.5,
    star_rays: int = 256,
    neighbour_gap_px: float = 2.0,
    edge: str = "otsu",
    local_k_sigma: float = 5.0,
    touch_k_sigma: float = 3.0,
    local_background_nm: float = 50.0,
    thickness_model: str | None = "auto",
    thickness_misfit_max: float | None = 0.185,
    connectivity: int = 2,
    fill_holes: bool = True,
) -> Segmentation:
    """Segment a low-resolution TEM image into particles, each accepted or rejected (§2.1).

    Parameters
    ----------
    image : array_like, shape (H, W), real
        Grey values (any real dtype; converted to float32).
    pixel_size_nm : float
        Pixel size in nm (paper: 0.678 nm).
    smoothing_sigma_px : float
        Gaussian smoothing before thresholding, in pixels (0 = none).
    background_sigma_nm : float or None
        Scale of the background flattening in nm; ``None`` = off (paper: global Otsu).
    polarity : {'auto', 'dark', 'bright'}
        ``'dark'``: particles darker than the background (bright field).
    min_area_nm2 : float
        Components smaller than this are rejected as ``'too_small'``.
    solidity_min : float in [0, 1]
        Components of lower solidity are rejected as ``'agglomerate'``.
    core_depth_frac, core_depth_min_px : float
        Depth ``h = max(core_depth_min_px, core_depth_frac * max distance)`` of the
        distance-transform maxima that count as cores.
    core_neck_ratio_max : float in [0, 1] or None
        Two or more cores make an agglomerate only when a core joins a higher one through a
        saddle lower than this fraction of its own peak distance (``neck_ratio``, a neck
        between two particles); None: any two cores (the rule before 2026-12). Elongated or
        irregular single particles have several cores on one ridge (``neck_ratio``
        0.79-0.95), touching pairs a neck (< 0.6); see docs/segmentation.md.
    star_tolerance_px : float
        A ray from the centroid may re-enter the mask at most this far (px) beyond where it
        first left it; beyond, the component is ``'not_star_shaped'``.
    star_rays : int
        Number of rays of the star-shape check.
    neighbour_gap_px : float
        A component with another one closer than this (px) is an agglomerate (0 = off).
    edge : {'otsu', 'local'}
        ``'otsu'`` (paper, default) or the edge-accurate local threshold (see module doc).
    local_k_sigma : float
        ``edge='local'``: the edge is where the image departs from the local background
        by ``local_k_sigma`` times the background noise (of the smoothed image).
    touch_k_sigma : float
        Components joined by pixels that depart from the local background by more than
        ``touch_k_sigma`` times its noise touch (``touching_components``; 0 = off).
    local_background_nm : float
        Scale (Gaussian sigma, nm) of the local background level map.
    thickness_model : {'auto', 'beer_lambert', 'linear', None}
        How the projected thickness is read from the grey values for the stacking test
        (``'auto'``: Beer-Lambert for dark particles on a positive background, else linear;
        None: no stacking test).
    thickness_misfit_max : float or None
        Components whose ``thickness_misfit`` exceeds this are agglomerates (stacked
        particles); None disables the test. 0.185: isolated bodies of the hull reference
        field reach 0.26 (0.16 rejected 5-11 % of them, the most elongated), overlapping
        pairs go down to 0.195 (docs/segmentation.md).
    connectivity : {1, 2}
        Pixel connectivity of the components (2 = 8-neighbours).
    fill_holes : bool
        Fill holes of the particle phase.

    Returns
    -------
    Segmentation

    Raises
    ------
    ParameterError
        For an invalid parameter.
    ImageError
        For an unusable image (not 2-D, non-finite, constant).
    """
    return _segment(
        image, pixel_size_nm, smoothing_sigma_px=smoothing_sigma_px,
        background_sigma_nm=background_sigma_nm, polarity=polarity, min_area_nm2=min_area_nm2,
        solidity_min=solidity_min, core_depth_frac=core_depth_frac,
        core_depth_min_px=core_depth_min_px, core_neck_ratio_max=core_neck_ratio_max,
        star_tolerance_px=star_tolerance_px,
        star_rays=star_rays, neighbour_gap_px=neighbour_gap_px, edge=edge,
        local_k_sigma=local_k_sigma, touch_k_sigma=touch_k_sigma,
        local_background_nm=local_background_nm, thickness_model=thickness_model,
        thickness_misfit_max=thickness_misfit_max, connectivity=connectivity,
        fill_holes=fill_holes,
    )


def segment_highres(
    image,
    pixel_size_nm: float,
    *,
    smoothing_sigma_px: float = 2.0,
    background_sigma_nm: float | None = None,
    polarity: str = "auto",
    min_area_nm2: float = 20.0,
    edge: str = "otsu",
    local_k_sigma: float = 5.0,
    local_background_nm: float = 5.0,
    select: str = "largest",
    connectivity: int = 2,
) -> tuple[np.ndarray, Segmentation]:
    """Segment the main particle of a high-resolution TEM image (§2.1, for §2.4).

    The image is segmented as by :func:`segment_lowres` (every component classified; the
    agglomerate tests are kept as information), and the main particle is the largest
    component not touching the border (``select='largest'``) or the one whose centroid is
    nearest the image centre (``select='central'``). The main particle is not required to be
    star-shaped or convex: the outline analysis needs only its outline.

    Parameters
    ----------
    image : array_like, shape (H, W)
        Grey values.
    pixel_size_nm : float
        Pixel size in nm (paper: 0.102 nm).
    smoothing_sigma_px : float
        Gaussian smoothing in pixels (default 2: lattice fringes and shot noise at 0.1 nm).
    background_sigma_nm, polarity, min_area_nm2, edge, local_k_sigma, local_background_nm, connectivity
        As in :func:`segment_lowres`.
    select : {'largest', 'central'}
        How the main particle is chosen among components not touching the border that are
        at least ``min_area_nm2`` large.

    Returns
    -------
    mask : ndarray, shape (H, W), bool
        The main particle.
    segmentation : Segmentation
        All components; ``main_id`` is the main particle's id.

    Raises
    ------
    ParameterError
        Invalid parameter.
    ImageError
        No component qualifies as the main particle, or an unusable image.
    """
    if select not in ("largest", "central"):
        raise ParameterError(f"select must be 'largest' or 'central', got {select!r}")
    seg = _segment(
        image, pixel_size_nm, smoothing_sigma_px=smoothing_sigma_px,
        background_sigma_nm=background_sigma_nm, polarity=polarity, min_area_nm2=min_area_nm2,
        solidity_min=0.0, core_depth_frac=0.2, core_depth_min_px=2.0, core_neck_ratio_max=None,
        star_tolerance_px=1.5,
        star_rays=256, neighbour_gap_px=0.0, edge=edge, local_k_sigma=local_k_sigma,
        touch_k_sigma=0.0, local_background_nm=local_background_nm,
        thickness_model=None, thickness_misfit_max=None,
        connectivity=connectivity, fill_holes=True,
    )
    cands = [p for p in seg.particles if not p.touches_border and "too_small" not in p.flags]
    if not cands:
        raise ImageError(
            "no particle found that is inside the image and at least "
            f"{min_area_nm2} nm^2 large: check the polarity and the pixel size"
        )
    if select == "largest":
        main = max(cands, key=lambda p: p.area_px)
    else:
        cy, cx = (seg.labels.shape[0] - 1) / 2.0, (seg.labels.shape[1] - 1) / 2.0
        main = min(cands, key=lambda p: (p.centroid_px[0] - cy) ** 2 + (p.centroid_px[1] - cx) ** 2)
    params = dict(seg.parameters, select=select, main_id=main.id)
    seg = dataclasses.replace(seg, main_id=main.id, parameters=params)
    return seg.labels == main.id, seg


# --------------------------------------------------------------------------- review image

_GREEN = (40, 220, 60)
_ORANGE = (255, 150, 0)
_RED = (235, 40, 40)


def overlay_png(image, segmentation: Segmentation, *, max_side: int = 2048) -> bytes:
    """Review PNG: the image in grey, accepted outlines green, rejected red (border: orange).

    Parameters
    ----------
    image : array_like, shape (H, W)
        The segmented image (shown between its 0.5 and 99.5 percentiles).
    segmentation : Segmentation
        Its segmentation (labels of the same shape).
    max_side : int
        The PNG is block-reduced by an integer factor so that its longer side is at most this.

    Returns
    -------
    bytes
        PNG file contents (RGB). Particle ids are written beside each centroid when the
        particle is at least 12 display pixels wide.
    """
    from PIL import Image, ImageDraw

    img = _check_image(image)
    labels = segmentation.labels
    if labels.shape != img.shape:
        raise ParameterError(f"image shape {img.shape} differs from the labels' {labels.shape}")
    if isinstance(max_side, bool) or not isinstance(max_side, (int, np.integer)) or max_side < 16:
        raise ParameterError(f"max_side must be an int >= 16, got {max_side!r}")
    h, w = img.shape
    f = max(1, -(-max(h, w) // int(max_side)))
    lo, hi = np.percentile(img[::f, ::f], [0.5, 99.5])
    hi = hi if hi > lo else lo + 1.0
    grey = np.clip((img - lo) / (hi - lo) * 255.0, 0, 255)
    hb, wb = h // f, w // f
    grey = grey[: hb * f, : wb * f].reshape(hb, f, wb, f).mean(axis=(1, 3))
    rgb = np.repeat(grey.astype(np.uint8)[:, :, None], 3, axis=2)
    # outlines: labelled pixels with a differently labelled 4-neighbour
    lab = labels
    edge = np.zeros(lab.shape, dtype=bool)
    edge[1:, :] |= lab[1:, :] != lab[:-1, :]
    edge[:-1, :] |= lab[:-1, :] != lab[1:, :]
    edge[:, 1:] |= lab[:, 1:] != lab[:, :-1]
    edge[:, :-1] |= lab[:, :-1] != lab[:, 1:]
    edge &= lab > 0
    n = int(lab.max())
    colour = np.zeros((n + 1, 3), dtype=np.uint8)
    for p in segmentation.particles:
        colour[p.id] = _GREEN if p.accepted else (_ORANGE if p.reason == "border" else _RED)
    edge_lab = np.where(edge, lab, 0)[: hb * f, : wb * f]
    if f > 1:
        edge_lab = edge_lab.reshape(hb, f, wb, f).max(axis=(1, 3))
    on = edge_lab > 0
    rgb[on] = colour[edge_lab[on]]
    pil = Image.fromarray(rgb, mode="RGB")
    draw = ImageDraw.Draw(pil)
    for p in segmentation.particles:
        r0, c0, r1, c1 = p.bbox
        if max(r1 - r0, c1 - c0) / f < 12:
            continue
        y, x = p.centroid_px[0] / f, p.centroid_px[1] / f
        col = _GREEN if p.accepted else (_ORANGE if p.reason == "border" else _RED)
        draw.text((x - 4, y - 5), str(p.id), fill=col)
    buf = io.BytesIO()
    pil.save(buf, format="PNG", optimize=False)
    return buf.getvalue()
