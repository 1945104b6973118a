"""Benchmark of the hull-model fit (stereotwin.hull): steps/s, default fit time, baseline.

Measures, at the paper's sizes (b = 512, a critic step on 10 x 256 + 10 x 256 every 10th
generator step, kappa = 16):

* generator steps per second of :func:`stereotwin.hull.fit_hull_model`'s loop on the CPU
  with 1 and 2 torch threads, and on CUDA when present;
* the same for an unoptimised reference loop (``--baseline``, on by default): the basis
  evaluated from scratch with SciPy at the rotated grid directions of every hull in every
  step, ``nn.Conv1d(padding_mode='circular')`` / ``nn.BatchNorm1d`` / ``torch.softmax``, and
  the critic's 10 mini-batches as 20 separate forward passes;
* the wall time of a default fit (``FitConfig()``: 6,000 steps; with the faster thread count);
* the cost of what a fit adds after its steps: recomputing the averaged generator's
  BatchNorm statistics (``bn_recompute_batches`` passes of ``batch_size``) and judging one
  selection candidate (``select_snapshots``: true projections of ``select_n_model`` hulls).

The machine is shared: the load average is printed with every number; re-run when it is
quiet. Results also go to ``bench/out/bench_hull_fit.json``.

``--against COMMIT`` instead times the fit loop (critic schedule, generator step, moving
average; one thread) of the package at ``COMMIT`` and of the working tree in alternating
subprocesses and prints the ratio (``bench/out/bench_hull_fit_against.json``).

Usage: ``python bench/bench_hull_fit.py [--steps 200] [--no-default-fit] [--no-baseline]``
or ``python bench/bench_hull_fit.py --against b667f3c [--rounds 3] [--steps 200]``
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

# a --worker run imports the package it was started for (baseline_tree.run_worker)
sys.path.insert(0, os.environ.get("STEREOTWIN_BENCH_ROOT") if "--worker" in sys.argv
                else str(Path(__file__).resolve().parents[1]))

from stereotwin.hull import FitConfig, fit_hull_model  # noqa: E402
from stereotwin.hull.fit import _Fit  # noqa: E402
from stereotwin.hull.harmonics import LM, N_COEFFS  # noqa: E402
from stereotwin.hull.losses import DESCRIPTOR_LOSSES, loss_roughness, sorted_mean_abs_difference  # noqa: E402
from stereotwin.hull.reference import CorrelatedHullField  # noqa: E402
from stereotwin.hull.rotations import random_rotations, rotate_directions  # noqa: E402
from stereotwin.hull.selection import (SelectionReference, recompute_batchnorm_statistics,  # noqa: E402
                                       selection_distance)
from stereotwin.hull.truth import true_projection_radius_functions  # noqa: E402
from stereotwin.radial import RadialSet  # noqa: E402


def load() -> float:
    return os.getloadavg()[0]


def measured_set(n: int = 600) -> RadialSet:
    """True projections (1024 angles, LR px) of reference-field hulls: realistic inputs."""
    px = 0.678
    a = CorrelatedHullField().sample_coefficients_nm(n, seed=11)
    r = true_projection_radius_functions(a, pixel_size_nm=px, kappa=1024, seed=12) / px
    return RadialSet(ids=np.arange(1, n + 1), centres_px=np.zeros((n, 2)), radii_px=r,
                     pixel_size_nm=px)


def time_loop(step_fn, critic_fn, steps: int, critic_every: int = 10, sync=None,
              cpu: bool = False):
    """Generator steps per second including the critic schedule (after a warm-up).

    With ``cpu``: ``(wall rate, CPU-time rate)``; the CPU-time rate (process time) is the
    steadier figure on a shared machine whose other jobs take turns on the cores.
    """
    for s in range(critic_every):  # warm-up: one critic step and a few generator steps
        if s == 0:
            critic_fn()
        step_fn()
    if sync:
        sync()
    t0, c0 = time.perf_counter(), time.process_time()
    for s in range(steps):
        if s % critic_every == 0:
            critic_fn()
        step_fn()
    if sync:
        sync()
    wall, proc = time.perf_counter() - t0, time.process_time() - c0
    return (steps / wall, steps / proc) if cpu else steps / wall


def optimised_rate(measured, steps: int, device: str) -> float:
    fit = _Fit(measured, FitConfig(device=device), torch.device(device))
    sync = torch.cuda.synchronize if device.startswith("cuda") else None
    return time_loop(fit.generator_step, fit.critic_step, steps, sync=sync)


# ---------------------------------------------------------------------------------------
# the unoptimised reference loop
# ---------------------------------------------------------------------------------------
def scipy_basis(directions: np.ndarray) -> np.ndarray:
    """Real SH (def.sph.har, no Condon-Shortley phase) by scipy.special.sph_harm_y."""
    from scipy.special import sph_harm_y

    x, y, z = directions[..., 0], directions[..., 1], directions[..., 2]
    theta = np.arccos(np.clip(z, -1, 1))
    phi = np.arctan2(y, x)
    out = np.empty(directions.shape[:-1] + (N_COEFFS,))
    for k, (l, m) in enumerate(LM):
        c = sph_harm_y(l, abs(m), theta, phi) * (-1) ** abs(m)
        out[..., k] = c.real if m == 0 else math.sqrt(2) * (c.real if m > 0 else c.imag)
    return out


def reference_discriminator() -> nn.Module:
    def cb(i, o):
        return [nn.Conv1d(i, o, 3, padding=1, padding_mode="circular"), nn.BatchNorm1d(o), nn.ReLU()]
    return nn.Sequential(*cb(1, 4), *cb(4, 4), nn.MaxPool1d(2), *cb(4, 8), *cb(8, 8),
                         nn.MaxPool1d(2), *cb(8, 16),
                         nn.Conv1d(16, 1, 3, padding=1, padding_mode="circular"))


class ReferenceLoop:
    """Straightforward implementation of Sec. 2.3.4, for comparison only."""

    def __init__(self, measured: RadialSet, kappa: int = 16):
        torch.manual_seed(0)
        from stereotwin.hull.networks import Generator

        self.gen = Generator()
        self.disc = reference_discriminator()
        self.opt_g = torch.optim.Adam(self.gen.parameters(), lr=0.01)
        self.opt_d = torch.optim.Adam(self.disc.parameters(), lr=1e-4)
        self.measured = measured
        self.rng = np.random.default_rng(0)
        self.kappa = kappa
        phi = 2 * np.pi * np.arange(kappa) / kappa
        theta = np.pi * np.arange(9) / 8
        st, ct = np.sin(theta), np.cos(theta)
        self.dirs = torch.from_numpy(np.stack([st[None, :] * np.cos(phi)[:, None],
                                               st[None, :] * np.sin(phi)[:, None],
                                               np.broadcast_to(ct, (kappa, 9))], -1).reshape(-1, 3))
        self.sin_t = torch.from_numpy(st[:8]).float()

    def simulate(self, n):
        coeffs = self.gen(torch.randn(n, N_COEFFS))
        rot = random_rotations(n)
        basis = torch.from_numpy(scipy_basis(rotate_directions(rot, self.dirs).numpy())).float()
        grid = torch.einsum("nmk,nk->nm", basis, coeffs).reshape(n, self.kappa, 9)
        vals = grid[..., :8] * self.sin_t
        return grid, (vals * torch.softmax(vals, -1)).sum(-1)

    def meas(self, n):
        return torch.from_numpy(self.measured.random_batch(n, self.kappa, self.rng)).float()

    def d(self, r):
        return self.disc(r[:, None]).mean(dim=(1, 2))

    def step(self):
        grid, s2d = self.simulate(512)
        m2d = self.meas(512)
        loss = sum(sorted_mean_abs_difference(f(s2d), f(m2d)) for _, _, f in DESCRIPTOR_LOSSES)
        loss = loss + self.d(s2d).mean() + loss_roughness(grid.double()).float()
        self.opt_g.zero_grad()
        loss.backward()
        self.opt_g.step()

    def critic(self):
        self.opt_d.zero_grad()
        for _ in range(10):
            with torch.no_grad():
                s = self.simulate(256)[1]
            obj = self.d(self.meas(256)).mean() - self.d(s).mean()
            (obj / 10).backward()
        self.opt_d.step()


def fit_loop_rate(steps: int) -> dict:
    """Steps/s of the fit's own loop (critic schedule, generator step, moving average) at the
    defaults on one CPU thread: what :func:`against_commit` times in each package."""
    torch.set_num_threads(1)
    fit = _Fit(measured_set(), FitConfig(device="cpu"), torch.device("cpu"))

    def step():
        fit.generator_step()
        fit.update_ema()
        fit.step += 1

    wall, cpu = time_loop(step, fit.critic_step, steps, cpu=True)
    return {"wall": wall, "cpu": cpu, "load": load()}


def against_commit(commit: str, steps: int, rounds: int) -> dict:
    """The fit loop of ``commit``'s package and of the working tree, alternating rounds."""
    from baseline_tree import extract_package, run_worker

    old_root = extract_package(commit)
    script = Path(__file__).resolve()
    runs = {"old": [], "new": []}
    for _ in range(rounds):
        for name, root in (("old", old_root), ("new", None)):
            runs[name].append(run_worker(script, ["--steps", str(steps)], root))
    med = {k: {m: float(np.median([r[m] for r in v])) for m in ("wall", "cpu")}
           for k, v in runs.items()}
    paired = [n["cpu"] / o["cpu"] for o, n in zip(runs["old"], runs["new"])]
    return {"commit": commit, "steps": steps, "rounds": runs, "median": med,
            "ratio_cpu": med["new"]["cpu"] / med["old"]["cpu"],
            "ratio_wall": med["new"]["wall"] / med["old"]["wall"],
            "paired_ratio_cpu": paired}


