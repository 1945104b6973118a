"""Tests of the synthetic phase-contrast HRTEM mode against its own ground truth and optics."""

import json
import math

import numpy as np
import pytest
import scipy.ndimage as ndi
import tifffile

from stereotwin.errors import ParameterError
from stereotwin.synthetic import HRTEM_IMAGING, read_tiff_pixel_size_nm, render_hrtem_particle
from stereotwin.synthetic.bodies import union_of_balls
from stereotwin.synthetic.cli import main as cli_main
from stereotwin.synthetic.hrtem import (
    electron_wavelength_nm,
    hrtem_hull_voxels,
    interaction_constant,
)
from stereotwin.synthetic.render import projected_mask_from_voxels

SMALL = dict(r_sphere_nm=1.0, delta_nm=0.5, size_nm=8.0, shape_px=(192, 192))
#: a flat, noise-free, amorphous setting that isolates the lens' edge response
EDGE_ONLY = dict(dose_e_per_px=None, lattice=False, film_variation=0.0)


def _signed_distance_px(sil):
    """Distance to the silhouette edge in px: positive outside, negative inside."""
    return np.where(sil, -ndi.distance_transform_edt(sil), ndi.distance_transform_edt(~sil))


@pytest.fixture(scope="module")
def crystal():
    """A faceted particle at 1000 e/px, 256^2 px (lattice test, dose test)."""
    return render_hrtem_particle(hull="faceted", r_sphere_nm=1.2, delta_nm=0.6, size_nm=10.0,
                                 shape_px=(256, 256), dose_e_per_px=1000.0, seed=5)


@pytest.fixture(scope="module")
def edge_under():
    """An amorphous particle at -60 nm (underfocus), noise-free, flat film."""
    return render_hrtem_particle(defocus_nm=-60.0, seed=2, **SMALL, **EDGE_ONLY)


def test_optics_constants_at_200kv():
    # textbook values: lambda(200 kV) = 2.508 pm, sigma = 7.29e-3 rad / (V nm)
    assert electron_wavelength_nm(200) == pytest.approx(0.0025079, rel=1e-4)
    assert interaction_constant(200) == pytest.approx(0.0072884, rel=1e-3)
    assert electron_wavelength_nm(300) == pytest.approx(0.0019687, rel=1e-4)


def test_deterministic_by_seed():
    kw = dict(SMALL, size_nm=6.0, shape_px=(128, 128), dose_e_per_px=200.0)
    a = render_hrtem_particle(seed=11, **kw)
    b = render_hrtem_particle(seed=11, **kw)
    c = render_hrtem_particle(seed=12, **kw)
    assert np.array_equal(a.image, b.image)
    assert np.array_equal(a.silhouette, b.silhouette)
    assert np.array_equal(a.thickness_nm, b.thickness_nm)
    ta, tb = dict(a.truth), dict(b.truth)
    ta.pop("timings_s"), tb.pop("timings_s")
    assert json.dumps(ta, sort_keys=True) == json.dumps(tb, sort_keys=True)
    assert not np.array_equal(a.image, c.image)
    assert a.truth["hull"]["rotation"] != c.truth["hull"]["rotation"]


