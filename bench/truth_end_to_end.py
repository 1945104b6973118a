"""End-to-end truth check: synthetic TEM images of known bodies -> the HTTP service -> twins.

For each body family of :mod:`stereotwin.synthetic.families` (not the hull model's class):

1. a truth population of rough particles (family hull, balls of ``r_sphere`` on a solid
   core, closing ``delta``; default 2,000), with V, A (the project's voxel estimator), S,
   sphericity and the 2D descriptors of one random projection each (rasterised at
   0.678 nm/px, kappa = 128, the twin sets' own code), cached under ``--cache-dir``;
2. a fresh low-resolution bright-field scene of other particles of the same family
   (2048 x 2048 at 0.678 nm/px, 300 particles: isolated, touching, overlapping, border-cut)
   and a phase-contrast HR image of one more (``stereotwin.synthetic.hrtem``; bright field
   where that module is missing);
3. a service (uvicorn ``app.main:app`` + ``python -m worker`` on a temporary data
   directory) driven over HTTP as a lab script would, with the service's defaults: upload
   both, segment both, POST a model, POST a twin set (only ``count`` and ``seed`` are
   sent; ``--quick`` also sends sizes: fit steps, calibration hulls, voxel size);
4. per family: LR area ratio (accepted particle area / true silhouette area, matched by
   the truth label under the centroid), precision / recall of the accepted particles,
   r_sphere and delta errors, KS and median ratio of V, A, S, sphericity (twins vs the
   truth population), sphericity IQR ratio, KS of the twins' 2D descriptors against the
   measured particles and against the truth projections; and an ORACLE row: twins drawn by
   ``stereotwin.twins.draw_twins`` from the true hulls with the true r_sphere and delta
   (other packing parameters as the fitted model's), against the same truth.

Usage::

    python bench/truth_end_to_end.py [--families superellipsoid faceted ball_union]
        [--quick] [--steps N] [--twins N] [--truth N] [--voxel-size-nm V]
        [--jobs 2] [--cache-dir DIR] [--out DIR]

Writes ``truth_end_to_end.json`` and ``truth_end_to_end.md`` into ``--out`` (default
``bench/out``). The full run takes hours on two cores (truth population and 300 twins per
family); ``--quick`` is a smoke run of a few minutes per family.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import hashlib
import json
import math
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from stereotwin.synthetic.families import (  # noqa: E402
    FAMILY_NAMES, hull_of, rough_body_descriptors, rough_body_table, roughen,
)

LR_PIXEL_SIZE_NM = 0.678
HR_PIXEL_SIZE_NM = 0.102
TRUE_R_SPHERE_NM = 1.6
TRUE_DELTA_NM = 1.0
KEYS_3D = ("volume_nm3", "surface_area_nm2", "specific_surface_per_nm", "sphericity")
KEYS_2D = ("area_nm2", "circumference_nm", "d_min_nm", "d_max_nm", "elongation")
#: Version of the truth generator; part of the cache key.
TRUTH_VERSION = 2

FULL = {"shape": 2048, "particles": 300, "truth": 2000, "twins": 300, "steps": None,
        "voxel_size_nm": None, "truth_voxel_size_nm": 0.2, "n_calibration_hulls": None}
QUICK = {"shape": 1024, "particles": 80, "truth": 200, "twins": 40, "steps": 300,
         "voxel_size_nm": 0.3, "truth_voxel_size_nm": 0.3, "n_calibration_hulls": 4}
#: Seeds of the four independent draws per family (truth, LR scene bodies, HR body, images).
SEEDS = {"truth": 11, "lowres": 22, "highres": 33, "image": 44}


# --------------------------------------------------------------------------------------
# statistics
# --------------------------------------------------------------------------------------


def ks(a, b) -> float:
    """Two-sample Kolmogorov-Smirnov statistic (nan-free inputs)."""
    from scipy.stats import ks_2samp

    a = np.asarray(a, float)
    b = np.asarray(b, float)
    a, b = a[np.isfinite(a)], b[np.isfinite(b)]
    if a.size == 0 or b.size == 0:
        return float("nan")
    return float(ks_2samp(a, b).statistic)


def ks_critical_95(n: int, m: int) -> float:
    return float(1.358 * math.sqrt((n + m) / (n * m))) if n and m else float("nan")


def median_ratio(a, b) -> float:
    return float(np.nanmedian(a) / np.nanmedian(b))


def iqr(a) -> float:
    q1, q3 = np.nanpercentile(np.asarray(a, float), [25, 75])
    return float(q3 - q1)


def compare(model: dict, truth: dict, measured: dict | None = None) -> dict:
    """KS and median ratios of ``model`` columns against ``truth`` (and measured 2D)."""
    out = {"n_model": int(len(model["volume_nm3"])), "n_truth": int(len(truth["volume_nm3"]))}
    out["ks_critical_95"] = ks_critical_95(out["n_model"], out["n_truth"])
    for k in KEYS_3D:
        out[f"ks_{k}"] = ks(model[k], truth[k])
        out[f"median_ratio_{k}"] = median_ratio(model[k], truth[k])
    out["iqr_ratio_sphericity"] = iqr(model["sphericity"]) / iqr(truth["sphericity"])
    for k in KEYS_2D:
        out[f"ks_truth_{k}"] = ks(model[k], truth[k])
        if measured is not None:
            out[f"ks_measured_{k}"] = ks(model[k], measured[k])
    return out


# --------------------------------------------------------------------------------------
# truth population (cached)
# --------------------------------------------------------------------------------------


def _map(fn, items, jobs: int):
    if jobs <= 1:
        return [fn(*it) for it in items]
    import multiprocessing

    with ProcessPoolExecutor(max_workers=jobs, mp_context=multiprocessing.get_context("spawn")) as ex:
        futs = [ex.submit(fn, *it) for it in items]
        return [f.result() for f in futs]


def _truth_one(family, seed, index, v):
    return rough_body_descriptors(family, seed, index, voxel_size_nm=v,
                                  r_sphere_nm=TRUE_R_SPHERE_NM, delta_nm=TRUE_DELTA_NM,
                                  pixel_size_nm=LR_PIXEL_SIZE_NM, kappa=128)


def truth_population(family: str, n: int, *, seed: int, voxel_size_nm: float, jobs: int,
                     cache_dir: Path) -> dict:
    """Descriptor columns of ``n`` rough bodies of ``family`` (cached as .npz)."""
    key = {"family": family, "seed": seed, "n": n, "voxel_size_nm": voxel_size_nm,
           "r": TRUE_R_SPHERE_NM, "delta": TRUE_DELTA_NM, "version": TRUTH_VERSION}
    digest = hashlib.sha1(json.dumps(key, sort_keys=True).encode()).hexdigest()[:12]
    path = Path(cache_dir) / f"truth_{family}_seed{seed}_n{n}_{digest}.npz"
    if path.exists():
        with np.load(path) as z:
            return {k: z[k] for k in z.files}
    t0 = time.perf_counter()
    recs = _map(_truth_one, [(family, seed, i, voxel_size_nm) for i in range(n)], jobs)
    cols = {k: np.array([np.nan if r[k] is None else r[k] for r in recs], float) for k in recs[0]}
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, **cols)
    print(f"  truth population {family}: {n} bodies in {time.perf_counter() - t0:.0f} s -> {path}",
          flush=True)
    return cols


# --------------------------------------------------------------------------------------
# images
# --------------------------------------------------------------------------------------


def _table_one(family, seed, index, v):
    return rough_body_table(family, seed, index, voxel_size_nm=v,
                            r_sphere_nm=TRUE_R_SPHERE_NM, delta_nm=TRUE_DELTA_NM)


def make_lowres(family: str, *, shape: int, n_particles: int, voxel_size_nm: float, jobs: int):
    """A fresh LR scene of rough bodies of ``family`` (the scene generator's defaults)."""
    from stereotwin.synthetic import render_lowres_scene

    bodies = _map(_table_one, [(family, SEEDS["lowres"], i, voxel_size_nm)
                               for i in range(n_particles)], jobs)
    return render_lowres_scene(shape=(shape, shape), bodies=bodies, pixel_size_nm=LR_PIXEL_SIZE_NM,
                               seed=SEEDS["image"])


def make_highres(family: str, path: Path) -> dict:
    """Phase-contrast HR image of one rough body of ``family`` at 0.102 nm/px (bright field
    from ``render_highres_particle`` where ``stereotwin.synthetic.hrtem`` is missing)."""
    body = roughen(hull_of(family, SEEDS["highres"], 0), r_sphere_nm=TRUE_R_SPHERE_NM,
                   delta_nm=TRUE_DELTA_NM, voxel_size_nm=HR_PIXEL_SIZE_NM, seed=SEEDS["highres"])
    try:
        from stereotwin.synthetic.hrtem import render_hrtem_particle
    except ImportError:
        render_hrtem_particle = None
    if render_hrtem_particle is not None:
        hr = render_hrtem_particle(r_sphere_nm=TRUE_R_SPHERE_NM, delta_nm=TRUE_DELTA_NM,
                                   body_voxels=body.voxels, voxel_size_nm=HR_PIXEL_SIZE_NM,
                                   pixel_size_nm=HR_PIXEL_SIZE_NM, seed=SEEDS["image"])
        hr.write(path)
        mode = "phase_contrast"
    else:
        from stereotwin.synthetic import render_highres_particle, write_tiff

        hr = render_highres_particle(body.voxels, HR_PIXEL_SIZE_NM, seed=SEEDS["image"])
        write_tiff(path, hr.image, hr.pixel_size_nm)
        mode = "bright_field"
    return {"mode": mode, "shape": list(np.asarray(hr.image).shape),
            "body_volume_nm3": body.volume_nm3}


# --------------------------------------------------------------------------------------
# the service
# --------------------------------------------------------------------------------------


class Service:
    """uvicorn + one worker on a temporary data directory (as api_tests/conftest.py)."""

    def __init__(self, data_dir: Path, env_extra: dict | None = None):
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            self.port = s.getsockname()[1]
        self.data_dir = Path(data_dir)
        self.env = {**os.environ, "STEREOTWIN_DATA_DIR": str(self.data_dir),
                    "STEREOTWIN_LOG_LEVEL": "warning", **(env_extra or {})}
        self.env["PYTHONPATH"] = str(REPO) + os.pathsep + self.env.get("PYTHONPATH", "")
        self.procs: list[subprocess.Popen] = []

    @property
    def base_url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def __enter__(self):
        import httpx

        log = open(self.data_dir / "api.log", "ab")
        api = subprocess.Popen([sys.executable, "-m", "uvicorn", "app.main:app", "--host", "127.0.0.1",
                                "--port", str(self.port), "--log-level", "warning"],
                               cwd=REPO, env=self.env, stdout=log, stderr=subprocess.STDOUT)
        self.procs.append(api)
        deadline = time.monotonic() + 120
        while True:
            if api.poll() is not None:
                raise RuntimeError((self.data_dir / "api.log").read_text()[-3000:])
            try:
                if httpx.get(self.base_url + "/readyz", timeout=1).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            if time.monotonic() > deadline:
                raise RuntimeError("the API did not become ready in 120 s")
            time.sleep(0.2)
        wlog = open(self.data_dir / "worker.log", "ab")
        self.procs.append(subprocess.Popen([sys.executable, "-m", "worker"], cwd=REPO, env=self.env,
                                           stdout=wlog, stderr=subprocess.STDOUT))
        return self

    def __exit__(self, *exc):
        for p in reversed(self.procs):
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
                try:
                    p.wait(timeout=30)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()


def _check(r) -> dict:
    if r.status_code >= 400:
        raise RuntimeError(f"{r.request.method} {r.request.url.path} -> {r.status_code}: {r.text[:800]}")
    return r.json()


def _wait(client, job: dict, label: str, timeout_s: float) -> dict:
    deadline = time.monotonic() + timeout_s
    last = None
    while time.monotonic() < deadline:
        j = _check(client.get(f"/api/v1/jobs/{job['id']}"))
        if j["state"] in ("succeeded", "failed", "cancelled"):
            if j["state"] != "succeeded":
                raise RuntimeError(f"{label} ended {j['state']}: {j.get('error')}")
            return j
        if j.get("progress") != last:
            last = j.get("progress")
        time.sleep(0.5)
    raise RuntimeError(f"{label} did not finish in {timeout_s:.0f} s")


def http_flow(base_url: str, lowres: Path, highres: Path, *, twins: int, seed: int,
              model_parameters: dict, twin_parameters: dict, timeout_s: float = 6 * 3600) -> dict:
    """The lab-script flow with the service's defaults; returns the records it read."""
    import httpx

    t = {}
    with httpx.Client(base_url=base_url, timeout=120.0) as c:
        t0 = time.perf_counter()
        with open(lowres, "rb") as fh:
            lr = _check(c.post("/api/v1/images", files={"file": (lowres.name, fh)}, data={"kind": "lowres"}))
        with open(highres, "rb") as fh:
            hr = _check(c.post("/api/v1/images", files={"file": (highres.name, fh)}, data={"kind": "highres"}))
        s_lr = _check(c.post("/api/v1/segmentations", json={"image_id": lr["id"]}))
        s_hr = _check(c.post("/api/v1/segmentations", json={"image_id": hr["id"]}))
        _wait(c, s_lr["job"], "lowres segmentation", timeout_s)
        _wait(c, s_hr["job"], "highres segmentation", timeout_s)
        s_lr = _check(c.get(f"/api/v1/segmentations/{s_lr['id']}"))
        s_hr = _check(c.get(f"/api/v1/segmentations/{s_hr['id']}"))
        t["segment_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        body = {"lowres_segmentation_ids": [s_lr["id"]], "highres_segmentation_ids": [s_hr["id"]]}
        if model_parameters:
            body["parameters"] = model_parameters
        model = _check(c.post("/api/v1/models", json=body))
        _wait(c, model["job"], "fit", timeout_s)
        model = _check(c.get(f"/api/v1/models/{model['id']}"))
        t["fit_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        ts = _check(c.post(f"/api/v1/models/{model['id']}/twinsets",
                           json={"count": int(twins), "seed": int(seed), **twin_parameters}))
        _wait(c, ts["job"], "twins", timeout_s)
        ts = _check(c.get(f"/api/v1/twinsets/{ts['id']}"))
        desc = _check(c.get(f"/api/v1/twinsets/{ts['id']}/descriptors.json"))
        t["twins_s"] = time.perf_counter() - t0
    return {"lowres_segmentation": s_lr, "highres_segmentation": s_hr, "model": model,
            "twinset": ts, "descriptors": desc["data"], "timings_s": t}


# --------------------------------------------------------------------------------------
# evaluation
# --------------------------------------------------------------------------------------


def lowres_scores(scene, segmentation: dict) -> dict:
    """Precision / recall of the accepted particles and their area ratios (by label)."""
    px2 = scene.pixel_size_nm ** 2
    iso = scene.isolated_ids
    h, w = scene.labels.shape
    ratios, matched = [], set()
    false_pos = 0
    accepted = [p for p in segmentation["particles"] if p["accepted"]]
    for p in accepted:
        r, c = (int(round(v)) for v in p["centroid_px"])
        lab = int(scene.labels[min(max(r, 0), h - 1), min(max(c, 0), w - 1)])
        if lab in iso and lab not in matched:
            matched.add(lab)
            ratios.append(p["area_nm2"] / (scene.particle(lab).area_px * px2))
        else:
            false_pos += 1
    ratios = np.asarray(ratios, float)
    q = np.percentile(ratios, [10, 50, 90]) if ratios.size else [np.nan] * 3
    return {"n_particles": len(scene.particles), "n_isolated": len(iso), "n_accepted": len(accepted),
            "precision": (len(accepted) - false_pos) / max(1, len(accepted)),
            "recall": len(matched) / max(1, len(iso)),
            "area_ratio_p10": float(q[0]), "area_ratio_median": float(q[1]),
            "area_ratio_p90": float(q[2])}


def measured_columns(segmentation: dict) -> dict:
    acc = [p for p in segmentation["particles"] if p["accepted"] and p.get("descriptors")]
    return {k: np.array([p["descriptors"][k] for p in acc], float) for k in KEYS_2D}


class TrueHulls:
    """The true hulls as a duck-typed hull model for ``draw_twins`` (coefficient = index)."""

    pixel_size_nm = LR_PIXEL_SIZE_NM

    def __init__(self, family: str, seed: int, n: int):
        self.family, self.seed, self.n = family, seed, n

    def sample_coefficients_nm(self, n, seed=None):
        rng = np.random.default_rng(seed)
        return rng.integers(0, self.n, size=(int(n), 1)).astype(float)

    def radius_fn(self, coefficients):
        return hull_of(self.family, self.seed, int(np.asarray(coefficients).ravel()[0]))


def oracle_twins(family: str, model_packing: dict | None, *, count: int, seed: int,
                 voxel_size_nm: float, truth_n: int, jobs: int) -> dict:
    """Twins of the project from the true hulls with the true r_sphere and delta."""
    from stereotwin.twins import PackingParameters, draw_twins

    params = None
    if model_packing:
        try:
            params = PackingParameters.from_dict(dict(model_packing, r_sphere_nm=TRUE_R_SPHERE_NM,
                                                      delta_nm=TRUE_DELTA_NM))
        except Exception as exc:  # the record's schema may be newer than this bench
            print(f"  oracle: packing record not usable ({exc}); PackingParameters defaults",
                  flush=True)
    if params is None:
        params = PackingParameters(r_sphere_nm=TRUE_R_SPHERE_NM, delta_nm=TRUE_DELTA_NM)
    with tempfile.TemporaryDirectory() as tmp:
        ts = draw_twins(TrueHulls(family, SEEDS["truth"], truth_n), params, count=count, seed=seed,
                        voxel_size_nm=voxel_size_nm, out_dir=tmp, write_glb=False,
                        projection_pixel_size_nm=LR_PIXEL_SIZE_NM, max_workers=jobs)
        return {k: ts.column(k) for k in KEYS_3D + KEYS_2D}


def run_family(family: str, cfg: dict, args) -> dict:
    print(f"== {family}", flush=True)
    t_start = time.perf_counter()
    res = {"family": family}
    v_truth = cfg["truth_voxel_size_nm"]
    truth = truth_population(family, cfg["truth"], seed=SEEDS["truth"], voxel_size_nm=v_truth,
                             jobs=args.jobs, cache_dir=args.cache_dir)
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="truth-e2e-") as tmp:
        tmp = Path(tmp)
        scene = make_lowres(family, shape=cfg["shape"], n_particles=cfg["particles"],
                            voxel_size_nm=v_truth, jobs=args.jobs)
        from stereotwin.synthetic import write_tiff

        lr_path = Path(write_tiff(tmp / "lowres.tif", scene.image, scene.pixel_size_nm))
        hr_info = make_highres(family, tmp / "highres.tif")
        res["images"] = {"lowres_counts": {k: len(scene.ids_of_kind(k)) for k in
                                           ("isolated", "touching", "overlapping", "border")},
                         "highres": hr_info, "render_s": time.perf_counter() - t0}
        print(f"  images in {res['images']['render_s']:.0f} s: {res['images']['lowres_counts']}, "
              f"HR {hr_info['mode']}", flush=True)
        model_params = {k: v for k, v in (("steps", cfg["steps"]), ("voxel_size_nm", cfg["voxel_size_nm"]),
                                          ("n_calibration_hulls", cfg["n_calibration_hulls"]))
                        if v is not None}
        twin_params = {"voxel_size_nm": cfg["voxel_size_nm"]} if cfg["voxel_size_nm"] else {}
        data = tmp / "data"
        data.mkdir()
        with Service(data) as svc:
            flow = http_flow(svc.base_url, lr_path, tmp / "highres.tif", twins=cfg["twins"],
                             seed=args.seed, model_parameters=model_params, twin_parameters=twin_params)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / f"flow_{family}.json").write_text(json.dumps(flow, default=float))  # raw records
    res["timings_s"] = flow["timings_s"]
    res["sent"] = {"model": model_params, "twinset": {"count": cfg["twins"], "seed": args.seed, **twin_params}}
    res["lowres"] = lowres_scores(scene, flow["lowres_segmentation"])
    model = flow["model"]
    r_est, d_est = model.get("r_sphere_nm"), model.get("delta_nm")
    res["highres"] = {
        "r_sphere_nm": r_est, "delta_nm": d_est,
        "r_sphere_error": None if r_est is None else r_est / TRUE_R_SPHERE_NM - 1.0,
        "delta_error": None if d_est is None else d_est / TRUE_DELTA_NM - 1.0,
        "highres_accepted": flow["highres_segmentation"].get("accepted_ids"),
        "model_warnings": (model.get("provenance") or {}).get("warnings")
        or (model.get("packing") or {}).get("warnings"),
    }
    recs = flow["descriptors"]
    twins = {k: np.array([np.nan if r.get(k) is None else r[k] for r in recs], float)
             for k in KEYS_3D + KEYS_2D}
    measured = measured_columns(flow["lowres_segmentation"])
    res["chain"] = compare(twins, truth, measured)
    res["measured_vs_truth_2d"] = {f"ks_{k}": ks(measured[k], truth[k]) for k in KEYS_2D}
    v_twins = flow["twinset"]["voxel_size_nm"]
    t0 = time.perf_counter()
    if not args.no_oracle:
        oracle = oracle_twins(family, model.get("packing"), count=cfg["twins"], seed=args.seed,
                              voxel_size_nm=v_twins, truth_n=cfg["truth"], jobs=args.jobs)
        res["oracle"] = compare(oracle, truth, measured)
        res["timings_s"]["oracle_s"] = time.perf_counter() - t0
    res["twin_voxel_size_nm"] = v_twins
    res["truth_voxel_size_nm"] = v_truth
    res["timings_s"]["total_s"] = time.perf_counter() - t_start
    print(json.dumps({k: res[k] for k in ("lowres", "highres")}, default=float), flush=True)
    return res


