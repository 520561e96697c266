"""Figures of the identification step (paper §5, Figs. 3–5, 7 and 8).

* :func:`hankel_singular_values_figure` — Hankel singular values with the chosen order (Fig. 4);
* :func:`hankel_weightings_figure` — the same data's Hankel singular values with CVA and PC
  weighting side by side (the paper's Fig. 4 break at order two shows with PC weighting);
* :func:`correlation_histograms_figure` — site-1-vs-others correlation coefficients, data above,
  identified-model simulations below (Figs. 3b, 5b, 8b);
* :func:`traces_figure` — time series of two data instances, two coupled-model and two
  local-model simulations (Figs. 3a, 5a, 8a);
* :func:`c2_slices_figure` — the field along each C2 line at one step, one curve per member,
  centred on the reference FP (Fig. 7);
* :func:`identification_figures` — all of them written as PNGs into a directory.

Matplotlib is used through its object interface (``matplotlib.figure.Figure``, no pyplot and no
global state), so it runs headless; PNGs are rendered by the Agg canvas.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .identification import StochasticModel, correlation_coefficients

if TYPE_CHECKING:  # pragma: no cover
    import xarray as xr
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

__all__ = [
    "hankel_singular_values_figure",
    "hankel_weightings_figure",
    "correlation_histograms_figure",
    "traces_figure",
    "c2_slices_figure",
    "save_figure",
    "identification_figures",
]


def _figure(width: float, height: float) -> Figure:
    from matplotlib.figure import Figure

    return Figure(figsize=(width, height), layout="constrained")


def _site_colors(n: int) -> list[Any]:
    from matplotlib import colormaps

    cmap = colormaps["viridis"]
    return [cmap(v) for v in np.linspace(0.0, 0.92, max(n, 1))]


def hankel_singular_values_figure(
    singular_values: np.ndarray | Sequence[float],
    order: int,
    *,
    title: str | None = None,
    ax: Axes | None = None,
) -> Figure:
    """Bar chart of the Hankel singular values; the first ``order`` bars white (paper Fig. 4).

    A logarithmic axis is used when the values span more than two decades (PC/UPC weightings);
    CVA values are canonical correlations in [0, 1] and stay linear.
    """
    s = np.asarray(singular_values, dtype=float).ravel()
    s = s[np.isfinite(s)]
    if ax is None:
        fig = _figure(6.0, 3.2)
        ax = fig.add_subplot()
    else:
        fig = ax.figure
    k = np.arange(1, s.size + 1)
    colors = ["white" if i <= order else "0.55" for i in k]
    ax.bar(k, s, color=colors, edgecolor="black", linewidth=0.7, width=0.8)
    positive = s[s > 0]
    if positive.size and positive.max() / positive.min() > 100.0:
        ax.set_yscale("log")
    ax.set_xlabel("index")
    ax.set_ylabel("singular value")
    ax.set_xlim(0.3, s.size + 0.7)
    ax.set_title(title or f"Hankel singular values (order {order} in white)")
    return fig


def hankel_weightings_figure(
    singular_values: Mapping[str, np.ndarray | Sequence[float]],
    order: int,
    *,
    used: str | None = None,
    title: str | None = None,
) -> Figure:
    """Hankel singular values of one dataset under several weightings, one panel each (Fig. 4).

    ``singular_values`` maps a weighting name (``"cva"``, ``"pc"``, ``"upc"``) to its values;
    the first ``order`` bars are white in every panel and the panel of the weighting the model
    uses (``used``) says so. CVA values are canonical correlations (in [0, 1]); PC values are
    those of the weighted block-Hankel covariance, on a log axis when they span decades, where a
    dominant oscillator shows as a break after two values.
    """
    names = list(singular_values)
    fig = _figure(4.2 * max(len(names), 1), 3.4)
    axes = np.atleast_1d(fig.subplots(1, max(len(names), 1)))
    for ax, name in zip(axes, names):
        tag = " (the model's)" if used is not None and name == used else ""
        hankel_singular_values_figure(singular_values[name], order, ax=ax,
                                      title=f"{name.upper()} weighting{tag}")
    if title:
        fig.suptitle(title)
    return fig


def correlation_histograms_figure(
    data: Any,
    simulated: Any,
    *,
    reference_site: int = 0,
    bins: int = 20,
    title: str | None = None,
) -> Figure:
    """Histograms of per-instance correlation coefficients of one site with the others (Fig. 3b).

    Top: the data instances; bottom: simulations of the identified model. One step histogram per
    site pair, ρ(site ``reference_site``, site j).
    """
    rd = correlation_coefficients(data)
    rm = correlation_coefficients(simulated)
    n = rd.shape[1]
    others = [j for j in range(n) if j != reference_site]
    colors = _site_colors(len(others))
    edges = np.linspace(-1.0, 1.0, int(bins) + 1)
    fig = _figure(6.0, 5.0)
    axes = fig.subplots(2, 1, sharex=True)
    for ax, r, label in ((axes[0], rd, "data"), (axes[1], rm, "identified model")):
        for c, j in zip(colors, others):
            ax.hist(r[:, reference_site, j], bins=edges, histtype="step", color=c, linewidth=1.4,
                    label=f"site {reference_site + 1}–{j + 1}")
        ax.set_ylabel("instances")
        ax.set_title(f"{label} ({r.shape[0]} instances)", fontsize="medium")
    axes[1].set_xlabel("correlation coefficient")
    axes[0].legend(fontsize="x-small", ncols=2, loc="upper left")
    fig.suptitle(title or f"correlation of site {reference_site + 1} with the others")
    return fig


def traces_figure(
    data: Any,
    coupled: Any,
    local: Any | None = None,
    *,
    instances: Sequence[int] = (0, 1),
    dt: float = 1.0,
    time_label: str = "step",
    length_units: str = "",
    title: str | None = None,
) -> Figure:
    """Time series of all sites: data instances, coupled-model and local-model simulations (Fig. 3a).

    Columns: data, simulations of the coupled identified model, simulations of the local
    (per-site) models; rows: the instances chosen (each simulation array supplies its own first
    ``len(instances)`` realizations).
    """
    cols = [("data", np.asarray(data, dtype=float), list(instances))]
    cols.append(("coupled identification", np.asarray(coupled, dtype=float), list(range(len(instances)))))
    if local is not None:
        cols.append(("local identification", np.asarray(local, dtype=float), list(range(len(instances)))))
    rows = len(instances)
    fig = _figure(3.6 * len(cols), 2.3 * rows + 0.6)
    axes = np.atleast_2d(fig.subplots(rows, len(cols), sharex=True, sharey=True, squeeze=False))
    n = cols[0][1].shape[2]
    colors = _site_colors(n)
    for c, (label, y, which) in enumerate(cols):
        for r, i in enumerate(which):
            ax = axes[r, c]
            if i >= y.shape[0]:
                ax.set_visible(False)
                continue
            t = np.arange(y.shape[1]) * float(dt)
            for j in range(n):
                ax.plot(t, y[i, :, j], color=colors[j], linewidth=0.9, label=f"site {j + 1}")
            if r == 0:
                ax.set_title(label, fontsize="medium")
            if c == 0:
                ax.set_ylabel(f"p̃ {f'[{length_units}]' if length_units else ''}".strip())
            if r == rows - 1:
                ax.set_xlabel(time_label)
    axes[0, 0].legend(fontsize="x-small", ncols=2, loc="upper left")
    if title:
        fig.suptitle(title)
    return fig


def c2_slices_figure(
    slices: xr.DataArray,
    *,
    scalar_label: str | None = None,
    length_units: str = "",
    title: str | None = None,
) -> Figure:
    """The field along each C2 line at one step, one curve per member (paper Fig. 7).

    ``slices`` has dims (member, site, s) as returned by
    :func:`recorders.projector.slices_along_c2`: s is the distance along C2 from the reference
    FP, so each panel's origin is the reference front. The level Φ (attr ``level``) and, when a
    ``G`` coordinate is present, the reference slope Φ + G s are drawn dashed.
    """
    da = slices.transpose("member", "site", "s")
    s = np.asarray(da["s"].values, dtype=float)
    vals = np.asarray(da.values, dtype=float)
    M, N, _ = vals.shape
    level = da.attrs.get("level")
    G = np.asarray(da["G"].values, dtype=float) if "G" in da.coords else None
    ncols = min(N, 4)
    nrows = int(np.ceil(N / ncols))
    fig = _figure(2.6 * ncols, 2.2 * nrows + 0.6)
    axes = np.atleast_1d(fig.subplots(nrows, ncols, sharex=True, sharey=True, squeeze=False)).ravel()
    for j in range(N):
        ax = axes[j]
        for i in range(M):
            ax.plot(s, vals[i, j], color="0.25", linewidth=0.6, alpha=0.7)
        if level is not None:
            ax.axhline(float(level), color="tab:red", linewidth=0.8, linestyle=":")
            if G is not None and np.isfinite(G[j]):
                ax.plot(s, float(level) + G[j] * s, color="tab:red", linewidth=0.9, linestyle="--")
        ax.axvline(0.0, color="tab:blue", linewidth=0.8, linestyle=":")
        ax.set_title(f"site {j + 1}", fontsize="medium")
        if j % ncols == 0:
            ax.set_ylabel(scalar_label or str(da.attrs.get("scalar_name", "φ")))
        if j >= N - ncols:
            ax.set_xlabel(f"distance along C2{f' [{length_units}]' if length_units else ''}")
    for ax in axes[N:]:
        ax.set_visible(False)
    step = da.attrs.get("step")
    fig.suptitle(title or f"slices along C2{f' at step {step}' if step is not None else ''} ({M} members)")
    return fig


def save_figure(fig: Figure, path: str | os.PathLike[str], *, dpi: int = 120) -> Path:
    """Write a figure as PNG (Agg) and return the path."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    FigureCanvasAgg(fig)
    fig.savefig(p, dpi=dpi)
    return p


