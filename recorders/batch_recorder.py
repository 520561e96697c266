"""Recording a batch of missions: one MCAP log per mission, encoded column-wise (§6.1, DESIGN.md).

:class:`BatchRecorder` is the recording end of :func:`recorders.batch.record_batch`. Every
mission of a batch still gets its own log, written exactly as
:class:`recorders.recorder.MissionRecorder` writes one — the same header, ``mission`` metadata,
``model.npz`` attachment, schemas and channels, one JSON message per topic per step, the same
``mission_status`` and summary — because each log *is* a ``MissionRecorder`` (its ``open`` and
``close``); only the per-step path is replaced. Given the same numbers, the file is the same
bytes as a single mission's (tests/test_batch.py checks it).

Column-wise encoding. A step's messages are encoded for the whole batch at once: every float
field of every topic is one row of one ``(B·F, N)`` array encoded by one ``orjson.dumps`` (the
booleans by a second; the same shortest round-trip decimals, ``null`` for NaN,
``true``/``false``, as the per-message encoding), split into its rows, and each message is one
``bytes.join`` of a fixed template ``{"step":t,"name":[row],...}`` (the field order of
:mod:`pursuit_replay.schema`). The reference topic, identical across a batch that shares its
reference FPs, is encoded once for the whole batch.

Column-wise framing. With one or two steps a chunk (``flush_every`` 1 or 2) the MCAP records
are framed for the whole batch at once (:class:`_BatchChunks`): the Message heads, Chunk
heads, Message and Chunk indexes of the B logs are NumPy structured arrays filled in one pass,
each log's chunk body is one ``bytes.join`` and reaches its file by one ``os.write``. The bytes
are those of :class:`MissionRecorder`'s writer with the same ``flush_every`` (tests/test_batch.py
compares them); a chunk the fast path does not frame (larger than the chunk size) goes through
the writers' own path.

Crash safety is the recorder's: with ``flush_every=1`` each step ends with one chunk per log
handed to the operating system, so a SIGKILL loses at most the step being written, in every
log of the batch; with ``flush_every=2`` (what campaigns write) at most the last 2 steps.
``compression`` ``"zstd"`` (default, at
:data:`recorders.recorder.ZSTD_LEVEL`, the bytes of a single mission's log), ``"lz4"`` (needs
the ``lz4`` package; readers too) or ``"none"``.
"""

from __future__ import annotations

import os
import struct
import threading
import zlib
from collections.abc import Mapping, Sequence
from itertools import islice, repeat
from typing import Any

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


def _shared_zstd(level: int) -> Any:
    """One zstd compressor per level and thread for every log it writes: ``compress`` starts each
    frame afresh (the same bytes as a compressor of one's own), and one context instead of one
    per log keeps a batch's compression in cache (B contexts of ~1 MB each thrash it). Per
    thread, because a compressor is not thread-safe (a Dask worker runs chunks in threads)."""
    cache = getattr(_LOCAL, "zstd", None)
    if cache is None:
        cache = _LOCAL.zstd = {}
    compress = cache.get(level)
    if compress is None:
        import zstandard

        compress = cache[level] = zstandard.ZstdCompressor(level=level).compress
    return compress


