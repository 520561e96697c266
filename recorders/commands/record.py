"""``pursuit-replay record``: closed-loop missions of a recipe, one MCAP log each (§6.2.2).

``pursuit-replay record chained-mass|double-gyre|kuroshio-front|demo|RECIPE.toml [--out DIR]
[--instances K] [--controllers a,b] [--r-phi x,y] [--seed S]`` validates the recipe and the
overrides before anything runs, builds (or loads from the cache) the scenarios — ensemble,
references, projection, identification (:mod:`recorders.scenarios`) — designs each controller
once per noise level (:func:`recorders.controllers.design_controller`), and flies every mission
(:func:`recorders.mission.run_mission`) on the held-out instances, recording each to
``DIR/{dataset}/{controller}/rphi-{Rφ/mean(|G|)²}/instance-{k}.mcap`` through
:class:`recorders.recorder.MissionRecorder` with the models and gains as ``model.npz``.
Missions run one after another here; ``pursuit-replay sweep`` runs them in parallel and reuses
:func:`run_task` and :func:`missing_tasks`.
"""

from __future__ import annotations

import argparse
import sys
import warnings
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # pragma: no cover
    from recorders.mission import MissionResult
    from recorders.recipes import MissionTask, Recipe
    from recorders.scenarios import ScenarioSet

__all__ = ["HELP", "add_arguments", "run", "run_task", "record_task", "missing_tasks",
           "load_with_overrides"]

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
    parser.add_argument("--resume", action="store_true",
                        help="keep logs that are already complete; record the others")
    parser.add_argument("--no-cache", action="store_true",
                        help="recompute projection and identification, ignoring the cache")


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
# One mission
# ------------------------------------------------------------------------------------------


def _scenario(sset: ScenarioSet, instance: int) -> Any:
    memo = sset._memo.setdefault("scenarios", {})
    sc = memo.get(instance)
    if sc is None:
        sc = memo[instance] = sset.scenario(instance)
    return sc


def _design(sset: ScenarioSet, controller: str, r_phi_scaled: float) -> Any:
    """The controller's design at this noise level, made once per ScenarioSet."""
    key = (controller, float(r_phi_scaled))
    design = sset.designs.get(key)
    if design is None:
        from recorders.controllers import design_controller
        from recorders.vehicles import integrator_vehicle

        r = sset.recipe
        design = design_controller(
            controller,
            model=sset.model,
            local_model=sset.local_model,
            exact=sset.exact,
            G=sset.G,
            r_phi=sset.r_phi(r_phi_scaled),
            r_q=r.noise.r_q,
            q_q=r.noise.q_q,
            alpha=list(r.channel.alpha),
            beta=list(r.channel.beta),
            vehicles=integrator_vehicle(q_q=r.noise.q_q, r_q=r.noise.r_q, umax=r.vehicle_u_max),
        )
        sset.designs[key] = design
    return design


def _attachments(scenario: Any, design: Any, sset: ScenarioSet) -> dict[str, bytes]:
    """``model.npz``: models, gains, channel parameters and the identification split.

    The attachment depends on the dataset's models and the design only, never on the
    instance, so it is encoded once per design and the bytes are shared by its missions.
    """
    from pursuit_replay import schema
    from recorders.recorder import npz_bytes

    key = ("model.npz", id(design))
    cached = sset.designs.get(key)
    if cached is None or cached[0] is not design:
        arrays = _attachment_arrays(scenario, design, sset)
        cached = (design, npz_bytes(schema.MODEL_ATTACHMENT, arrays))
        sset.designs[key] = cached
    return {schema.MODEL_ATTACHMENT: cached[1]}


def _attachment_arrays(scenario: Any, design: Any, sset: ScenarioSet) -> dict[str, Any]:
    import numpy as np

    from pursuit_replay import schema
    from recorders.mission import mission_attachments

    arrays: dict[str, Any] = {}
    for name, atts in mission_attachments(scenario, design).items():
        if name == schema.MODEL_ATTACHMENT:
            # the recorder wants array names that are identifiers: "model.A" -> "model_A"
            arrays.update({k.replace(".", "_"): v for k, v in atts.items()})
    r = sset.recipe
    arrays["channel_alpha"] = np.asarray(r.channel.alpha, float)
    arrays["channel_beta"] = np.asarray(r.channel.beta, float)
    if r.channel.burst_length is not None:
        arrays["channel_burst_length"] = np.asarray(r.channel.burst_length, float)
    arrays["identification_members"] = np.asarray(sset.identification_members, np.int64)
    arrays["excluded_members"] = np.asarray(sset.excluded_members, np.int64)
    arrays["identification_rms"] = np.asarray(sset.identification_rms, float)
    arrays["mean_abs_G"] = np.asarray(sset.mean_abs_G, float)
    return arrays


