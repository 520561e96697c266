"""The mission-log contract: topics, message fields, units, JSON Schemas (DESIGN.md).

One MCAP file per mission. Every channel uses schema encoding ``jsonschema`` and message
encoding ``json``, so any MCAP tool (Foxglove, ``rerun mcap``, ``@mcap/core``) can decode a log
without this package. Log time is in integer nanoseconds since the Unix epoch (UTC): the mission's
start time plus the step's mission time, ``start_time_ns + step * dt_s * time_unit_s * 1e9``
(:func:`step_to_ns`); a version-1 log has no start time (its log time is mission time from 0).
Readers align topics by the ``step`` every message carries, never by log time.
Every per-step channel carries **all N sites in one message** (arrays indexed by site), one
message per topic per step; every message also carries its integer ``step``.

Units. Positions and perturbations are in the dataset's length unit, named once per log in the
configuration key ``length_units`` (``"L"`` below); the scalar field φ is in ``scalar_units``
(``"Φ"`` below). Symbols follow the paper: p̃ (FP perturbation along the C2 line), p̄ (reference
FP), ḡn (unit reference gradient), G = |∇φ̄(p̄)| (reference gradient magnitude), q̃ (vehicle
perturbation along C2), z^φ, z^q (measurements, eq. 2 and eq. 5), u (commanded displacement).

Not-a-number. JSON has no NaN, so every per-site number field and the ``/field`` grid ``phi``
are declared ``number | null`` (``nullable``) and ``null`` encodes NaN (a frontal point the
projector could not find, a land cell). Infinities are written as ``null`` too and read back as
NaN. Booleans, ``step`` and the ``/field`` axes are never null.

Once per log:

* a metadata record named :data:`MISSION_METADATA` holding the whole configuration, one key per
  configuration entry, each value JSON-encoded (see :data:`CONFIG_FIELDS`);
* a metadata record named :data:`STATUS_METADATA` written when the recorder closes, with
  ``status`` (``complete`` or ``failed``), ``error`` (text or null) and ``steps_recorded``, each
  value JSON-encoded like the configuration. A log without it was cut short (the process died)
  and reads back with status ``incomplete``;
* an attachment :data:`MODEL_ATTACHMENT` (``.npz``, plain arrays only, read with
  ``allow_pickle=False``) holding the identified model and the controller gains.

Schema version. :data:`SCHEMA_VERSION` appears in every JSON Schema (``x-schema-version``), in
every MCAP schema name (``...@<version>``) and in the mission metadata. A reader refuses a
version it does not know. Version 2 changed only the log-time rule (a real time origin,
``start_time`` and ``time_unit_s`` in the configuration); version-1 logs stay readable.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

from .errors import LogError

__all__ = [
    "SCHEMA_VERSION",
    "SUPPORTED_SCHEMA_VERSIONS",
    "MISSION_METADATA",
    "STATUS_METADATA",
    "MODEL_ATTACHMENT",
    "FieldSpec",
    "TopicSpec",
    "TOPICS",
    "REQUIRED_TOPICS",
    "OPTIONAL_TOPICS",
    "CONFIG_FIELDS",
    "OPTIONAL_CONFIG_FIELDS",
    "STUDY_CONFIG_FIELDS",
    "REQUIRED_CONFIG",
    "Status",
    "json_schema",
    "schema_name",
    "schema_bytes",
    "step_to_ns",
    "MAX_SITES",
    "CONFIG_RULES",
    "check_version",
    "decode_config",
    "check_config",
    "decode_status",
    "check_status",
    "topic_of_schema",
    "check_schema_record",
    "check_channel",
    "decode_messages",
    "topic_arrays",
    "parse_start_time",
    "time_origin",
]

SCHEMA_VERSION = "2"
SUPPORTED_SCHEMA_VERSIONS: frozenset[str] = frozenset({"1", "2"})

MISSION_METADATA = "mission"
STATUS_METADATA = "mission_status"
MODEL_ATTACHMENT = "model.npz"

Status = Literal["complete", "failed", "incomplete"]

Kind = Literal["number", "boolean", "integer"]
Shape = Literal["site", "grid", "x", "y"]


@dataclass(frozen=True)
class FieldSpec:
    """One array field of a message.

    ``shape`` is ``"site"`` for an array of N values (one per site, the common case), ``"x"`` /
    ``"y"`` for the grid axes of ``/field`` and ``"grid"`` for its ``(y, x)`` nested array.
    """

    name: str
    kind: Kind
    units: str
    description: str
    shape: Shape = "site"
    nullable: bool = False


@dataclass(frozen=True)
class TopicSpec:
    """A channel of the log: its topic, its fields and what it means."""

    topic: str
    title: str
    description: str
    fields: tuple[FieldSpec, ...]
    required: bool = True

    @property
    def field_names(self) -> tuple[str, ...]:
        return tuple(f.name for f in self.fields)


def _site(
    name: str, kind: Kind, units: str, description: str, nullable: bool | None = None
) -> FieldSpec:
    # JSON has no NaN: a number field may be null, which encodes NaN (see the module docstring).
    if nullable is None:
        nullable = kind == "number"
    return FieldSpec(name, kind, units, description, "site", nullable)


_TOPIC_LIST: tuple[TopicSpec, ...] = (
    TopicSpec(
        "/frontal_points/truth",
        "FrontalPointsTruth",
        "Ground truth: the omniscient projector applied to the held-out instance φ_o.",
        (
            _site("p_tilde", "number", "L", "true FP perturbation p̃_o,j along C2,j"),
            _site("x", "number", "L", "true FP position p_o,j, x"),
            _site("y", "number", "L", "true FP position p_o,j, y"),
        ),
    ),
    TopicSpec(
        "/frontal_points/reference",
        "FrontalPointsReference",
        "Reference FPs p̄_j, unit gradients ḡn_j, magnitudes G_j and levels Φ_j (§3.1).",
        (
            _site("p_bar_x", "number", "L", "reference FP p̄_j, x"),
            _site("p_bar_y", "number", "L", "reference FP p̄_j, y"),
            _site("g_n_x", "number", "1", "unit reference gradient ḡn_j, x"),
            _site("g_n_y", "number", "1", "unit reference gradient ḡn_j, y"),
            _site("G", "number", "Φ/L", "reference gradient magnitude G_j = |∇φ̄(p̄_j)|"),
            _site("level", "number", "Φ", "target level Φ_j"),
        ),
    ),
    TopicSpec(
        "/frontal_points/estimate",
        "FrontalPointsEstimate",
        "The fusion centre's (or each loner's) estimate of p̃_o,j after this step's update.",
        (
            _site("p_tilde_hat", "number", "L", "estimate of p̃_o,j"),
            _site("p_tilde_std", "number", "L", "standard deviation of that estimate"),
        ),
    ),
    TopicSpec(
        "/vehicles/state",
        "VehiclesState",
        "True vehicle positions q_j = p̄_j + ḡn_j q̃_j and the along-line perturbation q̃_j.",
        (
            _site("x", "number", "L", "vehicle position q_j, x"),
            _site("y", "number", "L", "vehicle position q_j, y"),
            _site("q_tilde", "number", "L", "vehicle perturbation q̃_j along C2,j"),
        ),
    ),
    TopicSpec(
        "/vehicles/measurement",
        "VehiclesMeasurement",
        "Measurements as the sensors produced them, before the channel (eq. 2, eq. 5).",
        (
            _site("z_phi", "number", "Φ", "z^φ_j = φ_o(q_j) + ν^φ_j − Φ_j"),
            _site("z_q", "number", "L", "z^q_j = q̃_j + ν^q_j (navigation fix along C2)"),
        ),
    ),
    TopicSpec(
        "/network/sensor",
        "NetworkSensor",
        "Fate of each vehicle's sensor packet to the fusion centre this step.",
        (_site("delivered", "boolean", "1", "true if the sensor packet arrived"),),
    ),
    TopicSpec(
        "/network/command",
        "NetworkCommand",
        "Fate of each vehicle's command packet from the fusion centre this step.",
        (_site("delivered", "boolean", "1", "true if the command packet arrived"),),
    ),
    TopicSpec(
        "/controller/command",
        "ControllerCommand",
        "Commanded displacement u_j and the one the vehicle actually applied (0 if lost).",
        (
            _site("u_commanded", "number", "L", "commanded u_j"),
            _site("u_applied", "number", "L", "u_j actually applied by the vehicle"),
        ),
    ),
    TopicSpec(
        "/field",
        "FieldSnapshot",
        "Optional decimated snapshot of φ_o for visualisation.",
        (
            FieldSpec("x", "number", "L", "grid x coordinates", "x"),
            FieldSpec("y", "number", "L", "grid y coordinates", "y"),
            FieldSpec("phi", "number", "Φ", "φ_o on the grid, rows along y", "grid", True),
        ),
        required=False,
    ),
)

TOPICS: dict[str, TopicSpec] = {t.topic: t for t in _TOPIC_LIST}
REQUIRED_TOPICS: tuple[str, ...] = tuple(t.topic for t in _TOPIC_LIST if t.required)
OPTIONAL_TOPICS: tuple[str, ...] = tuple(t.topic for t in _TOPIC_LIST if not t.required)

#: Keys of the mission configuration (the ``mission`` metadata record). Values are JSON.
CONFIG_FIELDS: dict[str, str] = {
    "schema_version": "log schema version, equal to SCHEMA_VERSION",
    "package_version": "version of the producer that wrote the log",
    "dataset": "dataset name, e.g. chained-mass, double-gyre, kuroshio-front",
    "instance": "index of the held-out ensemble member simulated (never used for identification)",
    "controller": "non-reacting | loners | naive | all-or-none | lower-bound | exact | mixed-loss",
    "channel": "channel model simulated: NC | PC | IL | TL | GE",
    "n_sites": "N, number of frontal points and vehicles",
    "n_steps": "T, number of mission steps",
    "dt_s": "step length in the dataset's time unit (log time = step * dt_s seconds)",
    "alpha": "command packet success probabilities α_j (list of N)",
    "beta": "sensor packet success probabilities β_j (list of N)",
    "r_phi": "R_φ, scalar-field measurement noise variance (Φ²)",
    "r_phi_scaled": "R_φ / mean(|G|)², the paper's noise axis (Fig. 10)",
    "r_q": "R_q, navigation noise variance along C2 (L²)",
    "q_q": "Q_q, vehicle process noise variance along C2 (L²)",
    "vehicle_u_max": "vehicle speed limit |u_j| per step (L), null for none (P2's umax)",
    "mean_abs_G": "mean(|G|) over sites and steps (Φ/L)",
    "identification_rms": "RMS over time of p̃ on the identification members, averaged over "
    "sites and members: the Fig. 10 normaliser (L)",
    "seeds": "the seeds of every random stream used (dict)",
    "length_units": "name of the length unit L",
    "scalar_name": "name of the scalar φ",
    "scalar_units": "name of the unit Φ",
}

#: Optional configuration keys (version 2): the mission's real time origin. A producer may leave
#: them out (or null): log time then starts at 0 and the time unit is taken as one second.
OPTIONAL_CONFIG_FIELDS: dict[str, str] = {
    "start_time": "wall time of step 0, UTC, ISO-8601 with a 'Z' suffix "
    "(e.g. 2014-06-01T00:00:00Z); log time = start_time + step * dt_s * time_unit_s",
    "time_unit_s": "seconds per unit of dt_s (the dataset's time unit; 3600 for hours); "
    "1 when absent",
    "geo_origin": "where the map is geo-referenced: {lat, lon, lat0} in degrees, the latitude and "
    "longitude of x = y = 0 with x east and y north in km on an equirectangular projection "
    "about latitude lat0 (Earth radius 6371.0088 km); absent for a dataset without geography",
    "recipe_sha256": "SHA-256 (hex) of the producing recipe's content, less the choice of "
    "controllers, noise levels, instances and seed (what a resume compares)",
    "model_sha256": "SHA-256 (hex) of the model.npz attachment (models, gains, channel, split)",
}

#: Optional configuration keys of a deployment trade-off study (``pursuit-replay tradeoff``):
#: present only in its logs, so an analyzer can group missions by the study's axes. ``axes``
#: names the keys that vary in the study (any of the others, and ``n_sites`` / ``r_q`` above).
STUDY_CONFIG_FIELDS: dict[str, str] = {
    "axes": "names of the configuration keys that are the study's axes (list of str)",
    "study_point": "identifier of the study's grid point the mission belongs to (str)",
    "link_quality": "link quality level q: α, β scaled toward 1 (α' = α + q(1 − α)) or, in "
    "uniform mode, α_j = β_j = q (number in [0, 1])",
    "link_mode": "how link_quality sets α, β: toward-one | uniform (str; null without it)",
    "burst_length": "Gilbert–Elliott mean loss-burst length in steps (number ≥ 1, GE only)",
    "r_phi_multipliers": "per-vehicle sensor noise multipliers m_j: vehicle j's R_φ is "
    "r_phi · m_j (list of N)",
    "fleet": "label of the fleet's sensor mix, e.g. '2×0.25 + 6×4' (str)",
    "fleet_cost": "the fleet's cost from the study's cost table (number; null when none)",
}

REQUIRED_CONFIG: tuple[str, ...] = (
    "schema_version",
    "dataset",
    "instance",
    "controller",
    "channel",
    "n_sites",
    "n_steps",
    "dt_s",
    "r_phi",
    "r_phi_scaled",
    "identification_rms",
)

_KIND_SCHEMA = {
    "number": {"type": "number"},
    "integer": {"type": "integer"},
    "boolean": {"type": "boolean"},
}


def _field_schema(f: FieldSpec) -> dict:
    item = dict(_KIND_SCHEMA[f.kind])
    if f.nullable:
        item = {"type": [item["type"], "null"]}
    desc = f"{f.description} [{f.units}]"
    if f.shape == "grid":
        return {"type": "array", "items": {"type": "array", "items": item}, "description": desc}
    return {"type": "array", "items": item, "description": desc}


def json_schema(topic: str) -> dict:
    """The JSON Schema (draft 2020-12) of one topic's messages."""
    spec = TOPICS[topic]
    props: dict[str, dict] = {
        "step": {"type": "integer", "minimum": 0, "description": "mission step index"}
    }
    props.update({f.name: _field_schema(f) for f in spec.fields})
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": f"pursuit_replay.{spec.title}",
        "description": spec.description,
        "x-schema-version": SCHEMA_VERSION,
        "type": "object",
        "properties": props,
        "required": ["step", *spec.field_names],
    }


