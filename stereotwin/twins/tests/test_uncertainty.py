"""Bootstrap intervals, KS distances and the twin-set summary (stereotwin.twins.uncertainty)."""

import json
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
from scipy.special import kolmogorov
from scipy.stats import ks_2samp

from stereotwin.errors import ParameterError
from stereotwin.radial import RadialSet
from stereotwin.twins.calibration import PackingParameters
from stereotwin.twins.histograms import (
    PROJECTION_KEYS, _legend_label, comparison_histograms, histograms_3d,
)
from stereotwin.twins.twinset import draw_twins
from stereotwin.twins.uncertainty import (
    _sorted_quantiles, bootstrap_ks, bootstrap_location, ks_critical_value, ks_distance,
    percentile_interval, resampled_ks, twinset_summary,
)

from .conftest import EllipsoidHullModel


def test_mean_and_median_intervals_cover_the_truth_at_the_nominal_rate():
    # 200 samples of N(5, 2^2), n = 100: the 95 % intervals of the mean and of the median
    # must cover the true value (5 for both) in ~95 % of them. Binomial sd at 200 draws is
    # 1.5 %; the percentile bootstrap is known to under-cover slightly at n = 100.
    hits = {"mean": 0, "q50": 0}
    for rep in range(200):
        x = np.random.default_rng(10_000 + rep).normal(5.0, 2.0, size=100)
        s = bootstrap_location(x, resamples=1000, seed=rep)
        for k in hits:
            lo, hi = s[k]["ci"]
            hits[k] += lo <= 5.0 <= hi
    for k, h in hits.items():
        assert 0.89 <= h / 200 <= 0.99, (k, h)


def test_interval_width_scales_like_the_standard_error():
    # mean of N(0, 1): the 95 % interval is ~2 x 1.96 / sqrt(n) wide
    for n in (50, 800):
        x = np.random.default_rng(n).normal(size=n)
        lo, hi = bootstrap_location(x, seed=1)["mean"]["ci"]
        assert (hi - lo) == pytest.approx(2 * 1.96 * x.std() / np.sqrt(n), rel=0.15)


def test_location_point_values_and_determinism():
    x = np.random.default_rng(3).lognormal(size=57)
    a = bootstrap_location(list(x) + [None, np.nan], seed=7)
    b = bootstrap_location(x, seed=7)
    c = bootstrap_location(x, seed=8)
    assert a["n"] == 57 and a["n_dropped"] == 2 and b["n_dropped"] == 0
    assert {k: a[k] for k in ("mean", "q25", "q50", "q75")} == {k: b[k] for k in ("mean", "q25", "q50", "q75")}
    assert c["mean"]["ci"] != b["mean"]["ci"]
    assert b["mean"]["value"] == pytest.approx(x.mean())
    for k, p in (("q25", 0.25), ("q50", 0.5), ("q75", 0.75)):
        assert b[k]["value"] == pytest.approx(np.quantile(x, p))
        assert b[k]["ci"][0] <= b[k]["value"] <= b[k]["ci"][1]
    empty = bootstrap_location([None, np.inf])
    assert empty["n"] == 0 and empty["mean"]["value"] is None
    with pytest.raises(ParameterError):
        bootstrap_location(x, resamples=1)
    with pytest.raises(ParameterError):
        bootstrap_location(x, level=1.0)


def test_vectorised_quantiles_equal_numpy():
    rows = np.sort(np.random.default_rng(0).normal(size=(30, 17)), axis=1)
    probs = (0.25, 0.5, 0.75, 0.1)
    np.testing.assert_allclose(_sorted_quantiles(rows, probs), np.quantile(rows, probs, axis=1), rtol=0, atol=1e-12)
    assert percentile_interval(np.arange(1001.0)) == pytest.approx([25.0, 975.0])


def test_ks_distance_and_resampled_ks_equal_scipy():
    g = np.random.default_rng(1)
    a, b = g.normal(size=57), np.round(g.normal(0.3, 1.0, size=40), 1)  # ties in b
    d, p = ks_distance(a, list(b) + [None])
    ref = ks_2samp(a, b)
    assert (d, p) == pytest.approx((ref.statistic, ref.pvalue))
    # same draws as resampled_ks (one block: rows of a, then rows of b), by hand through scipy
    r = np.random.default_rng(5)
    xa, xb = np.sort(a), np.sort(b)
    ia, ib = r.integers(0, a.size, (6, a.size)), r.integers(0, b.size, (6, b.size))
    expected = [ks_2samp(xa[ia[k]], xb[ib[k]]).statistic for k in range(6)]
    np.testing.assert_allclose(resampled_ks(a, b, resamples=6, seed=5), expected, rtol=0, atol=1e-12)


