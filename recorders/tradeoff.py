"""Deployment trade-off studies: how many vehicles, how good their sensors, how reliable their links (§7).

The paper closes (§7) on "an interesting trade-off space for designing deployments": the number
of vehicles and frontal points along the feature, sensor quality against communication ("if
highly accurate sensors are available, it may not be necessary to set up communication at
all"), cheap sensors in numbers against good ones, heterogeneous fleets. This module turns a
recipe (:mod:`recorders.recipes`) plus a ``[tradeoff]`` table into a *study*: a grid of points,
each an ordinary validated :class:`~recorders.recipes.Recipe` with the point's settings (a
heterogeneous fleet in its ``[noise] r_phi_multipliers``), whose missions (every controller ×
noise level Rφ/mean(|G|)² × held-out instance, §6.2.2) are recorded by one
:class:`~recorders.campaign.Campaign` per point, into the point's own sub-folder of the output
folder, on the sweep machinery (:mod:`recorders.sweep`: process pool or Dask), under one lock
of that folder, and resumed by content (a log is kept only when its configuration, the recipe's
content hash, the design's hash and the point's keys, equals the task's).

Axes (``[tradeoff.axes]`` in the TOML, or ``--axis NAME=v1,v2,…`` on the command line):

``n_sites``
    N, the number of vehicles and FPs along the same reference front (field datasets: the
    projector places them again, identification runs again with order 2N unless
    ``[tradeoff] order`` is set, and every controller is designed again). The chained mass has
    exactly 8 masses, so it refuses this axis unless its only value is 8.
``link_quality``
    q ∈ [0, 1]. ``link_mode = "toward-one"`` (default): α'_j = α_j + q (1 − α_j), likewise β
    (q = 0 the recipe's α, β; q = 1 lossless links). ``link_mode = "uniform"``: α_j = β_j = q.
``burst_length``
    Mean loss-burst length (steps, ≥ 1) of the Gilbert–Elliott channel (``lossy = "GE"``).
``r_phi_multipliers``
    Per-vehicle sensor noise: vehicle j's R_φ is r_φ · m_j, with r_φ the recipe's noise level
    (``R_φ = diag(r_φ m_j)`` in the filter, the controller designs and the sensors; the
    point's recipe carries them as ``[noise] r_phi_multipliers``). A value is
    a number (every vehicle), a list of N numbers, or a string ``"2x0.25 + 6x4"``; a list fixes
    N when ``n_sites`` is not an axis.
``r_q``
    The navigation noise variance R_q (L²), in the vehicles' model, the designs and the sensors.

Where α, β have N_0 values and a point has N ≠ N_0 sites, they are repeated cyclically
(``numpy.resize``). An optional ``[tradeoff.cost]`` table (``vehicle`` = cost of one vehicle,
``sensor`` = ``[[m, cost], …]`` the cost of a sensor of multiplier m) gives every point a fleet
cost, ``N · vehicle + Σ_j sensor(m_j)``, so an analyzer can compare fleets at equal cost.

Every fault of every point (α outside [0, 1], a multiplier list whose length is not N, a non
finite value, an axis the dataset cannot take, a burst length without the GE channel, …) is
refused before anything runs, all listed in one :class:`~pursuit_replay.errors.RecipeError`;
so is a front too short for N sites: after the references are placed, and before any mission,
neighbouring reference FPs must stay at least 2r apart, r being P3b's radius (§6.2.1; two grid
cells), or the sites would share one linear sector and their perturbations would not be
distinct FPs (P1–P6).

Each log's configuration carries the point (keys of
:data:`pursuit_replay.schema.STUDY_CONFIG_FIELDS`): ``axes`` (the names of the keys that vary),
``study_point``, ``n_sites``, ``link_quality``, ``burst_length``, ``r_phi_multipliers``,
``fleet``, ``fleet_cost`` and ``r_q``; ``r_phi`` / ``r_phi_scaled`` stay the base level r_φ.

References
----------
B. Reed and F. Hover, "Oceanographic pursuit: Networked control of multiple vehicles tracking
dynamic ocean features", Methods in Oceanography 10 (2014) 21–43, §6.1, §6.2, §7.
"""

from __future__ import annotations

import copy
import difflib
import hashlib
import json
import math
import os
import re
import time
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, get_args

import numpy as np

from pursuit_replay.errors import RecipeError

from .recipes import (
    MissionTask,
    Recipe,
    apply_overrides,
    builtin_recipes,
    controller_channel,
    mission_seed,
    parse_recipe,
)

__all__ = [
    "AxisName",
    "LinkMode",
    "AXES",
    "StudyPoint",
    "StudyTask",
    "Study",
    "StudyResult",
    "load_study",
    "parse_study",
    "parse_axis_option",
    "parse_sensor_mix",
    "sensor_mix_label",
    "check_front_capacity",
    "run_study",
    "record_study_task",
]