# --------------------------------------------------------------------------------------
# table
# --------------------------------------------------------------------------------------


def _f(x, fmt="{:.3f}"):
    return "n/a" if x is None or (isinstance(x, float) and not math.isfinite(x)) else fmt.format(x)


def markdown(results: list[dict], meta: dict) -> str:
    lines = [f"### Truth end to end ({'QUICK mode' if meta['quick'] else 'full'}), commit "
             f"`{meta['commit']}`, {meta['date']}", "",
             f"Truth: {meta['truth']} rough bodies per family (r_sphere {TRUE_R_SPHERE_NM} nm, delta "
             f"{TRUE_DELTA_NM} nm); LR scene {meta['shape']}^2 px at {LR_PIXEL_SIZE_NM} nm/px, "
             f"{meta['particles']} particles; {meta['twins']} twins; sent: {meta['sent']}.", "",
             "| family | LR area ratio median (10-90 %) | precision / recall | r_sphere nm (err) "
             "| delta nm (err) |", "|---|---|---|---|---|"]
    for r in results:
        lo, hi = r["lowres"], r["highres"]
        lines.append(
            f"| {r['family']} | {_f(lo['area_ratio_median'])} ({_f(lo['area_ratio_p10'])}-"
            f"{_f(lo['area_ratio_p90'])}) | {_f(lo['precision'])} / {_f(lo['recall'])} "
            f"({lo['n_accepted']} accepted of {lo['n_isolated']} isolated) | "
            f"{_f(hi['r_sphere_nm'], '{:.2f}')} ({_f(hi['r_sphere_error'], '{:+.1%}')}) | "
            f"{_f(hi['delta_nm'], '{:.2f}')} ({_f(hi['delta_error'], '{:+.1%}')}) |")
    lines += ["", "3D: KS / median ratio against the truth population; sphericity IQR ratio; "
              "2D: KS of the twins' projections against the measured particles (against the "
              "truth projections in brackets).", "",
              "| family | row | V | A | S | sphericity | sph. IQR ratio | "
              + " | ".join(KEYS_2D) + " | KS 95 % |",
              "|---|---|---|---|---|---|---|" + "---|" * len(KEYS_2D) + "---|"]
    for r in results:
        for row in ("chain", "oracle"):
            c = r.get(row)
            if c is None:
                continue
            cells = [f"{_f(c[f'ks_{k}'])} / x{_f(c[f'median_ratio_{k}'])}" for k in KEYS_3D]
            two = [f"{_f(c.get(f'ks_measured_{k}'))} ({_f(c[f'ks_truth_{k}'])})" for k in KEYS_2D]
            lines.append(f"| {r['family']} | {row} | " + " | ".join(cells)
                         + f" | {_f(c['iqr_ratio_sphericity'])} | " + " | ".join(two)
                         + f" | {_f(c['ks_critical_95'])} |")
    lines += ["", "Measured LR particles vs truth projections, KS: " + "; ".join(
        f"{r['family']}: " + ", ".join(f"{k} {_f(v)}" for k, v in r["measured_vs_truth_2d"].items())
        for r in results), "", "Timings (s): " + "; ".join(
        f"{r['family']}: " + ", ".join(f"{k} {v:.0f}" for k, v in r["timings_s"].items())
        for r in results)]
    return "\n".join(lines) + "\n"


