"""The MCAP mission recorder: the producer end of the log contract (DESIGN.md, paper §6.1).

One :class:`MissionRecorder` writes one mission to one MCAP file following
:mod:`pursuit_replay.schema`: the header, the ``mission`` metadata record (the whole
configuration, each value JSON-encoded), the ``model.npz`` attachment (identified model and
controller gains), one JSON message per topic per step carrying all N sites as arrays, and, when
the recorder closes, the ``mission_status`` metadata record and the summary section.

Writer. The file is written by :class:`recorders.mcap_writer.Writer`, which produces the bytes of
``mcap.writer.Writer`` (tests/test_mcap_writer.py checks them against mcap's, and the committed
``fixtures/golden.mcap``, recorded through mcap's writer, is reproduced exactly) at a fraction
of its cost per message and per chunk; the step's messages go to it in one ``add_messages`` call.

Crash safety. Every step ends with :meth:`recorders.mcap_writer.Writer.flush`, which closes the
open chunk and pushes it (and Python's file buffer) to the operating system. A process killed
with SIGKILL therefore loses at most the step it was writing: 9 of the 1,584 messages of a
176-step mission (0.6 %). ``chunk_size`` only caps the chunk of a step that is larger than it (a
big ``/field`` snapshot); 64 KiB keeps such a step in a few chunks. Power loss is not covered
(no ``fsync``).

Encoding. Messages are encoded with orjson (NumPy arrays natively): booleans as JSON
``true``/``false``, numbers as the shortest decimal that round-trips the float64, and NaN or
±inf as ``null`` (the schema declares number fields nullable; a reader turns ``null`` back into
NaN). Float32 input is written at float32 precision. Log time and publish time are
``schema.step_to_ns(step, dt_s, origin_ns=start_time, time_unit_s=...)``: the configuration's
``start_time`` (the mission's own time origin, UTC) plus mission time; the message sequence
number is the step. Nothing in a log depends on the wall clock of the recording machine, so the
same inputs give a byte-identical file.
"""

from __future__ import annotations

import functools
import io
import math
import operator
import os
from collections.abc import Mapping
from pathlib import Path
from types import TracebackType
from typing import Any, NoReturn

import numpy as np
import orjson

from pursuit_replay import __version__ as _PACKAGE_VERSION
from pursuit_replay import schema
from pursuit_replay.errors import LogError

from .mcap_writer import LIBRARY_IDENTIFIER, CompressionType, IndexType, Writer

__all__ = ["MissionRecorder", "DEFAULT_CHUNK_SIZE", "encode_config", "npz_bytes"]

#: Upper bound on a chunk's uncompressed size (bytes). Steps are flushed one by one anyway;
#: this only splits a step that is larger than it.
DEFAULT_CHUNK_SIZE = 64 * 1024
#: zstd level of the chunks: level 1 compresses a step's JSON chunk as small as mcap's level 3
#: (137 kB against 139 kB for a chained-mass mission's 383 kB of messages) in 70 % of the time
#: (benchmarks/bench_batch.py measures both). Readers do not depend on the level.
ZSTD_LEVEL = 1

@functools.lru_cache(maxsize=64)
def _schema_bytes(topic: str, version: str) -> bytes:
    """:func:`pursuit_replay.schema.schema_bytes`, encoded once per topic and schema version
    (a batch opens its logs together; the JSON encoding is most of a log's set-up)."""
    return schema.schema_bytes(topic)


#: Every index mcap writes, message indexes included: a tool that recovers a cut file by
#: them (``rerun mcap check --recover``) keeps every complete chunk.
_INDEX_TYPES = IndexType.ALL

_NPZ_MEDIA_TYPE = "application/x-npz"
_LIBRARY = f"pursuit_replay/{_PACKAGE_VERSION} {LIBRARY_IDENTIFIER}"  # the MCAP header's
_F64 = np.dtype(np.float64)
_BOOL = np.dtype(np.bool_)
_OPT = orjson.OPT_SERIALIZE_NUMPY
_OPT_CONFIG = orjson.OPT_SERIALIZE_NUMPY | orjson.OPT_SORT_KEYS | orjson.OPT_NON_STR_KEYS
_MISSING = object()


