import json
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

from stereotwin.errors import ParameterError
from stereotwin.radial import RadialSet
from stereotwin.twins.calibration import PackingParameters
from stereotwin.twins.mesh import read_glb
from stereotwin.twins.scenario import Scenario
from stereotwin.twins.twinset import draw_twins, twin_seed

from .conftest import EllipsoidHullModel

V = 0.25  # coarse voxels keep these tests fast


def _params(**kw):
    base = dict(r_sphere_nm=0.9, delta_nm=0.3, max_iterations=60)
    base.update(kw)
    return PackingParameters(**base)


def test_twins_reproducible_whatever_n_and_executor(tmp_path):
    model = EllipsoidHullModel(2.5, 0.15)
    with ThreadPoolExecutor(2) as ex:
        a = draw_twins(model, _params(), count=3, seed=42, voxel_size_nm=V, executor=ex,
                       out_dir=tmp_path / "a", triangle_budget=2000)
    b = draw_twins(model, _params(), count=2, seed=42, voxel_size_nm=V, max_workers=2,
                   out_dir=tmp_path / "b", triangle_budget=2000)  # default process pool
    for ra, rb in zip(a.records[:2], b.records):
        for key in ("seed", "volume_nm3", "surface_area_nm2", "sphericity", "area_nm2",
                    "d_min_nm", "elongation", "n_spheres", "volume_ratio_to_hull",
                    "projected_area_ratio_to_hull", "cavity_volume_nm3",
                    "packing_margin_nm"):
            assert ra[key] == rb[key], key
    assert a.records[0]["seed"] == twin_seed(42, 0) != a.records[1]["seed"]
    assert a.records[0]["volume_nm3"] != a.records[1]["volume_nm3"]
    c = draw_twins(model, _params(), count=1, seed=43, voxel_size_nm=V, executor=None,
                   max_workers=1, out_dir=tmp_path / "c", write_glb=False)
    assert c.records[0]["volume_nm3"] != a.records[0]["volume_nm3"]


def test_twinset_outputs(tmp_path):
    model = EllipsoidHullModel(2.5, 0.15)
    rng = np.random.default_rng(0)
    measured = RadialSet(ids=np.arange(20), centres_px=np.zeros((20, 2)),
                         radii_px=rng.uniform(3.0, 4.5, (20, 128)), pixel_size_nm=0.678)
    seen = []
    with ThreadPoolExecutor(2) as ex:
        ts = draw_twins(model, _params(), count=4, seed=1, voxel_size_nm=V, executor=ex,
                        measured=measured, out_dir=tmp_path, triangle_budget=3000,
                        progress=seen.append)
    assert [p["done"] for p in seen] == [1, 2, 3, 4] and seen[-1]["total"] == 4
    assert [r["index"] for r in ts.records] == [0, 1, 2, 3]
    for r in ts.records:
        for key in ("index", "seed", "volume_nm3", "surface_area_nm2",
                    "specific_surface_per_nm", "sphericity", "area_nm2", "circumference_nm",
                    "d_min_nm", "d_max_nm", "elongation"):
            assert r[key] is not None, key
        assert 0 < r["sphericity"] <= 1.0
        assert 0 < r["elongation"] <= 1.0
        assert r["specific_surface_per_nm"] == pytest.approx(
            r["surface_area_nm2"] / r["volume_nm3"])
        # closing fills gaps but the union of spheres is smaller than the hull (READING 7)
        assert r["volume_nm3"] < 1.2 * r["hull_volume_nm3"]
        mesh, meta = read_glb(tmp_path / r["glb"])
        assert meta["twin_index"] == r["index"] and meta["seed"] == r["seed"]
        assert abs(mesh.volume) == pytest.approx(r["volume_nm3"], rel=0.03)
    h = ts.histograms["projections"]
    assert set(h) == {"circumference_nm", "d_min_nm", "d_max_nm", "elongation", "area_nm2"}
    for hist in h.values():
        assert set(hist["series"]) == {"measured", "hull model", "packing model"}
        assert sum(hist["series"]["packing model"]) == 4
        assert sum(hist["series"]["measured"]) == 20
        assert len(hist["edges"]) == len(hist["series"]["measured"]) + 1
    assert set(ts.histograms["descriptors_3d"]) == {"volume_nm3", "surface_area_nm2",
                                                    "specific_surface_per_nm", "sphericity"}
    for f in ts.figures.values():
        assert f.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    data = json.loads(ts.json_path.read_text())
    assert data["count"] == 4 and len(data["records"]) == 4


def test_scenario_changes_the_packing(tmp_path):
    model = EllipsoidHullModel(2.5, 0.1)
    kw = dict(count=1, seed=5, voxel_size_nm=V, max_workers=1, write_glb=False)
    with ThreadPoolExecutor(1) as ex:
        base = draw_twins(model, _params(), out_dir=tmp_path / "a", executor=ex, **kw)
        more = draw_twins(model, _params(), out_dir=tmp_path / "b", executor=ex,
                          scenario=Scenario(name="dense", n_scale=2.0), **kw)
        smooth = draw_twins(model, _params(), out_dir=tmp_path / "c", executor=ex,
                            scenario={"name": "smooth", "delta_nm": 1.0}, **kw)
    assert more.records[0]["n_spheres"] == pytest.approx(2 * base.records[0]["n_spheres"], abs=1)
    assert more.scenario["n_scale"] == 2.0 and more.parameters["n_scale"] == 2.0
    # same hull and packing, larger closing: larger volume, smoother surface
    assert smooth.records[0]["n_spheres"] == base.records[0]["n_spheres"]
    assert smooth.records[0]["volume_nm3"] > base.records[0]["volume_nm3"]
    assert smooth.records[0]["sphericity"] > base.records[0]["sphericity"]


@pytest.mark.parametrize("bad", [
    dict(n_scale=0.0), dict(n_scale=-1), dict(r_sphere_nm=-0.5), dict(delta_nm=-0.1),
    dict(delta_nm=float("nan")), dict(r_sphere_nm="big"), dict(name=""), dict(n_scale=100.0),
])
def test_scenario_validation(bad):
    with pytest.raises(ParameterError):
        Scenario(**bad)


def test_draw_twins_rejects_bad_input(tmp_path):
    model = EllipsoidHullModel()
    with pytest.raises(ParameterError):
        draw_twins(model, _params(), count=0, seed=1, out_dir=tmp_path)
    with pytest.raises(ParameterError):  # radius below two voxels
        draw_twins(model, _params(), count=1, seed=1, voxel_size_nm=V, out_dir=tmp_path,
                   scenario=Scenario(r_sphere_nm=0.3))
    with pytest.raises(ParameterError):
        PackingParameters(r_sphere_nm=0.0, delta_nm=0.1)
    with pytest.raises(ParameterError):
        PackingParameters.from_dict({"r_sphere_nm": 1.0, "delta_nm": 0.1, "bogus": 1})
