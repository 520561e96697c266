"""Mission recipes: what a study records, in TOML (paper §6, §6.2.2).

A recipe names the dataset (a built-in ensemble or any NetCDF/Zarr ensemble), its
identification/simulation split (§6: "our controller design uses an LTI system model found by
identification on a subset of ensemble instances; the design is evaluated on separate subsets"),
the number of frontal points N, the projector and identification options (§3.1, §4.2, §5), the
controllers (§6.1), the channel parameters α, β (§6.2.2), the scalar-field noise levels
Rφ/mean(|G|)² (the horizontal axis of Fig. 10), the vehicle noise Rq, Qq and the seeds.

This module loads recipes (``tomllib``), validates them completely before anything runs — every
fault is one line of a :class:`~pursuit_replay.errors.RecipeError` naming the key, where it is
and what to do — applies the command-line overrides and expands a recipe into
:class:`MissionTask` s, one per (noise level, controller, held-out instance).

A recipe, with every key (all but ``[dataset] source`` have per-dataset defaults, the paper's)::

    name = "chained-mass"            # names the logs' folder; default: the dataset's name
    description = "…"                # free text
    seed = 2014                      # missions' seed (SeedSequence root)
    common_random_numbers = true     # same random streams for every controller and Rφ of an instance
    n_sites = 8                      # N
    controllers = ["non-reacting", "loners", "naive", "all-or-none", "lower-bound", "exact"]
    record_field = false             # also record the optional /field topic
    start_time = 2014-06-01T00:00:00Z  # UTC time of step 0 (log times); default: the ensemble's
                                     # first time where its file has dates, else none
    geo_origin = { lat = 24.9, lon = 121.9 }  # lat/lon of x = y = 0 (km grids); default: the
                                     # ensemble file's lon/lat where it has them, else none

    [dataset]
    source = "chained-mass"          # chained-mass | double-gyre | kuroshio-front | path.nc / path.zarr
    members = 125                    # ensemble members to build
    steps = 176                      # time steps (= mission length T)
    seed = 0                         # the ensemble's own seed
    # variable = "temp"; depth = 50.0; [dataset.options] …   (files: passed to load_ensemble)

    [split]                          # 0-based positions on the member axis, or counts
    identification = 25              # the first 25 members
    simulation = 100                 # the next 100 (or a list of positions)

    [projector]                      # field datasets only
    level = 0.0                      # Φ (default: the ensemble's attrs)
    region = [0.2, 0.8, 0.9, 1.1]    # C1 box [xmin, xmax, ymin, ymax]
    ku = 0.5
    u_max = 0.05
    rays = "rays.toml"               # relative to the recipe file
    # window = 8; n_levels = 5; outlier_z = 10.0; excursion_z = 20.0   (Algorithm 1, P5)

    [identification]
    order = 16
    future = 4
    past = 4
    weighting = "cva"                # cva | pc | upc
    prefilter = false                # or a cut-off as a fraction of Nyquist, 0 < f < 1

    [channel]
    alpha = [0.7, 0.8, 0.6, 0.9, 0.7, 0.8, 0.6, 0.9]   # command packet success α_j
    beta = [0.6, 0.9, 0.7, 0.6, 0.8, 0.9, 0.7, 0.8]    # sensor packet success β_j
    lossy = "IL"                     # channel of the lossy controllers: IL | TL | GE
    # burst_length = 4.0             # GE only: mean length of a loss burst, in steps

    [noise]
    r_phi = { min = 0.01, max = 100.0, n = 9, include = [0.82] }   # or a list; Rφ/mean(|G|)²
    r_q = 0.01
    q_q = 0.01
    # r_phi_multipliers = [0.25, 0.25, 4, 4, 4, 4, 4, 4]   # a heterogeneous fleet (§7):
    #                                  # vehicle j's sensor noise is Rφ · m_j, one m_j per vehicle

A recipe holds no ``[tradeoff]`` table: a file with one is a deployment trade-off study
(:mod:`recorders.tradeoff`, ``pursuit-replay tradeoff``), refused here in one line that says so.

References
----------
B. Reed and F. Hover, "Oceanographic pursuit: Networked control of multiple vehicles tracking
dynamic ocean features", Methods in Oceanography 10 (2014) 21–43, §5, §6.1, §6.2.2.
"""

from __future__ import annotations

import difflib
import importlib.resources
import math
import os
import tomllib
import zlib
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Literal, get_args

import numpy as np

from pursuit_replay.errors import RecipeError

__all__ = [
    "DatasetName",
    "ControllerName",
    "ChannelName",
    "LossyChannel",
    "Weighting",
    "CONTROLLERS",
    "BUILTIN_DATASETS",
    "PAPER_ALPHA",
    "PAPER_BETA",
    "CONTROLLER_CHANNEL",
    "DATASET_DEFAULTS",
    "DatasetSpec",
    "SplitSpec",
    "ProjectorOptions",
    "IdentificationOptions",
    "ChannelSpec",
    "NoiseSpec",
    "Recipe",
    "MissionTask",
    "noise_label",
    "mission_count",
    "builtin_recipes",
    "load_recipe",
    "parse_recipe",
    "apply_overrides",
    "expand",
    "log_grid",
    "mission_seed",
    "parse_name_list",
    "parse_float_list",
    "controller_channel",
    "mission_time_origin",
    "mission_geo_origin",
]

DatasetName = Literal["chained-mass", "double-gyre", "kuroshio-front"]
ControllerName = Literal[
    "non-reacting", "loners", "naive", "all-or-none", "lower-bound", "exact", "mixed-loss"
]
ChannelName = Literal["NC", "PC", "IL", "TL", "GE"]
LossyChannel = Literal["IL", "TL", "GE"]
Weighting = Literal["cva", "pc", "upc"]

#: Controller names on the command line and in logs (§6.1; mixed-loss is beyond the paper).
CONTROLLERS: tuple[str, ...] = get_args(ControllerName)
BUILTIN_DATASETS: tuple[str, ...] = get_args(DatasetName)

#: §6.2.2: packet success probabilities of the command (ᾱ) and sensor (β̄) packets.
PAPER_ALPHA: tuple[float, ...] = (0.7, 0.8, 0.6, 0.9, 0.7, 0.8, 0.6, 0.9)
PAPER_BETA: tuple[float, ...] = (0.6, 0.9, 0.7, 0.6, 0.8, 0.9, 0.7, 0.8)