def schema_name(topic: str) -> str:
    """MCAP schema name of a topic, e.g. ``pursuit_replay.VehiclesState@1``."""
    return f"pursuit_replay.{TOPICS[topic].title}@{SCHEMA_VERSION}"


def schema_bytes(topic: str) -> bytes:
    """The JSON Schema of a topic as the bytes stored in the MCAP schema record."""
    return json.dumps(json_schema(topic), sort_keys=True, ensure_ascii=False).encode()


def step_to_ns(step: int, dt_s: float, *, origin_ns: int = 0, time_unit_s: float = 1.0) -> int:
    """Log time of a step in integer nanoseconds: ``origin_ns + step * dt_s * time_unit_s * 1e9``.

    ``origin_ns`` is the mission's start time (:func:`time_origin`; 0 for a version-1 log),
    never the wall clock of the recording machine: the same inputs give the same log.
    """
    return int(origin_ns) + int(round(step * dt_s * time_unit_s * 1e9))


def parse_start_time(value: object) -> int:
    """Nanoseconds since the Unix epoch of a ``start_time`` (ISO-8601 text or an aware datetime).

    Text must name its offset (``Z`` or ``+hh:mm``); a naive time is refused rather than read
    in the machine's time zone.

    Raises
    ------
    ValueError
        Not ISO-8601, no offset, or not a string / datetime.
    """
    from datetime import datetime, timezone

    if isinstance(value, str):
        text = value.strip()
        try:
            when = datetime.fromisoformat(text[:-1] + "+00:00" if text.endswith(("Z", "z")) else text)
        except ValueError:
            raise ValueError(f"start_time {value!r} is not an ISO-8601 date and time "
                             "(e.g. 2014-06-01T00:00:00Z)") from None
    elif isinstance(value, datetime):
        when = value
    else:
        raise ValueError(f"start_time must be ISO-8601 text or a datetime, got {value!r}")
    if when.tzinfo is None or when.utcoffset() is None:
        shown = value.isoformat() if isinstance(value, datetime) else value
        raise ValueError(f"start_time {shown!r} has no UTC offset; write it in UTC with a 'Z' "
                         "suffix (e.g. 2014-06-01T00:00:00Z)")
    delta = when.astimezone(timezone.utc) - datetime(1970, 1, 1, tzinfo=timezone.utc)
    return (delta.days * 86_400 + delta.seconds) * 1_000_000_000 + delta.microseconds * 1000


