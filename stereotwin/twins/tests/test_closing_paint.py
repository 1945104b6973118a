"""The painted dilation and the capped distance threshold give the two-EDT closing's voxels."""

import math

import numpy as np
import pytest

from stereotwin.errors import ParameterError
from stereotwin.twins.closing import (
    _edtsq_vox, close_packing, close_voxels, dilate_voxels, dilation_threshold_sq,
    erode_voxels, far_voxels, rasterize_balls,
)
from stereotwin.twins.dilation import ball_row_bounds, digital_ball_widths, dilate_balls


def _packing(rng, n, r_nm, spread_nm):
    return rng.uniform(0, spread_nm, (n, 3)) + rng.uniform(-5, 5, 3)


@pytest.mark.parametrize("engine", ["numba", "numpy"])
@pytest.mark.parametrize("R", [0.8, 2.3, 4.6, 7.0])
def test_painted_dilation_equals_the_edt_dilation(engine, R):
    rng = np.random.default_rng(int(10 * R))
    for d in (0.0, 0.5, 1.0, 0.7 * R, R - 0.01, R, 1.5 * R):
        pad = int(math.ceil(R + d)) + 2
        c = rng.uniform(pad, pad + 10, (int(rng.integers(1, 10)), 3))
        shape = (2 * pad + 11, 2 * pad + 9, 2 * pad + 12)
        ref = dilate_voxels(rasterize_balls(c, R, shape), d, voxel_size_nm=1.0, engine="edt")
        got = dilate_balls(c, R, dilation_threshold_sq(d), shape, engine=engine)
        assert np.array_equal(got, ref), (R, d)


def test_painted_dilation_clips_balls_cut_by_the_grid():
    c = np.array([[0.3, 5.2, 17.9], [9.5, -1.0, 3.0]])
    K = dilation_threshold_sq(2.6)
    shape = (12, 11, 19)
    big = dilate_balls(c + 5, 3.4, K, tuple(s + 10 for s in shape), engine="numpy")
    want = big[5:-5, 5:-5, 5:-5]
    for engine in ("numba", "numpy"):
        assert np.array_equal(dilate_balls(c, 3.4, K, shape, engine=engine), want)


def test_ball_row_bounds_are_intervals_around_the_centre():
    lo, hi, corner = ball_row_bounds(np.array([[4.3, 5.9, 6.2]]), 2.5, 5)
    rows = hi[0] >= lo[0]
    assert rows.sum() > 0 and np.all(lo[0][rows] <= 6) and np.all(hi[0][rows] >= 6)
    w = digital_ball_widths(5)
    assert w.shape == (5, 5) and w[2, 2] == 2 and w[0, 0] < 0 and w[0, 2] == 1


@pytest.mark.parametrize("black_border", [True, False])
@pytest.mark.parametrize("invert", [False, True])
def test_capped_threshold_equals_the_full_edt(black_border, invert):
    rng = np.random.default_rng(5)
    for _ in range(15):
        shape = tuple(int(s) for s in rng.integers(1, 26, 3))
        m = rng.random(shape) < rng.uniform(0.2, 0.97)
        k = int(rng.integers(0, 70))
        fg = ~m if invert else m
        ref = fg & (_edtsq_vox(fg, outside_false=black_border) > k)
        got = far_voxels(m, k, invert=invert, black_border=black_border, engine="capped")
        assert np.array_equal(got, ref), (shape, k)
        assert np.array_equal(far_voxels(m, k, invert=invert, black_border=black_border,
                                         engine="edt"), ref)


def test_in_place_erosion():
    rng = np.random.default_rng(8)
    b = rasterize_balls(rng.uniform(6, 20, (8, 3)), 4.2, (27, 27, 27))
    ref = erode_voxels(b, 2.3, voxel_size_nm=1.0, engine="edt")
    work = b.copy()
    out = erode_voxels(work, 2.3, voxel_size_nm=1.0, in_place=True)
    assert out is work and np.array_equal(out, ref)


CASES = [  # (r_sphere_nm, delta_nm, voxel_size_nm)
    (1.0, 0.0, 0.1), (1.0, 0.05, 0.1), (1.0, 0.1, 0.1), (1.0, 0.37, 0.1), (1.0, 0.99, 0.1),
    (1.0, 1.0, 0.1), (0.6, 0.55, 0.07), (1.6, 1.0, 0.2), (1.6, 1.6, 0.15), (0.8, 1.9, 0.13),
]


@pytest.mark.parametrize("r, delta, v", CASES)
@pytest.mark.parametrize("erosion", ["paper", "adjunct"])
def test_painted_closing_equals_the_two_edt_closing(r, delta, v, erosion):
    rng = np.random.default_rng(int(1000 * (r + delta + v)))
    c = _packing(rng, 14, r, 4 * r)
    a, oa = close_packing(c, r, delta, voxel_size_nm=v, erosion=erosion, method="two_edt")
    for method in ("paint", "auto"):
        b, ob = close_packing(c, r, delta, voxel_size_nm=v, erosion=erosion, method=method)
        assert np.array_equal(oa, ob) and np.array_equal(a, b)


def test_close_voxels_engines_agree():
    rng = np.random.default_rng(4)
    b = rasterize_balls(rng.uniform(5, 18, (9, 3)), 3.3, (24, 24, 24))
    for delta in (0.0, 1.0, 1.7, 3.2):
        for erosion in ("paper", "adjunct"):
            ref = close_voxels(b, delta, voxel_size_nm=1.0, erosion=erosion, engine="edt")
            got = close_voxels(b, delta, voxel_size_nm=1.0, erosion=erosion, engine="capped")
            assert np.array_equal(got, ref)


