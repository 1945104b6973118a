"""Bootstrap confidence intervals and KS distances for twin sets (issue 9, item 8).

* :func:`bootstrap_location`: mean and quartiles of one sample with percentile
  bootstrap intervals (resampling the observations: twins, or measured particles).
* :func:`ks_distance`: two-sample Kolmogorov-Smirnov distance and p-value
  (:func:`scipy.stats.ks_2samp`).
* :func:`bootstrap_ks`: the KS distance with a bootstrap interval, both samples
  resampled (measured particles and twins).
* :func:`twinset_summary`: all of the above for a twin set (3D descriptors of the
  twins; 2D descriptors of measured, hull-model and packing-model projections).

Units: every location statistic is in the unit of its input (nm, nm^2, nm^3, 1/nm
or unitless, as the descriptor key says); KS distances and p-values are unitless.

Every resampling is vectorised over the ``resamples`` (``B``) draws: one ``(B, n)``
integer draw per statistic (in blocks that bound the memory), sorted along its rows
for quantiles (sorted indices into the sorted sample are the sorted resample), or
turned into row-wise cumulative counts for KS; no Python loop over ``B``. In
:func:`twinset_summary` each statistic has its own stream,
``SeedSequence(seed, spawn_key=(BOOTSTRAP_STREAM, crc32(name)))``, so a summary is
deterministic by seed and adding or removing a series does not change the intervals
of the others; the twins of a set use ``spawn_key=(i,)``, so the streams never
coincide. Measured coverage: docs/twins.md.
"""

from __future__ import annotations

import numpy as np

from stereotwin.errors import ParameterError

#: Default number of bootstrap resamples ``B``.
DEFAULT_RESAMPLES = 1000
#: Default two-sided confidence level.
DEFAULT_LEVEL = 0.95
#: First spawn-key word of the bootstrap streams (twin ``i`` uses ``(i,)``).
BOOTSTRAP_STREAM = 2**32 - 1
#: Quartiles reported with the mean, as ``q25``, ``q50``, ``q75``.
QUARTILES = (0.25, 0.5, 0.75)
#: Fewer observations than this make a bootstrap interval a rough guide (warned).
MIN_BOOTSTRAP_N = 10
#: Elements of one ``(block, n)`` resample block (bounds the memory at ~32 MB of int64).
_BLOCK_ELEMENTS = 4_000_000

#: Interval method of :func:`bootstrap_ks`: ``"basic"`` (``2 D - quantiles``, clipped at
#: 0) corrects the upward bias of resampled KS distances; ``"percentile"`` is the plain
#: percentile interval (docs/twins.md, measured coverage of both).
KS_INTERVALS = ("basic", "percentile")


def _clean(values) -> tuple[np.ndarray, int]:
    """Finite float values of a 1D array-like (None -> dropped) and the number dropped."""
    arr = np.asarray(values)
    if arr.dtype == object:
        arr = np.array([np.nan if v is None else v for v in arr.ravel()], dtype=float)
    a = np.asarray(arr, dtype=float).ravel()
    keep = np.isfinite(a)
    return a[keep], int(a.size - keep.sum())


def _check(resamples: int, level: float) -> None:
    if isinstance(resamples, bool) or not isinstance(resamples, (int, np.integer)) or resamples < 2:
        raise ParameterError(f"resamples must be an integer >= 2, got {resamples!r}")
    if not (0.0 < float(level) < 1.0):
        raise ParameterError(f"level must be in (0, 1), got {level!r}")


def _rng(seed) -> np.random.Generator:
    if isinstance(seed, np.random.Generator):
        return seed
    return np.random.default_rng(seed)


def percentile_interval(statistics, level: float = DEFAULT_LEVEL) -> list[float]:
    """Two-sided percentile interval of bootstrap statistics.

    Parameters
    ----------
    statistics : (B,) array_like
        The statistic on each resample.
    level : float
        Confidence level (0.95: the 2.5 % and 97.5 % quantiles, numpy's linear rule).

    Returns
    -------
    list of float
        ``[low, high]`` in the statistic's unit.
    """
    alpha = 1.0 - float(level)
    lo, hi = np.quantile(np.asarray(statistics, float), [alpha / 2, 1.0 - alpha / 2])
    return [float(lo), float(hi)]


