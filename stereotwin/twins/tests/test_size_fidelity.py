"""Twins keep their hull's size (issue 9, item 4): packing domain, cavities, records."""

from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
from scipy import ndimage

from stereotwin.errors import ParameterError
from stereotwin.twins.calibration import PackingParameters
from stereotwin.twins.closing import close_packing, fill_cavities
from stereotwin.twins.packing import domain_margin_nm, pack_spheres, sphere_count
from stereotwin.twins.twin import build_twin
from stereotwin.twins.twinset import draw_twins
from stereotwin.twins.voxels import RadiusTable, offset_radius_table, voxelize_hull

from .conftest import EllipsoidHullModel, ellipsoid_radius_fn

V = 0.2  # nm
AXES = (8.0, 7.0, 6.0)  # semi-axes (nm): a 14-16 nm particle, inside the measured range


@pytest.fixture(scope="module")
def twins():
    fn = ellipsoid_radius_fn(*AXES)
    kw = dict(r_sphere_nm=1.6, delta_nm=1.0, voxel_size_nm=V, seed=3, stop_on_stall=True)
    return {rule: build_twin(fn, count_rule=rule, **kw) for rule in ("silhouette", "paper")}


def test_twin_volume_and_projections_against_the_hull(twins):
    v_analytic = 4.0 / 3.0 * np.pi * np.prod(AXES)
    sil, paper = twins["silhouette"], twins["paper"]
    for t in (sil, paper):
        f = t.size_fidelity
        assert f["hull_volume_nm3"] == pytest.approx(v_analytic, rel=0.01)
        assert f["volume_ratio"] == pytest.approx(t.descriptors["volume_nm3"] / v_analytic,
                                                  rel=0.01)
    # the paper's rule leaves the twin inside its hull: silhouettes ~10 % small
    assert paper.size_fidelity["margin_nm"] == 0.0
    assert paper.size_fidelity["projected_area_ratio"] < 0.94
    assert paper.size_fidelity["volume_ratio"] < 0.85
    # the default grows the packing domain so that the silhouettes match the hull's
    assert 0.3 < sil.size_fidelity["margin_nm"] < 0.8
    assert sil.size_fidelity["projected_area_ratio"] == pytest.approx(1.0, abs=0.05)
    # the volume follows (a rough surface layer: silhouettes see its peaks, V its mean)
    assert 0.85 < sil.size_fidelity["volume_ratio"] < 1.03
    assert sil.packing.n_spheres > paper.packing.n_spheres


def test_paper_preset_reproduces_the_old_count_and_voxels():
    fn = ellipsoid_radius_fn(5.0, 4.5, 4.0)
    r = 1.2
    t = build_twin(fn, r_sphere_nm=r, delta_nm=0.6, voxel_size_nm=V, seed=5,
                   max_iterations=200, count_rule="paper", fill_cavities=False)
    hull, origin = voxelize_hull(fn, voxel_size_nm=V)
    vol = hull.sum() * V**3
    assert t.packing.n_spheres == sphere_count(vol, r) == int(round(3 * vol / (4 * np.pi * r**3)))
    # the old chain (pack into the hull, close): the same voxels
    p = pack_spheres(hull, voxel_size_nm=V, r_sphere_nm=r, origin_nm=origin, seed=5,
                     max_iterations=200)
    closed, corigin = close_packing(p.centres_nm, r, 0.6, voxel_size_nm=V)
    assert np.array_equal(closed, t.voxels) and np.allclose(corigin, t.origin_nm)
    assert t.size_fidelity["cavities_filled"] is False and t.size_fidelity["n_cavities"] == 0


def test_margin_rule_and_offset_table():
    assert domain_margin_nm(1.6, 1000.0, "paper") == 0.0
    assert domain_margin_nm(1.6, 1000.0) == pytest.approx(0.4)  # 0.25 r
    assert domain_margin_nm(4.0, 4 / 3 * np.pi * 2.0**3) == pytest.approx(1.0)  # R / 2 cap
    with pytest.raises(ParameterError):
        domain_margin_nm(1.6, 1000.0, "bogus")
    # a ball grows by exactly the margin; an ellipsoid along its normals (first order)
    ball = RadiusTable.from_function(lambda d: np.full(d.shape[:-1], 5.0))
    assert np.allclose(offset_radius_table(ball, 0.4).values_nm, 5.4)
    tab = RadiusTable.from_function(ellipsoid_radius_fn(6.0, 5.0, 4.0))
    grown, _ = voxelize_hull(offset_radius_table(tab, 0.5), voxel_size_nm=V)
    a, b, c = 6.5, 5.5, 4.5  # the offset ellipsoid is not an ellipsoid: compare volumes
    # Steiner: V(P + m) = V + m A + m^2 M + 4/3 pi m^3, within the A-term's 3 %
    hull, _ = voxelize_hull(tab, voxel_size_nm=V)
    v0 = hull.sum() * V**3
    area = 4 * np.pi * ((6 * 5) ** 1.6 + (6 * 4) ** 1.6 + (5 * 4) ** 1.6) ** (1 / 1.6) / 3 ** (1 / 1.6)
    growth = grown.sum() * V**3 - v0
    assert growth == pytest.approx(0.5 * area + 0.25 * 4 * np.pi * 5.0 + 4 / 3 * np.pi * 0.125,
                                   rel=0.03)
    # and it holds the ellipsoid with semi-axes + m (which has the smaller m A term)
    assert grown.sum() * V**3 > 4 / 3 * np.pi * a * b * c