#: The channel each controller is *simulated* under (§6.1). ``"lossy"`` is the recipe's
#: ``[channel] lossy`` (IL in the paper): Naïve is designed for PC and All-or-none for TL, but
#: both run under IL; Lower Bound and Exact are designed and run under PC; Non-reacting and
#: Loners do not communicate (NC).
CONTROLLER_CHANNEL: dict[str, str] = {
    "non-reacting": "NC",
    "loners": "NC",
    "naive": "lossy",
    "all-or-none": "lossy",
    "lower-bound": "PC",
    "exact": "PC",
    "mixed-loss": "lossy",
}

#: the most noise levels a log grid may ask for (each is a full set of missions)
MAX_GRID_POINTS = 1_000_000

_PAPER_R_PHI = {"min": 0.01, "max": 100.0, "n": 9, "include": (0.82,)}

#: Per-dataset defaults: the paper's settings (§5.1–5.3, §6.2.2). ``None`` members/steps for a
#: file ensemble mean "whatever the file holds".
DATASET_DEFAULTS: dict[str, dict[str, Any]] = {
    "chained-mass": dict(
        members=125, steps=176, n_identification=25, n_simulation=100, n_sites=8,
        order=16, future=4, past=4, prefilter=None,
        controllers=CONTROLLERS,
    ),
    "double-gyre": dict(
        members=50, steps=176, n_identification=25, n_simulation=25, n_sites=8,
        # §5.2: "The perturbations were lightly low-pass filtered before being passed into n4sid"
        order=16, future=4, past=4, prefilter=0.5,
        controllers=tuple(c for c in CONTROLLERS if c != "exact"),
    ),
    "kuroshio-front": dict(
        members=50, steps=68, n_identification=25, n_simulation=25, n_sites=8,
        order=16, future=6, past=3, prefilter=None,
        controllers=tuple(c for c in CONTROLLERS if c != "exact"),
    ),
    "file": dict(
        members=None, steps=None, n_identification=25, n_simulation=25, n_sites=8,
        order=16, future=4, past=4, prefilter=None,
        controllers=tuple(c for c in CONTROLLERS if c != "exact"),
    ),
}

# ------------------------------------------------------------------------------------------
# The recipe, as frozen dataclasses
# ------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class DatasetSpec:
    """Where the ensemble comes from.

    ``source`` is a built-in name or an absolute path; ``members``/``steps`` are ``None`` for a
    file ensemble whose sizes are only known once it is opened; ``options`` are extra keyword
    arguments for :func:`recorders.ensembles.build` / ``load_ensemble`` as sorted pairs.
    """

    source: str
    members: int | None
    steps: int | None
    seed: int = 0
    variable: str | None = None
    depth: float | None = None
    options: tuple[tuple[str, Any], ...] = ()

    @property
    def builtin(self) -> bool:
        return self.source in BUILTIN_DATASETS

    @property
    def kind(self) -> str:
        """``"chained-mass"``, ``"double-gyre"``, ``"kuroshio-front"`` or ``"file"``."""
        return self.source if self.builtin else "file"

    @property
    def is_field(self) -> bool:
        """True when the dataset is a scalar field (everything but the chained mass)."""
        return self.kind != "chained-mass"


@dataclass(frozen=True)
class SplitSpec:
    """Identification and held-out simulation members (0-based positions on ``member``)."""

    identification: tuple[int, ...]
    simulation: tuple[int, ...]


@dataclass(frozen=True)
class ProjectorOptions:
    """Options of :func:`recorders.projector.reference_frontal_points` (§3.1, P2)."""

    level: float | None = None
    region: tuple[float, float, float, float] | None = None
    ku: float = 0.5
    u_max: float | None = None
    rays: str | None = None
    #: Algorithm 1's search window (grid cells) and contour-family size; outlier thresholds
    #: (robust z of p̃ excursions and of steps Δp̃, P5). ``None``: the projector's defaults.
    window: int | None = None
    n_levels: int | None = None
    outlier_z: float | None = None
    excursion_z: float | None = None


@dataclass(frozen=True)
class IdentificationOptions:
    """Options of :func:`recorders.identification.identify_stochastic` (§4.2, §5)."""

    order: int = 16
    future: int = 4
    past: int = 4
    weighting: str = "cva"
    prefilter: float | None = None


@dataclass(frozen=True)
class ChannelSpec:
    """Packet success probabilities α_j (commands), β_j (sensors) and the lossy channel."""

    alpha: tuple[float, ...]
    beta: tuple[float, ...]
    lossy: str = "IL"
    burst_length: float | None = None


@dataclass(frozen=True)
class NoiseSpec:
    """Noise levels: Rφ/mean(|G|)² values (sorted, unique), Rq and Qq (§6.2.2).

    ``r_phi_multipliers`` makes the fleet heterogeneous (§7): vehicle j's sensor noise is
    ``Rφ · m_j``, so ``R_φ = diag(Rφ · m_j)`` in the sensors, the filter and the designs, Rφ
    being the noise level of the task; ``None`` (the default): identical sensors.
    """

    r_phi_scaled: tuple[float, ...]
    r_q: float = 0.01
    q_q: float = 0.01
    r_phi_multipliers: tuple[float, ...] | None = None


@dataclass(frozen=True)
class Recipe:
    """A validated mission recipe. Build one with :func:`load_recipe` or :func:`parse_recipe`.

    ``name`` is the dataset name written in the logs and the first folder of every log's path;
    ``origin`` says where the recipe came from (a file, or ``builtin:NAME``).
    """

    name: str
    origin: str
    dataset: DatasetSpec
    split: SplitSpec
    n_sites: int
    projector: ProjectorOptions
    identification: IdentificationOptions
    controllers: tuple[str, ...]
    channel: ChannelSpec
    noise: NoiseSpec
    seed: int = 2014
    common_random_numbers: bool = True
    record_field: bool = False
    description: str = ""
    #: vehicle speed limit |u| ≤ u_max per step (length units; None: none), the paper's P2 umax
    vehicle_u_max: float | None = None
    #: UTC time of step 0 as canonical ISO-8601 text (``...Z``), or None (see
    #: :func:`mission_time_origin`)
    start_time: str | None = None
    #: (lat, lon) in degrees of the dataset's x = y = 0, or None (see :func:`mission_geo_origin`)
    geo_origin: tuple[float, float] | None = None

    def to_dict(self) -> dict[str, Any]:
        """The recipe as plain JSON-able values (for hashing and for the log's configuration)."""
        return _plain(self)


