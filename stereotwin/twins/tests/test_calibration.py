"""Calibration of the packing model (§2.4) and its recovery of a known truth."""

import numpy as np
import pytest

from stereotwin.errors import ParameterError
from stereotwin.twins.calibration import (
    PackingParameters, _next_radius, calibrate_packing, measure_highres, simulated_roughness,
)
from stereotwin.twins.closing import close_packing, close_voxels
from stereotwin.twins.packing import pack_spheres
from stereotwin.twins.projection import project_axis
from stereotwin.twins.voxels import voxelize_hull

from .conftest import EllipsoidHullModel

V = 0.102  # the paper's HR pixel = voxel size


def _truth_images(model, r_true, delta_true, n_particles, seed):
    """HR images of particles with known sphere radius and closing (the foundation's
    generator: union_of_balls -> closing -> render_highres_particle), three beam axes each.

    Each particle is rotated uniformly at random first: the test hull model is not
    isotropic (axis-aligned ellipsoids), and the calibration views hulls in random
    orientations, as real particles lie on the grid."""
    from stereotwin.synthetic import union_of_balls
    from stereotwin.synthetic.scene import render_highres_particle
    from stereotwin.twins.calibration import _rotate_zyx, hull_radius_table
    from stereotwin.twins.projection import random_rotation

    images = []
    for k in range(n_particles):
        c = model.sample_coefficients_nm(1, seed + k)[0]
        hull, origin = voxelize_hull(hull_radius_table(model, c), voxel_size_nm=V)
        pk = pack_spheres(hull, voxel_size_nm=V, r_sphere_nm=r_true, origin_nm=origin,
                          seed=seed + 100 + k, max_iterations=300)
        centres = _rotate_zyx(pk.centres_nm, random_rotation(np.random.default_rng(seed + k)))
        balls, _ = union_of_balls(centres, r_true, V, margin_nm=delta_true + 0.3, order="zyx")
        closed = close_voxels(balls, delta_true, voxel_size_nm=V)
        for axis in range(3):
            images.append(render_highres_particle(closed, V, pixel_size_nm=V,
                                                  seed=seed + 200 + 3 * k + axis, axis=axis))
    return images


def test_recovery_of_sphere_radius_and_closing():
    # Truth at the paper's scale: r = 1.6 nm (16 px at 0.102 nm, the outline estimator's
    # regime), delta = 0.8 nm, ~13 nm particles; 6 particles x 3 beam axes. (Smaller
    # particles are cheaper but gamma_O depends less on delta: -0.013/nm at 9 nm against
    # -0.022/nm at 13 nm, measured.)
    r_true, delta_true = 1.6, 0.8
    model = EllipsoidHullModel(6.4, 0.1)
    images = _truth_images(model, r_true, delta_true, 6, seed=1000)
    masks = [(im.silhouette, im.pixel_size_nm) for im in images]
    # 300 packing iterations (READING 7: descriptors settle after ~100) in truth and model;
    # bisection bracket 2 r and a 0.1 nm final bracket keep the test short.
    params = calibrate_packing(model, masks, n_hulls=8, n_axes=3, seed=7, voxel_size_nm=V,
                               max_iterations=300, stop_on_stall=False,
                               delta_range_nm=(0.0, 3.2), tolerance_nm=0.1)
    # Issue: r within 10%, delta within one voxel plus 10% (0.18 nm). Noise budget:
    # gamma_O of one view has sd ~0.005 and falls by ~0.022 per nm of delta; 18 measured
    # and 24 simulated views give sd(delta) ~0.07 nm; the median run radius has ~0.5%
    # noise and < 1% bias. Repeated over 4 other seeds (6 hulls): r errors 0.2-1.0%,
    # delta errors -0.225..+0.05 nm (docs/twins.md): the delta tolerance is ~1.5 sd.
    assert params.r_sphere_nm == pytest.approx(r_true, rel=0.10)
    assert abs(params.delta_nm - delta_true) <= V + 0.1 * delta_true
    assert params.r_sphere_method == "direct" and params.r_sphere_statistic == "median"
    steps = params.bisection_trace
    # each step averages 2..8 hulls x 3 views, as many as its decision needed
    assert len(steps) == 5 and all(len(e["gammas"]) == 3 * e["n_hulls_used"] for e in steps)
    assert all(2 <= e["n_hulls_used"] <= 8 for e in steps)
    assert params.n_closings == sum(e["n_hulls_used"] for e in steps)


