"""Closing and whole twins, issue 12 items 2 and 6: this code against a baseline commit.

1. **Closing** (one process, alternating rounds, best of each): the 30 nm bench
   particle's packing (r = 1.6 nm, delta = 1 nm, 0.102 nm voxels, stall rule) closed by
   ``close_packing(method="two_edt", parallel=2)`` (rasterise + two ``edt`` squared EDTs,
   the implementation before) and by the default ``method="paint"`` (painted dilation +
   the capped erosion threshold); identical voxels checked; the painted closing's two
   stages timed apart.
2. **Whole twins** (a fresh subprocess per twin, alternating old / new): ``build_twin``
   with the paper's rule (10,000 iterations) + mesh + GLB, as ``bench_twins.py`` times
   it (library imports and a warm-up twin apart), of the 30 nm and 60 nm particles, by this working tree and
   by ``stereotwin/`` at ``--baseline`` (``git archive``, :mod:`baseline_tree`); stage
   times, peak memory (``ru_maxrss`` of the subprocess: C allocations included, which
   tracemalloc misses) and whether old and new give the same voxels (descriptors equal).

Usage: ``python bench/bench_closing.py [--baseline b667f3c] [--rounds 2] [--skip-60]
[--skip-old-60] [--iterations-60 10000] [--out bench/out]``; writes
``bench_closing.{json,md}``.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from baseline_tree import ROOT, extract_package, run_worker, worker_sys_path  # noqa: E402

R_SPHERE_NM = 1.6
DELTA_NM = 1.0
VOXEL_NM = 0.102
SEED = 7
BASELINE = "b667f3c"  # the last commit before issue 12 (cKDTree packing, two-EDT closing)


def particle_radius_fn(diameter_nm: float):
    """The bench particle of ``bench_twins.py`` (same function)."""
    r0 = diameter_nm / 2.0

    def fn(d):
        x, y, z = d[..., 0], d[..., 1], d[..., 2]
        return r0 * (1.0 + 0.15 * (x * x - y * y) + 0.3 * x * y * z + 0.05 * z)

    return fn


# --------------------------------------------------------------------------------------
def worker_twin(diameter_nm: float, iterations: int, parallel: int) -> dict:
    """Subprocess: one whole twin by whatever ``stereotwin`` is first on the path."""
    worker_sys_path()
    import numpy as np

    ti = time.perf_counter()
    import fast_simplification  # noqa: F401
    import skimage.measure  # noqa: F401
    import trimesh  # noqa: F401

    import stereotwin
    from stereotwin.twins.mesh import write_glb
    from stereotwin.twins.twin import build_twin
    # a tiny twin first: compiled kernels load from numba's cache (or compile) here, once
    # per worker process as in a twin set, not inside the timed twin
    build_twin(particle_radius_fn(4.0), r_sphere_nm=R_SPHERE_NM, delta_nm=DELTA_NM,
               voxel_size_nm=0.2, seed=1, max_iterations=20)
    imports_s = time.perf_counter() - ti
    t0 = time.perf_counter()
    twin = build_twin(particle_radius_fn(diameter_nm), r_sphere_nm=R_SPHERE_NM,
                      delta_nm=DELTA_NM, voxel_size_nm=VOXEL_NM, seed=SEED,
                      max_iterations=iterations, stop_on_stall=False, parallel=parallel)
    t1 = time.perf_counter()
    mesh = twin.mesh(triangle_budget=100_000)
    with tempfile.TemporaryDirectory() as tmp:
        write_glb(mesh, Path(tmp) / "twin.glb", {"descriptors": twin.descriptors})
    t2 = time.perf_counter()
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # Linux: KiB
    return {"package": str(Path(stereotwin.__file__).parents[1]), "imports_s": imports_s,
            "total_s": t2 - t0, "stages_s": {**twin.timings_s, "mesh_glb": t2 - t1},
            "peak_rss_bytes": rss, "n_spheres": twin.packing.n_spheres,
            "iterations": twin.packing.iterations,
            "packing_backend": getattr(twin.packing, "backend", "numpy"),
            "voxels": int(np.prod(twin.voxels.shape)), "descriptors": twin.descriptors}


# --------------------------------------------------------------------------------------
def bench_closing(rounds: int) -> dict:
    import numpy as np

    from stereotwin.twins.closing import close_packing, erode_voxels, packing_grid
    from stereotwin.twins.closing import dilation_threshold_sq
    from stereotwin.twins.dilation import dilate_balls
    from stereotwin.twins.packing import pack_spheres
    from stereotwin.twins.voxels import voxelize_hull

    hull, origin = voxelize_hull(particle_radius_fn(30.0), voxel_size_nm=VOXEL_NM)
    pk = pack_spheres(hull, voxel_size_nm=VOXEL_NM, r_sphere_nm=R_SPHERE_NM,
                      origin_nm=origin, seed=SEED, stop_on_stall=True)
    c = pk.centres_nm
    close_packing(c[:4], R_SPHERE_NM, DELTA_NM, voxel_size_nm=VOXEL_NM)  # numba cache load
    t_old, t_new, t_paint, t_erode = [], [], [], []
    same = True
    for _ in range(rounds):
        t0 = time.perf_counter()
        a, _ = close_packing(c, R_SPHERE_NM, DELTA_NM, voxel_size_nm=VOXEL_NM,
                             method="two_edt", parallel=2)
        t_old.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        b, _ = close_packing(c, R_SPHERE_NM, DELTA_NM, voxel_size_nm=VOXEL_NM)
        t_new.append(time.perf_counter() - t0)
        same &= bool(np.array_equal(a, b))
        del a, b
        v = VOXEL_NM
        shape_b, origin_b = packing_grid(c, R_SPHERE_NM, v, margin_vox=1)
        pad = int(np.ceil(DELTA_NM / v)) + 1
        shape_d = tuple(s + 2 * pad for s in shape_b)
        t0 = time.perf_counter()
        d = dilate_balls((c - (origin_b - pad * v)) / v, R_SPHERE_NM / v,
                         dilation_threshold_sq(DELTA_NM / v), shape_d)
        t_paint.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        erode_voxels(d, DELTA_NM, voxel_size_nm=v, in_place=True)
        t_erode.append(time.perf_counter() - t0)
        del d
    return {"n_spheres": pk.n_spheres, "grid": list(shape_d), "two_edt_s": min(t_old),
            "paint_s": min(t_new), "speedup": min(t_old) / min(t_new), "identical": same,
            "paint_dilation_s": min(t_paint), "capped_erosion_s": min(t_erode),
            "rounds": rounds}


def bench_twins(baseline_root: Path, sizes, rounds: int, iterations: dict,
                skip_old: set) -> dict:
    script = Path(__file__).resolve()
    out = {}
    for d in sizes:
        rows = {"old": [], "new": []}
        for _ in range(rounds if d < 45 else 1):
            for who in ("old", "new"):
                if who == "old" and d in skip_old:
                    continue
                args = ["--twin", str(d), "--iterations", str(iterations[d]), "--parallel", "2"]
                rows[who].append(run_worker(script, args,
                                            baseline_root if who == "old" else None))
        best = {w: min(r, key=lambda x: x["total_s"]) for w, r in rows.items() if r}
        entry = {"diameter_nm": d, "iterations": iterations[d], **best,
                 "all_totals_s": {w: [x["total_s"] for x in r] for w, r in rows.items()}}
        if "old" in best:
            entry["speedup"] = best["old"]["total_s"] / best["new"]["total_s"]
            entry["same_twin"] = best["old"]["descriptors"] == best["new"]["descriptors"]
        out[f"{int(d)}nm"] = entry
    return out


def report(res: dict) -> str:
    c = res["closing"]
    lines = [
        f"Baseline {res['baseline']} (cKDTree packing, two-EDT closing) against this tree; "
        f"{os.cpu_count()} CPUs, load average at start {res['load_start']}, at end "
        f"{res['load_end']} (a shared machine)", "",
        "| figure | this | baseline | ratio |", "|---|---|---|---|",
        f"| closing, 30 nm packing (n={c['n_spheres']}), grid {c['grid']} | {c['paint_s']:.2f} s "
        f"(painted dilation {c['paint_dilation_s']:.2f} + capped erosion "
        f"{c['capped_erosion_s']:.2f}) | {c['two_edt_s']:.2f} s (two EDTs, 2 threads) | "
        f"{c['speedup']:.1f}x faster, identical={c['identical']} |",
    ]
    for key, t in res["twins"].items():
        new = t["new"]
        gib = new["peak_rss_bytes"] / 2**30
        if "old" in t:
            old = t["old"]
            lines.append(
                f"| {key} twin, {t['iterations']} iterations | {new['total_s']:.2f} s "
                f"({new['packing_backend']}) | {old['total_s']:.2f} s | {t['speedup']:.1f}x "
                f"faster, same twin={t['same_twin']} |")
            lines.append(f"| {key} twin peak memory (ru_maxrss) | {gib:.2f} GiB | "
                         f"{old['peak_rss_bytes'] / 2**30:.2f} GiB | "
                         f"{new['peak_rss_bytes'] / old['peak_rss_bytes']:.2f}x |")
        else:
            lines.append(f"| {key} twin, {t['iterations']} iterations | {new['total_s']:.2f} s "
                         f"({new['packing_backend']}) | - | - |")
            lines.append(f"| {key} twin peak memory (ru_maxrss) | {gib:.2f} GiB | - | - |")
    lines.append("")
    for key, t in res["twins"].items():
        for who in ("new", "old"):
            if who in t:
                st = t[who]["stages_s"]
                lines.append(f"{key} {who} stages (s): " + ", ".join(
                    f"{k} {v:.2f}" for k, v in st.items())
                    + f"; total {t[who]['total_s']:.2f} (imports {t[who]['imports_s']:.2f} "
                      f"apart); all totals {t['all_totals_s'][who]}")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--baseline", default=BASELINE)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--skip-60", action="store_true")
    ap.add_argument("--skip-old-60", action="store_true",
                    help="60 nm twin of the baseline left out (~100 s quiet, minutes loaded)")
    ap.add_argument("--iterations-60", type=int, default=10_000)
    ap.add_argument("--out", default=str(ROOT / "bench" / "out"))
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--twin", type=float, help=argparse.SUPPRESS)
    ap.add_argument("--iterations", type=int, default=10_000, help=argparse.SUPPRESS)
    ap.add_argument("--parallel", type=int, default=2, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        print(json.dumps(worker_twin(args.twin, args.iterations, args.parallel),
                         default=float))
        return 0
    sys.path.insert(0, str(ROOT))
    res = {"baseline": args.baseline, "load_start": os.getloadavg()}
    print("closing: two EDTs vs painted ...", flush=True)
    res["closing"] = bench_closing(args.rounds)
    sizes = [30.0] if args.skip_60 else [30.0, 60.0]
    print(f"whole twins {sizes} nm, old vs new ...", flush=True)
    base = extract_package(args.baseline)
    res["twins"] = bench_twins(base, sizes, args.rounds,
                               {30.0: 10_000, 60.0: args.iterations_60},
                               {60.0} if args.skip_old_60 else set())
    res["load_end"] = os.getloadavg()
    rep = report(res)
    print(rep)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "bench_closing.json").write_text(json.dumps(res, indent=1, default=float))
    (out / "bench_closing.md").write_text(rep + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
