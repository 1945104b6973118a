"""The job estimates of stereotwin.budget: their constants are the twins', their bytes are measured."""

import inspect
import tracemalloc

import numpy as np
import pytest

from stereotwin import budget


def _ball(diameter_nm: float):
    from stereotwin.twins.voxels import RadiusTable

    return RadiusTable.from_function(lambda u: np.full(u.shape[:-1], diameter_nm / 2.0))


def _traced_peak(fn) -> int:
    """Peak bytes numpy allocates while ``fn()`` runs (tracemalloc sees numpy's buffers)."""
    tracemalloc.start()
    try:
        base = tracemalloc.get_traced_memory()[0]
        fn()
        return tracemalloc.get_traced_memory()[1] - base
    finally:
        tracemalloc.stop()


def test_the_mirrored_constants_are_the_twins():
    from stereotwin.twins import calibration, mesh, packing, voxels

    assert budget.HULL_MARGIN_VOX == inspect.signature(voxels.voxelize_hull).parameters["margin_vox"].default
    assert budget.SILHOUETTE_MARGIN_PER_RADIUS == packing.SILHOUETTE_MARGIN_PER_RADIUS
    assert budget.CALIBRATION_DELTA_MAX_NM == max(calibration.DELTA_RANGE_NM)
    assert budget.TRIANGLE_BUDGET == mesh.DEFAULT_TRIANGLE_BUDGET
    assert budget.TRIANGLES_PER_FACE == mesh._TRIANGLES_PER_FACE_AREA


def test_a_twin_allocates_what_the_estimate_says():
    from stereotwin.twins.twin import build_twin

    r, delta, d, v = 1.6, 1.0, 12.0, 0.15

    def twin(diameter_nm, voxel_size_nm):
        tw = build_twin(_ball(diameter_nm), r_sphere_nm=r, delta_nm=delta, voxel_size_nm=voxel_size_nm, seed=1,
                        stop_on_stall=True, keep_hull=True)
        return tw, tw.mesh()

    twin(6.0, 0.3)  # imports and compiled loops outside the measurement
    out = {}
    peak = _traced_peak(lambda: out.update(result=twin(d, v)))
    est = budget.twin_estimate(d, v, r_sphere_nm=r, delta_nm=delta)
    assert 0.5 <= est.peak_bytes / peak <= 2.0, (est.peak_bytes, peak, est.detail)
    pad = 2 * (int(np.ceil(delta / v)) + 1)  # the closing's grid, before its crop
    grid = np.prod([n + pad for n in out["result"][0].voxels.shape])
    assert 1.0 <= est.detail["closing_voxels"] / grid <= 1.5  # the cube of the ball's diameter


def test_the_closing_stage_allocates_its_bytes_per_voxel():
    from stereotwin.twins.closing import close_packing, packing_grid

    rng = np.random.default_rng(0)
    centres = rng.uniform(-4.0, 4.0, size=(150, 3))
    r, delta, v = 1.6, 1.5, 0.1
    close_packing(centres[:5], r, delta, voxel_size_nm=v)
    peak = _traced_peak(lambda: close_packing(centres, r, delta, voxel_size_nm=v))
    shape, _ = packing_grid(centres, r, v, margin_vox=1)
    pad = int(np.ceil(delta / v)) + 1
    grid = np.prod([n + 2 * pad for n in shape])
    assert 0.5 <= budget.CLOSING_BYTES_PER_VOXEL * grid / peak <= 2.0, (peak / grid)


def test_a_calibration_allocates_at_most_the_estimate():
    from stereotwin.twins import calibrate_packing
    from stereotwin.twins.tests.conftest import EllipsoidHullModel

    yy, xx = np.mgrid[:120, :120]
    masks = [((yy - 60) ** 2 + (xx - 60) ** 2 < 30**2, 0.1)]
    model = EllipsoidHullModel(3.0, 0.0)  # balls of 6 nm
    kw = dict(n_hulls=2, n_axes=1, seed=0, max_iterations=50)
    calibrate_packing(model, masks, voxel_size_nm=0.6, **kw)  # imports and compiled loops
    out = {}
    peak = _traced_peak(lambda: out.update(p=calibrate_packing(model, masks, voxel_size_nm=0.3, **kw)))
    est = budget.calibration_estimate(6.0, 0.3, r_sphere_nm=out["p"].r_sphere_nm, n_hulls=2, max_iterations=50)
    # the estimate pads for the top of the delta bracket; this bisection's largest delta is half of it
    assert 1.0 <= est.peak_bytes / peak <= 2.0, (est.peak_bytes, peak)


def test_estimates_scale_with_the_voxel_size_and_the_counts():
    kw = dict(r_sphere_nm=1.6, delta_nm=1.0)
    coarse, fine = budget.twin_estimate(30.0, 0.2, **kw), budget.twin_estimate(30.0, 0.1, **kw)
    assert 6.0 < fine.grid_voxels / coarse.grid_voxels < 9.0
    assert budget.twin_estimate(30.0, 0.001, **kw).peak_bytes > 1 << 40  # the request: > 1 TiB
    one, many = budget.twin_set_estimate(1, 30.0, 0.102, **kw), budget.twin_set_estimate(100, 30.0, 0.102, **kw)
    assert many.peak_bytes == one.peak_bytes and many.work_s == pytest.approx(100 * one.work_s)
    base = budget.fit_estimate(30.0, 0.102, r_sphere_nm=1.6)
    more = budget.fit_estimate(30.0, 0.102, r_sphere_nm=1.6, n_hulls=8, steps=12_000)
    assert more.peak_bytes == base.peak_bytes and more.work_s > base.work_s  # one hull closed at a time
    assert more.detail["fit_work_s"] == pytest.approx(2 * base.detail["fit_work_s"])


@pytest.mark.parametrize("bad", [{"extent_nm": float("nan")}, {"voxel_size_nm": 0.0}, {"r_sphere_nm": -1.0},
                                 {"delta_nm": float("inf")}])
def test_estimates_refuse_meaningless_inputs(bad):
    args = dict(extent_nm=30.0, voxel_size_nm=0.102, r_sphere_nm=1.6, delta_nm=1.0) | bad
    with pytest.raises(ValueError):
        budget.twin_estimate(args.pop("extent_nm"), args.pop("voxel_size_nm"), **args)


def test_subnormal_voxel_sizes_are_refused_not_overflowed():
    with pytest.raises(ValueError, match="finite count"):
        budget.twin_estimate(30.0, 5e-324, r_sphere_nm=1.6, delta_nm=1.0)
