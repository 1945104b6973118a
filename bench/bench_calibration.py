"""Benchmark of the packing calibration (stereotwin.twins.calibrate_packing, paper §2.4).

The calibration at the service's defaults (:data:`stereotwin.config.CALIBRATION_DEFAULTS`:
4 hulls, seed 0, 0.102 nm voxels; everything else ``calibrate_packing``'s defaults) on a
realistic problem: hulls of the reference random field (median radius 12 nm, the recovery
experiment's) and high-resolution masks that are true silhouettes of closed packings of
such hulls with a known truth (r = 1.6 nm, delta = 0.8 nm; 2 particles x 3 axes).

Each setting runs in its own subprocess (:mod:`baseline_tree`), alternating:

* ``old``: the package at ``--against`` (default b667f3c, before issue 12: fixed 4 hulls x
  3 views per step, EDT closings, cKDTree packing);
* ``fixed``: the working tree with the fixed average and no shortcut (``min_hulls =
  n_hulls``, ``monotone_shortcut=False``): the new closing / packing kernels alone;
* ``new``: the working tree's defaults (sequential hulls, monotone shortcut).

``--equivalence`` instead calibrates smaller particles (median radius ``--radius``, default
6 nm) for ``--seeds`` calibration seeds with ``old`` and ``new`` and prints delta per seed:
the new rule must give the same delta within the seeds' own spread.

Results go to ``bench/out/bench_calibration*.json``. Usage::

    python bench/bench_calibration.py [--against b667f3c] [--rounds 1] [--settings old fixed new]
    python bench/bench_calibration.py --equivalence [--seeds 6] [--radius 6]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, os.environ.get("STEREOTWIN_BENCH_ROOT") if "--worker" in sys.argv
                else str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

TRUE_R_NM, TRUE_DELTA_NM, V = 1.6, 0.8, 0.102


class ReferenceHulls:
    """The reference random field as a duck-typed hull model (coefficients in nm)."""

    def __init__(self, median_radius_nm: float = 12.0):
        from stereotwin.hull.reference import CorrelatedHullField

        self.field = CorrelatedHullField(median_radius_nm=median_radius_nm)

    def sample_coefficients_nm(self, n, seed):
        return self.field.sample_coefficients_nm(n, seed)

    def radius_nm(self, coefficients_nm, directions):
        import torch

        from stereotwin.hull.harmonics import real_sph_harm

        y = real_sph_harm(torch.as_tensor(np.asarray(directions, float).reshape(-1, 3)))
        return (torch.as_tensor(np.atleast_2d(coefficients_nm)) @ y.t()).numpy()


def truth_masks(median_radius_nm: float, n_particles: int, seed: int) -> list:
    """True silhouettes (3 axes) of closed packings of reference hulls with the truth."""
    from stereotwin.twins.calibration import hull_radius_table
    from stereotwin.twins.closing import close_packing
    from stereotwin.twins.packing import pack_spheres
    from stereotwin.twins.projection import random_rotation
    from stereotwin.twins.virtual_views import rotate_zyx
    from stereotwin.twins.voxels import voxelize_hull

    model, masks = ReferenceHulls(median_radius_nm), []
    for k in range(n_particles):
        c = model.sample_coefficients_nm(1, seed + k)[0]
        hull, origin = voxelize_hull(hull_radius_table(model, c), voxel_size_nm=V)
        pk = pack_spheres(hull, voxel_size_nm=V, r_sphere_nm=TRUE_R_NM, origin_nm=origin,
                          seed=seed + 100 + k, max_iterations=300)
        centres = rotate_zyx(pk.centres_nm, random_rotation(np.random.default_rng(seed + k)))
        closed, _ = close_packing(centres, TRUE_R_NM, TRUE_DELTA_NM, voxel_size_nm=V)
        masks += [closed.any(axis=a) for a in range(3)]
    return masks


def calibrate(masks_path: str, setting: str, radius_nm: float, seed: int) -> dict:
    """One calibration at the service's defaults (worker side)."""
    import inspect

    from stereotwin.config import CALIBRATION_DEFAULTS
    from stereotwin.twins import calibrate_packing

    data = np.load(masks_path)
    masks = [(data[k], V) for k in sorted(data.files)]
    kw = dict(CALIBRATION_DEFAULTS, seed=seed)
    if setting == "fixed":
        kw.update(min_hulls=kw["n_hulls"], monotone_shortcut=False)
    kw = {k: v for k, v in kw.items() if k in inspect.signature(calibrate_packing).parameters}
    t0, c0 = time.perf_counter(), time.process_time()
    p = calibrate_packing(ReferenceHulls(radius_nm), masks, **kw)
    steps = [e for e in p.bisection_trace if isinstance(e.get("step"), int)]
    return {"wall_s": time.perf_counter() - t0, "cpu_s": time.process_time() - c0,
            "delta_nm": p.delta_nm, "r_sphere_nm": p.r_sphere_nm,
            "gamma_measured": p.gamma_measured, "gamma_simulated": p.gamma_simulated,
            "n_closings": getattr(p, "n_closings", sum(4 for _ in steps)),
            "hulls_per_step": [e.get("n_hulls_used", 4) for e in steps],
            "deltas": [e["delta_nm"] for e in steps],
            "implied": [e.get("implied_by_nm") for e in steps],
            "load": os.getloadavg()[0], "kwargs": kw}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--against", default="b667f3c")
    ap.add_argument("--rounds", type=int, default=1)
    ap.add_argument("--settings", nargs="+", default=["old", "fixed", "new"],
                    choices=["old", "fixed", "new"])
    ap.add_argument("--equivalence", action="store_true")
    ap.add_argument("--seeds", type=int, default=6)
    ap.add_argument("--radius", type=float, default=None,
                    help="median hull radius, nm (default 12; 6 with --equivalence)")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--masks", help=argparse.SUPPRESS)
    ap.add_argument("--setting", help=argparse.SUPPRESS)
    ap.add_argument("--seed", type=int, default=0, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    radius = args.radius or (6.0 if args.equivalence else 12.0)
    if args.worker:
        print(json.dumps(calibrate(args.masks, args.setting, radius, args.seed)))
        return 0

    from baseline_tree import extract_package, run_worker

    old_root = extract_package(args.against)
    script = Path(__file__).resolve()
    tmp = Path(tempfile.mkdtemp(prefix="bench-calibration-"))
    masks_path = tmp / "masks.npz"
    masks = truth_masks(radius, 2, seed=500)
    np.savez(masks_path, **{f"m{i:02d}": m for i, m in enumerate(masks)})
    print(f"truth: {len(masks)} silhouettes of reference hulls (median R {radius:g} nm), "
          f"r = {TRUE_R_NM} nm, delta = {TRUE_DELTA_NM} nm, {V} nm; load {os.getloadavg()[0]:.1f}",
          flush=True)

    def run(setting, seed):
        res = run_worker(script, ["--masks", str(masks_path), "--setting", setting,
                                  "--seed", str(seed), "--radius", str(radius)],
                         old_root if setting == "old" else None)
        print(f"  {setting:<6} seed {seed}: {res['wall_s']:7.1f} s wall, {res['cpu_s']:7.1f} s CPU, "
              f"delta {res['delta_nm']:.4f} nm, closings {res['n_closings']}, hulls/step "
              f"{res['hulls_per_step']}, load {res['load']:.1f}", flush=True)
        return res

    out = Path(__file__).resolve().parent / "out"
    out.mkdir(exist_ok=True)
    if args.equivalence:
        runs = {"old": [], "new": []}
        for seed in range(args.seeds):  # paired, alternating
            for s in ("old", "new"):
                runs[s].append(run(s, seed))
        d = {s: np.array([r["delta_nm"] for r in v]) for s, v in runs.items()}
        diff = d["new"] - d["old"]
        summary = {s: {"mean": float(v.mean()), "sd": float(v.std(ddof=1))} for s, v in d.items()}
        print(f"delta over {args.seeds} seeds: old {summary['old']['mean']:.4f} +- "
              f"{summary['old']['sd']:.4f} nm (sd), new {summary['new']['mean']:.4f} +- "
              f"{summary['new']['sd']:.4f} nm; paired new - old: mean {diff.mean():+.4f}, "
              f"identical in {int(np.sum(diff == 0))} of {args.seeds}")
        (out / "bench_calibration_equivalence.json").write_text(json.dumps(
            {"radius_nm": radius, "runs": runs, "summary": summary,
             "paired_difference_nm": diff.tolist()}, indent=2, default=float))
        return 0
    runs = {s: [] for s in args.settings}
    for _ in range(args.rounds):
        for s in args.settings:
            runs[s].append(run(s, 0))
    med = {s: {m: float(np.median([r[m] for r in v])) for m in ("wall_s", "cpu_s")}
           for s, v in runs.items()}
    for s in args.settings:
        if s != "old" and "old" in med:
            print(f"{s} vs old ({args.against}): {med['old']['wall_s'] / med[s]['wall_s']:.2f}x wall, "
                  f"{med['old']['cpu_s'] / med[s]['cpu_s']:.2f}x CPU")
    if "fixed" in med and "new" in med:
        print(f"new vs fixed (the rule alone): {med['fixed']['cpu_s'] / med['new']['cpu_s']:.2f}x CPU")
    (out / "bench_calibration.json").write_text(json.dumps(
        {"against": args.against, "radius_nm": radius, "runs": runs, "median": med}, indent=2,
        default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
