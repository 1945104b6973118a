"""Benchmark: low-resolution segmentation + radius functions on a 4096 x 4096 synthetic scene.

Times, on one image with ~1,000 particles (``stereotwin.synthetic.render_lowres_scene``),
side by side in one run:

* StereoTwin: ``segment_lowres`` (Otsu, classification of every component, vectorised over
  components) followed by ``radial.radius_functions`` (kappa = 1024) of all accepted
  particles in one call;
* (a) the plain per-particle baseline computing the same outputs: the same whole-image
  stages (``segmentation._pipeline._prepare``: smoothing, Otsu, polarity, local background, holes,
  labels, touching test), then a Python loop over ``skimage.measure.regionprops`` that
  classifies each region on its own crop (region image, its own distance transform,
  h-maxima, convex hull, star rays, neighbour ring, thickness fit: the per-component
  functions of ``stereotwin.segmentation``) and computes the radius function of each
  accepted region with a per-particle ``radial.radius_function`` call. The bench checks
  that labels, every accept/reject decision and the radius functions agree;
* (b) the peer ParticleSpy (PyPI ``particlespy``), installed by this script into its own
  virtual environment under ``bench/out/`` (never a project dependency), run in a
  subprocess on the same image: its segmentation ``segptcls.process`` on the whole image
  (threshold + clear_border + remove_small_objects: no classification), and its
  per-particle ``particle_analysis`` on a 1024 x 1024 crop (it allocates whole-image arrays
  per particle, so the whole image would take far too long), reported per particle.

Ratios are ``time of the other method / time of StereoTwin`` (> 1: StereoTwin is faster).
Each of StereoTwin and (a) runs ``--repeats`` times, interleaved; the table shows the
fastest run of each and lists all of them.

Usage: ``.venv/bin/python bench/bench_segmentation.py [--size 4096] [--particles 1000]``.
"""

from __future__ import annotations

import argparse
import inspect
import json
import math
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
t, c = time.perf_counter(), time.process_time()
labels = segptcls.process(sig, params)
res["segment_s"] = time.perf_counter() - t
res["segment_cpu_s"] = time.process_time() - c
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


def _classify_regionprops_loop(m):
    """Baseline classification: one Python iteration per ``regionprops`` region.

    ``m`` holds the keyword arguments of ``segmentation._classify._measure`` (labels, images, levels
    and thresholds). Each region is measured on its own crop with the per-component
    functions, in the frame ``segmentation._classify._measure`` documents (bounding box padded by
    1 + gap), and gets a ``ParticleRecord`` built by the same rules.
    """
    from scipy import ndimage as ndi
    from skimage.measure import regionprops
    from stereotwin import segmentation as S
    from stereotwin.segmentation import _measures

    labels, img, work, bg_map = m["labels"], m["img"], m["work"], m["bg_map"]
    px = m["pixel_size_nm"]
    h, w = labels.shape
    gap_px = m["neighbour_gap_px"]
    gap = int(math.ceil(gap_px))
    records = []
    for reg in regionprops(labels):
        pid = reg.label
        r0, c0, r1, c1 = reg.bbox
        pr0, pc0 = max(r0 - 1 - gap, 0), max(c0 - 1 - gap, 0)
        pr1, pc1 = min(r1 + 1 + gap, h), min(c1 + 1 + gap, w)
        lab = labels[pr0:pr1, pc0:pc1]
        mk = lab == pid
        rr, cc = np.nonzero(mk)
        area = int(reg.area)
        cen = np.array([rr.mean(), cc.mean()])
        touches = r0 == 0 or c0 == 0 or r1 == h or c1 == w
        mean_int = float(img[pr0:pr1, pc0:pc1][mk].mean())
        solidity = min(1.0, area / _measures._convex_lattice_count(reg.image)) if area > 2 else 1.0
        # the region's own distance transform (padded region image)
        dist = ndi.distance_transform_edt(np.pad(reg.image, 1))
        dmax = float(dist.max())
        hdepth = max(m["core_depth_min_px"], m["core_depth_frac"] * dmax)
        n_cores = _measures._h_maxima_count(dist, hdepth)
        neck = _measures._neck_ratio(dist, hdepth) if n_cores >= 2 else 1.0
        star = _measures._star_defect(np.pad(mk, 1), cen + 1.0, m["star_rays"], 0.5)
        misfit = math.nan
        if m["thickness_model"] is not None:
            misfit = _measures._thickness_misfit(
                mk, ndi.distance_transform_edt(np.pad(mk, 1))[1:-1, 1:-1],
                work[pr0:pr1, pc0:pc1], bg_map[pr0:pr1, pc0:pc1], m["thickness_model"])
        near = float(gap_px) if _measures._has_neighbour_within(lab, pid, gap_px) else None
        flags = []
        if touches:
            flags.append("border")
        if area * px ** 2 < m["min_area_nm2"]:
            flags.append("too_small")
        touching = int(m["n_touch"][pid - 1])
        tmax = m["thickness_misfit_max"]
        neck_max = m["core_neck_ratio_max"]
        cores = n_cores >= 2 and (neck_max is None or neck < neck_max)
        if (solidity < m["solidity_min"] or cores or near is not None or touching > 0
                or (tmax is not None and misfit > tmax)):
            flags.append("agglomerate")
        if star > m["star_tolerance_px"]:
            flags.append("not_star_shaped")
        reason = flags[0] if flags else None
        a_nm2 = area * px ** 2
        records.append(S.ParticleRecord(
            id=pid, accepted=reason is None, reason=reason, auto_accepted=reason is None,
            auto_reason=reason, overridden=False, flags=tuple(flags),
            centroid_px=(float(cen[0] + pr0), float(cen[1] + pc0)), area_px=area,
            area_nm2=float(a_nm2), equivalent_radius_nm=float(math.sqrt(a_nm2 / math.pi)),
            bbox=(int(r0), int(c0), int(r1), int(c1)), touches_border=bool(touches),
            solidity=float(solidity), n_cores=int(n_cores), core_depth_px=float(hdepth),
            max_distance_px=dmax, star_defect_px=float(star), neighbour_gap_px=near,
            touching_components=touching, thickness_misfit=float(misfit),
            mean_intensity=mean_int, neck_ratio=float(neck),
        ))
    return records


