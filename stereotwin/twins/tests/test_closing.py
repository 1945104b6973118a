import math

import numpy as np
import pytest

from stereotwin.errors import ParameterError
from stereotwin.twins.closing import (
    close_packing, close_voxels, erosion_threshold_vox, dilation_threshold_vox, rasterize_balls,
)


def balls(centres_vox, r_vox, shape):
    """Brute-force union of closed balls at voxel centres."""
    z, y, x = np.indices(shape)
    out = np.zeros(shape, bool)
    for c in centres_vox:
        out |= (z - c[0]) ** 2 + (y - c[1]) ** 2 + (x - c[2]) ** 2 <= r_vox**2
    return out


def test_rasterize_balls_exact():
    rng = np.random.default_rng(1)
    shape = (30, 26, 34)
    c = rng.uniform(3, 23, size=(12, 3))
    assert np.array_equal(rasterize_balls(c, 5.3, shape), balls(c, 5.3, shape))
    # balls cut by the grid border
    c2 = np.array([[0.5, 1.2, 33.4], [29.0, 25.5, 0.0]])
    assert np.array_equal(rasterize_balls(c2, 4.7, shape), balls(c2, 4.7, shape))


def test_delta_zero_is_identity():
    rng = np.random.default_rng(2)
    b = balls(rng.uniform(5, 20, (6, 3)), 4.0, (26, 26, 26))
    for erosion in ("paper", "adjunct"):
        assert np.array_equal(close_voxels(b, 0.0, voxel_size_nm=0.1, erosion=erosion), b)
    # also through the thresholds (delta > 0 but below one voxel: only B's own voxels)
    assert np.array_equal(close_voxels(b, 1e-9, voxel_size_nm=0.1), b)


def test_closed_volume_monotone_and_extensive():
    v = 0.1
    rng = np.random.default_rng(3)
    centres = rng.uniform(2.0, 4.0, (20, 3))
    vols = []
    b0, _ = close_packing(centres, 1.0, 0.0, voxel_size_nm=v)
    # off-tie deltas two or more voxels apart (digital balls of radius delta)
    for delta in (0.0, 0.23, 0.47, 0.71, 1.13, 1.62):
        c, origin = close_packing(centres, 1.0, delta, voxel_size_nm=v)
        assert c.shape == b0.shape
        assert not np.any(b0 & ~c)  # extensive: B in c(B)
        vols.append(int(c.sum()))
    assert all(a < b_ for a, b_ in zip(vols, vols[1:]))
    # fine steps: monotone up to lattice fluctuations (measured <= 0.2%, allow 0.5%)
    fine = [int(close_packing(centres, 1.0, d, voxel_size_nm=v)[0].sum())
            for d in np.arange(0.51, 0.9, 0.037)]
    assert all(b_ >= a * (1 - 0.005) for a, b_ in zip(fine, fine[1:]))


def test_two_touching_balls_get_a_filled_neck():
    v, r, delta = 0.05, 1.0, 0.5
    rv = r / v
    shape = (int(2 * rv + 9), int(2 * rv + 9), int(4 * rv + 9))  # odd: centres on voxels
    cz = cy = (shape[0] - 1) / 2
    mid = (shape[2] - 1) / 2  # a voxel plane: the contact point
    centres = np.array([[cz, cy, mid - rv], [cz, cy, mid + rv]])
    b = balls(centres, rv, shape)
    c = close_voxels(b, delta, voxel_size_nm=v)
    plane = int(round(mid))
    before = b[:, :, plane].sum() * v**2
    after = c[:, :, plane].sum() * v**2
    # The closing's neck at the contact plane has radius sqrt(2 r delta + delta^2) - delta
    # (distance from the cusp circle of the dilated pair); area within 10% (pixelisation
    # of a ~12-pixel radius disc).
    rho = math.sqrt(2 * r * delta + delta**2) - delta
    assert before < 0.02
    assert after == pytest.approx(math.pi * rho**2, rel=0.10)
    # and the same through the packing route (exact dilation of the balls)
    cp, origin = close_packing(centres * v, r, delta, voxel_size_nm=v)
    pl = int(round((mid * v - origin[2]) / v))
    assert cp[:, :, pl].sum() * v**2 == pytest.approx(math.pi * rho**2, rel=0.10)


def test_close_packing_matches_close_voxels():
    rng = np.random.default_rng(4)
    v, r, delta = 0.1, 0.6, 0.4
    centres_nm = rng.uniform(1.0, 2.5, (15, 3))
    cp, origin = close_packing(centres_nm, r, delta, voxel_size_nm=v)
    b = rasterize_balls((centres_nm - origin) / v, r / v, cp.shape)
    cv = close_voxels(b, delta, voxel_size_nm=v)
    # same digital closing of the same exactly rasterised B
    assert np.array_equal(cp, cv)
    assert not np.any(b & ~cp)


def test_strict_inequality_on_lattice_ties():
    # delta = 5 voxels: lattice vectors of length exactly 5 exist ((5,0,0), (3,4,0)).
    # Paper erosion keeps voxels at distance exactly delta from the outside, the adjunct not.
    assert erosion_threshold_vox(5.0, "paper") < 5.0 < erosion_threshold_vox(5.0, "adjunct")
    assert erosion_threshold_vox(5.0, "adjunct") < math.sqrt(26)
    assert dilation_threshold_vox(5.0) > 5.0
    # off a tie both readings agree
    assert erosion_threshold_vox(5.3, "paper") == erosion_threshold_vox(5.3, "adjunct")
    rng = np.random.default_rng(5)
    b = balls(rng.uniform(8, 22, (8, 3)), 4.0, (30, 30, 30))
    p = close_voxels(b, 0.5, voxel_size_nm=0.1, erosion="paper")
    a = close_voxels(b, 0.5, voxel_size_nm=0.1, erosion="adjunct")
    assert not np.any(a & ~p) and p.sum() >= a.sum()
    assert np.array_equal(close_voxels(b, 0.53, voxel_size_nm=0.1, erosion="paper"),
                          close_voxels(b, 0.53, voxel_size_nm=0.1, erosion="adjunct"))


def test_bad_delta():
    with pytest.raises(ParameterError):
        close_voxels(np.ones((3, 3, 3), bool), -1.0, voxel_size_nm=0.1)