def time_origin(config: dict) -> tuple[int, float]:
    """``(origin_ns, time_unit_s)`` of a configuration (``(0, 1.0)`` without a start time).

    Raises
    ------
    ValueError
        ``start_time`` or ``time_unit_s`` is malformed.
    """
    import math

    start = config.get("start_time")
    origin = 0 if start is None else parse_start_time(start)
    unit = config.get("time_unit_s")
    if unit is None:
        return origin, 1.0
    if isinstance(unit, bool) or not isinstance(unit, (int, float)) or not (math.isfinite(unit) and unit > 0):
        raise ValueError(f"time_unit_s must be a positive number of seconds, got {unit!r}")
    return origin, float(unit)


# ------------------------------------------------------------------------------------------------
# The contract's checks. Pure functions: every reader (replay, analysis, export, info, resume)
# calls these, so a value outside the contract gives the same LogError, naming the field,
# whichever command reads the log. ``source`` (the file) prefixes each message.

#: Largest ``n_sites`` a reader accepts: sites are allocated per message, and no fleet of the
#: paper (8 vehicles) or a sweep comes near it.
MAX_SITES = 100_000

_NONE = type(None)
_NUMBER_TYPES = frozenset({int, float})
_NULLABLE_NUMBER_TYPES = frozenset({int, float, _NONE})
_BOOLEAN_TYPES = frozenset({bool})


