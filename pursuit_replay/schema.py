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
from dataclasses import dataclass
from typing import Literal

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
    "REQUIRED_CONFIG",
    "Status",
    "json_schema",
    "schema_name",
    "schema_bytes",
    "step_to_ns",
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
