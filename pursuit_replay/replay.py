"""Replay: read a mission log back into xarray (the consumer end of the log contract).

:func:`open_log` reads one MCAP file written by any producer that follows
:mod:`pursuit_replay.schema` (DESIGN.md) and returns a :class:`MissionLog`: the configuration,
the status, the ``model.npz`` attachment and every topic as an :class:`xarray.Dataset` with dims
``(time, site)`` (``/field``: ``(time, y, x)``). The per-vehicle packet statistics of the
channel model (paper §6.1: Bernoulli successes with probabilities β_j for sensor packets and α_j
for command packets) come from :func:`channel_statistics`.

The file is read through the one scan core of :mod:`pursuit_replay.scan` (any valid MCAP
layout, CRCs validated, messages in log-time order) and the contract's checks of
:mod:`pursuit_replay.schema`, the same path the analyzer, the exporters, ``info`` and resume
take. A file cut anywhere — a crash, a full disk — still yields every message of every complete
chunk before the cut; the log is then marked ``truncated`` and a warning names the file. A file
that is not MCAP, fails a CRC, carries a schema version this reader does not know or a value
outside the contract raises :class:`~pursuit_replay.errors.LogError`; topics outside the schema
are ignored with one warning naming them. Nothing in a log is executed: messages and metadata are
JSON, the attachment is loaded with ``numpy.load(..., allow_pickle=False)``.

This module must not import ``recorders``: a log analyzes the same whoever wrote it.
"""

from __future__ import annotations

import io
import os
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import xarray as xr

from . import schema
from .errors import LogError
from .scan import (
    DEFAULT_LIMITS,
    ForeignTopicWarning,
    LogStatus,
    ScanLimits,
    TruncatedLogWarning,
    log_status,
    read_log,
)

__all__ = [
    "MissionLog",
    "open_log",
    "channel_statistics",
    "log_status",
    "LogStatus",
    "TruncatedLogWarning",
    "ForeignTopicWarning",
]

@dataclass(frozen=True, eq=False)
class MissionLog:
    """One mission log, read.

    Attributes
    ----------
    path : pathlib.Path
        The file.
    config : dict
        The ``mission`` metadata record, every value JSON-decoded.
    status : {"complete", "failed", "incomplete"}
        From the ``mission_status`` record; ``incomplete`` when the record is missing (the
        producer died before closing the log).
    error : str or None
        The error text of a failed mission.
    truncated : bool
        The file ends before its footer; only messages of complete chunks were read.
    model : dict[str, numpy.ndarray]
        The ``model.npz`` attachment (empty if the log has none).
    message_counts : dict[str, int]
        Messages read per topic.
    time_range_ns : tuple[int, int]
        Earliest and latest log time over all messages read (``(0, 0)`` when there are none).
    topics : tuple[str, ...]
        Topics of the schema present in the log, in schema order.
    schema_version : str
        The log's schema version.
    steps_recorded : int or None
        From ``mission_status`` (None when incomplete).
    ignored_topics : tuple[str, ...]
        Topics outside the schema that the log also carries (ignored).
    message_total : int
        Messages in the file, on every channel (those ignored included).

    Indexing with a topic gives that topic as an :class:`xarray.Dataset`: dims ``(time, site)``,
    coords ``time`` (mission time in seconds, ``log_time / 1e9``), ``step`` (on ``time``) and
    ``site`` (0..N−1); ``/field`` has dims ``(time, y, x)`` with the grid axes as coords. Each
    variable carries ``units`` (the schema's ``L``/``Φ`` replaced by the log's ``length_units``
    and ``scalar_units``) and ``description``. JSON ``null`` reads back as NaN.
    """

    path: Path
    config: dict[str, Any]
    status: schema.Status
    error: str | None
    truncated: bool
    model: dict[str, np.ndarray]
    message_counts: dict[str, int]
    time_range_ns: tuple[int, int]
    topics: tuple[str, ...]
    schema_version: str = schema.SCHEMA_VERSION
    steps_recorded: int | None = None
    ignored_topics: tuple[str, ...] = ()
    message_total: int = 0
    _arrays: dict[str, dict[str, np.ndarray]] = field(default_factory=dict, repr=False)
    _cache: dict[str, xr.Dataset] = field(default_factory=dict, repr=False)

    @property
    def n_sites(self) -> int:
        """N, the number of sites (from the configuration)."""
        return int(self.config["n_sites"])

    def __contains__(self, topic: object) -> bool:
        return topic in self.topics

    def __iter__(self) -> Iterator[str]:
        return iter(self.topics)

    def __getitem__(self, topic: str) -> xr.Dataset:
        if topic not in self.topics:
            raise KeyError(
                f"topic {topic!r} is not in log {self.path}; it holds {', '.join(self.topics)}"
            )
        ds = self._cache.get(topic)
        if ds is None:
            ds = _build_dataset(self, topic)
            self._cache[topic] = ds
        return ds.copy(deep=False)

    def datasets(self) -> dict[str, xr.Dataset]:
        """Every topic of the log as a Dataset."""
        return {topic: self[topic] for topic in self.topics}


