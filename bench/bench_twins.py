"""Benchmarks of stereotwin.twins; every figure is a ratio against a baseline of the same run.

1. Closing ``c_delta`` by Euclidean distance transforms vs
   ``scipy.ndimage.binary_closing`` with a digital ball (delta = 2 nm, 0.2 nm
   voxels, a ~10 nm packing; the results are checked to be identical with the
   adjunct erosion, which is the closing by the closed digital ball).
2. One packing iteration (tree-based nearest neighbour, vectorised Jacobi step)
   vs the same step with a brute-force all-pairs nearest-neighbour search, on
   the 30 nm hull at 0.102 nm (n ~ 840 spheres); the fast loop vs the plain
   loop it replaced (bit-identical, checked), and the cKDTree build + query alone
   (the floor of an iteration).
3. Wall time and peak memory (``ru_maxrss`` of a fresh subprocess) of one full
   twin (voxelise, pack 10,000 iterations, close, descriptors, mesh + GLB) of a
   30 nm and a 60 nm particle at 0.102 nm, against the budgets (3.6 s for
   30 nm, 4 GB for 60 nm; ratio and seconds over/under), with the time per
   stage, ``--parallel`` EDT threads (default 2) and the library imports timed
   apart; the 30 nm stall-rule twin is rebuilt with the plain packing loop and
   must give identical voxels and descriptors.
4. ``--equivalence``: the stall-based stopping rule against the paper's
   10,000-iteration cap on the same hulls and initial points (descriptor
   differences relative to the spread between packing seeds).
5. ``--verlet`` (alone; writes ``bench_twins_verlet.{json,md}``): Verlet neighbour lists
   (all pairs within 2r + skin, rebuilt by an exact displacement rule) against the
   per-iteration cKDTree on a recorded trajectory of the 30 nm packing: nearest-neighbour
   indices and distances compared bit for bit on every iteration, cost per iteration
   for several skins.

Usage: ``python bench/bench_twins.py [--quick] [--equivalence] [--parallel N] [--stall-60]
[--skip-60] [--out bench/out]``; ``python bench/bench_twins.py --verlet [--quick]``.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from stereotwin.twins.closing import close_voxels, rasterize_balls  # noqa: E402
from stereotwin.twins.packing import _Geometry, hull_distance_vox, pack_spheres  # noqa: E402
from stereotwin.twins.voxels import voxelize_hull  # noqa: E402

R_SPHERE_NM = 1.6  # READING item 7
DELTA_NM = 1.0
BUDGET_30_S = 3.6
BUDGET_60_BYTES = 4 * 1024**3


def particle_radius_fn(diameter_nm: float):
    """A smooth, non-convex star-shaped particle of the given mean diameter (nm)."""
    r0 = diameter_nm / 2.0

    def fn(d):
        x, y, z = d[..., 0], d[..., 1], d[..., 2]
        return r0 * (1.0 + 0.15 * (x * x - y * y) + 0.3 * x * y * z + 0.05 * z)

    return fn


def timed(fn, repeat=1):
    best = np.inf
    out = None
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best, out


# --------------------------------------------------------------------------------------
def bench_closing(quick: bool) -> dict:
    from scipy import ndimage

    v = 0.2
    delta = 2.0
    rng = np.random.default_rng(0)
    d_nm = 8.0 if quick else 10.0
    vox, origin = voxelize_hull(particle_radius_fn(d_nm), voxel_size_nm=v)
    pk = pack_spheres(vox, voxel_size_nm=v, r_sphere_nm=R_SPHERE_NM, origin_nm=origin,
                      seed=rng.integers(1 << 31), max_iterations=200)
    pad = int(np.ceil(delta / v)) + 2
    shape = tuple(s + 2 * pad for s in vox.shape)
    b = rasterize_balls((pk.centres_nm - origin) / v + pad, R_SPHERE_NM / v, shape)
    k = int(np.floor(delta / v))
    zz, yy, xx = np.mgrid[-k:k + 1, -k:k + 1, -k:k + 1]
    ball = zz**2 + yy**2 + xx**2 <= (delta / v) ** 2 + 1e-9
    t_dt, c_dt = timed(lambda: close_voxels(b, delta, voxel_size_nm=v, erosion="adjunct"), 3)
    t_paper, c_paper = timed(lambda: close_voxels(b, delta, voxel_size_nm=v), 3)
    t_sp, c_sp = timed(lambda: ndimage.binary_closing(np.pad(b, k + 1), structure=ball)
                       [k + 1:-k - 1, k + 1:-k - 1, k + 1:-k - 1], 1)
    return {
        "grid": list(shape), "voxel_size_nm": v, "delta_nm": delta, "ball_elements": int(ball.sum()),
        "edt_closing_s": t_dt, "edt_closing_paper_s": t_paper, "scipy_binary_closing_s": t_sp,
        "speedup": t_sp / t_dt, "identical_to_scipy": bool(np.array_equal(c_dt, c_sp)),
        "paper_vs_adjunct_voxels": int(np.count_nonzero(c_paper ^ c_dt)),
    }


# --------------------------------------------------------------------------------------
def _brute_force_iteration(P, geo, r):
    """One Jacobi step with an all-pairs nearest-neighbour search (the baseline)."""
    n = P.shape[0]
    sq = np.einsum("ij,ij->i", P, P)
    d2 = sq[:, None] + sq[None, :] - 2.0 * P @ P.T
    np.fill_diagonal(d2, np.inf)
    nn = np.argmin(d2, axis=1)
    nnd = np.sqrt(np.maximum(d2[np.arange(n), nn], 0.0))
    flat, idx = geo.flat_index(P)
    d = geo.dist_flat[flat]
    cand = np.flatnonzero(d < r + 1.0)
    step = np.zeros_like(P)
    near = np.zeros(n, bool)
    if cand.size:
        x = geo.nearest_outside(flat[cand], idx[cand])
        px = P[cand] - x
        close = np.einsum("ij,ij->i", px, px) < r * r
        near[cand[close]] = True
        step[cand[close]] = 0.5 * px[close]
    push = (nnd < 2 * r) & ~near
    step[push] = 0.25 * (P[push] - P[nn[push]])
    newp = P + step
    ok = geo.inside(newp)
    P[ok] = newp[ok]
    return P


def bench_packing_iteration(quick: bool) -> dict:
    v = 0.102
    vox, origin = voxelize_hull(particle_radius_fn(30.0), voxel_size_nm=v)
    dist = hull_distance_vox(vox)
    its = 100 if quick else 400
    # the jammed state: start both from a packing after 200 iterations
    pk = pack_spheres(vox, voxel_size_nm=v, r_sphere_nm=R_SPHERE_NM, origin_nm=origin, seed=1,
                      max_iterations=200, distance_vox=dist)
    t0 = time.perf_counter()
    pack_spheres(vox, voxel_size_nm=v, r_sphere_nm=R_SPHERE_NM, origin_nm=origin, seed=1,
                 max_iterations=0, distance_vox=dist)
    setup = time.perf_counter() - t0
    # the fast loop and the plain loop it replaced (the same arithmetic, bit-identical),
    # interleaved, best of 3, so that both see the same load
    per_fast, per_plain = [], []
    res = {}
    for _ in range(3):
        for upd, acc in (("jacobi", per_fast), ("jacobi_plain", per_plain)):
            t0 = time.perf_counter()
            res[upd] = pack_spheres(vox, voxel_size_nm=v, r_sphere_nm=R_SPHERE_NM,
                                    origin_nm=origin, seed=1, max_iterations=its,
                                    distance_vox=dist, update=upd)
            acc.append((time.perf_counter() - t0 - setup) / its)
    per_tree, per_plain = min(per_fast), min(per_plain)
    identical = bool(np.array_equal(res["jacobi"].centres_nm, res["jacobi_plain"].centres_nm))
    # the floor: the cKDTree build + k=2 query alone, on the same (jammed) centres
    from scipy.spatial import cKDTree

    Q = (pk.centres_nm - origin) / v
    t0 = time.perf_counter()
    for _ in range(its):
        cKDTree(Q, leafsize=16, balanced_tree=False, compact_nodes=False).query(
            Q, k=2, distance_upper_bound=2 * R_SPHERE_NM / v)
    per_query = (time.perf_counter() - t0) / its
    geo = _Geometry(vox, dist, "gradient", -origin / v)
    P = (pk.centres_nm - origin) / v
    r = R_SPHERE_NM / v
    nb = max(10, its // 10)
    t0 = time.perf_counter()
    for _ in range(nb):
        P = _brute_force_iteration(P, geo, r)
    per_brute = (time.perf_counter() - t0) / nb
    return {"n_spheres": pk.n_spheres, "iterations_timed": its,
            "tree_iteration_ms": 1e3 * per_tree, "brute_force_iteration_ms": 1e3 * per_brute,
            "plain_loop_iteration_ms": 1e3 * per_plain, "tree_query_ms": 1e3 * per_query,
            "speedup": per_brute / per_tree, "speedup_vs_plain_loop": per_plain / per_tree,
            "identical_to_plain_loop": identical,
            "tree_10k_iterations_s": 1e4 * per_tree}


# --------------------------------------------------------------------------------------
def run_one_twin(diameter_nm: float, max_iterations: int, stop_on_stall: bool,
                 parallel: int = 2, check_plain: bool = False) -> dict:
    """Child process: one full twin; prints JSON with timings and ru_maxrss.

    The libraries are imported first and timed apart (``imports_s``: paid once per worker
    process, not per twin). ``parallel`` threads for the distance transforms (the budget
    is for one twin on this 2-core machine)."""
    ti = time.perf_counter()
    import skimage.measure  # noqa: F401
    import trimesh  # noqa: F401
    import fast_simplification  # noqa: F401

    from stereotwin.twins.descriptors3d import describe_mesh
    from stereotwin.twins.mesh import write_glb
    from stereotwin.twins.twin import build_twin
    imports_s = time.perf_counter() - ti

    t0 = time.perf_counter()
    twin = build_twin(particle_radius_fn(diameter_nm), r_sphere_nm=R_SPHERE_NM,
                      delta_nm=DELTA_NM, voxel_size_nm=0.102, seed=7,
                      max_iterations=max_iterations, stop_on_stall=stop_on_stall,
                      parallel=parallel)
    t1 = time.perf_counter()
    mesh = twin.mesh(triangle_budget=100_000)
    with tempfile.TemporaryDirectory() as tmp:
        write_glb(mesh, Path(tmp) / "twin.glb", {"descriptors": twin.descriptors})
    t2 = time.perf_counter()
    md = describe_mesh(mesh)
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # Linux: KiB
    plain = None
    if check_plain:  # the same twin with the plain packing loop: must be bit-identical
        ref = build_twin(particle_radius_fn(diameter_nm), r_sphere_nm=R_SPHERE_NM,
                         delta_nm=DELTA_NM, voxel_size_nm=0.102, seed=7,
                         max_iterations=max_iterations, stop_on_stall=stop_on_stall,
                         parallel=parallel, packing_options={"update": "jacobi_plain"})
        plain = {"identical_voxels": bool(np.array_equal(ref.voxels, twin.voxels)),
                 "identical_descriptors": ref.descriptors == twin.descriptors,
                 "pack_s": ref.timings_s["pack"]}
    return {"imports_s": imports_s, "parallel": parallel, "plain_loop": plain,
        "diameter_nm": diameter_nm, "voxels": int(np.prod(twin.voxels.shape)),
        "n_spheres": twin.packing.n_spheres, "iterations": twin.packing.iterations,
        "stopped": twin.packing.stopped, "guard_rejections": twin.packing.guard_rejections,
        "moves": int(twin.packing.moved.sum()), "stages_s": {**twin.timings_s, "mesh_glb": t2 - t1},
        "total_s": t2 - t0, "peak_rss_bytes": rss, "descriptors": twin.descriptors,
        "mesh": {"triangles": int(len(mesh.faces)), **md},
    }


def bench_full_twin(diameter_nm: float, max_iterations: int, stop_on_stall: bool,
                    parallel: int = 2, check_plain: bool = False) -> dict:
    cmd = [sys.executable, str(Path(__file__).resolve()), "--twin", str(diameter_nm),
           "--iterations", str(max_iterations), "--parallel", str(parallel)] \
        + (["--stall"] if stop_on_stall else []) + (["--check-plain"] if check_plain else [])
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    res = subprocess.run(cmd, capture_output=True, text=True, env=env, check=True)
    return json.loads(res.stdout.strip().splitlines()[-1])


# --------------------------------------------------------------------------------------
def bench_equivalence(n_hulls: int, n_seeds: int, diameter_nm: float, v: float) -> dict:
    """Stall rule vs the paper's cap on the same hulls and initial points."""
    from stereotwin.twins.closing import close_packing
    from stereotwin.twins.descriptors3d import describe_voxels

    keys = ("volume_nm3", "surface_area_nm2", "specific_surface_per_nm", "sphericity")
    rows = []
    t_cap = t_stall = 0.0
    for h in range(n_hulls):
        rng = np.random.default_rng(100 + h)
        amp = rng.uniform(-0.15, 0.15, 3)

        def fn(d, amp=amp):
            x, y, z = d[..., 0], d[..., 1], d[..., 2]
            return diameter_nm / 2 * (1 + amp[0] * (x * x - y * y) + amp[1] * 3 * x * y * z
                                      + amp[2] * (z * z - 1 / 3))

        vox, origin = voxelize_hull(fn, voxel_size_nm=v)
        dist = hull_distance_vox(vox)
        for s in range(n_seeds):
            res = {}
            for rule in ("cap", "stall"):
                t0 = time.perf_counter()
                pk = pack_spheres(vox, voxel_size_nm=v, r_sphere_nm=R_SPHERE_NM,
                                  origin_nm=origin, seed=1000 * h + s, distance_vox=dist,
                                  max_iterations=10_000, stop_on_stall=(rule == "stall"))
                dt = time.perf_counter() - t0
                if rule == "cap":
                    t_cap += dt
                else:
                    t_stall += dt
                closed, _ = close_packing(pk.centres_nm, R_SPHERE_NM, DELTA_NM, voxel_size_nm=v)
                res[rule] = {**describe_voxels(closed, v), "iterations": pk.iterations}
            rows.append({"hull": h, "seed": s, **res})
    out = {"n_hulls": n_hulls, "n_seeds": n_seeds, "diameter_nm": diameter_nm,
           "voxel_size_nm": v, "time_cap_s": t_cap, "time_stall_s": t_stall,
           "speedup": t_cap / max(t_stall, 1e-9),
           "stall_iterations": [r["stall"]["iterations"] for r in rows], "descriptors": {}}
    for k in keys:
        cap = np.array([[r["cap"][k] for r in rows if r["hull"] == h] for h in range(n_hulls)])
        stall = np.array([[r["stall"][k] for r in rows if r["hull"] == h]
                          for h in range(n_hulls)])
        diff = stall - cap  # paired: same hull, same initial points
        seed_sd = float(np.sqrt(np.mean(np.var(cap, axis=1, ddof=1)))) if n_seeds > 1 else None
        out["descriptors"][k] = {
            "mean_cap": float(cap.mean()), "mean_stall": float(stall.mean()),
            "mean_paired_difference": float(diff.mean()),
            "sd_paired_difference": float(diff.std(ddof=1)) if diff.size > 1 else None,
            "sd_between_seeds": seed_sd,
            "difference_over_seed_sd": (float(diff.mean()) / seed_sd) if seed_sd else None,
        }
    return out