@dataclass(frozen=True)
class MissionTask:
    """One mission of a sweep: a held-out instance, a controller, a noise level.

    ``seed`` is the mission's own seed, drawn from the recipe's seed and the task's identity by
    :func:`mission_seed`, so a mission's result never depends on the order tasks run in.
    """

    dataset: str
    instance: int
    controller: str
    channel: str
    r_phi_scaled: float
    seed: int

    @property
    def filename(self) -> str:
        """Stable relative path of the task's log.

        The noise level is written exactly (4 significant digits when they are exact, else
        the 6 a recipe keeps, :func:`log_grid`), so two tasks never share a file.
        """
        return (
            f"{self.dataset}/{self.controller}/rphi-{noise_label(self.r_phi_scaled)}/"
            f"instance-{self.instance:03d}.mcap"
        )


def noise_label(r_phi_scaled: float) -> str:
    """Rφ/mean(|G|)² as written in a log's path: ``0.82``, ``0.82004``, ``0.0316228``."""
    short = f"{r_phi_scaled:.4g}"
    return short if float(short) == float(r_phi_scaled) else repr(float(r_phi_scaled))


def _plain(obj: Any) -> Any:
    if hasattr(obj, "__dataclass_fields__"):
        return {k: _plain(getattr(obj, k)) for k in obj.__dataclass_fields__}
    if isinstance(obj, (tuple, list)):
        return [_plain(v) for v in obj]
    if isinstance(obj, dict):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


# ------------------------------------------------------------------------------------------
# Loading
# ------------------------------------------------------------------------------------------


def builtin_recipes() -> dict[str, Path]:
    """The recipes shipped with the package: name -> file (``chained-mass``, ``demo``, …)."""
    root = importlib.resources.files("recorders") / "recipes"
    out: dict[str, Path] = {}
    for entry in root.iterdir():
        if entry.name.endswith(".toml"):
            out[entry.name[: -len(".toml")]] = Path(str(entry))
    return dict(sorted(out.items()))


def load_recipe(source: str | os.PathLike[str]) -> Recipe:
    """Load and validate a recipe: a built-in name (``chained-mass``, ``demo``, …) or a file.

    Raises
    ------
    RecipeError
        The file is missing or not TOML, or the recipe has faults (all listed, one per line).
    """
    text = os.fspath(source)
    builtins = builtin_recipes()
    if text in builtins and not Path(text).is_file():  # a folder named so (a demo-out) is no recipe
        path = builtins[text]
        origin = f"builtin:{text}"
    else:
        path = Path(text)
        origin = str(path)
        if not path.is_file():
            close = difflib.get_close_matches(text, list(builtins), n=1)
            hint = f" (did you mean the built-in recipe '{close[0]}'?)" if close else ""
            raise RecipeError(
                f"{text}: no such recipe file and no built-in recipe of that name{hint}; "
                f"built-in recipes: {', '.join(builtins)}"
            )
    try:
        with open(path, "rb") as f:
            data = tomllib.load(f)
    except tomllib.TOMLDecodeError as exc:
        raise RecipeError(f"{origin}: not valid TOML: {exc}") from None
    return parse_recipe(data, origin=origin, base_dir=path.parent)


# ------------------------------------------------------------------------------------------
# Validation
# ------------------------------------------------------------------------------------------

_TOP_KEYS = (
    "name", "description", "seed", "common_random_numbers", "n_sites", "controllers",
    "record_field", "dataset", "split", "projector", "identification", "channel", "noise",
    "vehicles", "start_time", "geo_origin",
)
_SECTION_KEYS: dict[str, tuple[str, ...]] = {
    "dataset": ("source", "members", "steps", "seed", "variable", "depth", "options"),
    "split": ("identification", "simulation"),
    "projector": ("level", "region", "ku", "u_max", "rays", "window", "n_levels", "outlier_z",
                  "excursion_z"),
    "identification": ("order", "future", "past", "weighting", "prefilter"),
    "channel": ("alpha", "beta", "lossy", "burst_length"),
    "noise": ("r_phi", "r_q", "q_q", "r_phi_multipliers"),
    "vehicles": ("u_max",),
}
_GRID_KEYS = ("min", "max", "n", "include")
_MISSING = object()


class _Faults:
    """Collects faults so one RecipeError can list all of them, one per line."""

    def __init__(self, origin: str) -> None:
        self.origin = origin
        self.items: list[str] = []

    def add(self, message: str) -> None:
        self.items.append(message)

    def raise_if_any(self) -> None:
        if not self.items:
            return
        if len(self.items) == 1:
            exc = RecipeError(f"{self.origin}: {self.items[0]}")
        else:
            lines = "\n".join(f"  - {m}" for m in self.items)
            exc = RecipeError(f"{self.origin}: {len(self.items)} problems:\n{lines}")
        exc.faults = tuple(self.items)  # type: ignore[attr-defined]
        raise exc


def _where(section: str | None, key: str) -> str:
    return f"'{key}' in [{section}]" if section else f"top-level '{key}'"


def _check_keys(
    table: Mapping[str, Any], allowed: Sequence[str], section: str | None, faults: _Faults
) -> None:
    for key in table:
        if key in allowed:
            continue
        close = difflib.get_close_matches(key, allowed, n=1, cutoff=0.6)
        hint = f" (did you mean '{close[0]}'?)" if close else ""
        if not close and section is not None and key in _TOP_KEYS:
            hint = (f" (a top-level key: TOML puts every key after [{section}] into it, so "
                    f"write '{key}' before the first [section])")
        elif not close:
            home = [s for s, keys in _SECTION_KEYS.items() if key in keys and s != section]
            if home:
                hint = f" (it belongs in [{home[0]}])"
        where = f"in [{section}]" if section else "at the top level"
        faults.add(
            f"unknown key '{key}' {where}{hint}; allowed keys: {', '.join(allowed)}"
        )


def _get_int(
    table: Mapping[str, Any], key: str, section: str | None, default: Any, faults: _Faults,
    *, minimum: int | None = None,
) -> Any:
    value = table.get(key, _MISSING)
    if value is _MISSING:
        return default
    if isinstance(value, bool) or not isinstance(value, int):
        faults.add(f"{_where(section, key)} must be an integer, got {value!r}")
        return default
    if minimum is not None and value < minimum:
        faults.add(f"{_where(section, key)} must be ≥ {minimum}, got {value}")
        return default
    return value


def _get_float(
    table: Mapping[str, Any], key: str, section: str | None, default: Any, faults: _Faults,
    *, positive: bool = False, nonnegative: bool = False,
) -> Any:
    value = table.get(key, _MISSING)
    if value is _MISSING:
        return default
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        faults.add(f"{_where(section, key)} must be a finite number, got {value!r}")
        return default
    if positive and value <= 0:
        faults.add(f"{_where(section, key)} must be > 0, got {value}")
        return default
    if nonnegative and value < 0:
        faults.add(f"{_where(section, key)} must be ≥ 0, got {value}")
        return default
    return float(value)


