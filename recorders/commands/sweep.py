"""``pursuit-replay sweep``: a recipe's missions in a process pool or on Dask, resumable (§6.2.2).

Runs every mission of one or more recipes (built-in names or TOML files) that has no complete
log yet in the output folder, on local worker processes or on an existing Dask distributed
scheduler, with a progress bar and an ETA on stderr; then analyzes the folder and prints the
table (and writes the Fig. 10/11 figures with ``--plots``). Interrupt it and run the same
command again to finish: complete logs are kept, the others rerun.

The paper's whole study: ``pursuit-replay sweep chained-mass double-gyre kuroshio-front``.
"""

from __future__ import annotations

import argparse
import sys

__all__ = ["HELP", "add_arguments", "run", "default_out"]

HELP = (
    "run recipes' missions in a process pool or on Dask distributed (resumable), then print "
    "the analysis table"
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "recipes", metavar="RECIPE", nargs="+",
        help="built-in recipe name (chained-mass, double-gyre, kuroshio-front, demo) or a TOML "
        "file; several recipes share one output folder and one table",
    )
    parser.add_argument(
        "--out", metavar="DIR", default=None,
        help="output folder for the logs, also the resume state (default: "
        "out/sweep-<recipe>[+<recipe>...])",
    )
    parser.add_argument(
        "--workers", metavar="N", type=int, default=None,
        help="local worker processes (default: the CPUs available)",
    )
    parser.add_argument(
        "--scheduler", metavar="ADDRESS", default=None,
        help="address of a running Dask distributed scheduler (e.g. tcp://host:8786); its "
        "workers need pursuit_replay installed",
    )
    parser.add_argument("--instances", metavar="K", type=int, default=None,
                        help="keep only the first K held-out instances")
    parser.add_argument("--controllers", metavar="a,b", default=None,
                        help="comma-separated controller names to run")
    parser.add_argument("--r-phi", metavar="x,y", dest="r_phi", default=None,
                        help="comma-separated noise levels Rφ/mean(|G|)² (the paper's axis)")
    parser.add_argument("--seed", metavar="S", type=int, default=None,
                        help="replace the recipes' mission seed")
    parser.add_argument("--plots", metavar="DIR", default=None,
                        help="also write the Fig. 10 / Fig. 11 style figures into DIR")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    parser.add_argument("--no-analyze", action="store_true",
                        help="record only; do not analyze the folder at the end")
    from recorders.commands.record import add_batch_argument, add_size_arguments

    add_batch_argument(parser)
    add_size_arguments(parser)


def _recipe_id(source: str, recipe) -> str:  # noqa: ANN001 - a recorders.recipes.Recipe
    """A built-in recipe's name, or a recipe file's stem (not ``recipe.name``, which is the
    dataset's name and is shared by e.g. ``demo`` and ``chained-mass``)."""
    from pathlib import Path

    if recipe.origin.startswith("builtin:"):
        return recipe.origin.split(":", 1)[1]
    return Path(source).stem


def default_out(sources, recipes) -> str:  # noqa: ANN001
    """``out/sweep-<id>[+<id>...]``: one folder per combination of recipes."""
    from pathlib import Path

    return str(Path("out") / ("sweep-" + "+".join(_recipe_id(s, r) for s, r in zip(sources, recipes))))


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from pursuit_replay.errors import RecipeError
    from recorders import recipes as _recipes
    from recorders.campaign import check_mission_count, check_out_dir
    from recorders.sweep import analyze_folder, check_scheduler_address, run_sweep

    # validate everything before anything runs
    if args.scheduler is not None:
        check_scheduler_address(args.scheduler)
    loaded = [_recipes.load_recipe(src) for src in args.recipes]
    controllers = (
        _recipes.parse_name_list(args.controllers, option="--controllers")
        if args.controllers is not None else None
    )
    r_phi = (
        _recipes.parse_float_list(args.r_phi, option="--r-phi") if args.r_phi is not None
        else None
    )
    if args.workers is not None and args.workers < 1:
        raise RecipeError(f"--workers must be a positive integer, got {args.workers}")
    from recorders.commands.record import check_batch

    batch = check_batch(args.batch)
    n_missions = 0
    for recipe in loaded:
        n_missions += _recipes.mission_count(_recipes.apply_overrides(
            recipe, instances=args.instances, controllers=controllers, r_phi=r_phi,
            seed=args.seed))
    check_mission_count(n_missions, max_missions=args.max_missions, yes=args.yes,
                        what=" + ".join(args.recipes))
    out = Path(args.out) if args.out else Path(default_out(args.recipes, loaded))
    progress = not args.no_progress

    results = []
    for recipe in loaded:
        result = run_sweep(
            recipe, out_dir=out, workers=args.workers, scheduler=args.scheduler,
            progress=progress, instances=args.instances, controllers=controllers, r_phi=r_phi,
            seed=args.seed, analyze=False, max_missions=None, batch_size=batch,
        )
        print(result.summary(), file=sys.stderr)
        results.append(result)
    failed = any(r.failures for r in results)
    if not args.no_analyze:
        from pursuit_replay.errors import LogError

        workers = 1 if args.scheduler else (results[0].workers or 1)
        try:
            analysis, table = analyze_folder(out.resolve(), workers=workers, progress=progress)
        except LogError as exc:
            if not failed:
                raise
            # every mission failed before it had a log: the failures above say why
            print(f"pursuit-replay sweep: nothing to analyze: {exc}", file=sys.stderr)
            return 1
        print(table)
        if args.plots:
            from pursuit_replay.figures import write_figures

            for p in write_figures(analysis, args.plots):
                print(f"wrote {p}", file=sys.stderr)
    return 1 if failed else 0