def test_lattice_fringes_in_power_spectrum(crystal):
    hr = crystal
    p = hr.pixel_size_nm
    n = 1024  # zero padding: frequency step 1 / (n p) = 0.0096 nm^-1 (0.45 % of 1/d111)
    k = np.fft.fftfreq(n, d=p)
    kk = np.hypot(k[:, None], k[None, :])
    annulus = (kk > 1.5) & (kk < 4.5)

    def spectrum(mask):
        x = np.where(mask, hr.image - hr.image[mask].mean(), 0.0)
        return np.abs(np.fft.fft2(x, s=(n, n))) ** 2

    inner = ndi.binary_erosion(hr.silhouette, iterations=4)
    outer = np.zeros_like(inner)
    outer[:40, :] = True  # film only, more than 3 nm from the particle
    assert not (outer & ndi.binary_dilation(hr.silhouette, iterations=30)).any()
    f_in, f_out = spectrum(inner), spectrum(outer)
    med_in, med_out = np.median(f_in[annulus]), np.median(f_out[annulus])
    assert len(hr.truth["lattice"]) == 3
    for g in hr.truth["lattice"]:
        gy, gx = g["g_row_col_nm_inv"]
        g_len = math.hypot(gy, gx)
        assert g_len * g["d_nm"] == pytest.approx(1.0, rel=1e-9)
        near = np.hypot(k[:, None] - gy, k[None, :] - gx) < 0.05 * g_len
        j = np.unravel_index(np.argmax(np.where(near, f_in, 0.0)), f_in.shape)
        # the peak sits at 1/d and along g, and stands far above the background
        assert kk[j] == pytest.approx(1.0 / g["d_nm"], rel=0.02)
        assert f_in[j] > 200 * med_in
        # the film has no lattice
        assert np.where(near, f_out, 0.0).max() < 30 * med_out
    # the three chosen reflections: Co3O4 d111 = 0.467 nm and d220 = 0.286 nm
    d = sorted(round(g["d_nm"], 3) for g in hr.truth["lattice"])
    assert d == [0.286, 0.467, 0.467]


def test_mean_counts_equal_dose_on_film_and_shot_noise_is_poisson():
    kw = dict(SMALL, seed=3)
    rel = render_hrtem_particle(dose_e_per_px=None, **kw).image.astype(np.float64)
    for dose in (200.0, 1000.0):
        hr = render_hrtem_particle(dose_e_per_px=dose, **kw)  # same seed: same expectation
        far = _signed_distance_px(hr.silhouette) > 30
        film = math.exp(-HRTEM_IMAGING["film_thickness_nm"]
                        / HRTEM_IMAGING["film_mean_free_path_nm"])
        assert hr.image[far].mean() == pytest.approx(dose * film, rel=0.02)
        assert hr.image[far].mean() == pytest.approx(dose, rel=0.05)
        shot = hr.image[far] - dose * rel[far]
        assert shot.var() / (dose * rel[far].mean()) == pytest.approx(1.0, rel=0.1)
        assert np.all(hr.image == np.round(hr.image))  # counts
        # the particle is darker than the film on average (absorption of Co3O4)
        assert hr.image[hr.silhouette].mean() < 0.97 * hr.image[far].mean()


def test_fresnel_fringe_sign_follows_defocus(edge_under):
    profiles = {}
    for df in (-60.0, 60.0):
        hr = edge_under if df < 0 else render_hrtem_particle(defocus_nm=df, seed=2, **SMALL,
                                                             **EDGE_ONLY)
        sd = _signed_distance_px(hr.silhouette)
        bg = hr.image[sd > 25].mean()
        profiles[df] = {
            "outside": hr.image[(sd >= 0.5) & (sd <= 2.5)].mean() / bg,
            "inside": hr.image[(sd <= -0.5) & (sd >= -2.5)].mean() / bg,
            "far": hr.image[(sd > 12) & (sd < 20)].mean() / bg,
        }
        assert hr.truth["imaging"]["underfocus"] == (df < 0)
    under, over = profiles[-60.0], profiles[60.0]
    # underfocus: a bright fringe just outside the edge, dark just inside
    assert under["outside"] > 1.03
    assert under["inside"] < under["outside"] - 0.06
    # overfocus: the contrast reverses, a dark fringe outside
    assert over["outside"] < 0.97
    assert over["inside"] > over["outside"] + 0.02
    # the fringe decays: far from the particle the film is flat
    for prof in profiles.values():
        assert prof["far"] == pytest.approx(1.0, abs=0.01)


def test_fringe_amplitude_grows_with_thickness(edge_under):
    kw = {**EDGE_ONLY, "lattice": True}
    hr = render_hrtem_particle(defocus_nm=-60.0, seed=2, **SMALL, **kw)
    assert np.array_equal(hr.thickness_nm, edge_under.thickness_nm)  # same particle
    fringes = hr.image.astype(np.float64) - edge_under.image
    t = hr.thickness_nm
    rms = [fringes[(t > lo) & (t <= hi)].std() for lo, hi in ((0.01, 1.5), (1.5, 3), (3, 7))]
    assert rms[0] < rms[1] < rms[2]
    assert rms[2] > 2.5 * rms[0]
    assert fringes[ndi.distance_transform_edt(~hr.silhouette) > 30].std() < 1e-3  # film: none