# --------------------------------------------------------------------------------------
def _verlet_build(P, cut):
    """Verlet list: every pair within ``cut`` (query_pairs), laid out as an (n, K) table of
    pair ids per centre, neighbours in index order (argmin ties -> lowest index)."""
    from scipy.spatial import cKDTree

    n = P.shape[0]
    pr = cKDTree(P).query_pairs(cut, output_type="ndarray")
    i, j = pr[:, 0].copy(), pr[:, 1].copy()
    m = i.size
    rows, nb = np.concatenate([i, j]), np.concatenate([j, i])
    o = np.argsort(rows * n + nb)
    rows, nb = rows[o], nb[o]
    pid = np.concatenate([np.arange(m), np.arange(m)])[o]
    cnt = np.bincount(rows, minlength=n)
    col = np.arange(rows.size) - (np.cumsum(cnt) - cnt)[rows]
    K = max(int(cnt.max()) if n else 1, 1)
    PID = np.full((n, K), m, np.intp)
    PID[rows, col] = pid
    NB = np.full((n, K), n, np.intp)
    NB[rows, col] = nb
    return i, j, PID, NB, P.copy()


def _verlet_nn(P, L, two_r):
    """Closest other centre within 2r from the list, in the tree's output convention
    (index n, distance inf beyond 2r); the same floating-point formula as cKDTree
    (dz^2 + dy^2 + dx^2, then sqrt), so the distances are bit-identical."""
    i, j, PID, NB, _ = L
    n = P.shape[0]
    z, y, x = P[:, 0], P[:, 1], P[:, 2]
    dz, dy, dx = z[i] - z[j], y[i] - y[j], x[i] - x[j]
    d2 = dz * dz
    d2 += dy * dy
    d2 += dx * dx
    D = np.append(d2, np.inf)[PID]
    am = D.argmin(axis=1)
    ar = np.arange(n)
    nnd = np.sqrt(D[ar, am])
    nn = NB[ar, am]
    far = ~(nnd < two_r)
    nn[far] = n
    nnd[far] = np.inf
    return nn, nnd


