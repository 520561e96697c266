"""Figures in the style of the paper's Fig. 10 and Fig. 11 (§6.2.2), from an :class:`Analysis`.

* :func:`fig10` — left: the normalised RMS estimation error of Lower Bound (and Exact where
  present) against Rφ/mean(|G|)² for each dataset, log x axis; right: one panel per dataset with
  each controller's error minus Lower Bound's.
* :func:`fig11` — for one site and one held-out instance at the noise level nearest a chosen
  Rφ/mean(|G|)² (default 0.82, the paper's), the true p̃ and every controller's estimate p̃ˆ over
  time, one panel per dataset. The time series are read from the logs the analysis points at.

Matplotlib is driven through :class:`matplotlib.figure.Figure` and the Agg canvas only (no
pyplot, no global state, no display needed).

References
----------
B. Reed and F. Hover, "Oceanographic pursuit: Networked control of multiple vehicles tracking
dynamic ocean features", Methods in Oceanography 10 (2014) 21–43, Figs. 10 and 11.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from .errors import PursuitError

if TYPE_CHECKING:
    from .analysis import Analysis, Reader

__all__ = ["CONTROLLER_COLORS", "fig10", "fig10_figure", "fig11", "write_figures", "nearest_r_phi"]

#: One colour per controller, the same in every figure.
CONTROLLER_COLORS: dict[str, str] = {
    "non-reacting": "#7f7f7f",
    "loners": "#1f77b4",
    "naive": "#ff7f0e",
    "all-or-none": "#2ca02c",
    "mixed-loss": "#9467bd",
    "lower-bound": "#d62728",
    "exact": "#8c564b",
}
_DATASET_COLORS = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#17becf")
_XLABEL = r"$R_\phi\,/\,\mathrm{mean}(|G|)^2$"


def _color(controller: str, k: int) -> str:
    if controller in CONTROLLER_COLORS:
        return CONTROLLER_COLORS[controller]
    extra = ("#e377c2", "#bcbd22", "#17becf", "#aec7e8", "#ffbb78", "#98df8a")
    return extra[k % len(extra)]


def _new_figure(width: float, height: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _save(fig, path: str | os.PathLike, dpi: int) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    return path


def fig10(analysis: Analysis, path: str | os.PathLike, *, baseline: str = "lower-bound",
          dpi: int = 120) -> Path:
    """Write the Fig. 10 style summary (:func:`fig10_figure`) to ``path``."""
    return _save(fig10_figure(analysis, baseline=baseline), path, dpi)


def fig10_figure(analysis: Analysis, *, baseline: str = "lower-bound"):
    """The Fig. 10 style summary as a matplotlib ``Figure``.

    Parameters
    ----------
    analysis : Analysis
    baseline : str, keyword-only
        Controller plotted on the left and subtracted on the right (the paper's Lower Bound).

    Returns
    -------
    matplotlib.figure.Figure

    Notes
    -----
    Left: ``ε̄(d, baseline, r)`` with its 95 % interval (``ci95``) against r = Rφ/mean(|G|)² on a
    log axis, one colour per dataset; ``exact`` dashed in the same colour where present.
    Right, one panel per dataset: ``ε̄(d, c, r) − ε̄(d, baseline, r)`` for every other controller
    c (zero line dotted). The legends sit outside the axes (the datasets' below the left panel,
    the controllers' below the figure), so no legend covers a curve. A controller whose errors
    equal another's in a panel (Non-reacting and Loners on the chained mass: the same local
    filter, a linear measurement and common random numbers) is drawn dashed with hollow, larger
    markers around the other's, and the panel's title says so.
    """
    s = analysis.summary
    datasets = [str(d) for d in s["dataset"].values]
    ctrls = [str(c) for c in s["controller"].values]
    r = np.asarray(s["r_phi"].values, float)
    err = s["normalized_rms_error"]
    ci = s["ci95"]
    n_panels = 1 + len(datasets)
    fig = _new_figure(3.6 * n_panels, 3.6)
    axes = fig.subplots(1, n_panels, squeeze=False)[0]
    ax = axes[0]
    plotted = False
    for k, d in enumerate(datasets):
        color = _DATASET_COLORS[k % len(_DATASET_COLORS)]
        for ctrl, style, label in ((baseline, "-o", d), ("exact", "--s", f"{d} (exact)")):
            if ctrl not in ctrls:
                continue
            y = err.sel(dataset=d, controller=ctrl).values
            e = ci.sel(dataset=d, controller=ctrl).values
            ok = np.isfinite(y) & (r > 0)
            if not ok.any():
                continue
            ax.errorbar(r[ok], y[ok], yerr=np.where(np.isfinite(e[ok]), e[ok], 0.0), fmt=style,
                        color=color, ms=3.5, lw=1.4, capsize=2, label=label)
            plotted = True
    ax.set_xscale("log")
    ax.set_xlabel(_XLABEL)
    ax.set_ylabel(r"normalised RMS error of $\hat{\tilde p}$")
    ax.set_title(f"{baseline}" + (" and exact" if "exact" in ctrls else ""))
    ax.grid(True, which="both", alpha=0.25)
    if plotted:  # below the axes: never over a curve
        ax.legend(fontsize=7, frameon=False, loc="upper center", bbox_to_anchor=(0.5, -0.3),
                  ncols=2)
    else:
        ax.text(0.5, 0.5, f"no {baseline} missions", ha="center", va="center", transform=ax.transAxes)
    for k, d in enumerate(datasets):
        ax = axes[1 + k]
        ax.set_xscale("log")
        ax.set_title(f"{d}: controller − {baseline}", fontsize=10)
        ax.set_xlabel(_XLABEL)
        ax.grid(True, which="both", alpha=0.25)
        ax.axhline(0.0, color="k", lw=0.8, ls=":")
        if baseline not in ctrls or not np.isfinite(err.sel(dataset=d, controller=baseline).values).any():
            ax.text(0.5, 0.5, f"no {baseline} missions", ha="center", va="center", transform=ax.transAxes)
            continue
        base = err.sel(dataset=d, controller=baseline).values
        drawn: list[tuple[str, np.ndarray]] = []  # (controller, its curve with NaN off it)
        same: list[str] = []
        for j, c in enumerate(ctrls):
            if c == baseline:
                continue
            y = err.sel(dataset=d, controller=c).values - base
            ok = np.isfinite(y) & (r > 0)
            if not ok.any():
                continue
            curve = np.where(ok, y, np.nan)
            twin = next((o for o, v in drawn if np.array_equal(v, curve, equal_nan=True)), None)
            if twin is None:
                ax.plot(r[ok], y[ok], "-o", ms=3, lw=1.3, color=_color(c, j), label=c)
            else:  # the same numbers as a curve already drawn: hollow and dashed, so both show
                ax.plot(r[ok], y[ok], "--o", ms=6.5, lw=1.1, mfc="none", mew=1.1,
                        color=_color(c, j), label=c, zorder=1.9)
                same.append(f"{c} = {twin}")
            drawn.append((c, curve))
        if same:  # said in the title: text inside the panel could sit over a curve
            ax.set_title(f"{d}: controller − {baseline}\n({'; '.join(same)}: the same errors)",
                         fontsize=9)
        if k == 0:
            # two lines: on one, the label is taller than the panel and runs into the title
            ax.set_ylabel(f"normalised RMS error\n− {baseline}'s")
    # one key for the controller panels (a controller has one colour in all of them), below the
    # figure: a legend inside a panel sits over some dataset's curves
    keyed: dict[str, object] = {}
    for ax in axes[1:]:
        for line in ax.get_lines():
            if not line.get_label().startswith("_"):
                keyed.setdefault(line.get_label(), line)
    if keyed:
        fig.legend(list(keyed.values()), list(keyed.keys()), loc="outside lower center",
                   ncols=min(len(keyed), 8), fontsize=8, frameon=False)
    fig.suptitle(r"Estimation error: RMS over time of $(\hat{\tilde p} - \tilde p)$, averaged over "
                 "sites and instances,\nnormalised by the identification RMS "
                 "(cf. Reed & Hover 2014, Fig. 10)", fontsize=9)
    return fig


def nearest_r_phi(values: np.ndarray, target: float) -> float:
    """The grid value nearest ``target`` on a log scale (the paper's axis is logarithmic)."""
    v = np.asarray(values, float)
    v = v[np.isfinite(v) & (v > 0)]
    if v.size == 0:
        raise PursuitError("no positive Rφ/mean(|G|)² values to choose from")
    return float(v[np.argmin(np.abs(np.log(v) - math.log(target)))])


def fig11(analysis: Analysis, path: str | os.PathLike, *, r_phi: float = 0.82, site: int = 0,
          instance: int | None = None, reader: Reader = "fast", dpi: int = 120) -> Path:
    """Write the Fig. 11 style time series: one site's p̃ and every controller's p̃ˆ.

    Parameters
    ----------
    analysis : Analysis
    path : path-like
    r_phi : float, keyword-only
        Target Rφ/mean(|G|)²; each dataset uses its grid value nearest on a log scale.
    site : int, keyword-only
    instance : int, optional, keyword-only
        Held-out instance; default, per dataset, the lowest instance recorded with the most
        controllers at that noise level.
    reader : {"fast", "replay"}, keyword-only
        How to read the logs (see :mod:`pursuit_replay.analysis`).
    dpi : int, keyword-only

    Returns
    -------
    pathlib.Path

    Raises
    ------
    PursuitError
        ``site`` out of range, or ``instance`` given but not recorded.
    """
    from .analysis import read_estimates

    e = analysis.errors
    datasets = [str(d) for d in e["dataset"].values]
    fig = _new_figure(9.0, 2.9 * len(datasets))
    axes = fig.subplots(len(datasets), 1, squeeze=False)[:, 0]
    for ax, d in zip(axes, datasets):
        paths = e["path"].sel(dataset=d)
        have = (paths != "").any("instance")
        r_grid = e["r_phi"].values[have.any("controller").values]
        r_sel = nearest_r_phi(r_grid, r_phi)
        at = paths.sel(r_phi=r_sel)  # (controller, instance)
        counts = (at != "").sum("controller").values
        insts = e["instance"].values
        if instance is None:
            inst = int(insts[int(np.argmax(counts))])
        else:
            if instance not in insts or counts[list(insts).index(instance)] == 0:
                raise PursuitError(f"instance {instance} has no {d} missions at "
                                   f"Rφ/mean(|G|)² = {r_sel:.3g}")
            inst = int(instance)
        truth_drawn = False
        for j, c in enumerate(str(c) for c in e["controller"].values):
            p = str(at.sel(controller=c, instance=inst).values)
            if not p:
                continue
            ts = read_estimates(p, reader=reader)
            n_sites = ts.sizes["site"]
            if not 0 <= site < n_sites:
                raise PursuitError(f"site {site} is out of range: {d} logs have {n_sites} sites")
            t = ts["time"].values
            if not truth_drawn:
                ax.plot(t, ts["p_tilde"].values[:, site], color="k", lw=2.6, zorder=5,
                        label=r"truth $\tilde p$")
                truth_drawn = True
            ax.plot(t, ts["p_tilde_hat"].values[:, site], lw=1.1, color=_color(c, j), label=c)
            units = ts["p_tilde"].attrs.get("units", "")
        ax.set_title(f"{d}: site {site}, instance {inst}, " + r"$R_\phi/\mathrm{mean}(|G|)^2$"
                     + f" = {r_sel:.3g}", fontsize=9)
        ax.set_xlabel("mission time (step × dt)")
        ax.set_ylabel(r"$\tilde p$, $\hat{\tilde p}$" + (f" [{units}]" if truth_drawn and units else ""))
        ax.grid(True, alpha=0.25)
        if truth_drawn:
            ax.legend(fontsize=7, frameon=False, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.suptitle("Estimation performance for one site and realization (cf. Reed & Hover 2014, "
                 "Fig. 11)", fontsize=9)
    return _save(fig, path, dpi)


def write_figures(analysis: Analysis, out_dir: str | os.PathLike, *, r_phi: float = 0.82,
                  site: int = 0, instance: int | None = None, reader: Reader = "fast",
                  dpi: int = 120) -> list[Path]:
    """Write ``fig10.png`` and ``fig11.png`` into ``out_dir`` (created); return their paths."""
    out = Path(out_dir)
    return [
        fig10(analysis, out / "fig10.png", dpi=dpi),
        fig11(analysis, out / "fig11.png", r_phi=r_phi, site=site, instance=instance,
              reader=reader, dpi=dpi),
    ]