AxisName = Literal["n_sites", "link_quality", "burst_length", "r_phi_multipliers", "r_q"]
LinkMode = Literal["toward-one", "uniform"]
AXES: tuple[str, ...] = get_args(AxisName)

#: P3b's radius r in grid cells (recorders.projector.DEFAULT_R_CELLS): neighbouring reference
#: FPs closer than 2r share one linear sector.
_P3B_R_CELLS = 2.0
_TRADEOFF_KEYS = ("axes", "link_mode", "order", "cost")
_COST_KEYS = ("vehicle", "sensor")


# ------------------------------------------------------------------------------------------
# Values
# ------------------------------------------------------------------------------------------


def _num(v: float) -> str:
    return f"{float(v):.6g}"


def parse_sensor_mix(value: Any, *, where: str) -> float | tuple[float, ...]:
    """A sensor-noise multiplier value: a number, a list, or ``"2x0.25 + 6x4"`` (also ``×``).

    Raises
    ------
    RecipeError
        Not a positive finite number, list or mix string.
    """
    if isinstance(value, bool):
        raise RecipeError(f"{where}: {value!r} is not a noise multiplier")
    if isinstance(value, (int, float)):
        v = float(value)
        if not (math.isfinite(v) and v > 0):
            raise RecipeError(f"{where}: multiplier {value!r} must be a finite number > 0")
        return v
    if isinstance(value, str):
        terms = [t.strip() for t in value.replace("×", "x").split("+") if t.strip()]
        out: list[float] = []
        for term in terms:
            m = re.fullmatch(r"(?:(\d+)\s*[xX*]\s*)?([0-9.eE+-]+)", term)
            if m is None:
                raise RecipeError(
                    f"{where}: {term!r} in {value!r} is not 'COUNTxMULTIPLIER' (e.g. '2x0.25 + 6x4')"
                )
            count = int(m.group(1) or 1)
            try:
                v = float(m.group(2))
            except ValueError:
                raise RecipeError(f"{where}: {m.group(2)!r} in {value!r} is not a number") from None
            if count < 1 or not (math.isfinite(v) and v > 0):
                raise RecipeError(f"{where}: {term!r} needs a count ≥ 1 and a finite multiplier > 0")
            out += [v] * count
        if not out:
            raise RecipeError(f"{where}: empty multiplier mix {value!r}")
        if len(terms) == 1 and re.fullmatch(r"[0-9.eE+-]+", terms[0]):
            return out[0]  # a bare number: every vehicle
        return tuple(out)
    if isinstance(value, (list, tuple)):
        if not value:
            raise RecipeError(f"{where}: an empty list of multipliers")
        vals = []
        for v in value:
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (
                math.isfinite(v) and v > 0
            ):
                raise RecipeError(f"{where}: multiplier {v!r} in {list(value)!r} must be a finite "
                                  f"number > 0")
            vals.append(float(v))
        return tuple(vals)
    raise RecipeError(f"{where}: {value!r} is not a multiplier, a list or a mix string")


def sensor_mix_label(multipliers: Sequence[float]) -> str:
    """``"2×0.25 + 6×4"``: runs of equal multipliers, in vehicle order."""
    runs: list[list[Any]] = []
    for v in multipliers:
        if runs and runs[-1][1] == v:
            runs[-1][0] += 1
        else:
            runs.append([1, v])
    return " + ".join(f"{k}×{_num(v)}" for k, v in runs)


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9.+-]+", "", text.replace("×", "x").replace(" ", ""))


def _check_axis_values(name: str, values: Sequence[Any], where: str) -> list[Any]:
    """One axis' values validated (types and ranges that need no recipe)."""
    if name not in AXES:
        close = difflib.get_close_matches(str(name), AXES, n=1, cutoff=0.5)
        hint = f" (did you mean '{close[0]}'?)" if close else ""
        raise RecipeError(f"{where}: unknown axis {name!r}{hint}; axes: {', '.join(AXES)}")
    if not isinstance(values, (list, tuple)) or not values:
        raise RecipeError(f"{where}: axis {name!r} needs a non-empty list of values, got {values!r}")
    out: list[Any] = []
    for v in values:
        if name == "r_phi_multipliers":
            out.append(parse_sensor_mix(v, where=f"{where} {name}"))
            continue
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise RecipeError(f"{where}: {name} value {v!r} must be a finite number")
        if name == "n_sites":
            if int(v) != v or v < 1:
                raise RecipeError(f"{where}: n_sites value {v!r} must be a positive integer")
            out.append(int(v))
        elif name == "link_quality":
            if not 0.0 <= v <= 1.0:
                raise RecipeError(
                    f"{where}: link_quality {v!r} lies outside [0, 1] (0: the recipe's α, β; "
                    f"1: lossless links)"
                )
            out.append(float(v))
        elif name == "burst_length":
            if v < 1:
                raise RecipeError(f"{where}: burst_length {v!r} must be ≥ 1 step")
            out.append(float(v))
        else:  # r_q
            if v < 0:
                raise RecipeError(f"{where}: r_q {v!r} must be a variance ≥ 0")
            out.append(float(v))
    keys = [json.dumps(v) for v in out]
    dup = sorted({k for k in keys if keys.count(k) > 1})
    if dup:
        raise RecipeError(f"{where}: axis {name!r} lists {', '.join(dup)} more than once")
    return out