def _get_threshold(table: Mapping[str, Any], key: str, faults: _Faults) -> float | None:
    """A positive z-score threshold; ``inf`` (TOML ``inf``) turns the test off."""
    value = table.get(key, _MISSING)
    if value is _MISSING:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0:
        faults.add(f"'{key}' in [projector] must be a positive number (inf disables the outlier "
                   f"test), got {value!r}")
        return None
    return float(value)


def _get_bool(
    table: Mapping[str, Any], key: str, section: str | None, default: bool, faults: _Faults
) -> bool:
    value = table.get(key, _MISSING)
    if value is _MISSING:
        return default
    if not isinstance(value, bool):
        faults.add(f"{_where(section, key)} must be true or false, got {value!r}")
        return default
    return value


def _get_str(
    table: Mapping[str, Any], key: str, section: str | None, default: Any, faults: _Faults
) -> Any:
    value = table.get(key, _MISSING)
    if value is _MISSING:
        return default
    if not isinstance(value, str) or not value:
        faults.add(f"{_where(section, key)} must be a non-empty string, got {value!r}")
        return default
    return value


def _get_table(
    data: Mapping[str, Any], key: str, faults: _Faults, allowed: Sequence[str] | None = None
) -> dict[str, Any]:
    value = data.get(key, {})
    if not isinstance(value, dict):
        faults.add(f"'{key}' must be a table ([{key}]), got {value!r}")
        return {}
    if allowed is not None:
        _check_keys(value, allowed, key, faults)
    return value


def _choice(
    value: Any, allowed: Sequence[str], what: str, faults: _Faults
) -> str | None:
    if isinstance(value, str) and value in allowed:
        return value
    close = difflib.get_close_matches(str(value), allowed, n=1, cutoff=0.5)
    hint = f" (did you mean '{close[0]}'?)" if close else ""
    faults.add(f"{what}: unknown value {value!r}{hint}; choose one of {', '.join(allowed)}")
    return None


def _probabilities(
    table: Mapping[str, Any], key: str, n_sites: int, default: Sequence[float] | None,
    faults: _Faults,
) -> tuple[float, ...]:
    value = table.get(key, _MISSING)
    if value is _MISSING:
        if default is None or len(default) != n_sites:
            faults.add(
                f"'{key}' in [channel] has no default for n_sites = {n_sites} (the paper's "
                f"vector has {len(default or ())} values); give {n_sites} probabilities"
            )
            return tuple([1.0] * n_sites)
        return tuple(float(v) for v in default)
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        value = [value] * n_sites
    if not isinstance(value, list) or any(
        isinstance(v, bool) or not isinstance(v, (int, float)) for v in value
    ):
        faults.add(f"'{key}' in [channel] must be a number or a list of numbers, got {value!r}")
        return tuple([1.0] * n_sites)
    ok = True
    if len(value) != n_sites:
        faults.add(
            f"'{key}' in [channel] has {len(value)} values but n_sites = {n_sites}; give one "
            f"probability per site"
        )
        ok = False
    bad = [(j, v) for j, v in enumerate(value) if not (0.0 <= v <= 1.0)]
    for j, v in bad:
        faults.add(
            f"'{key}' in [channel]: site {j} has {v}, outside [0, 1]; a packet success "
            f"probability must lie in [0, 1]"
        )
        ok = False
    return tuple(float(v) for v in value) if ok else tuple([1.0] * n_sites)


def log_grid(
    min: float, max: float, n: int, include: Iterable[float] = ()
) -> tuple[float, ...]:
    """``n`` log-spaced values from ``min`` to ``max`` plus ``include``, sorted and unique.

    Values are rounded to 6 significant digits so that file names and table rows are stable.
    """
    if not (min > 0 and max > min and n >= 2):
        raise RecipeError(
            f"log grid needs 0 < min < max and n ≥ 2, got min={min}, max={max}, n={n}"
        )
    values = np.concatenate([np.geomspace(min, max, int(n)), np.asarray(list(include), float)])
    rounded = {float(f"{v:.6g}") for v in values}
    return tuple(sorted(rounded))


def _r_phi(value: Any, faults: _Faults) -> tuple[float, ...]:
    where = "'r_phi' in [noise]"
    if isinstance(value, dict):
        _check_keys(value, _GRID_KEYS, "noise.r_phi", faults)
        missing = [k for k in ("min", "max", "n") if k not in value]
        if missing:
            faults.add(f"{where}: a log grid needs {', '.join(missing)} (keys min, max, n, include)")
            return ()
        lo, hi, n = value["min"], value["max"], value["n"]
        include = value.get("include", [])
        if (
            any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in (lo, hi))
            or isinstance(n, bool) or not isinstance(n, int)
            or not isinstance(include, list)
            or any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in include)
        ):
            faults.add(
                f"{where}: min and max must be numbers, n an integer and include a list of "
                f"numbers, got {value!r}"
            )
            return ()
        if n > MAX_GRID_POINTS:
            faults.add(f"{where}: n = {n} noise levels is more than {MAX_GRID_POINTS:,}")
            return ()
        if not all(math.isfinite(v) for v in (lo, hi, *include)):
            faults.add(f"{where}: min, max and include must be finite, got min={lo}, max={hi}, "
                       f"include={include}")
            return ()
        if not (0 < lo < hi) or n < 2:
            faults.add(f"{where}: a log grid needs 0 < min < max and n ≥ 2, got min={lo}, "
                       f"max={hi}, n={n}")
            return ()
        if any(v <= 0 for v in include):
            faults.add(f"{where}: include values must be > 0, got {include}")
            return ()
        return log_grid(lo, hi, n, include)
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        value = [value]
    if not isinstance(value, list) or not value or any(
        isinstance(v, bool) or not isinstance(v, (int, float)) for v in value
    ):
        faults.add(
            f"{where} must be a non-empty list of numbers or a log grid "
            f"{{min, max, n, include}}, got {value!r}"
        )
        return ()
    if any(not (v > 0 and math.isfinite(v)) for v in value):
        faults.add(f"{where}: noise levels Rφ/mean(|G|)² must be > 0, got {value}")
        return ()
    return tuple(sorted({float(f"{v:.6g}") for v in value}))


