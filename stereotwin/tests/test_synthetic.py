"""Tests of the synthetic TEM generator against analytic answers and its own ground truth."""

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import scipy.ndimage as ndi
import tifffile

from stereotwin.errors import ParameterError
from stereotwin.synthetic import (
    bright_field,
    ellipsoid_radius_fn,
    perturbed_ellipsoid_radius_fn,
    random_rotation,
    read_tiff_pixel_size_nm,
    render_highres_body,
    render_highres_particle,
    render_lowres_scene,
    star_tables,
    thickness_from_radius_function,
    thickness_from_voxels,
    union_of_balls,
    write_label_tiff,
    write_tiff,
)
from stereotwin.synthetic.cli import main as cli_main
from stereotwin.synthetic.render import _star_eval
from stereotwin.synthetic.scene import Scene

REPO = Path(__file__).resolve().parents[2]

NO_NOISE = dict(film_variation=0.0, blur_nm=0.0, illumination_gradient=0.0, noise=False)


# ----------------------------------------------------------------------------- voxels


def test_voxel_ball_thickness_is_chord_length():
    v = 0.5  # nm
    r = 10.0  # nm = 20 voxels
    vox, origin = union_of_balls([[0.0, 0.0, 0.0]], r, v)
    t = thickness_from_voxels(vox, v, v)  # pixel == voxel: one column per pixel
    ny, nx = t.shape
    # pixel (i, j) holds voxel column (i, j), centre at origin + (j, i) * v in (x, y)
    x = origin[0] + np.arange(nx) * v
    y = origin[1] + np.arange(ny) * v
    rho2 = y[:, None] ** 2 + x[None, :] ** 2
    chord = 2 * np.sqrt(np.clip(r * r - rho2, 0, None))
    inside = rho2 <= r * r + 1e-9  # a voxel centre exactly on the sphere counts (<=)
    # A column holds the voxels whose centres (spacing v) lie on a chord of length L:
    # their count is within 1 of L / v, so |t - L| <= v (one voxel), and exactly 0 outside.
    assert np.all(np.abs(t - chord)[inside] <= v + 1e-9)
    assert np.all(t[~inside] == 0)
    # The lattice offset of the chord ends is equidistributed, so the error averages out:
    # per-column error sd <= 0.58 v over ~1,250 columns -> sd of the mean ~0.017 v; 0.1 v is 6 sd.
    assert abs(np.mean((t - chord)[inside])) < 0.1 * v


def test_voxel_resampling_is_area_weighted():
    rng = np.random.default_rng(3)
    vox = rng.uniform(size=(7, 23, 31)) < 0.4
    v = 0.3
    col = vox.sum(axis=0) * v
    # integer ratio: block mean (the grid is padded with zero thickness to whole pixels)
    t2 = thickness_from_voxels(vox, v, 2 * v)
    pad = np.zeros((24, 32))
    pad[:23, :31] = col
    block = pad.reshape(12, 2, 16, 2).mean(axis=(1, 3))
    np.testing.assert_allclose(t2, block, rtol=1e-12, atol=1e-12)
    # non-integer ratio: exact area weighting conserves the projected volume
    p = 1.7 * v
    tp = thickness_from_voxels(vox, v, p)
    assert tp.shape == (math.ceil(23 / 1.7), math.ceil(31 / 1.7))
    np.testing.assert_allclose(tp.sum() * p * p, vox.sum() * v**3, rtol=1e-12)
    # true silhouette on the same grid: the voxel column under each pixel centre
    from stereotwin.synthetic import projected_mask_from_voxels

    m2 = projected_mask_from_voxels(vox, v, 2 * v)
    proj = vox.any(axis=0)
    assert m2.shape == t2.shape
    assert np.array_equal(m2[:11, :15], proj[1::2, 1::2][:11, :15])  # centre at voxel 2i+1
    assert not m2[11].any() and not m2[:, 15].any()  # centres beyond the grid: empty
    # beam along another axis gives the same as moving that axis first
    np.testing.assert_allclose(
        thickness_from_voxels(vox, v, p, axis=2), thickness_from_voxels(np.moveaxis(vox, 2, 0), v, p)
    )