# ------------------------------------------------------------------------------------------------
# reading


def open_log(path: str | os.PathLike[str], *, limits: ScanLimits = DEFAULT_LIMITS) -> MissionLog:
    """Open a mission log.

    Parameters
    ----------
    path : str or os.PathLike
        An MCAP file following :mod:`pursuit_replay.schema`.
    limits : ScanLimits, keyword-only
        Caps on what the file may make the reader allocate (:class:`pursuit_replay.scan.ScanLimits`).

    Returns
    -------
    MissionLog
        Every topic's messages are decoded and checked on opening; the xarray Datasets are
        built on first access and cached.

    Raises
    ------
    LogError
        The file cannot be read, is not a regular file, is not MCAP, fails a CRC, is corrupt
        before its end, has a schema version this reader does not know, uses an encoding other
        than JSON / JSON Schema on a topic of the schema, lacks the ``mission`` metadata, or
        holds a configuration, status or message value outside the contract (the message names
        the field).

    Warns
    -----
    TruncatedLogWarning
        The file was cut before its footer (every complete message before the cut is read).
    ForeignTopicWarning
        The log carries topics outside the schema (named); they are ignored.
    """
    log = read_log(path, None, partial=True, limits=limits)
    p = Path(path)
    model = _load_model(p, log.attachments.get(schema.MODEL_ATTACHMENT), limits)
    return MissionLog(
        path=p,
        config=log.config,
        status=log.status,
        error=log.error,
        truncated=log.truncated,
        model=model,
        message_counts=dict(log.message_counts),
        time_range_ns=log.time_range_ns,
        topics=log.topics,
        schema_version=log.schema_version,
        steps_recorded=log.steps_recorded,
        ignored_topics=log.ignored_topics,
        message_total=log.message_count,
        _arrays=log.arrays,
    )


def _load_model(p: Path, data: bytes | None, limits: ScanLimits) -> dict[str, np.ndarray]:
    """The plain arrays of a ``.npz`` attachment (no object arrays), each array's declared size checked
    against its stored size and the cap before anything is allocated."""
    if data is None:
        return {}
    import zipfile

    where = f"{p}: attachment {schema.MODEL_ATTACHMENT}"
    try:
        with zipfile.ZipFile(io.BytesIO(data)) as zf:
            total = 0
            for info in zf.infolist():
                total += info.file_size
                if info.file_size > limits.max_chunk_bytes or total > limits.max_chunk_bytes:
                    raise LogError(f"{where} declares {total} bytes of arrays, more than the "
                                   f"reader's cap of {limits.max_chunk_bytes}")
                with zf.open(info) as f:
                    version = np.lib.format.read_magic(f)
                    read_header = {(1, 0): np.lib.format.read_array_header_1_0,
                                   (2, 0): np.lib.format.read_array_header_2_0}.get(version)
                    if read_header is None:
                        raise LogError(f"{where}: array {info.filename!r} is in .npy format "
                                       f"{version}, which this reader does not read")
                    shape, _fortran, dtype = read_header(f, max_header_size=10_000)
                    if dtype.hasobject:
                        raise LogError(f"{where}: array {info.filename!r} holds Python objects; "
                                       "only plain arrays are read")
                    need = int(np.prod(shape, dtype=np.float64)) * dtype.itemsize
                    if need > info.file_size:
                        raise LogError(f"{where}: array {info.filename!r} declares shape {shape} "
                                       f"({need} bytes) but stores {info.file_size} bytes")
        with np.load(io.BytesIO(data), allow_pickle=False) as npz:
            return {key: npz[key] for key in npz.files}
    except LogError:
        raise
    except Exception as exc:  # BadZipFile, ValueError (object arrays are refused), OSError
        raise LogError(
            f"{where} is not a plain-array .npz: {type(exc).__name__}: {exc}"
        ) from exc


