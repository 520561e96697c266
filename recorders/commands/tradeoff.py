"""``pursuit-replay tradeoff``: a deployment trade-off study, recorded like a sweep (§7).

``pursuit-replay tradeoff RECIPE [--axis NAME=v1,v2,…]… --out DIR [--instances K]
[--controllers a,b] [--r-phi x,y] [--workers N] [--scheduler ADDRESS]`` validates the study —
every point of the grid of axes (``n_sites``, ``link_quality``, ``burst_length``,
``r_phi_multipliers``, ``r_q``; :mod:`recorders.tradeoff`) — before anything runs, builds each
point's scenarios (cached) and checks that the front holds each point's N sites, then records
every mission without a complete log on the sweep machinery (:mod:`recorders.sweep`: a local
process pool or Dask distributed). Run the same command again to resume. At the end it prints
the analysis by axis (:mod:`pursuit_replay.tradeoff`) and, with ``--plots``, its figures.
"""

from __future__ import annotations

import argparse
import sys

__all__ = ["HELP", "add_arguments", "run"]

HELP = (
    "record a deployment trade-off study (axes: n_sites, link_quality, burst_length, "
    "r_phi_multipliers, r_q) on a process pool or Dask, resumable, then analyze it by axis"
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("recipe", metavar="RECIPE",
                        help="a built-in study (tradeoff-chained-mass, tradeoff-kuroshio-front) "
                        "or a recipe TOML with a [tradeoff] table")
    parser.add_argument("--axis", metavar="NAME=v1,v2", action="append", default=[],
                        help="an axis and its values (repeatable; replaces the recipe's): "
                        "n_sites=4,6,8  link_quality=0,0.5,1  burst_length=1,4  "
                        "r_phi_multipliers=1,4x0.1+4x4  r_q=0.001,0.01")
    parser.add_argument("--out", metavar="DIR", required=True,
                        help="folder for the logs, also the resume state")
    parser.add_argument("--instances", metavar="K", type=int, default=None,
                        help="keep only the first K held-out instances")
    parser.add_argument("--controllers", metavar="a,b", default=None,
                        help="comma-separated controllers to run")
    parser.add_argument("--r-phi", metavar="x,y", dest="r_phi", default=None,
                        help="comma-separated base noise levels Rφ/mean(|G|)²")
    parser.add_argument("--seed", metavar="S", type=int, default=None,
                        help="replace the recipe's mission seed")
    parser.add_argument("--workers", metavar="N", type=int, default=None,
                        help="local worker processes (default: the CPUs available)")
    parser.add_argument("--scheduler", metavar="ADDRESS", default=None,
                        help="address of a running Dask distributed scheduler")
    parser.add_argument("--target", metavar="E", type=float, default=None,
                        help="normalised error a deployment must reach (for 'vehicles needed')")
    parser.add_argument("--plots", metavar="DIR", default=None,
                        help="write the study's figures (PNG) into DIR")
    parser.add_argument("--dry-run", action="store_true",
                        help="validate and print the grid; record nothing")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    parser.add_argument("--no-analyze", action="store_true", help="record only")


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from pursuit_replay.errors import RecipeError
    from recorders import recipes as _recipes
    from recorders.tradeoff import load_study, parse_axis_option, run_study

    axes = [parse_axis_option(a) for a in args.axis]
    if args.workers is not None and args.workers < 1:
        raise RecipeError(f"--workers must be a positive integer, got {args.workers}")
    if args.target is not None and not (args.target > 0):
        raise RecipeError(f"--target must be a normalised error > 0, got {args.target}")
    if args.scheduler is not None:
        from recorders.sweep import check_scheduler_address

        args.scheduler = check_scheduler_address(args.scheduler)
    study = load_study(
        args.recipe, axes=axes, instances=args.instances,
        controllers=(_recipes.parse_name_list(args.controllers, option="--controllers")
                     if args.controllers is not None else None),
        r_phi=(_recipes.parse_float_list(args.r_phi, option="--r-phi")
               if args.r_phi is not None else None),
        seed=args.seed,
    )
    print(f"pursuit-replay tradeoff: {study.describe()}", file=sys.stderr)
    if args.dry_run:
        for p in study.points:
            print(f"  {p.id}: N = {p.recipe.n_sites}, order {p.recipe.identification.order}, "
                  f"fleet {p.fleet}" + (f", cost {p.fleet_cost:g}" if p.fleet_cost is not None
                                         else ""), file=sys.stderr)
        return 0
    progress = not args.no_progress
    result = run_study(study, out_dir=Path(args.out), workers=args.workers,
                       scheduler=args.scheduler, progress=progress)
    print(result.summary(), file=sys.stderr)
    failed = bool(result.failures)
    if not args.no_analyze:
        from pursuit_replay.errors import LogError
        from pursuit_replay.tradeoff import analyze_study

        try:
            report = analyze_study(result.out_dir, workers=max(1, result.workers or 1),
                                   target=args.target)
        except LogError as exc:
            if not failed:
                raise
            print(f"pursuit-replay tradeoff: nothing to analyze: {exc}", file=sys.stderr)
            return 1
        print(report.to_text())
        if args.plots:
            for p in report.write_figures(Path(args.plots)):
                print(f"wrote {p}", file=sys.stderr)
    return 1 if failed else 0
