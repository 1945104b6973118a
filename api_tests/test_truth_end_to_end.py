"""The end-to-end truth check (bench/truth_end_to_end.py), reduced, through the live service.

One body family outside the hull model's class (superellipsoids with a rough surface of
known r_sphere = 1.6 nm and delta = 1.0 nm): a synthetic LR scene and an HR image go
through a live service (uvicorn + worker, started here by the bench's launcher), upload,
segmentation, fit and twin set with the service's defaults (only sizes
are sent: fit steps, calibration hulls, voxel size, twin count); the twins are compared
with a truth population of the same family. Bounds are loose (the sizes are tiny) but
each fails on a chain that loses the particle size: the LR areas of the issue's default
path (x0.75) and its twin volumes (x0.58) are outside them.
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest

from api_tests.conftest import REPO

sys.path.insert(0, str(REPO / "bench"))
import truth_end_to_end as bench  # noqa: E402

FAMILY = "superellipsoid"
SIZES = {"shape": 768, "particles": 40, "truth": 60, "twins": 24, "steps": 200,
         "voxel_size_nm": 0.3, "truth_voxel_size_nm": 0.3, "n_calibration_hulls": 2}


@pytest.fixture(scope="module")
def outcome(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("truth")
    truth = bench.truth_population(FAMILY, SIZES["truth"], seed=bench.SEEDS["truth"],
                                   voxel_size_nm=SIZES["truth_voxel_size_nm"], jobs=1,
                                   cache_dir=Path(tempfile.gettempdir()) / "stereotwin-truth-cache")
    scene = bench.make_lowres(FAMILY, shape=SIZES["shape"], n_particles=SIZES["particles"],
                              voxel_size_nm=SIZES["truth_voxel_size_nm"], jobs=1)
    from stereotwin.synthetic import write_tiff

    lr = Path(write_tiff(tmp / "lowres.tif", scene.image, scene.pixel_size_nm))
    hr = tmp / "highres.tif"
    bench.make_highres(FAMILY, hr)
    data = tmp / "data"
    data.mkdir()
    # its own service (the bench's launcher: uvicorn + one worker, production settings)
    with bench.Service(data) as svc:
        flow = bench.http_flow(svc.base_url, lr, hr, twins=SIZES["twins"], seed=0,
                               model_parameters={k: SIZES[k] for k in ("steps", "voxel_size_nm",
                                                                       "n_calibration_hulls")},
                               twin_parameters={"voxel_size_nm": SIZES["voxel_size_nm"]},
                               timeout_s=900)
    recs = flow["descriptors"]
    twins = {k: np.array([np.nan if r.get(k) is None else r[k] for r in recs], float)
             for k in bench.KEYS_3D + bench.KEYS_2D}
    return {"scene": scene, "flow": flow, "truth": truth, "twins": twins,
            "lowres": bench.lowres_scores(scene, flow["lowres_segmentation"]),
            "chain": bench.compare(twins, truth, bench.measured_columns(flow["lowres_segmentation"]))}


def test_lowres_particles_found_with_their_true_area(outcome):
    lo = outcome["lowres"]
    assert lo["n_accepted"] >= 0.8 * lo["n_isolated"], lo
    assert lo["precision"] >= 0.9 and lo["recall"] >= 0.8, lo
    assert 0.9 <= lo["area_ratio_median"] <= 1.1, lo


@pytest.mark.xfail(strict=True, reason=(
    "known open failure of issue 9 (docs/truth.md): on this family's phase-contrast image the "
    "r_sphere estimator reads ~3.6 nm for 1.6 nm and delta runs to the bracket's top (flagged); "
    "strict: the mark must go when the calibration meets these bounds"))
def test_model_calibrated_without_manual_step(outcome):
    model = outcome["flow"]["model"]
    assert model["status"] == "succeeded", model["status"]
    # quick sizes: a factor-of-two band around the truth (1.6 nm, 1.0 nm); still fails on a
    # calibration pinned at the bracket's lower end (0.02 nm) or a rejected HR particle
    assert 0.8 <= model["r_sphere_nm"] <= 3.2, model["r_sphere_nm"]
    assert 0.25 <= model["delta_nm"] <= 2.5, model["delta_nm"]


def test_twins_keep_size_and_surface_of_the_truth(outcome):
    c = outcome["chain"]
    assert c["n_model"] == SIZES["twins"]
    assert 0.75 <= c["median_ratio_volume_nm3"] <= 1.33, c
    assert 0.75 <= c["median_ratio_surface_area_nm2"] <= 1.33, c
    assert 0.8 <= c["median_ratio_specific_surface_per_nm"] <= 1.25, c
    assert 0.9 <= c["median_ratio_sphericity"] <= 1.1, c
    # the twins' projected areas against the measured particles: same distribution up to
    # the sampling noise of 24 twins (KS 95 % critical value ~0.3 here)
    assert c["ks_measured_area_nm2"] <= 0.45, c