def test_simulated_roughness_falls_with_delta():
    # READING 9: averaged over hulls and axes, gamma_O falls with delta
    model = EllipsoidHullModel(4.5, 0.1)
    packings, rotations = [], []
    from stereotwin.twins.calibration import hull_radius_table
    from stereotwin.twins.projection import random_rotation

    for k in range(2):
        c = model.sample_coefficients_nm(1, 50 + k)[0]
        hull, origin = voxelize_hull(hull_radius_table(model, c), voxel_size_nm=V)
        pk = pack_spheres(hull, voxel_size_nm=V, r_sphere_nm=1.6, origin_nm=origin, seed=k,
                          max_iterations=100)
        packings.append(pk.centres_nm)
        rotations.append(random_rotation(np.random.default_rng(k)))
    g = [np.mean(simulated_roughness(packings, rotations, 1.6, d, voxel_size_nm=V,
                                     pixel_size_nm=V)) for d in (0.0, 0.8, 2.4)]
    assert g[0] > g[1] > g[2] >= 1.0


def test_paper_method_uses_the_outline_estimate_and_records_the_trace():
    model = EllipsoidHullModel(4.0, 0.1)
    rng = np.random.default_rng(3)
    centres = rng.uniform(-2.5, 2.5, (30, 3))
    closed, _ = close_packing(centres, 1.6, 0.4, voxel_size_nm=V)
    masks = [(project_axis(closed, a), V) for a in range(3)]
    meas = measure_highres(masks, statistic="weighted_mean_bounded")
    from stereotwin import outline as ol

    an = [ol.analyse_outline(m, px) for m, px in masks]
    w = np.concatenate([[ln - 1 for _, ln in a.runs] for a in an])
    rr = np.concatenate([a.run_radii_px * a.pixel_size_nm for a in an])
    assert meas["r_sphere_nm"] == pytest.approx(np.sum(rr * w) / np.sum(w))  # #I = m, own runs
    assert measure_highres(masks)["r_sphere_nm"] == pytest.approx(np.median(rr))
    # the literal print: clamped ends (no run through the start), no facet bound, #I = m
    paper = measure_highres(masks, statistic="paper")["r_sphere_nm"]
    lit_r, lit_w = [], []
    for m, px in masks:
        o = ol.trace_outline(m)
        lab = ol.curvature_labels(o, 10, cyclic=False)
        assert lab[0] == lab[-1] == 0  # o_i = o_1 for i < 1: the end vectors vanish
        for start, length in ol.convex_runs(lab, cyclic=False):
            if length >= 3:
                try:
                    lit_r.append(ol.fit_circle(o[start:start + length])[1] * px)
                except ParameterError:  # collinear: no circle
                    continue
                lit_w.append(length - 1)
    assert paper == pytest.approx(np.dot(lit_r, lit_w) / np.sum(lit_w))
    seen = []
    p = calibrate_packing(model, masks, n_hulls=1, n_axes=1, seed=0, voxel_size_nm=V,
                          max_iterations=50, delta_range_nm=(0.0, 1.6), tolerance_nm=0.2,
                          progress=seen.append, r_sphere_statistic="weighted_mean_bounded")
    assert p.r_sphere_nm == pytest.approx(meas["r_sphere_nm"])
    assert p.gamma_measured == pytest.approx(meas["gamma_measured"])
    trace = p.bisection_trace
    assert len(trace) == 3  # 1.6 / 2^3 = 0.2
    for e in trace:  # the bisection rule of §2.4
        if e["gamma_simulated"] > e["gamma_measured"]:
            assert e["new_low_nm"] == e["delta_nm"]
        else:
            assert e["new_high_nm"] == e["delta_nm"]
    assert p.delta_nm == pytest.approx(0.5 * (trace[-1]["new_low_nm"] + trace[-1]["new_high_nm"]))
    assert [s["stage"] for s in seen].count("bisection") == 3
    again = PackingParameters.from_dict(p.to_dict())
    assert again.delta_nm == p.delta_nm and again.bisection_trace == p.to_dict()["bisection_trace"]


