"""LR edge estimators side by side: area ratios to the true silhouettes, per scene.

Scenes: the truth bench's low-resolution scenes of each body family
(``bench/truth_end_to_end.make_lowres``: rough superellipsoids, faceted truncated octahedra,
rough ball unions; the bench's seeds) and the generator's own conditions as
docs/segmentation.md tabulates them (``render_lowres_scene(seed=100 + row)`` with one
imaging or body change per row). Each scene is segmented with ``edge='otsu'``, the thickness
edge with ``edge_profile='t2_line'`` and with ``edge_profile='rim'`` (the point spread set to
the scene's blur, and to a fixed 0.5 nm to show what a wrong calibration costs). Printed per
scene and estimator: median and 10-90 % of the area ratio (accepted area / true silhouette
area, matched by the truth label under the centroid as in the truth bench), precision and
recall of the accepted particles, and the median edge uncertainty (px).

Usage::

    python bench/edge_families.py [--shape 1024] [--particles 80] [--jobs 2]
        [--families ...] [--conditions ...] [--truth-voxel-size-nm 0.3] [--out bench/out]

Writes ``edge_families_<shape>.json`` and ``.md`` into ``--out``. 1024^2 (the default, as
the truth bench's quick mode): a few minutes on two cores, most of it rendering the
family bodies; ``--shape 2048 --particles 300``: the full-size check.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
for p in (REPO, REPO / "bench"):
    if str(p) not in sys.path:
        sys.path.insert(0, str(p))

from stereotwin.segmentation import segment_lowres  # noqa: E402
from stereotwin.synthetic import render_lowres_scene  # noqa: E402
from stereotwin.synthetic.families import FAMILY_NAMES  # noqa: E402
from truth_end_to_end import lowres_scores, make_lowres  # noqa: E402

#: the generator's conditions of docs/segmentation.md ("The thickness edge"), one change each
CONDITIONS = {
    "default": {},
    "dose 300": {"dose_e_per_px": 300.0},
    "dose 3000": {"dose_e_per_px": 3000.0},
    "blur 0.3 nm": {"blur_nm": 0.3},
    "blur 1.0 nm": {"blur_nm": 1.0},
    "dose 300, blur 1.0 nm": {"dose_e_per_px": 300.0, "blur_nm": 1.0},
    "film texture (30 %, 20 nm)": {"film_variation": 0.3, "film_correlation_nm": 20.0},
    "convex (ellipsoids)": {"bump_amplitude": 0.0},
    "non-convex (bumps 0.15)": {"bump_amplitude": 0.15},
    "small (15 nm)": {"size_nm": (15.0, 0.2)},
}
#: keyword arguments of segment_lowres per estimator (``psf`` = the scene's blur)
ESTIMATORS = {
    "otsu": {"edge": "otsu"},
    "t2_line": {"edge": "thickness", "edge_profile": "t2_line"},
    "rim": {"edge": "thickness", "edge_profile": "rim", "edge_psf_nm": "psf"},
    "rim (psf 0.5 nm)": {"edge": "thickness", "edge_profile": "rim", "edge_psf_nm": 0.5},
}


def scores(scene, seg) -> dict:
    """The truth bench's LR scores of one segmentation, plus the median edge uncertainty."""
    recs = {"particles": [{"accepted": p.accepted, "centroid_px": p.centroid_px,
                           "area_nm2": p.area_nm2} for p in seg.particles]}
    out = lowres_scores(scene, recs)
    unc = [p.edge_uncertainty_px for p in seg.particles if p.accepted]
    unc = np.asarray(unc, float)
    out["uncertainty_median_px"] = float(np.median(unc[np.isfinite(unc)])) if np.isfinite(unc).any() else math.nan
    return out


def run_scene(name: str, scene) -> dict:
    row = {"scene": name, "n_isolated": len(scene.isolated_ids),
           "blur_nm": float(scene.imaging["blur_nm"])}
    for est, kw in ESTIMATORS.items():
        kw = {k: (scene.imaging["blur_nm"] if v == "psf" else v) for k, v in kw.items()}
        t0 = time.perf_counter()
        seg = segment_lowres(scene.image, scene.pixel_size_nm, **kw)
        row[est] = dict(scores(scene, seg), seconds=time.perf_counter() - t0)
    cells = "  ".join(f"{e}: {_cell(row[e])}" for e in ESTIMATORS)
    print(f"{name:28s} {cells}", flush=True)
    return row


def _cell(s: dict) -> str:
    return (f"{s['area_ratio_median']:.3f} [{s['area_ratio_p10']:.3f}, {s['area_ratio_p90']:.3f}] "
            f"{s['precision']:.3f}/{s['recall']:.3f}")


def markdown(rows: list[dict], meta: dict) -> str:
    head = ["| scene | isolated | " + " | ".join(f"{e}: area median [10-90 %] | P / R" for e in ESTIMATORS)
            + " | rim: SE (px) |",
            "|---|---|" + "---|---|" * len(ESTIMATORS) + "---|"]
    lines = [f"### LR edge estimators, {meta['shape']}^2 px, {meta['date']}", ""] + head
    for r in rows:
        cells = []
        for e in ESTIMATORS:
            s = r[e]
            cells.append(f"{s['area_ratio_median']:.3f} [{s['area_ratio_p10']:.3f}, {s['area_ratio_p90']:.3f}]")
            cells.append(f"{s['precision']:.3f} / {s['recall']:.3f}")
        lines.append(f"| {r['scene']} | {r['n_isolated']} | " + " | ".join(cells)
                     + f" | {r['rim']['uncertainty_median_px']:.2f} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--shape", type=int, default=1024)
    ap.add_argument("--particles", type=int, default=80, help="family scenes (the truth bench's quick: 80)")
    ap.add_argument("--generator-particles", type=int, default=None,
                    help="generator scenes (default 70 per 1024^2 of image)")
    ap.add_argument("--families", nargs="*", default=list(FAMILY_NAMES), choices=FAMILY_NAMES)
    ap.add_argument("--conditions", nargs="*", default=list(CONDITIONS), choices=list(CONDITIONS))
    ap.add_argument("--truth-voxel-size-nm", type=float, default=0.3)
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--out", type=Path, default=REPO / "bench" / "out")
    args = ap.parse_args(argv)
    n_gen = args.generator_particles or int(round(70 * (args.shape / 1024) ** 2))
    meta = {"shape": args.shape, "particles": args.particles, "generator_particles": n_gen,
            "truth_voxel_size_nm": args.truth_voxel_size_nm,
            "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}
    rows = []
    t0 = time.perf_counter()
    for fam in args.families:
        sc = make_lowres(fam, shape=args.shape, n_particles=args.particles,
                         voxel_size_nm=args.truth_voxel_size_nm, jobs=args.jobs)
        rows.append(run_scene(fam, sc))
    for i, name in enumerate(CONDITIONS):
        if name not in args.conditions:
            continue
        sc = render_lowres_scene(shape=(args.shape, args.shape), n_particles=n_gen, seed=100 + i,
                                 **CONDITIONS[name])
        rows.append(run_scene(name, sc))
    meta["seconds"] = time.perf_counter() - t0
    args.out.mkdir(parents=True, exist_ok=True)
    stem = args.out / f"edge_families_{args.shape}"
    stem.with_suffix(".json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=1, default=float))
    md = markdown(rows, meta)
    stem.with_suffix(".md").write_text(md)
    print(md)
    print(f"{meta['seconds']:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
