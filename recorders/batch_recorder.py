"""Recording a batch of missions: one MCAP log per mission, encoded column-wise (§6.1, DESIGN.md).

:class:`BatchRecorder` is the recording end of :func:`recorders.batch.record_batch`. Every
mission of a batch still gets its own log, written exactly as
:class:`recorders.recorder.MissionRecorder` writes one — the same header, ``mission`` metadata,
``model.npz`` attachment, schemas and channels, one JSON message per topic per step, the same
``mission_status`` and summary — because each log *is* a ``MissionRecorder`` (its ``open`` and
``close``); only the per-step path is replaced. Given the same numbers, the file is the same
bytes as a single mission's (tests/test_batch.py checks it).

Column-wise encoding. A step's messages are encoded for the whole batch at once: each field is
one ``orjson.dumps`` of its ``(B, N)`` array (the same shortest round-trip decimals, ``null``
for NaN, ``true``/``false``, as the per-message encoding), split into its B rows, and each
message is one ``bytes.join`` of a fixed template ``{"step":t,"name":[row],...}`` (the field
order of :mod:`pursuit_replay.schema`). The reference topic, identical across a batch that
shares its reference FPs, is encoded once per step for all missions.

Crash safety is the recorder's: with ``flush_every=1`` (default) each step ends with one chunk
per log pushed to the operating system, so a SIGKILL loses at most the step being written, in
every log of the batch. ``flush_every=2`` halves the chunk and compression work and loses at
most the last 2 steps. ``compression`` ``"zstd"`` (default, mcap's level 3, the bytes of a single
mission's log), ``"lz4"`` (needs the ``lz4`` package; readers too) or ``"none"``.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import orjson

from pursuit_replay import schema
from pursuit_replay.errors import LogError

from .mcap_writer import CompressionType, Writer
from .recorder import DEFAULT_CHUNK_SIZE, MissionRecorder

__all__ = ["BatchRecorder", "COMPRESSIONS", "encode_rows"]

COMPRESSIONS: tuple[str, ...] = ("zstd", "lz4", "none")
_OPT = orjson.OPT_SERIALIZE_NUMPY


def encode_rows(values: np.ndarray) -> list[bytes]:
    """The JSON text of each row of a ``(B, N)`` array, as ``orjson`` writes a 1-D row, without
    its brackets: one ``orjson.dumps`` for the whole array."""
    arr = np.ascontiguousarray(values)
    text = orjson.dumps(arr, option=_OPT)
    return text[2:-2].split(b"],[")


def _writer_for(compression: str) -> type[Writer]:
    if compression == "zstd":
        return Writer
    kind = CompressionType.LZ4 if compression == "lz4" else CompressionType.NONE

    class _Writer(Writer):
        def __init__(self, *args: Any, compression: Any = None, **kwargs: Any) -> None:
            super().__init__(*args, compression=kind, **kwargs)

    return _Writer


class _Log(MissionRecorder):
    """One mission's log of a batch: a :class:`MissionRecorder` fed pre-encoded steps."""

    def write_encoded(self, step: int, t_ns: int, messages: list[tuple[int, bytes]]) -> None:
        """Record one step whose messages are already encoded (channel order)."""
        writer = self._writer
        if self._state != "open" or writer is None:
            raise LogError(f"{self.path}: write_encoded({step}) on a recorder that is not open")
        if self._last_step is not None and step <= self._last_step:
            raise LogError(f"{self.path}: step {step} does not follow step {self._last_step}")
        writer.add_messages(t_ns, t_ns, step, messages)
        self._last_step = step
        self.steps_recorded += 1
        self._since_flush += 1
        if self._since_flush >= self._flush_every:
            writer.flush()
            self._since_flush = 0

    def channel_ids(self) -> dict[str, int]:
        return {topic: layout[0] for topic, layout in self._layouts.items()}


def _template(topic: str) -> tuple[bytes, tuple[bytes, ...]]:
    """``'{"step":'`` and the separators before each field's row of a topic's message."""
    names = schema.TOPICS[topic].field_names
    seps = tuple(b',"' + name.encode() + b'":[' for name in names)
    return b'{"step":', seps