def _members(
    value: Any, key: str, faults: _Faults
) -> tuple[int, ...] | int | None:
    where = f"'{key}' in [split]"
    if isinstance(value, bool):
        faults.add(f"{where} must be a count or a list of member positions, got {value!r}")
        return None
    if isinstance(value, int):
        if value < 1:
            faults.add(f"{where} must be ≥ 1, got {value}")
            return None
        return value
    if isinstance(value, list) and value and all(
        isinstance(v, int) and not isinstance(v, bool) for v in value
    ):
        if any(v < 0 for v in value):
            faults.add(f"{where}: member positions must be ≥ 0, got {value}")
            return None
        dup = sorted({v for v in value if value.count(v) > 1})
        if dup:
            faults.add(f"{where} lists members {dup} more than once")
            return None
        return tuple(value)
    faults.add(f"{where} must be a count or a non-empty list of member positions, got {value!r}")
    return None


def _split(
    table: Mapping[str, Any], members: int | None, defaults: Mapping[str, Any], faults: _Faults
) -> SplitSpec:
    ident = _members(table.get("identification", defaults["n_identification"]),
                     "identification", faults)
    sim = _members(table.get("simulation", defaults["n_simulation"]), "simulation", faults)
    if ident is None or sim is None:
        return SplitSpec((), ())
    if isinstance(ident, int):
        ident = tuple(range(ident))
    if isinstance(sim, int):
        # the next `sim` members after the identification ones
        start = max(ident) + 1 if ident else 0
        taken = set(ident)
        candidates = (k for k in range(start, start + sim + len(taken) + 1) if k not in taken)
        sim = tuple(next(candidates) for _ in range(sim))
    overlap = sorted(set(ident) & set(sim))
    if overlap:
        faults.add(
            f"[split] identification and simulation share members {overlap}; held-out "
            f"simulation instances must never be used for identification (§6)"
        )
    if members is not None:
        need = max(max(ident), max(sim)) + 1
        total = len(ident) + len(sim)
        if total > members or need > members:
            faults.add(
                f"[split] needs {total} members (identification {len(ident)} + simulation "
                f"{len(sim)}, highest position {need - 1}) but [dataset] members = {members}; "
                f"raise members or use fewer instances"
            )
    return SplitSpec(tuple(ident), tuple(sim))


def _resolve_path(value: str, base_dir: Path | None) -> Path:
    p = Path(value).expanduser()
    if not p.is_absolute() and base_dir is not None:
        p = base_dir / p
    return p