def _edge_loop(prep, records):
    """Baseline edge stage (``edge='thickness'``): the per-particle fit on each crop.

    ``segmentation._edge._edge_fit_one`` on each component's crop (its bounding box grown by
    the edge margin), in two passes (the second only for components whose background ring
    is too small, with the ring statistics pooled over all crops), the same offset choice
    and growth rule (``_choose_offsets``, ``_grow``), then area, centroid, bbox and mean
    intensity of each grown region (``regionprops``) and the border rule.
    """
    import dataclasses
    from skimage.measure import regionprops
    from stereotwin.segmentation import _edge

    es = prep.get("edge_stage")
    labels = prep["labels"]
    if es is None:
        return labels, records
    h, w = labels.shape
    M = _edge._margin_px(es["max_offset_px"])
    valid = np.ones((h, w), dtype=bool)

    def crop(a, r0, c0, r1, c1, fill):
        out = np.full((r1 - r0, c1 - c0), fill, dtype=a.dtype)
        a0, b0, a1, b1 = max(r0, 0), max(c0, 0), min(r1, h), min(c1, w)
        out[a0 - r0:a1 - r0, b0 - c0:b1 - c0] = a[a0:a1, b0:b1]
        return out

    def fit(rec, pooled):
        r0, c0, r1, c1 = rec.bbox
        box = (r0 - M, c0 - M, r1 + M, c1 + M)
        lab = crop(labels, *box, 0)
        res = _edge._edge_fit_one(lab == rec.id, (lab > 0) & (lab != rec.id), crop(valid, *box, False),
                                  crop(es["raw"], *box, 1.0), crop(es["bg_map"], *box, 1.0),
                                  es["model"], es["band_px"], es["max_offset_px"], pooled, extra=True)
        return res, box

    fits = [fit(rec, (math.nan, math.nan)) for rec in records]
    rings = [f[0][4]["ring"] for f in fits]
    pooled = _edge._ring_stats(np.concatenate(rings)) if sum(r.size for r in rings) else (0.0, 0.0)
    fits = [fit(rec, pooled) if f[0][4]["n_ring"] < _edge.MIN_RING_PX else f
            for rec, f in zip(records, fits)]
    off = np.array([f[0][0] for f in fits])
    se = np.array([f[0][1] for f in fits])
    slope = np.array([f[0][2] for f in fits])
    corr = _edge._noise_correlation_area(es["raw"], es["bg_map"], labels)
    used, unc, fallback = _edge._choose_offsets(off, se * math.sqrt(corr), slope,
                                                es["max_offset_px"])
    if fallback.all():
        unc = np.full(len(records), math.nan)
    gk, gf, gd, gt = [], [], [], []
    for k, (res, box) in enumerate(fits):
        rc = res[4]["grow_rc"]
        gk.append(np.full(len(rc), k))
        gf.append((rc[:, 0] + box[0]) * w + rc[:, 1] + box[1])
        gd.append(res[4]["grow_d"])
        gt.append(res[4]["grow_tau"])
    pids = np.array([r.id for r in records], dtype=np.int64)
    grown, _, _ = _edge._grow(labels, np.concatenate(gk).astype(np.int64),
                              np.concatenate(gf).astype(np.int64), np.concatenate(gd),
                              np.concatenate(gt), pids, used)
    img = es["img"]
    px = es["pixel_size_nm"]
    out = []
    by_id = {reg.label: reg for reg in regionprops(grown)}
    for k, rec in enumerate(records):
        reg = by_id[rec.id]
        rr, cc = reg.coords[:, 0], reg.coords[:, 1]
        r0, c0, r1, c1 = reg.bbox
        touches = r0 == 0 or c0 == 0 or r1 == h or c1 == w
        flags, reason, accepted = rec.flags, rec.reason, rec.accepted
        if touches and "border" not in flags:
            flags, reason, accepted = ("border",) + tuple(flags), "border", False
        a_nm2 = reg.area * px ** 2
        out.append(dataclasses.replace(
            rec, accepted=accepted, reason=reason, auto_accepted=accepted, auto_reason=reason,
            flags=tuple(flags), area_px=int(reg.area), area_nm2=float(a_nm2),
            equivalent_radius_nm=float(math.sqrt(a_nm2 / math.pi)),
            centroid_px=(float(rr.mean()), float(cc.mean())), bbox=(int(r0), int(c0), int(r1), int(c1)),
            touches_border=bool(touches), mean_intensity=float(img[rr, cc].mean()),
            edge_offset_px=float(used[k]), edge_uncertainty_px=float(unc[k])))
    return grown, out


