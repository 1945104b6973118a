"""Segmentation of the main particle of a high-resolution TEM image."""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy import ndimage as ndi

from ..errors import ImageError, ParameterError
from ..jsonable import to_jsonable
from ._pipeline import _segment
from ._records import Segmentation
from ._threshold import _positive

#: Edges of :func:`segment_highres`; ``'lowpass'`` is the default (docs/outline.md §8).
HR_EDGES = ("lowpass", "otsu", "local")
#: Low-pass scale of ``edge='lowpass'``, nm: removes the lattice fringes (0.2-0.5 nm periods,
#: transfer < 1e-4) and most of the carbon film's phase texture; of 0.2-0.4 nm (2-4 px at
#: 0.102 nm/px) the smallest whose HR outline roughness is unbiased (docs/outline.md §8).
LOWPASS_NM = 0.35
#: Noise sigmas of the background-relative threshold of ``edge='lowpass'``.
LOWPASS_K_SIGMA = 3.0
#: Fresnel-fringe correction of ``edge='lowpass'``: a bright ring outside the mask whose
#: mean profile peaks above this many background sigmas is taken for the underfocus fringe.
FRESNEL_RING_MIN_SIGMA = 1.0
#: Largest edge shift (px) the fringe correction applies (measured shifts: 1.1-1.8 px).
FRESNEL_MAX_SHIFT_PX = 5.0


def _signed_distance_px(mask: np.ndarray) -> np.ndarray:
    """Distance (px) of each pixel centre from the mask's boundary, + outside; the boundary
    lies halfway between an inside and an outside pixel centre."""
    out = ndi.distance_transform_edt(~mask)
    inside = ndi.distance_transform_edt(mask)
    return np.where(mask, 0.5 - inside, out - 0.5)


def _fresnel_edge(lowpassed: np.ndarray, mask: np.ndarray, free: np.ndarray, *,
                  band_px: int = 10, far_px=(15.0, 40.0)):
    """Edge shift (px, + outward) that puts a low-passed HR particle's edge on the Fresnel
    fringe's zero crossing.

    Phase contrast in underfocus puts a bright fringe just outside a particle's edge and a
    dark one inside it: the background-relative threshold cuts into the dark one (measured
    -2.1..-3.7 px). The mean profile of ``lowpassed - background`` against the distance from
    the mask's boundary (1 px bins, ``-band_px..band_px``) is oriented so that the particle
    is below the background; its crossing of the background level before the bright ring's
    peak is the edge (on the true silhouette's distance it is within 0.2 px of it).

    Parameters
    ----------
    lowpassed : ndarray (H, W) float
        The low-passed image.
    mask : ndarray (H, W) bool
        The thresholded main particle.
    free : ndarray (H, W) bool
        Pixels that may serve as background (no other component).

    Returns
    -------
    shift_px : float or None
        None when there is no bright ring (overfocus or in focus: a dark fringe outside,
        which has no crossing; not corrected).
    info : dict
        ``ring_peak_sigma`` (the ring's peak in background sigmas), ``ring_peak_px`` (its
        distance), ``background``, ``background_sigma``.
    """
    s = _signed_distance_px(mask)
    far = free & (s > far_px[0]) & (s < far_px[1])
    if np.count_nonzero(far) < 50:
        far = free & (s > 3.0)
    bg = float(np.median(lowpassed[far]))
    sg = float(np.std(lowpassed[far])) or 1.0
    lo = np.arange(-band_px, band_px, 1.0)
    centres = lo + 0.5
    prof = np.full(lo.size, np.nan)
    band = (s >= -band_px) & (s < band_px) & (free | mask)
    idx = np.floor(s[band] + band_px).astype(int)
    vals = (lowpassed[band] - bg) / sg
    cnt = np.bincount(idx, minlength=lo.size)[:lo.size]
    sums = np.bincount(idx, weights=vals, minlength=lo.size)[:lo.size]
    ok = cnt > 0
    prof[ok] = sums[ok] / cnt[ok]
    if np.nanmean(prof[centres < -2]) > 0:  # a bright particle: orient it below the background
        prof = -prof
    outer = np.where(centres > -2, prof, -np.inf)
    outer[~np.isfinite(outer)] = -np.inf
    pk = int(np.argmax(outer))
    info = {"ring_peak_sigma": float(outer[pk]), "ring_peak_px": float(centres[pk]),
            "background": bg, "background_sigma": sg}
    if not outer[pk] >= FRESNEL_RING_MIN_SIGMA:
        return None, info
    j = pk
    while j > 0 and np.isfinite(prof[j - 1]) and prof[j - 1] > 0:
        j -= 1
    if j == 0 or not np.isfinite(prof[j - 1]):
        return None, info
    a, b = prof[j - 1], prof[j]
    shift = float(centres[j - 1] + (0.0 - a) / (b - a))
    return float(np.clip(shift, -FRESNEL_MAX_SHIFT_PX, FRESNEL_MAX_SHIFT_PX)), info


