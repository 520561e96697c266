"""``pursuit-replay ensemble``: build a built-in forecast ensemble, or inspect one (paper §5).

``pursuit-replay ensemble NAME -o FILE [--members M --steps T --seed S]`` builds
``chained-mass`` (§5.1), ``double-gyre`` (§5.2) or ``kuroshio-front`` (the SYNTHETIC stand-in
for §5.3) and writes it as NetCDF (``.nc``) or Zarr (``.zarr``).

``pursuit-replay ensemble inspect FILE [--png OUT]`` prints the sizes, attributes and the
ensemble spread over time of any ensemble file (ours or a CF model file), and optionally draws a
panel of snapshots of one member with its level-Φ contour (thick) and the ensemble mean's (thin),
like the paper's Fig. 6, above the spread over time.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

__all__ = ["HELP", "add_arguments", "run"]

HELP = (
    "build a built-in ensemble (chained-mass, double-gyre, kuroshio-front) to .nc/.zarr, "
    "or 'inspect FILE' to summarise and plot one"
)

_NAMES = ("chained-mass", "double-gyre", "kuroshio-front")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "target",
        metavar="NAME|inspect",
        help=f"a built-in source ({', '.join(_NAMES)}) or 'inspect'",
    )
    parser.add_argument("file", nargs="?", metavar="FILE", help="(inspect) ensemble file: .nc or .zarr")
    parser.add_argument("-o", "--output", metavar="FILE", help="(build) output file, .nc or .zarr")
    parser.add_argument("--members", type=int, metavar="M", help="(build) ensemble size")
    parser.add_argument("--steps", type=int, metavar="T", help="(build) output time steps")
    parser.add_argument("--seed", type=int, default=0, metavar="S", help="(build) random seed (default 0)")
    parser.add_argument("--no-cache", action="store_true", help="(build) do not use the on-disk cache (double gyre)")
    parser.add_argument("--png", metavar="OUT", help="(inspect) write a Fig. 6-like panel to this PNG")
    parser.add_argument("--member", type=int, default=0, metavar="I", help="(inspect) member to draw (default 0)")
    parser.add_argument(
        "--every", type=int, metavar="K",
        help="(inspect) steps between the six snapshots (Fig. 6 uses 18 h: 6 steps of 3 h); "
        "default: spread over the whole run",
    )
    parser.add_argument("--variable", metavar="NAME", help="(inspect) variable of a CF file")
    parser.add_argument("--depth", type=float, metavar="METRES", help="(inspect) depth level of a CF file")
    parser.add_argument("--level", type=float, metavar="PHI", help="(inspect) level Φ to contour")


def run(args: argparse.Namespace) -> int:
    from pursuit_replay.errors import EnsembleError

    target = str(args.target).strip().lower()
    if target == "inspect":
        if not args.file:
            raise EnsembleError("inspect needs a FILE: pursuit-replay ensemble inspect FILE [--png OUT]")
        for opt in ("output", "members", "steps"):
            if getattr(args, opt) is not None:
                raise EnsembleError(f"--{opt} applies to building, not to inspect")
        return _inspect(args)
    if target not in _NAMES:
        raise EnsembleError(
            f"unknown ensemble {args.target!r}; use one of {', '.join(_NAMES)} or 'inspect FILE'"
        )
    if args.file:
        raise EnsembleError(f"unexpected argument {args.file!r}; the output goes with -o FILE")
    for opt in ("png", "variable", "depth", "level", "every"):
        if getattr(args, opt) is not None:
            raise EnsembleError(f"--{opt} applies to inspect, not to building")
    if not args.output:
        raise EnsembleError(f"say where to write: pursuit-replay ensemble {target} -o FILE.nc (or .zarr)")
    return _build(args, target)


def _build(args: argparse.Namespace, name: str) -> int:
    from pursuit_replay.errors import EnsembleError
    from recorders import ensembles

    out = Path(args.output)
    if out.suffix not in (".nc", ".zarr"):
        raise EnsembleError(f"{out}: the output must end in .nc (NetCDF) or .zarr (Zarr)")
    for opt in ("members", "steps"):
        v = getattr(args, opt)
        if v is not None and v < 1:
            raise EnsembleError(f"--{opt} {v}: must be at least 1")
    options: dict[str, Any] = {}
    if name == "double-gyre":
        options["cache"] = not args.no_cache
    elif args.no_cache:
        raise EnsembleError(f"--no-cache applies to double-gyre only ({name} is not cached)")
    t0 = time.perf_counter()
    src = ensembles.build(name, members=args.members, steps=args.steps, seed=args.seed, **options)
    ds = src.to_xarray() if isinstance(src, ensembles.ChainedMass) else src
    ensembles.validate_ensemble(ds, min_members=1)
    _write(ds, out)
    el = time.perf_counter() - t0
    s = ds.sizes
    print(
        f"wrote {out}: {name}, {s['member']} members x {s['time']} steps on {s['y']} x {s['x']} "
        f"points ({ds['phi'].nbytes / 2**20:.1f} MiB of phi) in {el:.1f} s"
    )
    return 0


def _write(ds: Any, out: Path) -> None:
    """Write the ensemble to a temporary name beside ``out`` and rename it into place.

    A NetCDF file is encoded in memory first and then written with plain file I/O: a write
    failure (disk full, a file-size limit) is then an ``OSError`` here, never an HDF5 library
    failing inside its own write (which can end the process), and the partial file is removed.
    """
    import contextlib
    import os
    import shutil

    from recorders.ensembles.cache import netcdf_engine

    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.{os.getpid()}.partial")
    if out.suffix == ".zarr":
        try:
            ds.to_zarr(tmp, mode="w-", consolidated=False)
            if out.is_dir() and not out.is_symlink():
                shutil.rmtree(out)
            os.replace(tmp, out)
        finally:
            if tmp.exists():
                shutil.rmtree(tmp, ignore_errors=True)
        return
    engine = netcdf_engine()
    enc: dict[str, Any]
    if engine == "h5netcdf":
        enc = {"compression": "gzip", "compression_opts": 1, "shuffle": True}
    else:
        enc = {"zlib": True, "complevel": 1, "shuffle": True}
    data = ds.to_netcdf(engine=engine, encoding={"phi": enc})
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0), 0o644)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, out)
    except OSError as exc:
        raise OSError(exc.errno, exc.strerror, str(out)) from None
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()


def _inspect(args: argparse.Namespace) -> int:
    import numpy as np

    from pursuit_replay.errors import EnsembleError
    from recorders import ensembles

    path = Path(args.file)
    kw: dict[str, Any] = {}
    if args.variable:
        kw["variable"] = args.variable
    if args.depth is not None:
        kw["depth"] = args.depth
    if args.level is not None:
        kw["level"] = args.level
    ds = ensembles.load_ensemble(path, **kw)
    s = ds.sizes
    a = ds.attrs
    lu, tu, su = a["length_units"], a["time_units"], a["scalar_units"]
    x, y, t = ds.x.values, ds.y.values, ds.time.values
    spread = np.asarray(ds["phi"].std("member").mean(("y", "x")).values, float)
    lo = np.asarray(ds["phi"].min(("member", "y", "x")).values, float)
    hi = np.asarray(ds["phi"].max(("member", "y", "x")).values, float)
    region = ensembles.region_of(ds)
    lines = [
        f"{path}",
        f"  source       {a['source']}{'  (SYNTHETIC)' if int(a['synthetic']) else ''}",
        f"  members      {s['member']}",
        f"  time steps   {s['time']}  (dt = {a['dt']:g} {tu}, t = {t[0]:g} .. {t[-1]:g})",
        f"  grid         {s['y']} x {s['x']}  (y {y[0]:g} .. {y[-1]:g}, x {x[0]:g} .. {x[-1]:g} {lu})",
        f"  scalar       {a['scalar_name']} [{su}], level Φ = {float(a['level']):g}",
        f"  region       {'none' if region is None else ', '.join(f'{v:g}' for v in region)}",
        f"  phi          {ds['phi'].dtype}, {ds['phi'].nbytes / 2**20:.1f} MiB",
        "  spread over time (ensemble std, mean over the grid):",
        f"    {'step':>5} {'time':>9} {'spread':>11} {'min':>10} {'max':>10}",
    ]
    rows = np.unique(np.linspace(0, s["time"] - 1, min(12, s["time"])).round().astype(int))
    for k in rows:
        lines.append(f"    {k:5d} {t[k]:9.4g} {spread[k]:11.4g} {lo[k]:10.4g} {hi[k]:10.4g}")
    if spread[rows[0]] > 0:
        lines.append(f"  spread grew x{spread[-1] / spread[0]:.3g} from the first to the last step")
    print("\n".join(lines))
    if args.png:
        m = int(args.member)
        if not (0 <= m < s["member"]):
            raise EnsembleError(f"--member {m}: the ensemble has members 0..{s['member'] - 1}")
        if args.every is not None and args.every < 1:
            raise EnsembleError(f"--every {args.every}: must be at least 1")
        _panel(ds, m, spread, Path(args.png), every=args.every)
        print(f"wrote {args.png}")
    return 0


def _panel(ds: Any, member: int, spread: Any, out: Path, *, every: int | None = None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from recorders import ensembles

    a = ds.attrs
    level = float(a["level"])
    x, y, t = ds.x.values, ds.y.values, ds.time.values
    n_t = ds.sizes["time"]
    if every:
        k_show = np.arange(0, n_t, int(every))[:6]
    else:
        k_show = np.unique(np.linspace(0, n_t - 1, min(6, n_t)).round().astype(int))
    phi_m = np.asarray(ds["phi"].isel(member=member, time=k_show).values, float)
    mean = np.asarray(ds["phi"].isel(time=k_show).mean("member").values, float)
    vmin, vmax = np.nanpercentile(phi_m, [2, 98])
    if a["source"] == "double-gyre":
        vmax = max(abs(vmin), abs(vmax))
        vmin = -vmax
    ncol = len(k_show)
    aspect = (y[-1] - y[0]) / max(x[-1] - x[0], 1e-12)
    rel = min(max(aspect, 0.5), 2.2)
    fig = plt.figure(figsize=(2.7 * ncol + 1.2, 2.7 * rel + 2.6), layout="constrained")
    gs = fig.add_gridspec(2, ncol, height_ratios=[rel, 0.8])
    top = []
    region = ensembles.region_of(ds)
    mesh = None
    for c, k in enumerate(k_show):
        ax = fig.add_subplot(gs[0, c])
        top.append(ax)
        mesh = ax.pcolormesh(x, y, phi_m[c], cmap="RdBu_r", vmin=vmin, vmax=vmax, shading="auto")
        if np.nanmin(phi_m[c]) < level < np.nanmax(phi_m[c]):
            ax.contour(x, y, phi_m[c], [level], colors="k", linewidths=1.6)
        if np.nanmin(mean[c]) < level < np.nanmax(mean[c]):
            ax.contour(x, y, mean[c], [level], colors="k", linewidths=0.6)
        if region is not None:
            x0, x1, y0, y1 = region
            ax.plot([x0, x1, x1, x0, x0], [y0, y0, y1, y1, y0], "w--", lw=0.8)
        ax.set_aspect("equal")
        ax.set_title(f"step {k}, t = {t[k]:g} {a['time_units']}", fontsize=8)
        ax.tick_params(labelsize=7)
        if c == 0:
            ax.set_ylabel(f"y [{a['length_units']}]", fontsize=8)
        ax.set_xlabel(f"x [{a['length_units']}]", fontsize=8)
    if mesh is not None:
        cb = fig.colorbar(mesh, ax=top, shrink=0.9)
        cb.set_label(f"[{a['scalar_units']}]", fontsize=8)
    ax = fig.add_subplot(gs[1, :])
    ax.semilogy(t, np.maximum(spread, 1e-300))
    ax.set_xlabel(f"time [{a['time_units']}]")
    ax.set_ylabel("ensemble std (grid mean)")
    ax.grid(True, which="both", alpha=0.3)
    fig.suptitle(
        f"{a['source']}: {a['scalar_name']}, member {member}; level Φ = {level:g} "
        "(thick: member, thin: ensemble mean, dashed: region)",
        fontsize=10,
    )
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=90)
    plt.close(fig)
