"""Segmentation of a low-resolution TEM image into accepted and rejected particles."""

from __future__ import annotations

from ._pipeline import _segment
from ._records import Segmentation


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
    edge: str = "thickness",
    edge_band_px: tuple[float, float] = (-1.0, 4.0),
    edge_max_offset_px: float = 6.0,
    edge_profile: str = "t2_line",
    edge_psf_nm: float = 0.5,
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
    edge : {'thickness', 'otsu', 'local'}
        ``'thickness'`` (default): the Otsu components are classified, then each is grown to
        where its fitted squared projected thickness reaches zero (per-particle sub-pixel
        offset with its standard error, ``ParticleRecord.edge_offset_px`` /
        ``edge_uncertainty_px``; areas within ~2 % of the true silhouettes on the
        generator, docs/segmentation.md). ``'otsu'``: the paper's global Otsu edge (about
        2 px inside, areas ~18 % small). ``'local'``: a local-background threshold.
    edge_band_px : (lo, hi)
        ``edge='thickness'``: band of signed distance from the Otsu edge (px, positive
        inside) whose pixels are fitted by ``edge_profile='t2_line'`` (``t^2`` linear in the
        distance; the rim profile has its own band).
    edge_max_offset_px : float
        ``edge='thickness'``: largest outward offset (px); a fit beyond it falls back to the
        median offset of the other particles (listed in ``parameters['warnings']``).
    edge_profile : {'t2_line', 'rim'}
        ``edge='thickness'``: the profile model. ``'t2_line'`` (default): ``t^2`` linear in
        the distance, extrapolated to zero (smooth bodies). ``'rim'``: the thickness itself
        fitted from 4 px outside to 3 px inside the Otsu edge by a square root with a
        linear rim of fitted width, blurred by the point spread ``edge_psf_nm`` (rough,
        faceted and lumpy bodies, whose thin rim the line stops short of: areas 0.92 /
        0.89 of the true silhouettes with ``'t2_line'``, 0.99-1.00 with ``'rim'`` and the
        right point spread; docs/segmentation.md).
    edge_psf_nm : float
        ``edge_profile='rim'``: Gaussian point-spread sigma of the image, nm (an instrument
        calibration: the image cannot tell it from the rim's width; the edge moves
        1.2-1.6 px outwards per px of point spread assumed too small).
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
        edge_band_px=edge_band_px, edge_max_offset_px=edge_max_offset_px,
        edge_profile=edge_profile, edge_psf_nm=edge_psf_nm,
        local_k_sigma=local_k_sigma, touch_k_sigma=touch_k_sigma,
        local_background_nm=local_background_nm, thickness_model=thickness_model,
        thickness_misfit_max=thickness_misfit_max, connectivity=connectivity,
        fill_holes=fill_holes,
    )
