"""``pursuit-replay record``: closed-loop missions of a recipe, one MCAP log each (§6.2.2).

``pursuit-replay record chained-mass|double-gyre|kuroshio-front|demo|RECIPE.toml [--out DIR]
[--instances K] [--controllers a,b] [--r-phi x,y] [--seed S] [--batch N]`` validates the recipe
and the overrides before anything runs, builds (or loads from the cache) the scenarios —
ensemble, references, projection, identification (:mod:`recorders.scenarios`) — designs each
controller once per noise level (:func:`recorders.controllers.design_controller`), and flies
every mission on the held-out instances, the missions of one controller together (the batched
engine, :func:`recorders.batch.record_batch`, ``--batch N`` at a time, noise levels in turn),
recording each to
``DIR/{dataset}/{controller}/rphi-{Rφ/mean(|G|)²}/instance-{k}.mcap`` — the bytes
:class:`recorders.recorder.MissionRecorder` writes, whatever N — with the models and gains as
``model.npz``. Missions run one process here (:class:`recorders.campaign.Campaign` does the
work); ``pursuit-replay sweep`` runs them in parallel.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # pragma: no cover
    from recorders.recipes import MissionTask, Recipe

__all__ = ["HELP", "add_arguments", "run", "load_with_overrides"]

HELP = "record closed-loop missions of a recipe (one MCAP log per mission)"

DEFAULT_OUT = "out"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "recipe",
        metavar="RECIPE",
        help="a built-in recipe (chained-mass, double-gyre, kuroshio-front, demo) or a TOML file",
    )
    parser.add_argument("--out", metavar="DIR", default=DEFAULT_OUT,
                        help=f"folder for the logs (default: ./{DEFAULT_OUT})")
    parser.add_argument("--instances", metavar="K", type=int, default=None,
                        help="record only the first K held-out instances")
    parser.add_argument("--controllers", metavar="a,b", default=None,
                        help="comma-separated controllers (non-reacting, loners, naive, "
                        "all-or-none, lower-bound, exact, mixed-loss)")
    parser.add_argument("--r-phi", metavar="x,y", default=None,
                        help="comma-separated noise levels Rφ/mean(|G|)² (the paper's axis)")
    parser.add_argument("--seed", metavar="S", type=int, default=None,
                        help="missions' seed (replaces the recipe's)")
    add_batch_argument(parser)
    parser.add_argument("--resume", action="store_true",
                        help="keep logs that are already complete; record the others")
    parser.add_argument("--no-cache", action="store_true",
                        help="recompute projection and identification, ignoring the cache")
    add_size_arguments(parser)


def add_size_arguments(parser: argparse.ArgumentParser) -> None:
    """``--yes`` and ``--max-missions``: the guard against a recipe that expands to too much."""
    from recorders.campaign import DEFAULT_MAX_MISSIONS

    parser.add_argument("--yes", action="store_true",
                        help="run even when the recipe expands to more than --max-missions")
    parser.add_argument("--max-missions", metavar="N", type=int, default=DEFAULT_MAX_MISSIONS,
                        help="missions above which --yes is needed (default: "
                        f"{DEFAULT_MAX_MISSIONS})")


def add_batch_argument(parser: argparse.ArgumentParser) -> None:
    """``--batch N``: missions flown together (the logs do not depend on it)."""
    parser.add_argument("--batch", metavar="N", type=int, default=None, dest="batch",
                        help="missions flown together (default: adaptive, "
                        "within a memory budget); the logs are the same whatever N")


def check_batch(value: int | None) -> int | None:
    """``--batch``'s value, or one clear error."""
    from pursuit_replay.errors import RecipeError

    if value is not None and value < 1:
        raise RecipeError(f"--batch must be a positive integer, got {value}")
    return value


def load_with_overrides(
    source: str,
    *,
    instances: int | None = None,
    controllers: str | None = None,
    r_phi: str | None = None,
    seed: int | None = None,
) -> Recipe:
    """Load a recipe and apply command-line overrides given as their command-line strings."""
    from recorders import recipes

    recipe = recipes.load_recipe(source)
    return recipes.apply_overrides(
        recipe,
        instances=instances,
        controllers=(recipes.parse_name_list(controllers, option="--controllers")
                     if controllers is not None else None),
        r_phi=(recipes.parse_float_list(r_phi, option="--r-phi") if r_phi is not None else None),
        seed=seed,
    )