def _fail(source: str, message: str) -> LogError:
    return LogError(f"{source}: {message}" if source else message)


def _describe(value: object) -> str:
    kind = {bool: "a boolean", int: "an integer", float: "a number", str: "a string",
            list: "an array", dict: "an object", _NONE: "null"}.get(type(value), type(value).__name__)
    if value is None:
        return kind
    text = repr(value)
    return f"{kind} ({text[:37] + '...' if len(text) > 40 else text})"


def _is_number(v: object) -> bool:
    return type(v) in _NUMBER_TYPES


def _finite(v: object) -> bool:
    import math

    return _is_number(v) and math.isfinite(v)  # type: ignore[arg-type]


def _rule_str(v: Any) -> str | None:
    return None if isinstance(v, str) and v.strip() else "must be a non-empty string"


def _rule_opt_str(v: Any) -> str | None:
    return None if v is None or isinstance(v, str) else "must be a string or null"


def _rule_int(minimum: int) -> Any:
    def rule(v: Any) -> str | None:
        if type(v) is not int:
            return f"must be an integer (at least {minimum})"
        return None if v >= minimum else f"must be at least {minimum}"
    return rule


def _rule_number(*, minimum: float = 0.0, strict: bool = False, nullable: bool = False) -> Any:
    def rule(v: Any) -> str | None:
        if v is None and nullable:
            return None
        bound = f"{'>' if strict else '≥'} {minimum:g}"
        if not _finite(v):
            return f"must be a finite number {bound}" + (" or null" if nullable else "")
        return None if (v > minimum if strict else v >= minimum) else f"must be {bound}"
    return rule


def _rule_probabilities(v: Any) -> str | None:
    if v is None:
        return None
    if not isinstance(v, list) or not all(_finite(p) and 0.0 <= p <= 1.0 for p in v):
        return "must be a list of success probabilities in [0, 1]"
    return None


def _rule_dict(v: Any) -> str | None:
    return None if isinstance(v, dict) else "must be an object"


def _rule_version(v: Any) -> str | None:
    return None if isinstance(v, str) else "must be a string"


def _rule_start_time(v: Any) -> str | None:
    if v is None:
        return None
    if not isinstance(v, str):
        return "must be an ISO-8601 date and time string in UTC, or null"
    try:
        parse_start_time(v)
    except ValueError as exc:
        return f"is not a usable start time ({exc})"
    return None


def _rule_sha256(v: Any) -> str | None:
    if v is None:
        return None
    if not (isinstance(v, str) and len(v) == 64 and all(c in "0123456789abcdef" for c in v)):
        return "must be 64 lower-case hexadecimal digits (a SHA-256), or null"
    return None