def test_no_fresnel_fringe_in_focus_without_aberrations():
    hr = render_hrtem_particle(defocus_nm=0.0, cs_mm=0.0, seed=2, **SMALL, **EDGE_ONLY)
    sd = _signed_distance_px(hr.silhouette)
    bg = hr.image[sd > 25].mean()
    assert hr.image[(sd >= 0.5) & (sd <= 2.5)].mean() / bg == pytest.approx(1.0, abs=0.01)


def test_silhouette_is_the_projection_of_a_given_body():
    v = 0.102
    centres = np.array([[0.0, 0.0, 0.0], [2.1, 0.4, -0.3], [-1.2, 1.9, 0.8], [0.3, -2.2, 1.1]])
    body, _ = union_of_balls(centres, 1.4, v, margin_nm=0.2)
    hr = render_hrtem_particle(body_voxels=body, voxel_size_nm=v, pixel_size_nm=v,
                               shape_px=(160, 160), seed=1, **EDGE_ONLY)
    r0, c0 = hr.truth["body_offset_px"]
    want = np.zeros((160, 160), dtype=bool)
    proj = body.any(axis=0)
    want[r0:r0 + proj.shape[0], c0:c0 + proj.shape[1]] = proj
    assert np.array_equal(hr.silhouette, want)
    assert np.array_equal(hr.silhouette, hr.thickness_nm > 0)
    # the thickness integrates to the body's volume; the particle is centred
    assert hr.thickness_nm.sum() * v**2 == pytest.approx(body.sum() * v**3, rel=1e-5)
    rows, cols = np.nonzero(hr.silhouette)
    assert abs((rows.min() + rows.max()) / 2 - 80) <= 1
    assert abs((cols.min() + cols.max()) / 2 - 80) <= 1
    assert hr.truth["hull"]["kind"] == "voxels"
    # a finer voxel grid: the silhouette is the voxel columns under the pixel centres
    body2, _ = union_of_balls(centres, 1.4, v / 2, margin_nm=0.2)
    hr2 = render_hrtem_particle(body_voxels=body2, voxel_size_nm=v / 2, pixel_size_nm=v,
                                shape_px=(160, 160), seed=1, **EDGE_ONLY)
    r0, c0 = hr2.truth["body_offset_px"]
    proj2 = projected_mask_from_voxels(body2, v / 2, v)
    want2 = np.zeros((160, 160), dtype=bool)
    want2[r0:r0 + proj2.shape[0], c0:c0 + proj2.shape[1]] = proj2
    assert np.array_equal(hr2.silhouette, want2)
    assert hr2.thickness_nm.sum() * v**2 == pytest.approx(body2.sum() * (v / 2) ** 3, rel=1e-5)


def test_built_particle_silhouette_and_truth(crystal):
    hr = crystal
    body = hr.body_voxels
    r0, c0 = hr.truth["body_offset_px"]
    want = np.zeros(hr.silhouette.shape, dtype=bool)
    proj = body.any(axis=0)
    want[r0:r0 + proj.shape[0], c0:c0 + proj.shape[1]] = proj
    assert np.array_equal(hr.silhouette, want)
    assert hr.truth["area_px"] == int(want.sum())
    t = hr.truth
    assert (t["r_sphere_nm"], t["delta_nm"], t["seed"]) == (1.2, 0.6, 5)
    assert t["hull"]["kind"] == "truncated_octahedron" and t["hull"]["orientation"] == "crystal"
    assert t["volume_nm3"] == pytest.approx(body.sum() * 0.102**3)
    # a closed union of balls inside its hull: smaller, but not by much
    assert 0.6 * t["hull"]["volume_nm3"] < t["volume_nm3"] < t["hull"]["volume_nm3"]
    assert t["imaging"]["defocus_nm"] == HRTEM_IMAGING["defocus_nm"] < 0
    assert t["imaging"]["wavelength_nm"] == pytest.approx(electron_wavelength_nm(200))
    # the faceted hull shares the crystal frame: the zone axis [110] is along the beam
    rot = np.asarray(t["hull"]["rotation"])
    assert rot @ (np.array([1.0, 1.0, 0.0]) / math.sqrt(2)) == pytest.approx([0, 0, 1], abs=1e-12)