def parse_recipe(
    data: Mapping[str, Any], *, origin: str = "<recipe>", base_dir: str | os.PathLike[str] | None = None
) -> Recipe:
    """Validate a recipe given as a mapping (a parsed TOML document) and fill in defaults.

    Parameters
    ----------
    data
        The TOML document, as :func:`tomllib.load` returns it.
    origin
        Where it came from; every error message starts with it.
    base_dir
        Folder that relative paths (a dataset file, a rays file) are relative to.

    Raises
    ------
    RecipeError
        With every fault found, one per line, each naming the key, its section and the fix.
    """
    faults = _Faults(origin)
    base = Path(base_dir) if base_dir is not None else None
    if not isinstance(data, Mapping):
        faults.add("a recipe must be a TOML table")
        faults.raise_if_any()
    if "tradeoff" in data:
        name = origin.split(":", 1)[1] if origin.startswith("builtin:") else origin
        raise RecipeError(f"{origin}: is a deployment trade-off study (it has a [tradeoff] "
                          f"table), not a recipe; run it with `pursuit-replay tradeoff {name} "
                          "--out DIR`")
    _check_keys(data, _TOP_KEYS, None, faults)

    # --- dataset ------------------------------------------------------------------------
    ds = _get_table(data, "dataset", faults, _SECTION_KEYS["dataset"])
    source = ds.get("source", _MISSING)
    if source is _MISSING:
        faults.add(
            "'source' in [dataset] is required: chained-mass, double-gyre, kuroshio-front or "
            "the path of a NetCDF/Zarr ensemble"
        )
        source = "chained-mass"
    elif not isinstance(source, str) or not source:
        faults.add(f"'source' in [dataset] must be a string, got {source!r}")
        source = "chained-mass"
    elif source not in BUILTIN_DATASETS:
        looks_like_path = any(c in source for c in "/\\.") or source.endswith((".nc", ".zarr"))
        path = _resolve_path(source, base)
        if not looks_like_path:
            close = difflib.get_close_matches(source, BUILTIN_DATASETS, n=1, cutoff=0.5)
            hint = f" (did you mean '{close[0]}'?)" if close else ""
            faults.add(
                f"'source' in [dataset]: unknown dataset {source!r}{hint}; choose "
                f"{', '.join(BUILTIN_DATASETS)} or give the path of a NetCDF/Zarr ensemble"
            )
            source = "chained-mass"
        elif not path.exists():
            faults.add(
                f"'source' in [dataset]: ensemble file {str(path)!r} does not exist (relative "
                f"paths are relative to the recipe's folder)"
            )
        else:
            source = str(path.resolve())
    kind = source if source in BUILTIN_DATASETS else "file"
    defaults = DATASET_DEFAULTS[kind]

    members = _get_int(ds, "members", "dataset", defaults["members"], faults, minimum=2)
    steps = _get_int(ds, "steps", "dataset", defaults["steps"], faults, minimum=2)
    ds_seed = _get_int(ds, "seed", "dataset", 0, faults, minimum=0)
    variable = _get_str(ds, "variable", "dataset", None, faults)
    depth = _get_float(ds, "depth", "dataset", None, faults)
    options = ds.get("options", {})
    if not isinstance(options, dict):
        faults.add(f"'options' in [dataset] must be a table of keyword arguments, got {options!r}")
        options = {}
    if kind != "file":
        for key in ("variable", "depth"):
            if key in ds:
                faults.add(
                    f"'{key}' in [dataset] applies only to ensemble files, not to the built-in "
                    f"{source!r}; remove it"
                )
    else:
        if "seed" in ds:
            faults.add("'seed' in [dataset] applies only to built-in ensembles; remove it")
    dataset = DatasetSpec(
        source=source, members=members, steps=steps, seed=ds_seed, variable=variable,
        depth=depth, options=tuple(sorted((str(k), _freeze(v)) for k, v in options.items())),
    )

    # --- top level ----------------------------------------------------------------------
    default_name = source if kind != "file" else Path(source).stem.replace("_", "-")
    name = _get_str(data, "name", None, default_name, faults)
    if isinstance(name, str) and (any(c in name for c in "/\\") or name in (".", "..")):
        faults.add(f"top-level 'name' {name!r} names a folder of the logs: no slashes")
        name = default_name
    elif isinstance(name, str) and any(ord(c) < 32 or ord(c) == 127 for c in name):
        faults.add(f"top-level 'name' {name!r} names a folder of the logs: no control "
                   "characters (NUL, newline, ...)")
        name = default_name
    description = data.get("description", "")
    if not isinstance(description, str):
        faults.add(f"top-level 'description' must be a string, got {description!r}")
        description = ""
    seed = _get_int(data, "seed", None, 2014, faults, minimum=0)
    crn = _get_bool(data, "common_random_numbers", None, True, faults)
    record_field = _get_bool(data, "record_field", None, False, faults)
    n_sites = _get_int(data, "n_sites", None, defaults["n_sites"], faults, minimum=1)
    if kind == "chained-mass" and n_sites != 8:
        faults.add(
            f"top-level 'n_sites' = {n_sites}, but the chained mass (§5.1) has exactly 8 "
            f"masses; use n_sites = 8"
        )
        n_sites = 8

    controllers_value = data.get("controllers", list(defaults["controllers"]))
    controllers: list[str] = []
    if isinstance(controllers_value, str):
        controllers_value = [controllers_value]
    if not isinstance(controllers_value, list) or not controllers_value:
        faults.add(f"top-level 'controllers' must be a non-empty list of names, got "
                   f"{controllers_value!r}")
    else:
        controllers = _controllers(controllers_value, kind, "top-level 'controllers'", faults)

    # --- split --------------------------------------------------------------------------
    sp = _get_table(data, "split", faults, _SECTION_KEYS["split"])
    split = _split(sp, members, defaults, faults)

    # --- projector ----------------------------------------------------------------------
    pj = _get_table(data, "projector", faults, _SECTION_KEYS["projector"])
    if kind == "chained-mass" and pj:
        faults.add(
            "[projector] does not apply to chained-mass: its FPs come from the ideal projector "
            "(§5.1); remove the section"
        )
        pj = {}
    region = pj.get("region", None)
    if region is not None:
        if (
            not isinstance(region, list) or len(region) != 4
            or any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in region)
        ):
            faults.add(f"'region' in [projector] must be [xmin, xmax, ymin, ymax], got {region!r}")
            region = None
        elif not (region[0] < region[1] and region[2] < region[3]):
            faults.add(
                f"'region' in [projector] = {region} needs xmin < xmax and ymin < ymax"
            )
            region = None
        else:
            region = tuple(float(v) for v in region)
    rays = _get_str(pj, "rays", "projector", None, faults)
    if rays is not None:
        rays_path = _resolve_path(rays, base)
        if not rays_path.is_file():
            faults.add(
                f"'rays' in [projector]: file {str(rays_path)!r} does not exist (relative paths "
                f"are relative to the recipe's folder)"
            )
        rays = str(rays_path.resolve())
    n_levels = _get_int(pj, "n_levels", "projector", None, faults, minimum=1)
    if n_levels is not None and n_levels % 2 == 0:
        faults.add(f"'n_levels' in [projector] must be odd (the median of the contour family is "
                   f"then one of its levels), got {n_levels}")
        n_levels = None
    projector = ProjectorOptions(
        level=_get_float(pj, "level", "projector", None, faults),
        region=region,
        ku=_get_float(pj, "ku", "projector", 0.5, faults, positive=True),
        u_max=_get_float(pj, "u_max", "projector", None, faults, positive=True),
        rays=rays,
        window=_get_int(pj, "window", "projector", None, faults, minimum=1),
        n_levels=n_levels,
        outlier_z=_get_threshold(pj, "outlier_z", faults),
        excursion_z=_get_threshold(pj, "excursion_z", faults),
    )

    # --- identification -----------------------------------------------------------------
    idt = _get_table(data, "identification", faults, _SECTION_KEYS["identification"])
    order = _get_int(idt, "order", "identification", defaults["order"], faults, minimum=1)
    future = _get_int(idt, "future", "identification", defaults["future"], faults, minimum=1)
    past = _get_int(idt, "past", "identification", defaults["past"], faults, minimum=1)
    weighting = idt.get("weighting", "cva")
    weighting = _choice(weighting, get_args(Weighting), "'weighting' in [identification]",
                        faults) or "cva"
    limit = n_sites * min(future - 1, past)
    if order > limit:
        faults.add(
            f"'order' in [identification] = {order} exceeds N·min(future − 1, past) = "
            f"{n_sites}·{min(future - 1, past)} = {limit}, the most the block-Hankel data of "
            f"N = {n_sites} sites can identify; lower the order or raise future/past"
        )
    if future < 3 or past < 2:
        faults.add(
            f"[identification] future = {future}, past = {past}: the local second-order models "
            f"(one site each, §5.1) need future ≥ 3 and past ≥ 2"
        )
    prefilter: Any = idt.get("prefilter", defaults["prefilter"])
    if prefilter is False:
        prefilter = None
    elif prefilter is not None:
        if isinstance(prefilter, bool) or not isinstance(prefilter, (int, float)) or not (
            0 < prefilter < 1
        ):
            faults.add(
                f"'prefilter' in [identification] must be false or a low-pass cut-off as a "
                f"fraction of Nyquist, 0 < f < 1, got {prefilter!r}"
            )
            prefilter = None
        else:
            prefilter = float(prefilter)
    identification = IdentificationOptions(order, future, past, weighting, prefilter)

    # --- channel ------------------------------------------------------------------------
    ch = _get_table(data, "channel", faults, _SECTION_KEYS["channel"])
    alpha = _probabilities(ch, "alpha", n_sites, PAPER_ALPHA, faults)
    beta = _probabilities(ch, "beta", n_sites, PAPER_BETA, faults)
    lossy = _choice(ch.get("lossy", "IL"), get_args(LossyChannel), "'lossy' in [channel]",
                    faults) or "IL"
    burst = _get_float(ch, "burst_length", "channel", None, faults)
    if burst is not None:
        if lossy != "GE":
            faults.add(
                f"'burst_length' in [channel] is used only by the Gilbert–Elliott channel; set "
                f"lossy = \"GE\" or remove it (lossy = {lossy!r})"
            )
        elif burst < 1.0:
            faults.add(f"'burst_length' in [channel] must be ≥ 1 step, got {burst}")
    elif lossy == "GE":
        burst = 4.0
    channel = ChannelSpec(alpha, beta, lossy, burst if lossy == "GE" else None)

    # --- noise --------------------------------------------------------------------------
    nz = _get_table(data, "noise", faults, _SECTION_KEYS["noise"])
    r_phi = _r_phi(nz.get("r_phi", dict(_PAPER_R_PHI, include=list(_PAPER_R_PHI["include"]))),
                   faults)
    noise = NoiseSpec(
        r_phi_scaled=r_phi,
        r_q=_get_float(nz, "r_q", "noise", 0.01, faults, nonnegative=True),
        q_q=_get_float(nz, "q_q", "noise", 0.01, faults, nonnegative=True),
        r_phi_multipliers=_r_phi_multipliers(nz.get("r_phi_multipliers"), n_sites, faults),
    )

    # --- vehicles -----------------------------------------------------------------------
    vh = _get_table(data, "vehicles", faults, _SECTION_KEYS["vehicles"])
    vehicle_u_max = _get_float(vh, "u_max", "vehicles", None, faults, positive=True)

    start_time = _start_time(data.get("start_time"), faults)
    geo_origin = _geo_origin(data.get("geo_origin"), faults)

    faults.raise_if_any()
    return Recipe(
        name=name, origin=origin, dataset=dataset, split=split, n_sites=n_sites,
        projector=projector, identification=identification, controllers=tuple(controllers),
        channel=channel, noise=noise, seed=seed, common_random_numbers=crn,
        record_field=record_field, description=description, vehicle_u_max=vehicle_u_max,
        start_time=start_time, geo_origin=geo_origin,
    )


