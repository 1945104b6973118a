"""Segmentation of the main particle of a high-resolution TEM image."""

from __future__ import annotations

import dataclasses

import numpy as np

from ..errors import ImageError, ParameterError
from ._pipeline import _segment
from ._records import Segmentation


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
