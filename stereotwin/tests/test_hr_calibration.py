"""HR calibration on what a user runs: the main particle is always used, the outline is found
on phase-contrast images, and a calibration the model cannot reach is flagged (issue 9)."""

import numpy as np
import pytest

from stereotwin.segmentation import segment_highres
from stereotwin.twins.calibration import PackingParameters, calibrate_packing
from stereotwin.twins.tests.conftest import EllipsoidHullModel

V = 0.102  # the paper's HR pixel size, nm


def _dark_particle_image(mask, seed=0, contrast=0.3, dose=2000.0):
    """Bright-field-like image: the particle is darker by ``contrast`` inside ``mask``,
    blurred by 1.5 px, with Poisson noise at ``dose`` electrons per pixel."""
    from scipy import ndimage as ndi

    rng = np.random.default_rng(seed)
    t = ndi.gaussian_filter(mask.astype(float), 1.5)
    return rng.poisson(dose * (1.0 - contrast * t)).astype(np.float32)


def _shapes():
    yy, xx = np.mgrid[:260, :260]
    # a crescent: a ray from its centroid leaves it and comes back (not star-shaped)
    crescent = (np.hypot(yy - 130, xx - 130) < 70) & (np.hypot(yy - 130, xx - 165) > 55)
    # two discs joined by a neck: two distance-transform cores (the agglomerate rule)
    dumbbell = ((np.hypot(yy - 130, xx - 85) < 42) | (np.hypot(yy - 130, xx - 175) < 42)
                | ((abs(yy - 130) < 12) & (xx > 85) & (xx < 175)))
    return {"crescent": crescent, "dumbbell": dumbbell}


@pytest.mark.parametrize("edge", ["lowpass", "otsu", "local"])
def test_main_particle_is_used_whatever_its_shape(edge):
    for name, shape in _shapes().items():
        image = _dark_particle_image(shape, seed=len(name))
        mask, seg = segment_highres(image, V, edge=edge, smoothing_sigma_px=1.0)
        main = seg.record(seg.main_id)
        # the shape rules fire (the test exercises the path) ...
        assert {"not_star_shaped", "agglomerate"} & set(main.flags), (name, main.flags)
        # ... but the main particle is accepted automatically, with a note
        assert main.accepted and main.auto_accepted and main.reason is None, (name, main)
        assert seg.main_id in seg.accepted_ids
        codes = [w["code"] for w in seg.parameters["warnings"]]
        assert codes == ["main_particle_shape"], (name, codes)
        w = seg.parameters["warnings"][0]
        assert w["particle_id"] == main.id and set(w["flags"]) == set(main.flags)
        assert isinstance(w["message"], str) and "used" in w["message"]
        # the mask is the particle (the edges differ by 1-3 px on this blurred, clean image)
        iou = (mask & shape).sum() / (mask | shape).sum()
        assert iou > 0.8, (name, iou)
    # a star-shaped single particle gets no note
    yy, xx = np.mgrid[:200, :200]
    disc = np.hypot(yy - 100, xx - 100) < 50
    _, seg = segment_highres(_dark_particle_image(disc), V, edge=edge)
    assert seg.record(seg.main_id).accepted and seg.parameters["warnings"] == []


def _jagged_packing_mask(seed=0):
    """Silhouette of an unclosed packing whose edge lost half its pixels at random: rougher
    than any union of balls (what a fringed, noisy HR edge looks like)."""
    from scipy import ndimage as ndi

    from stereotwin.twins.closing import close_packing
    from stereotwin.twins.projection import project_axis

    rng = np.random.default_rng(seed)
    closed, _ = close_packing(rng.uniform(-2.5, 2.5, (30, 3)), 1.6, 0.0, voxel_size_nm=V)
    m = project_axis(closed, 0)
    edge = m & ~ndi.binary_erosion(m)
    return ndi.binary_fill_holes(m & ~(edge & (rng.random(m.shape) < 0.5)))


