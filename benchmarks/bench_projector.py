"""Benchmark of the projector (Reed & Hover 2014, §4.1, Algorithm 1).

The issue's target: projection of a 25-member ensemble on a 63 × 127 grid over 176 steps and
8 sites in ≤ 30 s on this machine. :func:`bench_projection` times :func:`reference_frontal_points`
and :func:`project` on that size and prints them beside the cost of one contourpy call on the
same search window, so the figure can be read as "windows × contour calls".

By default the ensemble is a synthetic meandering front (analytic, seeded); ``source=
"double_gyre"`` uses :func:`recorders.ensembles.double_gyre` when it is available.

Run: ``python benchmarks/bench_projector.py``.
"""

from __future__ import annotations

import time
from typing import Any, Literal

import numpy as np
import xarray as xr

from recorders.projector import (
    DEFAULT_N_LEVELS,
    DEFAULT_WINDOW_CELLS,
    _contour_lines,
    _grid_of,
    _as_phi,
    project,
    reference_frontal_points,
)

__all__ = ["meander_ensemble", "bench_projection"]


def meander_ensemble(
    *,
    members: int = 25,
    steps: int = 176,
    nx: int = 63,
    ny: int = 127,
    width: float = 0.08,
    amplitude: float = 0.06,
    rng: np.random.Generator,
) -> xr.Dataset:
    """A synthetic ensemble of meandering fronts φ_i = tanh((y − 1 − η_i(x, t))/w) on [0,1]×[0,2].

    η_i(x, t) = Σ_{k=1..3} a_ik sin(2πk x − ω_k t + θ_ik), a_ik ~ amplitude·|N(0,1)|/k,
    ω_k = 0.05 k rad per step, θ_ik uniform: travelling waves along a front, with Φ = 0.
    """
    x = np.linspace(0.0, 1.0, nx)
    y = np.linspace(0.0, 2.0, ny)
    t = np.arange(steps, dtype=float)
    k = np.arange(1, 4)
    a = amplitude * np.abs(rng.standard_normal((members, 3))) / k
    theta = rng.uniform(0, 2 * np.pi, (members, 3))
    omega = 0.05 * k
    phase = (
        2 * np.pi * k[None, None, :] * x[None, :, None] - omega[None, None, :] * t[:, None, None]
    )  # (T, nx, 3)
    eta = np.einsum(
        "mk,tmxk->mtx", a, np.sin(phase[:, None] + theta[None, :, None, :])
    )  # (M, T, nx)
    phi = np.tanh((y[None, None, :, None] - 1.0 - eta[:, :, None, :]) / width)
    return xr.Dataset(
        {"phi": (("member", "time", "y", "x"), phi)},
        coords={"member": np.arange(members), "time": t, "y": y, "x": x},
        attrs={
            "source": "meander (synthetic)",
            "level": 0.0,
            "length_units": "L",
            "dt": 1.0,
            "synthetic": 1,
        },
    )