def _rule_geo_origin(v: Any) -> str | None:
    if v is None:
        return None
    if (not isinstance(v, dict) or set(v) != {"lat", "lon", "lat0"}
            or not all(_finite(v[k]) for k in ("lat", "lon", "lat0"))
            or not all(-90.0 <= v[k] <= 90.0 for k in ("lat", "lat0"))
            or not -360.0 <= v["lon"] <= 360.0):
        return "must be null or {lat, lon, lat0} in degrees (latitudes in [-90, 90])"
    return None


#: How each configuration key's value is checked (keys absent here are kept unchecked, so a
#: newer producer's extra keys read fine). Required keys are :data:`REQUIRED_CONFIG`.
CONFIG_RULES: dict[str, Any] = {
    "schema_version": _rule_version,
    "package_version": _rule_opt_str,
    "dataset": _rule_str,
    "instance": _rule_int(0),
    "controller": _rule_str,
    "channel": _rule_str,
    "n_sites": _rule_int(1),
    "n_steps": _rule_int(1),
    "dt_s": _rule_number(strict=True),
    "alpha": _rule_probabilities,
    "beta": _rule_probabilities,
    "r_phi": _rule_number(),
    "r_phi_scaled": _rule_number(),
    "r_q": _rule_number(),
    "q_q": _rule_number(),
    "vehicle_u_max": _rule_number(strict=True, nullable=True),
    "mean_abs_G": _rule_number(nullable=True),
    "identification_rms": _rule_number(strict=True),
    "seeds": _rule_dict,
    "length_units": _rule_opt_str,
    "scalar_name": _rule_opt_str,
    "scalar_units": _rule_opt_str,
    "start_time": _rule_start_time,
    "time_unit_s": _rule_number(strict=True, nullable=True),
    "geo_origin": _rule_geo_origin,
    "recipe_sha256": _rule_sha256,
    "model_sha256": _rule_sha256,
}


def check_version(version: object, where: str, *, source: str = "") -> None:
    """Raise unless ``version`` is one of :data:`SUPPORTED_SCHEMA_VERSIONS`."""
    if not isinstance(version, str) or version not in SUPPORTED_SCHEMA_VERSIONS:
        known = ", ".join(sorted(SUPPORTED_SCHEMA_VERSIONS))
        raise _fail(source, f"{where} has schema version {version!r}, which this reader does not "
                            f"know (it reads version {known}); upgrade pursuit_replay or "
                            "re-record the mission")


def decode_config(
    raw: Mapping[str, str] | None, *, source: str = "", truncated: bool = False
) -> dict[str, Any]:
    """Decode and check the ``mission`` metadata record (every value JSON).

    Raises
    ------
    LogError
        The record is missing, a value is not JSON, the schema version is unknown, a required
        key is missing, or a value breaks its rule in :data:`CONFIG_RULES` (named).
    """
    import orjson

    if raw is None:
        cut = " (the file was cut before it)" if truncated else ""
        raise _fail(source, f"no {MISSION_METADATA!r} metadata record{cut}; this file is not a "
                            "mission log of pursuit_replay.schema")
    config: dict[str, Any] = {}
    for key, value in raw.items():
        try:
            config[key] = orjson.loads(value)
        except orjson.JSONDecodeError as exc:
            raise _fail(source, f"mission metadata {key!r} is not JSON ({value[:40]!r}): {exc}") from None
    if "schema_version" not in config:
        raise _fail(source, "mission metadata has no schema_version")
    check_version(config["schema_version"], "the mission metadata", source=source)
    check_config(config, source=source)
    return config


def check_config(config: Mapping[str, Any], *, source: str = "") -> None:
    """Check a decoded configuration against :data:`REQUIRED_CONFIG` and :data:`CONFIG_RULES`."""
    missing = [k for k in REQUIRED_CONFIG if k not in config]
    if missing:
        raise _fail(source, f"mission metadata lacks required key(s) {', '.join(missing)}")
    for key, rule in CONFIG_RULES.items():
        if key in config:
            why = rule(config[key])
            if why is not None:
                raise _fail(source, f"mission metadata {key} = {_describe(config[key])} {why}")
    n = config["n_sites"]
    if n > MAX_SITES:
        raise _fail(source, f"mission metadata n_sites = {n} is more than the {MAX_SITES} sites "
                            "a reader accepts")
    for key in ("alpha", "beta"):
        vec = config.get(key)
        if vec is not None and len(vec) != n:
            raise _fail(source, f"mission metadata {key} has {len(vec)} values but n_sites = {n}")