def test_calibration_pinned_at_a_bracket_edge_is_flagged():
    model = EllipsoidHullModel(4.0, 0.1)
    p = calibrate_packing(model, [(_jagged_packing_mask(), V)], n_hulls=1, n_axes=1, seed=0,
                          voxel_size_nm=V, max_iterations=50, delta_range_nm=(0.0, 1.6),
                          tolerance_nm=0.2)
    codes = [w["code"] for w in p.warnings]
    assert codes == ["delta_at_bracket_edge", "gamma_above_reachable"], codes
    edge, reach = p.warnings
    assert edge["edge"] == "low" and edge["delta_nm"] == pytest.approx(p.delta_nm)
    assert edge["delta_nm"] <= edge["tolerance_nm"] and edge["bracket_nm"] == [0.0, 1.6]
    # the measured roughness is above what the model gives without any closing
    assert reach["gamma_measured"] == pytest.approx(p.gamma_measured)
    assert reach["gamma_measured"] > reach["gamma_reachable_max"] >= 1.0
    assert all(isinstance(w["message"], str) and len(w["message"]) > 40 for w in p.warnings)
    # every bisection step found the simulation smoother than the measurement
    assert all(e["gamma_simulated"] <= e["gamma_measured"] for e in p.bisection_trace)
    again = PackingParameters.from_dict(p.to_dict())
    assert again.warnings == p.to_dict()["warnings"] and again.to_dict() == p.to_dict()
    # an older record without the field still loads, with no warnings
    d = p.to_dict()
    d.pop("warnings")
    assert PackingParameters.from_dict(d).warnings == []


@pytest.mark.parametrize("seed, defocus_nm", [(1, -60.0), (2, 30.0)])
def test_default_edge_on_phase_contrast_images(seed, defocus_nm):
    # Lattice fringes, carbon phase texture and the Fresnel fringe (bright outside the edge
    # in underfocus, dark in overfocus). The former default (Otsu on 2 px smoothing) traced
    # the texture: gamma_O 0.10-0.94 above the silhouette's, beyond any closing (delta
    # pinned at 0). The low-pass edge: +0.003..+0.12 (docs/outline.md §8). The particles
    # follow the twins' count rule since 2026-12-17; the overfocus bound was 0.85 on the
    # former, denser particles (this image now reads 0.849).
    from stereotwin import outline as ol
    from stereotwin.synthetic.hrtem import render_hrtem_particle

    h = render_hrtem_particle(r_sphere_nm=2.0, delta_nm=1.0, size_nm=9.0, shape_px=(192, 192),
                              defocus_nm=defocus_nm, dose_e_per_px=1000.0, seed=seed)
    h_px = 2.0 / V
    g_true = ol.roughness(ol.trace_outline(h.silhouette), h_px)
    got = {}
    for edge in ("lowpass", "otsu"):
        mask, seg = segment_highres(h.image, V, edge=edge)
        assert seg.record(seg.main_id).accepted
        iou = (mask & h.silhouette).sum() / (mask | h.silhouette).sum()
        got[edge] = (iou, ol.roughness(ol.trace_outline(mask), h_px) - g_true)
    (iou, dg), (iou_old, dg_old) = got["lowpass"], got["otsu"]
    assert iou > iou_old + 0.02 and dg_old > 0.09 and abs(dg) < dg_old / 2.5, got
    if defocus_nm < 0:  # underfocus (Scherzer), Fresnel-corrected: close to the truth
        assert iou > 0.92 and abs(dg) < 0.03, got
    else:  # overfocus: not corrected (IoU 0.82-0.89 on 10 images, docs/outline.md §8)
        assert iou > 0.82, got


def test_unconverged_radius_iteration_is_flagged():
    from stereotwin.twins.closing import close_packing
    from stereotwin.twins.projection import project_axis

    rng = np.random.default_rng(3)
    closed, _ = close_packing(rng.uniform(-2.5, 2.5, (30, 3)), 1.6, 0.4, voxel_size_nm=V)
    masks = [(project_axis(closed, a), V) for a in range(3)]
    kw = dict(n_hulls=1, n_axes=1, seed=0, voxel_size_nm=V, max_iterations=50,
              delta_range_nm=(0.0, 1.6), tolerance_nm=0.2, r_sphere_method="matched")
    p = calibrate_packing(EllipsoidHullModel(4.0, 0.1), masks, max_outer=1, r_tolerance=1e-6, **kw)
    w = [x for x in p.warnings if x["code"] == "r_sphere_not_converged"]
    assert len(w) == 1 and w[0]["max_outer"] == 1
    update = [e for e in p.bisection_trace if e.get("step") == "r_update"][-1]
    assert w[0]["r_new_nm"] == pytest.approx(update["r_new_nm"])
    assert w[0]["relative_change"] == pytest.approx(abs(update["r_new_nm"] - p.r_sphere_nm) / p.r_sphere_nm)
    assert w[0]["relative_change"] > w[0]["r_tolerance"]
    # the direct method has no outer iteration to flag
    q = calibrate_packing(EllipsoidHullModel(4.0, 0.1), masks, **{**kw, "r_sphere_method": "direct"})
    assert "r_sphere_not_converged" not in [x["code"] for x in q.warnings]


