"""pursuit_replay: a log-centric workbench for networked multi-vehicle pursuit of ocean fronts.

Implements Reed & Hover (2014), "Oceanographic pursuit: Networked control of multiple vehicles
tracking dynamic ocean features", Methods in Oceanography 10, 21–43. This package holds the log
contract (:mod:`pursuit_replay.schema`), the one log reader (:mod:`pursuit_replay.scan`), the
replay into xarray, the analyzers of the paper's Fig. 10 statistics (§6.2.2), the figures and
the Rerun exporter; the producer side lives in the sibling package ``recorders``.

The public API, for notebooks and scripts::

    import pursuit_replay as pr

    log = pr.open_log("mission.mcap")            # MissionLog: config, status, xarray per topic
    log["/frontal_points/estimate"]["p_tilde_hat"]
    table = pr.analyze("logs/")                  # Analysis of many logs (paper Fig. 10)
    table.to_xarray()                            # tidy xarray.Dataset over dataset, controller, Rφ
    table.to_dataframe()                         # the same as a pandas DataFrame (needs pandas)
    pr.export_rrd("mission.mcap", "mission.rrd") # a Rerun recording

``open_log``, ``analyze``, ``log_status`` and ``export_rrd`` are imported on first use, so
``import pursuit_replay`` stays light (no xarray, no rerun).
"""

from __future__ import annotations

from typing import Any

from .errors import (
    DesignError,
    EnsembleError,
    IdentificationError,
    LogError,
    ProjectionError,
    PursuitError,
    RecipeError,
)
from .schema import SCHEMA_VERSION, SUPPORTED_SCHEMA_VERSIONS

__version__ = "0.1.0"

__all__ = [
    "__version__",
    "open_log",
    "analyze",
    "log_status",
    "export_rrd",
    "SCHEMA_VERSION",
    "SUPPORTED_SCHEMA_VERSIONS",
    "PursuitError",
    "LogError",
    "EnsembleError",
    "ProjectionError",
    "IdentificationError",
    "DesignError",
    "RecipeError",
]

_LAZY = {
    "open_log": ("pursuit_replay.replay", "open_log"),
    "analyze": ("pursuit_replay.analysis", "analyze_logs"),
    "log_status": ("pursuit_replay.scan", "log_status"),
    "export_rrd": ("pursuit_replay.rerun_export", "export_rrd"),
}


def __getattr__(name: str) -> Any:
    target = _LAZY.get(name)
    if target is None:
        raise AttributeError(f"module 'pursuit_replay' has no attribute {name!r}")
    import importlib

    value = getattr(importlib.import_module(target[0]), target[1])
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