def _sorted_quantiles(sorted_rows: np.ndarray, probs) -> np.ndarray:
    """Quantiles of each row of an already sorted ``(B, n)`` array, numpy's linear rule.

    Returns ``(len(probs), B)``.
    """
    n = sorted_rows.shape[-1]
    out = np.empty((len(probs), sorted_rows.shape[0]))
    for k, p in enumerate(probs):  # a handful of quantiles, not a loop over B
        pos = (n - 1) * float(p)
        lo = int(np.floor(pos))
        hi = min(lo + 1, n - 1)
        frac = pos - lo
        out[k] = sorted_rows[:, lo] * (1.0 - frac) + sorted_rows[:, hi] * frac
    return out


def bootstrap_location(values, *, resamples: int = DEFAULT_RESAMPLES, level: float = DEFAULT_LEVEL,
                       seed=0, quantiles=QUARTILES) -> dict:
    """Mean and quantiles of a sample with percentile bootstrap intervals.

    Parameters
    ----------
    values : (n,) array_like
        Observations in any unit (e.g. twin volumes in nm^3); None and non-finite
        values are dropped and counted.
    resamples : int
        Bootstrap resamples ``B`` (default 1000).
    level : float
        Two-sided confidence level (default 0.95).
    seed : int, SeedSequence or Generator
        Seed of the resampling (deterministic by seed).
    quantiles : sequence of float
        Probabilities of the reported quantiles (default the quartiles).

    Returns
    -------
    dict
        ``{"n", "n_dropped", "mean": {"value", "ci": [lo, hi]}, "q25": {...}, ...}`` in
        the unit of ``values`` (``q50`` for probability 0.5). With ``n = 0`` every value
        is None; with ``n = 1`` the interval is the single value.
    """
    _check(resamples, level)
    x, dropped = _clean(values)
    n = int(x.size)
    names = [f"q{int(round(100 * p)):02d}" for p in quantiles]
    out = {"n": n, "n_dropped": dropped}
    if n == 0:
        out["mean"] = {"value": None, "ci": [None, None]}
        out.update({k: {"value": None, "ci": [None, None]} for k in names})
        return out
    rng = _rng(seed)
    xs = np.sort(x)
    b = int(resamples)
    means = np.empty(b)
    qs = np.empty((len(names), b))
    block = max(1, _BLOCK_ELEMENTS // n)
    for start in range(0, b, block):  # blocks of resamples bound the memory (not one per resample)
        m = min(block, b - start)
        idx = rng.integers(0, n, size=(m, n))
        idx.sort(axis=1)  # indices into the sorted sample, sorted: a sorted resample
        rows = xs[idx]
        means[start:start + m] = rows.mean(axis=1)
        qs[:, start:start + m] = _sorted_quantiles(rows, quantiles)
    point_q = np.quantile(xs, list(quantiles))
    out["mean"] = {"value": float(xs.mean()), "ci": percentile_interval(means, level)}
    for k, name in enumerate(names):
        out[name] = {"value": float(point_q[k]), "ci": percentile_interval(qs[k], level)}
    return out


def ks_distance(a, b) -> tuple[float, float]:
    """Two-sample KS distance ``sup |F_a - F_b|`` and its p-value (``scipy.stats.ks_2samp``).

    Parameters
    ----------
    a, b : array_like
        Two samples in the same unit (non-finite values dropped).

    Returns
    -------
    (float, float)
        Distance in [0, 1] and the two-sided p-value (scipy's ``method="auto"``: exact
        for small samples, asymptotic otherwise). ``(nan, nan)`` if a sample is empty.
    """
    from scipy.stats import ks_2samp

    xa, _ = _clean(a)
    xb, _ = _clean(b)
    if xa.size == 0 or xb.size == 0:
        return float("nan"), float("nan")
    res = ks_2samp(xa, xb)
    return float(res.statistic), float(res.pvalue)


def _cumulative_at(sorted_x: np.ndarray, idx: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """ECDFs of resamples ``sorted_x[idx]`` (rows) evaluated at ``grid``: ``(m, len(grid))``."""
    m, n = idx.shape
    offset = (np.arange(m) * n)[:, None]
    counts = np.bincount((idx + offset).ravel(), minlength=m * n).reshape(m, n)
    cum = np.concatenate([np.zeros((m, 1), np.int64), np.cumsum(counts, axis=1)], axis=1)
    pos = np.searchsorted(sorted_x, grid, side="right")  # how many original values <= grid
    return cum[:, pos] / n


def resampled_ks(a, b, *, resamples: int = DEFAULT_RESAMPLES, seed=0) -> np.ndarray:
    """KS distances between bootstrap resamples of ``a`` and of ``b``, vectorised over ``B``.

    Both samples are resampled independently with replacement. The ECDFs jump only at
    original values, so each resample's distance is the maximum of ``|F_a - F_b|`` over
    the pooled original values (exactly what ``ks_2samp`` computes on the resample).

    Returns
    -------
    (B,) ndarray
    """
    xa = np.sort(_clean(a)[0])
    xb = np.sort(_clean(b)[0])
    if xa.size == 0 or xb.size == 0:
        return np.full(int(resamples), np.nan)
    rng = _rng(seed)
    grid = np.union1d(xa, xb)
    out = np.empty(int(resamples))
    block = max(1, _BLOCK_ELEMENTS // (grid.size + max(xa.size, xb.size)))
    for start in range(0, int(resamples), block):
        m = min(block, int(resamples) - start)
        ia = rng.integers(0, xa.size, size=(m, xa.size))
        ib = rng.integers(0, xb.size, size=(m, xb.size))
        fa = _cumulative_at(xa, ia, grid)
        fb = _cumulative_at(xb, ib, grid)
        out[start:start + m] = np.abs(fa - fb).max(axis=1)
    return out


def bootstrap_ks(a, b, *, resamples: int = DEFAULT_RESAMPLES, level: float = DEFAULT_LEVEL, seed=0,
                 interval: str = "basic") -> dict:
    """KS distance of two samples with its p-value and a bootstrap interval.

    Parameters
    ----------
    a, b : array_like
        E.g. measured particles and twin projections of one 2D descriptor (same unit).
    resamples, level, seed
        As :func:`bootstrap_location`.
    interval : {"basic", "percentile"}
        ``"basic"``: ``[2 D - q_hi, 2 D - q_lo]`` of the resampled distances, clipped
        to [0, 1] (default: resampled distances sit above ``D`` by about the sampling
        noise, and the basic interval removes that first-order bias);
        ``"percentile"``: ``[q_lo, q_hi]``.

    Returns
    -------
    dict
        ``{"statistic", "p_value", "ci": [lo, hi], "n_a", "n_b", "interval"}``; the
        distance is unitless in [0, 1].
    """
    _check(resamples, level)
    if interval not in KS_INTERVALS:
        raise ParameterError(f"interval must be one of {KS_INTERVALS}, got {interval!r}")
    xa, _ = _clean(a)
    xb, _ = _clean(b)
    d, p = ks_distance(xa, xb)
    out = {"statistic": None if np.isnan(d) else d, "p_value": None if np.isnan(p) else p,
           "ci": [None, None], "n_a": int(xa.size), "n_b": int(xb.size), "interval": interval}
    if np.isnan(d):
        return out
    lo, hi = percentile_interval(resampled_ks(xa, xb, resamples=resamples, seed=seed), level)
    if interval == "basic":
        lo, hi = 2.0 * d - hi, 2.0 * d - lo
    out["ci"] = [float(np.clip(lo, 0.0, 1.0)), float(np.clip(hi, 0.0, 1.0))]
    return out


def ks_critical_value(n_a: int, n_b: int, level: float = DEFAULT_LEVEL) -> float | None:
    """Asymptotic critical KS distance of two samples from one distribution.

    ``c(alpha) sqrt((n_a + n_b) / (n_a n_b))`` with ``c`` the ``1 - alpha`` quantile of
    the Kolmogorov distribution (``scipy.special.kolmogi``; 1.358 at 95 %): the distance
    that two samples of these sizes from the *same* distribution exceed with probability
    ``1 - level``, i.e. the KS noise floor (0.084 for 300 twins against 2,000
    particles). None if a sample is empty.
    """
    from scipy.special import kolmogi

    if n_a < 1 or n_b < 1:
        return None
    c = float(kolmogi(1.0 - float(level)))
    return float(c * np.sqrt((n_a + n_b) / (n_a * n_b)))


def _stream(seed: int, name: str) -> np.random.Generator:
    """The Generator of one statistic: its stream depends on the seed and its name only."""
    import zlib

    word = zlib.crc32(name.encode("utf-8"))
    return np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=(BOOTSTRAP_STREAM, word)))


def twinset_summary(packing_3d: dict, *, packing_2d: dict, hull_2d: dict | None = None,
                    measured_2d: dict | None = None, seed: int, units: dict | None = None,
                    resamples: int = DEFAULT_RESAMPLES, level: float = DEFAULT_LEVEL,
                    ks_interval: str = "basic") -> dict:
    """Bootstrap summary of a twin set: 3D descriptors, 2D descriptors, KS to measured.

    Parameters
    ----------
    packing_3d : dict of str to (n_twins,) array
        3D descriptors of the twins (``volume_nm3``, ``surface_area_nm2``,
        ``specific_surface_per_nm``, ``sphericity``); intervals resample the twins.
    packing_2d, hull_2d, measured_2d : dict of str to array
        2D descriptors (``area_nm2``, ``circumference_nm``, ``d_min_nm``, ``d_max_nm``,
        ``elongation``) of the twins' projections, of their hulls' projections (same
        directions) and of the measured LR particles.
    seed : int
        Seed of every resampling (the twin set's seed; the streams are disjoint from
        the twins', see the module docstring).
    units : dict of str to str, optional
        Unit per descriptor key, copied into the summary.
    resamples, level
        Bootstrap resamples ``B`` and confidence level.
    ks_interval : {"basic", "percentile"}
        Interval of the KS distances (:func:`bootstrap_ks`).

    Returns
    -------
    dict
        ``{"method", "level", "resamples", "seed", "spawn_key", "ks_interval", "n_twins",
        "n_measured", "descriptors_3d": {key: {"unit", "n", "mean", "q25", "q50", "q75"}},
        "projections": {key: {"unit", "series": {name: location}, "ks": {name: ks}}},
        "warnings": [...]}``; a location is :func:`bootstrap_location`'s dict, a KS entry
        :func:`bootstrap_ks`'s plus ``"critical_value"`` (:func:`ks_critical_value`), for
        "hull model" and "packing model" against "measured".
    """
    _check(resamples, level)
    units = units or {}
    warnings: list[dict] = []

    def location(key: str, series: str, values, group: str) -> dict:
        loc = bootstrap_location(values, resamples=resamples, level=level,
                                 seed=_stream(seed, f"{group}/{key}/{series}"))
        if loc["n_dropped"]:
            warnings.append({"code": "missing_values", "message": f"{loc['n_dropped']} {series} values of "
                             f"{key} are missing or not finite and were left out", "descriptor": key,
                             "series": series, "n_dropped": loc["n_dropped"], "n": loc["n"]})
        if loc["n"] < MIN_BOOTSTRAP_N:
            warnings.append({"code": "few_samples_for_bootstrap", "message": f"{loc['n']} {series} values of "
                             f"{key}: a bootstrap interval from fewer than {MIN_BOOTSTRAP_N} is a rough guide",
                             "descriptor": key, "series": series, "n": loc["n"], "minimum": MIN_BOOTSTRAP_N})
        return loc

    out = {
        "method": "bootstrap, percentile intervals for means and quartiles",
        "resampled": {"descriptors_3d": "twins",
                      "projections": "measured particles and model projections, independently"},
        "level": float(level), "resamples": int(resamples), "seed": int(seed),
        "spawn_key": [BOOTSTRAP_STREAM, "crc32(group/descriptor/series)"], "ks_interval": ks_interval,
        "n_twins": int(max((np.size(v) for v in packing_3d.values()), default=0)),
        "n_measured": None,
        "descriptors_3d": {}, "projections": {}, "warnings": warnings,
    }
    for key, values in packing_3d.items():
        out["descriptors_3d"][key] = {"unit": units.get(key, ""),
                                      **location(key, "packing model", values, "descriptors_3d")}
    models = {"hull model": hull_2d, "packing model": packing_2d}
    if measured_2d is None:
        warnings.append({"code": "no_measured_particles", "message": "no measured particles were given: "
                         "no KS distance of the projections to measured", "n_measured": 0})
    for key in packing_2d:
        entry = {"unit": units.get(key, ""), "series": {}, "ks": {}}
        if measured_2d is not None and key in measured_2d:
            entry["series"]["measured"] = location(key, "measured", measured_2d[key], "projections")
            out["n_measured"] = max(out["n_measured"] or 0, entry["series"]["measured"]["n"])
        for name, data in models.items():
            if data is None or key not in data:
                continue
            entry["series"][name] = location(key, name, data[key], "projections")
            if "measured" in entry["series"]:
                ks = bootstrap_ks(measured_2d[key], data[key], resamples=resamples, level=level,
                                  seed=_stream(seed, f"ks/{key}/{name}"), interval=ks_interval)
                ks["critical_value"] = ks_critical_value(ks["n_a"], ks["n_b"], level)
                ks["n_measured"], ks["n_model"] = ks.pop("n_a"), ks.pop("n_b")
                entry["ks"][name] = ks
        out["projections"][key] = entry
    return out
