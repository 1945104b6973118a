"""Stereological recovery of a known 3D hull distribution from simulated TEM images.

Full-size experiment of docs/hull.md (see :mod:`stereotwin.hull.recovery`):

1. 2,000 hulls drawn from :class:`stereotwin.hull.reference.CorrelatedHullField`
   (lognormal size, correlated higher-order coefficients proportional to a_00);
   the first ``--measured`` (default 1,000) are rendered in LR bright-field scenes at
   0.678 nm/px, the other 1,000 are the held-out truth;
2. segmentation (``segment_lowres``, edge-accurate ``edge='local'``) and radius functions;
3. fits with the default configuration, with and without the discriminator (l1-l3 + l5
   only), for ``--seeds`` seeds;
4. KS statistics between the true projections (kappa = 128, rasterised at 0.678 nm/px,
   radius functions from the centre of mass) of 1,000 fitted realisations and of the 1,000
   held-out truth hulls, for circumference, d_min, d_max, area, elongation, and the 3D
   volume; thresholds 0.1 (2D) and 0.15 (volume);
5. the bias of the projection surrogate (eq:projection) against the exact silhouette for
   several softmax temperatures.

Prints tables and writes ``bench/out/recovery_hull.json``. Takes a few minutes per fit on
two shared cores.

Usage: ``python bench/recovery_hull.py [--measured 1000] [--seeds 0 1] [--steps N]
[--temperature T] [--critic-batchnorm separate|joint] [--ema D] [--fits both|with|without]
[--segmentation JSON] [--batch-size B] [--bn-recompute N] [--select] [--holdout F]
[--select-every K]`` (unset: FitConfig defaults; ``--fits with`` runs only the fit with the
discriminator; ``--segmentation '{"edge": "local"}'`` replaces ``RECOVERY_SEGMENTATION``;
``--select``: ``select_snapshots=True``, the chosen snapshot and the distances of every
candidate are printed, and with several seeds the seed that :func:`select_best` picks on the
held-out particles, never on the truth)
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from stereotwin.hull import FitConfig, fit_hull_model  # noqa: E402
from stereotwin.hull.projection import ProjectionGrid  # noqa: E402
from stereotwin.hull.recovery import (EVALUATION_DESCRIPTORS, RECOVERY_SEGMENTATION,  # noqa: E402
                                      compare_with_truth, render_measured)
from stereotwin.hull.reference import CorrelatedHullField  # noqa: E402
from stereotwin.hull.rotations import EulerCoefficientRotator  # noqa: E402
from stereotwin.hull.selection import select_best  # noqa: E402
from stereotwin.hull.truth import silhouette_radius  # noqa: E402

PIXEL_SIZE_NM = 0.678
THRESHOLDS = {**{k: 0.10 for k in EVALUATION_DESCRIPTORS}, "volume": 0.15}


def softmax_bias(field: CorrelatedHullField, temperatures=(1.0, 0.5, 0.25, 0.0), n=2000) -> dict:
    """Mean relative error of eq:projection vs the exact silhouette radius (LR px units)."""
    a = torch.as_tensor(field.sample_coefficients_nm(n, seed=3)) / PIXEL_SIZE_NM
    rot = EulerCoefficientRotator()
    a = rot.rotate(a, *rot.draw(n, torch.Generator().manual_seed(0)))
    grid = ProjectionGrid(16)
    rg = grid.radii(a)
    exact = silhouette_radius(a, n_azimuth=16)
    return {str(t): float(((grid.project(rg, t) - exact) / exact).mean()) for t in temperatures}


def table(rows: dict) -> str:
    keys = list(THRESHOLDS)
    head = f"{'fit':<28}" + "".join(f"{k:>13}" for k in keys)
    lines = [head, f"{'threshold':<28}" + "".join(f"{THRESHOLDS[k]:>13.2f}" for k in keys)]
    for name, ks in rows.items():
        lines.append(f"{name:<28}" + "".join(
            f"{ks[k]:>12.3f}{'*' if ks[k] > THRESHOLDS[k] else ' '}" for k in keys))
    return "\n".join(lines) + "\n(* above the threshold)"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--measured", type=int, default=1000)
    ap.add_argument("--eval", type=int, default=1000)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--steps", type=int, default=None, help="default: FitConfig().steps")
    ap.add_argument("--temperature", type=float, default=None, help="default: FitConfig's")
    ap.add_argument("--critic-batchnorm", default=None, choices=["separate", "joint"],
                    help="default: FitConfig's")
    ap.add_argument("--ema", type=float, default=None, help="ema_decay; default: FitConfig's")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--fits", default="both", choices=["both", "with", "without"],
                    help="fits with and/or without the discriminator")
    ap.add_argument("--segmentation", type=json.loads, default=None,
                    help="segment_lowres keywords as JSON; default: RECOVERY_SEGMENTATION")
    ap.add_argument("--batch-size", type=int, default=None, help="default: FitConfig's")
    ap.add_argument("--bn-recompute", type=int, default=None,
                    help="bn_recompute_batches; default: FitConfig's")
    ap.add_argument("--select", action="store_true", help="select_snapshots=True")
    ap.add_argument("--holdout", type=float, default=None, help="holdout_fraction")
    ap.add_argument("--select-every", type=int, default=None, help="select_every")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)

    field = CorrelatedHullField()
    out = {"args": vars(args), "load_start": os.getloadavg()[0]}
    out["softmax_bias"] = softmax_bias(field)
    print("eq:projection vs exact silhouette, mean relative error by softmax temperature (px):")
    for t, b in out["softmax_bias"].items():
        print(f"  tau = {t:>5}: {100 * b:+.2f} %")

    t0 = time.perf_counter()
    truth = field.sample_coefficients_nm(args.measured, seed=1)
    seg_kw = RECOVERY_SEGMENTATION if args.segmentation is None else args.segmentation
    measured, info = render_measured(truth, pixel_size_nm=PIXEL_SIZE_NM, seed=1,
                                     segmentation=seg_kw)
    out["measured"] = info
    print(f"\nrendered {info['rendered']}, accepted {info['accepted']} ({info['rejected']}) "
          f"in {time.perf_counter() - t0:.0f} s")

    rows, details, models = {}, {}, {}
    for seed in args.seeds:
        for use_d in {"both": (True, False), "with": (True,), "without": (False,)}[args.fits]:
            over = {k: v for k, v in (("steps", args.steps), ("softmax_temperature", args.temperature),
                                      ("critic_batchnorm", args.critic_batchnorm),
                                      ("ema_decay", args.ema), ("batch_size", args.batch_size),
                                      ("bn_recompute_batches", args.bn_recompute),
                                      ("select_snapshots", args.select or None),
                                      ("holdout_fraction", args.holdout),
                                      ("select_every", args.select_every)) if v is not None}
            cfg = FitConfig(seed=seed, use_discriminator=use_d, **over)
            t1 = time.perf_counter()
            model = fit_hull_model(measured, cfg)
            fit_s = time.perf_counter() - t1
            res = compare_with_truth(model, field, n=args.eval, seed=100 + seed,
                                     pixel_size_nm=PIXEL_SIZE_NM)
            name = f"seed {seed} {'l1-l5 (with D)' if use_d else 'l1-l3+l5 (no D)'}"
            rows[name] = res["ks"]
            details[name] = {**res, "fit_s": fit_s, "config": cfg.to_dict(),
                             "selection": model.provenance.get("selection")}
            models.setdefault(use_d, []).append((name, model))
            print(f"{name}: fit {fit_s:.0f} s, KS {json.dumps({k: round(v, 3) for k, v in res['ks'].items()})}",
                  flush=True)
            sel = model.provenance.get("selection")
            if sel is not None:
                print(f"  selection on {sel['n_reference']} held-out particles: chosen step "
                      f"{sel['chosen_step']} (distance {sel['chosen_distance']:.3f}; last step "
                      f"{sel['last_step_distance']:.3f}); candidates "
                      + ", ".join(f"{c['step']}: {c['distance']:.3f}" for c in sel["candidates"]),
                      flush=True)
    if args.select:
        for use_d, named in models.items():
            if len(named) > 1:
                best, dist = select_best([m for _, m in named])
                chosen = next(n for n, m in named if m is best)
                out.setdefault("seed_selection", {})[str(use_d)] = {
                    "chosen": chosen, "distances": dict(zip([n for n, _ in named], dist))}
                print(f"seed selection (held-out distance, not the truth): {chosen} "
                      f"(distances {', '.join(f'{d:.3f}' for d in dist)}); its KS "
                      f"{json.dumps({k: round(v, 3) for k, v in rows[chosen].items()})}")
    out["fits"] = details
    out["load_end"] = os.getloadavg()[0]
    print(f"\nKS statistics, {args.eval} fitted vs {args.eval} held-out truth hulls "
          f"(95% critical value {details[next(iter(details))]['ks_critical_95']:.3f}):")
    print(table(rows))
    print("\nmean model / mean truth:")
    for name, d in details.items():
        print(f"  {name:<28}" + " ".join(f"{k}={m / t:.3f}" for k, (m, t) in d["means"].items()))
    dest = Path(__file__).resolve().parent / "out"
    dest.mkdir(exist_ok=True)
    (dest / "recovery_hull.json").write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
