"""Averaged-generator BatchNorm statistics and fit selection on held-out measured particles.

Two pieces used by :func:`.fit.fit_hull_model` (docs/hull.md, "Moving average and
BatchNorm" and "Fit selection"):

* :func:`recompute_batchnorm_statistics`: the moving average of the generator averages its
  weights; the BatchNorm running statistics that belong to the averaged weights are those of
  the averaged network's own layer inputs, not the average of the statistics of past
  networks. They are recomputed by forward passes in training mode (no gradient) on fresh
  noise with a cumulative average (``momentum=None``), as ``torch.optim.swa_utils.update_bn``
  does.
* :func:`holdout_split` and :func:`selection_distance`: a fraction of the measured
  particles is held out of the fit; candidate snapshots (or fits of several seeds) are
  compared by a critic-free distance computed on the measured data only: the mean over the
  Sec. 3 descriptors (area, circumference, d_min, d_max, elongation) of the two-sample KS
  statistic between true projections of the candidate's hulls and the held-out particles,
  at ``kappa = 128``. The truth is never consulted.
"""

from __future__ import annotations

import hashlib

import numpy as np
import torch
from scipy import stats

from stereotwin import descriptors2d
from stereotwin.radial import RadialSet

from .harmonics import N_COEFFS
from .networks import Generator, GroupedBatchNorm1d

__all__ = ["SELECTION_DESCRIPTORS", "SELECTION_KAPPA", "SELECTION_N_MODEL",
           "SELECTION_RESOLUTION", "recompute_batchnorm_statistics", "holdout_split",
           "subset_rows", "SelectionReference", "selection_distance", "select_best",
           "fit_and_select"]

#: Descriptors of the selection distance (paper Sec. 3), on radius functions at kappa = 128.
SELECTION_DESCRIPTORS = ("area", "circumference", "d_min", "d_max", "elongation")
SELECTION_KAPPA = 128
#: Hulls drawn from a candidate for its distance (the same noise for every candidate).
SELECTION_N_MODEL = 1000  # default of FitConfig.select_n_model
#: Silhouette resolution of the candidates' true projections (azimuths, polar angles):
#: coarser than :func:`.truth.true_projection_radius_functions`' default for speed
#: (docs/hull.md: same KS to 1e-3).
SELECTION_RESOLUTION = (512, 65)
_HOLDOUT_KEY = 0x5E1EC7  # the split depends on the number of particles only, not on the seed
_NOISE_SEED = 0x5E1EC8
_VIEW_SEED = 0x5E1EC9


@torch.no_grad()
def recompute_batchnorm_statistics(generator_state: dict, *, n_batches: int, batch_size: int,
                                   seed: int) -> dict:
    """Generator state with BatchNorm running statistics recomputed for its own weights.

    Parameters
    ----------
    generator_state : dict of str -> Tensor
        ``Generator.state_dict()`` (e.g. the moving average of the weights).
    n_batches, batch_size : int
        Training-mode forward passes on ``batch_size`` standard normal noise vectors each;
        the running statistics become the cumulative average over the ``n_batches`` batch
        statistics (unbiased variance), i.e. the expected batch statistics of a training
        step of the averaged network.
    seed : int
        Seeds the noise (a private ``torch.Generator``; the fit's random streams are
        untouched).

    Returns
    -------
    dict of str -> Tensor
        A new state (CPU, float32), parameters unchanged, BatchNorm buffers replaced.
    """
    gen = Generator()
    gen.load_state_dict({k: v.detach().to("cpu") for k, v in generator_state.items()})
    bns = [m for m in gen.modules() if isinstance(m, GroupedBatchNorm1d)]
    for bn in bns:
        bn.reset_running_stats()
        bn.momentum = None
    gen.train()
    rng = torch.Generator().manual_seed(int(seed))
    for _ in range(int(n_batches)):
        gen(torch.randn(int(batch_size), N_COEFFS, generator=rng))
    return {k: v.detach().clone() for k, v in gen.state_dict().items()}


def holdout_split(n: int, fraction: float) -> tuple[np.ndarray, np.ndarray]:
    """Rows of ``n`` measured particles kept for the fit and held out for selection.

    The split depends on ``n`` and ``fraction`` only (not on the fit seed), so fits of
    several seeds are judged on the same held-out particles.

    Returns
    -------
    train_rows, holdout_rows : int64 ndarrays, sorted, disjoint, together ``0..n-1``
        ``holdout_rows`` has ``round(fraction * n)`` rows (at least 1 when ``fraction > 0``
        and ``n >= 2``; none when ``fraction == 0``).
    """
    n = int(n)
    k = int(round(float(fraction) * n))
    if fraction > 0 and n >= 2:
        k = min(max(k, 1), n - 1)
    else:
        k = 0
    perm = np.random.default_rng([_HOLDOUT_KEY, n]).permutation(n)
    return np.sort(perm[k:]).astype(np.int64), np.sort(perm[:k]).astype(np.int64)


def subset_rows(measured: RadialSet, rows) -> RadialSet:
    """The particles at ``rows`` (positions, not ids) of a RadialSet."""
    rows = np.asarray(rows, dtype=np.int64)
    return RadialSet(ids=measured.ids[rows], centres_px=measured.centres_px[rows],
                     radii_px=measured.radii_px[rows], pixel_size_nm=measured.pixel_size_nm,
                     source=None if measured.source is None else measured.source[rows])