def test_generator_packs_with_the_twins_count_rule():
    # the HR truth must be a member of the family the calibration fits: the same packing
    # domain (hull grown by the twins' margin) and the same sphere count on it
    from stereotwin.synthetic.hrtem import hrtem_hull_voxels, hrtem_particle_voxels, hull_radius_fn
    from stereotwin.twins.packing import DEFAULT_COUNT_RULE, domain_margin_nm, sphere_count
    from stereotwin.twins.voxels import voxelize_hull

    rot = np.linalg.qr(np.random.default_rng(4).standard_normal((3, 3)))[0]
    rot *= np.sign(np.linalg.det(rot))
    for kind, semi in (("ellipsoid", (4.0, 3.4, 3.0)), ("truncated_octahedron", (3.5, 3.5, 3.5))):
        hull, _ = hrtem_hull_voxels(kind, semi, rot, 0.15)
        table, _ = voxelize_hull(hull_radius_fn(kind, semi, rot), voxel_size_nm=0.15)
        assert abs(int(table.sum()) - int(hull.sum())) <= 1e-3 * hull.sum(), kind
    _, _, info = hrtem_particle_voxels(r_sphere_nm=1.2, delta_nm=0.5, size_nm=8.0,
                                       voxel_size_nm=0.15, rotation=rot, seed=1)
    r = 1.2
    assert info["count_rule"] == DEFAULT_COUNT_RULE and info["n_scale"] == 1.0
    margin = domain_margin_nm(r, info["hull"]["volume_nm3"], DEFAULT_COUNT_RULE)
    assert margin > 0 and info["packing_margin_nm"] == pytest.approx(margin)
    assert info["packing_domain_volume_nm3"] > info["hull"]["volume_nm3"]
    assert info["n_spheres"] == sphere_count(info["packing_domain_volume_nm3"], r)
    # the former generator: the hull itself, 1.5 x the paper's count
    _, _, old = hrtem_particle_voxels(r_sphere_nm=1.2, delta_nm=0.5, size_nm=8.0,
                                      voxel_size_nm=0.15, rotation=rot, seed=1,
                                      count_rule="paper", n_scale=1.5)
    assert old["packing_margin_nm"] == 0.0
    assert old["packing_domain_volume_nm3"] == pytest.approx(old["hull"]["volume_nm3"])
    assert old["n_spheres"] == sphere_count(old["hull"]["volume_nm3"], r, 1.5)


def _edge_error_px(mask, silhouette):
    """Mean signed distance (px, + outside) of the mask's boundary pixels from the true edge."""
    from scipy import ndimage as ndi

    sd = ndi.distance_transform_edt(~silhouette) - ndi.distance_transform_edt(silhouette)
    return float(sd[mask & ~ndi.binary_erosion(mask)].mean())