def test_fill_cavities_equals_scipy_and_fills_an_inner_void():
    rng = np.random.default_rng(0)
    for i in range(20):
        x = rng.random(rng.integers(4, 24, 3)) < rng.uniform(0.3, 0.8)
        filled, k, _ = fill_cavities(x)
        ref = ndimage.binary_fill_holes(x)
        assert np.array_equal(filled, ref) and k == ref.sum() - x.sum()
    # a closed shell of balls on a sphere encloses a void
    n = 400
    g = np.pi * (3.0 - np.sqrt(5.0))
    z = 1 - 2 * (np.arange(n) + 0.5) / n
    ph = g * np.arange(n)
    u = np.stack([z, np.sqrt(1 - z * z) * np.sin(ph), np.sqrt(1 - z * z) * np.cos(ph)], 1)
    centres = 5.0 * u
    shell, _ = close_packing(centres, 0.8, 0.3, voxel_size_nm=V)
    filled, k, n_cav = fill_cavities(shell)
    assert n_cav == 1 and k > 0
    # the void is the inner ball of radius ~ 5 - 0.8 (plus the gaps the closing filled)
    assert k * V**3 == pytest.approx(4 / 3 * np.pi * 4.2**3, rel=0.06)
    assert ndimage.binary_fill_holes(shell).sum() == filled.sum()


def test_cavities_filled_by_default_and_kept_with_the_option():
    fn = ellipsoid_radius_fn(6.0, 5.5, 5.0)
    kw = dict(r_sphere_nm=1.0, delta_nm=0.0, voxel_size_nm=V, seed=2, max_iterations=300,
              stop_on_stall=True)
    filled = build_twin(fn, **kw)
    kept = build_twin(fn, fill_cavities=False, **kw)
    f = filled.size_fidelity
    assert f["cavities_filled"] and f["n_cavities"] > 0 and f["cavity_volume_nm3"] > 0
    assert kept.size_fidelity["n_cavities"] == 0 and kept.size_fidelity["cavity_volume_nm3"] == 0
    assert np.array_equal(filled.voxels, ndimage.binary_fill_holes(kept.voxels))
    dv = filled.descriptors["volume_nm3"] - kept.descriptors["volume_nm3"]
    assert dv == pytest.approx(f["cavity_volume_nm3"])
    da = kept.descriptors["surface_area_nm2"] - filled.descriptors["surface_area_nm2"]
    assert da == pytest.approx(f["cavity_surface_area_nm2"]) and da > 0


def test_draw_twins_records_size_fidelity(tmp_path):
    # (seed determinism with these keys: test_twinset.test_twins_reproducible_whatever_n...;
    # paper against silhouette: test_twin_volume_and_projections_against_the_hull)
    model = EllipsoidHullModel(3.0, 0.1)
    params = PackingParameters(r_sphere_nm=0.9, delta_nm=0.3, max_iterations=60)
    assert params.count_rule == "silhouette"
    with ThreadPoolExecutor(2) as ex:
        a = draw_twins(model, params, executor=ex, out_dir=tmp_path / "a", count=2, seed=9,
                       voxel_size_nm=0.25, write_glb=False)
    for ra in a.records:
        assert ra["count_rule"] == "silhouette"
        assert ra["packing_margin_nm"] == pytest.approx(0.25 * 0.9)
        assert ra["cavities_filled"] is True and ra["cavity_volume_nm3"] >= 0
        assert ra["volume_ratio_to_hull"] == pytest.approx(
            ra["volume_nm3"] / ra["hull_volume_nm3"])
        assert 0.9 < ra["projected_area_ratio_to_hull"] < 1.15
        # the random LR view of the same twin and hull agrees within pixel noise
        assert ra["area_nm2"] / ra["hull_area_nm2"] == pytest.approx(
            ra["projected_area_ratio_to_hull"], abs=0.12)
    assert a.parameters["count_rule"] == "silhouette"
    with pytest.raises(ParameterError):
        draw_twins(model, PackingParameters(r_sphere_nm=0.9, delta_nm=0.3,
                                            count_rule="bogus"),
                   count=1, seed=1, voxel_size_nm=0.25, out_dir=tmp_path / "x")