def _r_phi_multipliers(value: Any, n_sites: int, faults: _Faults) -> tuple[float, ...] | None:
    """``[noise] r_phi_multipliers``: one finite multiplier > 0 per vehicle, or absent."""
    if value is None:
        return None
    where = "'r_phi_multipliers' in [noise]"
    if not isinstance(value, list) or not value:
        faults.add(f"{where} must be a list of {n_sites} numbers (one per vehicle), got {value!r}")
        return None
    bad = [v for v in value if isinstance(v, bool) or not isinstance(v, (int, float))
           or not (math.isfinite(v) and v > 0)]
    if bad:
        faults.add(f"{where}: {bad[0]!r} is not a finite multiplier > 0")
        return None
    if len(value) != n_sites:
        faults.add(f"{where} has {len(value)} values but n_sites = {n_sites}; give one "
                   "multiplier per vehicle")
        return None
    return tuple(float(v) for v in value)


def _geo_origin(value: Any, faults: _Faults) -> tuple[float, float] | None:
    if value is None:
        return None
    ok = isinstance(value, dict) and set(value) == {"lat", "lon"} and all(
        not isinstance(v, bool) and isinstance(v, (int, float)) and math.isfinite(v)
        for v in value.values())
    if not ok or not (-90 <= value["lat"] <= 90 and -180 <= value["lon"] <= 360):
        faults.add(f"top-level 'geo_origin' must be {{ lat = DEG, lon = DEG }} (the latitude and "
                   f"longitude of x = y = 0), got {value!r}")
        return None
    return (float(value["lat"]), float(value["lon"]))


#: Earth radius of the loader's equirectangular projection (km)
_EARTH_RADIUS_KM = 6371.0088  # IUGG mean radius (recorders.ensembles.loader)


def mission_geo_origin(recipe: Recipe, ensemble_attrs: Mapping[str, Any], *,
                       length_units: str, extent_y: float | None = None) -> dict[str, Any]:
    """``{"geo_origin": {lat, lon, lat0}}`` for a mission's configuration, or ``{}``.

    From the recipe's ``geo_origin`` (``lat0`` then the middle latitude of ``extent_y`` km north
    of it), else from a CF ensemble file's lon/lat (the loader's ``lat_origin``, ``lon_origin``,
    ``lat0``). Only grids in km are geo-referenced.
    """
    if str(length_units).strip().lower() != "km":
        return {}
    if recipe.geo_origin is not None:
        lat, lon = recipe.geo_origin
        lat0 = lat + (math.degrees(0.5 * extent_y / _EARTH_RADIUS_KM) if extent_y else 0.0)
        return {"geo_origin": {"lat": lat, "lon": lon, "lat0": lat0}}
    try:
        lat, lon, lat0 = (float(ensemble_attrs[k]) for k in ("lat_origin", "lon_origin", "lat0"))
    except (KeyError, TypeError, ValueError):
        return {}
    return {"geo_origin": {"lat": lat, "lon": lon, "lat0": lat0}}