def parse_axis_option(text: str) -> tuple[str, list[Any]]:
    """``--axis NAME=v1,v2,…`` as (name, values); a sensor mix is ``2x0.25+6x4``."""
    if "=" not in text:
        raise RecipeError(f"--axis {text!r}: write NAME=v1,v2,… (axes: {', '.join(AXES)})")
    name, _, rest = text.partition("=")
    name = name.strip()
    items = [t.strip() for t in rest.split(",") if t.strip()]
    if not items:
        raise RecipeError(f"--axis {text!r}: give at least one value after '='")
    values: list[Any] = []
    for item in items:
        if name == "r_phi_multipliers":
            values.append(item)
            continue
        try:
            values.append(float(item))
        except ValueError:
            raise RecipeError(f"--axis {name}: {item!r} is not a number") from None
    return name, _check_axis_values(name, values, f"--axis {name}")


# ------------------------------------------------------------------------------------------
# The study
# ------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class StudyPoint:
    """One grid point of a study: a validated recipe and the point's axis values.

    ``values`` are the axis values in axis order (a sensor mix as its tuple of N multipliers);
    ``r_phi_multipliers`` is ``None`` for a fleet of identical sensors given by no axis.
    """

    id: str
    recipe: Recipe
    axes: tuple[str, ...]
    values: tuple[Any, ...]
    link_quality: float | None
    r_phi_multipliers: tuple[float, ...] | None
    fleet_cost: float | None
    link_mode: str = "toward-one"

    @property
    def fleet(self) -> str:
        """The sensor mix's label (``"8×1"`` for the recipe's homogeneous fleet)."""
        m = self.r_phi_multipliers or (1.0,) * self.recipe.n_sites
        return sensor_mix_label(m)

    def config_keys(self) -> dict[str, Any]:
        """The study keys written into every log's configuration (STUDY_CONFIG_FIELDS)."""
        r = self.recipe
        return {
            "axes": list(self.axes),
            "study_point": self.id,
            "n_sites": r.n_sites,
            "link_quality": self.link_quality,
            "link_mode": None if self.link_quality is None else self.link_mode,
            "burst_length": r.channel.burst_length,
            "r_phi_multipliers": (None if self.r_phi_multipliers is None
                                  else [float(v) for v in self.r_phi_multipliers]),
            "fleet": self.fleet,
            "fleet_cost": self.fleet_cost,
            "r_q": r.noise.r_q,
        }


@dataclass(frozen=True)
class StudyTask(MissionTask):
    """One mission of a study: a :class:`recorders.recipes.MissionTask` of one grid point."""

    point: str = ""

    @property
    def filename(self) -> str:
        """The log's path: the point's folder, then the sweep's layout
        (:attr:`recorders.recipes.MissionTask.filename`), so no two tasks share a file."""
        return f"{self.point}/{super().filename}"


@dataclass(frozen=True)
class Study:
    """A validated trade-off study: the base recipe, its axes and every grid point."""

    name: str
    origin: str
    base: Recipe
    axes: tuple[tuple[str, tuple[Any, ...]], ...]
    points: tuple[StudyPoint, ...]
    link_mode: str = "toward-one"
    vehicle_cost: float | None = None
    sensor_cost: tuple[tuple[float, float], ...] | None = None

    @property
    def axis_names(self) -> tuple[str, ...]:
        return tuple(a for a, _ in self.axes)

    def point(self, point_id: str) -> StudyPoint:
        for p in self.points:
            if p.id == point_id:
                return p
        raise KeyError(point_id)

    def tasks(self) -> list[StudyTask]:
        """Every mission: point, then noise level, controller, instance."""
        out: list[StudyTask] = []
        for p in self.points:
            r = p.recipe
            for rp in r.noise.r_phi_scaled:
                for c in r.controllers:
                    ch = controller_channel(r, c)
                    for k in r.split.simulation:
                        if r.common_random_numbers:
                            s = mission_seed(r.seed, r.name, k)
                        else:
                            s = mission_seed(r.seed, f"{r.name}/{p.id}", k, c, rp)
                        out.append(StudyTask(r.name, int(k), c, ch, float(rp), s, point=p.id))
        return out

    def describe(self) -> str:
        dims = " × ".join(f"{a} ({len(v)})" for a, v in self.axes) or "no axis"
        b = self.base
        return (f"{self.name}: {len(self.points)} points = {dims}; each {len(b.noise.r_phi_scaled)} "
                f"noise levels × {len(b.controllers)} controllers × {len(b.split.simulation)} "
                f"instances; {len(self.tasks())} missions")