def decode_status(
    raw: Mapping[str, str] | None, *, source: str = ""
) -> tuple[Status, str | None, int | None]:
    """Decode the ``mission_status`` record: ``(status, error, steps_recorded)``.

    No record gives ``("incomplete", None, None)`` (the producer died before closing the log).
    An empty error text reads as None.
    """
    import orjson

    if raw is None:
        return "incomplete", None, None
    values: dict[str, Any] = {}
    for key in ("status", "error", "steps_recorded"):
        if key not in raw:
            if key == "status":
                raise _fail(source, f"{STATUS_METADATA!r} metadata has no status")
            values[key] = None
            continue
        try:
            values[key] = orjson.loads(raw[key])
        except orjson.JSONDecodeError as exc:
            raise _fail(source, f"{STATUS_METADATA} {key!r} is not JSON ({raw[key][:40]!r}): {exc}") from None
    status, error, steps = values["status"], values["error"], values["steps_recorded"]
    if status not in ("complete", "failed") or type(status) is not str:
        raise _fail(source, f"{STATUS_METADATA} status = {_describe(status)} must be "
                            "'complete' or 'failed'")
    if error is not None and not isinstance(error, str):
        raise _fail(source, f"{STATUS_METADATA} error = {_describe(error)} must be a string or null")
    if steps is not None and (type(steps) is not int or steps < 0):
        raise _fail(source, f"{STATUS_METADATA} steps_recorded = {_describe(steps)} must be a "
                            "non-negative integer or null")
    return status, (error or None), steps


def check_status(
    status: Status, steps_recorded: int | None, config: Mapping[str, Any], *, source: str = ""
) -> None:
    """The status must agree with the configuration: a complete mission recorded ``n_steps``
    steps; no mission recorded more."""
    n_steps = config["n_steps"]
    if steps_recorded is None:
        return
    if steps_recorded > n_steps:
        raise _fail(source, f"{STATUS_METADATA} steps_recorded = {steps_recorded} is more than "
                            f"n_steps = {n_steps}")
    if status == "complete" and steps_recorded != n_steps:
        raise _fail(source, f"{STATUS_METADATA} says complete with steps_recorded = "
                            f"{steps_recorded} of n_steps = {n_steps}")


def topic_of_schema(name: str) -> str | None:
    """The topic whose schema title ``name`` carries (``pursuit_replay.<Title>@<v>``), else None."""
    base = name.rpartition("@")[0] if "@" in name else name
    if not base.startswith("pursuit_replay."):
        return None
    title = base[len("pursuit_replay."):]
    return next((t.topic for t in _TOPIC_LIST if t.title == title), None)


def check_schema_record(topic: str, name: str, encoding: str, data: bytes, *, source: str = "") -> None:
    """Check the schema record a channel of pursuit topic ``topic`` uses: JSON Schema encoding,
    the topic's own schema name, a supported version in the name and in ``x-schema-version``."""
    import orjson

    if encoding != "jsonschema":
        raise _fail(source, f"schema {name!r} of topic {topic} has encoding {encoding!r}; "
                            "expected 'jsonschema'")
    base, sep, version = name.rpartition("@")
    want = f"pursuit_replay.{TOPICS[topic].title}"
    if not sep or base != want:
        raise _fail(source, f"topic {topic} uses schema {name!r}; expected {want}@<version>")
    check_version(version, f"schema {base}", source=source)
    if bytes(data) in _GOOD_SCHEMA_DATA:  # these very bytes passed the checks below before
        return
    try:
        doc = orjson.loads(data)
    except orjson.JSONDecodeError as exc:
        raise _fail(source, f"schema {name!r} is not valid JSON: {exc}") from None
    if not isinstance(doc, dict) or "x-schema-version" not in doc:
        raise _fail(source, f"JSON Schema {name!r} has no x-schema-version")
    check_version(doc["x-schema-version"], f"JSON Schema {base}", source=source)
    if len(_GOOD_SCHEMA_DATA) < 256:
        _GOOD_SCHEMA_DATA.add(bytes(data))


#: JSON Schema bytes that decoded to an object with a supported ``x-schema-version`` (every log
#: of one producer carries the same few; the outcome depends on the bytes alone)
_GOOD_SCHEMA_DATA: set[bytes] = set()


def check_channel(
    topic: str,
    message_encoding: str,
    schema_record: tuple[str, str, bytes] | None,
    *,
    source: str = "",
) -> bool:
    """Check one channel. True: a topic of this schema, checked; False: a foreign topic (any
    schema, any encoding), to be ignored with a warning."""
    if topic not in TOPICS:
        return False
    if message_encoding != "json":
        raise _fail(source, f"topic {topic} has message encoding {message_encoding!r}; expected 'json'")
    if schema_record is None:
        raise _fail(source, f"topic {topic} has no schema record")
    check_schema_record(topic, *schema_record, source=source)
    return True


def decode_messages(topic: str, payloads: Sequence[Any], *, source: str = "") -> list[dict]:
    """JSON-decode the payloads of one topic; each must be a JSON object."""
    return _decode_messages(topic, payloads, source)[0]


def _decode_messages(topic: str, payloads: Sequence[Any], source: str) -> tuple[list[dict], bytes | None]:
    """:func:`decode_messages` and the payloads joined in one piece (``[`` payloads joined by
    ``,`` ``]``, for the byte checks of :func:`_number_arrays_fast`), or None for big messages.

    Each payload is decoded by itself: decoding them joined would accept payloads that are no
    JSON value alone but add up to one (half an object in one message, the rest and a second
    object in the next: as many objects as messages, at the wrong log times)."""
    import orjson

    joined = None
    try:
        msgs = list(map(orjson.loads, payloads))
        if payloads and sum(len(p) for p in payloads[:4]) <= 4 * 65536:
            joined = b"[" + b",".join(payloads) + b"]"  # no copy of big messages (/field)
    except orjson.JSONDecodeError:
        for i, p in enumerate(payloads):
            try:
                orjson.loads(p)
            except orjson.JSONDecodeError as exc:
                raise _fail(source, f"topic {topic}: message {i} is not valid JSON: {exc}") from None
        raise _fail(source, f"topic {topic}: the messages are not valid JSON") from None
    if set(map(type, msgs)) - {dict}:
        i = next(i for i, m in enumerate(msgs) if type(m) is not dict)
        raise _fail(source, f"topic {topic}: message {i} is {_describe(msgs[i])}, not a JSON object")
    return msgs, joined