# ------------------------------------------------------------------------------------------------
# decoding topics


def _units(symbol: str, config: dict[str, Any]) -> str:
    length = config.get("length_units")
    scalar = config.get("scalar_units")
    if symbol == "L" and length:
        return str(length)
    if symbol == "Φ" and scalar:
        return str(scalar)
    if symbol == "Φ/L" and length and scalar:
        return f"{scalar}/{length}"
    return symbol


def _build_dataset(log: MissionLog, topic: str) -> xr.Dataset:
    spec = schema.TOPICS[topic]
    arr = log._arrays[topic]
    t_ns = arr["log_time_ns"]
    coords: dict[str, Any] = {
        "time": xr.Variable(
            "time", t_ns / 1e9, {"units": "s", "long_name": "mission time (log time / 1e9)"}
        ),
        "step": xr.Variable("time", arr["step"], {"long_name": "mission step"}),
    }
    data_vars: dict[str, xr.Variable] = {}
    if topic == "/field":
        coords["y"] = xr.Variable("y", arr["y"], _attrs(spec.fields[1], log.config))
        coords["x"] = xr.Variable("x", arr["x"], _attrs(spec.fields[0], log.config))
        phi = arr["phi"].reshape(t_ns.size, arr["y"].size, arr["x"].size)
        data_vars["phi"] = xr.Variable(("time", "y", "x"), phi, _attrs(spec.fields[2], log.config))
    else:
        coords["site"] = xr.Variable("site", np.arange(log.n_sites), {"long_name": "site / vehicle j"})
        for f in spec.fields:
            data_vars[f.name] = xr.Variable(("time", "site"), arr[f.name], _attrs(f, log.config))
    return xr.Dataset(
        data_vars,
        coords=coords,
        attrs={"topic": topic, "description": spec.description},
    )


def _attrs(f: schema.FieldSpec, config: dict[str, Any]) -> dict[str, str]:
    return {"units": _units(f.units, config), "description": f.description}


# ------------------------------------------------------------------------------------------------
# channel statistics


def channel_statistics(log: MissionLog) -> xr.Dataset:
    """Per-vehicle delivered fraction of the sensor and command packets (paper §6.1).

    For site j, the delivered fraction of the sensor packets is the estimate
    :math:`\\hat β_j = \\frac{1}{T}\\sum_t d^{s}_j(t)` of its Bernoulli success probability
    β_j, with standard error :math:`\\sqrt{\\hat β_j (1-\\hat β_j) / T}`; likewise
    :math:`\\hat α_j` for the command packets.

    Returns
    -------
    xarray.Dataset
        Dims ``site``; variables ``sensor_delivered_fraction``, ``command_delivered_fraction``,
        their ``*_stderr``, the counts ``sensor_delivered``/``command_delivered`` and, when the
        configuration holds them, the configured ``beta`` and ``alpha``. Scalars
        ``sensor_steps``/``command_steps`` give T per channel. A channel missing from the log
        gives NaN fractions.
    """
    n = log.n_sites
    site = np.arange(n)
    out: dict[str, Any] = {}
    for short, topic, prob in (
        ("sensor", "/network/sensor", "beta"),
        ("command", "/network/command", "alpha"),
    ):
        if topic in log.topics:
            delivered = log[topic]["delivered"].values
            steps = delivered.shape[0]
            count = delivered.sum(axis=0).astype(np.int64)
        else:
            steps, count = 0, np.zeros(n, np.int64)
        with np.errstate(invalid="ignore", divide="ignore"):
            frac = count / steps if steps else np.full(n, np.nan)
            stderr = np.sqrt(frac * (1 - frac) / steps) if steps else np.full(n, np.nan)
        out[f"{short}_delivered_fraction"] = (
            "site", frac, {"units": "1", "description": f"delivered fraction of {topic} packets"}
        )
        out[f"{short}_delivered_fraction_stderr"] = (
            "site", stderr, {"units": "1", "description": "binomial standard error of it"}
        )
        out[f"{short}_delivered"] = ("site", count, {"description": f"{topic} packets delivered"})
        out[f"{short}_steps"] = ((), steps, {"description": f"{topic} messages read"})
        configured = log.config.get(prob)
        if configured is not None and np.shape(configured) == (n,):
            out[prob] = (
                "site",
                np.asarray(configured, dtype=np.float64),
                {"units": "1", "description": f"configured success probability {prob}"},
            )
    return xr.Dataset(out, coords={"site": site}, attrs={"path": str(log.path)})