def bench_verlet(quick: bool) -> dict:
    """Verlet neighbour lists against the per-iteration cKDTree, on a recorded trajectory
    of the 30 nm packing (843 centres): exactness (indices and distances bit-identical to
    the tree on every iteration) and the cost per iteration for several skins.

    Rebuild rules: ``"global"`` rebuilds when the two largest displacements since the last
    build sum to more than the skin (then no pair closer than 2r can be missing);
    ``"partial"`` instead re-queries a fresh tree for the centres ``i`` with
    ``disp_i + max disp > skin`` (the only ones that can miss a neighbour; exact too) and
    rebuilds only when they exceed 30% of the centres."""
    from scipy.spatial import cKDTree

    from stereotwin.twins.packing import _jacobi, _uniform_points

    v = 0.102
    vox, origin = voxelize_hull(particle_radius_fn(30.0), voxel_size_nm=v)
    dist = hull_distance_vox(vox)
    geo = _Geometry(vox, dist, "gradient", -origin / v)
    r = R_SPHERE_NM / v
    two_r = 2 * r
    n = int(round(3 * vox.sum() * v**3 / (4 * np.pi * R_SPHERE_NM**3)))
    P = _uniform_points(vox, n, np.random.default_rng(1))
    warm, its = (200, 200) if quick else (300, 700)
    traj = [P.copy()]
    for _ in range(warm + its):  # the packing's own Jacobi loop, one iteration at a time
        P = _jacobi(P, geo, r, 1, False, 100, 0.01)[0]
        traj.append(P.copy())
    T = np.array(traj)
    step = np.linalg.norm(T[warm + 1:] - T[warm:-1], axis=2) / r

    def tree_nn(Q):
        dd, ii = cKDTree(Q, leafsize=16, balanced_tree=False, compact_nodes=False).query(
            Q, k=2, distance_upper_bound=two_r)
        return ii[:, 1], dd[:, 1]

    ref = [tree_nn(T[k]) for k in range(warm + 1, warm + its + 1)]
    t_tree = []
    for _ in range(3):
        t0 = time.perf_counter()
        for k in range(warm + 1, warm + its + 1):
            tree_nn(T[k])
        t_tree.append((time.perf_counter() - t0) / its)

    def run(s, rule):
        L = _verlet_build(T[warm], two_r + s)
        builds, requeried, mismatch = 1, 0, 0
        t0 = time.perf_counter()
        out = []
        for k in range(warm + 1, warm + its + 1):
            Q = T[k]
            disp = np.linalg.norm(Q - L[4], axis=1)
            if rule == "global":
                if np.partition(disp, n - 2)[-2:].sum() > s:
                    L = _verlet_build(Q, two_r + s)
                    builds += 1
                out.append(_verlet_nn(Q, L, two_r))
                continue
            A = np.flatnonzero(disp + disp.max() > s)
            if A.size > 0.3 * n:
                L = _verlet_build(Q, two_r + s)
                builds += 1
                A = A[:0]
            nn, nnd = _verlet_nn(Q, L, two_r)
            if A.size:
                requeried += A.size
                dd, ii = cKDTree(Q, leafsize=16, balanced_tree=False,
                                 compact_nodes=False).query(Q[A], k=2,
                                                            distance_upper_bound=two_r)
                self0 = ii[:, 0] == A
                nn[A] = np.where(self0, ii[:, 1], ii[:, 0])
                nnd[A] = np.where(self0, dd[:, 1], dd[:, 0])
            out.append((nn, nnd))
        dt = (time.perf_counter() - t0) / its
        for (a, b), (c, d) in zip(out, ref):
            mismatch += not (np.array_equal(a, c) and np.array_equal(b, d))
        return {"skin_over_r": s / r, "rule": rule, "iteration_ms": 1e3 * dt,
                "builds": builds, "iterations_per_build": its / builds,
                "requeried_per_iteration": requeried / its,
                "pairs": int(len(cKDTree(T[warm + its]).query_pairs(two_r + s))),
                "mismatching_iterations": mismatch}

    rows = [run(s * r, "global") for s in (1.0, 1.5, 2.0, 2.5, 3.0)]
    rows += [run(s * r, "partial") for s in (1.5, 2.0)]
    L = _verlet_build(T[-1], two_r + 1.5 * r)
    t0 = time.perf_counter()
    for _ in range(20):
        _verlet_build(T[-1], two_r + 1.5 * r)
    t_build = (time.perf_counter() - t0) / 20
    t0 = time.perf_counter()
    for _ in range(200):
        _verlet_nn(T[-1], L, two_r)
    t_eval = (time.perf_counter() - t0) / 200
    return {"n_spheres": n, "r_vox": r, "iterations": its, "after_iterations": warm,
            "tree_iteration_ms": 1e3 * min(t_tree),
            "step_over_r_median": float(np.median(step)), "step_over_r_max": float(step.max()),
            "pairs_within_2r": int(len(cKDTree(T[-1]).query_pairs(two_r))),
            "skin_1_5r_build_ms": 1e3 * t_build, "skin_1_5r_list_evaluation_ms": 1e3 * t_eval,
            "variants": rows}


