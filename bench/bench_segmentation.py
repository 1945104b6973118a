"""Benchmark: low-resolution segmentation + radius functions on a 4096 x 4096 synthetic scene.

Times, on one image with ~1,000 particles (``stereotwin.synthetic.render_lowres_scene``):

* StereoTwin: ``segment_lowres`` (Otsu, classification of every component) followed by
  ``radial.radius_functions`` (kappa = 1024) of all accepted particles;
* (a) a plain per-particle loop over ``skimage.measure.regionprops`` computing the same
  outputs (label, per-region image, centroid, area, solidity, bbox, and the radius function
  of each region with a per-particle call), after the same threshold / fill / label;
* (b) the peer ParticleSpy (PyPI ``particlespy``), installed by this script into its own
  virtual environment under ``bench/out/`` (never a project dependency), run in a
  subprocess on the same image: its segmentation ``segptcls.process`` on the whole image,
  and its per-particle ``particle_analysis`` on a 1024 x 1024 crop (it allocates whole-image
  arrays per particle, so the whole image would take far too long), reported per particle.

Usage: ``.venv/bin/python bench/bench_segmentation.py [--size 4096] [--particles 1000]``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

OUT = ROOT / "bench" / "out"
PS_VENV = OUT / "particlespy-venv"

PS_SCRIPT = r'''
import json, sys, time, warnings
warnings.filterwarnings("ignore")
import numpy as np
t0 = time.perf_counter()
import hyperspy.api as hs
from particlespy import segptcls
from particlespy.particle_analysis import parameters, particle_analysis
t_import = time.perf_counter() - t0
img = np.load(sys.argv[1])
crop = int(sys.argv[2])
dark = sys.argv[3] == "dark"
res = {"import_s": t_import}
params = parameters()
# particles dark in bright field: ParticleSpy thresholds "data > t", so invert
params.generate(threshold="otsu", invert=dark, gaussian=1, min_size=20)
sig = hs.signals.Signal2D(img.astype(np.float64))
t = time.perf_counter()
labels = segptcls.process(sig, params)
res["segment_s"] = time.perf_counter() - t
res["segment_n"] = int(len(np.unique(labels)) - 1)
sub = hs.signals.Signal2D(img[:crop, :crop].astype(np.float64))
sub.axes_manager[0].scale = sub.axes_manager[1].scale = 1.0
t = time.perf_counter()
plist = particle_analysis(sub, params)
res["analysis_s"] = time.perf_counter() - t
res["analysis_n"] = len(plist.list)
print("RESULT " + json.dumps(res))
'''


def _ensure_particlespy() -> tuple[Path | None, str]:
    """Create bench/out/particlespy-venv with particlespy; return (python, message)."""
    py = PS_VENV / "bin" / "python"
    if py.exists():
        ok = subprocess.run([str(py), "-c", "import particlespy"], capture_output=True)
        if ok.returncode == 0:
            return py, "reused bench/out/particlespy-venv"
    OUT.mkdir(parents=True, exist_ok=True)
    try:
        subprocess.run([sys.executable, "-m", "venv", str(PS_VENV)], check=True,
                       capture_output=True, timeout=300)
        r = subprocess.run([str(py), "-m", "pip", "install", "-q", "particlespy"],
                           capture_output=True, text=True, timeout=1200)
    except (subprocess.SubprocessError, OSError) as exc:
        return None, f"could not create the ParticleSpy venv: {exc}"
    if r.returncode != 0:
        tail = r.stderr.strip().splitlines()[-1] if r.stderr.strip() else ""
        return None, f"pip install particlespy failed; skipping ParticleSpy ({tail})"
    return py, "installed particlespy into bench/out/particlespy-venv"


def _threshold_labels(image, seg_params):
    """Smoothing, Otsu, polarity, holes filled, 8-connected labels (as segment_lowres)."""
    from scipy import ndimage as ndi
    from skimage.filters import threshold_otsu
    from skimage.measure import label

    sm = ndi.gaussian_filter(image.astype(np.float32), seg_params["smoothing_sigma_px"], mode="nearest")
    if seg_params["polarity"] == "bright":
        sm = -sm
    fg = sm < threshold_otsu(sm, nbins=256)
    fg = ndi.binary_fill_holes(fg)
    return label(fg, connectivity=2)


def regionprops_loop(image, pixel_size_nm, seg_params, kappa):
    """Baseline (a): same threshold, then a per-particle loop over regionprops.

    Outputs per region: label, region image, centroid, area; for regions inside the image and
    at least ``min_area_nm2`` large, the radius function (one call per particle).
    """
    from skimage.measure import regionprops
    from stereotwin.radial import radius_function

    lab = _threshold_labels(image, seg_params)
    h, w = lab.shape
    out = []
    for reg in regionprops(lab):
        r0, c0, r1, c1 = reg.bbox
        border = r0 == 0 or c0 == 0 or r1 == h or c1 == w
        keep = (not border) and reg.area * pixel_size_nm ** 2 >= seg_params["min_area_nm2"]
        rec = {"label": reg.label, "image": reg.image, "centroid": reg.centroid,
               "area": reg.area, "bbox": reg.bbox, "accepted": keep}
        if keep:
            im = np.pad(reg.image, 1)
            cen = (reg.centroid[0] - r0 + 1, reg.centroid[1] - c0 + 1)
            rec["radii"] = radius_function(im, kappa=kappa, centre=cen)
        out.append(rec)
    return lab, out


def vectorised_same_outputs(image, pixel_size_nm, seg_params, kappa):
    """The outputs of (a), StereoTwin-style: find_objects + one vectorised radius call."""
    from scipy import ndimage as ndi
    from stereotwin.radial import radius_functions

    lab = _threshold_labels(image, seg_params)
    h, w = lab.shape
    slices = ndi.find_objects(lab)
    images = [lab[sl] == k + 1 for k, sl in enumerate(slices)]
    r0 = np.array([sl[0].start for sl in slices]); r1 = np.array([sl[0].stop for sl in slices])
    c0 = np.array([sl[1].start for sl in slices]); c1 = np.array([sl[1].stop for sl in slices])
    area = np.bincount(lab.ravel(), minlength=len(slices) + 1)[1:]
    keep = (r0 > 0) & (c0 > 0) & (r1 < h) & (c1 < w) & (area * pixel_size_nm ** 2 >= seg_params["min_area_nm2"])
    ids = np.flatnonzero(keep) + 1
    rs = radius_functions(lab, ids=ids, kappa=kappa)  # centres of mass = centroids
    return lab, images, rs


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=4096)
    ap.add_argument("--particles", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--kappa", type=int, default=1024)
    ap.add_argument("--crop", type=int, default=1024, help="ParticleSpy particle_analysis crop side")
    ap.add_argument("--no-particlespy", action="store_true")
    args = ap.parse_args(argv)

    from stereotwin.radial import radius_functions
    from stereotwin.segmentation import segment_lowres
    from stereotwin.synthetic import render_lowres_scene

    t = time.perf_counter()
    scene = render_lowres_scene(n_particles=args.particles, shape=(args.size, args.size), seed=args.seed)
    t_render = time.perf_counter() - t
    image = np.asarray(scene.image)
    ps = float(scene.pixel_size_nm)
    print(f"scene: {image.shape[0]} x {image.shape[1]} px, {len(scene.particles)} particles, "
          f"{ps} nm/px (rendered in {t_render:.1f} s)")

    # warm-up on a 512 x 512 crop (imports, first-call allocations) for both methods
    warm = image[:512, :512]
    _ws = segment_lowres(warm, ps)
    if _ws.accepted_ids:
        radius_functions(_ws.labels, ids=_ws.accepted_ids, kappa=args.kappa)
    regionprops_loop(warm, ps, dict(_ws.parameters), args.kappa)
    vectorised_same_outputs(warm, ps, dict(_ws.parameters), args.kappa)

    # --- StereoTwin
    t0 = time.perf_counter()
    seg = segment_lowres(image, ps)
    t1 = time.perf_counter()
    rs = radius_functions(seg.labels, ids=seg.accepted_ids, kappa=args.kappa)
    t2 = time.perf_counter()
    n_comp = len(seg.particles)
    n_acc = len(seg.accepted_ids)
    ours = t2 - t0
    print(f"StereoTwin: {n_comp} components, {n_acc} accepted; segment {t1 - t0:.2f} s, "
          f"radius functions {t2 - t1:.2f} s")

    # --- (a) regionprops loop, and the same outputs vectorised
    p = dict(seg.parameters)
    t0 = time.perf_counter()
    lab_b, recs = regionprops_loop(image, ps, p, args.kappa)
    base = time.perf_counter() - t0
    t0 = time.perf_counter()
    lab_v, _imgs, rs_v = vectorised_same_outputs(image, ps, p, args.kappa)
    vec = time.perf_counter() - t0
    n_b_acc = sum(r["accepted"] for r in recs)
    same_labels = bool(np.array_equal(lab_b, seg.labels))
    rows_v = {int(i): k for k, i in enumerate(rs_v.ids)}
    kept = [r for r in recs if r["accepted"]]
    err = max((float(np.abs(r["radii"] - rs_v.radii_px[rows_v[r["label"]]]).max()) for r in kept), default=float("nan"))
    print(f"(a) regionprops loop: {len(recs)} regions, {n_b_acc} with radius functions, "
          f"{base:.2f} s; vectorised same outputs {vec:.2f} s; labels equal to segment_lowres': "
          f"{same_labels}; max |radius difference| loop vs vectorised: {err:.2e} px")

    # --- (b) ParticleSpy
    ps_res, ps_msg = None, "skipped (--no-particlespy)"
    if not args.no_particlespy:
        py, ps_msg = _ensure_particlespy()
        if py is not None:
            OUT.mkdir(parents=True, exist_ok=True)
            np.save(OUT / "bench_image.npy", image.astype(np.float32))
            (OUT / "particlespy_run.py").write_text(PS_SCRIPT)
            env = dict(os.environ, MPLBACKEND="Agg", OMP_NUM_THREADS="1")
            r = subprocess.run([str(py), str(OUT / "particlespy_run.py"), str(OUT / "bench_image.npy"),
                                str(args.crop), seg.polarity], capture_output=True, text=True,
                               timeout=1800, env=env)
            line = [x for x in r.stdout.splitlines() if x.startswith("RESULT ")]
            if r.returncode == 0 and line:
                ps_res = json.loads(line[-1][7:])
            else:
                ps_msg = "ParticleSpy run failed: " + (r.stderr.strip().splitlines() or ["?"])[-1]
    print(f"(b) ParticleSpy: {ps_msg}")

    # --- table
    print()
    print(f"{'method':<44}{'time [s]':>10}{'particles':>11}{'particles/s':>13}{'ratio':>9}")

    def row(name, secs, n, ratio):
        rate = n / secs if secs > 0 else float("inf")
        print(f"{name:<44}{secs:>10.2f}{n:>11d}{rate:>13.0f}{ratio:>9}")

    row("StereoTwin segment + radius (accepted)", ours, n_acc, "1.0x")
    row("(a) regionprops per-particle loop", base, n_b_acc, f"{base / ours:.1f}x")
    row("    same outputs, vectorised (find_objects)", vec, len(rs_v), f"{vec / ours:.1f}x")
    print(f"    like for like (label, region image, centroid, radius function): "
          f"loop / vectorised = {base / vec:.1f}x")
    if ps_res is not None:
        s = ps_res["segment_s"]
        row("(b) ParticleSpy segptcls.process (whole)", s, ps_res["segment_n"],
            f"{s / ours:.1f}x")
        a = ps_res["analysis_s"]
        n = max(ps_res["analysis_n"], 1)
        est = a / n * n_comp
        row(f"(b) ParticleSpy particle_analysis {args.crop}^2", a, ps_res["analysis_n"], "")
        print(f"    ParticleSpy per-particle analysis extrapolated to {n_comp} components: "
              f"{est:.0f} s = {est / ours:.0f}x StereoTwin (import of hyperspy {ps_res['import_s']:.1f} s not counted)")
    print("ratio = time of the method / time of StereoTwin (segment + radius functions)")
    print("StereoTwin classifies every component (solidity, distance-transform cores, star")
    print("shape, touching test, thickness test, local background); (a) computes only label,")
    print("region image, centroid, area and the radius function; ParticleSpy's process() is")
    print("threshold + clear_border + remove_small_objects only.")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
