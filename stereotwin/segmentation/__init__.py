"""Segmentation of low- and high-resolution TEM images into particles (paper §2.1).

The paper segments the particle phase of the low-resolution image "using thresholding
[Otsu]" and then removes overlapping particles by hand. A service must do the second step
automatically, say why each particle was rejected and let a person override every decision
(READING.md item 11). This module does both:

1. optional background flattening, then Gaussian smoothing;
2. Otsu's threshold (§2.1) or a local-background threshold (``edge='local'``);
3. automatic polarity (bright field: particles darker than the background);
4. holes filled, connected components (``skimage.measure.label``);
5. one :class:`ParticleRecord` per component, accepted or rejected with a reason;
6. with ``edge='thickness'`` (the default), each classified Otsu component grown to its
   thickness edge (``_edge``).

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
  the true edge for doses 300-3000 e/px and blur 0.3-1 nm (docs/segmentation.md), but its
  area bias swings with blur and dose (-4 % to +8 %). The default ``edge='thickness'``
  reads the edge from the thickness profile: in mass-thickness contrast ``t = -ln(I/I_bg)``
  and ``t^2`` of a smooth body is linear in the distance to its silhouette near the rim;
  per component, ``t^2`` is fitted against the signed distance from the Otsu edge in a
  band (1 px outside to 4 px inside) and the line's zero is the edge, a sub-pixel offset
  with its standard error (``edge_offset_px``, ``edge_uncertainty_px``). The Otsu
  components are classified first (the decisions are Otsu's), then grown by their offsets
  (nearest particle only, one-pixel gap). Areas: median within 2 % of the true silhouettes
  over doses 300-3000 e/px, blur 0.3-1 nm, film textures and convex to bumpy bodies.
  ``edge='otsu'`` is the paper's preset.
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

from ._highres import segment_highres
from ._lowres import segment_lowres
from ._overlay import overlay_png
from ._records import EXCLUDED_BY_USER, REASONS, ParticleRecord, Segmentation

__all__ = [
    "REASONS",
    "ParticleRecord",
    "Segmentation",
    "segment_lowres",
    "segment_highres",
    "overlay_png",
]