def segment_highres(
    image,
    pixel_size_nm: float,
    *,
    smoothing_sigma_px: float | None = None,
    background_sigma_nm: float | None = None,
    polarity: str = "auto",
    min_area_nm2: float = 20.0,
    edge: str = "lowpass",
    local_k_sigma: float | None = None,
    local_background_nm: float = 5.0,
    lowpass_nm: float = LOWPASS_NM,
    select: str = "largest",
    connectivity: int = 2,
    fresnel_correction: bool = True,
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
    smoothing_sigma_px : float, optional
        Gaussian smoothing in pixels. Default: ``lowpass_nm / pixel_size_nm`` for
        ``edge='lowpass'``, 2 px for ``'otsu'`` / ``'local'`` (their former default).
    edge : {'lowpass', 'otsu', 'local'}
        ``'lowpass'`` (default): the image is low-passed below the scale of the lattice
        fringes and of the phase texture of the carbon film (Gaussian of ``lowpass_nm``) and
        thresholded against the local background (the ``'local'`` edge with
        ``local_k_sigma`` 3). Chosen by measurement against the true silhouettes of
        phase-contrast and bright-field HR images (docs/outline.md §8).
        ``'otsu'`` (the paper's threshold) and ``'local'`` (k = 5) as in
        :func:`segment_lowres`, with 2 px smoothing.
    local_k_sigma : float, optional
        Noise sigmas of the local edge; default 3 for ``'lowpass'``, 5 otherwise.
    lowpass_nm : float
        Low-pass scale of ``edge='lowpass'`` in nm (default :data:`LOWPASS_NM`).
    background_sigma_nm, polarity, min_area_nm2, local_background_nm, connectivity
        As in :func:`segment_lowres`.
    select : {'largest', 'central'}
        How the main particle is chosen among components not touching the border that are
        at least ``min_area_nm2`` large.
    fresnel_correction : bool
        ``edge='lowpass'`` only (default True): where the main particle has a bright Fresnel
        fringe outside it (underfocus), its edge is moved to the fringe's zero crossing
        (:func:`_fresnel_edge`, a uniform shift of the outline); the shift is in
        ``parameters["fresnel_shift_px"]`` (with ``fresnel_ring_peak_sigma``,
        ``fresnel_ring_peak_px``, ``fresnel_background``, ``fresnel_background_sigma``).
        Without a bright fringe (bright field; overfocus, whose dark fringe cannot be told
        from a blurred edge) nothing is moved and the shift is None (docs/outline.md §8).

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
    if edge not in HR_EDGES:
        raise ParameterError(f"edge must be one of {HR_EDGES}, got {edge!r}")
    px = _positive("pixel_size_nm", pixel_size_nm)
    if edge == "lowpass":
        lowpass_nm = _positive("lowpass_nm", lowpass_nm)
        if smoothing_sigma_px is None:
            smoothing_sigma_px = lowpass_nm / px
        if local_k_sigma is None:
            local_k_sigma = LOWPASS_K_SIGMA
        base_edge = "local"
    else:
        smoothing_sigma_px = 2.0 if smoothing_sigma_px is None else smoothing_sigma_px
        local_k_sigma = 5.0 if local_k_sigma is None else local_k_sigma
        base_edge = edge
    seg = _segment(
        image, pixel_size_nm, smoothing_sigma_px=smoothing_sigma_px,
        background_sigma_nm=background_sigma_nm, polarity=polarity, min_area_nm2=min_area_nm2,
        solidity_min=0.0, core_depth_frac=0.2, core_depth_min_px=2.0, core_neck_ratio_max=None,
        star_tolerance_px=1.5,
        star_rays=256, neighbour_gap_px=0.0, edge=base_edge, local_k_sigma=local_k_sigma,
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
    warnings = list(seg.parameters.get("warnings", []))
    if not main.auto_accepted:
        # §2.4 needs only the outline: a shape rule (two distance-transform cores, a ray that
        # re-enters the mask) is a note, never a rejection that blocks the calibration
        warnings.append({
            "code": "main_particle_shape",
            "message": (f"the main particle (id {main.id}) is used although the shape rules "
                        f"of the low-resolution segmentation flag it ({', '.join(main.flags)}); "
                        "the outline analysis does not need a star-shaped or single-core particle"),
            "particle_id": int(main.id), "flags": list(main.flags),
            "star_defect_px": main.star_defect_px, "n_cores": int(main.n_cores),
            "solidity": float(main.solidity),
        })
        main = dataclasses.replace(main, accepted=True, reason=None, auto_accepted=True,
                                   auto_reason=None, overridden=False)
        particles = [main if p.id == main.id else p for p in seg.particles]
        seg = dataclasses.replace(seg, particles=particles)
    shift, fresnel_info = None, {}
    if edge == "lowpass" and fresnel_correction:
        main_mask = seg.labels == main.id
        free = seg.labels == 0
        lowpassed = ndi.gaussian_filter(np.asarray(image, dtype=np.float64),
                                        float(smoothing_sigma_px))
        shift, info = _fresnel_edge(lowpassed, main_mask, free)
        fresnel_info = {"fresnel_" + k: v for k, v in info.items()}
        if shift:  # None: no bright ring (bright field, overfocus), the threshold edge stays
            new = ndi.binary_fill_holes(_signed_distance_px(main_mask) < shift)
            new &= free | main_mask  # never into another component
            labels = seg.labels.copy()
            labels[main_mask & ~new] = 0
            labels[new] = main.id
            seg = dataclasses.replace(seg, labels=labels)
    params = dict(seg.parameters, select=select, main_id=main.id, edge=edge,
                  lowpass_nm=lowpass_nm if edge == "lowpass" else None,
                  fresnel_shift_px=shift, **fresnel_info, warnings=to_jsonable(warnings))
    seg = dataclasses.replace(seg, main_id=main.id, parameters=params)
    return seg.labels == main.id, seg