class BatchRecorder:
    """Write the logs of a batch of missions (the sink of :func:`recorders.batch.record_batch`).

    Parameters
    ----------
    paths : sequence of path
        One ``.mcap`` per mission.
    configs : sequence of mapping
        Each mission's configuration (as for :class:`MissionRecorder`).
    attachments : sequence of mapping, optional
        Each mission's attachments (``{"model.npz": arrays or npz bytes}``); a sweep shares one
        design's encoded bytes between its missions.
    field_topic : bool
        Register ``/field`` (each mission's snapshot is encoded per mission).
    compression : {"zstd", "lz4", "none"}
        Chunk compression.
    flush_every : int
        Steps per chunk (1: a SIGKILL loses at most the step being written; 2: the last 2).
    chunk_size : int
        As :class:`MissionRecorder`.
    """

    def __init__(
        self,
        paths: Sequence[str | os.PathLike[str]],
        configs: Sequence[Mapping[str, Any]],
        *,
        attachments: Sequence[Mapping[str, Any] | None] | None = None,
        field_topic: bool = False,
        compression: str = "zstd",
        flush_every: int = 1,
        chunk_size: int = DEFAULT_CHUNK_SIZE,
    ) -> None:
        if compression not in COMPRESSIONS:
            raise LogError(
                f"unknown compression {compression!r}; choose one of {', '.join(COMPRESSIONS)}"
            )
        if len(paths) != len(configs):
            raise LogError(f"{len(paths)} log paths but {len(configs)} configurations")
        atts = list(attachments) if attachments is not None else [None] * len(paths)
        if len(atts) != len(paths):
            raise LogError(f"{len(paths)} log paths but {len(atts)} attachment sets")
        writer_class = _writer_for(compression)
        self.logs: list[_Log] = []
        for path, cfg, att in zip(paths, configs, atts):
            log = _Log(path, cfg, attachments=att, field_topic=field_topic,
                       flush_every=flush_every, chunk_size=chunk_size)
            log._writer_class = writer_class
            self.logs.append(log)
        self.field_topic = field_topic
        self._dt = [float(c["dt_s"]) for c in configs]
        self._ids: dict[str, int] = {}
        self.failed: dict[int, str] = {}

    # -- lifecycle -----------------------------------------------------------------------------
    def open(self) -> None:
        """Create every log (header, configuration, attachment, schemas, channels)."""
        for log in self.logs:
            log.path.parent.mkdir(parents=True, exist_ok=True)
            log.open()
        self._ids = self.logs[0].channel_ids() if self.logs else {}

    def close(self, error: str | None = None) -> None:
        """Finish every open log: ``complete``, or ``failed`` with ``error``."""
        first: BaseException | None = None
        for i, log in enumerate(self.logs):
            if log._state != "open":
                continue
            try:
                log.close(error=self.failed.get(i, error))
            except Exception as exc:  # noqa: BLE001 - finish the others, then report
                log._abandon()
                first = first or exc
        if first is not None:
            raise first

    # -- the engine's sink -------------------------------------------------------------------
    def begin(
        self,
        *,
        truth: np.ndarray,
        truth_xy: np.ndarray,
        p_bar: np.ndarray,
        g_n: np.ndarray,
        G: np.ndarray,
        level: np.ndarray,
        field: Sequence[Any] | None,
    ) -> None:
        """Take the mission-constant arrays: truth ``(T, B, N)``, positions, reference."""
        nb = len(self.logs)
        self._truth = truth
        self._truth_x = np.ascontiguousarray(truth_xy[..., 0])
        self._truth_y = np.ascontiguousarray(truth_xy[..., 1])
        self._p_bar = p_bar
        self._g_n = g_n
        self._G = np.asarray(G)
        n = truth.shape[2]
        self._level = np.ascontiguousarray(np.broadcast_to(level, (nb, n)))
        self._shared_reference = p_bar.shape[1] == 1 and bool(np.all(level == level[0]))
        self._field = field if self.field_topic else None
        self._t_ns_shared = len(set(self._dt)) == 1

    def _ref_rows(self, t: int) -> list[list[bytes]]:
        pb, gn = self._p_bar[t], self._g_n[t]
        g = self._G[t]
        if self._shared_reference:
            cols = [pb[0, :, 0], pb[0, :, 1], gn[0, :, 0], gn[0, :, 1], g, self._level[0]]
            return [encode_rows(np.ascontiguousarray(c)[None, :]) for c in cols]
        nb = len(self.logs)
        cols = [pb[..., 0], pb[..., 1], gn[..., 0], gn[..., 1],
                np.broadcast_to(g, (nb, g.shape[-1])), self._level]
        return [encode_rows(np.broadcast_to(c, (nb, c.shape[-1]))) for c in cols]

    def step(
        self,
        t: int,
        *,
        pos: np.ndarray,
        q_tilde: np.ndarray,
        p_hat: np.ndarray,
        p_std: np.ndarray,
        z_phi: np.ndarray,
        z_q: np.ndarray,
        sensor: np.ndarray,
        command: np.ndarray,
        u_cmd: np.ndarray,
        u_app: np.ndarray,
    ) -> None:
        """Encode step ``t`` of every mission column-wise and append it to every log."""
        step_text = str(int(t)).encode()
        topics: list[tuple[str, list[list[bytes]]]] = [
            ("/frontal_points/truth", [encode_rows(self._truth[t]), encode_rows(self._truth_x[t]),
                                       encode_rows(self._truth_y[t])]),
            ("/frontal_points/reference", self._ref_rows(t)),
            ("/frontal_points/estimate", [encode_rows(p_hat), encode_rows(p_std)]),
            ("/vehicles/state", [encode_rows(pos[..., 0]), encode_rows(pos[..., 1]),
                                 encode_rows(q_tilde)]),
            ("/vehicles/measurement", [encode_rows(z_phi), encode_rows(z_q)]),
            ("/network/sensor", [encode_rows(sensor)]),
            ("/network/command", [encode_rows(command)]),
            ("/controller/command", [encode_rows(u_cmd), encode_rows(u_app)]),
        ]
        nb = len(self.logs)
        per_mission: list[list[tuple[int, bytes]]] = [[] for _ in range(nb)]
        ids = self._ids
        for topic, cols in topics:
            head, seps = _template(topic)
            cid = ids[topic]
            prefix = head + step_text
            if len(cols[0]) == 1 and nb > 1:  # one shared message for the batch
                parts = [prefix]
                for sep, col in zip(seps, cols):
                    parts += (sep, col[0], b"]")
                parts.append(b"}")
                msg = b"".join(parts)
                for lst in per_mission:
                    lst.append((cid, msg))
                continue
            for b in range(nb):
                parts = [prefix]
                for sep, col in zip(seps, cols):
                    parts += (sep, col[b], b"]")
                parts.append(b"}")
                per_mission[b].append((cid, b"".join(parts)))
        if self._field is not None:
            cid = ids["/field"]
            specs = schema.TOPICS["/field"].fields
            for b, snap in enumerate(self._field):
                log = self.logs[b]
                values = dict(zip(("x", "y", "phi"), snap(t)))
                msg: dict[str, Any] = {"step": int(t)}
                for spec in specs:  # the recorder's own checks and conversions
                    msg[spec.name] = log._checked("/field", int(t), spec, values[spec.name])
                log._check_grid(int(t), msg)
                per_mission[b].append((cid, orjson.dumps(msg, option=_OPT)))
        t_ns0 = schema.step_to_ns(t, self._dt[0]) if self._t_ns_shared else None
        for b, log in enumerate(self.logs):
            t_ns = t_ns0 if t_ns0 is not None else schema.step_to_ns(t, self._dt[b])
            log.write_encoded(int(t), t_ns, per_mission[b])