class _StepWriter(Writer):
    """:class:`recorders.mcap_writer.Writer` with a fast path for the recorder's pattern: one
    step's messages, one per channel, forming one chunk of their own (the bytes of
    ``add_messages`` then ``flush`` on an empty chunk; tests/test_batch.py checks them)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        if self._compression == "zstd":
            self._compress = _shared_zstd(self._zstd_level)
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


# ---------------------------------------------------------------------------------------------
# one step of every log, framed column-wise

_MSG_HEAD_DTYPE = np.dtype([("op", "u1"), ("len", "<u8"), ("channel", "<u2"), ("seq", "<u4"),
                            ("log_time", "<u8"), ("publish_time", "<u8")])  # 31 bytes
def _message_index_dtype(steps: int) -> np.dtype:
    """A Message Index record of ``steps`` entries (log time, offset): 15 + 16·steps bytes."""
    return np.dtype([("op", "u1"), ("len", "<u8"), ("channel", "<u2"), ("n", "<u4"),
                     ("e", [("log_time", "<u8"), ("offset", "<u8")], (steps,))])


def _chunk_head_dtype(cs: int) -> np.dtype:
    return np.dtype([("op", "u1"), ("len", "<u8"), ("start", "<u8"), ("end", "<u8"),
                     ("usize", "<u8"), ("crc", "<u4"), ("comp", "u1", (cs,)),
                     ("csize", "<u8")])


def _chunk_index_dtype(k: int, cs: int) -> np.dtype:
    return np.dtype([("op", "u1"), ("len", "<u8"), ("start", "<u8"), ("end", "<u8"),
                     ("chunk_start", "<u8"), ("chunk_length", "<u8"), ("map_len", "<u4"),
                     ("map", [("channel", "<u2"), ("offset", "<u8")], (k,)),
                     ("mi_len", "<u8"), ("comp", "u1", (cs,)), ("csize", "<u8"),
                     ("usize", "<u8")])


_SLICES: dict[tuple[int, int], list[slice]] = {}


def _split(data: bytes, size: int, count: int) -> list[bytes]:
    """``data`` cut into ``count`` pieces of ``size`` bytes."""
    cuts = _SLICES.get((size, count))
    if cuts is None:
        if len(_SLICES) > 256:
            _SLICES.clear()
        cuts = _SLICES[(size, count)] = [slice(i, i + size) for i in range(0, size * count, size)]
    return list(map(data.__getitem__, cuts))


class _BatchChunks:
    """The chunks of every log of a batch, framed for the whole batch at once.

    A chunk holds ``steps`` (1 or 2) consecutive steps of a log: the bytes are those the
    writers' own path gives (:meth:`_StepWriter.write_step` for one step a chunk;
    ``add_messages`` for each step then ``flush`` for two: the messages, the chunk record, its
    message indexes; a chunk index and the statistics kept for the summary), but the record
    heads, message indexes and chunk indexes of the B logs are built as NumPy structured arrays
    in one pass, the chunk bodies by one ``bytes.join`` per log, and each log's chunk is handed
    to the operating system by one ``os.write`` (the writers' buffers are flushed first, and
    :meth:`sync` gives the writers their state back before anything else is written). So a
    chunk reaches every file before the next step begins: a SIGKILL loses at most the step
    being written (one step a chunk) or the last two steps (two a chunk: the first of a pair is
    held in memory until the second is written with it, as the writers' own path holds it in
    its open chunk).
    """

    def __init__(self, writers: Sequence[_StepWriter], cids: Sequence[int], steps: int = 1) -> None:
        if steps not in (1, 2):
            raise LogError(f"a batch chunk holds 1 or 2 steps, not {steps}")
        self.writers = list(writers)
        w0 = self.writers[0]
        nb, k = len(self.writers), len(cids)
        self.nb, self.k, self.steps = nb, k, steps
        self.cids = tuple(int(c) for c in cids)
        for w in self.writers:
            w._stream.flush()
        self.fds = [w._stream.fileno() for w in self.writers]
        self.pos = np.array([w._pos for w in self.writers], dtype=np.int64)
        self.data_crc = [w._data_crc for w in self.writers]
        self.data_crcs = w0._enable_data_crcs
        self.crcs = w0._enable_crcs
        self.compress = w0._compress
        self.limit = min(w._chunk_size for w in self.writers)
        cs = w0._compression_str
        self.cs = cs
        self.head = np.zeros(nb, dtype=_chunk_head_dtype(len(cs)))
        self.head["op"] = _OP_CHUNK
        self.head["comp"] = np.frombuffer(cs, dtype=np.uint8)
        mi_dtype = _message_index_dtype(steps)
        self.mi_size = mi_dtype.itemsize
        self.mi = np.zeros((nb, k), dtype=mi_dtype)
        self.mi["op"] = _OP_MESSAGE_INDEX
        self.mi["len"] = 6 + 16 * steps
        self.mi["channel"] = self.cids
        self.mi["n"] = 16 * steps
        self.k_mi = self.mi_size * np.arange(k, dtype=np.int64)
        ci = self.ci_template = np.zeros(nb, dtype=_chunk_index_dtype(k, len(cs)))
        ci["op"] = _OP_CHUNK_INDEX
        ci["len"] = 60 + 10 * k + len(cs)
        ci["map_len"] = 10 * k
        ci["map"]["channel"] = self.cids
        ci["mi_len"] = self.mi_size * k
        ci["comp"] = np.frombuffer(cs, dtype=np.uint8)
        self.msg_head = np.zeros((nb, k), dtype=_MSG_HEAD_DTYPE)
        self.msg_head["op"] = _OP_MESSAGE
        self.msg_head["channel"] = self.cids
        self.ci: list[np.ndarray] = []
        self.broken = False
        self.n_steps = 0
        self.t_min: np.ndarray | None = None
        self.t_max: np.ndarray | None = None
        #: the first step of a pair, not yet written: (t_ns, bodies, record lengths (B, k));
        #: n_steps, t_min and t_max count the written steps only
        self.pending: tuple[np.ndarray, list[bytes], np.ndarray] | None = None

    def heads(self, seq: int, t_ns: np.ndarray, lens: np.ndarray) -> list[bytes]:
        """The 31-byte Message record heads of a step's messages, ``lens`` (B, k) bytes of
        data each: B·k heads, mission-major (log b's k heads in channel order)."""
        h = self.msg_head
        h["len"] = lens + 22
        h["seq"] = seq
        if t_ns.ndim:
            t_ns = t_ns[:, None]
        h["log_time"] = t_ns
        h["publish_time"] = t_ns
        return _split(h.tobytes(), 31, self.nb * self.k)

    def fits(self, lens: np.ndarray) -> bool:
        """Whether a step of these data lengths (B, k) goes into the chunk the writers' own
        path would give it whole (it closes a chunk as soon as it exceeds the chunk size)."""
        usize = (lens + 31).sum(axis=1)
        if self.pending is not None:
            usize = usize + self.pending[2].sum(axis=1)
        return int(usize.max()) <= self.limit

    def write(self, t_ns: np.ndarray, bodies: list[bytes], lens: np.ndarray) -> None:
        """Take one step: ``bodies[b]`` the records of log b's step, ``lens`` (B, k) the data
        lengths of its k messages (channel order). With two steps a chunk, the first of a pair
        is held and written with the second."""
        nb, k = self.nb, self.k
        rec = lens + 31
        entries = self.mi["e"]  # (B, k, steps)
        if self.steps == 1:
            t0 = t_ns
            usize = rec.sum(axis=1)
            off = np.zeros((nb, k), dtype=np.int64)
            np.cumsum(rec[:, :-1], axis=1, out=off[:, 1:])
            entries["offset"][..., 0] = off
            entries["log_time"][..., 0] = t_ns[:, None] if t_ns.ndim else t_ns
        elif self.pending is None:
            self.pending = (t_ns, bodies, rec)
            return
        else:
            t0, first, rec0 = self.pending
            self.pending = None
            both = np.concatenate([rec0, rec], axis=1)  # (B, 2k): the chunk's records in order
            off = np.zeros((nb, 2 * k), dtype=np.int64)
            np.cumsum(both[:, :-1], axis=1, out=off[:, 1:])
            usize = off[:, -1] + both[:, -1]
            entries["offset"] = off.reshape(nb, 2, k).transpose(0, 2, 1)
            entries["log_time"][..., 0] = t0[:, None] if t0.ndim else t0
            entries["log_time"][..., 1] = t_ns[:, None] if t_ns.ndim else t_ns
            bodies = list(map(b"".join, zip(first, bodies)))
        self.n_steps += self.steps
        if self.t_min is None:
            self.t_min = np.zeros(nb, dtype=np.uint64)
            self.t_max = np.zeros(nb, dtype=np.uint64)
            self.t_min[:] = t0
            self.t_max[:] = t_ns
        else:
            np.minimum(self.t_min, t0, out=self.t_min)
            np.maximum(self.t_max, t_ns, out=self.t_max)
        mi = self.mi
        compressed = list(map(self.compress, bodies)) if self.compress is not None else bodies
        csize = np.fromiter(map(len, compressed), dtype=np.int64, count=nb)
        head = self.head
        body_len = 36 + len(self.cs) + csize
        head["len"] = body_len
        head["start"] = t0
        head["end"] = t_ns
        head["usize"] = usize
        if self.crcs:
            head["crc"] = np.fromiter(map(_crc32, bodies), dtype=np.uint32, count=nb)
        head["csize"] = csize
        chunk_length = 9 + body_len
        ci = self.ci_template.copy()
        ci["start"] = t0
        ci["end"] = t_ns
        ci["chunk_start"] = self.pos
        ci["chunk_length"] = chunk_length
        ci["map"]["offset"] = (self.pos + chunk_length)[:, None] + self.k_mi
        ci["csize"] = csize
        ci["usize"] = usize
        heads = _split(head.tobytes(), head.dtype.itemsize, nb)
        indexes = _split(mi.tobytes(), self.mi_size * k, nb)
        outs = list(map(b"".join, zip(heads, compressed, indexes)))
        if self.data_crcs:
            self.data_crc = list(map(_crc32, outs, self.data_crc))
        try:
            for fd, out in zip(self.fds, outs):
                if os.write(fd, out) != len(out):  # a short write (regular files: rare)
                    raise OSError(f"short write to file descriptor {fd}")
        except BaseException:
            self.broken = True  # some logs have this step, some not: none gets a summary
            raise
        self.pos += chunk_length + self.mi_size * k
        self.ci.append(ci)

    def sync(self) -> bool:
        """Hand every writer its state back (position, CRC, indexes, statistics, and a held
        step as its open chunk). Returns whether a step was held (each log is then one step
        into its next chunk)."""
        if self.broken:
            raise LogError("a step was written to only some logs of the batch")
        held = self.pending is not None
        if self.n_steps:
            ci = np.stack(self.ci) if self.ci else None  # (chunks, B)
            n_steps, n_chunks = self.n_steps, len(self.ci)
            for b, w in enumerate(self.writers):
                w._pos = int(self.pos[b])
                w._data_crc = self.data_crc[b]
                if ci is not None:
                    w._chunk_index_records.append(ci[:, b].tobytes())
                counts = w._channel_message_counts
                for c in self.cids:
                    counts[c] = counts.get(c, 0) + n_steps
                t0, t1 = int(self.t_min[b]), int(self.t_max[b])
                if w._message_count == 0 or t0 < w._message_start_time:
                    w._message_start_time = t0
                if t1 > w._message_end_time:
                    w._message_end_time = t1
                w._message_count += self.k * n_steps
                w._chunk_count += n_chunks
        if held:
            t_ns, bodies, rec = self.pending
            off = np.zeros_like(rec)
            np.cumsum(rec[:, :-1], axis=1, out=off[:, 1:])
            for b, w in enumerate(self.writers):
                t = int(t_ns[b]) if t_ns.ndim else int(t_ns)
                w._chunk_parts = [bodies[b]]
                w._chunk_len = int(rec[b].sum())
                w._chunk_index = {c: [t, int(o)] for c, o in zip(self.cids, off[b].tolist())}
                w._chunk_start = t
                w._chunk_end = t
        self.pending = None
        self.ci = []
        self.n_steps = 0
        self.t_min = self.t_max = None
        return held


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
        if getattr(self, "_fast", None) is not None:
            try:
                self._sync()
            except Exception:
                self.abandon()  # some logs hold a step the others lack: leave them cut
                raise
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

    def _sync(self) -> None:
        """End the column-wise framing: the writers (and each log's count of steps into its
        open chunk) take their state back, a held step as their open chunk."""
        fast, self._fast = self._fast, None
        held = fast.sync()
        for log in self.logs:
            log._since_flush = 1 if held else 0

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
        # one chunk per step, every writer on the fast layout: frame the batch column-wise
        self._fast = None
        every = {log._flush_every for log in self.logs}
        self._fast_steps = every.pop() if len(every) == 1 else 0
        self._fast_ok = self._fast_steps in (1, 2) and all(log._writer._fast_layout
                                                          for log in self.logs)
        self._plan(n)
        self._ref_all = self._shared_reference_rows() if self._shared_reference else None

    def _shared_reference_rows(self) -> list[bytes]:
        """The reference topic's rows of every step when the batch shares one reference: one
        ``(T·6, N)`` array encoded at once (row ``6 t + i``: step t's i-th field)."""
        pb, gn = self._p_bar[:, 0], self._g_n[:, 0]  # (T, N, 2)
        g = np.broadcast_to(self._G, pb.shape[:2])
        lv = np.broadcast_to(self._level[0], pb.shape[:2])
        cols = np.stack([pb[..., 0], pb[..., 1], gn[..., 0], gn[..., 1], g, lv], axis=1)
        return encode_rows(cols.reshape(-1, cols.shape[-1]))

    def _plan(self, n_sites: int) -> None:
        """Where each topic's fields sit in a step's two stacked arrays: the floats
        ``(B, F, N)`` and the booleans ``(B, 2, N)`` (each one ``orjson.dumps`` per step)."""
        floats = ["truth.p_tilde", "truth.x", "truth.y", "estimate.p_tilde_hat",
                  "estimate.p_tilde_std", "state.x", "state.y", "state.q_tilde",
                  "measurement.z_phi", "measurement.z_q", "command.u_commanded",
                  "command.u_applied"]
        if not self._shared_reference:
            floats += [f"reference.{f}" for f in schema.TOPICS["/frontal_points/reference"]
                       .field_names]
        bools = ["sensor.delivered", "network_command.delivered"]
        short = {"/frontal_points/truth": "truth", "/frontal_points/reference": "reference",
                 "/frontal_points/estimate": "estimate", "/vehicles/state": "state",
                 "/vehicles/measurement": "measurement", "/network/sensor": "sensor",
                 "/network/command": "network_command", "/controller/command": "command"}
        nb = len(self.logs)
        self._n_float, self._n_bool = len(floats), len(bools)
        self._fbuf = np.empty((nb, len(floats), n_sites))
        self._bbuf = np.empty((nb, len(bools), n_sites), dtype=bool)
        plan = []  # per topic (channel order): None (shared reference) or [(kind, index)]
        for topic in schema.REQUIRED_TOPICS:
            if topic == "/frontal_points/reference" and self._shared_reference:
                plan.append(None)
                continue
            where = []
            for name in schema.TOPICS[topic].field_names:
                key = f"{short[topic]}.{name}"
                where.append(("f", floats.index(key)) if key in floats else ("b", bools.index(key)))
            plan.append(where)
        self._topic_plan = plan
        # a message's length: its fixed text + its rows' lengths (one matrix product a step)
        k = len(plan)
        self._len_f = np.zeros((len(floats), k), dtype=np.int64)
        self._len_b = np.zeros((len(bools), k), dtype=np.int64)
        self._len_fixed = np.zeros(k, dtype=np.int64)  # without the step's digits
        for j, (topic, where) in enumerate(zip(schema.REQUIRED_TOPICS, plan)):
            seps = _SEPARATORS[topic]
            self._len_fixed[j] = len(b'{"step":') + sum(map(len, seps))
            for kind, i in where or ():
                (self._len_f if kind == "f" else self._len_b)[i, j] = 1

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
        """Encode step ``t`` of every mission column-wise and append it to every log.

        Every float field of every topic of the step is one row of one ``(B·F, N)`` array,
        encoded by one ``orjson.dumps`` (the booleans by a second) and split into its rows; a
        message is the bytes of its rows between its topic's fixed separators.
        """
        t = int(t)
        nb = len(self.logs)
        fl, bl = self._fbuf, self._bbuf
        cols = [self._truth[t], self._truth_x[t], self._truth_y[t], p_hat, p_std,
                pos[..., 0], pos[..., 1], q_tilde, z_phi, z_q, u_cmd, u_app]
        if not self._shared_reference:
            pb, gn = self._p_bar[t], self._g_n[t]
            cols += [pb[..., 0], pb[..., 1], gn[..., 0], gn[..., 1], self._G[t], self._level]
        for i, c in enumerate(cols):
            fl[:, i] = c
        bl[:, 0] = sensor
        bl[:, 1] = command
        nf, nbool = self._n_float, self._n_bool
        rows = {"f": encode_rows(fl.reshape(nb * nf, -1)), "b": encode_rows(bl.reshape(nb * nbool, -1))}
        lens = {"f": np.fromiter(map(len, rows["f"]), dtype=np.int64, count=nb * nf).reshape(nb, nf),
                "b": np.fromiter(map(len, rows["b"]), dtype=np.int64, count=nb * nbool).reshape(nb, nbool)}
        width = {"f": nf, "b": nbool}
        step_text = str(t).encode()
        msg_lens = lens["f"] @ self._len_f
        msg_lens += lens["b"] @ self._len_b
        msg_lens += self._len_fixed + len(step_text)
        # each topic: the pieces of its B messages (iterables of B items); column j of
        # msg_lens their lengths
        per_topic: list[list[Any]] = []
        for j, (topic, where) in enumerate(zip(schema.REQUIRED_TOPICS, self._topic_plan)):
            seps = _SEPARATORS[topic]
            prefix = b'{"step":' + step_text + seps[0]
            if where is None:  # one shared message for the batch
                ref = self._ref_all[6 * t : 6 * t + 6]
                msg = _join_one(prefix, seps, ref)
                per_topic.append([repeat(msg)])
                msg_lens[:, j] = len(msg)
                continue
            pieces: list[Any] = [repeat(prefix)]
            for i, (kind, c) in enumerate(where):
                if i:
                    pieces.append(repeat(seps[i]))
                pieces.append(rows[kind][c :: width[kind]])
            pieces.append(repeat(seps[-1]))
            per_topic.append(pieces)
        cids = list(self._cids)
        if self._field is not None:
            cids.append(self._ids["/field"])
            specs = schema.TOPICS["/field"].fields
            field_msgs = []
            for b, snap in enumerate(self._field):
                log = self.logs[b]
                values = dict(zip(("x", "y", "phi"), snap(t)))
                msg: dict[str, Any] = {"step": t}
                for spec in specs:  # the recorder's own checks and conversions
                    msg[spec.name] = log._checked("/field", t, spec, values[spec.name])
                log._check_grid(t, msg)
                field_msgs.append(orjson.dumps(msg, option=_OPT))
            per_topic.append([field_msgs])
            field_lens = np.fromiter(map(len, field_msgs), dtype=np.int64, count=nb)
            msg_lens = np.concatenate([msg_lens, field_lens[:, None]], axis=1)
        if self._t_ns_shared:
            t_ns = np.array(self.logs[0].log_time_ns(t), dtype=np.uint64)
        else:
            t_ns = np.array([log.log_time_ns(t) for log in self.logs], dtype=np.uint64)
        lens = msg_lens  # (B, k)
        fast = self._fast
        if fast is not None and not fast.fits(lens):
            self._sync()  # a chunk the fast path does not frame: the writers' own path
            fast = None
        if fast is None and self._fast_ok and all(
            not log._writer._chunk_parts and log._since_flush == 0
            and (log._last_step is None or t > log._last_step) for log in self.logs
        ):
            fast = _BatchChunks([log._writer for log in self.logs], cids, self._fast_steps)
            fast = self._fast = fast if fast.fits(lens) else None
        if fast is not None:
            heads = fast.heads(t, t_ns, lens)
            k = len(cids)
            cols_all: list[Any] = []
            for j, pieces in enumerate(per_topic):
                cols_all.append(heads[j::k])
                cols_all += pieces
            bodies = list(map(b"".join, zip(*cols_all)))
            fast.write(t_ns, bodies, lens)
            for log in self.logs:
                log._last_step = t
                log.steps_recorded += 1
            return
        msgs = [list(map(b"".join, islice(zip(*pieces), nb))) for pieces in per_topic]
        for b, log in enumerate(self.logs):
            log.write_encoded(t, int(t_ns) if t_ns.ndim == 0 else int(t_ns[b]),
                              [(cid, m[b]) for cid, m in zip(cids, msgs)])
