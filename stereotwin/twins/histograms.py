"""Histograms of twin sets as JSON-ready data and PNG figures.

* :func:`comparison_histograms`: the paper's results figure (``fig:results``):
  circumference, ``d_min``, ``d_max``, elongation and area of projected
  outlines for the measured particles, the hull model and the packing model,
  on common bin edges per descriptor.
  Each model series carries its two-sample KS distance to the measured one
  and the p-value (``"ks"``), with a bootstrap interval when a summary of
  :func:`stereotwin.twins.uncertainty.twinset_summary` is given.
* :func:`histograms_3d`: the paper's last figure (``fig:3D_descriptor_prediction``):
  V, A, S and sphericity of the twins (with the summary: mean and quartiles with
  bootstrap intervals, ``"location"``).

Every histogram is ``{"label", "unit", "edges": [...], "series": {name: counts}}``
with the counts of each series on the same edges (numpy's ``histogram``:
half-open bins, the last one closed). Figures are drawn with matplotlib's Agg
backend (no display needed); their legends show n, KS [interval] and p per
series, or the mean [interval].
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

#: Projected-outline descriptors of §3 (``eq:minDiameter``..``eq:elongation``, circumference).
PROJECTION_KEYS = {
    "circumference_nm": ("circumference", "nm"),
    "d_min_nm": ("minimum diameter", "nm"),
    "d_max_nm": ("maximum diameter", "nm"),
    "elongation": ("elongation", ""),
    "area_nm2": ("area", "nm^2"),
}

#: 3D descriptors of §3.
KEYS_3D = {
    "volume_nm3": ("volume V", "nm^3"),
    "surface_area_nm2": ("surface area A", "nm^2"),
    "specific_surface_per_nm": ("specific surface S = A/V", "1/nm"),
    "sphericity": ("sphericity", ""),
}


def _finite(values) -> np.ndarray:
    a = np.asarray([np.nan if v is None else v for v in values], dtype=float).reshape(-1)
    return a[np.isfinite(a)]


def histogram(series: dict, *, bins: int = 20, label: str = "", unit: str = "") -> dict:
    """Histograms of several series on common edges spanning all of them."""
    data = {k: _finite(v) for k, v in series.items() if v is not None}
    pooled = np.concatenate([v for v in data.values() if v.size] or [np.zeros(0)])
    if pooled.size == 0:
        edges = np.linspace(0.0, 1.0, bins + 1)
    else:
        lo, hi = float(pooled.min()), float(pooled.max())
        if hi <= lo:
            lo, hi = lo - 0.5 * (abs(lo) or 1.0), hi + 0.5 * (abs(hi) or 1.0)
        edges = np.linspace(lo, hi, bins + 1)
    return {
        "label": label,
        "unit": unit,
        "edges": edges.tolist(),
        "series": {k: np.histogram(v, bins=edges)[0].astype(int).tolist() for k, v in data.items()},
        "n": {k: int(v.size) for k, v in data.items()},
        "mean": {k: (float(v.mean()) if v.size else None) for k, v in data.items()},
    }


def comparison_histograms(*, packing: dict, hull: dict | None = None,
                          measured: dict | None = None, bins: int = 20,
                          summary: dict | None = None) -> dict:
    """Measured vs hull model vs packing model for the five outline descriptors.

    Parameters
    ----------
    packing, hull, measured : dict of str to (n,) array
        Descriptor keys (:data:`PROJECTION_KEYS`) to values (nm, nm^2, unitless).
    bins : int
        Bins per histogram (common edges over the series).
    summary : dict, optional
        :func:`~stereotwin.twins.uncertainty.twinset_summary` of the same values; its KS
        entries (with bootstrap intervals) are used instead of recomputing the distances.

    Returns
    -------
    dict
        ``{key: histogram}`` (:func:`histogram`) plus, where measured values exist,
        ``"ks": {"hull model" | "packing model": {"statistic", "p_value", ...}}``
        (two-sample KS to measured, ``scipy.stats.ks_2samp``).
    """
    from stereotwin.twins.uncertainty import ks_distance

    out = {}
    for key, (label, unit) in PROJECTION_KEYS.items():
        series = {}
        if measured is not None and key in measured:
            series["measured"] = measured[key]
        if hull is not None and key in hull:
            series["hull model"] = hull[key]
        series["packing model"] = packing[key]
        h = histogram(series, bins=bins, label=label, unit=unit)
        if "measured" in series:
            given = ((summary or {}).get("projections", {}).get(key) or {}).get("ks", {})
            ks = {}
            for name in ("hull model", "packing model"):
                if name not in series:
                    continue
                if name in given:
                    ks[name] = dict(given[name])
                else:
                    d, p = ks_distance(series["measured"], series[name])
                    ks[name] = {"statistic": None if np.isnan(d) else d,
                                "p_value": None if np.isnan(p) else p,
                                "n_measured": h["n"]["measured"], "n_model": h["n"][name]}
            h["ks"] = ks
        out[key] = h
    return out


def histograms_3d(packing: dict, *, bins: int = 20, summary: dict | None = None) -> dict:
    """Histograms of V, A, S and sphericity of the packing model's twins.

    With ``summary`` (:func:`~stereotwin.twins.uncertainty.twinset_summary`) each
    histogram also carries ``"location": {"packing model": {"mean", "q25", "q50",
    "q75"}}``, each ``{"value", "ci": [lo, hi]}`` in the descriptor's unit.
    """
    out = {}
    for key, (label, unit) in KEYS_3D.items():
        h = histogram({"packing model": packing[key]}, bins=bins, label=label, unit=unit)
        loc = ((summary or {}).get("descriptors_3d") or {}).get(key)
        if loc:
            h["location"] = {"packing model": {k: loc[k] for k in ("mean", "q25", "q50", "q75") if k in loc}}
        out[key] = h
    return out


def _num(v) -> str:
    return "-" if v is None else f"{v:.3g}"


def _legend_label(h: dict, name: str) -> str:
    """Series name, n, and KS [CI] with p (2D) or mean [CI] (3D) when the dict has them."""
    label = f"{name} (n={h.get('n', {}).get(name, '?')})"
    ks = h.get("ks", {}).get(name)
    if ks and ks.get("statistic") is not None:
        ci = ks.get("ci") or [None, None]
        interval = f" [{_num(ci[0])}, {_num(ci[1])}]" if ci[0] is not None else ""
        label += f"\nKS {ks['statistic']:.3f}{interval}, p={_num(ks.get('p_value'))}"
    mean = h.get("location", {}).get(name, {}).get("mean")
    if mean and mean.get("value") is not None:
        ci = mean.get("ci") or [None, None]
        label += f"\nmean {_num(mean['value'])} [{_num(ci[0])}, {_num(ci[1])}]"
    return label


def plot_histograms(hists: dict, path, *, title: str = "") -> Path:
    """Density bar charts of :func:`histogram` dicts side by side, written as PNG.

    Each panel has its own legend: series, n, and (where the dicts carry them) the KS
    distance to measured with its interval and p-value, or the mean with its interval
    (confidence level in the title when a summary gave intervals).
    """
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    keys = list(hists)
    fig, axes = plt.subplots(1, len(keys), figsize=(3.3 * len(keys), 3.4), squeeze=False)
    colours = {"measured": "tab:blue", "hull model": "tab:orange", "packing model": "tab:green"}
    for ax, key in zip(axes[0], keys):
        h = hists[key]
        edges = np.asarray(h["edges"])
        width = np.diff(edges)
        for name, counts in h["series"].items():
            c = np.asarray(counts, float)
            total = c.sum()
            dens = c / (total * width) if total > 0 else c
            ax.bar(edges[:-1], dens, width=width, align="edge", alpha=0.45,
                   label=_legend_label(h, name), color=colours.get(name))
        unit = f" [{h['unit']}]" if h.get("unit") else ""
        ax.set_xlabel(h.get("label", key) + unit)
        ax.set_yticks([])
        ax.legend(fontsize=6.5, loc="upper center", bbox_to_anchor=(0.5, -0.3), frameon=False)
    axes[0][0].set_ylabel("density")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path
