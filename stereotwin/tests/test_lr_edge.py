"""The thickness edge of segment_lowres (edge='thickness', the default): areas against the
generator's true silhouettes, the Otsu preset, the uncertainty, the per-particle reference."""

from __future__ import annotations

import inspect
import json
import math

import numpy as np
import pytest
from scipy import ndimage as ndi

from stereotwin.errors import ParameterError
from stereotwin.segmentation import segment_lowres

PX_LR = 0.678


@pytest.fixture(scope="module")
def scenes():
    """Two small generator scenes (768^2 px, 40 particles) at the ends of the dose range."""
    from stereotwin.synthetic import render_lowres_scene

    return {dose: render_lowres_scene(shape=(768, 768), n_particles=40, seed=5 + int(dose),
                                      dose_e_per_px=dose)
            for dose in (300.0, 3000.0)}


def _area_ratios(scene, seg):
    """Area of each accepted segment over its isolated true particle's silhouette area.

    A segment is matched to the true particle it overlaps most, when that particle is
    isolated and overlaps this segment most (IoU >= 0.5). Returns (ratios, precision, recall).
    """
    truth = {p.id: p for p in scene.particles}
    by_seg, best_seg = {}, {}
    for p in scene.particles:
        r0, c0, r1, c1 = p.bbox
        lab = seg.labels[r0:r1, c0:c1][p.silhouette]
        lab = lab[lab > 0]
        if not lab.size:
            continue
        ids, cnt = np.unique(lab, return_counts=True)
        best_seg[p.id] = int(ids[np.argmax(cnt)])
        for i, c in zip(ids.tolist(), cnt.tolist()):
            if c > by_seg.get(i, (0, 0))[1]:
                by_seg[i] = (p.id, c)
    ratios = []
    for sid in seg.accepted_ids:
        if sid not in by_seg:
            continue
        tid, c = by_seg[sid]
        a_seg, a_true = seg.record(sid).area_px, truth[tid].area_px
        iou = c / (a_seg + a_true - c)
        if truth[tid].kind == "isolated" and best_seg.get(tid) == sid and iou >= 0.5:
            ratios.append(a_seg / a_true)
    ratios = np.array(ratios)
    return ratios, ratios.size / max(len(seg.accepted_ids), 1), ratios.size / len(scene.isolated_ids)


@pytest.mark.parametrize("dose", [300.0, 3000.0])
def test_thickness_edge_matches_true_silhouette_areas(scenes, dose):
    sc = scenes[dose]
    seg = segment_lowres(sc.image, sc.pixel_size_nm)           # the default edge
    otsu = segment_lowres(sc.image, sc.pixel_size_nm, edge="otsu")
    assert seg.parameters["edge"] == "thickness"
    ratio, precision, recall = _area_ratios(sc, seg)
    ratio_o, precision_o, recall_o = _area_ratios(sc, otsu)
    assert ratio.size >= 20
    # measured here: median 1.003 [10-90 %: 0.990, 1.033] at 300 e/px, 1.007 [0.999, 1.019]
    # at 3000 e/px; on 2048^2 scenes (docs/segmentation.md) medians 0.98-1.03 over doses
    # 300-3000, blur 0.3-1 nm, film textures, convex and bumpy bodies. Otsu: 0.83-0.84 here.
    assert 0.97 <= np.median(ratio) <= 1.03, np.median(ratio)
    assert np.percentile(ratio, 10) > 0.95 and np.percentile(ratio, 90) < 1.06
    assert np.median(ratio_o) < 0.9
    # the accept / reject decisions are Otsu's (grown masks only match the truth better)
    assert [p.auto_reason for p in seg.particles] == [p.auto_reason for p in otsu.particles]
    assert precision >= precision_o and recall >= recall_o
    assert precision >= 0.97 and recall >= 0.85   # measured 1.0 / 0.9-1.0 here