def test_secant_radius_update():
    # an affine estimator r_hat = 0.5 r + 1 has the root r = 2 (r_hat_measured = 2)
    hist = [(2.3, 0.5 * 2.3 + 1)]
    r1 = _next_radius(hist, 2.0)
    assert r1 == pytest.approx(2.3 * 2.0 / 2.15)  # fixed-point step
    hist.append((r1, 0.5 * r1 + 1))
    assert _next_radius(hist, 2.0) == pytest.approx(2.0)  # secant: exact for affine
    # far from the root the step is clamped to 15%
    assert _next_radius([(3.0, 2.5), (2.4, 2.2)], 2.0) == pytest.approx(2.4 * 0.85)


def test_bad_calibration_input():
    model = EllipsoidHullModel()
    with pytest.raises(ParameterError):
        calibrate_packing(model, [], n_hulls=1)
    with pytest.raises(ParameterError):
        calibrate_packing(model, [(np.ones((5, 5), bool), 0.1)], n_hulls=0)
    with pytest.raises(ParameterError):
        calibrate_packing(model, [(np.ones((5, 5), bool), 0.1)], delta_range_nm=(2.0, 1.0))


def test_closing_cache_matches_close_packing():
    from stereotwin.twins.calibration import ClosingCache

    rng = np.random.default_rng(8)
    centres = rng.uniform(-2.0, 2.0, (20, 3))
    cache = ClosingCache(centres, 1.0, 0.1)
    for delta in (0.35, 0.8, 0.2, 0.0, 1.1, 0.5):  # grow, shrink, zero, grow again
        expected, _ = close_packing(centres, 1.0, delta, voxel_size_nm=0.1)
        assert np.array_equal(cache.closed(delta), expected), delta


def _disc(radius_nm, pixel_size_nm):
    n = int(2 * radius_nm / pixel_size_nm) + 21
    c = (n - 1) / 2
    yy, xx = np.mgrid[:n, :n]
    return ((yy - c) ** 2 + (xx - c) ** 2) * pixel_size_nm ** 2 <= radius_nm ** 2


def test_virtual_projection_from_coarse_voxels_keeps_a_smooth_outline():
    """Coarse voxels (0.3 nm) seen at the HR pixel (0.102 nm): a disc's outline roughness
    stays near that of the disc drawn at 0.102 nm (nearest-neighbour blocks gave 1.21
    against 1.06, which pinned delta at the bracket's top in quick runs)."""
    from stereotwin import outline as ol
    from stereotwin.twins.projection import resample_mask

    h_px = 1.6 / 0.102
    fine = ol.roughness(ol.trace_outline(_disc(12.0, 0.102)), h_px)
    up = resample_mask(_disc(12.0, 0.3), 0.3, 0.102)
    assert ol.roughness(ol.trace_outline(up), h_px) < fine + 0.05
    assert abs(up.sum() * 0.102 ** 2 / (np.pi * 144.0) - 1) < 0.01
    # onto coarser pixels: pixel-centre (nearest) sampling, as before
    coarse = _disc(12.0, 0.102)
    down = resample_mask(coarse, 0.102, 0.678)
    iy = np.clip(np.rint(np.arange(down.shape[0]) * 0.678 / 0.102).astype(int), 0, coarse.shape[0] - 1)
    ix = np.clip(np.rint(np.arange(down.shape[1]) * 0.678 / 0.102).astype(int), 0, coarse.shape[1] - 1)
    np.testing.assert_array_equal(down, coarse[np.ix_(iy, ix)])
