"""``pursuit-replay identify``: projector, constraint report and stochastic identification (§4, §5).

``pursuit-replay identify ENSEMBLE [--order N] [--future F] [--past P] [--weighting W]
[--sites N] [--plots DIR]`` takes a built-in ensemble (``chained-mass``, ``double-gyre``,
``kuroshio-front``, built by :func:`recorders.ensembles.build`) or a NetCDF/Zarr file in the
ensemble form (:func:`recorders.ensembles.load_ensemble`), places N reference frontal points and
projects every member (:func:`recorders.projector.reference_frontal_points`,
:func:`recorders.projector.project`; the chained mass uses its ideal projector, p̃ = positions),
prints the P1–P6 constraint report (:func:`recorders.projector.format_report`), identifies the
coupled innovations model and the local per-site models
(:func:`recorders.identification.identify_stochastic`, :func:`~recorders.identification.identify_local`)
and prints a summary: order, spectral radius, the positive-real check, the eigenvalues of Re and
the Hankel singular values. With ``--plots DIR`` it writes Figs. 3/5/8 (a and b), 4 and 7 as
PNGs (:mod:`recorders.plots`).
"""

from __future__ import annotations

import argparse
import math
import sys
import warnings
from pathlib import Path
from typing import Any

__all__ = ["HELP", "add_arguments", "run", "BUILTIN_ENSEMBLES"]

HELP = "projector + P1–P6 report + stochastic identification of an ensemble (Figs. 3–5, 7, 8)"

BUILTIN_ENSEMBLES = ("chained-mass", "double-gyre", "kuroshio-front")


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {v}")
    return v


def _fraction(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number in (0, 1), got {text!r}") from None
    if not 0.0 < v < 1.0:
        raise argparse.ArgumentTypeError(f"expected a fraction of Nyquist in (0, 1), got {v}")
    return v


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "ensemble", metavar="ENSEMBLE",
        help=f"a built-in ensemble ({', '.join(BUILTIN_ENSEMBLES)}) or a NetCDF/Zarr file",
    )
    parser.add_argument("--order", metavar="N", type=_positive_int, default=None,
                        help="model order (default: twice the number of sites, as in the paper)")
    parser.add_argument("--future", metavar="F", type=_positive_int, default=4,
                        help="future horizon, block rows (default 4; the paper uses 6 for Taiwan)")
    parser.add_argument("--past", metavar="P", type=_positive_int, default=4,
                        help="past horizon, block rows (default 4; the paper uses 3 for Taiwan)")
    parser.add_argument("--weighting", metavar="W", choices=("cva", "pc", "upc"), default="cva",
                        help="SVD weighting: cva, pc or upc (default cva)")
    parser.add_argument("--sites", metavar="N", type=_positive_int, default=8,
                        help="number of reference frontal points (default 8)")
    parser.add_argument("--members", metavar="M", type=_positive_int, default=None,
                        help="members to build (built-in) or to use, the first M (file)")
    parser.add_argument("--steps", metavar="T", type=_positive_int, default=None,
                        help="steps to build (built-in ensembles only)")
    parser.add_argument("--seed", metavar="S", type=int, default=0,
                        help="seed of a built-in ensemble and of the model simulations (default 0)")
    parser.add_argument("--prefilter", metavar="C", type=_fraction, default=None,
                        help="light zero-phase low-pass before identification, cutoff as a "
                        "fraction of Nyquist (the paper filters the double gyre lightly)")
    parser.add_argument("--step", metavar="K", type=int, default=None,
                        help="time step of the Fig. 7 slices along C2 (default: the middle step)")
    parser.add_argument("--save-model", metavar="PATH", default=None,
                        help="write the coupled model as .npz (plain arrays only)")
    parser.add_argument("--plots", metavar="DIR", default=None, help="write the PNG figures here")


def _load(args: argparse.Namespace) -> Any:
    from pursuit_replay.errors import EnsembleError
    from recorders import ensembles

    src = args.ensemble
    if src in BUILTIN_ENSEMBLES:
        return ensembles.build(src, members=args.members, steps=args.steps, seed=args.seed)
    path = Path(src)
    if not path.exists():
        raise EnsembleError(
            f"{src!r} is neither a built-in ensemble ({', '.join(BUILTIN_ENSEMBLES)}) nor an "
            f"existing NetCDF/Zarr file"
        )
    if args.steps is not None:
        raise EnsembleError(f"--steps applies to built-in ensembles only, not to the file {src!r}")
    ds = ensembles.load_ensemble(path)
    if args.members is not None:
        if args.members > ds.sizes["member"]:
            raise EnsembleError(
                f"--members {args.members}: the file {src!r} has only {ds.sizes['member']} members"
            )
        ds = ds.isel(member=slice(0, args.members))
    return ds


def _given_projection(source: Any, n_sites: int) -> tuple[Any, Any, Any, Any] | None:
    """The projection a source supplies itself (the chained mass's ideal projector), or None."""
    from pursuit_replay.errors import ProjectionError
    from recorders.ensembles import given_projection

    projection = given_projection(source)
    if projection is None:
        return None
    n = int(projection.p_tilde.shape[2])
    if n_sites != n:
        raise ProjectionError(
            f"--sites {n_sites}: the chained mass has {n} masses (sites); omit --sites or use {n}"
        )
    return source.field(), projection.references, projection, projection.p_tilde