def _fast_dtype(spec: schema.FieldSpec) -> np.dtype | None:
    """The dtype a per-site field's array may have to skip :meth:`MissionRecorder._checked`."""
    if spec.shape != "site":
        return None
    return _BOOL if spec.kind == "boolean" else _F64


def _default(obj: Any) -> Any:
    """orjson fallback: arrays orjson refuses (non-contiguous, exotic dtypes) and scalars."""
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, (tuple, set, frozenset)):
        return sorted(obj) if isinstance(obj, (set, frozenset)) else list(obj)
    raise TypeError(f"cannot encode a {type(obj).__name__} as JSON")


def encode_config(config: Mapping[str, Any]) -> dict[str, str]:
    """The ``mission`` metadata record of a configuration.

    Fills in ``schema_version`` and ``package_version`` when missing, checks that every key of
    :data:`pursuit_replay.schema.REQUIRED_CONFIG` is present and JSON-encodes every value (keys
    sorted, NaN as ``null``).

    Raises
    ------
    LogError
        A required key is missing, a value cannot be encoded as JSON, ``schema_version`` is not
        the one this recorder writes, or ``n_sites``/``n_steps``/``dt_s``/``alpha``/``beta`` are
        malformed.
    """
    cfg = dict(config)
    for key in cfg:
        if not isinstance(key, str):
            raise LogError(f"mission configuration key {key!r} is not a string")
    cfg.setdefault("schema_version", schema.SCHEMA_VERSION)
    cfg.setdefault("package_version", _PACKAGE_VERSION)
    missing = [k for k in schema.REQUIRED_CONFIG if k not in cfg]
    if missing:
        raise LogError(
            "mission configuration is missing required key(s) "
            + ", ".join(missing)
            + " (see pursuit_replay.schema.CONFIG_FIELDS)"
        )
    if str(cfg["schema_version"]) != schema.SCHEMA_VERSION:
        raise LogError(
            f"mission configuration has schema_version {cfg['schema_version']!r}; this recorder "
            f"writes version {schema.SCHEMA_VERSION!r} only"
        )
    _check_config_values(cfg)
    _check_time_origin(cfg)
    out: dict[str, str] = {}
    for key in sorted(cfg):
        try:
            out[key] = orjson.dumps(cfg[key], option=_OPT_CONFIG, default=_default).decode()
        except (TypeError, orjson.JSONEncodeError) as exc:
            raise LogError(
                f"mission configuration value {key!r} cannot be encoded as JSON: {exc}"
            ) from exc
    return out