def extras_s(measured) -> dict:
    """Seconds of one BatchNorm recomputation and one selection candidate (defaults)."""
    cfg = FitConfig(device="cpu")
    fit = _Fit(measured, cfg, torch.device("cpu"))
    state = fit.gen.state_dict()
    t0 = time.perf_counter()
    recompute_batchnorm_statistics(state, n_batches=cfg.bn_recompute_batches,
                                   batch_size=cfg.batch_size, seed=0)
    t1 = time.perf_counter()
    ref = SelectionReference(measured, np.arange(min(200, len(measured))))
    selection_distance(state, ref, n_model=cfg.select_n_model)
    return {"bn_recompute_s": t1 - t0, "selection_candidate_s": time.perf_counter() - t1}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=200, help="timed generator steps per setting")
    ap.add_argument("--no-default-fit", action="store_true")
    ap.add_argument("--no-baseline", action="store_true")
    ap.add_argument("--against", metavar="COMMIT",
                    help="time the fit loop of this commit's package against the working tree "
                         "(alternating subprocesses, one thread) and stop")
    ap.add_argument("--rounds", type=int, default=3, help="alternating rounds for --against")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        print(json.dumps(fit_loop_rate(args.steps)))
        return 0
    if args.against:
        res = against_commit(args.against, args.steps, args.rounds)
        print(f"fit loop at b = 512, one thread, {args.steps} timed steps, "
              f"{args.rounds} alternating rounds (load {load():.2f})")
        print(f"{'round':<7}{'old wall':>10}{'new wall':>10}{'old cpu':>10}{'new cpu':>10}  steps/s")
        for i, (o, n) in enumerate(zip(res["rounds"]["old"], res["rounds"]["new"])):
            print(f"{i:<7}{o['wall']:>10.1f}{n['wall']:>10.1f}{o['cpu']:>10.1f}{n['cpu']:>10.1f}"
                  f"  load {o['load']:.1f} / {n['load']:.1f}")
        print(f"median ratio new / {args.against}: CPU time {res['ratio_cpu']:.2f}x, "
              f"wall {res['ratio_wall']:.2f}x")
        out = Path(__file__).resolve().parent / "out"
        out.mkdir(exist_ok=True)
        (out / "bench_hull_fit_against.json").write_text(json.dumps(res, indent=2))
        return 0

    results = {"load_start": load()}
    print(f"load average at start: {results['load_start']:.2f} (2 cores shared)")
    measured = measured_set()
    rates = {}
    for threads in (1, 2):
        torch.set_num_threads(threads)
        rates[f"cpu_{threads}t"] = (optimised_rate(measured, args.steps, "cpu"), load())
    if torch.cuda.is_available():
        rates["cuda"] = (optimised_rate(measured, args.steps, "cuda"), load())
    if not args.no_baseline:
        torch.set_num_threads(1)
        ref = ReferenceLoop(measured)
        rates["baseline_cpu_1t"] = (time_loop(ref.step, ref.critic, 20), load())
    print(f"\n{'setting':<18}{'steps/s':>10}{'load':>8}")
    for k, (v, ld) in rates.items():
        print(f"{k:<18}{v:>10.1f}{ld:>8.2f}")
    if "baseline_cpu_1t" in rates:
        ratio = rates["cpu_1t"][0] / rates["baseline_cpu_1t"][0]
        print(f"speed-up over the reference loop (1 thread): {ratio:.1f}x")
        results["speedup_vs_reference"] = ratio
    results["steps_per_s"] = {k: v for k, (v, _) in rates.items()}
    torch.set_num_threads(1)
    results["extras"] = {**extras_s(measured), "load": load()}
    print("BatchNorm recomputation {bn_recompute_s:.2f} s, one selection candidate "
          "{selection_candidate_s:.2f} s (load {load:.2f})".format(**results["extras"]))
    if not args.no_default_fit:
        best = max((1, 2), key=lambda t: rates[f"cpu_{t}t"][0])
        cfg = FitConfig(num_threads=best)
        t0 = time.perf_counter()
        fit_hull_model(measured, cfg)
        wall = time.perf_counter() - t0
        results["default_fit"] = {"steps": cfg.steps, "threads": best, "wall_s": wall,
                                  "device": "cuda" if torch.cuda.is_available() else "cpu",
                                  "load_end": load()}
        print(f"default fit ({cfg.steps} steps, {best} thread(s), device auto): {wall:.1f} s "
              f"(load {load():.2f})")
    out = Path(__file__).resolve().parent / "out"
    out.mkdir(exist_ok=True)
    (out / "bench_hull_fit.json").write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