def _read_toml(source: str | os.PathLike[str]) -> tuple[dict[str, Any], str, Path]:
    text = os.fspath(source)
    builtins = builtin_recipes()
    if text in builtins and not Path(text).exists():
        path, origin = builtins[text], f"builtin:{text}"
    else:
        path, origin = Path(text), text
        if not path.is_file():
            studies = [n for n in builtins if n.startswith("tradeoff-")]
            close = difflib.get_close_matches(text, studies, n=1)
            hint = f" (did you mean '{close[0]}'?)" if close else ""
            raise RecipeError(f"{text}: no such study file and no built-in study of that name"
                              f"{hint}; built-in studies: {', '.join(studies)}")
    try:
        with open(path, "rb") as f:
            return tomllib.load(f), origin, path.parent
    except tomllib.TOMLDecodeError as exc:
        raise RecipeError(f"{origin}: not valid TOML: {exc}") from None


def load_study(
    source: str | os.PathLike[str],
    *,
    axes: Sequence[tuple[str, Sequence[Any]]] = (),
    instances: int | None = None,
    controllers: Sequence[str] | None = None,
    r_phi: Sequence[float] | None = None,
    seed: int | None = None,
) -> Study:
    """Load and validate a study: a built-in name (``tradeoff-chained-mass``, …) or a TOML file.

    ``axes`` (from ``--axis``) replace or add axes of the file's ``[tradeoff.axes]``; the other
    options are :func:`recorders.recipes.apply_overrides`' and apply to every point.
    """
    data, origin, base_dir = _read_toml(source)
    return parse_study(data, origin=origin, base_dir=base_dir, axes=axes, instances=instances,
                       controllers=controllers, r_phi=r_phi, seed=seed)


def _cost_table(table: Any, origin: str) -> tuple[float | None, tuple[tuple[float, float], ...] | None]:
    if table is None:
        return None, None
    if not isinstance(table, dict):
        raise RecipeError(f"{origin}: [tradeoff.cost] must be a table, got {table!r}")
    unknown = [k for k in table if k not in _COST_KEYS]
    if unknown:
        raise RecipeError(f"{origin}: unknown key(s) {unknown} in [tradeoff.cost]; allowed: "
                          f"{', '.join(_COST_KEYS)}")
    vehicle = table.get("vehicle", 0.0)
    if isinstance(vehicle, bool) or not isinstance(vehicle, (int, float)) or not (
        math.isfinite(vehicle) and vehicle >= 0
    ):
        raise RecipeError(f"{origin}: 'vehicle' in [tradeoff.cost] must be a finite cost ≥ 0, "
                          f"got {vehicle!r}")
    sensor = table.get("sensor", [])
    pairs: list[tuple[float, float]] = []
    if not isinstance(sensor, list):
        raise RecipeError(f"{origin}: 'sensor' in [tradeoff.cost] must be [[multiplier, cost], …]")
    for item in sensor:
        if (not isinstance(item, list) or len(item) != 2
                or any(isinstance(v, bool) or not isinstance(v, (int, float))
                       or not math.isfinite(v) for v in item)
                or item[0] <= 0 or item[1] < 0):
            raise RecipeError(f"{origin}: 'sensor' in [tradeoff.cost]: {item!r} is not "
                              f"[multiplier > 0, cost ≥ 0]")
        pairs.append((float(item[0]), float(item[1])))
    return float(vehicle), tuple(sorted(pairs))