def test_bootstrap_ks_intervals():
    g = np.random.default_rng(2)
    a, b = g.normal(size=300), g.normal(0.5, 1.0, size=250)
    basic = bootstrap_ks(a, b, seed=3)
    perc = bootstrap_ks(a, b, seed=3, interval="percentile")
    assert basic["statistic"] == perc["statistic"] == pytest.approx(ks_2samp(a, b).statistic)
    # basic = reflection of the percentile interval about D (same resamples)
    d = basic["statistic"]
    assert basic["ci"] == pytest.approx([2 * d - perc["ci"][1], 2 * d - perc["ci"][0]])
    # resampled distances sit above D: the percentile interval lies higher than the basic one
    assert perc["ci"][0] > basic["ci"][0]
    # true D of N(0,1) vs N(0.5,1) = 2 Phi(0.25) - 1 = 0.197
    assert basic["ci"][0] <= 0.197 <= basic["ci"][1]
    assert bootstrap_ks(a, b, seed=3) == basic
    same = bootstrap_ks(a, a, seed=0)
    assert same["statistic"] == 0.0 and same["ci"][0] == 0.0  # clipped at 0
    with pytest.raises(ParameterError):
        bootstrap_ks(a, b, interval="bca")


def test_ks_critical_value():
    assert ks_critical_value(300, 2000) == pytest.approx(0.084, abs=5e-4)  # issue 9's noise floor
    c = ks_critical_value(357, 300, 0.95)
    assert kolmogorov(c * np.sqrt(357 * 300 / 657)) == pytest.approx(0.05, rel=1e-9)
    assert ks_critical_value(0, 10) is None


def _fake_series(n_meas=80, n_twins=40, seed=0):
    g = np.random.default_rng(seed)
    measured = {k: g.normal(10, 1, n_meas) for k in PROJECTION_KEYS}
    hull = {k: g.normal(10.2, 1, n_twins) for k in PROJECTION_KEYS}
    packing = {k: g.normal(9.0, 1, n_twins) for k in PROJECTION_KEYS}
    packing["area_nm2"][0] = np.nan
    d3 = {"volume_nm3": g.lognormal(5, 0.3, n_twins), "sphericity": g.uniform(0.8, 0.9, n_twins)}
    return measured, hull, packing, d3