def _commit() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True,
                             timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=REPO,
                               capture_output=True, text=True, timeout=10).stdout.strip()
        return (out[:12] or "unknown") + ("+dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--families", nargs="+", default=list(FAMILY_NAMES), choices=FAMILY_NAMES)
    ap.add_argument("--quick", action="store_true", help="small sizes for a smoke run")
    ap.add_argument("--steps", type=int, default=None, help="fit steps (default: the service's; quick 300)")
    ap.add_argument("--twins", type=int, default=None, help="twins per family (300; quick 40)")
    ap.add_argument("--truth", type=int, default=None, help="truth bodies per family (2000; quick 200)")
    ap.add_argument("--particles", type=int, default=None, help="LR particles (300; quick 80)")
    ap.add_argument("--shape", type=int, default=None, help="LR image side, px (2048; quick 1024)")
    ap.add_argument("--voxel-size-nm", type=float, default=None,
                    help="voxel size sent for the calibration and the twins (default: the service's; quick 0.3)")
    ap.add_argument("--truth-voxel-size-nm", type=float, default=None,
                    help="voxel size of the truth bodies and the LR scene bodies (0.2; quick 0.3)")
    ap.add_argument("--seed", type=int, default=0, help="twin set seed")
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--no-oracle", action="store_true")
    ap.add_argument("--cache-dir", type=Path, default=REPO / "bench" / "out" / "truth_cache")
    ap.add_argument("--out", type=Path, default=REPO / "bench" / "out")
    args = ap.parse_args(argv)
    # a SIGTERM unwinds (so the service processes are stopped by Service.__exit__)
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    cfg = dict(QUICK if args.quick else FULL)
    for k in ("steps", "twins", "truth", "particles", "shape", "voxel_size_nm", "truth_voxel_size_nm"):
        if getattr(args, k) is not None:
            cfg[k] = getattr(args, k)
    meta = {"commit": _commit(), "date": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
            "quick": bool(args.quick), "config": cfg, "seeds": SEEDS,
            "load_start": os.getloadavg()[0], **{k: cfg[k] for k in ("truth", "shape", "particles", "twins")}}
    meta["sent"] = {k: cfg[k] for k in ("steps", "voxel_size_nm", "n_calibration_hulls") if cfg[k] is not None} or "nothing but count/seed"
    results = [run_family(f, cfg, args) for f in args.families]
    meta["load_end"] = os.getloadavg()[0]
    args.out.mkdir(parents=True, exist_ok=True)
    name = "truth_end_to_end_quick" if args.quick else "truth_end_to_end"
    (args.out / f"{name}.json").write_text(json.dumps({"meta": meta, "results": results}, indent=1, default=float))
    md = markdown(results, meta)
    (args.out / f"{name}.md").write_text(md)
    print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