def parse_study(
    data: Mapping[str, Any],
    *,
    origin: str = "<study>",
    base_dir: str | os.PathLike[str] | None = None,
    axes: Sequence[tuple[str, Sequence[Any]]] = (),
    instances: int | None = None,
    controllers: Sequence[str] | None = None,
    r_phi: Sequence[float] | None = None,
    seed: int | None = None,
) -> Study:
    """Validate a study given as a parsed TOML document (a recipe plus ``[tradeoff]``).

    Raises
    ------
    RecipeError
        Every fault of every point, one per line, each naming the point and the key.
    """
    if not isinstance(data, Mapping):
        raise RecipeError(f"{origin}: a study must be a TOML table")
    data = copy.deepcopy(dict(data))
    trade = data.pop("tradeoff", {})
    if not isinstance(trade, dict):
        raise RecipeError(f"{origin}: 'tradeoff' must be a table ([tradeoff]), got {trade!r}")
    unknown = [k for k in trade if k not in _TRADEOFF_KEYS]
    if unknown:
        raise RecipeError(f"{origin}: unknown key(s) {unknown} in [tradeoff]; allowed: "
                          f"{', '.join(_TRADEOFF_KEYS)}")
    base = parse_recipe(data, origin=origin, base_dir=base_dir)
    base = apply_overrides(base, instances=instances, controllers=controllers, r_phi=r_phi,
                           seed=seed)
    link_mode = trade.get("link_mode", "toward-one")
    if link_mode not in get_args(LinkMode):
        raise RecipeError(f"{origin}: 'link_mode' in [tradeoff] must be one of "
                          f"{', '.join(get_args(LinkMode))}, got {link_mode!r}")
    order = trade.get("order", None)
    if order is not None and (isinstance(order, bool) or not isinstance(order, int) or order < 1):
        raise RecipeError(f"{origin}: 'order' in [tradeoff] must be a positive integer (default: "
                          f"2N at every point whose N differs from the recipe's), got {order!r}")
    vehicle_cost, sensor_cost = _cost_table(trade.get("cost"), origin)

    table = trade.get("axes", {})
    if not isinstance(table, dict):
        raise RecipeError(f"{origin}: [tradeoff.axes] must be a table of NAME = [values]")
    spec: dict[str, list[Any]] = {}
    for name, values in table.items():
        spec[name] = _check_axis_values(name, values, f"{origin} [tradeoff.axes]")
    for name, values in axes:
        spec[name] = _check_axis_values(name, list(values), f"--axis {name}")
    ordered = [(a, tuple(spec[a])) for a in AXES if a in spec]
    if not ordered:
        raise RecipeError(f"{origin}: a study needs at least one axis in [tradeoff.axes] or "
                          f"--axis NAME=v1,v2 (axes: {', '.join(AXES)})")

    import itertools

    points: list[StudyPoint] = []
    faults: list[str] = []
    names = [a for a, _ in ordered]
    for combo in itertools.product(*(v for _, v in ordered)):
        values = dict(zip(names, combo))
        pid = "_".join(f"{a}-{_value_slug(v)}" for a, v in values.items())
        try:
            points.append(_point(data, base, values, pid, origin=origin, base_dir=base_dir,
                                 order=order, link_mode=link_mode, vehicle_cost=vehicle_cost,
                                 sensor_cost=sensor_cost, overrides=dict(
                                     instances=instances, controllers=controllers, r_phi=r_phi,
                                     seed=seed)))
        except RecipeError as exc:
            items = getattr(exc, "faults", None) or (str(exc).split(": ", 1)[-1],)
            faults += [f"point {pid}: {m}" for m in items]
    if faults:
        if len(faults) == 1:
            exc = RecipeError(f"{origin}: {faults[0]}")
        else:
            lines = "\n".join(f"  - {m}" for m in faults)
            exc = RecipeError(f"{origin}: {len(faults)} problems:\n{lines}")
        exc.faults = tuple(faults)  # type: ignore[attr-defined]
        raise exc
    name = base.name
    if origin.startswith("builtin:"):
        name = origin.split(":", 1)[1]
    elif base_dir is not None and origin not in ("<study>",):
        name = Path(origin).stem
    return Study(name=name, origin=origin, base=base, axes=tuple(ordered), points=tuple(points),
                 link_mode=link_mode, vehicle_cost=vehicle_cost, sensor_cost=sensor_cost)


def _value_slug(v: Any) -> str:
    if isinstance(v, tuple):
        return _slug(sensor_mix_label(v).replace("×", "x"))
    return _slug(_num(v))


