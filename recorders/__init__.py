"""Producer side of pursuit_replay: everything needed to *make* a mission log.

Ensembles (``recorders.ensembles``, §5), the projector (§3.1, §4.1), stochastic identification
(§4.2), vehicles, channels, estimators and controllers (§4.3–4.4, §6.1), the mission loop,
campaigns and sweeps (§6.2), and the MCAP recorder. Logs follow the contract in
:mod:`pursuit_replay.schema`.

The public API, for scripts and notebooks (names are imported on first use, so the command
line starts fast)::

    from recorders import Campaign, parse_recipe
    recipe = parse_recipe({"dataset": {"source": "chained-mass", "members": 50},
                           "split": {"identification": 25, "simulation": 25},
                           "controllers": ["loners", "naive"], "noise": {"r_phi": [0.82]}})
    campaign = Campaign(recipe)
    campaign.run_tasks(campaign.tasks, "logs")   # 50 missions, one MCAP log each

* recipes: :func:`load_recipe` (a built-in name or a TOML file), :func:`parse_recipe` (a dict),
  :class:`Recipe`, :func:`apply_overrides`, :class:`MissionTask`;
* campaigns: :class:`Campaign` (recipe → scenarios → tasks → logs, resume by content),
  :func:`build_scenarios`, :class:`MissionSpec`, :func:`run_mission`, :func:`record_mission`,
  :func:`run_sweep` (a process pool or Dask);
* the pipeline's pieces: :func:`load_ensemble`, :func:`build_ensemble`, :func:`project`,
  :func:`identify_stochastic`, :func:`design_controller`.
"""

from __future__ import annotations

import importlib
from typing import Any

__all__ = [
    "Campaign",
    "MissionSpec",
    "MissionTask",
    "Recipe",
    "ResumePlan",
    "SweepResult",
    "TaskOutcome",
    "apply_overrides",
    "build_ensemble",
    "build_scenarios",
    "design_controller",
    "identify_stochastic",
    "load_ensemble",
    "load_recipe",
    "parse_recipe",
    "project",
    "record_mission",
    "run_mission",
    "run_sweep",
]

#: public name -> (module, attribute)
_EXPORTS: dict[str, tuple[str, str]] = {
    "Campaign": ("recorders.campaign", "Campaign"),
    "ResumePlan": ("recorders.campaign", "ResumePlan"),
    "TaskOutcome": ("recorders.campaign", "TaskOutcome"),
    "record_mission": ("recorders.campaign", "record_mission"),
    "MissionSpec": ("recorders.mission", "MissionSpec"),
    "run_mission": ("recorders.mission", "run_mission"),
    "MissionTask": ("recorders.recipes", "MissionTask"),
    "Recipe": ("recorders.recipes", "Recipe"),
    "apply_overrides": ("recorders.recipes", "apply_overrides"),
    "load_recipe": ("recorders.recipes", "load_recipe"),
    "parse_recipe": ("recorders.recipes", "parse_recipe"),
    "build_scenarios": ("recorders.scenarios", "build_scenarios"),
    "SweepResult": ("recorders.sweep", "SweepResult"),
    "run_sweep": ("recorders.sweep", "run_sweep"),
    "build_ensemble": ("recorders.ensembles", "build"),
    "load_ensemble": ("recorders.ensembles", "load_ensemble"),
    "project": ("recorders.projector", "project"),
    "identify_stochastic": ("recorders.identification", "identify_stochastic"),
    "design_controller": ("recorders.controllers", "design_controller"),
}


def __getattr__(name: str) -> Any:
    try:
        module, attr = _EXPORTS[name]
    except KeyError:
        raise AttributeError(f"module 'recorders' has no attribute {name!r}") from None
    value = getattr(importlib.import_module(module), attr)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