def test_painted_closing_volume_is_monotone_in_delta_up_to_r():
    # A digital closing is no exact granulometry (digital balls of different radii are not
    # compatible), so its volume is monotone only up to lattice fluctuations. Balls of 8
    # voxels, delta swept from 0 to 1.2 r in 0.3-voxel steps off the lattice ties (at a tie
    # the paper's erosion keeps the voxels at exactly delta, a jump of several %): the
    # painted closing is extensive, has the two-EDT closing's voxels (every 4th delta),
    # falls by < 1 % from one step to the next (measured up to 0.73 %, the same volumes as
    # the two-EDT closing) and rises strictly over 2.4-voxel steps.
    v, r = 0.2, 1.6
    c = _packing(np.random.default_rng(9), 12, r, 3.5)
    b0, _ = close_packing(c, r, 0.0, voxel_size_nm=v)
    vols = []
    for i, delta in enumerate(np.arange(0.03, 1.2 * r, 0.06)):
        cl, _ = close_packing(c, r, float(delta), voxel_size_nm=v, method="paint")
        assert not np.any(b0 & ~cl)
        if i % 4 == 0:
            ref, _ = close_packing(c, r, float(delta), voxel_size_nm=v, method="two_edt")
            assert np.array_equal(cl, ref)
        vols.append(int(cl.sum()))
    assert all(b >= a * (1 - 0.01) for a, b in zip(vols, vols[1:]))
    coarse = vols[::8]
    assert len(coarse) >= 4 and all(a < b for a, b in zip(coarse, coarse[1:]))


def test_continuous_ball_painting_is_not_the_digital_dilation():
    # why the closing paints the digital dilation: the union of balls of radius r + delta
    # holds voxels that no voxel of B reaches within delta
    rng = np.random.default_rng(2)
    c = rng.uniform(12, 20, (6, 3))
    R, d = 4.3, 3.6
    digital = dilate_balls(c, R, dilation_threshold_sq(d), (32, 32, 32))
    continuous = rasterize_balls(c, R + d, (32, 32, 32))
    assert not np.any(digital & ~continuous)
    assert np.count_nonzero(continuous & ~digital) > 0


def test_bad_arguments():
    c = np.zeros((1, 3))
    with pytest.raises(ParameterError):
        close_packing(c, 1.0, 0.5, voxel_size_nm=0.1, method="three_edt")
    with pytest.raises(ParameterError):
        dilate_balls(c, 1.0, 4, (5, 5, 5), engine="cuda")
    with pytest.raises(ParameterError):
        far_voxels(np.ones((3, 3, 3), bool), 2, engine="fft")
    with pytest.raises(ParameterError):
        digital_ball_widths(-1)


def test_build_twin_paint_equals_two_edt_and_fills_in_place():
    from stereotwin.twins.twin import build_twin

    from .conftest import bumpy_radius_fn

    # delta ~ one voxel: the closed twin has enclosed cavities (10 here) to fill
    kw = dict(r_sphere_nm=0.5, delta_nm=0.13, voxel_size_nm=0.12, seed=3, max_iterations=40)
    fn = bumpy_radius_fn(2.2, 0.2)
    a = build_twin(fn, closing_method="two_edt", **kw)
    b = build_twin(fn, closing_method="paint", **kw)
    assert np.array_equal(a.voxels, b.voxels) and np.array_equal(a.origin_nm, b.origin_nm)
    assert a.descriptors == b.descriptors and a.size_fidelity == b.size_fidelity
    # in-place filling gives fill_cavities' voxels and records
    from stereotwin.twins.closing import close_packing, fill_cavities
    from stereotwin.twins.descriptors3d import describe_voxels

    closed, _ = close_packing(b.packing.centres_nm, 0.5, 0.13, voxel_size_nm=0.12)
    filled, n_fill, n_cav = fill_cavities(closed)
    assert np.array_equal(filled, b.voxels)
    assert b.size_fidelity["n_cavities"] == n_cav > 0
    kept = describe_voxels(closed, 0.12)["surface_area_nm2"] - b.descriptors["surface_area_nm2"]
    assert b.size_fidelity["cavity_surface_area_nm2"] == pytest.approx(kept)
    assert b.size_fidelity["cavity_volume_nm3"] == pytest.approx(n_fill * 0.12**3)


def test_auto_method_paints_small_deltas_and_rasterises_large_ones():
    from stereotwin.twins.closing import CAPPED_MAX_Q, _engine, paint_pays

    # the 30 nm bench twin (913 balls of 15.7 voxels, delta = 9.8 voxels, 34 M voxels)
    assert paint_pays(913, 15.7, 96, 34_000_000)
    # delta = 10 nm at 0.102 nm: 98 voxels, the painting would be ~100x the EDT
    assert not paint_pays(913, 15.7, 98**2, 120_000_000)
    assert _engine("auto", 96) == "capped"
    assert _engine("auto", (CAPPED_MAX_Q + 1) ** 2) == "edt"
    # both branches of "auto" give the two-EDT voxels (large delta on coarse voxels)
    rng = np.random.default_rng(12)
    c = _packing(rng, 10, 0.6, 2.0)
    for delta in (0.3, 3.1):
        a, _ = close_packing(c, 0.6, delta, voxel_size_nm=0.1, method="two_edt")
        b, _ = close_packing(c, 0.6, delta, voxel_size_nm=0.1)
        assert np.array_equal(a, b)