def _point(
    data: dict[str, Any], base: Recipe, values: dict[str, Any], pid: str, *, origin: str,
    base_dir: Any, order: int | None, link_mode: str, vehicle_cost: float | None,
    sensor_cost: tuple[tuple[float, float], ...] | None, overrides: dict[str, Any],
) -> StudyPoint:
    where = f"{origin} [point {pid}]"
    faults: list[str] = []
    d = copy.deepcopy(data)
    mix = values.get("r_phi_multipliers")
    n0 = base.n_sites
    if "n_sites" in values:
        n = int(values["n_sites"])
    elif isinstance(mix, tuple) and base.dataset.kind != "chained-mass":
        n = len(mix)  # a field dataset's fleet of len(mix) vehicles
    else:
        n = n0
    if base.dataset.kind == "chained-mass" and n != 8:
        raise RecipeError(
            f"{where}: n_sites = {n}, but the chained mass has exactly 8 masses (§5.1): n_sites "
            f"is an axis of field datasets (and a multiplier list on the chained mass needs 8 "
            f"values)"
        )
    if isinstance(mix, tuple) and len(mix) != n:
        faults.append(f"r_phi_multipliers {list(mix)} has {len(mix)} values but n_sites = {n}; "
                      f"give one multiplier per vehicle (or one number for all)")
    d["n_sites"] = n
    ident = dict(d.get("identification", {}))
    if order is not None:
        ident["order"] = order
    elif n != n0:
        ident["order"] = 2 * n  # §5.1: order 2N
    d["identification"] = ident
    chan = dict(d.get("channel", {}))
    alpha = np.resize(np.asarray(base.channel.alpha, float), n)
    beta = np.resize(np.asarray(base.channel.beta, float), n)
    q = values.get("link_quality")
    if q is not None:
        if link_mode == "uniform":
            alpha = np.full(n, q)
            beta = np.full(n, q)
        else:
            # 1 − (1 − q)(1 − α): exactly 1 at q = 1, exactly α at q = 0
            alpha = 1.0 - (1.0 - q) * (1.0 - alpha)
            beta = 1.0 - (1.0 - q) * (1.0 - beta)
    chan["alpha"] = [float(f"{v:.12g}") for v in alpha]
    chan["beta"] = [float(f"{v:.12g}") for v in beta]
    if "burst_length" in values:
        chan["burst_length"] = float(values["burst_length"])
    d["channel"] = chan
    multipliers: tuple[float, ...] | None = None
    if isinstance(mix, tuple):
        multipliers = mix
    elif mix is not None:
        multipliers = (float(mix),) * n
    noise = dict(d.get("noise", {}))
    if "r_q" in values:
        noise["r_q"] = float(values["r_q"])
    if multipliers is not None and len(multipliers) == n:  # (a wrong length is a fault above)
        noise["r_phi_multipliers"] = list(multipliers)
    d["noise"] = noise
    try:
        recipe = parse_recipe(d, origin=where, base_dir=base_dir)
        recipe = apply_overrides(recipe, **overrides)
    except RecipeError as exc:
        faults += list(getattr(exc, "faults", None) or (str(exc).split(": ", 1)[-1],))
        recipe = None  # type: ignore[assignment]
    cost = None
    if sensor_cost is not None or vehicle_cost:
        known = dict(sensor_cost or ())
        ms = multipliers or (1.0,) * n
        missing = sorted({m for m in ms if not any(math.isclose(m, k, rel_tol=1e-9) for k in known)})
        if sensor_cost and missing:
            faults.append(f"[tradeoff.cost] has no sensor cost for multiplier(s) "
                          f"{', '.join(_num(m) for m in missing)}; add [m, cost] pairs")
        else:
            total = n * float(vehicle_cost or 0.0)
            for m in ms:
                total += next((c for k, c in known.items() if math.isclose(m, k, rel_tol=1e-9)), 0.0)
            cost = float(total)
    if faults:
        exc = RecipeError(f"{where}: " + "; ".join(faults))
        exc.faults = tuple(faults)  # type: ignore[attr-defined]
        raise exc
    return StudyPoint(id=pid, recipe=recipe, axes=tuple(values), values=tuple(values.values()),
                      link_quality=None if q is None else float(q), r_phi_multipliers=multipliers,
                      fleet_cost=cost, link_mode=link_mode)


# ------------------------------------------------------------------------------------------
# Before anything runs: the scenarios and the front's capacity
# ------------------------------------------------------------------------------------------


def _grid_spacing(sset: Any) -> float | None:
    x, y = getattr(sset, "grid_x", None), getattr(sset, "grid_y", None)
    if x is None or y is None:  # a set without its grid at hand: the source's
        src = getattr(sset, "source", None)
        try:
            x = np.asarray(src["x"].values, float)
            y = np.asarray(src["y"].values, float)
        except Exception:  # noqa: BLE001 - the chained mass has no grid
            return None
    x, y = np.asarray(x, float), np.asarray(y, float)
    hx = float(np.median(np.abs(np.diff(x)))) if x.size > 1 else 0.0
    hy = float(np.median(np.abs(np.diff(y)))) if y.size > 1 else 0.0
    return max(hx, hy) or None


