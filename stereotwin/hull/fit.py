"""Stereological fit of the hull model (paper Sec. 2.3.4) with progress, checkpoints, resume.

The generator ``f`` (``def.neu.net``) is fitted by Adam (lr 0.01) on the loss ``eq:loss``
with ``b = 512`` simulated hulls and ``b`` measured radius functions per step. Every
``critic_every``-th step (10) the discriminator (``def.dis.net``) takes one Adam step
(lr 1e-4) on ``critic_batches x critic_batch_size`` (10 x 256) simulated and as many measured
radius functions. Measured radius functions are rotated uniformly in 2D
(:meth:`stereotwin.radial.RadialSet.random_batch`), simulated hulls uniformly in 3D
(:mod:`.rotations`), before discretisation at ``kappa = 16`` angles. Everything inside the
fit is in LR pixel units (READING item 1); the model leaves it with its ``pixel_size_nm``.

Choices where the paper is silent (each a :class:`FitConfig` field)
------------------------------------------------------------------
* **Critic sign** (READING item 3): the critic minimises ``l4(M) - l4(S)``, the generator
  ``l4(S)`` (see :mod:`.losses`).
* **Critic step**: one Adam step per critic step, the gradient averaged over the
  ``critic_batches`` mini-batches of ``critic_batch_size``. The critic step comes *before*
  the generator step at steps ``0, 10, 20, ...``, so ``l4`` is never read from an untrained
  critic. Simulated radius functions for the critic are drawn with the generator in train
  mode (as in its own steps), without gradient.
* **Critic BatchNorm** (``critic_batchnorm``): ``'joint'`` (default: each critic mini-batch
  concatenates 256 measured and 256 simulated radius functions, so BatchNorm cannot
  normalise a difference of size or roundness away; the generator's ``l4`` uses D in eval
  mode, whose running statistics come from those mixed batches) or ``'separate'`` (batches
  all-measured or all-simulated, D in train mode throughout, also for the generator's
  ``l4``). READING item 15 found the separate form weak; measured in docs/hull.md
  (elongation KS 0.22 / 0.12 joint vs 0.20 / 0.36 separate over two seeds). The eval-mode
  critic's running statistics are updated once per mini-batch, as separate passes would
  (:class:`.networks.GroupedBatchNorm1d`; docs/hull.md compares once per step).
* **Softmax temperature** ``softmax_temperature`` (LR px): 1.0 is the printed ``def.sof.max``;
  see :mod:`.projection` and docs/hull.md for its bias.
* **Step count** ``steps``: the paper gives none (READING item 12). Default 6,000, chosen by
  measurement (docs/hull.md): sizes settle after 1,000-2,000 steps; with the joint critic
  BatchNorm and the moving average the elongation of the projections keeps improving
  (KS 0.34, 0.23, 0.14, 0.11, 0.07 at 2,000..6,000 steps), ~2.5 min on one CPU core.
* **Moving average** ``ema_decay`` (default 0.995; 0 is the paper's last generator): the
  artefact holds an exponential moving average of the generator's weights. Snapshots at
  lr 0.01 scatter by up to 10 % in projected area between steps 1,000 apart; the average
  removes that (docs/hull.md). Its BatchNorm running statistics are *recomputed* for the
  averaged weights (``bn_recompute_batches``, :mod:`.selection`): an average of past
  networks' statistics is not the statistics of the averaged network (docs/hull.md).
* **Fit selection** (``select_snapshots``, off by default, docs/hull.md): a fixed
  ``holdout_fraction`` of the measured particles is kept out of the fit; every
  ``select_every`` steps of the second half (and at the last step) the model is judged by
  the critic-free descriptor distance to them (:mod:`.selection`) and the closest
  snapshot is returned; fits of several seeds compare by :func:`.selection.select_best`.
  The candidates' states live in the checkpoint, so a resumed fit chooses the same.
* **Descriptor distance** reported with the progress: the mean over ``j = 1..3`` of
  ``l_j / mean(d_j(M))``, a dimensionless relative quantile distance of the current batch.
* **Negative radii**: the share of the ``kappa x 9`` grid radii ``<= 0`` of the current
  batch is reported (READING item 15); :mod:`.hulls` explains how they are treated.

Checkpoints and resume
----------------------
Every ``checkpoint_every`` steps (and when ``should_stop()`` asks to stop) a checkpoint is
written atomically (temporary file in the same folder, ``fsync``, ``os.replace``). It holds
both networks (BatchNorm buffers included), both Adam states, the torch generator state,
the numpy generator state, the step, the curves, the configuration and the hash of the
measured data. :func:`fit_hull_model` with an existing checkpoint continues from it; on the
CPU the result equals that of an uninterrupted fit bit for bit (tested).
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from stereotwin.errors import ParameterError, StereoTwinError
from stereotwin.config import FIT_DEFAULTS as _DEFAULTS
from stereotwin.config import FIT_KAPPA_MULTIPLE

from .harmonics import N_COEFFS
from .losses import DESCRIPTOR_LOSSES, critic_objective, descriptor_losses, loss_roughness
from .networks import DEFAULT_DISCRIMINATOR_CHANNELS, Discriminator, Generator
from .projection import ProjectionGrid
from .rotations import EulerCoefficientRotator
from .selection import (SELECTION_DESCRIPTORS, SELECTION_KAPPA, SelectionReference,
                        holdout_split, recompute_batchnorm_statistics, selection_distance,
                        subset_rows)

__all__ = ["FitConfig", "FitProgress", "FitCancelled", "CheckpointMismatchError",
           "fit_hull_model", "measured_data_hash", "code_version"]

CHECKPOINT_FORMAT = "stereotwin.hull.checkpoint/1"
# Fields that may differ between a checkpoint and the resuming call (they do not change
# the numbers a CPU fit produces; a larger ``steps`` extends a fit, there is no schedule).
_RESUME_FREE_FIELDS = ("device", "checkpoint_every", "progress_every", "num_threads", "steps")


class FitCancelled(StereoTwinError):
    """The fit was stopped by ``should_stop()``; a checkpoint was written first."""

    code = "fit_cancelled"

    def __init__(self, step: int, checkpoint_path):
        super().__init__(f"Hull fit cancelled at step {step}; resume from {checkpoint_path}.")
        self.step = step
        self.checkpoint_path = checkpoint_path


class CheckpointMismatchError(ParameterError):
    """A checkpoint belongs to another configuration or other measured data."""

    code = "checkpoint_mismatch"


@dataclass
class FitConfig:
    """Configuration of :func:`fit_hull_model`; defaults are the paper's (Sec. 2.3.4).

    Attributes
    ----------
    batch_size : int
        ``b``, simulated hulls and measured radius functions per generator step (512).
    lr_generator, lr_discriminator : float
        Adam learning rates (0.01, 1e-4).
    critic_every : int
        A critic step every this many generator steps (10).
    critic_batches, critic_batch_size : int
        Mini-batches per critic step and their size (10 x 256).
    kappa : int
        Angles of the radius functions in the fit (16).
    use_discriminator : bool
        Include ``l4`` and train the critic (False: ``l1 + l2 + l3 + l5`` only).
    steps : int
        Generator steps (default chosen by measurement, see the module docstring).
    seed : int
        Seeds the torch and numpy generators of the fit and the network initialisation.
    checkpoint_every : int
        Steps between checkpoints (when a checkpoint path is given).
    progress_every : int
        Steps between progress callbacks.
    device : str
        'auto' (CUDA when present), 'cpu', 'cuda', 'cuda:1', ...
    softmax_temperature : float
        ``tau`` of ``def.sof.max`` in LR px (1.0 printed; 0 hard maximum).
    roughness_threshold_px : float
        The "2 units" of ``rou.los.ter``.
    critic_batchnorm : str
        'separate' or 'joint' (module docstring).
    discriminator_channels : list of int
        See :class:`.networks.Discriminator`.
    condon_shortley : bool
        Basis convention (:mod:`.harmonics`).
    num_threads : int
        torch CPU threads during the fit, restored afterwards (0: leave torch's setting).
        Default 1: on the shared 2-core machine two threads were 5x *slower* under load
        (OpenMP threads spin against other processes; bench/bench_hull_fit.py).
    ema_decay : float
        0 (paper): the model is the generator after the last step. ``d`` in (0, 1) (default
        0.995): the
        model is an exponential moving average of the generator's parameters and BatchNorm
        buffers, ``ema = d ema + (1 - d) current`` after every step (decay ramped up as
        ``min(d, (1 + t) / (10 + t))``), which removes the step-to-step noise of lr 0.01
        (READING item 15; measured in docs/hull.md).
    bn_recompute_batches : int
        When the model is a moving average (``ema_decay > 0``): its BatchNorm running
        statistics are recomputed for the averaged weights by this many training-mode passes
        of ``batch_size`` fresh noise vectors (:func:`.selection.recompute_batchnorm_statistics`),
        for the final model and every selection candidate (default 64; 0: the averaged
        buffers, as before 2026-12-17; docs/hull.md).
    select_snapshots : bool
        Hold out ``holdout_fraction`` of the measured particles from the fit and return the
        candidate snapshot of the (averaged) generator closest to them by the critic-free
        descriptor distance (:mod:`.selection`); candidates every ``select_every`` steps in
        the second half of the fit and the last step. Recorded in ``provenance['selection']``
        and ``curves['selection_step' / 'selection_distance']``.
    holdout_fraction : float
        Share of the measured particles held out when ``select_snapshots`` (0.2; 0: the
        distance is taken in-sample, on the particles the fit uses).
    select_every : int
        Steps between candidate snapshots (500).
    select_n_model : int
        Hulls drawn from each candidate for its selection distance (1000).
    """

    # defaults: stereotwin.config.FIT_DEFAULTS (torch-free, so the API can read them)
    batch_size: int = _DEFAULTS["batch_size"]
    lr_generator: float = _DEFAULTS["lr_generator"]
    lr_discriminator: float = _DEFAULTS["lr_discriminator"]
    critic_every: int = _DEFAULTS["critic_every"]
    critic_batches: int = _DEFAULTS["critic_batches"]
    critic_batch_size: int = _DEFAULTS["critic_batch_size"]
    kappa: int = _DEFAULTS["kappa"]
    use_discriminator: bool = _DEFAULTS["use_discriminator"]
    steps: int = _DEFAULTS["steps"]
    seed: int = _DEFAULTS["seed"]
    checkpoint_every: int = _DEFAULTS["checkpoint_every"]
    progress_every: int = _DEFAULTS["progress_every"]
    device: str = _DEFAULTS["device"]
    softmax_temperature: float = _DEFAULTS["softmax_temperature"]
    roughness_threshold_px: float = _DEFAULTS["roughness_threshold_px"]
    critic_batchnorm: str = _DEFAULTS["critic_batchnorm"]
    discriminator_channels: list = field(default_factory=lambda: list(DEFAULT_DISCRIMINATOR_CHANNELS))
    condon_shortley: bool = _DEFAULTS["condon_shortley"]
    num_threads: int = _DEFAULTS["num_threads"]
    ema_decay: float = _DEFAULTS["ema_decay"]
    bn_recompute_batches: int = _DEFAULTS["bn_recompute_batches"]
    select_snapshots: bool = _DEFAULTS["select_snapshots"]
    holdout_fraction: float = _DEFAULTS["holdout_fraction"]
    select_every: int = _DEFAULTS["select_every"]
    select_n_model: int = _DEFAULTS["select_n_model"]

    def __post_init__(self):
        for name in ("batch_size", "critic_every", "critic_batches", "critic_batch_size",
                     "kappa", "checkpoint_every", "progress_every", "select_every",
                     "select_n_model"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ParameterError(f"FitConfig.{name} must be a positive integer, got {v!r}.")
        if isinstance(self.steps, bool) or not isinstance(self.steps, (int, np.integer)) \
                or self.steps < 0:
            raise ParameterError(f"FitConfig.steps must be >= 0, got {self.steps!r}.")
        if self.kappa % FIT_KAPPA_MULTIPLE:
            raise ParameterError(f"FitConfig.kappa must be divisible by {FIT_KAPPA_MULTIPLE} "
                                 "(discriminator pools).")
        for name in ("lr_generator", "lr_discriminator"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ParameterError(f"FitConfig.{name} must be positive, got {v!r}.")
        if not (math.isfinite(self.softmax_temperature) and self.softmax_temperature >= 0):
            raise ParameterError("FitConfig.softmax_temperature must be >= 0.")
        if not (0.0 <= float(self.ema_decay) < 1.0):
            raise ParameterError("FitConfig.ema_decay must be in [0, 1).")
        self.ema_decay = float(self.ema_decay)
        if isinstance(self.bn_recompute_batches, bool) or \
                not isinstance(self.bn_recompute_batches, (int, np.integer)) or \
                self.bn_recompute_batches < 0:
            raise ParameterError("FitConfig.bn_recompute_batches must be an integer >= 0.")
        self.bn_recompute_batches = int(self.bn_recompute_batches)
        if not (0.0 <= float(self.holdout_fraction) < 1.0):
            raise ParameterError("FitConfig.holdout_fraction must be in [0, 1).")
        self.holdout_fraction = float(self.holdout_fraction)
        self.select_snapshots = bool(self.select_snapshots)
        if self.critic_batchnorm not in ("separate", "joint"):
            raise ParameterError("FitConfig.critic_batchnorm must be 'separate' or 'joint'.")
        self.discriminator_channels = [int(c) for c in self.discriminator_channels]
        self.steps = int(self.steps)
        self.seed = int(self.seed)

    def to_dict(self) -> dict:
        """Plain dict (numbers, strings, lists): JSON- and ``weights_only``-safe."""
        return {f.name: (list(getattr(self, f.name)) if isinstance(getattr(self, f.name), (list, tuple))
                         else getattr(self, f.name)) for f in dataclasses.fields(self)}

    @classmethod
    def from_dict(cls, data: dict) -> "FitConfig":
        """Inverse of :meth:`to_dict`; unknown keys raise ``ParameterError``."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - names
        if unknown:
            raise ParameterError(f"Unknown FitConfig fields: {sorted(unknown)}.")
        return cls(**dict(data))


@dataclass
class FitProgress:
    """What :func:`fit_hull_model` reports to its ``progress`` callback.

    Attributes
    ----------
    step : int
        Generator steps done.
    total_steps : int
    losses : dict of str -> float
        'l1', 'l2', 'l3' (LR px), 'l4', 'l5', 'total' of the last step; 'critic' (last critic
        objective ``l4(M) - l4(S)``) when the discriminator is used.
    descriptor_distance : float
        Mean relative ``l1..l3`` (dimensionless).
    negative_radius_fraction : float
        Share of grid radii ``<= 0`` in the last batch.
    elapsed_s : float
        Wall time of this call so far.
    """

    step: int
    total_steps: int
    losses: dict
    descriptor_distance: float
    negative_radius_fraction: float
    elapsed_s: float


def measured_data_hash(measured) -> str:
    """SHA-256 of the measured radius functions (float64 bytes) and their pixel size."""
    h = hashlib.sha256()
    r = np.ascontiguousarray(np.asarray(measured.radii_px, dtype=np.float64))
    h.update(str(r.shape).encode())
    h.update(r.tobytes())
    h.update(repr(float(measured.pixel_size_nm)).encode())
    return h.hexdigest()


def code_version() -> str:
    """``stereotwin`` version plus the SHA-256 (first 16 hex) of this package's sources."""
    import stereotwin

    h = hashlib.sha256()
    for p in sorted(Path(__file__).parent.glob("*.py")):
        h.update(p.name.encode())
        h.update(p.read_bytes())
    return f"stereotwin {stereotwin.__version__} hull-src {h.hexdigest()[:16]}"


def _resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    dev = torch.device(name)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ParameterError(f"device {name!r} requested but CUDA is not available.")
    return dev


def _atomic_save(obj, path: Path) -> None:
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    with open(tmp, "wb") as fh:
        torch.save(obj, fh)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def _cpu_state(module_or_opt) -> dict:
    def move(x):
        if isinstance(x, torch.Tensor):
            return x.detach().to("cpu").clone()
        if isinstance(x, dict):
            return {k: move(v) for k, v in x.items()}
        if isinstance(x, (list, tuple)):
            return [move(v) for v in x]
        return x
    return move(dict(module_or_opt.state_dict()))


def _check_measured(measured, cfg: FitConfig) -> None:
    if getattr(measured, "pixel_size_nm", None) is None:
        raise ParameterError("The measured radius functions carry no pixel_size_nm; the fit "
                             "works in LR pixel units and needs it to report nm.")
    r = np.asarray(measured.radii_px)
    if r.ndim != 2 or r.shape[0] < 1:
        raise ParameterError("measured.radii_px must be a non-empty (P, K) array.")
    if not np.all(np.isfinite(r)):
        raise ParameterError("measured.radii_px holds non-finite values.")


class _Fit:
    """State of one fit (networks, optimisers, generators, curves)."""

    def __init__(self, measured, cfg: FitConfig, device: torch.device):
        self.measured = measured
        self.cfg = cfg
        self.device = device
        # held-out particles (select_snapshots): never drawn by the fit, only judged against
        self.train_rows, self.holdout_rows = holdout_split(
            len(measured), cfg.holdout_fraction if cfg.select_snapshots else 0.0)
        self.train_set = (measured if self.holdout_rows.size == 0
                          else subset_rows(measured, self.train_rows))
        self.reference = None
        if cfg.select_snapshots:
            self.reference = SelectionReference(
                measured, self.holdout_rows if self.holdout_rows.size else self.train_rows)
        self.candidates: list[dict] = []  # {'step', 'distance', 'ks', 'state'}
        self.dtype = torch.float32
        with torch.random.fork_rng(devices=[]):  # seeded initialisation, global RNG untouched
            torch.manual_seed(cfg.seed)
            self.gen = Generator().to(device)
            self.disc = Discriminator(cfg.discriminator_channels).to(device)
        # fused Adam: one kernel per step instead of a loop over parameter tensors (same
        # update rule; ~1 ms less per generator step on the CPU)
        self.opt_g = torch.optim.Adam(self.gen.parameters(), lr=cfg.lr_generator, fused=True)
        self.opt_d = torch.optim.Adam(self.disc.parameters(), lr=cfg.lr_discriminator, fused=True)
        self.torch_rng = torch.Generator().manual_seed(cfg.seed)
        self.np_rng = np.random.default_rng(cfg.seed)
        self.grid = ProjectionGrid(cfg.kappa, condon_shortley=cfg.condon_shortley)
        self.rotator = EulerCoefficientRotator(condon_shortley=cfg.condon_shortley,
                                               dtype=self.dtype, device=device)
        self.step = 0
        self.curves: dict[str, list] = {k: [] for k in
                                        ("l1", "l2", "l3", "l4", "l5", "total",
                                         "descriptor_distance", "negative_radius_fraction")}
        self.curves["critic_step"] = []
        self.curves["critic"] = []
        self.curves["selection_step"] = []
        self.curves["selection_distance"] = []
        self.last_critic = float("nan")
        self.ema = ({k: v.detach().clone() for k, v in self.gen.state_dict().items()}
                    if cfg.ema_decay > 0 else None)

    def update_ema(self) -> None:
        """``ema = d ema + (1 - d) current`` over the generator's parameters and buffers."""
        if self.ema is None:
            return
        d = min(self.cfg.ema_decay, (1.0 + self.step) / (10.0 + self.step))
        with torch.no_grad():
            avg, cur = [], []
            for k, v in self.gen.state_dict().items():
                if v.is_floating_point():
                    avg.append(self.ema[k])
                    cur.append(v.detach())
                else:
                    self.ema[k].copy_(v)
            # one multi-tensor update instead of 2 x 14 small kernels (same arithmetic)
            torch._foreach_mul_(avg, d)
            torch._foreach_add_(avg, cur, alpha=1.0 - d)

    def model_state(self) -> dict:
        """Generator state of the model at this step, on the CPU.

        The moving average when enabled, with BatchNorm statistics recomputed for the
        averaged weights (``bn_recompute_batches``; noise seeded by seed and step, so a
        resumed fit gives the same state); else the generator itself.
        """
        if self.ema is None:
            return _cpu_state(self.gen)
        state = {k: v.detach().to("cpu").clone() for k, v in self.ema.items()}
        if self.cfg.bn_recompute_batches:
            state = recompute_batchnorm_statistics(
                state, n_batches=self.cfg.bn_recompute_batches,
                batch_size=self.cfg.batch_size,
                seed=(self.cfg.seed * 1_000_003 + self.step) % (2 ** 63))
        return state

    def selection_due(self) -> bool:
        cfg = self.cfg
        return cfg.select_snapshots and (self.step == cfg.steps or (
            self.step % cfg.select_every == 0 and 2 * self.step >= cfg.steps))

    def evaluate_candidate(self) -> None:
        """Judge the current model against the reference particles; keep it as a candidate."""
        state = self.model_state()
        res = selection_distance(state, self.reference, n_model=self.cfg.select_n_model)
        self.candidates.append({"step": int(self.step), "distance": res["distance"],
                                "ks": res["ks"], "state": state})
        self.curves["selection_step"].append(int(self.step))
        self.curves["selection_distance"].append(res["distance"])

    def final_state(self) -> tuple[dict, dict | None]:
        """The model's generator state and the selection record (None without selection)."""
        cfg = self.cfg
        if not cfg.select_snapshots:
            return self.model_state(), None
        if not any(c["step"] == self.step for c in self.candidates):
            self.evaluate_candidate()
        # candidates of the second half of *this* configuration (steps may have been raised)
        eligible = [c for c in self.candidates
                    if 2 * c["step"] >= cfg.steps or c["step"] == self.step]
        best = min(eligible, key=lambda c: (c["distance"], -c["step"]))
        ref = self.reference
        warnings = []
        if ref.n < 100:
            warnings.append({
                "code": "selection_small_reference",
                "message": f"The selection distance uses {ref.n} reference particles; its "
                           "KS noise (~1.36/sqrt(n)) may exceed the differences it ranks.",
                "n_reference": ref.n})
        record = {
            "criterion": ("mean two-sample KS over " + ", ".join(SELECTION_DESCRIPTORS)
                          + f" at kappa = {SELECTION_KAPPA}: true projections of "
                          f"{cfg.select_n_model} candidate hulls vs the reference particles"),
            "holdout_fraction": cfg.holdout_fraction,
            "in_sample": bool(self.holdout_rows.size == 0),
            "n_reference": ref.n,
            "n_fit_particles": int(len(self.train_set)),
            "reference_rows": [int(r) for r in ref.rows],
            "reference_rows_sha256": ref.rows_sha256(),
            "n_model": cfg.select_n_model,
            "candidates": [{"step": c["step"], "distance": c["distance"], "ks": dict(c["ks"])}
                           for c in eligible],
            "chosen_step": best["step"],
            "chosen_distance": best["distance"],
            "last_step_distance": next(c["distance"] for c in eligible if c["step"] == self.step),
            "warnings": warnings,
        }
        return best["state"], record

    # -- data --------------------------------------------------------------------------
    def _simulate(self, n: int, groups: int = 1):
        """``n`` rotated hulls: grid radii ``(n, kappa, 9)`` and projections ``(n, kappa)``.

        ``groups``: the generator's BatchNorm takes statistics per block of ``n / groups``.
        """
        noise = torch.randn(n, N_COEFFS, generator=self.torch_rng).to(self.device, self.dtype)
        angles = [v.to(self.device, self.dtype) for v in self.rotator.draw(n, self.torch_rng)]
        coeffs = self.rotator.rotate(self.gen(noise, groups), *angles)  # uniform 3D rotation
        grid_r = self.grid.radii(coeffs)
        return grid_r, self.grid.project(grid_r, self.cfg.softmax_temperature)

    def _measured(self, n: int) -> torch.Tensor:
        r = self.train_set.random_batch(n, self.cfg.kappa, self.np_rng)
        return torch.as_tensor(np.asarray(r), dtype=self.dtype).to(self.device)

    # -- steps -------------------------------------------------------------------------
    def critic_step(self) -> float:
        """One Adam step of D on ``critic_batches`` mini-batches, evaluated in one pass.

        Each mini-batch of ``critic_batch_size`` is its own BatchNorm batch
        (:class:`.networks.GroupedBatchNorm1d`), exactly as separate calls would be.
        """
        cfg = self.cfg
        k, n = cfg.critic_batches, cfg.critic_batch_size
        with torch.no_grad():
            self.gen.train()
            sim = self._simulate(k * n, groups=k)[1]
            meas = self._measured(k * n)
        self.disc.train()
        self.disc.requires_grad_(True)
        self.opt_d.zero_grad(set_to_none=True)
        if cfg.critic_batchnorm == "joint":
            # mini-batch i = [measured_i ; simulated_i] shares one BatchNorm batch
            x = torch.stack([meas.reshape(k, n, -1), sim.reshape(k, n, -1)], dim=1)
            out = self.disc(x.reshape(2 * k * n, -1), groups=k).reshape(k, 2, n)
            obj = critic_objective(out[:, 0].reshape(-1), out[:, 1].reshape(-1))
        else:
            out = self.disc(torch.cat([meas, sim], dim=0), groups=2 * k)
            obj = critic_objective(out[: k * n], out[k * n:])
        obj.backward()
        self.opt_d.step()
        self.disc.parameters_changed()  # fused Adam: in place, no version bump
        return float(obj.detach())

    def generator_step(self) -> dict:
        cfg = self.cfg
        self.gen.train()
        grid_r, s2d = self._simulate(cfg.batch_size)
        m2d = self._measured(cfg.batch_size)
        l123, measured_means = descriptor_losses(s2d, m2d)
        losses = {name: l123[i] for i, (name, _, _) in enumerate(DESCRIPTOR_LOSSES)}
        rel = l123.detach() / measured_means.abs().clamp_min(1e-12)
        if cfg.use_discriminator:
            self.disc.requires_grad_(False)
            self.disc.train(cfg.critic_batchnorm == "separate")
            losses["l4"] = self.disc(s2d).mean()  # eq_discriminator_loss
        else:
            losses["l4"] = torch.zeros((), device=self.device, dtype=self.dtype)
        losses["l5"] = loss_roughness(grid_r, cfg.roughness_threshold_px)
        total = losses["l1"] + losses["l2"] + losses["l3"] + losses["l4"] + losses["l5"]
        self.opt_g.zero_grad(set_to_none=True)
        total.backward()
        self.opt_g.step()
        out = {k: float(v.detach()) for k, v in losses.items()}
        out["total"] = float(total.detach())
        out["descriptor_distance"] = float(rel.mean())
        out["negative_radius_fraction"] = float((grid_r.detach() <= 0).to(self.dtype).mean())
        return out

    # -- persistence -------------------------------------------------------------------
    def checkpoint(self, measured_hash: str) -> dict:
        return {
            "format": CHECKPOINT_FORMAT,
            "step": int(self.step),
            "config": self.cfg.to_dict(),
            "measured_sha256": measured_hash,
            "generator": _cpu_state(self.gen),
            "discriminator": _cpu_state(self.disc),
            "opt_generator": _cpu_state(self.opt_g),
            "opt_discriminator": _cpu_state(self.opt_d),
            "torch_rng": self.torch_rng.get_state(),
            "numpy_rng": self.np_rng.bit_generator.state,
            "curves": {k: list(v) for k, v in self.curves.items()},
            "generator_ema": None if self.ema is None else
            {k: v.detach().to("cpu").clone() for k, v in self.ema.items()},
            "selection_candidates": [dict(c) for c in self.candidates],
        }

    def restore(self, ck: dict, measured_hash: str) -> None:
        if ck.get("format") != CHECKPOINT_FORMAT:
            raise CheckpointMismatchError("The checkpoint file is not a hull-fit checkpoint.")
        if ck["measured_sha256"] != measured_hash:
            raise CheckpointMismatchError(
                "The checkpoint was written for other measured data; delete it or use "
                "another checkpoint path.")
        mine = self.cfg.to_dict()
        theirs = dict(ck["config"])
        diff = sorted(k for k in mine if k not in _RESUME_FREE_FIELDS and mine[k] != theirs.get(k))
        if diff:
            raise CheckpointMismatchError(
                f"The checkpoint was written with another configuration (fields {diff}); "
                "delete it or use another checkpoint path.")
        if int(ck["step"]) > self.cfg.steps:
            raise CheckpointMismatchError(
                f"The checkpoint is at step {ck['step']}, beyond steps={self.cfg.steps}.")
        self.gen.load_state_dict(ck["generator"])
        self.disc.load_state_dict(ck["discriminator"])
        self.disc.parameters_changed()
        self.opt_g.load_state_dict(ck["opt_generator"])
        self.opt_d.load_state_dict(ck["opt_discriminator"])
        self.torch_rng.set_state(ck["torch_rng"])
        self.np_rng.bit_generator.state = ck["numpy_rng"]
        if self.ema is not None:
            self.ema = {k: v.to(self.device) for k, v in ck["generator_ema"].items()}
        self.curves = {k: list(v) for k, v in ck["curves"].items()}
        self.candidates = [dict(c) for c in ck.get("selection_candidates", [])]
        self.step = int(ck["step"])
        if self.curves["critic"]:
            self.last_critic = float(self.curves["critic"][-1])


def fit_hull_model(measured, config: FitConfig | None = None, *,
                   progress: Callable[[FitProgress], None] | None = None,
                   checkpoint_path=None,
                   should_stop: Callable[[], bool] | None = None):
    """Fit the hull model to measured radius functions (paper Sec. 2.3).

    Parameters
    ----------
    measured : stereotwin.radial.RadialSet
        Measured radius functions in LR px (``radii_px``), with ``pixel_size_nm`` and
        ``random_batch(n, kappa, rng)``.
    config : FitConfig, optional
        Default ``FitConfig()``.
    progress : callable, optional
        Called with a :class:`FitProgress` every ``config.progress_every`` steps and after
        the last step. An exception it raises ends the fit (the last checkpoint stays).
    checkpoint_path : str or Path, optional
        Where checkpoints are written; an existing checkpoint there is resumed (it must
        match ``config`` and ``measured``, else :class:`CheckpointMismatchError`).
    should_stop : callable, optional
        Polled before every step; when it returns True a checkpoint is written (if a path
        is given) and :class:`FitCancelled` is raised.

    Returns
    -------
    HullModel
        Generator weights, configuration, ``pixel_size_nm``, provenance and loss curves.
    """
    from .model import HullModel

    cfg = config if config is not None else FitConfig()
    _check_measured(measured, cfg)
    device = _resolve_device(cfg.device)
    mhash = measured_data_hash(measured)
    old_threads = torch.get_num_threads()
    if cfg.num_threads:
        torch.set_num_threads(int(cfg.num_threads))
    t0 = time.perf_counter()
    try:
        fit = _Fit(measured, cfg, device)
        ck_path = Path(checkpoint_path) if checkpoint_path is not None else None
        resumed_from = None
        if ck_path is not None and ck_path.exists():
            ck = torch.load(ck_path, map_location="cpu", weights_only=True)
            fit.restore(ck, mhash)
            resumed_from = fit.step
            del ck

        def report():
            if progress is None:
                return
            c = fit.curves
            losses = {k: c[k][-1] for k in ("l1", "l2", "l3", "l4", "l5", "total")} if c["l1"] else {}
            if cfg.use_discriminator and losses:
                losses["critic"] = fit.last_critic
            progress(FitProgress(
                step=fit.step, total_steps=cfg.steps, losses=losses,
                descriptor_distance=c["descriptor_distance"][-1] if c["l1"] else float("nan"),
                negative_radius_fraction=(c["negative_radius_fraction"][-1] if c["l1"]
                                          else float("nan")),
                elapsed_s=time.perf_counter() - t0))

        while fit.step < cfg.steps:
            if should_stop is not None and should_stop():
                if ck_path is not None:
                    _atomic_save(fit.checkpoint(mhash), ck_path)
                raise FitCancelled(fit.step, ck_path)
            if cfg.use_discriminator and fit.step % cfg.critic_every == 0:
                fit.last_critic = fit.critic_step()
                fit.curves["critic_step"].append(fit.step)
                fit.curves["critic"].append(fit.last_critic)
            rec = fit.generator_step()
            for k, v in rec.items():
                fit.curves[k].append(v)
            fit.update_ema()
            fit.step += 1
            if fit.selection_due():
                fit.evaluate_candidate()
            if ck_path is not None and (fit.step % cfg.checkpoint_every == 0
                                        or fit.step == cfg.steps):
                _atomic_save(fit.checkpoint(mhash), ck_path)
            if fit.step % cfg.progress_every == 0 or fit.step == cfg.steps:
                report()
        state, selection = fit.final_state()
        elapsed = time.perf_counter() - t0
        provenance = {
            "measured_sha256": mhash,
            "n_measured": int(np.asarray(measured.radii_px).shape[0]),
            "seed": cfg.seed,
            "code_version": code_version(),
            "torch_version": str(torch.__version__),
            "device": str(device),
            "steps_done": int(fit.step),
            "resumed_from_step": -1 if resumed_from is None else int(resumed_from),
            "fit_wall_s_this_call": float(elapsed),
            "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "n_fit_particles": int(len(fit.train_set)),
            "bn_statistics": ("running statistics of the fit" if cfg.ema_decay == 0 else
                              "recomputed for the averaged weights" if cfg.bn_recompute_batches
                              else "averaged running statistics"),
        }
        if selection is not None:
            provenance["selection"] = selection
        return HullModel(state, pixel_size_nm=float(measured.pixel_size_nm),
                         config=cfg.to_dict(), provenance=provenance,
                         curves={k: list(v) for k, v in fit.curves.items()})
    finally:
        if cfg.num_threads:
            torch.set_num_threads(old_threads)