# ------------------------------------------------------------------------------------------
# The command
# ------------------------------------------------------------------------------------------


def _summary_lines(
    rows: Sequence[tuple[MissionTask, float | None]], recipe: Recipe
) -> list[str]:
    """One line per controller: missions, failures, normalised RMS error by noise level."""
    import numpy as np

    lines = []
    width = max(len(c) for c in recipe.controllers)
    for c in recipe.controllers:
        mine = [(t, e) for t, e in rows if t.controller == c]
        if not mine:
            continue
        failed = sum(e is None for _, e in mine)
        by_r: dict[float, list[float]] = {}
        for t, e in mine:
            if e is not None:
                by_r.setdefault(t.r_phi_scaled, []).append(e)
        errs = ", ".join(f"{np.mean(v):.3f} @ {r:.4g}" for r, v in sorted(by_r.items()))
        chan = mine[0][0].channel
        lines.append(
            f"  {c:<{width}}  {chan}  {len(mine)} missions, {failed} failed; normalised RMS "
            f"error (Rφ/mean(|G|)²): {errs or '—'}"
        )
    return lines


#: missions per call of :meth:`Campaign.run_tasks` when ``--batch`` is not given (the progress
#: bar moves once per call)
_RECORD_CHUNK = 32


def _chunks(todo: Sequence[MissionTask], batch: int | None) -> list[list[MissionTask]]:
    """The tasks in runs of one controller (its noise levels in turn), cut into pieces of
    ``batch`` (default :data:`_RECORD_CHUNK`), in order."""
    size = batch or _RECORD_CHUNK
    out: list[list[MissionTask]] = []
    for task in todo:
        last = out[-1] if out else None
        if last is not None and len(last) < size and last[0].controller == task.controller:
            last.append(task)
        else:
            out.append([task])
    return out


def run(args: argparse.Namespace) -> int:
    from tqdm.auto import tqdm

    from recorders.campaign import Campaign, check_mission_count, check_out_dir, lock_folder

    recipe = load_with_overrides(
        args.recipe, instances=args.instances, controllers=args.controllers, r_phi=args.r_phi,
        seed=args.seed,
    )
    from recorders.recipes import mission_count

    batch = check_batch(args.batch)
    check_mission_count(mission_count(recipe), max_missions=args.max_missions, yes=args.yes,
                        what=f"{recipe.origin}")
    out = check_out_dir(args.out)  # only now, so that refused input leaves no folder behind
    campaign = Campaign(recipe, use_cache=not args.no_cache, progress=True)
    tasks = campaign.tasks
    with lock_folder(out, command="record"):
        plan = campaign.plan(out) if args.resume else None
        todo = plan.todo if plan is not None else tasks
        print(
            f"pursuit-replay record: {recipe.name} ({recipe.origin}): {len(tasks)} missions = "
            f"{len(recipe.noise.r_phi_scaled)} noise levels × {len(recipe.controllers)} "
            f"controllers × {len(recipe.split.simulation)} held-out instances"
            + (f"; {plan.summary()}" if plan is not None else ""),
            file=sys.stderr,
        )
        rows: list[tuple[MissionTask, float | None]] = []
        first_error: str | None = None
        if todo:
            campaign.scenario_set(instances=sorted({t.instance for t in todo}))
            with tqdm(total=len(todo), desc=f"record {recipe.name}", unit="mission",
                      file=sys.stderr) as bar:
                for chunk in _chunks(todo, batch):
                    for task, o in zip(chunk, campaign.run_tasks(chunk, out, batch_size=batch)):
                        rows.append((task, o.normalised_rms))
                        if o.error is not None and first_error is None:
                            first_error = f"{task.filename}: {o.error}"
                    bar.update(len(chunk))
    n_failed = sum(e is None for _, e in rows)
    print(f"logs in {out.resolve()}/{recipe.name}/ ({len(rows) - n_failed} recorded, "
          f"{n_failed} failed)")
    for line in _summary_lines(rows, recipe):
        print(line)
    if todo and campaign.n_clamped:
        sset = campaign.scenario_set()
        steps = len(rows) * sset.n_steps * sset.n_sites
        print(f"  note: {campaign.n_clamped} vehicle positions (of {steps} vehicle-steps) fell "
              f"outside the model grid and were measured at its edge")
    if first_error is not None:
        print(f"pursuit-replay record: first failure: {first_error}", file=sys.stderr)
        return 1
    return 0