def _column(topic: str, msgs: list[dict], name: str, steps: Sequence[Any], source: str) -> list:
    try:
        return [m[name] for m in msgs]
    except KeyError:
        i = next(i for i, m in enumerate(msgs) if name not in m)
        raise _fail(source, f"topic {topic}: the message at step {steps[i]} lacks field {name!r}") from None


def _check_elements(topic: str, name: str, values: list, allowed: frozenset, what: str,
                    steps: Sequence[Any], source: str, depth: int) -> None:
    from itertools import chain

    flat: Any = values
    for _ in range(depth):
        flat = chain.from_iterable(flat)
    if set(map(type, flat)) <= allowed:
        return
    for i, row in enumerate(values):
        items = [row] if depth == 1 else row
        for r in items:
            for j, v in enumerate(r):
                if type(v) not in allowed:
                    raise _fail(source, f"topic {topic}: field {name!r} at step {steps[i]}, "
                                        f"index {j}: {_describe(v)} is not {what}")


def _check_rows(topic: str, name: str, values: list, length: int, steps: Sequence[Any],
                source: str, what: str) -> None:
    if set(map(type, values)) != {list}:
        i = next(i for i, v in enumerate(values) if type(v) is not list)
        raise _fail(source, f"topic {topic}: field {name!r} at step {steps[i]} is "
                            f"{_describe(values[i])}, not an array of {what}")
    if set(map(len, values)) != {length}:
        i = next(i for i, v in enumerate(values) if len(v) != length)
        raise _fail(source, f"topic {topic}: field {name!r} at step {steps[i]} has "
                            f"{len(values[i])} values; expected {what}")


def _as_array(topic: str, name: str, values: list, dtype: Any, source: str) -> Any:
    import numpy as np

    try:
        a = np.array(values, dtype=dtype)
    except (ValueError, TypeError, OverflowError) as exc:
        raise _fail(source, f"topic {topic}: field {name!r} is not a regular array ({exc})") from None
    if a.dtype.kind == "f" and np.isinf(a).any():
        raise _fail(source, f"topic {topic}: field {name!r} holds an infinity")
    return a


def topic_arrays(
    topic: str, log_times: Any, payloads: Sequence[Any], *, n_sites: int, source: str = ""
) -> dict[str, Any]:
    """Decode one topic's messages (ordered by log time) and check every value.

    Returns ``{"step", "log_time_ns", <fields>}`` as arrays. Checks: each message a JSON object
    with every field; ``step`` a whole number ≥ 0, strictly increasing with log time; per-site
    fields arrays of exactly ``n_sites`` values; numbers JSON numbers (never booleans or
    strings; null only where the field is nullable, read as NaN; no infinity); booleans JSON
    booleans; the ``/field`` grid fixed.
    """
    import numpy as np

    spec = TOPICS[topic]
    msgs, joined = _decode_messages(topic, payloads, source)
    if _FAST_SITES and joined is not None and topic in _PLAIN_NUMBER_TOPICS:
        fast = _number_arrays_fast(spec, log_times, msgs, len(payloads), joined, n_sites)
        if fast is not None:
            return fast
    m = len(msgs)
    out: dict[str, Any] = {"log_time_ns": np.asarray(log_times, dtype=np.int64)}
    idx = list(range(m))
    steps = _column(topic, msgs, "step", idx, source)
    if set(map(type, steps)) - {int}:
        i = next(i for i, s in enumerate(steps) if type(s) is not int)
        raise _fail(source, f"topic {topic}: message {i} has step = {_describe(steps[i])}; a step "
                            "is a whole number")
    st = np.array(steps, dtype=np.int64) if m else np.empty(0, np.int64)
    if m and st.min() < 0:
        raise _fail(source, f"topic {topic}: step {int(st.min())} is negative")
    if m > 1 and np.any(np.diff(st) <= 0):
        k = int(np.flatnonzero(np.diff(st) <= 0)[0])
        raise _fail(source, f"topic {topic}: step {int(st[k + 1])} follows step {int(st[k])} in log "
                            "time; steps must increase with log time, one message per step")
    out["step"] = st
    if topic == "/field":
        for f in spec.fields[:2]:
            values = _column(topic, msgs, f.name, steps, source)
            if not m:
                out[f.name] = np.empty(0)
                continue
            first = values[0]
            if type(first) is not list:
                raise _fail(source, f"topic {topic}: grid axis {f.name!r} is {_describe(first)}, "
                                    "not an array of numbers")
            _check_elements(topic, f.name, [first], _NUMBER_TYPES, "a number", steps, source, 1)
            moved = next((i for i, v in enumerate(values) if v != first), None)
            if moved is not None:
                raise _fail(source, f"topic {topic}: grid axis {f.name!r} changes at step "
                                    f"{steps[moved]}; the grid must be fixed for the whole log")
            out[f.name] = _as_array(topic, f.name, first, np.float64, source)
        nx, ny = out["x"].size, out["y"].size
        values = _column(topic, msgs, "phi", steps, source)
        if not m:
            out["phi"] = np.empty((0, 0, 0))
            return out
        _check_rows(topic, "phi", values, ny, steps, source, f"ny = {ny} rows")
        for i, rows in enumerate(values):
            _check_rows(topic, "phi", rows, nx, [steps[i]] * ny, source, f"nx = {nx} values per row")
        _check_elements(topic, "phi", values, _NULLABLE_NUMBER_TYPES, "a number or null", steps,
                        source, 2)
        out["phi"] = _as_array(topic, "phi", values, np.float64, source)
        return out
    for f in spec.fields:
        values = _column(topic, msgs, f.name, steps, source)
        if f.kind == "boolean":
            allowed, what, dtype = _BOOLEAN_TYPES, "a boolean", np.bool_
        elif f.kind == "integer":
            allowed, what, dtype = frozenset({int}), "an integer", np.int64
        else:
            allowed = _NULLABLE_NUMBER_TYPES if f.nullable else _NUMBER_TYPES
            what, dtype = ("a number or null" if f.nullable else "a number"), np.float64
        if not m:
            out[f.name] = np.empty((0, n_sites), dtype)
            continue
        _check_rows(topic, f.name, values, n_sites, steps, source,
                    f"one value per site (n_sites = {n_sites})")
        _check_elements(topic, f.name, values, allowed, what, steps, source, 1)
        out[f.name] = _as_array(topic, f.name, values, dtype, source)
    return out