def test_otsu_preset_is_the_old_segmentation(scenes):
    """edge='otsu' is the paper's global Otsu on the smoothed image, nothing grown."""
    from skimage.filters import threshold_otsu
    from skimage.measure import label

    sc = scenes[3000.0]
    seg = segment_lowres(sc.image, sc.pixel_size_nm, edge="otsu")
    sm = ndi.gaussian_filter(np.asarray(sc.image, np.float32), 1.0, mode="nearest")
    fg = ndi.binary_fill_holes(sm < threshold_otsu(sm, nbins=256), structure=np.ones((3, 3)))
    np.testing.assert_array_equal(seg.labels, label(fg, connectivity=2))
    assert seg.threshold == pytest.approx(threshold_otsu(sm, nbins=256))
    assert all(p.edge_offset_px == 0.0 and math.isnan(p.edge_uncertainty_px) for p in seg.particles)
    # the thickness edge keeps every threshold component, its id and its decision, and only
    # adds pixels around it
    thick = segment_lowres(sc.image, sc.pixel_size_nm)
    assert len(thick.particles) == len(seg.particles)
    assert (thick.labels[seg.labels > 0] == seg.labels[seg.labels > 0]).all()
    assert [p.flags for p in thick.particles] == [p.flags for p in seg.particles]
    added = (thick.labels > 0) & (seg.labels == 0)
    assert added.sum() > 0.15 * (seg.labels > 0).sum()


def test_grown_particles_stay_apart_and_consistent(scenes):
    sc = scenes[300.0]
    seg = segment_lowres(sc.image, sc.pixel_size_nm)
    lab = seg.labels
    # no two particles 8-adjacent: each stays its own 8-connected component
    for dy, dx in ((0, 1), (1, 0), (1, 1), (1, -1)):
        a = lab[max(dy, 0):, max(dx, 0):lab.shape[1] + min(dx, 0)]
        b = lab[:lab.shape[0] - dy, max(-dx, 0):lab.shape[1] - max(dx, 0)]
        assert not ((a > 0) & (b > 0) & (a != b)).any()
    n_comp = ndi.label(lab > 0, structure=np.ones((3, 3)))[1]
    assert n_comp == len(seg.particles)
    # the records describe the grown masks
    areas = np.bincount(lab.ravel(), minlength=len(seg.particles) + 1)
    for p in seg.particles:
        assert p.area_px == areas[p.id]
        r, c = np.nonzero(lab == p.id)
        assert p.bbox == (r.min(), c.min(), r.max() + 1, c.max() + 1)
        assert p.centroid_px == pytest.approx((r.mean(), c.mean()), abs=1e-9)
        assert p.mean_intensity == pytest.approx(float(sc.image[lab == p.id].astype(np.float64).mean()),
                                                 rel=1e-9)
        assert p.area_nm2 == pytest.approx(p.area_px * sc.pixel_size_nm ** 2)


def test_edge_uncertainty_recorded(scenes):
    sc = scenes[300.0]
    seg = segment_lowres(sc.image, sc.pixel_size_nm)
    acc = [seg.record(i) for i in seg.accepted_ids]
    off = np.array([p.edge_offset_px for p in acc])
    unc = np.array([p.edge_uncertainty_px for p in acc])
    assert np.isfinite(off).all() and np.isfinite(unc).all()
    # Otsu sits ~1.5-2.5 px inside at these settings; the fit's standard error is a fraction
    # of a pixel (measured 0.1-0.3 px at 300 e/px)
    assert 0.8 < np.median(off) < 3.5
    assert (unc > 0).all() and np.median(unc) < 0.5
    rec = seg.to_records()[acc[0].id - 1]
    assert rec["edge_offset_px"] == pytest.approx(acc[0].edge_offset_px)
    assert rec["edge_uncertainty_px"] == pytest.approx(acc[0].edge_uncertainty_px)
    prm = seg.parameters
    assert prm["edge_fitted"] + prm["edge_fallback"] == len(seg.particles)
    assert 0.8 < prm["edge_offset_median_px"] < 3.5
    assert 0 < prm["edge_uncertainty_median_px"] < 0.5
    json.dumps(seg.to_records())
    json.dumps(seg.parameters)
    # a fallback is never silent: a warning names the particles
    for w in prm.get("warnings", []):
        if w["code"] == "edge_fit_fallback":
            assert w["n_particles"] == prm["edge_fallback"] > 0


def _crop(arr, r0, c0, r1, c1, fill):
    h, w = arr.shape
    out = np.full((r1 - r0, c1 - c0), fill, dtype=arr.dtype)
    a, b, c, d = max(r0, 0), min(r1, h), max(c0, 0), min(c1, w)
    out[a - r0:b - r0, c - c0:d - c0] = arr[a:b, c:d]
    return out