def verlet_report(e: dict) -> str:
    lines = [f"Verlet list vs cKDTree per iteration, n={e['n_spheres']}, iterations "
             f"{e['after_iterations']}-{e['after_iterations'] + e['iterations']} of the 30 nm "
             f"packing (r = {e['r_vox']:.2f} voxels); tree {e['tree_iteration_ms']:.3f} ms; step "
             f"per iteration median {e['step_over_r_median']:.2f} r, max "
             f"{e['step_over_r_max']:.2f} r; {e['pairs_within_2r']} pairs within 2r",
             "", "| skin | rule | pairs in list | iterations per build | re-queried centres "
             "per it. | ms per iteration | vs tree | mismatching iterations |",
             "|---|---|---|---|---|---|---|---|"]
    for w in e["variants"]:
        lines.append(f"| {w['skin_over_r']:.1f} r | {w['rule']} | {w['pairs']} | "
                     f"{w['iterations_per_build']:.1f} | {w['requeried_per_iteration']:.0f} | "
                     f"{w['iteration_ms']:.3f} | {w['iteration_ms'] / e['tree_iteration_ms']:.2f}x "
                     f"| {w['mismatching_iterations']} |")
    lines.append(f"skin 1.5 r: one build {e['skin_1_5r_build_ms']:.2f} ms, one list evaluation "
                 f"{e['skin_1_5r_list_evaluation_ms']:.3f} ms")
    return "\n".join(lines)