def identification_figures(
    out_dir: str | os.PathLike[str],
    *,
    data: Any,
    model: StochasticModel,
    rng: np.random.Generator,
    local_model: StochasticModel | None = None,
    slices: xr.DataArray | None = None,
    n_simulations: int = 50,
    dt: float = 1.0,
    time_label: str = "step",
    length_units: str = "",
    scalar_label: str | None = None,
    prefix: str = "",
    title: str | None = None,
    hsv_weightings: Mapping[str, np.ndarray] | None = None,
) -> dict[str, Path]:
    """Write the identification figures of one dataset as PNGs into ``out_dir``.

    Files: ``{prefix}hankel_singular_values.png`` (Fig. 4), ``{prefix}correlations.png`` (Fig.
    3b, ``n_simulations`` model instances as in the paper's 50), ``{prefix}traces.png`` (Fig. 3a)
    and, when ``slices`` is given, ``{prefix}c2_slices.png`` (Fig. 7); when ``hsv_weightings``
    (weighting → Hankel singular values of the same data) is given,
    ``{prefix}hankel_weightings.png`` (:func:`hankel_weightings_figure`). Simulations draw from
    ``rng`` only.

    Returns
    -------
    dict
        Figure name → path written.
    """
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    y = np.asarray(data.values if hasattr(data, "dims") else data, dtype=float)
    if hasattr(data, "dims") and tuple(data.dims) != ("member", "time", "site"):
        y = np.asarray(data.transpose("member", "time", "site").values, dtype=float)
    out = Path(out_dir)
    steps = y.shape[1]
    sims = model.simulate(steps, rng=rng, realizations=int(n_simulations))
    written: dict[str, Path] = {}
    lead = f"{title}: " if title else ""
    written["hankel_singular_values"] = save_figure(
        hankel_singular_values_figure(
            model.hankel_singular_values, model.order,
            title=f"{lead}Hankel singular values ({model.weighting}, order {model.order} in white)",
        ),
        out / f"{prefix}hankel_singular_values.png",
    )
    if hsv_weightings:
        written["hankel_weightings"] = save_figure(
            hankel_weightings_figure(
                hsv_weightings, model.order, used=model.weighting,
                title=f"{lead}Hankel singular values by weighting (order {model.order} in white)",
            ),
            out / f"{prefix}hankel_weightings.png",
        )
    written["correlations"] = save_figure(
        correlation_histograms_figure(y, sims, title=f"{lead}correlation of site 1 with the others"),
        out / f"{prefix}correlations.png",
    )
    local_sims = local_model.simulate(steps, rng=rng, realizations=2) if local_model is not None else None
    written["traces"] = save_figure(
        traces_figure(y, sims[:2], local_sims, instances=(0, min(1, y.shape[0] - 1)), dt=dt,
                      time_label=time_label, length_units=length_units,
                      title=f"{lead}FP perturbations" if title else None),
        out / f"{prefix}traces.png",
    )
    if slices is not None:
        written["c2_slices"] = save_figure(
            c2_slices_figure(slices, length_units=length_units, scalar_label=scalar_label,
                             title=f"{lead}slices along C2 at step {slices.attrs.get('step', '?')}" if title else None),
            out / f"{prefix}c2_slices.png",
        )
    return written