def bench_projection(
    *,
    source: Literal["synthetic", "double_gyre"] = "synthetic",
    ensemble: xr.Dataset | None = None,
    members: int = 25,
    steps: int = 176,
    n_sites: int = 8,
    seed: int = 0,
    contour_repeats: int = 2000,
) -> dict[str, Any]:
    """Time the projection and print it beside the cost of one contourpy call.

    Parameters
    ----------
    source : {"synthetic", "double_gyre"}
        Which ensemble to build (ignored when ``ensemble`` is given).
    ensemble : xarray.Dataset, optional
        An ensemble to project instead (e.g. a double gyre saved to NetCDF).
    members, steps, n_sites, seed
        Size of the built ensemble and number of FPs.
    contour_repeats : int
        Repetitions of the single contourpy call being timed.

    Returns
    -------
    dict
        ``reference_s``, ``project_s``, ``contour_call_us`` (one call on one search window with
        the default contour family, as the projector makes it), ``contour_factory_us`` and
        ``contour_single_level_us`` (the same through ``contourpy.contour_generator``, for the
        family and for one level), ``windows`` (member × step × site), ``widened_fraction``,
        ``excluded_fraction``.
    """
    if ensemble is not None:
        ens = ensemble
        source = str(ensemble.attrs.get("source", "given"))  # type: ignore[assignment]
    elif source == "double_gyre":
        import importlib

        dg = importlib.import_module("recorders.ensembles.double_gyre")
        ens = dg.double_gyre(members=members, steps=steps, seed=seed)
    elif source == "synthetic":
        ens = meander_ensemble(members=members, steps=steps, rng=np.random.default_rng(seed))
    else:
        raise ValueError(f"source={source!r} must be 'synthetic' or 'double_gyre'")
    t0 = time.perf_counter()
    refs = reference_frontal_points(ens, n_sites)
    t1 = time.perf_counter()
    proj = project(ens, refs)
    t2 = time.perf_counter()

    phi = _as_phi(ens)
    grid = _grid_of(phi)
    f = np.asarray(phi.isel(member=0, time=0).values, dtype=float)
    site = n_sites // 2
    sy, sx = grid.window(refs.p_bar[0, site], DEFAULT_WINDOW_CELLS)
    levels = refs.level + 0.25 * grid.h * refs.G[0, site] * (
        np.arange(DEFAULT_N_LEVELS) - (DEFAULT_N_LEVELS - 1) / 2
    )
    sub = f[sy, sx]
    xs, ys = grid.X[sy, sx], grid.Y[sy, sx]
    import contourpy

    c0 = time.perf_counter()
    for _ in range(contour_repeats):
        _contour_lines(xs, ys, sub, levels)
    c1 = time.perf_counter()
    for _ in range(contour_repeats):
        contourpy.contour_generator(xs, ys, sub, line_type="ChunkCombinedNan").multi_lines(
            list(levels)
        )
    c2 = time.perf_counter()
    for _ in range(contour_repeats):
        contourpy.contour_generator(xs, ys, sub, line_type="ChunkCombinedNan").lines(
            float(levels[len(levels) // 2])
        )
    c3 = time.perf_counter()
    windows = proj.p_tilde.shape[0] * proj.p_tilde.shape[1] * proj.p_tilde.shape[2]
    out = {
        "source": source,
        "grid": f"{grid.ny}x{grid.nx}",
        "members": proj.p_tilde.shape[0],
        "steps": proj.p_tilde.shape[1],
        "sites": proj.p_tilde.shape[2],
        "reference_s": t1 - t0,
        "project_s": t2 - t1,
        "contour_call_us": (c1 - c0) / contour_repeats * 1e6,
        "contour_factory_us": (c2 - c1) / contour_repeats * 1e6,
        "contour_single_level_us": (c3 - c2) / contour_repeats * 1e6,
        "windows": windows,
        "widened_fraction": float(np.mean(proj.widened > 0)),
        "excluded_fraction": proj.excluded_fraction,
    }
    per_window_us = out["project_s"] / windows * 1e6
    print(
        f"projector benchmark ({source}, {out['members']} members x {out['steps']} steps"
        f" x {out['sites']} sites, grid {out['grid']})\n"
        f"  reference_frontal_points : {out['reference_s']:8.3f} s\n"
        f"  project (Algorithm 1)    : {out['project_s']:8.3f} s"
        f"  = {per_window_us:.0f} us per window ({windows} windows)\n"
        f"  one contourpy call       : {out['contour_call_us']:8.1f} us"
        f"  ({sub.shape[0]}x{sub.shape[1]} window, {DEFAULT_N_LEVELS} levels,"
        " generator built directly)\n"
        f"    via contour_generator(): {out['contour_factory_us']:8.1f} us"
        f"  ({DEFAULT_N_LEVELS} levels), {out['contour_single_level_us']:.1f} us (one level)\n"
        f"  windows widened: {100 * out['widened_fraction']:.2f}%"
        f"   members excluded: {100 * out['excluded_fraction']:.1f}%"
    )
    return out


def run(*, quick: bool = False) -> dict[str, Any]:
    """References + Algorithm 1 beside one contourpy call × the windows it needs."""
    import contextlib
    import io

    with contextlib.redirect_stdout(io.StringIO()):
        d = bench_projection(steps=44 if quick else 176)
    total = float(d["reference_s"]) + float(d["project_s"])
    floor = float(d["contour_call_us"]) * float(d["windows"]) * 1e-6
    return {"figures": [{
        "key": "projection_s",
        "label": f"projection: references + Algorithm 1 ({d['members']}×{d['steps']}×"
                 f"{d['sites']}, grid {d['grid']})",
        "value": total, "unit": "s", "baseline_label": "one contourpy call × windows",
        "baseline": floor, "ratio": total / floor if floor else None, "higher_is_better": False,
        "target": "" if quick else "≤ 30 s at 25 × 176 × 8",
        "note": f"references {d['reference_s']:.2f} s, project {d['project_s']:.2f} s; "
                f"{d['source']} ensemble",
    }], **d}


if __name__ == "__main__":  # pragma: no cover
    bench_projection()