def test_fresnel_correction_moves_the_underfocus_edge_onto_the_particle():
    # underfocus: the threshold cuts into the dark fringe inside the edge (-2..-4 px); the
    # fringe's zero crossing is the edge (docs/outline.md §8: IoU 0.93-0.98, -0.1..-2.2 px)
    from stereotwin.synthetic.hrtem import render_hrtem_particle

    for seed, df, dose in ((11, -60.0, 1000.0), (12, -90.0, 300.0)):
        h = render_hrtem_particle(r_sphere_nm=2.0, delta_nm=1.0, size_nm=9.0, shape_px=(176, 176),
                                  defocus_nm=df, dose_e_per_px=dose, seed=seed)
        sil = h.silhouette
        m0, s0 = segment_highres(h.image, V, fresnel_correction=False)
        m1, s1 = segment_highres(h.image, V)
        assert s0.parameters["fresnel_shift_px"] is None
        shift = s1.parameters["fresnel_shift_px"]
        assert 0.5 < shift < 3.0 and s1.parameters["fresnel_ring_peak_sigma"] >= 1.0, s1.parameters
        iou0, iou1 = ((m & sil).sum() / (m | sil).sum() for m in (m0, m1))
        e0, e1 = _edge_error_px(m0, sil), _edge_error_px(m1, sil)
        assert iou1 > iou0 + 0.03 and iou1 > 0.92, (df, iou0, iou1)
        assert e0 < -1.5 and abs(e1) < abs(e0) - 1.0, (df, e0, e1)
        # the labels carry the corrected main particle
        assert np.array_equal(s1.labels == s1.main_id, m1) and (m1 & ~m0).sum() > 0


def test_no_fresnel_shift_without_a_bright_fringe():
    # overfocus (a dark fringe outside) and bright field: nothing to correct, the mask stays
    from stereotwin.synthetic.hrtem import render_hrtem_particle

    h = render_hrtem_particle(r_sphere_nm=2.0, delta_nm=1.0, size_nm=9.0, shape_px=(176, 176),
                              defocus_nm=30.0, dose_e_per_px=1000.0, seed=13)
    yy, xx = np.mgrid[:200, :200]
    disc = _dark_particle_image(np.hypot(yy - 100, xx - 100) < 50)
    for image in (h.image, disc):
        m0, _ = segment_highres(image, V, fresnel_correction=False)
        m1, s1 = segment_highres(image, V)
        assert s1.parameters["fresnel_shift_px"] is None
        assert s1.parameters["fresnel_ring_peak_sigma"] < 1.0
        assert np.array_equal(m0, m1)


def test_concave_radii_of_a_closing():
    # two discs closed with a disc of radius rho: two concave fillets of radius ~rho
    from scipy import ndimage as ndi
    from skimage.morphology import disk

    from stereotwin.twins.calibration import concave_radii_nm

    yy, xx = np.mgrid[:380, :380]
    two = (np.hypot(yy - 190, xx - 140) < 45) | (np.hypot(yy - 190, xx - 235) < 45)
    for rho in (20, 30):
        radii = concave_radii_nm(ndi.binary_closing(two, structure=disk(rho)), 0.5)
        assert radii.size == 2, radii  # the discs' convex arcs are not concave runs
        assert np.all((1.0 * rho * 0.5 < radii) & (radii < 1.2 * rho * 0.5)), (rho, radii)
    # without a closing the waist is a corner, not an arc: no radius near 20 px
    assert not np.any(np.abs(concave_radii_nm(two, 0.5) - 10.0) < 2.0)


def test_concave_radius_statistic_drives_the_bisection():
    from stereotwin.errors import ParameterError
    from stereotwin.twins.closing import close_packing
    from stereotwin.twins.projection import project_axis

    rng = np.random.default_rng(3)
    closed, _ = close_packing(rng.uniform(-2.5, 2.5, (30, 3)), 1.6, 0.8, voxel_size_nm=V)
    masks = [(project_axis(closed, a), V) for a in range(3)]
    kw = dict(n_hulls=1, n_axes=2, seed=0, voxel_size_nm=V, max_iterations=50,
              delta_range_nm=(0.0, 3.2), tolerance_nm=0.4)
    with pytest.raises(ParameterError):
        calibrate_packing(EllipsoidHullModel(4.0, 0.1), masks, delta_statistic="area", **kw)
    p = calibrate_packing(EllipsoidHullModel(4.0, 0.1), masks, delta_statistic="concave_radius", **kw)
    assert p.delta_statistic == "concave_radius" and p.concave_radius_measured_nm > 0
    for e in p.bisection_trace:  # concave arcs tighter than measured -> close more
        assert e["concave_radius_measured_nm"] == pytest.approx(p.concave_radius_measured_nm)
        tighter = not (e["concave_radius_simulated_nm"] >= e["concave_radius_measured_nm"])
        assert (e["new_low_nm"] == e["delta_nm"]) == tighter, e
    assert PackingParameters.from_dict(p.to_dict()).to_dict() == p.to_dict()