def record_task(
    task: MissionTask, scenario_set: ScenarioSet, out_dir: str | Path
) -> tuple[Path, MissionResult]:
    """Fly one mission and record it to ``out_dir / task.filename``; the path and the result.

    A mission that raises leaves a closed log with status ``failed`` and the error text, and
    the exception propagates.
    """
    from recorders.mission import mission_config, run_mission
    from recorders.recipes import mission_geo_origin, mission_time_origin
    from recorders.recorder import MissionRecorder

    sset = scenario_set
    r = sset.recipe
    scenario = _scenario(sset, task.instance)
    design = _design(sset, task.controller, task.r_phi_scaled)
    r_phi = sset.r_phi(task.r_phi_scaled)
    config = mission_config(
        scenario, design, channel=task.channel, alpha=list(r.channel.alpha),
        beta=list(r.channel.beta), r_phi=r_phi, r_q=r.noise.r_q, q_q=r.noise.q_q,
        seed=task.seed,
    )
    config["r_phi_scaled"] = float(task.r_phi_scaled)  # exactly the task's (and file name's) value
    attrs = getattr(sset.source, "attrs", None) or {}
    config.update(mission_time_origin(r, attrs))  # log times
    ys = getattr(sset.source, "coords", {}).get("y") if hasattr(sset.source, "coords") else None
    config.update(mission_geo_origin(r, attrs, length_units=scenario.length_units,
                                     extent_y=None if ys is None else float(ys[-1] - ys[0])))
    record_field = bool(r.record_field and scenario.field_snapshot is not None)
    path = Path(out_dir) / task.filename
    path.parent.mkdir(parents=True, exist_ok=True)
    with MissionRecorder(
        path, config, attachments=_attachments(scenario, design, sset), field_topic=record_field
    ) as rec:
        result = run_mission(
            scenario, design, channel=task.channel, alpha=list(r.channel.alpha),
            beta=list(r.channel.beta), r_phi=r_phi, r_q=r.noise.r_q, q_q=r.noise.q_q,
            seed=task.seed, recorder=rec, record_field=record_field,
            burst_length=r.channel.burst_length if task.channel == "GE" else None,
        )
    return path, result


def run_task(task: MissionTask, scenario_set: ScenarioSet, out_dir: str | Path) -> Path:
    """Fly and record one mission (see :func:`record_task`); the log's path."""
    return record_task(task, scenario_set, out_dir)[0]


def missing_tasks(tasks: Iterable[MissionTask], out_dir: str | Path) -> list[MissionTask]:
    """The tasks without a finished log in ``out_dir``.

    A log counts as done only if :func:`pursuit_replay.replay.open_log` reads it with status
    ``complete``, not truncated, and its configuration is this task's (controller, instance,
    channel, mission seed). Missing, unreadable, truncated, failed, incomplete or stale logs
    (another seed) make the task missing.
    """
    from pursuit_replay.errors import LogError
    from pursuit_replay.replay import open_log

    out = Path(out_dir)
    todo: list[MissionTask] = []
    for task in tasks:
        path = out / task.filename
        if not path.is_file():
            todo.append(task)
            continue
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                log = open_log(path)
        except LogError:
            todo.append(task)
            continue
        cfg = log.config
        seeds = cfg.get("seeds")
        same = (
            cfg.get("controller") == task.controller
            and cfg.get("instance") == task.instance
            and cfg.get("channel") == task.channel
            and isinstance(seeds, dict)
            and seeds.get("mission") == task.seed
        )
        if log.status != "complete" or log.truncated or not same:
            todo.append(task)
    return todo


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


def run(args: argparse.Namespace) -> int:
    from tqdm.auto import tqdm

    from recorders import recipes
    from recorders.scenarios import build_scenarios

    recipe = load_with_overrides(
        args.recipe, instances=args.instances, controllers=args.controllers, r_phi=args.r_phi,
        seed=args.seed,
    )
    tasks = recipes.expand(recipe)
    out = Path(args.out)
    todo = missing_tasks(tasks, out) if args.resume else tasks
    print(
        f"pursuit-replay record: {recipe.name} ({recipe.origin}): {len(tasks)} missions = "
        f"{len(recipe.noise.r_phi_scaled)} noise levels × {len(recipe.controllers)} controllers × "
        f"{len(recipe.split.simulation)} held-out instances"
        + (f"; {len(tasks) - len(todo)} already complete" if args.resume else ""),
        file=sys.stderr,
    )
    rows: list[tuple[MissionTask, float | None]] = []
    first_error: str | None = None
    if todo:
        sset = build_scenarios(
            recipe, instances=sorted({t.instance for t in todo}), progress=True,
            use_cache=not args.no_cache,
        )
        for task in tqdm(todo, desc=f"record {recipe.name}", unit="mission", file=sys.stderr):
            try:
                _, result = record_task(task, sset, out)
            except Exception as exc:  # noqa: BLE001 - one failed mission does not stop the rest
                rows.append((task, None))
                if first_error is None:
                    first_error = f"{task.filename}: {type(exc).__name__}: {exc}"
                continue
            rows.append((task, result.estimation_rms / sset.identification_rms))
    n_failed = sum(e is None for _, e in rows)
    print(f"logs in {out.resolve()}/{recipe.name}/ ({len(rows) - n_failed} recorded, "
          f"{n_failed} failed)")
    for line in _summary_lines(rows, recipe):
        print(line)
    if todo:
        clamped = sum(getattr(sc.measure, "n_clamped", 0)
                      for sc in sset._memo.get("scenarios", {}).values())
        if clamped:
            steps = len(rows) * sset.n_steps * sset.n_sites
            print(f"  note: {clamped} vehicle positions (of {steps} vehicle-steps) fell outside the "
                  f"model grid and were measured at its edge")
    if first_error is not None:
        print(f"pursuit-replay record: first failure: {first_error}", file=sys.stderr)
        return 1
    return 0