def _radius_loop(labels, records, kappa):
    """Baseline radius functions: one ``radial.radius_function`` call per accepted region."""
    from skimage.measure import regionprops
    from stereotwin.radial import radius_function

    accepted = {r.id for r in records if r.accepted}
    out = {}
    for reg in regionprops(labels):
        if reg.label not in accepted:
            continue
        r0, c0 = reg.bbox[:2]
        im = np.pad(reg.image, 1)
        cen = (reg.centroid[0] - r0 + 1, reg.centroid[1] - c0 + 1)
        out[reg.label] = radius_function(im, kappa=kappa, centre=cen)
    return out


class _Clock:
    """Wall-clock (perf_counter) and CPU (process_time) seconds of consecutive stages."""

    def __init__(self):
        self.wall, self.cpu = {}, {}
        self._w, self._c = time.perf_counter(), time.process_time()

    def lap(self, name):
        w, c = time.perf_counter(), time.process_time()
        self.wall[name], self.cpu[name] = w - self._w, c - self._c
        self._w, self._c = w, c


def run_stereotwin(image, ps, kappa, kw):
    """segment_lowres (= _prepare, _measure, _finish) + radius_functions, timed by stage."""
    from stereotwin.segmentation import _classify, _pipeline
    from stereotwin.radial import radius_functions

    clock = _Clock()
    prep = _pipeline._prepare(image, ps, **kw)
    clock.lap("threshold+label")
    recs = _classify._measure(**prep["measure"])
    clock.lap("classification")
    seg = _pipeline._finish(prep, recs)   # edge='thickness': the edge fits and the growth
    clock.lap("edge")
    rs = radius_functions(seg.labels, ids=seg.accepted_ids, kappa=kappa)
    clock.lap("radius")
    return seg, rs, clock