def check_front_capacity(sset: Any, *, r_cells: float = _P3B_R_CELLS) -> str | None:
    """Why the front cannot hold the scenario set's N sites, or None when it can.

    Neighbouring reference FPs p̄_j, p̄_{j+1} must stay at least 2r apart at every step, r
    being P3b's radius (``r_cells`` grid cells, §6.2.1): closer sites share one linear sector
    and their perturbations are not distinct FPs. The front's length L(t) is estimated from
    the equal-arc-length placement (sites at (k + ½) L / N): L ≈ N/(N − 1) Σ_j |p̄_{j+1} − p̄_j|.
    """
    h = _grid_spacing(sset)
    p = np.asarray(sset.p_bar, float)
    n = p.shape[1]
    if h is None or n < 2:
        return None
    gaps = np.linalg.norm(np.diff(p, axis=1), axis=-1)  # (T, N-1)
    need = 2.0 * r_cells * h
    closest = float(gaps.min())
    if closest >= need:
        return None
    length = float((gaps.sum(axis=1) * n / (n - 1)).min())
    cap = max(1, int(length // need))
    units = getattr(sset, "length_units", "")
    t, j = np.unravel_index(int(np.argmin(gaps)), gaps.shape)
    return (f"n_sites = {n}: reference FPs {j} and {j + 1} come within {closest:.4g} {units} of "
            f"each other (step {t}), closer than 2r = {need:.4g} {units} (P3b's radius r = "
            f"{r_cells:g} grid cells of {h:.4g} {units}); the front (≈ {length:.4g} {units} at "
            f"its shortest) holds at most {cap} sites")


def _preflight(study: Study, state: _StudyState) -> None:
    """Refuse the study, before any mission runs, when a front cannot hold a point's sites."""
    faults: list[str] = []
    seen: set[int] = set()
    for p in study.points:
        sset = state.scenario_set(p)
        if id(sset) in seen:
            continue
        seen.add(id(sset))
        why = check_front_capacity(sset)
        if why:
            faults.append(f"point {p.id}: {why}")
    if faults:
        lines = "\n".join(f"  - {m}" for m in faults)
        raise RecipeError(f"{study.origin}: the front cannot hold these fleets (nothing was "
                          f"run):\n{lines}" if len(faults) > 1 else
                          f"{study.origin}: {faults[0]} (nothing was run)")


# ------------------------------------------------------------------------------------------
# The points' campaigns
# ------------------------------------------------------------------------------------------


class _StudyState:
    """A process's view of a study: one :class:`~recorders.campaign.Campaign` per point (its
    recipe, its study keys as static configuration), points with equal scenario keys sharing
    one ScenarioSet (they differ only in links, sensors or noise)."""

    def __init__(self, study: Study, scenarios: Mapping[str, Any] | None = None, *,
                 progress: bool = False) -> None:
        self.study = study
        self._ssets: dict[str, Any] = dict(scenarios or {})  # by scenario key
        self._keys: dict[str, str] = {}
        self._campaigns: dict[str, Any] = {}
        self._progress = bool(progress)

    def scenario_key(self, point: StudyPoint) -> str:
        key = self._keys.get(point.id)
        if key is None:
            from .scenarios import scenario_key

            key = self._keys[point.id] = scenario_key(point.recipe)
        return key

    def scenario_set(self, point: StudyPoint) -> Any:
        """The point's ScenarioSet (built, or loaded from the on-disk cache, once per key)."""
        key = self.scenario_key(point)
        sset = self._ssets.get(key)
        if sset is None:
            from .scenarios import build_scenarios

            sset = self._ssets[key] = build_scenarios(point.recipe, instances=(),
                                                      progress=self._progress)
        return sset

    def scenario_sets(self) -> dict[str, Any]:
        return dict(self._ssets)

    def campaign(self, point_id: str) -> Any:
        """The point's Campaign: every log it writes carries the point's study keys."""
        c = self._campaigns.get(point_id)
        if c is None:
            from .campaign import Campaign

            point = self.study.point(point_id)
            c = self._campaigns[point_id] = Campaign(
                point.recipe, scenarios=self.scenario_set(point), config=point.config_keys())
        return c


def _study_setup(study: Study, scenarios: Mapping[str, Any] | None = None) -> _StudyState:
    """Worker setup (:class:`recorders.sweep.WorkerSetup`): the study's campaigns, made lazily."""
    return _StudyState(study, scenarios)


def record_study_task(task: StudyTask, state: _StudyState, out_dir: str | os.PathLike[str]) -> Path:
    """Fly one mission of a study point and record it to ``out_dir / task.filename``.

    The point's recipe gives α, β, R_q, the burst length, N and the per-vehicle R_φ = r_φ · m_j
    of the sensors and of the design (:meth:`recorders.campaign.Campaign.record`). A mission
    that raises leaves a closed log with status ``failed``, and the exception propagates.
    """
    path, _ = state.campaign(task.point).record(task, out_dir)
    return path


def _study_chunk(state: _StudyState, tasks: Sequence[StudyTask], out_dir: Path) -> list[Any]:
    """Record every mission of a chunk (one point and controller): ``Campaign.run_tasks``."""
    outcomes: list[Any] = []
    for pid in dict.fromkeys(t.point for t in tasks):
        outcomes += state.campaign(pid).run_tasks([t for t in tasks if t.point == pid], out_dir)
    return outcomes


# ------------------------------------------------------------------------------------------
# The study run
# ------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class StudyResult:
    """What :func:`run_study` did: missions kept, recorded, stale and failed; the log folder."""

    out_dir: Path
    study: str
    n_points: int
    n_tasks: int
    n_kept: int
    n_recorded: int
    failures: tuple[Any, ...]
    workers: int
    scheduler: str | None
    elapsed_s: float
    n_stale: int = 0

    def summary(self) -> str:
        where = f"Dask at {self.scheduler}" if self.scheduler else f"{self.workers} worker(s)"
        stale = (f" ({self.n_stale} stale logs of another configuration rerecorded)"
                 if self.n_stale else "")
        text = (f"tradeoff {self.study}: {self.n_points} points, {self.n_tasks} missions: "
                f"{self.n_kept} already complete, {self.n_recorded} recorded{stale}, "
                f"{len(self.failures)} failed or lost, in {self.elapsed_s:.1f} s on {where}; logs "
                f"in {self.out_dir}")
        for o in self.failures[:5]:
            text += f"\n  {o.status}: {o.name}: {o.error}"
        if len(self.failures) > 5:
            text += f"\n  … and {len(self.failures) - 5} more"
        return text


def _study_key(study: Study) -> str:
    blob = json.dumps([p.recipe.to_dict() for p in study.points]
                      + [p.config_keys() for p in study.points], sort_keys=True, default=str)
    return "tradeoff-" + hashlib.sha256(blob.encode()).hexdigest()[:16]


def run_study(
    study: Study,
    *,
    out_dir: str | os.PathLike[str],
    workers: int | None = None,
    scheduler: str | None = None,
    progress: bool = True,
    in_process: bool = False,
) -> StudyResult:
    """Record every mission of a study that has no matching complete log yet in ``out_dir``.

    Each point is a :class:`~recorders.campaign.Campaign` of its recipe, whose logs go to the
    point's own folder (``out_dir / point id / …``) and carry the point's study keys. Under one
    lock of ``out_dir`` (:func:`recorders.campaign.lock_folder`), the scenarios of every point
    are built first (or loaded from the on-disk cache) and the front's capacity is checked
    (:func:`check_front_capacity`) — a point that fails refuses the whole study before any
    mission runs. Then each point's logs are checked by content
    (:meth:`~recorders.campaign.Campaign.plan`: a log of another configuration — a recipe edit,
    another point's keys — is stale), and the missions to record are batched per (point,
    controller) (:func:`recorders.sweep.plan_chunks`: a chunk's noise levels flown as one batch)
    and run by
    :func:`recorders.sweep.run_chunks` on a local process pool or a Dask scheduler. Run it
    again to resume.

    Raises
    ------
    RecipeError
        A front too short for a point's N, bad worker count, an unreachable scheduler.
    """
    from . import sweep
    from .campaign import check_out_dir, lock_folder

    if workers is not None and (isinstance(workers, bool) or int(workers) < 1):
        raise RecipeError(f"workers must be a positive integer, got {workers!r}")
    n_workers = 0 if scheduler is not None else (
        sweep.default_workers() if workers is None else int(workers))
    out = check_out_dir(out_dir).resolve()
    if scheduler is None and not in_process:
        sweep.worker_context()
    with lock_folder(out, command="tradeoff"):
        state = _StudyState(study, progress=progress)
        tasks = study.tasks()
        # every point's scenarios, from the cache when they are there: the capacity check needs
        # the references, and the pool's workers then only load the cache
        _preflight(study, state)
        by_point: dict[str, list[StudyTask]] = {}
        for t in tasks:
            by_point.setdefault(t.point, []).append(t)
        todo: list[StudyTask] = []
        n_kept = n_stale = 0
        for pid, point_tasks in by_point.items():
            plan = state.campaign(pid).plan(out, point_tasks, progress=progress)
            todo += plan.todo
            n_kept += plan.kept
            n_stale += plan.stale
        need: dict[str, set[int]] = {}
        for t in todo:
            need.setdefault(t.point, set()).add(int(t.instance))
        for pid, ks in need.items():  # every instance's truth in the cache before workers start
            state.campaign(pid).scenario_set(instances=sorted(ks))
        t0 = time.perf_counter()
        outcomes: list[Any] = []
        if todo:
            key = _study_key(study)
            chunks = sweep.plan_chunks(
                todo, key=lambda t: (t.point, t.controller),
                name=lambda t: t.filename, workers=max(1, n_workers),
            )
            by_name = {t.filename: t for t in todo}

            def still_missing(c: Any) -> Any:
                left = state.campaign(c.key[0]).plan(out, [by_name[n] for n in c.names]).todo
                return sweep.Chunk(c.key, tuple(left), tuple(t.filename for t in left)) if left else None

            setup_args: tuple[Any, ...] = (
                (study, state.scenario_sets()) if in_process else (study,))
            # in this process too, one BLAS thread: the pool's setting (its logs are then the
            # same bytes), and a threaded BLAS only slows matrices of this size down
            from threadpoolctl import threadpool_limits

            limit = threadpool_limits(limits=1, user_api="blas") if in_process else None
            try:
                outcomes = sweep.run_chunks(
                    chunks, setup=sweep.WorkerSetup(_study_setup, setup_args, key),
                    chunk_function=_study_chunk, out_dir=out, workers=n_workers or None,
                    scheduler=scheduler, progress=progress, desc=f"tradeoff {study.name}",
                    still_missing=still_missing, in_process=in_process,
                )
            finally:
                if limit is not None:
                    limit.restore_original_limits()
        elapsed = time.perf_counter() - t0
    failures = tuple(sorted((o for o in outcomes if o.status != "complete"), key=lambda o: o.name))
    return StudyResult(
        out_dir=out, study=study.name, n_points=len(study.points), n_tasks=len(tasks),
        n_kept=n_kept, n_recorded=sum(o.status == "complete" for o in outcomes),
        failures=failures, workers=n_workers, scheduler=scheduler, elapsed_s=elapsed,
        n_stale=n_stale,
    )
