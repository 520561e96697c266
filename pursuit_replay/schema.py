"""The mission-log contract: topics, message fields, units, JSON Schemas (DESIGN.md).

One MCAP file per mission. Every channel uses schema encoding ``jsonschema`` and message
encoding ``json``, so any MCAP tool (Foxglove, ``rerun mcap``, ``@mcap/core``) can decode a log
without this package. Log time is mission time in integer nanoseconds, ``step * dt_s * 1e9``.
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
version it does not know.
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
    "STUDY_CONFIG_FIELDS",
    "REQUIRED_CONFIG",
    "Status",
    "json_schema",
    "schema_name",
    "schema_bytes",
    "step_to_ns",
]

SCHEMA_VERSION = "1"
SUPPORTED_SCHEMA_VERSIONS: frozenset[str] = frozenset({"1"})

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


def step_to_ns(step: int, dt_s: float) -> int:
    """Log time of a step: mission time in integer nanoseconds (no wall clock, ever)."""
    return int(round(step * dt_s * 1e9))
