"""Body families of the truth check: analytic volumes, radius functions, roughness."""

from __future__ import annotations

import math

import numpy as np
import pytest

from stereotwin.errors import ParameterError
from stereotwin.synthetic.bodies import fibonacci_directions, star_body_volume_nm3
from stereotwin.synthetic.families import (
    FAMILY_NAMES, ball_union_radius_fn, hull_of, polyhedron_radius_fn, polyhedron_volume_nm3,
    rough_body_table, roughen, sample_hulls, superellipsoid_radius_fn,
    superellipsoid_volume_nm3, truncated_octahedron_planes, voxel_radius_fn,
)
from stereotwin.twins.voxels import voxelize_hull


def test_superellipsoid_volume_formula():
    # e1 = e2 = 1: the ellipsoid; e1 = e2 -> 0: the box 8abc; e1 = e2 = 2: the octahedron 4/3 abc
    assert superellipsoid_volume_nm3((3, 4, 5), 1, 1) == pytest.approx(4 / 3 * math.pi * 60, rel=1e-12)
    assert superellipsoid_volume_nm3((3, 4, 5), 2, 2) == pytest.approx(4 / 3 * 60, rel=1e-12)
    assert superellipsoid_volume_nm3((3, 4, 5), 1e-4, 1e-4) == pytest.approx(8 * 60, rel=1e-3)


@pytest.mark.parametrize("e1,e2", [(0.4, 0.8), (1.0, 1.0), (1.5, 0.5)])
def test_superellipsoid_radius_fn(e1, e2):
    ax = np.array([9.0, 7.0, 5.5])
    fn = superellipsoid_radius_fn(ax, e1, e2)
    d = fibonacci_directions(500)
    p = fn(d)[:, None] * d / ax
    f = (np.abs(p[:, 0]) ** (2 / e2) + np.abs(p[:, 1]) ** (2 / e2)) ** (e2 / e1) + np.abs(p[:, 2]) ** (2 / e1)
    np.testing.assert_allclose(f, 1.0, rtol=1e-9)  # on the surface
    # the exact volume against quadrature and voxels of the radius function
    assert star_body_volume_nm3(fn, n_theta=256, n_phi=512) == pytest.approx(fn.volume_nm3, rel=3e-3)
    vox, _ = voxelize_hull(fn, voxel_size_nm=0.15)
    assert vox.sum() * 0.15**3 == pytest.approx(fn.volume_nm3, rel=5e-3)


def test_truncated_octahedron_volume():
    a = 1.7  # edge
    n, h = truncated_octahedron_planes(math.sqrt(2) * a)
    assert polyhedron_volume_nm3(n, h) == pytest.approx(8 * math.sqrt(2) * a**3, rel=1e-10)
    fn = polyhedron_radius_fn(n, h * 5)
    assert fn.volume_nm3 == pytest.approx(8 * math.sqrt(2) * (5 * a) ** 3, rel=1e-10)
    # square-face centre and hexagon-face centre distances
    assert fn(np.array([0.0, 0.0, 1.0])) == pytest.approx(5 * math.sqrt(2) * a)
    assert fn(np.array([1.0, 1.0, 1.0]) / math.sqrt(3)) == pytest.approx(5 * math.sqrt(6) / 2 * a)
    vox, _ = voxelize_hull(fn, voxel_size_nm=0.1)
    assert vox.sum() * 0.1**3 == pytest.approx(fn.volume_nm3, rel=5e-3)


def test_cube_by_planes():
    fn = polyhedron_radius_fn(np.concatenate([np.eye(3), -np.eye(3)]), np.full(6, 2.0))
    assert fn.volume_nm3 == pytest.approx(64.0)
    assert fn(np.array([1.0, 1.0, 1.0]) / math.sqrt(3)) == pytest.approx(2 * math.sqrt(3))
    with pytest.raises(ParameterError):
        polyhedron_radius_fn(np.eye(3), np.array([1.0, -1.0, 1.0]))


def test_ball_on_sphere_union_volume():
    # sphere R plus a ball rho centred on its surface: union = both minus the lens
    R, rho = 10.0, 4.0
    fn = ball_union_radius_fn((R, R, R), [[0.0, 0.0, R]], [rho])
    d = R
    lens = math.pi * (R + rho - d) ** 2 * (d * d + 2 * d * rho - 3 * rho**2 + 2 * d * R + 6 * rho * R
                                            - 3 * R * R) / (12 * d)
    exact = 4 / 3 * math.pi * (R**3 + rho**3) - lens
    assert fn.volume_nm3 == pytest.approx(exact, rel=2e-3)
    assert fn(np.array([0.0, 0.0, 1.0])) == pytest.approx(R + rho)
    assert fn(np.array([1.0, 0.0, 0.0])) == pytest.approx(R)


@pytest.mark.parametrize("family", FAMILY_NAMES)
def test_sample_hulls_sizes_and_seeds(family):
    fns = sample_hulls(family, 40, seed=3)
    d_eq = np.array([(6 * f.volume_nm3 / math.pi) ** (1 / 3) for f in fns])
    # lognormal median 25 nm, log-sd 0.2: the sample median within 4 standard errors
    assert abs(np.log(np.median(d_eq) / 25.0)) < 4 * 0.2 * 1.25 / math.sqrt(40)
    assert all(f.family == family for f in fns)
    d = fibonacci_directions(64)
    np.testing.assert_array_equal(hull_of(family, 3, 7)(d), fns[7](d))  # by index, any n
    assert not np.array_equal(hull_of(family, 4, 7)(d), fns[7](d))
    with pytest.raises(ParameterError):
        sample_hulls("sphharm", 1)


def test_roughen_is_a_closed_ball_union_inside_its_hull():
    fn = superellipsoid_radius_fn((7.0, 6.0, 5.0), 0.8, 0.8)
    v = 0.2
    body = roughen(fn, r_sphere_nm=1.2, delta_nm=0.6, voxel_size_nm=v, seed=1)
    vol = body.volume_nm3
    # inside the hull (up to the half-voxel jitter of the centres), not far below it
    assert 0.75 * fn.volume_nm3 < vol < 1.0 * fn.volume_nm3
    assert body.n_balls > 50
    # the closing only adds material: delta = 0 gives less volume, same seed
    bare = roughen(fn, r_sphere_nm=1.2, delta_nm=0.0, voxel_size_nm=v, seed=1)
    assert bare.volume_nm3 < vol
    # the voxel radius function reproduces the body (star-shaped by construction)
    rfn = voxel_radius_fn(body.voxels, body.origin_nm, v)
    assert star_body_volume_nm3(rfn, n_theta=96, n_phi=192) == pytest.approx(vol, rel=0.02)


def test_voxel_radius_fn_of_a_ball():
    v = 0.25
    g = (np.arange(-40, 41) * v)
    z, y, x = np.meshgrid(g, g, g, indexing="ij")
    ball = z**2 + y**2 + x**2 <= 7.0**2
    fn = voxel_radius_fn(ball, np.array([g[0]] * 3), v)
    r = fn(fibonacci_directions(300))
    assert np.all(np.abs(r - 7.0) < 0.75 * v)


def test_rough_body_table_matches_its_voxels():
    body = rough_body_table("faceted", 5, 0, voxel_size_nm=0.4)
    assert body.table.volume_nm3() == pytest.approx(body.volume_nm3, rel=0.01)
    assert body(np.array([[0.0, 0.0, 1.0]])).shape == (1,)