def _canonical_utc(ns: int) -> str:
    from datetime import datetime, timedelta, timezone

    seconds, rest = divmod(int(ns), 1_000_000_000)
    when = datetime(1970, 1, 1, tzinfo=timezone.utc) + timedelta(seconds=seconds,
                                                                 microseconds=rest // 1000)
    frac = f".{when.microsecond:06d}" if when.microsecond else ""
    return when.strftime("%Y-%m-%dT%H:%M:%S") + frac + "Z"


def _start_time(value: Any, faults: _Faults) -> str | None:
    """The top-level ``start_time`` (a TOML date-time or ISO-8601 text, with an offset)."""
    from pursuit_replay.schema import parse_start_time

    if value is None:
        return None
    try:
        return _canonical_utc(parse_start_time(value))
    except ValueError as exc:
        faults.add(f"top-level 'start_time': {exc}")
        return None


#: Seconds per unit of an ensemble's ``time_units`` (units not listed: no real time, 1).
_TIME_UNIT_S = {"s": 1.0, "sec": 1.0, "seconds": 1.0, "min": 60.0, "minutes": 60.0,
                "h": 3600.0, "hours": 3600.0, "d": 86400.0, "days": 86400.0}


def mission_time_origin(recipe: Recipe, ensemble_attrs: Mapping[str, Any]) -> dict[str, Any]:
    """``start_time`` and ``time_unit_s`` for a mission's configuration (its log times).

    The recipe's ``start_time`` wins; otherwise the ensemble's first time where its file gives
    dates (the loader's ``time_origin`` attribute of a CF ensemble with a time axis); otherwise
    None. ``time_unit_s`` converts the dataset's ``time_units`` (``dt_s`` is in them) to
    seconds; 1 for a non-dimensional time.
    """
    from pursuit_replay.schema import parse_start_time

    start = recipe.start_time
    origin = ensemble_attrs.get("time_origin")
    if start is None and isinstance(origin, str):
        try:
            start = _canonical_utc(parse_start_time(origin if origin[-1:].isalpha() or "+" in origin[10:]
                                                    else origin + "Z"))
        except (ValueError, IndexError):  # a numeric description of an unusual calendar
            start = None
    unit = _TIME_UNIT_S.get(str(ensemble_attrs.get("time_units", "")).strip().lower(), 1.0)
    return {"start_time": start, "time_unit_s": unit}


def _freeze(value: Any) -> Any:
    if isinstance(value, list):
        return tuple(_freeze(v) for v in value)
    if isinstance(value, dict):
        return tuple(sorted((str(k), _freeze(v)) for k, v in value.items()))
    return value


def _controllers(
    names: Sequence[Any], kind: str, where: str, faults: _Faults
) -> list[str]:
    out: list[str] = []
    for name in names:
        if not isinstance(name, str) or name not in CONTROLLERS:
            close = difflib.get_close_matches(str(name), CONTROLLERS, n=1, cutoff=0.5)
            hint = f" (did you mean '{close[0]}'?)" if close else ""
            faults.add(
                f"{where}: unknown controller {name!r}{hint}; choose from {', '.join(CONTROLLERS)}"
            )
            continue
        if name in out:
            faults.add(f"{where} lists {name!r} twice")
            continue
        if name == "exact" and kind != "chained-mass":
            faults.add(
                f"{where}: 'exact' needs the true system and noise, which only chained-mass has "
                f"(§6.2.2); remove it"
            )
            continue
        out.append(name)
    return out


# ------------------------------------------------------------------------------------------
# Overrides, expansion, seeds
# ------------------------------------------------------------------------------------------


def parse_name_list(text: str, *, option: str) -> list[str]:
    """Split a comma-separated command-line list (``--controllers a,b``)."""
    items = [t.strip() for t in str(text).split(",") if t.strip()]
    if not items:
        raise RecipeError(f"{option}: give a comma-separated list, got {text!r}")
    return items


def parse_float_list(text: str, *, option: str) -> list[float]:
    """Parse a comma-separated list of positive numbers (``--r-phi 0.1,0.82``)."""
    out: list[float] = []
    for item in parse_name_list(text, option=option):
        try:
            v = float(item)
        except ValueError:
            raise RecipeError(f"{option}: {item!r} is not a number") from None
        if not (v > 0 and math.isfinite(v)):
            raise RecipeError(f"{option}: {item!r} must be a positive number")
        out.append(v)
    return out


def apply_overrides(
    recipe: Recipe,
    *,
    instances: int | None = None,
    controllers: Sequence[str] | None = None,
    r_phi: Sequence[float] | None = None,
    seed: int | None = None,
) -> Recipe:
    """The recipe with command-line overrides applied (``--instances K`` keeps the first K
    held-out instances; ``--controllers``, ``--r-phi`` (as Rφ/mean(|G|)²) and ``--seed`` replace
    the recipe's values). Raises :class:`RecipeError` naming the option at fault."""
    faults = _Faults(f"{recipe.origin} (command-line overrides)")
    out = recipe
    if instances is not None:
        if isinstance(instances, bool) or not isinstance(instances, int) or instances < 1:
            faults.add(f"--instances must be a positive integer, got {instances!r}")
        elif instances > len(recipe.split.simulation):
            faults.add(
                f"--instances {instances} exceeds the recipe's {len(recipe.split.simulation)} "
                f"simulation instances; use at most {len(recipe.split.simulation)} or raise "
                f"[split] simulation"
            )
        else:
            out = replace(out, split=replace(out.split,
                                             simulation=recipe.split.simulation[:instances]))
    if controllers is not None:
        names = _controllers(list(controllers), recipe.dataset.kind, "--controllers", faults)
        if not list(controllers):
            faults.add("--controllers: give at least one controller")
        if names:
            out = replace(out, controllers=tuple(names))
    if r_phi is not None:
        values = _r_phi([float(v) for v in r_phi] if len(r_phi) else [], _Faults("--r-phi"))
        if not values:
            faults.add(f"--r-phi: give positive noise levels Rφ/mean(|G|)², got {list(r_phi)}")
        else:
            out = replace(out, noise=replace(out.noise, r_phi_scaled=values))
    if seed is not None:
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            faults.add(f"--seed must be a non-negative integer, got {seed!r}")
        else:
            out = replace(out, seed=seed)
    faults.raise_if_any()
    return out


def controller_channel(recipe: Recipe, controller: str) -> str:
    """The channel model ``controller`` is simulated under in this recipe (§6.1)."""
    ch = CONTROLLER_CHANNEL[controller]
    return recipe.channel.lossy if ch == "lossy" else ch


def mission_seed(
    seed: int, dataset: str, instance: int, controller: str | None = None,
    r_phi_scaled: float | None = None,
) -> int:
    """A mission's seed from the recipe's seed and the mission's identity.

    ``numpy.random.SeedSequence(seed, spawn_key=(crc32(dataset), instance[, crc32(controller),
    crc32(f"{r_phi_scaled:.6g}")]))`` reduced to a 63-bit integer. With common random numbers (the
    default) ``controller`` and ``r_phi_scaled`` are left out, so every controller and noise level
    of one instance sees the same packet-loss and noise streams — the paper's comparison of
    Naïve and All-or-none "subject to the same stochastic packet loss sequence" (§6.2.2).
    The value depends only on the task, never on the order tasks are run in.
    """
    key: list[int] = [zlib.crc32(dataset.encode()), int(instance)]
    if controller is not None:
        key.append(zlib.crc32(controller.encode()))
    if r_phi_scaled is not None:
        key.append(zlib.crc32(f"{r_phi_scaled:.6g}".encode()))
    state = np.random.SeedSequence(int(seed), spawn_key=tuple(key)).generate_state(2, np.uint32)
    return int((int(state[0]) << 31) ^ int(state[1])) & ((1 << 63) - 1)


def mission_count(recipe: Recipe) -> int:
    """``len(expand(recipe))``, without building the tasks."""
    return (len(recipe.noise.r_phi_scaled) * len(recipe.controllers)
            * len(recipe.split.simulation))


def expand(recipe: Recipe) -> list[MissionTask]:
    """All missions of a recipe, ordered by noise level, then controller, then instance.

    ``len(expand(r)) == len(r.noise.r_phi_scaled) * len(r.controllers) * len(r.split.simulation)``.
    """
    tasks: list[MissionTask] = []
    for r in recipe.noise.r_phi_scaled:
        for c in recipe.controllers:
            ch = controller_channel(recipe, c)
            for k in recipe.split.simulation:
                if recipe.common_random_numbers:
                    s = mission_seed(recipe.seed, recipe.name, k)
                else:
                    s = mission_seed(recipe.seed, recipe.name, k, c, r)
                tasks.append(MissionTask(recipe.name, int(k), c, ch, float(r), s))
    return tasks