def _check_time_origin(cfg: dict[str, Any]) -> None:
    """Validate ``start_time`` / ``time_unit_s`` and write ``start_time`` as canonical UTC text."""
    try:
        origin_ns, _ = schema.time_origin(cfg)
    except ValueError as exc:
        raise LogError(f"mission configuration: {exc}") from None
    if cfg.get("start_time") is not None:
        from datetime import datetime, timedelta, timezone

        seconds, ns = divmod(origin_ns, 1_000_000_000)
        when = datetime(1970, 1, 1, tzinfo=timezone.utc) + timedelta(seconds=seconds,
                                                                     microseconds=ns // 1000)
        cfg["start_time"] = when.strftime("%Y-%m-%dT%H:%M:%S") + (
            f".{when.microsecond:06d}Z" if when.microsecond else "Z")


def _check_config_values(cfg: dict[str, Any]) -> None:
    for key in ("n_sites", "n_steps"):
        try:
            value = operator.index(cfg[key])
        except TypeError:
            raise LogError(
                f"mission configuration {key} must be an integer, got {cfg[key]!r}"
            ) from None
        if value < 1:
            raise LogError(f"mission configuration {key} must be at least 1, got {value}")
    try:
        dt_s = float(cfg["dt_s"])
    except (TypeError, ValueError):
        raise LogError(
            f"mission configuration dt_s must be a number, got {cfg['dt_s']!r}"
        ) from None
    if not (math.isfinite(dt_s) and dt_s > 0):
        raise LogError(f"mission configuration dt_s must be finite and positive, got {dt_s}")
    n_sites = operator.index(cfg["n_sites"])
    for key in ("alpha", "beta"):
        if key in cfg and cfg[key] is not None:
            vec = np.asarray(cfg[key], dtype=float)
            if vec.shape != (n_sites,):
                raise LogError(
                    f"mission configuration {key} must hold n_sites = {n_sites} success "
                    f"probabilities, got shape {vec.shape}"
                )
            if np.any((vec < 0) | (vec > 1)):
                raise LogError(
                    f"mission configuration {key} must lie in [0, 1], got {vec.tolist()}"
                )


def npz_bytes(name: str, arrays: Mapping[str, Any]) -> bytes:
    """Plain arrays as ``.npz`` bytes (``np.savez`` into memory, plain arrays only, no timestamps).

    Raises
    ------
    LogError
        An entry is not a plain numeric/boolean/string array (object arrays cannot be stored as plain arrays).
    """
    plain: dict[str, np.ndarray] = {}
    for key, value in arrays.items():
        if not isinstance(key, str) or not key.isidentifier():
            raise LogError(f"attachment {name}: array name {key!r} must be a Python identifier")
        arr = np.asarray(value)
        if arr.dtype.hasobject:
            raise LogError(
                f"attachment {name}: array {key!r} has dtype object, which cannot be stored as a plain array; "
                "store plain numeric arrays"
            )
        plain[key] = arr
    buf = io.BytesIO()
    # zipfile stamps members with ZipInfo's fixed 1980-01-01 date: no wall clock in the bytes.
    np.savez(buf, allow_pickle=False, **plain)
    return buf.getvalue()


class MissionRecorder:
    """Record one mission to an MCAP log (a context manager).

    Parameters
    ----------
    path : str or os.PathLike
        The ``.mcap`` file to write (created or overwritten on ``__enter__``).
    config : Mapping[str, Any]
        The mission configuration (keys in :data:`pursuit_replay.schema.CONFIG_FIELDS`; extra keys
        are kept). ``schema_version`` and ``package_version`` are filled in when missing.
    attachments : Mapping[str, Mapping[str, numpy.ndarray] | bytes], optional
        ``.npz`` attachments by file name, each a mapping of array names to plain arrays, or
        the bytes :func:`npz_bytes` made of one (a sweep encodes a design's attachment once). The
        identified model and gains go under ``"model.npz"``; an empty ``model.npz`` is written when
        none is given, so every log carries one.
    chunk_size : int
        Upper bound (bytes, uncompressed) of an MCAP chunk; see the module docstring.
    field_topic : bool
        Register the optional ``/field`` channel.
    flush_every : int
        Close the open chunk and flush the file every this many steps (1: a SIGKILL loses at
        most the step being written).

    Examples
    --------
    >>> with MissionRecorder("m.mcap", config, attachments={"model.npz": model}) as rec:
    ...     for t in range(T):  # doctest: +SKIP
    ...         rec.write_step(t, {"/vehicles/state": {"x": x, "y": y, "q_tilde": q}, ...})

    If the with-block raises, the log is finished properly with ``mission_status`` = ``failed``
    and the error text, and the exception propagates.
    """

    #: The MCAP writer class: :class:`recorders.mcap_writer.Writer`, which writes the bytes of
    #: ``mcap.writer.Writer`` faster. A subclass may set mcap's (given an ``add_messages`` loop)
    #: to compare the two, as tests/test_mcap_writer.py and ``benchmarks/bench_log.py`` do.
    _writer_class: type[Any] = Writer

    def __init__(
        self,
        path: str | os.PathLike[str],
        config: Mapping[str, Any],
        *,
        attachments: Mapping[str, Mapping[str, np.ndarray]] | None = None,
        chunk_size: int = DEFAULT_CHUNK_SIZE,
        field_topic: bool = False,
        flush_every: int = 1,
    ) -> None:
        self.path = Path(path)
        self._metadata = encode_config(config)
        self._n_sites = int(config["n_sites"])
        self._n_steps = int(config["n_steps"])
        self._dt_s = float(config["dt_s"])
        self._origin_ns, self._time_unit_s = schema.time_origin(dict(config))
        chunk_size = operator.index(chunk_size)
        if chunk_size < 1:
            raise LogError(f"chunk_size must be a positive number of bytes, got {chunk_size}")
        flush_every = operator.index(flush_every)
        if flush_every < 1:
            raise LogError(f"flush_every must be at least 1 step, got {flush_every}")
        self._chunk_size = chunk_size
        self._flush_every = flush_every
        atts = dict(attachments or {})
        atts.setdefault(schema.MODEL_ATTACHMENT, {})
        self._attachments: list[tuple[str, bytes]] = []
        for name in atts:  # keep the caller's order; model.npz last only if not given
            if not isinstance(name, str) or not name.endswith(".npz"):
                raise LogError(f"attachment name {name!r} must be a string ending in .npz")
            value = atts[name]
            if isinstance(value, bytes):  # already encoded by npz_bytes (shared by many logs)
                if not value.startswith((b"PK\x03\x04", b"PK\x05\x06")):
                    raise LogError(f"attachment {name}: bytes given, but they are not an .npz")
                self._attachments.append((name, value))
            else:
                self._attachments.append((name, npz_bytes(name, value)))
        self._topics: tuple[str, ...] = schema.REQUIRED_TOPICS + (
            schema.OPTIONAL_TOPICS if field_topic else ()
        )
        # per topic, filled in by open() once the channel ids are known:
        # (channel id, ((field name, fast-path dtype, spec), ...) in schema order, is /field).
        # The fast-path dtype is the one a field's array must have for the value to go to orjson
        # unchecked (None: always checked).
        self._layouts: dict[str, tuple[int, tuple[tuple[str, np.dtype | None,
                                                        schema.FieldSpec], ...], bool]] = {}
        self._site_shape = (self._n_sites,)
        self._writer: Writer | None = None
        self._file: io.BufferedWriter | None = None
        self._state = "new"  # new -> open -> closed
        self._last_step: int | None = None
        self._since_flush = 0
        self._grid: tuple[np.ndarray, np.ndarray] | None = None
        self._grid_bytes: tuple[np.dtype, bytes, np.dtype, bytes] | None = None
        self.steps_recorded = 0

    # -- lifecycle ---------------------------------------------------------------------------
    def __enter__(self) -> MissionRecorder:
        self.open()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> bool:
        if self._state != "open":
            return False
        if exc is None:
            self.close()
            return False
        try:
            self.close(error=f"{exc_type.__name__}: {exc}" if exc_type else str(exc))
        except Exception:  # the file is beyond repair (disk full...): let the original propagate
            self._abandon()
        return False

    def open(self) -> None:
        """Create the file and write the header, the configuration and the attachments."""
        if self._state != "new":
            raise LogError(f"{self.path}: a MissionRecorder records once; create a new one")
        self._file = open(self.path, "wb")  # noqa: SIM115 - closed in close()/_abandon()
        try:
            writer = self._writer_class(
                self._file,
                chunk_size=self._chunk_size,
                compression=CompressionType.ZSTD,
                index_types=_INDEX_TYPES,
                enable_data_crcs=True,
                zstd_level=ZSTD_LEVEL,
            )
            writer.start(profile="", library=_LIBRARY)
            writer.add_metadata(schema.MISSION_METADATA, self._metadata)
            for name, data in self._attachments:
                writer.add_attachment(
                    create_time=0, log_time=0, name=name, media_type=_NPZ_MEDIA_TYPE, data=data
                )
            for topic in self._topics:
                schema_id = writer.register_schema(
                    name=schema.schema_name(topic),
                    encoding="jsonschema",
                    data=_schema_bytes(topic, schema.SCHEMA_VERSION),
                )
                channel_id = writer.register_channel(
                    topic=topic, message_encoding="json", schema_id=schema_id
                )
                self._layouts[topic] = (
                    channel_id,
                    tuple((f.name, _fast_dtype(f), f) for f in schema.TOPICS[topic].fields),
                    topic == "/field",
                )
        except BaseException:
            self._abandon()
            raise
        self._writer = writer
        self._state = "open"

    def close(self, *, error: str | None = None) -> None:
        """Write ``mission_status`` (complete, or failed with ``error``) and finish the file."""
        if self._state != "open" or self._writer is None or self._file is None:
            raise LogError(f"{self.path}: the recorder is not open")
        writer = self._writer
        writer.flush()  # close the open chunk first: the status record follows every message
        if error is None and self.steps_recorded != self._n_steps:
            # the contract: "complete" means every step of the configuration is in the log
            error = f"closed after {self.steps_recorded} of n_steps = {self._n_steps} steps"
        status = "complete" if error is None else "failed"
        writer.add_metadata(
            schema.STATUS_METADATA,
            {
                "error": orjson.dumps(error).decode(),
                "status": orjson.dumps(status).decode(),
                "steps_recorded": orjson.dumps(self.steps_recorded).decode(),
            },
        )
        writer.finish()
        self._file.close()
        self._state = "closed"

    def _abandon(self) -> None:
        self._state = "closed"
        if self._file is not None:
            try:
                self._file.close()
            except OSError:
                pass

    # -- recording ---------------------------------------------------------------------------
    def write_step(self, step: int, messages: Mapping[str, Mapping[str, Any]]) -> None:
        """Record one step: one message per topic, every field an array over the N sites.

        Parameters
        ----------
        step : int
            The mission step t (≥ 0, strictly increasing). Log time is ``step * dt_s`` in ns.
        messages : Mapping[str, Mapping[str, array_like]]
            ``{topic: {field: values}}`` for any subset of the registered topics. Per-site
            fields are 1-D of length N (booleans for ``delivered``); ``/field`` takes ``x``
            (nx,), ``y`` (ny,) and ``phi`` (ny, nx) on a grid fixed for the whole log.

        Raises
        ------
        LogError
            Unknown or unregistered topic, missing or unknown field, wrong shape or kind, or a
            step that does not increase. Nothing of the step is written then.
        """
        if self._state != "open" or self._writer is None:
            raise LogError(
                f"{self.path}: write_step({step}) on a recorder that is not open; use "
                "`with MissionRecorder(...) as rec:`"
            )
        try:
            step = operator.index(step)
        except TypeError:
            raise LogError(f"{self.path}: step must be an integer, got {step!r}") from None
        if step < 0 or (self._last_step is not None and step <= self._last_step):
            raise LogError(
                f"{self.path}: step {step} does not follow step {self._last_step}; steps must be "
                "non-negative and strictly increasing"
            )
        encoded: list[tuple[int, bytes]] = []
        layouts = self._layouts
        site_shape = self._site_shape
        ndarray = np.ndarray
        for topic, fields in messages.items():
            layout = layouts.get(topic)
            if layout is None:
                self._unknown_topic(step, topic)
            channel_id, specs, is_grid = layout
            if len(fields) != len(specs):
                self._field_set_error(topic, step, fields)
            msg: dict[str, Any] = {"step": step}
            for name, fast_dtype, spec in specs:
                value = fields.get(name, _MISSING)  # get: a defaultdict must not grow a key
                if value is _MISSING:
                    self._field_set_error(topic, step, fields)
                # fast path: a float64 / bool array of N values, as a mission makes. A
                # non-contiguous one (a column view) is handed to _default by orjson, whose
                # tolist() writes the same bytes.
                if (
                    type(value) is ndarray
                    and value.dtype is fast_dtype
                    and value.shape == site_shape
                ):
                    msg[name] = value
                else:
                    msg[name] = self._checked(topic, step, spec, value)
            if is_grid:
                self._check_grid(step, msg)
            encoded.append((channel_id, orjson.dumps(msg, option=_OPT, default=_default)))
        encoded.sort()  # channel order, whatever the caller's dict order (ids are unique)
        t_ns = schema.step_to_ns(step, self._dt_s, origin_ns=self._origin_ns,
                                 time_unit_s=self._time_unit_s)
        self._writer.add_messages(t_ns, t_ns, step, encoded)
        self._last_step = step
        self.steps_recorded += 1
        self._since_flush += 1
        if self._since_flush >= self._flush_every:
            self._writer.flush()
            self._since_flush = 0

    def _unknown_topic(self, step: int, topic: str) -> NoReturn:
        hint = (
            "create the recorder with field_topic=True"
            if topic in schema.OPTIONAL_TOPICS
            else f"known topics: {', '.join(self._topics)}"
        )
        raise LogError(f"{self.path}: step {step}: topic {topic!r} is not recorded; {hint}")

    def _field_set_error(self, topic: str, step: int, fields: Mapping[str, Any]) -> NoReturn:
        names = schema.TOPICS[topic].field_names
        name_set = frozenset(names)
        missing = sorted(name_set - fields.keys())
        unknown = sorted(map(str, set(fields.keys()) - name_set))
        what = "; ".join(
            part
            for part in (
                f"missing field(s) {', '.join(missing)}" if missing else "",
                f"unknown field(s) {', '.join(unknown)}" if unknown else "",
            )
            if part
        )
        raise LogError(
            f"{self.path}: step {step}: topic {topic}: {what} (expected {', '.join(names)})"
        )

    def _checked(self, topic: str, step: int, spec: schema.FieldSpec, value: Any) -> np.ndarray:
        """Validate one field's value against its spec; returns an array orjson can write."""
        arr = np.asarray(value)
        kind = arr.dtype.kind
        where = f"{self.path}: step {step}: {topic} field {spec.name}"
        if spec.kind == "boolean":
            if kind != "b":
                raise LogError(f"{where} must be boolean, got dtype {arr.dtype}")
        elif kind not in "fiu":
            raise LogError(f"{where} must be real numbers, got dtype {arr.dtype}")
        elif arr.dtype.itemsize > 8 or not arr.dtype.isnative:  # orjson writes native ≤ 64 bit
            arr = arr.astype(np.float64)
        if spec.shape == "site":
            if arr.shape != self._site_shape:
                raise LogError(
                    f"{where} must have shape ({self._n_sites},) (one value per site), got "
                    f"{arr.shape}"
                )
        elif arr.ndim != (2 if spec.shape == "grid" else 1):
            raise LogError(
                f"{where} must be {'2-D (ny, nx)' if spec.shape == 'grid' else '1-D'}, got "
                f"shape {arr.shape}"
            )
        return arr if arr.flags.c_contiguous else np.ascontiguousarray(arr)

    def _check_grid(self, step: int, msg: dict[str, Any]) -> None:
        x, y, phi = msg["x"], msg["y"], msg["phi"]
        if phi.shape != (y.shape[0], x.shape[0]):
            raise LogError(
                f"{self.path}: step {step}: /field phi has shape {phi.shape}, expected "
                f"(ny, nx) = ({y.shape[0]}, {x.shape[0]})"
            )
        if self._grid is None:
            self._grid = (x.copy(), y.copy())
            # The rule is numpy.array_equal, which is slow for small axes: a later grid with the
            # first one's dtypes and bytes is equal by it, unless the grid holds NaN (never
            # equal), so the bytes are kept only for a NaN-free grid.
            if not (np.isnan(x).any() or np.isnan(y).any()):
                self._grid_bytes = (x.dtype, x.tobytes(), y.dtype, y.tobytes())
            return
        known = self._grid_bytes
        if known is not None and (
            x.dtype == known[0] and y.dtype == known[2] and x.tobytes() == known[1]
            and y.tobytes() == known[3]
        ):
            return
        if not (np.array_equal(x, self._grid[0]) and np.array_equal(y, self._grid[1])):
            raise LogError(
                f"{self.path}: step {step}: /field grid differs from the first snapshot's; the "
                "grid must be fixed for the whole log"
            )
