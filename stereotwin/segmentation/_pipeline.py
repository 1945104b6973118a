"""The segmentation pipeline shared by the entry points: validation, whole-image stages, records."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from scipy import ndimage as ndi

from ..errors import ParameterError
from ..jsonable import to_jsonable
from ._classify import _measure
from ._edge import _apply_thickness_edge
from ._records import ParticleRecord, Segmentation
from ._threshold import (
    _background_model,
    _check_image,
    _decide_polarity,
    _fill_holes,
    _flatten_background,
    _otsu,
    _positive,
)


def _segment(image, pixel_size_nm, **parameters) -> Segmentation:
    """The whole pipeline; ``parameters`` are the keyword arguments of :func:`_prepare`
    (all of them: it has no defaults)."""
    prep = _prepare(image, pixel_size_nm, **parameters)
    return _finish(prep, _measure(**prep["measure"]))


def _finish(prep: dict, particles: list[ParticleRecord]) -> Segmentation:
    """The Segmentation of prepared labels and their classified records.

    With ``edge='thickness'`` the classified threshold components are grown to their
    thickness edges here (:func:`._edge._apply_thickness_edge`), after the decisions.
    """
    labels = prep["labels"]
    if prep.get("edge_stage") is not None:
        labels, particles, info = _apply_thickness_edge(labels, particles, **prep["edge_stage"])
        params = dict(prep["params"])
        warnings = list(params.get("warnings", [])) + info.pop("warnings")
        params.update(info)
        if warnings:
            params["warnings"] = warnings
        prep = dict(prep, params=params)
    return Segmentation(
        labels=labels,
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
             fill_holes, core_neck_ratio_max=None, edge_band_px=(-1.0, 4.0),
             edge_max_offset_px=6.0, edge_profile="t2_line", edge_psf_nm=0.5) -> dict:
    """Validation and the whole-image stages: smoothing, threshold, polarity, local background,
    edge, holes, labels and the touching test. Returns the labels, threshold, polarity,
    parameters, the keyword arguments of :func:`_measure` (the per-component stage) and, for
    ``edge='thickness'``, those of the edge stage that :func:`_finish` runs (``edge_stage``).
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
    if edge not in ("thickness", "otsu", "local"):
        raise ParameterError(f"edge must be 'thickness', 'otsu' or 'local', got {edge!r}")
    try:
        band = tuple(float(v) for v in edge_band_px)
    except (TypeError, ValueError):
        raise ParameterError(f"edge_band_px must be a pair (lo, hi) of numbers, got {edge_band_px!r}")
    if len(band) != 2 or not all(math.isfinite(v) for v in band) or not band[0] + 2.0 <= band[1]:
        raise ParameterError(f"edge_band_px must be (lo, hi) with lo + 2 <= hi, got {edge_band_px!r}")
    edge_max_offset_px = _positive("edge_max_offset_px", edge_max_offset_px)
    if edge_profile not in ("t2_line", "rim"):
        raise ParameterError(f"edge_profile must be 't2_line' or 'rim', got {edge_profile!r}")
    edge_psf_nm = _positive("edge_psf_nm", edge_psf_nm, allow_zero=True)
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
        edge_band_px=list(band),
        edge_max_offset_px=edge_max_offset_px,
        edge_profile=edge_profile,
        edge_psf_nm=edge_psf_nm,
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
    work_unsmoothed = work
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
    raw = None
    if edge == "thickness":  # the unsmoothed grey values, particles dark, for the edge fit
        raw = img if background_sigma_nm is None else work_unsmoothed
        raw = raw if sign > 0 else -raw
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
    auto_model = "beer_lambert" if (pol == "dark" and float(bg_map.min()) > 0) else "linear"
    if thickness_model == "auto":
        thickness_model = auto_model
    params["thickness_model_used"] = thickness_model
    edge_stage = None
    if edge == "thickness":
        edge_model = thickness_model or auto_model
        params["edge_thickness_model"] = edge_model
        edge_stage = dict(raw=raw, bg_map=bg_map, model=edge_model, band_px=band,
                          max_offset_px=edge_max_offset_px, img=img,
                          pixel_size_nm=pixel_size_nm, profile=edge_profile,
                          psf_nm=edge_psf_nm)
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
                polarity=pol, params=params, measure=measure, edge_stage=edge_stage)
