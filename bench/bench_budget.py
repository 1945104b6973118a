"""The job estimates of :mod:`stereotwin.budget` against measured twins and calibrations.

Each case runs in a fresh subprocess: one small warm-up twin (imports, numba compilation),
then the measured one, traced with ``tracemalloc`` (numpy reports its buffers to it; the
``edt`` package returns numpy arrays) and timed per stage. Printed per case: the estimated
and the measured peak bytes and work seconds and their ratios (estimate / measured), and
the measured seconds per closing-grid voxel and per sphere iteration, from which the rates
of :mod:`stereotwin.budget` were set. The hulls are balls and ellipsoids (axes 1, 0.85,
0.7): the estimate takes a cube of the largest diameter, exact for a ball.

Usage: ``python bench/bench_budget.py [--quick]``; ``OMP_NUM_THREADS=1`` for one core.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from stereotwin import budget  # noqa: E402

CHILD = r"""
import json, sys, time, tracemalloc
import numpy as np
from stereotwin.twins.voxels import RadiusTable
from stereotwin.twins.twin import build_twin
from stereotwin.twins.mesh import voxels_to_mesh

kind, d, v, r, delta = sys.argv[1], *map(float, sys.argv[2:6])

def table(diameter, axes):
    a = np.asarray(axes) * diameter / 2.0
    return RadiusTable.from_function(
        lambda u: 1.0 / np.sqrt(((u / a) ** 2).sum(axis=-1)))

def twin(t, v):
    tw = build_twin(t, r_sphere_nm=r, delta_nm=delta, voxel_size_nm=v, seed=1,
                    stop_on_stall=True, keep_hull=True)
    mesh = tw.mesh(triangle_budget=100_000)
    return tw, mesh

axes = (1.0, 1.0, 1.0) if kind == "ball" else (1.0, 0.85, 0.7)
twin(table(6.0, axes), 0.3)  # warm-up: imports, numba
tracemalloc.start()
base = tracemalloc.get_traced_memory()[0]
t0 = time.perf_counter()
tw, mesh = twin(table(d, axes), v)
wall = time.perf_counter() - t0
peak = tracemalloc.get_traced_memory()[1] - base
print(json.dumps({"peak_bytes": peak, "wall_s": wall, "closing_shape": list(tw.voxels.shape),
                  "n_spheres": tw.packing.n_spheres, "iterations": tw.packing.iterations,
                  "timings_s": tw.timings_s}))
"""


def measure(kind: str, d: float, v: float, r: float, delta: float) -> dict:
    out = subprocess.run([sys.executable, "-c", CHILD, kind, str(d), str(v), str(r), str(delta)],
                         cwd=ROOT, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="the two small cases only")
    args = ap.parse_args()
    cases = [("ball", 12.0, 0.15, 1.6, 1.0), ("ellipsoid", 12.0, 0.15, 1.6, 1.0)]
    if not args.quick:
        cases += [("ball", 20.0, 0.102, 1.6, 1.0), ("ellipsoid", 30.0, 0.102, 1.6, 1.0),
                  ("ball", 30.0, 0.102, 1.6, 2.0)]
    print("| hull | D nm | voxel nm | delta nm | est. MiB | meas. MiB | ratio | est. s | meas. s | ratio "
          "| s/voxel (grid passes) | s/sphere-iteration |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for kind, d, v, r, delta in cases:
        m = measure(kind, d, v, r, delta)
        est = budget.twin_estimate(d, v, r_sphere_nm=r, delta_nm=delta)
        t = m["timings_s"]
        grid = 1
        for n in m["closing_shape"]:
            grid *= n
        pack_s = t["pack"]
        per_voxel = (m["wall_s"] - pack_s) / grid
        per_sphere_it = pack_s / max(1, m["n_spheres"] * m["iterations"])
        print(f"| {kind} | {d:g} | {v:g} | {delta:g} | {est.peak_bytes / 2**20:.0f} "
              f"| {m['peak_bytes'] / 2**20:.0f} | {est.peak_bytes / m['peak_bytes']:.2f} "
              f"| {est.work_s:.2f} | {m['wall_s']:.2f} | {est.work_s / m['wall_s']:.2f} "
              f"| {per_voxel:.2e} | {per_sphere_it:.2e} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