def test_union_of_balls_volume():
    v = 0.2
    r = 2.5  # 12.5 voxels
    far = np.array([[0.0, 0.0, 0.0], [10.0, 1.0, -2.0], [-7.0, 5.0, 3.3]])
    vox, origin = union_of_balls(far, r, v, margin_nm=1.0)
    ball = 4 / 3 * math.pi * r**3
    # Lattice-point count of a ball of 12.5 voxel radius: relative error ~ R^-1.5 ~ 2%
    # worst case, ~0.3% typical; 1% on three balls.
    assert vox.sum() * v**3 == pytest.approx(3 * ball, rel=0.01)
    # two overlapping balls at distance d: union = 2 balls - lens
    d = 3.0
    vox2, _ = union_of_balls([[0.0, 0.0, 0.0], [d, 0.0, 0.0]], r, v)
    lens = math.pi * (4 * r + d) * (2 * r - d) ** 2 / 12
    assert vox2.sum() * v**3 == pytest.approx(2 * ball - lens, rel=0.01)
    # voxel of a centre is set, origin is a voxel centre, margin respected
    k = np.round((far[1] - origin) / v).astype(int)
    assert vox[k[2], k[1], k[0]]
    assert not vox[:4].any() and not vox[:, :, -4:].any()  # 1 nm margin = 5 voxels
    # zyx order is the other reading of the same centres
    vz, oz = union_of_balls(far[:, ::-1], r, v, margin_nm=1.0, order="zyx")
    assert np.array_equal(vz, vox) and np.allclose(oz, origin[::-1])
    with pytest.raises(ParameterError):
        union_of_balls(np.zeros((3, 2)), r, v)


# ----------------------------------------------------------------------------- star bodies


def _ellipsoid_truth(ax, rot, shape, centre, p):
    """Analytic chord length and silhouette of a rotated ellipsoid at pixel centres."""
    a = rot @ np.diag(1 / np.asarray(ax) ** 2) @ rot.T
    rows, cols = np.mgrid[: shape[0], : shape[1]]
    y = (rows - centre[0]) * p
    x = (cols - centre[1]) * p
    b = a[0, 2] * x + a[1, 2] * y
    q0 = a[0, 0] * x * x + 2 * a[0, 1] * x * y + a[1, 1] * y * y
    disc = b * b - a[2, 2] * (q0 - 1)
    chord = np.where(disc > 0, 2 * np.sqrt(np.clip(disc, 0, None)) / a[2, 2], 0.0)
    # silhouette = ellipse with form Q = A_xy - A_xz A_zx / A_zz (Schur complement)
    qf = a[:2, :2] - np.outer(a[:2, 2], a[:2, 2]) / a[2, 2]
    area = math.pi / math.sqrt(np.linalg.det(qf))
    return chord, disc > 0, area


@pytest.mark.parametrize("seed", [0, 1])
def test_ellipsoid_projects_to_analytic_ellipse(seed):
    rng = np.random.default_rng(seed)
    ax = np.array([16.0, 12.0, 9.0])
    rot = random_rotation(rng)
    p = 0.678
    shape = (70, 80)
    centre = (34.3, 41.8)
    fn = ellipsoid_radius_fn(ax)
    t1, sil = thickness_from_radius_function(fn, pixel_size_nm=p, centre_px=centre, shape=shape,
                                             supersample=1, rotation=rot)
    chord, sil_true, area = _ellipsoid_truth(ax, rot, shape, centre, p)
    # Table discretisation (129 x 128 directions, 24 radii) is O(dtheta^2): measured max
    # 0.015 nm; 0.05 nm is 0.2% of the 20-30 nm central thickness.
    assert np.abs(t1 - chord).max() < 0.05
    # Silhouette: only pixel centres within ~1e-3 px of the ellipse could flip.
    assert np.count_nonzero(sil != sil_true) <= 2
    # Pixel-centre count of an ellipse of ~1,500 px: lattice error ~ perimeter^(2/3) ~ 20 px
    # worst case; 1% = 15 px.
    assert sil.sum() == pytest.approx(area / p**2, rel=0.01)
    # Supersampled thickness integrates to the volume (rim pixels averaged correctly).
    t4, _ = thickness_from_radius_function(fn, pixel_size_nm=p, centre_px=centre, shape=shape,
                                           rotation=rot)
    assert t4.sum() * p * p == pytest.approx(4 / 3 * math.pi * ax.prod(), rel=2e-3)