# --------------------------------------------------------------------------------------
def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="smaller sizes, fewer repeats")
    ap.add_argument("--equivalence", action="store_true", help="also the stall-rule check")
    ap.add_argument("--skip-60", action="store_true", help="skip the 60 nm twin")
    ap.add_argument("--out", default=str(ROOT / "bench" / "out"))
    ap.add_argument("--twin", type=float, help=argparse.SUPPRESS)
    ap.add_argument("--iterations", type=int, default=10_000, help=argparse.SUPPRESS)
    ap.add_argument("--stall", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--check-plain", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--parallel", type=int, default=2,
                    help="threads for the distance transforms of a twin (default 2)")
    ap.add_argument("--stall-60", action="store_true",
                    help="60 nm twin with the stall rule (the peak memory does not depend "
                         "on the iteration count; saves minutes)")
    ap.add_argument("--verlet", action="store_true",
                    help="only the Verlet-list measurement (bench/out/bench_twins_verlet.*)")
    args = ap.parse_args(argv)
    if args.verlet:
        e = bench_verlet(args.quick)
        e["load_average"] = os.getloadavg()
        rep = verlet_report(e) + f"\nload average {e['load_average']} on {os.cpu_count()} CPUs"
        print(rep)
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "bench_twins_verlet.json").write_text(json.dumps(e, indent=1, default=float))
        (out / "bench_twins_verlet.md").write_text(rep + "\n")
        return 0
    if args.twin:
        print(json.dumps(run_one_twin(args.twin, args.iterations, args.stall, args.parallel,
                                      args.check_plain)))
        return 0

    results = {"machine": {"cpus": os.cpu_count(), "load_average_start": os.getloadavg()}}
    print("closing: distance transforms vs scipy binary_closing (delta = 2 nm) ...", flush=True)
    results["closing"] = bench_closing(args.quick)
    print("packing iteration: tree vs brute force ...", flush=True)
    results["packing_iteration"] = bench_packing_iteration(args.quick)
    print("full twin 30 nm ...", flush=True)
    results["twin_30nm"] = bench_full_twin(30.0, 10_000, False, args.parallel)
    results["twin_30nm_stall"] = bench_full_twin(30.0, 10_000, True, args.parallel,
                                                 check_plain=True)
    if not args.skip_60:
        print("full twin 60 nm ...", flush=True)
        results["twin_60nm"] = bench_full_twin(60.0, 10_000, args.stall_60, args.parallel)
    if args.equivalence:
        print("stall rule vs cap ...", flush=True)
        results["stall_equivalence"] = bench_equivalence(
            4 if args.quick else 6, 3, 16.0 if args.quick else 20.0, 0.102)

    c, p = results["closing"], results["packing_iteration"]
    t30, t30s = results["twin_30nm"], results["twin_30nm_stall"]

    def vs_budget(total_s):
        d = total_s - BUDGET_30_S
        return (f"{total_s / BUDGET_30_S:.2f}x budget ({'over' if d > 0 else 'under'} by "
                f"{abs(d):.2f} s)")

    lines = [
        "| figure | this | baseline | ratio |",
        "|---|---|---|---|",
        f"| closing delta=2 nm, {c['grid']} voxels of 0.2 nm | {c['edt_closing_s']:.2f} s (EDT) "
        f"| {c['scipy_binary_closing_s']:.2f} s (binary_closing, {c['ball_elements']}-voxel ball) "
        f"| {c['speedup']:.0f}x faster, identical={c['identical_to_scipy']} |",
        f"| packing iteration, n={p['n_spheres']} | {p['tree_iteration_ms']:.3f} ms (cKDTree) "
        f"| {p['brute_force_iteration_ms']:.2f} ms (all pairs) | {p['speedup']:.1f}x faster |",
        f"| packing iteration, n={p['n_spheres']} | {p['tree_iteration_ms']:.3f} ms (fast loop) "
        f"| {p['plain_loop_iteration_ms']:.3f} ms (plain loop) | "
        f"{p['speedup_vs_plain_loop']:.2f}x faster, identical={p['identical_to_plain_loop']} |",
        f"| of which cKDTree build + k=2 query | {p['tree_query_ms']:.3f} ms | - | "
        f"{p['tree_query_ms'] / p['tree_iteration_ms']:.0%} of the iteration |",
        f"| 30 nm twin, 10k iterations | {t30['total_s']:.2f} s | budget {BUDGET_30_S} s "
        f"| {vs_budget(t30['total_s'])} |",
        f"| 30 nm twin, stall rule ({t30s['iterations']} it.) "
        f"| {t30s['total_s']:.2f} s | budget {BUDGET_30_S} s | {vs_budget(t30s['total_s'])} |",
        f"| 30 nm twin peak memory | {t30['peak_rss_bytes'] / 2**30:.2f} GiB | - | - |",
    ]
    if "twin_60nm" in results:
        t60 = results["twin_60nm"]
        lines += [
            f"| 60 nm twin peak memory | {t60['peak_rss_bytes'] / 2**30:.2f} GiB | budget 4 GiB "
            f"| {t60['peak_rss_bytes'] / BUDGET_60_BYTES:.2f}x budget |",
            f"| 60 nm twin, {t60['iterations']} iterations ({t60['stopped']}) "
            f"| {t60['total_s']:.1f} s | - | - |",
        ]
    lines.append("")
    for name in ("twin_30nm", "twin_30nm_stall", "twin_60nm"):
        if name in results:
            t = results[name]
            st = t["stages_s"]
            lines.append(f"{name} stages (s, {t['parallel']} EDT threads): "
                         + ", ".join(f"{k} {v:.2f}" for k, v in st.items())
                         + f"; total {t['total_s']:.2f} (library imports {t['imports_s']:.2f} s "
                           "once per process, not included)")
    pl = t30s.get("plain_loop")
    if pl:
        lines.append(f"30 nm stall twin with the plain packing loop: identical voxels "
                     f"{pl['identical_voxels']}, identical descriptors "
                     f"{pl['identical_descriptors']} (pack {pl['pack_s']:.2f} s vs "
                     f"{t30s['stages_s']['pack']:.2f} s)")
    if "twin_60nm" in results and results["twin_60nm"]["peak_rss_bytes"] > BUDGET_60_BYTES:
        over = results["twin_60nm"]["peak_rss_bytes"] - BUDGET_60_BYTES
        lines.append(f"60 nm memory budget missed by {over / 2**30:.2f} GiB")
    if "stall_equivalence" in results:
        e = results["stall_equivalence"]
        lines.append(f"stall rule: {e['speedup']:.0f}x faster packing, iterations "
                     f"{min(e['stall_iterations'])}-{max(e['stall_iterations'])}")
        for k, d in e["descriptors"].items():
            lines.append(f"  {k}: cap {d['mean_cap']:.4g}, stall {d['mean_stall']:.4g}, paired diff "
                         f"{d['mean_paired_difference']:.3g} = {d['difference_over_seed_sd']:.2f} "
                         f"seed-sd")
    results["machine"]["load_average_end"] = os.getloadavg()
    lines.append(f"load average (1, 5, 15 min) at start {results['machine']['load_average_start']}"
                 f", at end {results['machine']['load_average_end']} on "
                 f"{os.cpu_count()} CPUs (a shared machine: timings include contention)")
    for name in ("twin_30nm", "twin_60nm"):
        if name in results:
            t = results[name]
            lines.append(f"{name}: {t['n_spheres']} spheres, {t['iterations']} iterations "
                         f"({t['stopped']}), guard rejections {t['guard_rejections']} of "
                         f"{t['moves']} moves")
    report = "\n".join(lines)
    print(report)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "bench_twins.json").write_text(json.dumps(results, indent=1, default=float))
    (out / "bench_twins.md").write_text(report + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