def run_loop(image, ps, kappa, kw):
    """Baseline (a): the same whole-image stages, then per-region loops."""
    from stereotwin.segmentation import _pipeline

    clock = _Clock()
    prep = _pipeline._prepare(image, ps, **kw)
    clock.lap("threshold+label")
    recs = _classify_regionprops_loop(prep["measure"])
    clock.lap("classification")
    labels, recs = _edge_loop(prep, recs)
    clock.lap("edge")
    radii = _radius_loop(labels, recs, kappa)
    clock.lap("radius")
    return labels, recs, radii, clock


def _compare(seg, rs, lab_b, recs, radii):
    """Agreement of (a) with StereoTwin: labels, decisions, fields, radius functions."""
    same_labels = bool(np.array_equal(lab_b, seg.labels))
    dec = [(p.accepted, p.reason, p.flags) for p in seg.particles]
    dec_b = [(p.accepted, p.reason, p.flags) for p in recs]
    n_diff = sum(a != b for a, b in zip(dec, dec_b)) + abs(len(dec) - len(dec_b))
    worst = 0.0
    exact = ("area_px", "bbox", "n_cores", "star_defect_px", "max_distance_px", "centroid_px",
             "touching_components", "neighbour_gap_px")
    n_exact_diff = 0
    for p, q in zip(seg.particles, recs):
        for f in exact:
            n_exact_diff += getattr(p, f) != getattr(q, f)
        for f in ("solidity", "thickness_misfit", "mean_intensity", "edge_offset_px",
                  "edge_uncertainty_px"):
            a, b = getattr(p, f), getattr(q, f)
            if not (math.isnan(a) and math.isnan(b)):
                worst = max(worst, abs(a - b) / max(abs(b), 1e-300))
    rows = {int(i): k for k, i in enumerate(rs.ids)}
    rerr = max((float(np.abs(r - rs.radii_px[rows[i]]).max()) for i, r in radii.items()),
               default=float("nan"))
    same_set = set(radii) == set(rows)
    return same_labels, n_diff, n_exact_diff, worst, rerr, same_set


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=4096)
    ap.add_argument("--particles", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--kappa", type=int, default=1024)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--crop", type=int, default=1024, help="ParticleSpy particle_analysis crop side")
    ap.add_argument("--no-particlespy", action="store_true")
    args = ap.parse_args(argv)

    from stereotwin.segmentation import segment_lowres
    from stereotwin.synthetic import render_lowres_scene

    t = time.perf_counter()
    scene = render_lowres_scene(n_particles=args.particles, shape=(args.size, args.size), seed=args.seed)
    t_render = time.perf_counter() - t
    image = np.asarray(scene.image)
    ps = float(scene.pixel_size_nm)
    print(f"scene: {image.shape[0]} x {image.shape[1]} px, {len(scene.particles)} particles, "
          f"{ps} nm/px (rendered in {t_render:.1f} s); load average {os.getloadavg()[0]:.1f} "
          f"on {os.cpu_count()} cores")

    # segment_lowres' defaults, as the keyword arguments of the private stages
    from stereotwin.segmentation import segment_lowres
    kw = {name: par.default for name, par in inspect.signature(segment_lowres).parameters.items()
          if par.kind is inspect.Parameter.KEYWORD_ONLY}

    # warm-up on a 512 x 512 crop (imports, first-call allocations) for both methods
    warm = np.ascontiguousarray(image[:512, :512])
    run_stereotwin(warm, ps, args.kappa, kw)
    run_loop(warm, ps, args.kappa, kw)

    ours_runs, loop_runs = [], []
    for _ in range(max(1, args.repeats)):
        seg, rs, c_ours = run_stereotwin(image, ps, args.kappa, kw)
        ours_runs.append(c_ours)
        lab_b, recs, radii, c_loop = run_loop(image, ps, args.kappa, kw)
        loop_runs.append(c_loop)
    # the public function gives the same segmentation as its stages
    pub = segment_lowres(image, ps)
    assert np.array_equal(pub.labels, seg.labels) and pub.to_records() == seg.to_records()

    n_comp, n_acc = len(seg.particles), len(seg.accepted_ids)
    same_labels, n_diff, n_exact_diff, worst, rerr, same_set = _compare(seg, rs, lab_b, recs, radii)
    print(f"StereoTwin: {n_comp} components, {n_acc} accepted")
    print(f"(a) vs StereoTwin: labels equal {same_labels}; accept/reject/reason/flags differ for "
          f"{n_diff} of {n_comp}; exact fields (area, bbox, centroid, cores, distance, star, "
          f"touching, neighbour) differ {n_exact_diff} times; solidity / thickness misfit / "
          f"mean intensity max rel. difference {worst:.1e}; same radius-function set {same_set}, "
          f"max |radius difference| {rerr:.1e} px")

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

    def total(t):
        return sum(t.values())

    ours = min(ours_runs, key=lambda c: total(c.wall))
    loop = min(loop_runs, key=lambda c: total(c.wall))
    T_o, T_l = total(ours.wall), total(loop.wall)
    print()
    print(f"{'method (wall-clock, fastest run)':<50}{'time [s]':>9}{'particles':>10}"
          f"{'particles/s':>12}{'ratio':>8}")

    def row(name, secs, n, ratio=""):
        rate = n / secs if secs > 0 else float("inf")
        print(f"{name:<50}{secs:>9.2f}{n:>10d}{rate:>12.0f}{ratio:>8}")

    row("StereoTwin segment_lowres + radius_functions", T_o, n_acc, "1.0x")
    row("(a) regionprops per-particle loop, same outputs", T_l, n_acc, f"{T_l / T_o:.1f}x")
    if ps_res is not None:
        s = ps_res["segment_s"]
        T_seg = ours.wall["threshold+label"] + ours.wall["classification"] + ours.wall["edge"]
        row("(b) ParticleSpy segptcls.process (whole image)", s, ps_res["segment_n"],
            f"{s / T_seg:.1f}x")
        C_seg = ours.cpu["threshold+label"] + ours.cpu["classification"] + ours.cpu["edge"]
        print(f"    (ratio against StereoTwin's segment_lowres alone, {T_seg:.2f} s; CPU time: "
              f"ParticleSpy {ps_res['segment_cpu_s']:.2f} s, StereoTwin {C_seg:.2f} s, "
              f"ratio {ps_res['segment_cpu_s'] / C_seg:.1f}x)")
        a = ps_res["analysis_s"]
        n = max(ps_res["analysis_n"], 1)
        est = a / n * n_comp
        row(f"(b) ParticleSpy particle_analysis {args.crop}^2 crop", a, ps_res["analysis_n"])
        print(f"    extrapolated to {n_comp} components: {est:.0f} s = {est / T_o:.0f}x StereoTwin "
              f"(hyperspy import {ps_res['import_s']:.1f} s not counted)")
    print()
    print(f"{'breakdown (s)':<30}{'StereoTwin':>11}{'(a) loop':>10}{'ratio':>7}"
          f"{'| CPU: ours':>12}{'(a)':>7}{'ratio':>7}")
    for k in ("threshold+label", "classification", "edge", "radius"):
        print(f"  {k:<28}{ours.wall[k]:>11.2f}{loop.wall[k]:>10.2f}"
              f"{loop.wall[k] / max(ours.wall[k], 1e-9):>6.1f}x"
              f"{ours.cpu[k]:>12.2f}{loop.cpu[k]:>7.2f}{loop.cpu[k] / max(ours.cpu[k], 1e-9):>6.1f}x")
    Co, Cl = total(ours.cpu), total(loop.cpu)
    print(f"  {'total':<28}{T_o:>11.2f}{T_l:>10.2f}{T_l / T_o:>6.1f}x{Co:>12.2f}{Cl:>7.2f}{Cl / Co:>6.1f}x")
    print("threshold+label = the same code for both (smoothing, Otsu, polarity, local background,")
    print("holes, labels, touching test); classification = solidity, distance-transform cores,")
    print("star shape, neighbour ring, thickness fit, records; edge = the thickness-edge fits")
    print(f"and growth (edge={kw['edge']!r}); radius = kappa "
          f"{args.kappa} radius functions of the {n_acc} accepted particles. CPU = process time.")
    print("all runs, total wall s (CPU s): StereoTwin "
          + ", ".join(f"{total(c.wall):.2f} ({total(c.cpu):.2f})" for c in ours_runs)
          + "; (a) " + ", ".join(f"{total(c.wall):.2f} ({total(c.cpu):.2f})" for c in loop_runs))
    print("ratio = time of the method / time of StereoTwin (> 1: StereoTwin is faster)")
    ok = same_labels and n_diff == 0 and n_exact_diff == 0 and same_set and rerr < 1e-9
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
