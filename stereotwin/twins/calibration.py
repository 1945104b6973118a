"""Calibration of the sphere packing model from high-resolution outlines (paper §2.4).

1. **Sphere radius.** Each high-resolution mask is analysed by
   :func:`stereotwin.outline.analyse_outline` (convex runs, least-squares
   circles). The circle radii ``r_I`` of the runs of all images are pooled,
   by default with their **median**; ``r_sphere_statistic="paper"`` is the
   printed ``sum_I r_I #I / sum_I #I`` taken literally (clamped ends, no facet
   bound), ``"weighted_mean_bounded"`` the same weights on the project's runs
   (cyclic, facet bound; formerly ``"weighted_mean"``). Measured on true silhouettes of
   closed packings with known ``r``: the weighted mean reads 6-30% high with
   2-4% noise (long runs that follow the particle's curvature get large radii
   and large weights), the median is within 1% with 0.5% noise
   (:func:`measure_highres`). ``r_sphere_method="matched"`` can further
   correct an estimator by matching it on the virtual projections.
2. **Measured roughness.** ``gamma_O`` (``ew:roughness``) of each outline with
   ``h = r_sphere`` (the pooled radius, in pixels of that image), averaged
   over the images; the simulated outlines use the same ``h``.
3. **Sphere count.** ``n = round(n_scale 3 V / (4 pi r^3))`` per hull (§2.4).
4. **Closing magnitude.** Bisection of ``delta`` in ``[0, 20] nm``: at
   ``delta = (delta_- + delta_+)/2`` the simulated roughness is compared with
   the measured one; if it exceeds it, ``delta_- = delta``, else
   ``delta_+ = delta``; stop when ``delta_+ - delta_- <= tolerance_nm``
   (default half a voxel) and return the midpoint.
5. **Warnings** (:attr:`PackingParameters.warnings`, never silent): a delta
   within one tolerance of a bracket end, a measured ``gamma_O`` above the
   model's roughest (``delta = 0``) or below its smoothest simulated value, an
   ``r_sphere`` outer iteration that did not converge.

Choices (READING item 9):

* **Averaging.** A single projection's ``gamma_O`` is noisy (it varies more
  between projection axes than between ``delta = 0`` and 0.5 nm, and single
  curves are not monotone). The simulated roughness at each step is the mean
  over up to ``n_hulls`` hull realisations x ``n_axes`` projection axes (default 4 x
  3), as many hulls as the step's decision needs (at least ``min_hulls``, 2): hulls
  are added one at a time until the side of ``gamma_measured`` is clear at
  ``decision_z`` standard errors or the standard error is below ``|d gamma / d delta|``
  times the bisection tolerance (:mod:`.virtual_views`; every step records
  ``n_hulls_used``, ``gamma_se``, ``stopped_by``). Each hull is given a uniformly
  random rotation once; its axes are the three coordinate axes of the rotated
  frame (three orthogonal, uniformly oriented views from one closing: the
  closing commutes with rotations, so the packing centres are rotated and the
  rotated packing is closed on the lattice).
* **Reuse.** The packing does not depend on ``delta``: each hull is packed
  once, on first use, and every step only re-closes it (the dilation painted
  from the centres, :func:`~stereotwin.twins.closing.close_packing`); a
  ``(hull, delta)`` judged once is not closed again.
* **Monotone shortcut** (``monotone_shortcut=True``): one cheap midpoint of the
  bisection (the first of its left branch at or below ``probe_nm``, default
  ``2 r_sphere``) is judged first; if it is already too smooth, the larger
  midpoints before it (10 and 5 nm from ``[0, 20]``, whose grids padded by
  ``delta`` cost the most) are decided by it, as they are whenever the mean
  ``gamma_O`` falls with ``delta`` (``implied_by_nm`` in the trace).
* **Virtual projection** at the high-resolution pixel size: the silhouette
  of the closed voxels along an axis is exact at the voxel size and is
  resampled (pixel-centre sampling) when the pixel size differs. The grid is
  padded by ``delta`` (READING item 9) inside the closing.
* Every step is recorded (:attr:`PackingParameters.bisection_trace`): ``delta``,
  the mean and all individual ``gamma_O``, the bracket before and after.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Callable

import numpy as np

from stereotwin.errors import ParameterError
from stereotwin.twins.closing import close_packing
from stereotwin.twins.projection import project_axis, resample_mask
from stereotwin.twins.virtual_views import (DECISION_Z, HullNoise, VirtualHulls, judge_step,
                                            pack_model_hull, rotate_zyx, secant_slope)
from stereotwin.twins.voxels import DEFAULT_VOXEL_SIZE_NM, RadiusTable

#: The paper's bisection bracket for delta (§2.4), nm.
DELTA_RANGE_NM = (0.0, 20.0)


def _number(name: str, value) -> float:
    if isinstance(value, bool):
        raise ParameterError(f"{name} must be a number, got {value!r}")
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ParameterError(f"{name} must be a number, got {value!r}") from None
    if not np.isfinite(v):
        raise ParameterError(f"{name} must be finite, got {value!r}")
    return v


@dataclass
class PackingParameters:
    """Parameters of the sphere packing model (§2.2.2, §2.4).

    Attributes
    ----------
    r_sphere_nm : float
        Sphere radius.
    delta_nm : float
        Closing magnitude.
    n_scale : float
        Factor on the sphere count ``3 V / (4 pi r^3)`` (1 = paper).
    gamma_measured : float or None
        Mean measured outline roughness.
    gamma_simulated : float or None
        Simulated roughness at the last bisection step.
    r_sphere_per_image_nm, gamma_per_image : list of float
        Per high-resolution image.
    bisection_trace : list of dict
        One entry per bisection step.
    n_hulls, n_axes : int
        Averaging of the simulated roughness: at most ``n_hulls`` hulls x ``n_axes`` views
        per bisection step.
    min_hulls : int
        Hulls every step averaged before judging its noise (the steps' own counts are
        ``bisection_trace[i]["n_hulls_used"]``).
    n_hulls_packed, n_closings : int
        Hulls packed and (hull, delta) closings computed by the calibration.
    gamma_se : float or None
        Standard error of the mean simulated ``gamma_O`` at the last judged step (pooled
        between-hull spread over the steps).
    delta_se_nm : float or None
        ``gamma_se / |d gamma / d delta|`` there: the simulation's share of the delta noise.
    voxel_size_nm, pixel_size_nm : float
        Voxel size of the simulation and HR pixel size of the virtual projection.
    max_iterations : int
        Packing iteration cap used.
    stop_on_stall : bool
        Packing stopping rule. Default True: the stall rule, measured equivalent to
        the paper's 10,000-iteration cap on the 3D descriptors (docs/twins.md) and
        ~30x faster; False is the paper's rule.
    erosion : str
        Closing variant used.
    seed : int or None
    r_sphere_method : str
        ``"direct"`` (outline estimate) or ``"matched"`` (estimator-bias corrected).
    r_sphere_statistic : str
        Pooling of the run radii, one of :data:`R_SPHERE_STATISTICS`: ``"median"``,
        ``"paper"`` (the printed run-weighted mean, literal) or ``"weighted_mean_bounded"``.
    r_sphere_estimate_nm : float or None
        The outline estimate of the measured images (equals ``r_sphere_nm`` for "direct").
    count_rule : str
        Packing domain of the twins and of this calibration's packings:
        ``"silhouette"`` (default: the hull grown so that twin projections match the
        hull's) or ``"paper"`` (the hull itself, §2.4); see
        :func:`stereotwin.twins.packing.packing_domain`.
    delta_statistic : str
        What the delta bisection matched (:data:`DELTA_STATISTICS`).
    concave_radius_measured_nm : float or None
        Median concave-run radius of the measured outlines (:func:`concave_radii_nm`).
    warnings : list of dict
        What a user must know about this calibration, each ``{"code", "message", ...numbers}``:
        ``"delta_at_bracket_edge"``, ``"gamma_above_reachable"``, ``"gamma_below_reachable"``,
        ``"r_sphere_not_converged"`` (see :func:`calibrate_packing`). Empty when none.
    """

    r_sphere_nm: float
    delta_nm: float
    n_scale: float = 1.0
    gamma_measured: float | None = None
    gamma_simulated: float | None = None
    r_sphere_per_image_nm: list = field(default_factory=list)
    gamma_per_image: list = field(default_factory=list)
    bisection_trace: list = field(default_factory=list)
    n_hulls: int = 0
    n_axes: int = 0
    min_hulls: int = 0
    n_hulls_packed: int = 0
    n_closings: int = 0
    gamma_se: float | None = None
    delta_se_nm: float | None = None
    voxel_size_nm: float = DEFAULT_VOXEL_SIZE_NM
    pixel_size_nm: float | None = None
    max_iterations: int = 10_000
    stop_on_stall: bool = True
    erosion: str = "paper"
    seed: int | None = None
    r_sphere_method: str = "direct"
    r_sphere_statistic: str = "median"
    r_sphere_estimate_nm: float | None = None
    warnings: list = field(default_factory=list)
    delta_statistic: str = "gamma"
    concave_radius_measured_nm: float | None = None
    count_rule: str = "silhouette"  # stereotwin.twins.packing.COUNT_RULES (docs/twins.md)

    def __post_init__(self):
        self.validate()

    def validate(self) -> None:
        """Raise :class:`ParameterError` unless the parameters define a packing model."""
        r = _number("r_sphere_nm", self.r_sphere_nm)
        d = _number("delta_nm", self.delta_nm)
        s = _number("n_scale", self.n_scale)
        if not r > 0:
            raise ParameterError(f"r_sphere_nm must be positive, got {r!r}")
        if not d >= 0:
            raise ParameterError(f"delta_nm must be >= 0, got {d!r}")
        if not s > 0:
            raise ParameterError(f"n_scale must be positive, got {s!r}")
        self.r_sphere_nm, self.delta_nm, self.n_scale = r, d, s
        if self.erosion not in ("paper", "adjunct"):
            raise ParameterError("erosion must be 'paper' or 'adjunct'")
        if not (self.voxel_size_nm > 0):
            raise ParameterError("voxel_size_nm must be positive")

    def to_dict(self) -> dict:
        from stereotwin.jsonable import to_jsonable

        return to_jsonable(asdict(self))

    @classmethod
    def from_dict(cls, d: dict) -> "PackingParameters":
        known = {f for f in cls.__dataclass_fields__}
        unknown = set(d) - known
        if unknown:
            raise ParameterError(f"unknown packing parameters: {sorted(unknown)}")
        return cls(**{k: v for k, v in d.items()})


def hull_radius_table(hull_model, coefficients_nm, *, n_theta: int = 181,
                      n_phi: int = 360) -> RadiusTable:
    """Tabulate one hull of ``hull_model`` (duck-typed: ``radius_nm`` or ``radius_fn``).

    Radii are clamped at 0 (no material beyond the star point where the raw
    expansion is negative), as ``HullModel.radius_fn`` does.
    """
    dirs = RadiusTable.grid_directions(n_theta, n_phi).reshape(-1, 3)
    c = np.asarray(coefficients_nm, dtype=float)
    if hasattr(hull_model, "radius_nm"):
        vals = np.asarray(hull_model.radius_nm(c[None, :], dirs), dtype=float)[0]
    else:
        vals = np.asarray(hull_model.radius_fn(c)(dirs), dtype=float)
    return RadiusTable.from_values(np.clip(vals, 0.0, None).reshape(n_theta, n_phi))


#: Statistics of the per-run circle radii that :func:`measure_highres` can pool.
#: ``"median"``: median of the run radii of the project's runs (cyclic, facet bound,
#: at least 10 px); ``"paper"``: the printed formula, literal (clamped ends, no facet
#: bound, ``#I = m``, runs of >= 3 px); ``"weighted_mean_bounded"``: the printed weights on
#: the project's runs (called ``"weighted_mean"`` before and described as the paper's, which
#: it is not: cyclic ends and the facet bound).
R_SPHERE_STATISTICS = ("median", "paper", "weighted_mean_bounded")


def _weighted_mean_nm(radii_nm: np.ndarray, runs: list) -> float:
    # sec:sphere_packing_fitting: r_sphere = sum_I r_I #I / sum_I #I, #I = m (pixels - 1)
    w = np.array([ln - 1 for _, ln in runs], float)
    return float(np.sum(radii_nm * w) / np.sum(w)) if w.size and w.sum() > 0 else float("nan")


#: Statistics that :func:`calibrate_packing` matches to find ``delta``: ``"gamma"`` (the
#: paper's outline roughness ``gamma_O`` at ``h = r_sphere``) and ``"concave_radius"`` (the
#: median circle radius of the outline's concave runs: a closing with a ball of radius delta
#: leaves concave arcs of radius about delta; docs/outline.md §8).
DELTA_STATISTICS = ("gamma", "concave_radius")
#: Shortest concave run (px) that :func:`concave_radius_nm` fits.
CONCAVE_MIN_RUN_PX = 5


def concave_radii_nm(mask, pixel_size_nm: float, *, offset: int = 10,
                     min_run_length: int = CONCAVE_MIN_RUN_PX) -> np.ndarray:
    """Circle radii (nm) of the concave runs of a mask's outline.

    The outline is traversed backwards, so that its concave runs are the convex runs of
    :func:`stereotwin.outline.fit_convex_runs` (same labels and circle fits, no facet bound).
    """
    from stereotwin import outline as ol

    o = np.ascontiguousarray(ol.trace_outline(np.asarray(mask, bool))[::-1])
    fits = ol.fit_convex_runs(o, offset, min_run_length=min_run_length, max_run_radius=None)
    return np.asarray(fits.radii_px, float) * float(pixel_size_nm)


def _concave_statistic(masks_px, offset: int) -> float:
    radii = np.concatenate([concave_radii_nm(m, px, offset=offset) for m, px in masks_px]
                           + [np.zeros(0)])
    return float(np.median(radii)) if radii.size else float("nan")


def measure_highres(highres_masks, *, offset: int = 10, min_run_length: int = 10,
                    statistic: str = "median") -> dict:
    """``r_sphere`` (pooled over images) and the mean ``gamma_O`` of HR masks (§2.4).

    Parameters
    ----------
    highres_masks : list of (mask, pixel_size_nm)
    offset, min_run_length
        Outline analysis (:func:`stereotwin.outline.analyse_outline`); ``min_run_length``
        does not apply to ``"paper"``.
    statistic : {"median", "paper", "weighted_mean_bounded"}
        How the circle radii ``r_I`` of the convex runs of all images are pooled
        (:data:`R_SPHERE_STATISTICS`). ``"paper"`` is the printed
        ``sum r_I #I / sum #I`` over the runs of :data:`stereotwin.outline.PAPER_RUN_OPTIONS`
        (clamped ends, no facet bound), pooled over all images' runs.
        ``"weighted_mean_bounded"`` puts the same weights on the project's runs (cyclic,
        facet bound). Default ``"median"`` (measured, docs/twins.md and docs/outline.md).

    Returns
    -------
    dict with ``r_sphere_nm`` (the chosen statistic), ``r_sphere_median_nm``,
    ``r_sphere_weighted_mean_bounded_nm``, ``r_sphere_paper_nm``, ``gamma_measured``
    (``h = r_sphere_nm``), ``r_sphere_per_image_nm`` (per-image weighted mean of the
    project's runs, as :func:`~stereotwin.outline.analyse_outline`), ``gamma_per_image``,
    ``pixel_size_nm`` (of the first image).
    """
    from stereotwin import outline as ol

    if statistic not in R_SPHERE_STATISTICS:
        raise ParameterError(f"statistic must be one of {R_SPHERE_STATISTICS}, got {statistic!r}")
    if not highres_masks:
        raise ParameterError("at least one high-resolution mask is needed")
    analyses = []
    for item in highres_masks:
        try:
            mask, px = item
        except (TypeError, ValueError):
            raise ParameterError("highres_masks must be a list of (mask, pixel_size_nm) pairs")
        analyses.append(ol.analyse_outline(np.asarray(mask), float(px), offset=offset,
                                           min_run_length=min_run_length))
    radii = np.concatenate([a.run_radii_px * a.pixel_size_nm for a in analyses])
    runs = [run for a in analyses for run in a.runs]
    r_wmean = _weighted_mean_nm(radii, runs)
    r_median = float(np.median(radii))
    # the literal print: clamped ends, no facet bound, every run that defines a circle
    paper = [ol.fit_convex_runs(a.outline, offset, **ol.PAPER_RUN_OPTIONS) for a in analyses]
    p_radii = np.concatenate([f.radii_px * a.pixel_size_nm for f, a in zip(paper, analyses)])
    r_paper = _weighted_mean_nm(p_radii, [run for f in paper for run in f.runs])
    r = {"median": r_median, "paper": r_paper, "weighted_mean_bounded": r_wmean}[statistic]
    if not np.isfinite(r) or r <= 0:
        raise ol.NoSphereRunError(f"the {statistic!r} statistic found no convex run to pool")
    gammas = [ol.roughness(a.outline, min(r / a.pixel_size_nm, ol.max_roughness_h_px(a.outline)))
              for a in analyses]
    return {
        "r_sphere_nm": r,
        "r_sphere_median_nm": r_median,
        "r_sphere_weighted_mean_bounded_nm": r_wmean,
        "r_sphere_paper_nm": r_paper,
        "gamma_measured": float(np.mean(gammas)),
        "r_sphere_per_image_nm": [a.r_sphere_nm for a in analyses],
        "gamma_per_image": gammas,
        "pixel_size_nm": analyses[0].pixel_size_nm,
    }


def _rotate_zyx(centres_zyx: np.ndarray, rot: np.ndarray) -> np.ndarray:
    return rotate_zyx(centres_zyx, rot)


class ClosingCache:
    """Closings of one (rotated) packing for several ``delta`` values.

    The dilation's distance transform (distance of every background voxel to
    ``B``) does not depend on ``delta``: it is computed once, on a grid padded for
    the largest ``delta`` seen so far, and cropped for smaller ones; each
    ``delta`` then costs one EDT (the erosion). The result is identical to
    :func:`~stereotwin.twins.closing.close_packing` (tested).
    """

    def __init__(self, centres_nm, r_sphere_nm: float, voxel_size_nm: float,
                 erosion: str = "paper"):
        from stereotwin.twins.closing import packing_grid

        self.centres = np.asarray(centres_nm, float)
        self.r = float(r_sphere_nm)
        self.v = float(voxel_size_nm)
        self.erosion = erosion
        self.shape_b, self.origin_b = packing_grid(self.centres, self.r, self.v, margin_vox=1)
        self.pad = -1
        self.b = self.dist = None

    def closed(self, delta_nm: float) -> np.ndarray:
        from stereotwin.twins.closing import (
            _edt_vox, dilation_threshold_vox, erode_voxels, rasterize_balls,
        )

        v = self.v
        if delta_nm == 0:
            return rasterize_balls((self.centres - self.origin_b) / v, self.r / v, self.shape_b)
        need = int(np.ceil(delta_nm / v)) + 1
        if need > self.pad:
            shape = tuple(n + 2 * need for n in self.shape_b)
            self.b = rasterize_balls((self.centres - (self.origin_b - need * v)) / v,
                                     self.r / v, shape)
            self.dist = _edt_vox(~self.b, outside_false=False)
            self.pad = need
        o = self.pad - need
        sl = tuple(slice(o, n - o) for n in self.b.shape)
        d = self.b[sl] | (self.dist[sl] <= dilation_threshold_vox(delta_nm / v))
        e = erode_voxels(d, delta_nm, voxel_size_nm=v, erosion=self.erosion)
        return np.ascontiguousarray(e[need:-need, need:-need, need:-need])


def silhouette_imaging(voxels, voxel_size_nm: float, pixel_size_nm: float, seed=None):
    """Virtual projection of the paper (§2.4): the silhouette along axis 0 at the pixel size."""
    return resample_mask(project_axis(voxels, 0), voxel_size_nm, pixel_size_nm)


def bright_field_imaging(*, edge: str = "otsu", **imaging):
    """A virtual measurement through the synthetic microscope and the HR segmentation.

    Returns a callable ``(voxels, voxel_size_nm, pixel_size_nm, seed) -> mask`` that
    renders a bright-field image (:func:`stereotwin.synthetic.render_highres_particle`,
    beam along axis 0, ``imaging`` passed on) and segments it as measured particles are
    (:func:`stereotwin.segmentation.segment_highres` with ``edge``). Using it in
    :func:`calibrate_packing` makes the simulated outlines carry the same segmentation
    bias as the measured ones (READING items 6 and 13).
    """

    def measure(voxels, voxel_size_nm, pixel_size_nm, seed=None):
        from stereotwin.segmentation import segment_highres
        from stereotwin.synthetic.scene import render_highres_particle

        img = render_highres_particle(voxels, voxel_size_nm, pixel_size_nm=pixel_size_nm,
                                      seed=seed, **imaging)
        mask, _ = segment_highres(img.image, pixel_size_nm, edge=edge)
        return mask

    return measure


def virtual_masks(packings, rotations, r_sphere_nm: float, delta_nm: float, *,
                  voxel_size_nm: float, pixel_size_nm: float, n_axes: int = 3,
                  erosion: str = "paper", imaging=None, seed=0,
                  caches: list | None = None) -> list[np.ndarray]:
    """Virtual HR projections of the closed packings, one per hull and axis.

    Parameters
    ----------
    packings : list of ndarray (n_i, 3)
        Sphere centres (nm, ``(z, y, x)``) per hull.
    rotations : list of (3, 3) ndarray
        One rotation (xyz) per hull; the views are the rotated frame's axes.
    imaging : callable, optional
        ``(voxels, voxel_size_nm, pixel_size_nm, seed) -> mask`` (beam along axis 0);
        default :func:`silhouette_imaging`.
    caches : list of ClosingCache, optional
        One per hull, reused across calls with the same packings and radius.
    """
    imaging = silhouette_imaging if imaging is None else imaging
    out = []
    for k, (centres, rot) in enumerate(zip(packings, rotations)):
        if caches is not None:
            closed = caches[k].closed(delta_nm)
        else:
            closed, _ = close_packing(_rotate_zyx(centres, rot), r_sphere_nm, delta_nm,
                                      voxel_size_nm=voxel_size_nm, erosion=erosion)
        for axis in range(n_axes):
            view = np.ascontiguousarray(np.moveaxis(closed, axis, 0))
            sub = int(np.random.SeedSequence(seed, spawn_key=(k, axis)).generate_state(1)[0])
            out.append(np.asarray(imaging(view, voxel_size_nm, pixel_size_nm, sub), dtype=bool))
    return out


def simulated_roughness(packings, rotations, r_sphere_nm: float, delta_nm: float, *,
                        voxel_size_nm: float, pixel_size_nm: float, n_axes: int = 3,
                        erosion: str = "paper", h_nm: float | None = None, imaging=None,
                        seed=0, return_masks: bool = False, caches: list | None = None):
    """``gamma_O`` (``ew:roughness``, ``h = h_nm``, default ``r_sphere_nm``) of every
    virtual projection of :func:`virtual_masks`."""
    from stereotwin import outline as ol

    masks = virtual_masks(packings, rotations, r_sphere_nm, delta_nm,
                          voxel_size_nm=voxel_size_nm, pixel_size_nm=pixel_size_nm,
                          n_axes=n_axes, erosion=erosion, imaging=imaging, seed=seed,
                          caches=caches)
    h_px = (r_sphere_nm if h_nm is None else h_nm) / pixel_size_nm
    gammas = [ol.roughness(ol.trace_outline(m), h_px) for m in masks]
    return (gammas, masks) if return_masks else gammas


def _pack_hulls(hull_model, n_hulls, seed, r, voxel_size_nm, max_iterations, n_scale,
                stop_on_stall, report, count_rule=None):
    """Pack ``n_hulls`` hulls of the model (:func:`~.virtual_views.pack_model_hull`: the
    twins' packing domain; it does not depend on ``delta``)."""
    packings, rotations, info = [], [], []
    for k in range(int(n_hulls)):
        c, rot, summary = pack_model_hull(hull_model, k, seed=seed, r_sphere_nm=r,
                                          voxel_size_nm=voxel_size_nm,
                                          max_iterations=max_iterations, n_scale=n_scale,
                                          stop_on_stall=stop_on_stall, count_rule=count_rule)
        packings.append(c)
        rotations.append(rot)
        info.append(summary)
        report({"stage": "packing", "step": k + 1, "total": int(n_hulls), "r_sphere_nm": r,
                "n_spheres": summary.get("n_spheres"), "iterations": summary.get("iterations")})
    return packings, rotations, info


def _last_se(trace: list) -> float | None:
    """SE of the mean ``gamma_O`` at the last judged bisection step (None if not finite)."""
    steps = [e for e in trace if isinstance(e.get("step"), int) and e.get("implied_by_nm") is None]
    se = steps[-1].get("gamma_se") if steps else None
    return float(se) if se is not None and np.isfinite(se) else None


def _delta_se_nm(trace: list) -> float | None:
    """The delta noise of the simulation side: last step's ``gamma_se / |d gamma/d delta|``."""
    steps = [e for e in trace if isinstance(e.get("step"), int) and e.get("implied_by_nm") is None]
    if not steps:
        return None
    se, slope = steps[-1].get("gamma_se"), steps[-1].get("slope_per_nm")
    if se is None or not slope or not np.isfinite(se):
        return None
    return float(se / abs(slope))


def _probe_midpoint(lo: float, hi: float, tol: float, limit_nm: float) -> float | None:
    """First midpoint of the bisection's left branch (``lo + (hi - lo) / 2^j``) at or
    below ``limit_nm``; None when that is the first midpoint itself (nothing to skip)."""
    first = d = 0.5 * (lo + hi)
    while d > limit_nm and d - lo > tol:  # the bracket [lo, d] still has a midpoint
        d = 0.5 * (lo + d)  # the bisection's own arithmetic: the same float
    return None if d == first else d


def _implied_by(judged: dict, delta_nm: float, gamma_measured: float) -> float | None:
    """A judged ``delta'`` that decides the midpoint ``delta_nm`` if the mean ``gamma_O``
    falls with delta: too smooth at ``delta' <= delta_nm`` or too rough at
    ``delta' >= delta_nm``. Within one bisection only the probe can be such a point."""
    for d, res in judged.items():
        if d == delta_nm:
            continue  # judged itself (the probe's own midpoint)
        g = res["gamma_simulated"]
        if (d <= delta_nm and g <= gamma_measured) or (d >= delta_nm and g > gamma_measured):
            return d
    return None


def _next_radius(history, r_hat: float) -> float:
    """Next ``r`` solving ``r_hat_simulated(r) = r_hat_measured``.

    First step: the fixed point ``r * r_hat / r_hat_sim`` (exact if the estimator
    were proportional to ``r``). Later steps: the secant through the last two
    ``(r, r_hat_sim)`` pairs (the estimator is affine rather than proportional in
    ``r``: measured ``r_hat ~ 0.55 r + 1.0 nm`` on silhouettes of packings with
    ``r ~ 1.6 nm``), its slope clamped to [0.4, 1.5] and the step to +-15% (two
    noisy estimator values close together give a noisy slope).
    """
    r, rs = history[-1]
    if len(history) < 2:
        return r * r_hat / rs
    r0, rs0 = history[-2]
    slope = (rs - rs0) / (r - r0) if r != r0 else rs / r
    slope = float(np.clip(slope, 0.4, 1.5))
    step = float(np.clip((r_hat - rs) / slope, -0.15 * r, 0.15 * r))
    return r + step


def calibrate_packing(
    hull_model,
    highres_masks,
    *,
    n_hulls: int = 4,
    seed: int = 0,
    voxel_size_nm: float = DEFAULT_VOXEL_SIZE_NM,
    progress: Callable[[dict], None] | None = None,
    n_axes: int = 3,
    n_scale: float = 1.0,
    delta_range_nm: tuple[float, float] = DELTA_RANGE_NM,
    tolerance_nm: float | None = None,
    max_iterations: int = 10_000,
    stop_on_stall: bool = True,
    erosion: str = "paper",
    r_sphere_method: str = "direct",
    r_sphere_statistic: str = "median",
    imaging=None,
    max_outer: int = 3,
    r_tolerance: float = 0.02,
    offset: int = 10,
    min_run_length: int = 10,
    delta_statistic: str = "gamma",
    min_hulls: int = 2,
    decision_z: float = DECISION_Z,
    monotone_shortcut: bool = True,
    probe_nm: float | None = None,
) -> PackingParameters:
    """Calibrate ``r_sphere`` and ``delta`` of the sphere packing model (§2.4).

    Parameters
    ----------
    hull_model
        A fitted hull model (``sample_coefficients_nm(n, seed)`` and ``radius_nm`` or
        ``radius_fn``), e.g. :class:`stereotwin.hull.HullModel`.
    highres_masks : list of (mask, pixel_size_nm)
        Segmented high-resolution particles.
    n_hulls : int
        At most this many hull realisations are averaged per bisection step (``n_axes``
        views each); each step adds hulls until its decision is clear
        (:func:`~.virtual_views.judge_step`), at least ``min_hulls``.
    seed : int
        Seeds hulls, packings, rotations and virtual images.
    voxel_size_nm : float
        Simulation voxel size (default 0.102 nm).
    progress : callable, optional
        Called with a dict (``stage``, ``step``, ``total``, ...) after each stage/step.
    n_axes : int
        Projection axes per hull (1..3).
    n_scale : float
        Sphere-count factor (1 = paper).
    delta_range_nm : (float, float)
        Bisection bracket (paper: 0 and 20 nm).
    tolerance_nm : float, optional
        Final bracket width; default half a voxel.
    max_iterations, stop_on_stall
        Packing stopping rule (default: the stall rule, see :class:`PackingParameters`).
    erosion : {"paper", "adjunct"}
    r_sphere_method : {"direct", "matched"}
        ``"direct"`` (default, the paper's procedure): ``r_sphere`` is the outline
        estimate itself. ``"matched"``: ``r_sphere`` is corrected until the same
        estimator applied to the virtual projections returns the measured value (a
        fixed-point step ``r <- r * r_hat_measured / r_hat_simulated``, then secant
        steps, :func:`_next_radius`), alternating with the delta bisection (full
        bracket first, then warm-started around the previous delta), at most
        ``max_outer`` radius updates or until the proposed change is below
        ``r_tolerance`` (relative); the returned pair is the last one the bisection
        ran for. It removes an estimator's bias but amplifies its noise by the
        inverse of its slope (0.55 for the weighted mean: measured, docs/twins.md).
    r_sphere_statistic : {"median", "paper", "weighted_mean_bounded"}
        Pooling of the run radii (:func:`measure_highres`); ``"paper"`` is the printed
        formula taken literally, default ``"median"`` (measured nearly unbiased on
        silhouettes and the least spread on segmented HR outlines, docs/outline.md §8).
        Otsu masks of bright-field images read larger radii than true silhouettes
        (READING 13); ``imaging=bright_field_imaging()`` lets the virtual outlines
        carry the same segmentation, but with the weighted mean it did not recover
        r (2.58 instead of 1.6 nm), so an edge-accurate segmentation is the remedy.
    imaging : callable, optional
        Virtual measurement ``(voxels, voxel_size_nm, pixel_size_nm, seed) -> mask``;
        default the silhouette (the paper's virtual projection).
    offset, min_run_length
        Outline analysis (see :mod:`stereotwin.outline`).
    delta_statistic : {"gamma", "concave_radius"}
        What the bisection matches (:data:`DELTA_STATISTICS`): ``"gamma"`` (the paper's
        ``gamma_O`` at ``h = r_sphere``) or ``"concave_radius"`` (the median radius of the
        concave runs of all outlines, :func:`concave_radii_nm`; larger when delta is larger,
        so a simulated value below the measured one means "close more"). The trace records
        ``gamma_O`` at every step and, for ``"concave_radius"``, the simulated and measured
        concave radii (``concave_radius_simulated_nm``, ``concave_radius_measured_nm``).

    min_hulls : int
        Hulls every step averages before its noise is judged (2: the first between-hull
        spread); ``min_hulls >= n_hulls`` is the fixed ``n_hulls x n_axes`` average.
        Only for ``delta_statistic="gamma"``; ``"concave_radius"`` averages ``n_hulls``.
    decision_z : float
        A step stops adding hulls when ``|mean gamma_O - gamma_measured| >= decision_z SE``
        (SE of the mean over hulls, pooled spread) or when ``SE <= |d gamma/d delta|
        tolerance_nm`` (the secant of the nearest judged steps).
    monotone_shortcut : bool
        Judge one cheap midpoint first (the first of the left branch at or below
        ``probe_nm``) and take the decisions it implies for larger midpoints if the mean
        ``gamma_O`` falls with delta (recorded as ``implied_by_nm`` in the trace): the
        large-delta steps, whose padded grids cost the most, are not closed when the
        answer lies below the probe. Under that monotonicity the bracket is the
        bisection's. Default True (``delta_statistic="gamma"`` only).
    probe_nm : float, optional
        Default ``2 r_sphere``.

    Returns
    -------
    PackingParameters
        With ``warnings`` (list of ``{"code", "message", ...numbers}``):
        ``"delta_at_bracket_edge"`` (delta within ``tolerance_nm`` of an end of
        ``delta_range_nm``), ``"gamma_above_reachable"`` (measured ``gamma_O`` above the
        simulated one at the lower end, evaluated when delta ends there),
        ``"gamma_below_reachable"`` (below every simulated one, at the upper end),
        ``"r_sphere_not_converged"`` (``"matched"``: no radius update within
        ``r_tolerance`` in ``max_outer`` rounds); with ``bisection_trace`` (every step of every round, ``round`` key) and, for
        ``"matched"``, the rounds in ``bisection_trace[i]["round"]`` and the
        estimator values ``r_hat_simulated_nm``.
    """
    if int(n_hulls) < 1 or not (1 <= int(n_axes) <= 3) or int(min_hulls) < 1:
        raise ParameterError("n_hulls and min_hulls must be >= 1 and n_axes in 1..3")
    if not float(decision_z) > 0:
        raise ParameterError("decision_z must be positive")
    if r_sphere_method not in ("direct", "matched"):
        raise ParameterError("r_sphere_method must be 'direct' or 'matched'")
    lo0, hi0 = (float(x) for x in delta_range_nm)
    if not (0 <= lo0 < hi0):
        raise ParameterError("delta_range_nm must satisfy 0 <= low < high")
    tol = 0.5 * voxel_size_nm if tolerance_nm is None else float(tolerance_nm)
    if not tol > 0:
        raise ParameterError("tolerance_nm must be positive")
    report = progress or (lambda info: None)
    if delta_statistic not in DELTA_STATISTICS:
        raise ParameterError(f"delta_statistic must be one of {DELTA_STATISTICS}, "
                             f"got {delta_statistic!r}")

    meas = measure_highres(highres_masks, offset=offset, min_run_length=min_run_length,
                           statistic=r_sphere_statistic)
    r_hat = meas["r_sphere_nm"]
    gamma_m = meas["gamma_measured"]  # h = r_hat
    px = meas["pixel_size_nm"]
    concave_m = _concave_statistic([(np.asarray(m), float(p)) for m, p in highres_masks], offset)
    if delta_statistic == "concave_radius" and not np.isfinite(concave_m):
        raise ParameterError("delta_statistic='concave_radius': the outlines have no concave run")
    report({"stage": "measured", "r_sphere_nm": r_hat, "gamma_measured": gamma_m,
            "concave_radius_nm": concave_m})

    r = r_hat
    trace = []
    gamma_s = None
    last = {}
    n_max = int(n_hulls)
    sequential = delta_statistic == "gamma"  # the noise rule judges gamma_O
    n_min = min(int(min_hulls), n_max) if sequential else n_max
    shortcut = bool(monotone_shortcut) and sequential
    probe_limit = 2.0 * r_hat if probe_nm is None else float(probe_nm)

    def make_hulls(r):
        def pack_one(k):
            out = pack_model_hull(hull_model, k, seed=seed, r_sphere_nm=r,
                                  voxel_size_nm=voxel_size_nm, max_iterations=max_iterations,
                                  n_scale=n_scale, stop_on_stall=stop_on_stall)
            report({"stage": "packing", "step": k + 1, "total": n_max, "r_sphere_nm": r,
                    "n_spheres": out[2].get("n_spheres"), "iterations": out[2].get("iterations")})
            return out
        return VirtualHulls(pack_one, r_sphere_nm=r, voxel_size_nm=voxel_size_nm,
                            pixel_size_nm=px, h_nm=r_hat, n_axes=int(n_axes), erosion=erosion,
                            imaging=imaging, seed=seed)

    def bisect(hulls, r, lo, hi, rnd, tol):
        nonlocal gamma_s
        n_steps = int(np.ceil(np.log2((hi - lo) / tol))) if hi - lo > tol else 0
        noise, means, judged = HullNoise(), {}, {}

        def judge(d):
            if d not in judged:
                slope = secant_slope(means, d)
                res = judge_step(hulls, d, gamma_m, noise, min_hulls=n_min, max_hulls=n_max,
                                 slope_per_nm=slope, tolerance_nm=tol, z=float(decision_z))
                res["slope_per_nm"] = slope
                judged[d] = res
                means[d] = res["hull_means"]
            return judged[d]

        probe = _probe_midpoint(lo, hi, tol, probe_limit) if shortcut else None
        if probe is not None:
            judge(probe)  # cheap first: it may decide the costly large-delta steps
        step = 0
        while hi - lo > tol:
            d = 0.5 * (lo + hi)
            implied = _implied_by(judged, d, gamma_m) if shortcut else None
            res = judged[implied] if implied is not None else judge(d)
            if implied is None:
                last["masks"], last["delta_nm"] = res["masks"], d
                gamma_s = res["gamma_simulated"]
            concave_s = (_concave_statistic([(m, px) for m in res["masks"]], offset)
                         if delta_statistic == "concave_radius" else None)  # ~4x gamma's cost
            entry = {"round": rnd, "step": step, "r_sphere_nm": r, "delta_nm": d,
                     "low_nm": lo, "high_nm": hi, "gamma_simulated": res["gamma_simulated"],
                     "gamma_std": float(np.std(res["gammas"])), "gammas": res["gammas"],
                     "gamma_measured": gamma_m, "concave_radius_simulated_nm": concave_s,
                     "concave_radius_measured_nm": concave_m,
                     "n_hulls_used": res["n_hulls_used"], "gamma_se": res["gamma_se"],
                     "stopped_by": res["stopped_by"], "slope_per_nm": res["slope_per_nm"],
                     "implied_by_nm": implied}
            if delta_statistic == "gamma":
                close_more = res["gamma_simulated"] > gamma_m  # too rough: close more
            else:  # concave arcs too tight (or none): close more
                close_more = not (concave_s >= concave_m)
            if close_more:
                lo = d
            else:
                hi = d
            entry["new_low_nm"], entry["new_high_nm"] = lo, hi
            trace.append(entry)
            step += 1
            report({"stage": "bisection", "round": rnd, "step": step, "total": n_steps,
                    "delta_nm": d, "gamma_simulated": res["gamma_simulated"],
                    "gamma_measured": gamma_m, "n_hulls_used": res["n_hulls_used"]})
        if probe is not None and not any(e["delta_nm"] == probe and e["round"] == rnd
                                         for e in trace):
            res = judged[probe]  # judged, but the bisection never came to its midpoint
            trace.append({"round": rnd, "step": "probe", "r_sphere_nm": r, "delta_nm": probe,
                          "gamma_simulated": res["gamma_simulated"], "gammas": res["gammas"],
                          "gamma_measured": gamma_m, "n_hulls_used": res["n_hulls_used"],
                          "gamma_se": res["gamma_se"], "stopped_by": res["stopped_by"]})
        return 0.5 * (lo + hi), lo, hi

    hulls = make_hulls(r)
    delta, _, _ = bisect(hulls, r, lo0, hi0, 0, tol)
    converged = None
    if r_sphere_method == "matched":
        history = []
        converged = False
        for rnd in range(int(max_outer)):
            # the estimator on the projections of the last bisection step (within tol/2)
            r_hat_sim = measure_highres([(m, px) for m in last["masks"]], offset=offset,
                                        min_run_length=min_run_length,
                                        statistic=r_sphere_statistic)["r_sphere_nm"]
            history.append((r, r_hat_sim))
            r_new = _next_radius(history, r_hat)
            trace.append({"round": rnd, "step": "r_update", "r_sphere_nm": r,
                          "delta_nm": last["delta_nm"], "r_hat_simulated_nm": r_hat_sim,
                          "r_hat_measured_nm": r_hat, "r_new_nm": r_new})
            report({"stage": "r_update", "round": rnd, "r_sphere_nm": r, "r_new_nm": r_new,
                    "delta_nm": delta})
            converged = abs(r_new - r) <= r_tolerance * r
            if converged or rnd == int(max_outer) - 1:
                break  # (r, delta) stays the last pair the bisection ran for
            r = r_new
            hulls = make_hulls(r)
            # warm start around the previous delta; the full bracket when the answer
            # lands on an inner edge of the warm one
            w = max(4 * tol, 0.3 * delta)
            wlo, whi = max(lo0, delta - w), min(hi0, delta + w)
            delta, blo, bhi = bisect(hulls, r, wlo, whi, rnd + 1, tol)
            if (blo <= wlo and wlo > lo0) or (bhi >= whi and whi < hi0):
                delta, _, _ = bisect(hulls, r, lo0, hi0, rnd + 1, tol)
    warnings = []
    if delta - lo0 <= tol or hi0 - delta <= tol:
        low = delta - lo0 <= tol
        warnings.append({
            "code": "delta_at_bracket_edge",
            "message": (f"the closing magnitude delta = {delta:.3g} nm ended at the "
                        f"{'lower' if low else 'upper'} end of its search range "
                        f"[{lo0:g}, {hi0:g}] nm: the measured outline roughness is "
                        f"{'at least as rough as the loosest' if low else 'smoother than the tightest'}"
                        " closing tried, so delta is a bound, not a measurement"),
            "delta_nm": float(delta), "edge": "low" if low else "high",
            "bracket_nm": [lo0, hi0], "tolerance_nm": tol,
            "gamma_measured": float(gamma_m)})
        if low:  # gamma_O falls with delta: the loosest packing is the roughest reachable
            g_low = float(np.mean([g for k in range(len(hulls.packings))
                                   for g in hulls.gammas(k, lo0)[0]]))
            if gamma_m > g_low:
                warnings.append({
                    "code": "gamma_above_reachable",
                    "message": (f"the measured outline roughness {gamma_m:.4f} is above what the "
                                f"packing model reaches even without closing ({g_low:.4f} at "
                                f"delta = {lo0:g} nm): the high-resolution outline is rougher "
                                "than unions of spheres of this radius (a noisy or fringed edge?)"),
                    "gamma_measured": float(gamma_m), "gamma_reachable_max": g_low,
                    "delta_nm": lo0})
        else:
            g_high = min(e["gamma_simulated"] for e in trace)
            if gamma_m < g_high:
                warnings.append({
                    "code": "gamma_below_reachable",
                    "message": (f"the measured outline roughness {gamma_m:.4f} is below every "
                                f"simulated one (lowest {g_high:.4f}, up to delta = "
                                f"{max(e['delta_nm'] for e in trace):.3g} nm): the outline is "
                                "smoother than any closing in the range"),
                    "gamma_measured": float(gamma_m), "gamma_reachable_min": g_high,
                    "delta_nm": max(e["delta_nm"] for e in trace)})
    if converged is False:
        last_update = [e for e in trace if e.get("step") == "r_update"][-1]
        warnings.append({
            "code": "r_sphere_not_converged",
            "message": (f"the sphere radius did not settle in {int(max_outer)} updates "
                        f"(last proposal {last_update['r_new_nm']:.3g} nm against "
                        f"{float(r):.3g} nm used): r_sphere is uncertain by about that much"),
            "r_sphere_nm": float(r), "r_new_nm": float(last_update["r_new_nm"]),
            "relative_change": float(abs(last_update["r_new_nm"] - r) / r),
            "r_tolerance": float(r_tolerance), "max_outer": int(max_outer)})
    return PackingParameters(
        r_sphere_nm=float(r), delta_nm=float(delta), n_scale=float(n_scale),
        gamma_measured=float(gamma_m), gamma_simulated=gamma_s,
        r_sphere_per_image_nm=meas["r_sphere_per_image_nm"],
        gamma_per_image=meas["gamma_per_image"], bisection_trace=trace,
        n_hulls=int(n_hulls), n_axes=int(n_axes), min_hulls=int(n_min),
        n_hulls_packed=len(hulls.packings), n_closings=int(hulls.n_closings),
        gamma_se=_last_se(trace), delta_se_nm=_delta_se_nm(trace),
        voxel_size_nm=float(voxel_size_nm),
        pixel_size_nm=float(px), max_iterations=int(max_iterations),
        stop_on_stall=bool(stop_on_stall), erosion=erosion, seed=seed,
        r_sphere_method=r_sphere_method, r_sphere_statistic=r_sphere_statistic,
        r_sphere_estimate_nm=float(r_hat), warnings=warnings, delta_statistic=delta_statistic,
        concave_radius_measured_nm=float(concave_m) if np.isfinite(concave_m) else None)