def _descriptors(radii) -> dict:
    d = descriptors2d.describe(np.asarray(radii, dtype=np.float64))
    return {k: np.asarray(d[k]) for k in SELECTION_DESCRIPTORS}


class SelectionReference:
    """Descriptors of the reference particles (held-out measured) at ``kappa = 128``, LR px.

    Parameters
    ----------
    measured : RadialSet
        The reference particles (``radii_px`` at the base resolution, ``pixel_size_nm``).
    rows : array_like of int
        Their positions in ``measured`` (recorded in the selection's provenance).
    """

    def __init__(self, measured: RadialSet, rows):
        self.rows = np.asarray(rows, dtype=np.int64)
        self.pixel_size_nm = float(measured.pixel_size_nm)
        self.descriptors = _descriptors(subset_rows(measured, self.rows).sample(SELECTION_KAPPA))

    @property
    def n(self) -> int:
        return int(self.rows.size)

    def rows_sha256(self) -> str:
        return hashlib.sha256(self.rows.tobytes()).hexdigest()


def selection_distance(generator_state: dict, reference: SelectionReference, *,
                       n_model: int = SELECTION_N_MODEL) -> dict:
    """Critic-free distance of a generator to the reference particles (module docstring).

    ``n_model`` hulls are drawn in eval mode from fixed noise (the same for every
    candidate), projected in fixed random views (:func:`.truth.true_projection_radius_functions`
    at :data:`SELECTION_RESOLUTION`) at the reference's pixel size.

    Returns
    -------
    dict
        'distance' (mean KS over :data:`SELECTION_DESCRIPTORS`), 'ks' (descriptor -> KS).
    """
    from .model import HullModel
    from .truth import true_projection_radius_functions

    px = reference.pixel_size_nm
    model = HullModel(generator_state, pixel_size_nm=px, config={}, provenance={})
    a_nm = model.sample_coefficients_nm(int(n_model), seed=_NOISE_SEED)
    n_az, n_th = SELECTION_RESOLUTION
    r_px = true_projection_radius_functions(a_nm, pixel_size_nm=px, kappa=SELECTION_KAPPA,
                                            seed=_VIEW_SEED, n_azimuth=n_az,
                                            n_theta=n_th) / px
    d = _descriptors(r_px)
    ks = {k: float(stats.ks_2samp(d[k], reference.descriptors[k]).statistic)
          for k in SELECTION_DESCRIPTORS}
    return {"distance": float(np.mean(list(ks.values()))), "ks": ks}


def select_best(models):
    """Of fitted :class:`.model.HullModel` s judged on the same held-out particles, the best.

    For fits of several seeds on the same measured data with ``select_snapshots=True``:
    each model's provenance holds its selection distance; the one with the smallest wins.
    Raises ``ValueError`` when the models were not judged on the same particles.

    Returns
    -------
    (HullModel, list of float)
        The chosen model and every model's distance, in input order.
    """
    models = list(models)
    if not models:
        raise ValueError("no models to select from")
    sel = [m.provenance.get("selection") for m in models]
    if any(s is None for s in sel):
        raise ValueError("every model needs a 'selection' record (FitConfig.select_snapshots)")
    keys = {(m.provenance.get("measured_sha256"), s["reference_rows_sha256"])
            for m, s in zip(models, sel)}
    if len(keys) != 1:
        raise ValueError("the models were fitted to other data or judged on other particles")
    dist = [float(s["chosen_distance"]) for s in sel]
    return models[int(np.argmin(dist))], dist


def fit_and_select(measured, config, seeds, *, checkpoint_dir=None, progress=None,
                   should_stop=None):
    """Fit one model per seed with snapshot selection and return the best on held-out data.

    Parameters
    ----------
    measured : stereotwin.radial.RadialSet
    config : FitConfig
        Its ``seed`` is replaced by each of ``seeds``; ``select_snapshots`` is forced on.
    seeds : sequence of int
    checkpoint_dir : str or Path, optional
        One checkpoint per seed (``seed_<s>.ckpt``), resumed when present.
    progress, should_stop : callable, optional
        As for :func:`.fit.fit_hull_model` (called for every seed's fit).

    Returns
    -------
    HullModel
        The model of the seed with the smallest selection distance; its provenance gains
        ``'seed_selection'``: ``{'seeds', 'distances', 'chosen_seed'}``.
    """
    import dataclasses
    from pathlib import Path

    from .fit import fit_hull_model

    seeds = [int(s) for s in seeds]
    if not seeds:
        raise ValueError("at least one seed is needed")
    models = []
    for s in seeds:
        cfg = dataclasses.replace(config, seed=s, select_snapshots=True)
        ck = None if checkpoint_dir is None else Path(checkpoint_dir) / f"seed_{s}.ckpt"
        models.append(fit_hull_model(measured, cfg, progress=progress, checkpoint_path=ck,
                                     should_stop=should_stop))
    best, dist = select_best(models)
    best.provenance["seed_selection"] = {"seeds": seeds, "distances": dist,
                                         "chosen_seed": seeds[models.index(best)]}
    return best