#: try :func:`_number_arrays_fast` first (False: the general checks only; the tests compare them)
_FAST_SITES = True

#: what :func:`_number_arrays_fast` deletes from a topic's bytes: number characters, separators
#: and JSON whitespace. What is left of a plain message is its braces, its keys' quotes and the
#: rest of their letters, and one ``[]`` per field
_NUMBER_BYTES = b"0123456789.eE+-,: \t\n\r"


def _plain_shape(spec: TopicSpec) -> bytes:
    text = '{"step":0' + "".join(f',"{f.name}":[]' for f in spec.fields) + "}"
    return text.encode().translate(None, _NUMBER_BYTES)


#: Topics whose fields are all per-site numbers, and what is left of one plain message of each
#: once :data:`_NUMBER_BYTES` are deleted (what :func:`_number_arrays_fast` reads)
_PLAIN_NUMBER_TOPICS: dict[str, bytes] = {
    t.topic: _plain_shape(t) for t in _TOPIC_LIST
    if all(f.kind == "number" and f.shape == "site" for f in t.fields)
}


def _number_arrays_fast(spec: TopicSpec, log_times: Any, msgs: list[dict], count: int,
                        joined: bytes, n_sites: int) -> dict[str, Any] | None:
    """What :func:`topic_arrays` returns for a topic of per-site numbers, or None when unsure.

    The general checks look at the Python type of every value after decoding. This proves the
    same on the decoded bytes ``joined`` (``[`` the payloads joined by ``,`` ``]``), in one
    pass, then checks what that pass cannot see, and returns exactly what the general checks
    return, or None whenever a message is not of the plain shape it can prove (the caller then
    runs the general checks, which name the problem or accept it):

    * ``joined`` with every number character, separator and space deleted
      (:data:`_NUMBER_BYTES`) is ``[`` and, per message, ``{`` the key ``step`` then each field's
      key followed by ``[]``, in the topic's order, ``}``, then ``]``. The bytes decoded (as
      JSON, by the caller), so each message is an object holding exactly those keys, once
      each; ``step`` is a number and each field an array of numbers: any string, ``true``,
      ``false``, ``null``, escape, nested array or object, or other key leaves other bytes;
    * as many messages as payloads; ``step`` an int ≥ 0, strictly increasing; each field
      ``n_sites`` values, which become a float64 ``(T, n_sites)`` array with no infinity.

    A log with nulls (NaN) takes the general checks.
    """
    import numpy as np
    from itertools import chain

    m = len(msgs)
    if m == 0 or m != count:
        return None
    if joined.translate(None, _NUMBER_BYTES) != b"[" + _PLAIN_NUMBER_TOPICS[spec.topic] * m + b"]":
        return None
    names = spec.field_names
    try:
        steps = [d["step"] for d in msgs]
        columns = [[d[name] for d in msgs] for name in names]
    except KeyError:  # pragma: no cover - the bytes hold every key
        return None
    if set(map(type, steps)) != {int}:
        return None
    st = np.array(steps, dtype=np.int64)
    if st.min() < 0 or (m > 1 and np.any(np.diff(st) <= 0)):
        return None
    out: dict[str, Any] = {"log_time_ns": np.asarray(log_times, dtype=np.int64), "step": st}
    for name, values in zip(names, columns):
        if set(map(len, values)) != {n_sites}:
            return None
        try:
            a = np.fromiter(chain.from_iterable(values), np.float64, m * n_sites)
        except (ValueError, TypeError, OverflowError):
            return None
        a = a.reshape(m, n_sites)
        if np.isinf(a).any():
            return None
        out[name] = a
    return out