def test_twinset_summary_and_three_series_histograms():
    measured, hull, packing, d3 = _fake_series()
    kw = dict(seed=4, resamples=300)
    s = twinset_summary(d3, packing_2d=packing, hull_2d=hull, measured_2d=measured,
                        units={"volume_nm3": "nm^3", "d_min_nm": "nm"}, **kw)
    assert s["n_twins"] == 40 and s["n_measured"] == 80 and s["resamples"] == 300 and s["seed"] == 4
    assert s["descriptors_3d"]["volume_nm3"]["unit"] == "nm^3"
    v = s["descriptors_3d"]["volume_nm3"]
    assert v["mean"]["ci"][0] < v["mean"]["value"] < v["mean"]["ci"][1]
    for key in PROJECTION_KEYS:
        e = s["projections"][key]
        assert set(e["series"]) == {"measured", "hull model", "packing model"}
        assert set(e["ks"]) == {"hull model", "packing model"}
        for name, src in (("hull model", hull), ("packing model", packing)):
            ks = e["ks"][name]
            ref = ks_2samp(measured[key], src[key][np.isfinite(src[key])])
            assert ks["statistic"] == pytest.approx(ref.statistic) and ks["p_value"] == pytest.approx(ref.pvalue)
            assert 0.0 <= ks["ci"][0] <= ks["ci"][1] <= 1.0
        # a shift of one sd is found, a shift of 0.2 sd with 40 twins is within the noise
        assert e["ks"]["packing model"]["statistic"] > e["ks"]["packing model"]["critical_value"]
        assert e["ks"]["hull model"]["statistic"] < e["ks"]["hull model"]["critical_value"]
    codes = [(w["code"], w.get("descriptor")) for w in s["warnings"]]
    assert ("missing_values", "area_nm2") in codes
    assert s == twinset_summary(d3, packing_2d=packing, hull_2d=hull, measured_2d=measured,
                                units={"volume_nm3": "nm^3", "d_min_nm": "nm"}, **kw)
    # the intervals of one series do not depend on which other series are present
    alone = twinset_summary(d3, packing_2d=packing, **kw)
    assert alone["projections"]["d_min_nm"]["series"]["packing model"] == \
        s["projections"]["d_min_nm"]["series"]["packing model"]
    assert alone["descriptors_3d"] == {k: {**v, "unit": ""} for k, v in s["descriptors_3d"].items()}
    assert [w["code"] for w in alone["warnings"]].count("no_measured_particles") == 1
    small = twinset_summary({"volume_nm3": np.arange(5.0)}, packing_2d={}, seed=0, resamples=100)
    assert any(w["code"] == "few_samples_for_bootstrap" and w["n"] == 5 for w in small["warnings"])

    hists = comparison_histograms(packing=packing, hull=hull, measured=measured, summary=s)
    plain = comparison_histograms(packing=packing, hull=hull, measured=measured)
    for key, h in hists.items():
        assert set(h["series"]) == {"measured", "hull model", "packing model"}
        assert h["ks"]["packing model"] == s["projections"][key]["ks"]["packing model"]
        assert plain[key]["ks"]["hull model"]["statistic"] == pytest.approx(h["ks"]["hull model"]["statistic"])
        assert "ci" not in plain[key]["ks"]["hull model"]
    label = _legend_label(hists["d_min_nm"], "packing model")
    ks = hists["d_min_nm"]["ks"]["packing model"]
    assert f"KS {ks['statistic']:.3f} [{ks['ci'][0]:.3g}, {ks['ci'][1]:.3g}]" in label and "p=" in label
    h3 = histograms_3d({"volume_nm3": d3["volume_nm3"], "surface_area_nm2": d3["volume_nm3"],
                        "specific_surface_per_nm": d3["sphericity"], "sphericity": d3["sphericity"]}, summary=s)
    assert h3["volume_nm3"]["location"]["packing model"]["mean"] == v["mean"]
    assert "mean " in _legend_label(h3["volume_nm3"], "packing model")
    json.dumps(s, allow_nan=False)


def test_draw_twins_carries_the_summary(tmp_path):
    model = EllipsoidHullModel(2.5, 0.15)
    g = np.random.default_rng(0)
    measured = RadialSet(ids=np.arange(30), centres_px=np.zeros((30, 2)),
                         radii_px=g.uniform(3.0, 4.5, (30, 128)), pixel_size_nm=0.678)
    params = PackingParameters(r_sphere_nm=0.9, delta_nm=0.3, max_iterations=20)
    with ThreadPoolExecutor(2) as ex:
        ts = draw_twins(model, params, count=3, seed=11, voxel_size_nm=0.3, executor=ex,
                        measured=measured, out_dir=tmp_path, write_glb=False)
    s = ts.summary
    assert s["n_twins"] == 3 and s["n_measured"] == 30 and s["seed"] == 11
    vol = ts.column("volume_nm3")
    assert s["descriptors_3d"]["volume_nm3"]["mean"]["value"] == pytest.approx(vol.mean())
    assert s["descriptors_3d"]["volume_nm3"]["unit"] == "nm^3"
    for key in PROJECTION_KEYS:
        h = ts.histograms["projections"][key]
        assert h["ks"]["packing model"]["statistic"] == pytest.approx(
            ks_2samp(_measured_values(measured, key), ts.column(key)).statistic)
        assert h["ks"] == s["projections"][key]["ks"]
    assert any(w["code"] == "few_samples_for_bootstrap" for w in s["warnings"])
    for f in ts.figures.values():  # legends with KS [CI], p and mean [CI] drawn
        assert f.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    data = json.loads(ts.json_path.read_text())
    assert data["summary"]["descriptors_3d"]["sphericity"] == s["descriptors_3d"]["sphericity"]


def _measured_values(measured, key):
    from stereotwin.descriptors2d import describe_nm

    return np.asarray(describe_nm(measured.sample(128) * measured.pixel_size_nm)[key], float)