def test_rotation_argument_equals_rotated_radius_fn():
    rot = random_rotation(5)
    ax = [14.0, 10.0, 8.0]
    a, sa = thickness_from_radius_function(ellipsoid_radius_fn(ax), pixel_size_nm=0.7, rotation=rot)
    b, sb = thickness_from_radius_function(ellipsoid_radius_fn(ax, rotation=rot), pixel_size_nm=0.7)
    np.testing.assert_allclose(a, b, atol=1e-12)
    assert np.array_equal(sa, sb)
    # shape=None: the star point sits on the centre pixel of an odd square canvas
    n = a.shape[0]
    assert a.shape == (n, n) and n % 2 == 1 and sa[n // 2, n // 2]
    assert not sa[0].any() and not sa[-1].any() and not sa[:, 0].any() and not sa[:, -1].any()
    # the thickest line of a centred ellipsoid is the one through its centre
    assert a[n // 2, n // 2] == pytest.approx(a.max(), rel=0.01)


def _brute_chords(fn, pts, half_nm=20.0, n=8001):
    """Chord length and number of intervals on beam lines by dense z sampling."""
    z = np.linspace(-half_nm, half_nm, n)
    p = np.stack(np.broadcast_arrays(pts[:, 1, None], pts[:, 0, None], z[None, :]), axis=-1)
    rad = np.linalg.norm(p, axis=-1)
    ins = rad <= fn(p / rad[..., None])
    n_int = np.count_nonzero(np.diff(ins.astype(int), axis=1) == 1, axis=1)
    return ins.sum(axis=1) * (z[1] - z[0]), n_int


@pytest.mark.parametrize(
    "amp, n_bumps, kappa, tol_table, tol_lines",
    [
        # default-like body: both measured max ~0.03 nm (0.2% of a 15 nm chord); the
        # O(dtheta^2, dphi^2) discretisation bounds it well below 0.05 nm
        (0.06, 8, 6.0, 0.05, 0.05),
        # strongly non-convex: lines crossing the body up to 3 times. The (phi, u) table
        # interpolates t^2 across the u where a new interval appears (measured max
        # 0.58 nm); per-line integration is limited by the phi interpolation of g
        # (measured 0.07 nm).
        (0.5, 12, 12.0, 0.8, 0.15),
    ],
)
def test_star_thickness_matches_brute_force(amp, n_bumps, kappa, tol_table, tol_lines):
    fn = perturbed_ellipsoid_radius_fn([12.0, 10.0, 9.0], amp, seed=4, n_bumps=n_bumps,
                                       bump_concentration=kappa)
    tab = star_tables(fn)
    pts = np.random.default_rng(0).uniform(-tab.r_max_nm, tab.r_max_nm, size=(400, 2))
    inside, t = _star_eval(tab, pts[:, 0], pts[:, 1])
    _, tl = _star_eval(tab, pts[:, 0], pts[:, 1], method="lines")
    brute, n_int = _brute_chords(fn, pts)  # resolution 0.005 nm per interval end
    if amp > 0.3:
        assert (n_int >= 2).sum() >= 3  # the test really sees non-convex lines
    assert np.abs(t - brute).max() <= tol_table
    assert np.abs(tl - brute).max() <= tol_lines
    # silhouette flags agree except on lines that graze the body (chord < 0.2 nm)
    assert np.all((inside == (brute > 0)) | (brute < 0.2))


# ----------------------------------------------------------------------------- bright field


def test_beer_lambert_without_noise():
    t = np.zeros((64, 64))
    t[20:40, 20:40] = 25.0
    img = bright_field(t, pixel_size_nm=0.678, dose_e_per_px=1000.0, film_thickness_nm=20.0,
                       film_mean_free_path_nm=120.0, mean_free_path_nm=50.0, **NO_NOISE)
    assert img.dtype == np.float32
    film = 1000.0 * math.exp(-20.0 / 120.0)
    assert img[5, 5] == pytest.approx(film, rel=1e-6)
    assert img[30, 30] == pytest.approx(film * math.exp(-25.0 / 50.0), rel=1e-6)
    # single mean free path reading of the task sheet: exp(-(t_film + t) / lambda)
    one = bright_field(t, pixel_size_nm=0.678, dose_e_per_px=1.0, film_mean_free_path_nm=None,
                       film_thickness_nm=20.0, mean_free_path_nm=50.0, **NO_NOISE)
    assert one[30, 30] == pytest.approx(math.exp(-45.0 / 50.0), rel=1e-6)


def test_shot_noise_statistics():
    t = np.zeros((256, 256))
    img = bright_field(t, pixel_size_nm=0.678, dose_e_per_px=500.0, film_thickness_nm=0.0,
                       film_variation=0.0, blur_nm=0.0, illumination_gradient=0.0, rng=1)
    # Poisson(500) over 65,536 pixels: mean within 5 sd (5 * sqrt(500 / 65536) = 0.44),
    # variance equal to the mean within 3%.
    assert img.mean() == pytest.approx(500.0, abs=0.44)
    assert img.var() == pytest.approx(500.0, rel=0.03)
    assert np.all(img == np.round(img))


def test_default_imaging_makes_particles_visible():
    fn = ellipsoid_radius_fn([12.5, 12.5, 12.5])
    t, sil = thickness_from_radius_function(fn, pixel_size_nm=0.678, shape=(96, 96),
                                            centre_px=(48.0, 48.0))
    img = bright_field(t, pixel_size_nm=0.678, rng=0)
    bg = img[:10].astype(float)
    centre = img[44:53, 44:53].astype(float).mean()
    # a 25 nm particle at defaults: centre contrast ~39%, noise ~3.4% per pixel
    assert (bg.mean() - centre) > 8 * bg.std()


# ----------------------------------------------------------------------------- scenes


@pytest.fixture(scope="module")
def scene():
    return render_lowres_scene(shape=(512, 512), n_particles=40, seed=7, touching_fraction=0.2,
                               overlapping_fraction=0.2, border_fraction=0.1)


def test_scene_kinds_in_requested_fractions(scene):
    counts = {k: len(scene.ids_of_kind(k)) for k in ("isolated", "touching", "overlapping", "border")}
    assert counts == {"isolated": 20, "touching": 8, "overlapping": 8, "border": 4}
    assert [p.id for p in scene.particles] == list(range(1, 41))
    assert scene.isolated_ids == scene.ids_of_kind("isolated")
    assert scene.image.dtype == np.float32 and scene.labels.dtype == np.int32


def test_scene_ground_truth_consistent(scene):
    h, w = scene.image.shape
    masks = {p.id: p.full_mask((h, w)) for p in scene.particles}
    # labels: the highest id (drawn last) among the silhouettes covering a pixel
    expect = np.zeros((h, w), np.int32)
    for pid in sorted(masks):
        expect[masks[pid]] = pid
    assert np.array_equal(scene.labels, expect)
    for p in scene.particles:
        assert p.area_px == masks[p.id].sum() > 0
        assert p.silhouette.shape == (p.bbox[2] - p.bbox[0], p.bbox[3] - p.bbox[1])
    gap = 3.0
    for p in scene.particles:
        others = np.zeros((h, w), bool)
        for q in scene.particles:
            if q.id not in (p.id, p.partner_id):
                others |= masks[q.id]
        dist = ndi.distance_transform_edt(~others)
        # every unit keeps more than gap_px (pixel-centre distance) from all others
        assert dist[masks[p.id]].min() > gap, p
        r0, c0, r1, c1 = p.bbox
        if p.kind == "border":
            assert r0 == 0 or c0 == 0 or r1 == h or c1 == w
            assert 0.25 * p.area_full_px <= p.area_px < p.area_full_px
        else:
            assert r0 >= gap and c0 >= gap and r1 <= h - gap and c1 <= w - gap
            assert p.area_px == p.area_full_px
        if p.kind in ("touching", "overlapping"):
            q = scene.particle(p.partner_id)
            assert q.partner_id == p.id and q.kind == p.kind
            inter = np.count_nonzero(masks[p.id] & masks[q.id])
            if p.kind == "touching":
                assert inter == 0
                adj = ndi.binary_dilation(masks[p.id], ndi.generate_binary_structure(2, 1))
                assert np.any(adj & masks[q.id])  # edge-sharing contact
            else:
                frac = inter / min(p.area_px, q.area_px)
                assert frac >= 0.1 and frac == pytest.approx(p.overlap_fraction)
        else:
            assert p.partner_id is None
    # thickness lies where the silhouettes are (up to the supersampled rim pixel)
    union = scene.labels > 0
    near = ndi.binary_dilation(union, iterations=1)
    assert np.all(scene.thickness_nm[~near] == 0)
    assert np.all(scene.thickness_nm[union] > 0)


def test_scene_deterministic_by_seed():
    kw = dict(shape=(200, 200), n_particles=8, touching_fraction=0.25, overlapping_fraction=0.25)
    a = render_lowres_scene(seed=11, **kw)
    b = render_lowres_scene(seed=11, **kw)
    c = render_lowres_scene(seed=12, **kw)
    assert np.array_equal(a.image, b.image) and np.array_equal(a.labels, b.labels)
    assert [p.centre_px for p in a.particles] == [p.centre_px for p in b.particles]
    assert not np.array_equal(a.image, c.image)
    assert not np.array_equal(a.labels, c.labels)


def test_random_rotation_is_uniform_rotation():
    rng = np.random.default_rng(0)
    rots = np.array([random_rotation(rng) for _ in range(2000)])
    eye = np.broadcast_to(np.eye(3), rots.shape)
    np.testing.assert_allclose(rots @ rots.transpose(0, 2, 1), eye, atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(rots), 1.0, atol=1e-12)
    # Haar measure: every matrix entry has mean 0 and variance 1/3; with 2,000 draws the
    # sd of a mean is sqrt(1/3 / 2000) = 0.013, so 0.06 is > 4 sd.
    assert np.abs(rots.mean(axis=0)).max() < 0.06
    np.testing.assert_allclose((rots**2).mean(axis=0), 1 / 3, atol=0.03)


def test_scene_with_given_bodies_and_no_rotation():
    # a plain callable (no volume attribute) among them: the volume is integrated
    fns = [ellipsoid_radius_fn([8.0, 8.0, 8.0]) for _ in range(4)]
    fns.append(lambda d: np.full(np.shape(d)[:-1], 8.0))
    sc = render_lowres_scene(shape=(160, 160), bodies=fns, rotate=False, seed=0,
                             touching_fraction=0, overlapping_fraction=0, include_border=False)
    assert len(sc.particles) == 5 and sc.isolated_ids == {1, 2, 3, 4, 5}
    r_px = 8.0 / 0.678
    for p in sc.particles:
        # a ball's silhouette: pixel-centre count of a disc of radius 11.8 px, error <~ 3%
        assert p.area_px == pytest.approx(math.pi * r_px**2, rel=0.03)
        assert p.volume_nm3 == pytest.approx(4 / 3 * math.pi * 512.0)
        assert np.allclose(p.rotation, np.eye(3))


def test_scene_too_dense_raises():
    with pytest.raises(ParameterError, match="too dense"):
        render_lowres_scene(shape=(64, 64), n_particles=30, seed=0, max_attempts=50)


def test_scene_save_and_load(scene, tmp_path):
    paths = scene.save(tmp_path / "s")
    assert paths["image"].name == "s.tif" and paths["labels"].name == "s_labels.tif"
    back = Scene.load(paths["image"], paths["labels"], paths["truth"])
    assert np.array_equal(back.image, scene.image) and np.array_equal(back.labels, scene.labels)
    for p, q in zip(scene.particles, back.particles):
        assert p.kind == q.kind and p.bbox == q.bbox and np.array_equal(p.silhouette, q.silhouette)
    truth = json.loads(paths["truth"].read_text())
    assert truth["counts"]["touching"] == 8 and truth["pixel_size_nm"] == 0.678


# ----------------------------------------------------------------------------- high resolution


def test_highres_particle_and_body():
    vox, _ = union_of_balls([[0, 0, 0], [2.0, 0.5, 0.0]], 2.0, 0.1)
    hr = render_highres_particle(vox, 0.1, pixel_size_nm=0.1, padding_nm=1.0, seed=0)
    assert hr.image.shape == hr.silhouette.shape == hr.thickness_nm.shape
    assert hr.silhouette.sum() == np.count_nonzero(vox.any(axis=0))  # pixel == voxel
    assert hr.thickness_nm.sum() * 0.01 == pytest.approx(vox.sum() * 1e-3)
    assert hr.image[hr.silhouette].mean() < hr.image[~hr.silhouette].mean()
    hb = render_highres_body(ellipsoid_radius_fn([3.0, 2.0, 2.0]), pixel_size_nm=0.1, padding_nm=1.0)
    area = math.pi * 3.0 * 2.0 / 0.01
    assert hb.silhouette.sum() == pytest.approx(area, rel=0.01)
    n = hb.image.shape[0]
    assert hb.silhouette[n // 2, n // 2]


# ----------------------------------------------------------------------------- TIFF and CLI


def test_tiff_round_trip_keeps_pixel_size(tmp_path):
    img = np.random.default_rng(0).uniform(size=(20, 30)).astype(np.float32)
    path = write_tiff(tmp_path / "a.tif", img, 0.678, extra_metadata={"seed": 3})
    with tifffile.TiffFile(path) as tf:
        ij = tf.imagej_metadata
        assert ij["unit"] == "nm"
        num, den = tf.pages[0].tags["XResolution"].value
        assert num / den == pytest.approx(1 / 0.678, rel=1e-6)
        num, den = tf.pages[0].tags["YResolution"].value
        assert num / den == pytest.approx(1 / 0.678, rel=1e-6)
        assert json.loads(ij["Info"]) == {"seed": 3}
        data = tf.asarray()
    assert data.dtype == np.float32 and np.array_equal(data, img)
    assert read_tiff_pixel_size_nm(path) == pytest.approx(0.678, rel=1e-6)
    lab = np.arange(600, dtype=np.int32).reshape(20, 30)
    lp = write_label_tiff(tmp_path / "l.tif", lab, 0.102)
    back = tifffile.imread(lp)
    assert back.dtype == np.uint16 and np.array_equal(back, lab)
    assert read_tiff_pixel_size_nm(lp) == pytest.approx(0.102, rel=1e-6)


def test_cli_writes_files(tmp_path, capsys):
    out = tmp_path / "scene.tif"
    rc = cli_main(["lowres", "--out", str(out), "--labels-out", str(tmp_path / "lab.tif"),
                   "--truth-out", str(tmp_path / "t.json"), "--size", "256", "--n-particles", "10",
                   "--seed", "1", "--pixel-size-nm", "0.678", "--touching-fraction", "0.2",
                   "--overlapping-fraction", "0.2", "--border-fraction", "0.1"])
    assert rc == 0
    assert read_tiff_pixel_size_nm(out) == pytest.approx(0.678, rel=1e-6)
    lab = tifffile.imread(tmp_path / "lab.tif")
    truth = json.loads((tmp_path / "t.json").read_text())
    assert lab.shape == (256, 256) and lab.max() == len(truth["particles"]) == 10
    summary = json.loads(capsys.readouterr().out)
    assert summary["counts"] == {"isolated": 5, "touching": 2, "overlapping": 2, "border": 1}
    hr = tmp_path / "hr.tif"
    rc = subprocess.run(
        [sys.executable, "-m", "stereotwin.synthetic", "highres", "--out", str(hr),
         "--pixel-size-nm", "0.2", "--radius-nm", "1.0", "--n-balls", "60",
         "--semi-axes-nm", "5", "4", "4", "--seed", "2"],
        cwd=REPO, capture_output=True, text=True, timeout=60,
    )
    assert rc.returncode == 0, rc.stderr
    assert read_tiff_pixel_size_nm(hr) == pytest.approx(0.2, rel=1e-6)
    sil = tifffile.imread(tmp_path / "hr_silhouette.tif")
    assert sil.shape == tifffile.imread(hr).shape and sil.max() == 1
