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

import struct
import threading
import zlib

import numpy as np
import orjson
from mcap.opcode import Opcode

from pursuit_replay import schema
from pursuit_replay.errors import LogError

from .mcap_writer import CompressionType, Writer, _message_indexes_struct

_crc32 = zlib.crc32
_OP_CHUNK = int(Opcode.CHUNK)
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


_MESSAGE_HEAD = struct.Struct("<BQHIQQ").pack
_OP_MESSAGE = int(Opcode.MESSAGE)
_OP_MESSAGE_INDEX = int(Opcode.MESSAGE_INDEX)
_OP_CHUNK_INDEX = int(Opcode.CHUNK_INDEX)


_LOCAL = threading.local()


def _shared_zstd() -> Any:
    """One zstd level-3 compressor per thread for every log it writes: ``compress`` starts each
    frame afresh (the same bytes as a compressor of one's own), and one context instead of one
    per log keeps a batch's compression in cache (B contexts of ~1 MB each thrash it). Per
    thread, because a compressor is not thread-safe (a Dask worker runs chunks in threads)."""
    compress = getattr(_LOCAL, "zstd", None)
    if compress is None:
        import zstandard

        compress = _LOCAL.zstd = zstandard.ZstdCompressor(level=3).compress
    return compress


class _StepWriter(Writer):
    """:class:`recorders.mcap_writer.Writer` with a fast path for the recorder's pattern: one
    step's messages, one per channel, forming one chunk of their own (the bytes of
    ``add_messages`` then ``flush`` on an empty chunk; tests/test_batch.py checks them)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        if self._compression == "zstd":
            self._compress = _shared_zstd()
        self._fast_layout = (self._use_chunking and self._message_indexes
                             and self._chunk_indexes)
        self._step_packers: dict[int, tuple[Any, Any]] = {}

    def write_step(self, log_time: int, sequence: int, messages: list[tuple[int, bytes]]) -> None:
        """``add_messages(log_time, log_time, sequence, messages)`` then ``flush()``.

        ``messages`` holds at most one message per channel (a step of the recorder).
        """
        if self._chunk_parts or not self._fast_layout:
            self.add_messages(log_time, log_time, sequence, messages)
            self.flush()
            return
        chunk_start = self._pos
        parts: list[bytes] = []
        values: list[int] = []
        off = 0
        for channel_id, data in messages:
            n = len(data)
            parts += (_MESSAGE_HEAD(_OP_MESSAGE, 22 + n, channel_id, sequence, log_time,
                                    log_time), data)
            values += (_OP_MESSAGE_INDEX, 22, channel_id, 16, log_time, off)
            off += 31 + n
        if off > self._chunk_size:  # a step larger than a chunk: the general path
            self.add_messages(log_time, log_time, sequence, messages)
            self.flush()
            return
        counts = self._channel_message_counts
        for channel_id, _ in messages:
            counts[channel_id] = counts.get(channel_id, 0) + 1
        chunk_data = b"".join(parts)
        if self._message_count == 0 or log_time < self._message_start_time:
            self._message_start_time = log_time
        if log_time > self._message_end_time:
            self._message_end_time = log_time
        self._chunk_count += 1
        k = len(messages)
        self._message_count += k
        compressed = self._compress(chunk_data) if self._compress is not None else chunk_data
        crc = _crc32(chunk_data) if self._enable_crcs else 0
        compression_str = self._compression_str
        body_len = 36 + len(compression_str) + len(compressed)
        chunk_length = 9 + body_len
        head = self._chunk_head(_OP_CHUNK, body_len, log_time, log_time, off, crc,
                                compression_str, len(compressed))
        at = chunk_start + chunk_length
        index_offsets: list[int] = []
        for i in range(k):
            index_offsets += (values[6 * i + 2], at + 31 * i)
        packers = self._step_packers.get(k)
        if packers is None:
            packers = self._step_packers[k] = (
                _message_indexes_struct((2,) * k).pack,
                struct.Struct(f"<BQQQQQI{'HQ' * k}Q{len(compression_str)}sQQ").pack,
            )
        self._chunk_index_records.append(
            packers[1](
                _OP_CHUNK_INDEX, 60 + 10 * k + len(compression_str), log_time, log_time,
                chunk_start, chunk_length, 10 * k, *index_offsets, 31 * k,
                compression_str, len(compressed), off,
            )
        )
        self._emit(b"".join((head, compressed, packers[0](*values))))
        self._stream.flush()


def _writer_for(compression: str) -> type[Writer]:
    if compression == "zstd":
        return _StepWriter
    kind = CompressionType.LZ4 if compression == "lz4" else CompressionType.NONE

    class _Writer(_StepWriter):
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
        self._last_step = step
        self.steps_recorded += 1
        self._since_flush += 1
        if self._since_flush >= self._flush_every:
            writer.write_step(t_ns, step, messages)  # add_messages + flush, fast
            self._since_flush = 0
        else:
            writer.add_messages(t_ns, t_ns, step, messages)

    def clock(self) -> tuple[float, int, float]:
        """What a step's log time depends on: ``dt_s``, the time origin and its unit."""
        return (self._dt_s, self._origin_ns, self._time_unit_s)

    def log_time_ns(self, step: int) -> int:
        """A step's log time, by :class:`MissionRecorder`'s rule (``write_step``)."""
        return schema.step_to_ns(step, self._dt_s, origin_ns=self._origin_ns,
                                 time_unit_s=self._time_unit_s)

    def channel_ids(self) -> dict[str, int]:
        return {topic: layout[0] for topic, layout in self._layouts.items()}