@pytest.mark.parametrize("kind, semi, volume", [
    ("ellipsoid", (5.0, 4.0, 3.0), 4.0 / 3.0 * math.pi * 60.0),
    ("prolate", (6.0, 3.0, 3.0), 4.0 / 3.0 * math.pi * 54.0),
    ("truncated_octahedron", (4.0, 4.0, 4.0), 4.0 * 4.0**3),  # V = 4 a^3 (edge a / sqrt 2)
])
def test_hull_voxel_volume(kind, semi, volume):
    rot = np.linalg.qr(np.random.default_rng(0).standard_normal((3, 3)))[0]
    rot *= np.sign(np.linalg.det(rot))
    vox, origin = hrtem_hull_voxels(kind, semi, rot, 0.1)
    assert vox.sum() * 0.1**3 == pytest.approx(volume, rel=0.01)
    assert not (vox[0].any() or vox[-1].any() or vox[:, 0].any() or vox[:, :, -1].any())
    # lattice centred at the origin: the centre voxel is the hull's centre
    centre = tuple(int(round(-o / 0.1)) for o in origin)
    assert vox[centre]


def test_prolate_particle_is_elongated():
    hr = render_hrtem_particle(hull="prolate", seed=4, **SMALL, **EDGE_ONLY)
    assert hr.truth["hull"]["semi_axes_nm"] == [4.0, 2.2, 2.0]
    ax = np.array(hr.truth["hull"]["semi_axes_nm"])
    body = hr.body_voxels
    pts = np.argwhere(body).astype(float)
    ev = np.linalg.eigvalsh(np.cov(pts.T))
    # second moments of the body along its principal axes follow the semi-axes' ratio
    assert math.sqrt(ev[-1] / ev[0]) == pytest.approx(ax.max() / ax.min(), rel=0.2)


def test_errors():
    with pytest.raises(ParameterError, match="does not fit"):
        render_hrtem_particle(**{**SMALL, "shape_px": (48, 48)})
    with pytest.raises(ParameterError, match="unknown imaging"):
        render_hrtem_particle(**SMALL, defocus=-10)
    with pytest.raises(ParameterError, match="hull"):
        render_hrtem_particle(hull="cube", **{k: v for k, v in SMALL.items()})


def test_cli_writes_a_calibrated_tiff_and_truth(tmp_path, capsys):
    out = tmp_path / "p.tif"
    truth = tmp_path / "t.json"
    rc = cli_main(["hrtem", "--out", str(out), "--truth-out", str(truth), "--r-sphere-nm", "1.0",
                   "--delta-nm", "0.5", "--hull", "ellipsoid", "--size-nm", "7", "--size", "128",
                   "--dose", "200", "--defocus-nm", "-40", "--seed", "1",
                   "--silhouette-out", str(tmp_path / "s.tif")])
    assert rc == 0
    summary = json.loads(capsys.readouterr().out)
    assert read_tiff_pixel_size_nm(out) == pytest.approx(0.102, rel=1e-6)
    img = tifffile.imread(out)
    assert img.shape == (128, 128) and img.dtype == np.float32
    t = json.loads(truth.read_text())
    assert (t["r_sphere_nm"], t["delta_nm"], t["seed"]) == (1.0, 0.5, 1)
    assert t["hull"]["kind"] == "ellipsoid"
    assert t["imaging"]["defocus_nm"] == -40.0 and t["imaging"]["dose_e_per_px"] == 200.0
    sil = tifffile.imread(tmp_path / "s.tif")
    assert int(sil.sum()) == t["area_px"] == summary["area_px"] > 0
    assert img.mean() == pytest.approx(200.0, rel=0.1)