def test_vectorised_edge_fit_matches_per_particle_reference(scenes):
    """_thickness_edges (all particles at once) against _edge_fit_one (one crop each)."""
    from stereotwin.segmentation import _classify, _edge, _pipeline

    sc = scenes[300.0]
    img = np.ascontiguousarray(sc.image[:400, :500])   # particles cut by the border too
    kw = {n: p.default for n, p in inspect.signature(segment_lowres).parameters.items()
          if p.kind is p.KEYWORD_ONLY}
    prep = _pipeline._prepare(img, PX_LR, **kw)
    es = prep["edge_stage"]
    labels = prep["labels"]
    band, mo = es["band_px"], es["max_offset_px"]
    res = _edge._thickness_edges(labels, es["raw"], es["bg_map"], es["model"], band_px=band,
                                 max_offset_px=mo)
    M = _edge._margin_px(mo)
    valid_img = np.ones(labels.shape, dtype=bool)
    n_fit = 0
    for k, pid in enumerate(res["pids"].tolist()):
        r, c = np.nonzero(labels == pid)
        box = (r.min() - M, c.min() - M, r.max() + 1 + M, c.max() + 1 + M)
        lab = _crop(labels, *box, 0)
        got = _edge._edge_fit_one(lab == pid, (lab > 0) & (lab != pid), _crop(valid_img, *box, False),
                                  _crop(es["raw"], *box, 1.0), _crop(es["bg_map"], *box, 1.0),
                                  es["model"], band, mo, res["pooled_ring"])
        off, se, slope, cnt = got
        assert cnt == res["n_fit"][k], pid
        if math.isnan(off):
            assert math.isnan(res["offset_px"][k]), pid
            continue
        n_fit += 1
        assert res["offset_px"][k] == pytest.approx(off, rel=1e-9, abs=1e-9), pid
        assert res["se_px"][k] == pytest.approx(se, rel=1e-9), pid
        assert res["slope"][k] == pytest.approx(slope, rel=1e-9), pid
    assert n_fit >= 5
    # and the pipeline grows by those offsets
    seg = _pipeline._finish(prep, _classify._measure(**prep["measure"]))
    corr = _edge._noise_correlation_area(es["raw"], es["bg_map"], labels)
    used, unc, fb = _edge._choose_offsets(res["offset_px"], res["se_px"] * math.sqrt(corr),
                                          res["slope"], mo)
    assert [p.edge_offset_px for p in seg.particles] == pytest.approx(list(used))
    assert [p.edge_uncertainty_px for p in seg.particles] == pytest.approx(list(unc))
    assert seg.parameters["edge_noise_correlation_px"] == pytest.approx(corr)


def test_edge_on_a_disc_of_known_radius():
    """A sphere's projection, Beer-Lambert, blur 0.7 px, 3000 e/px: the edge within 0.3 px."""
    R = 24.0
    yy, xx = np.mgrid[:120, :120].astype(float)
    d2 = (yy - 60.3) ** 2 + (xx - 59.6) ** 2
    t = 2.0 * np.sqrt(np.clip(R * R - d2, 0, None))
    img = np.random.default_rng(3).poisson(3000 * ndi.gaussian_filter(np.exp(-t / 70.0), 0.7))
    seg = segment_lowres(img.astype(np.float32), PX_LR)
    otsu = segment_lowres(img.astype(np.float32), PX_LR, edge="otsu")
    (p,) = seg.particles
    (q,) = otsu.particles
    true_area = float((d2 <= R * R).sum())
    # equivalent-radius error of the grown mask (Otsu measured ~-1.6 px here)
    err = math.sqrt(p.area_px / math.pi) - math.sqrt(true_area / math.pi)
    err_o = math.sqrt(q.area_px / math.pi) - math.sqrt(true_area / math.pi)
    assert abs(err) < 0.25, err   # measured -0.01 px
    assert err_o < -1.0
    assert abs(p.edge_offset_px - (err - err_o)) < 0.5


@pytest.mark.parametrize("kwargs", [dict(edge_band_px=(1.0, 2.0)), dict(edge_band_px=3.0),
                                    dict(edge_band_px=(0.0, float("nan"))),
                                    dict(edge_max_offset_px=0.0), dict(edge="thick")])
def test_bad_edge_parameters_raise(kwargs):
    img = np.random.default_rng(0).random((40, 40)).astype(np.float32)
    with pytest.raises(ParameterError):
        segment_lowres(img, PX_LR, **kwargs)
