"""The optimised code paths give the same results as the plain ones they replaced."""

import math

import numpy as np
import pytest

from stereotwin.twins.closing import (
    dilation_threshold_sq, dilation_threshold_vox, erosion_threshold_sq, erosion_threshold_vox,
)
from stereotwin.twins.descriptors3d import _byte_histogram
from stereotwin.twins.mesh import block_counts
from stereotwin.twins.packing import pack_spheres
from stereotwin.twins.voxels import as_radius_table, voxelize_hull

from .conftest import bumpy_radius_fn

V = 0.2


@pytest.mark.parametrize("r, n", [(0.7, None), (0.5, 40)])
def test_fast_jacobi_is_bit_identical_to_the_plain_loop(r, n):
    # same floating-point operations in the same order -> identical trajectories
    vox, origin = voxelize_hull(bumpy_radius_fn(3.5, 0.15), voxel_size_nm=V)
    kw = dict(voxel_size_nm=V, r_sphere_nm=r, n_spheres=n, origin_nm=origin, seed=5,
              max_iterations=150)
    a = pack_spheres(vox, update="jacobi", backend="numpy", **kw)  # the vectorised loop, not numba
    b = pack_spheres(vox, update="jacobi_plain", **kw)
    assert np.array_equal(a.centres_nm, b.centres_nm)
    assert np.array_equal(a.moved, b.moved) and np.array_equal(a.overlap_nm, b.overlap_nm)
    assert a.guard_rejections == b.guard_rejections and a.stopped == b.stopped


def test_fast_jacobi_guard_path_matches():
    # a slab riddled with empty voxels: moves land in holes, the guard rejects them
    vox = np.zeros((12, 30, 30), bool)
    vox[2:10, 2:28, 2:28] = True
    vox &= np.random.default_rng(0).random(vox.shape) > 0.15
    kw = dict(voxel_size_nm=V, r_sphere_nm=0.5, n_spheres=30, seed=1, max_iterations=60)
    a = pack_spheres(vox, update="jacobi", backend="numpy", **kw)  # the vectorised loop, not numba
    b = pack_spheres(vox, update="jacobi_plain", **kw)
    assert a.guard_rejections > 0  # the path under test is exercised
    assert np.array_equal(a.centres_nm, b.centres_nm)
    assert a.guard_rejections == b.guard_rejections


def test_squared_thresholds_equal_the_distance_thresholds():
    # on the lattice EDT^2 is an integer k; the squared test must agree with the
    # float threshold test for every k near delta^2 (exact integer logic, no tolerance)
    for delta in np.concatenate([np.linspace(0.0, 12.0, 601), np.sqrt(np.arange(0, 150))]):
        ks = np.arange(0, int(delta * delta) + 4)
        d = np.sqrt(ks)
        kd = dilation_threshold_sq(delta)
        assert np.array_equal(ks <= kd, d <= dilation_threshold_vox(delta))
        for er in ("paper", "adjunct"):
            t = erosion_threshold_vox(delta, er)
            ke = erosion_threshold_sq(delta, er)
            assert (ke < 0) == (t < 0)
            if t >= 0:
                assert np.array_equal(ks > ke, d > t)


@pytest.mark.parametrize("s", [2, 3, 7])
def test_block_counts_equal_the_reshaped_sum(s):
    rng = np.random.default_rng(s)
    x = rng.random((23, 17, 30)) < 0.4
    shape = [-(-n // s) * s for n in x.shape]
    p = np.zeros(shape, np.uint16)
    p[: x.shape[0], : x.shape[1], : x.shape[2]] = x
    ref = p.reshape(shape[0] // s, s, shape[1] // s, s, shape[2] // s, s).sum(axis=(1, 3, 5))
    assert np.array_equal(block_counts(x, s), ref)


@pytest.mark.parametrize("n", [0, 1, 2, 1001])
def test_byte_histogram_equals_bincount(n):
    c = np.random.default_rng(n).integers(0, 256, n).astype(np.uint8)
    assert np.array_equal(_byte_histogram(c), np.bincount(c, minlength=256))


@pytest.mark.parametrize("block", [2, 8])
def test_hierarchical_voxelisation_equals_per_voxel(block):
    table = as_radius_table(bumpy_radius_fn(2.5, 0.2))
    fast, o1 = voxelize_hull(table, voxel_size_nm=0.12, block=block)
    slow, o2 = voxelize_hull(table, voxel_size_nm=0.12, block=1)
    assert np.array_equal(o1, o2) and np.array_equal(fast, slow)
    assert math.isclose(fast.sum() * 0.12**3, table.volume_nm3(), rel_tol=0.03)