def _project(ds: Any, n_sites: int) -> tuple[Any, Any, Any, Any]:
    from recorders import projector as proj

    print(f"reference frontal points: {n_sites} sites over {ds.sizes['member']} members",
          file=sys.stderr, flush=True)
    refs = proj.reference_frontal_points(ds, n_sites)
    projection = proj.project(ds, refs, progress=True)
    return ds, refs, projection, projection.for_identification()


def _summary(model: Any, local: Any, data_shape: tuple[int, int, int]) -> str:
    import numpy as np

    M, T, N = data_shape
    lam = model.eigenvalues
    k = int(np.argmax(np.abs(lam)))
    slow = lam[k]
    tau = -1.0 / math.log(abs(slow)) if 0 < abs(slow) < 1 else math.inf
    period = 2 * math.pi / abs(np.angle(slow)) if abs(np.angle(slow)) > 1e-12 else math.inf
    re = np.linalg.eigvalsh(model.Re)
    pr = model.is_positive_real()
    hsv = np.asarray(model.hankel_singular_values)
    n_show = min(hsv.size, max(2 * model.order, 8))
    lines = [
        f"identified model (§4.2): order {model.order}, future/past {model.future}/{model.past}, "
        f"weighting {model.weighting}; data {M} members × {T} steps × {N} sites",
        f"  spectral radius {model.spectral_radius:.4f}: slowest pole |λ| = {abs(slow):.4f}, "
        f"time constant {tau:.1f} steps, period {period:.1f} steps",
        f"  positive real: {'yes' if pr else 'NO'} (A stable, Re ≻ 0, stabilising Riccati solution; "
        f"ρ(A − KC) = {model.predictor_radius:.3f}, finite-past bias ~ρ^(2·past) = "
        f"{model.finite_past_bias:.2g})",
        f"  Re eigenvalues: {' '.join(f'{v:.4g}' for v in re)}",
        f"  Hankel singular values: {' '.join(f'{v:.3g}' for v in hsv[:n_show])}"
        + (" …" if hsv.size > n_show else ""),
        f"  output std per site: {' '.join(f'{v:.3g}' for v in np.sqrt(np.diag(model.L0)))}",
        f"local models: {len(local.blocks)} × order {local.blocks[0].order if local.blocks else '?'}, "
        f"spectral radius {local.spectral_radius:.4f}, positive real: "
        f"{'yes' if local.is_positive_real() else 'NO'}",
    ]
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from pursuit_replay.errors import IdentificationError
    from recorders import identification as ident
    from recorders import projector as proj

    nmax = min(args.future - 1, args.past) * args.sites
    if args.order is not None and args.order > nmax:  # fail before the (slow) projection
        raise IdentificationError(
            f"--order {args.order} is too large for --future {args.future}, --past {args.past} and "
            f"{args.sites} sites: at most min(future-1, past)·sites = {nmax}"
        )
    obj = _load(args)
    given = _given_projection(obj, args.sites)
    field, refs, projection, data = given if given is not None else _project(obj, args.sites)
    report = proj.constraint_report(field, projection)
    print(proj.format_report(report))
    print()

    if int(np.shape(data)[0]) == 0:
        raise IdentificationError(
            f"all {len(projection.members)} members were excluded as outliers (P5, see the report "
            f"above); nothing is left to identify"
        )
    N = int(data.sizes["site"]) if hasattr(data, "sizes") else int(np.shape(data)[2])
    order = args.order if args.order is not None else 2 * N
    opts = dict(future=args.future, past=args.past, weighting=args.weighting, prefilter=args.prefilter)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", ident.IdentificationWarning)
        model = ident.identify_stochastic(data, order, **opts)
        local = ident.identify_local(data, **opts)
    for w in caught:
        print(f"warning: {w.message}", file=sys.stderr)
    shape = tuple(int(v) for v in (data.shape if hasattr(data, "shape") else np.shape(data)))
    print(_summary(model, local, shape))  # type: ignore[arg-type]

    if args.save_model:
        ident.save_model(args.save_model, model)
        print(f"model written to {args.save_model}")
    if args.plots:
        from recorders import plots

        step = args.step if args.step is not None else refs.n_steps // 2
        if not 0 <= step < refs.n_steps:
            from pursuit_replay.errors import ProjectionError

            raise ProjectionError(f"--step {step} is outside the {refs.n_steps} steps of the ensemble")
        kept = [m for m, e in zip(projection.members, projection.excluded) if not e]
        slices = proj.slices_along_c2(field, refs, step, members=kept)
        attrs = getattr(field, "attrs", {})
        written = plots.identification_figures(
            args.plots, data=data, model=model, local_model=local,
            rng=np.random.default_rng(args.seed), slices=slices,
            dt=float(attrs.get("dt", 1.0)),
            time_label=f"time [{attrs['time_units']}]" if attrs.get("time_units") else "step",
            length_units=str(attrs.get("length_units", "")),
            scalar_label=(f"{attrs.get('scalar_name', 'φ')} [{attrs['scalar_units']}]"
                          if attrs.get("scalar_units") else attrs.get("scalar_name")),
            title=str(attrs.get("source", args.ensemble)),
        )
        for name, path in written.items():
            print(f"figure {name}: {path}")
    return 0