def _separators(topic: str) -> tuple[bytes, ...]:
    """The constant text around a topic's rows: before the first, between, after the last."""
    names = schema.TOPICS[topic].field_names
    return (b',"' + names[0].encode() + b'":[',
            *(b'],"' + name.encode() + b'":[' for name in names[1:]), b"]}")


_SEPARATORS = {topic: _separators(topic) for topic in schema.TOPICS}


def _join_one(prefix: bytes, seps: tuple[bytes, ...], rows: Sequence[bytes]) -> bytes:
    parts = [prefix, rows[0]]
    for sep, row in zip(seps[1:], rows[1:]):
        parts += (sep, row)
    parts.append(seps[-1])
    return b"".join(parts)


def _assemble1(p: bytes, s: tuple[bytes, ...], c: list[list[bytes]]) -> list[bytes]:
    e = s[1]
    return [b"".join((p, a, e)) for a in c[0]]


def _assemble2(p: bytes, s: tuple[bytes, ...], c: list[list[bytes]]) -> list[bytes]:
    s1, e = s[1], s[2]
    return [b"".join((p, a, s1, b, e)) for a, b in zip(c[0], c[1])]


def _assemble3(p: bytes, s: tuple[bytes, ...], c: list[list[bytes]]) -> list[bytes]:
    s1, s2, e = s[1], s[2], s[3]
    return [b"".join((p, a, s1, b, s2, d, e)) for a, b, d in zip(c[0], c[1], c[2])]


def _assemble_n(p: bytes, s: tuple[bytes, ...], c: list[list[bytes]]) -> list[bytes]:
    return [_join_one(p, s, rows) for rows in zip(*c)]


_ASSEMBLE = {1: _assemble1, 2: _assemble2, 3: _assemble3, 4: _assemble_n, 5: _assemble_n,
             6: _assemble_n}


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
        self._ids: dict[str, int] = {}
        self.failed: dict[int, str] = {}

    # -- lifecycle -----------------------------------------------------------------------------
    def open(self) -> None:
        """Create every log (header, configuration, attachment, schemas, channels)."""
        for log in self.logs:
            log.path.parent.mkdir(parents=True, exist_ok=True)
            log.open()
        self._ids = self.logs[0].channel_ids() if self.logs else {}
        self._cids = [self._ids[topic] for topic in schema.REQUIRED_TOPICS]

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

    def abandon(self) -> None:
        """Close every file without finishing it (the files are beyond repair)."""
        for log in self.logs:
            log._abandon()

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
        # one log time per step for the batch when every log has the same clock
        self._t_ns_shared = len({log.clock() for log in self.logs}) == 1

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
        per_topic: list[list[bytes]] = []
        for topic, cols in topics:
            seps = _SEPARATORS[topic]
            prefix = b'{"step":' + step_text + seps[0]
            if len(cols[0]) == 1 and nb > 1:  # one shared message for the batch
                per_topic.append([_join_one(prefix, seps, [c[0] for c in cols])] * nb)
            else:
                per_topic.append(_ASSEMBLE[len(cols)](prefix, seps, cols))
        ids = self._cids
        per_mission = [list(zip(ids, msgs)) for msgs in zip(*per_topic)]
        if self._field is not None:
            cid = self._ids["/field"]
            specs = schema.TOPICS["/field"].fields
            for b, snap in enumerate(self._field):
                log = self.logs[b]
                values = dict(zip(("x", "y", "phi"), snap(t)))
                msg: dict[str, Any] = {"step": int(t)}
                for spec in specs:  # the recorder's own checks and conversions
                    msg[spec.name] = log._checked("/field", int(t), spec, values[spec.name])
                log._check_grid(int(t), msg)
                per_mission[b].append((cid, orjson.dumps(msg, option=_OPT)))
        t = int(t)
        t_ns0 = self.logs[0].log_time_ns(t) if self._t_ns_shared else None
        for b, log in enumerate(self.logs):
            log.write_encoded(t, log.log_time_ns(t) if t_ns0 is None else t_ns0, per_mission[b])
