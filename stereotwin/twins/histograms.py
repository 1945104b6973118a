"""Histograms of twin sets as JSON-ready data and PNG figures.

* :func:`comparison_histograms`: the paper's results figure (``fig:results``):
  circumference, ``d_min``, ``d_max``, elongation and area of projected
  outlines for the measured particles, the hull model and the packing model,
  on common bin edges per descriptor.
* :func:`histograms_3d`: the paper's last figure (``fig:3D_descriptor_prediction``):
  V, A, S and sphericity of the twins.

Every histogram is ``{"label", "unit", "edges": [...], "series": {name: counts}}``
with the counts of each series on the same edges (numpy's ``histogram``:
half-open bins, the last one closed). Figures are drawn with matplotlib's Agg
backend (no display needed).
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
                          measured: dict | None = None, bins: int = 20) -> dict:
    """Measured vs hull model vs packing model for the five outline descriptors.

    Each argument maps descriptor keys (:data:`PROJECTION_KEYS`) to arrays of values.
    """
    out = {}
    for key, (label, unit) in PROJECTION_KEYS.items():
        series = {}
        if measured is not None and key in measured:
            series["measured"] = measured[key]
        if hull is not None and key in hull:
            series["hull model"] = hull[key]
        series["packing model"] = packing[key]
        out[key] = histogram(series, bins=bins, label=label, unit=unit)
    return out


def histograms_3d(packing: dict, *, bins: int = 20) -> dict:
    """Histograms of V, A, S and sphericity of the packing model's twins."""
    return {key: histogram({"packing model": packing[key]}, bins=bins, label=label, unit=unit)
            for key, (label, unit) in KEYS_3D.items()}


def plot_histograms(hists: dict, path, *, title: str = "") -> Path:
    """Bar charts of :func:`histogram` dicts side by side, written as PNG."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    keys = list(hists)
    fig, axes = plt.subplots(1, len(keys), figsize=(3.2 * len(keys), 3.0), squeeze=False)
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
                   label=name, color=colours.get(name))
        unit = f" [{h['unit']}]" if h.get("unit") else ""
        ax.set_xlabel(h.get("label", key) + unit)
        ax.set_yticks([])
    axes[0][0].set_ylabel("density")
    axes[0][0].legend(fontsize=7)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
