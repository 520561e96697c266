"""The one MCAP scan core of the consumer side, and the contract reader built on it (DESIGN.md).

Every reader of a mission log — :func:`pursuit_replay.replay.open_log` (xarray), the analyzer
of the paper's Fig. 10 statistics (§6.2.2), the Rerun exporter, ``info`` and the resume of
``record``/``sweep`` — goes through this module, so a log reads the same whichever command
opens it.

Two layers:

* :func:`scan_mcap` walks any valid MCAP file (mcap.dev/spec): chunked or not, with or without
  a summary, message indexes or CRCs, any chunk size, ``zstd``/``lz4``/uncompressed chunks,
  records padded past their known fields, private opcodes, Schema and Channel records in any
  chunk (including chunks whose messages are all on unwanted channels) and messages in any file
  order. It keeps the messages of the topics asked for and hands them back ordered by log time,
  then file order. A file cut short (a crash, a full disk) reads as ``truncated`` with every
  complete chunk kept; a failed CRC (chunk, data section, summary, attachment) or a record that
  does not parse before the end is corruption (:class:`~pursuit_replay.errors.LogError`).
* :func:`read_log` applies the log contract: it decodes and checks the configuration, the
  status, every channel of the pursuit schema and the values of the messages it decodes, all
  with the pure functions of :mod:`pursuit_replay.schema`, and returns plain arrays
  (:class:`LogArrays`). :func:`log_status` is its cheap form for resume (no message decoded).

Bounded resources (:class:`ScanLimits`). Only regular files are read (a FIFO, a device or a
directory is refused before any read, so nothing blocks); a declared chunk size above the cap or
the file's own bounds is refused before allocating; decompression is streamed and stops at the
declared size; the total decompressed bytes per file and the records inside chunks that carry
nothing (neither message nor definition) are capped. Array sizes from the metadata are never
allocated before the data confirm them.

Why our own parser, not mcap's public readers. They build one Python object per record. On
ten 176-step synthetic mission logs (15,840 messages in 1,760 chunks; one run, this 2-core
machine under load), taking mcap's ``make_reader(f).iter_messages()`` plus ``json.loads`` as
1×: mcap's ``StreamReader`` over every record, no JSON, is 1.7×; this scan of every record, no
JSON, is 9.1×; and :func:`read_log` of the two topics a Fig. 10 analysis needs, decoded and
every value checked, is 7.0×. mcap's public ``Writer`` and readers remain the reference the
tests hold this parser against (``tests/test_scan.py``, ``tests/test_foreign_writers.py``);
``benchmarks/bench_read.py`` prints the figures.

Fast paths, each proven against the general one (``tests/test_scan_fast.py``: the same result
or the same error on the recorder's logs, mcap ``Writer`` logs of every profile, thousands of
built layouts and byte edits). A whole file (ending in its footer) is first read by the *fast
walk*: the summary's chunk indexes say where the chunks and message index records are and each
chunk's message index says where its messages start; neither is trusted, both are checked as
chains of records with a few numpy calls over the whole file (every record where the one before
ends, of the kind expected, the last ending where the chunk or the run ends), and the chunks
are decompressed and CRC-checked in one pass. Whatever the fast walk does not handle or doubts
(no summary, definitions or padding between records it vouches for, a message before its
channel, a cut, any failed check) reads the file again through the general walk, which names
the problem. The per-site number topics are checked on their bytes in one pass
(:mod:`pursuit_replay.schema`) and ``/field`` by :func:`field_arrays_fast`, each falling back
to the general checks when unsure.

Nothing in a log is executed: messages and metadata are JSON, attachments are bytes.
"""

from __future__ import annotations

import gc
import os
import stat
import struct
import warnings
import zlib
from collections.abc import Collection, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from . import schema
from .errors import LogError

__all__ = [
    "ScanLimits",
    "DEFAULT_LIMITS",
    "SchemaRecord",
    "ChannelRecord",
    "McapScan",
    "LogArrays",
    "LogStatus",
    "TruncatedLogWarning",
    "ForeignTopicWarning",
    "scan_mcap",
    "read_log",
    "log_status",
    "field_arrays_fast",
    "PREFETCH_MIN_BYTES",
    "PREFETCH_MAX_BYTES",
]

MAGIC = b"\x89MCAP0\r\n"
_FOOTER_LENGTH = 1 + 8 + 8 + 8 + 4  # opcode, record length, summary_start, offset_start, crc

_OP_HEADER, _OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK = 1, 2, 3, 4, 5, 6
_OP_MESSAGE_INDEX, _OP_ATTACHMENT, _OP_METADATA, _OP_DATA_END = 0x07, 0x09, 0x0C, 0x0F

_REC = struct.Struct("<BQ")  # opcode, record length
_HEAD = struct.Struct("<BQH")  # opcode, record length, and a message's channel id
_MSG_HEADER = 2 + 4 + 8 + 8
_U16, _U32, _U64 = struct.Struct("<H"), struct.Struct("<I"), struct.Struct("<Q")
_CHUNK_HEAD = struct.Struct("<QQQI")  # start time, end time, uncompressed size, uncompressed crc
_SCHEMA_CHANNEL = struct.Struct("<HH")
_MSG_FAST_HEAD = struct.Struct("<BQHIQ")  # opcode, length, channel id, sequence, log time

_MiB = 1 << 20
_UNDEFINED: Any = object()


class TruncatedLogWarning(UserWarning):
    """A log ends before its footer: it was cut (crash, full disk); complete messages are kept."""


class ForeignTopicWarning(UserWarning):
    """A log carries topics outside the pursuit schema; they are ignored."""


@dataclass(frozen=True)
class ScanLimits:
    """Caps on what one log may make a reader allocate or do.

    Attributes
    ----------
    max_file_bytes : int
        Largest file read (it is read whole).
    max_chunk_bytes : int
        Largest declared uncompressed size of one chunk (and of the arrays of one attachment).
    max_decompressed_bytes : int
        Total uncompressed bytes of all chunks of one file.
    max_idle_records : int
        Records inside chunks that are neither messages nor schema/channel definitions
        (padding, private opcodes): a real log holds none; a crafted one can hold millions.
    """

    max_file_bytes: int = 4 * 1024 * _MiB
    max_chunk_bytes: int = 512 * _MiB
    max_decompressed_bytes: int = 4 * 1024 * _MiB
    max_idle_records: int = 100_000

    def __post_init__(self) -> None:
        for name in ("max_file_bytes", "max_chunk_bytes", "max_decompressed_bytes",
                     "max_idle_records"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"ScanLimits.{name} must be a positive integer, not {value!r}")


DEFAULT_LIMITS = ScanLimits()


@dataclass(frozen=True)
class SchemaRecord:
    id: int
    name: str
    encoding: str
    data: bytes


@dataclass(frozen=True)
class ChannelRecord:
    id: int
    schema_id: int
    topic: str
    message_encoding: str
    metadata: dict[str, str] = field(default_factory=dict)


@dataclass(frozen=True, eq=False)
class McapScan:
    """What :func:`scan_mcap` found in one file.

    ``messages`` maps a channel id (of a wanted topic) to its log times (int64) and payloads
    (zero-copy views into the file or a decompressed chunk), ordered by log time, then by file
    order. ``order`` gives, per channel, each message's position in the whole file (for a merge
    over channels in the same order).
    """

    path: Path
    size: int
    truncated: bool
    profile: str
    library: str
    schemas: dict[int, SchemaRecord]
    channels: dict[int, ChannelRecord]
    metadata: dict[str, dict[str, str]]
    attachments: dict[str, bytes]
    message_count: int
    messages: dict[int, tuple[np.ndarray, list[memoryview]]] = field(repr=False)
    order: dict[int, np.ndarray] = field(repr=False)

    def topic_messages(self, topic: str) -> tuple[np.ndarray, list[memoryview]]:
        """Log times and payloads of one topic (every channel on it, merged in order)."""
        ids = [cid for cid, ch in self.channels.items() if ch.topic == topic and cid in self.messages]
        if not ids:
            return np.empty(0, np.int64), []
        if len(ids) == 1:
            return self.messages[ids[0]]
        times = np.concatenate([self.messages[c][0] for c in ids])
        seq = np.concatenate([self.order[c] for c in ids])
        payloads = [p for c in ids for p in self.messages[c][1]]
        idx = np.lexsort((seq, times))
        return times[idx], [payloads[i] for i in idx]

    def iter_messages(self) -> Iterator[tuple[ChannelRecord, int, memoryview]]:
        """Every kept message as ``(channel, log_time_ns, payload)``, by log time, then file order."""
        rows = [(int(t), int(s), cid, k) for cid, (times, _p) in self.messages.items()
                if cid in self.channels
                for k, (t, s) in enumerate(zip(times, self.order[cid]))]
        rows.sort()
        for t, _s, cid, k in rows:
            yield self.channels[cid], t, self.messages[cid][1][k]


class _Cut(Exception):
    """The data end inside a record: the file was cut there."""


class _Corrupt(Exception):
    pass


class _Unsure(Exception):
    """The fast walk met something it does not handle: the general walk reads the file again."""


def _kind(mode: int) -> str:
    if stat.S_ISDIR(mode):
        return "a directory"
    if stat.S_ISFIFO(mode):
        return "a FIFO (named pipe)"
    if stat.S_ISCHR(mode):
        return "a character device"
    if stat.S_ISBLK(mode):
        return "a block device"
    if stat.S_ISSOCK(mode):
        return "a socket"
    return "not a regular file"


def _read_file(p: Path, limits: ScanLimits) -> bytes:
    """The bytes of a regular file; anything else is refused before a read can block."""
    try:
        fd = os.open(p, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0))
    except OSError as exc:
        raise LogError(f"{p}: cannot read the log: {exc.strerror or exc}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise LogError(f"{p}: cannot read the log: it is {_kind(st.st_mode)}, not a regular file")
        if st.st_size > limits.max_file_bytes:
            raise LogError(
                f"{p}: the file has {st.st_size} bytes, more than the reader's cap of "
                f"{limits.max_file_bytes} (ScanLimits.max_file_bytes)"
            )
        chunks, left = [], st.st_size
        while left > 0:  # a file still being written reads as the prefix it had when opened
            piece = os.read(fd, min(left, 64 * _MiB))
            if not piece:
                break
            chunks.append(piece)
            left -= len(piece)
        return chunks[0] if len(chunks) == 1 else b"".join(chunks)
    except OSError as exc:
        raise LogError(f"{p}: cannot read the log: {exc.strerror or exc}") from None
    finally:
        os.close(fd)


def _ends_with_footer(data: bytes) -> bool:
    footer_at = len(data) - len(MAGIC) - _FOOTER_LENGTH
    return (
        footer_at >= len(MAGIC)
        and data.endswith(MAGIC)
        and data[footer_at] == _OP_FOOTER
        and int.from_bytes(data[footer_at + 1 : footer_at + 9], "little") == _FOOTER_LENGTH - 9
    )


def _string(buf: Any, pos: int, end: int) -> tuple[str, int]:
    if pos + 4 > end:
        raise _Corrupt("a string runs past its record")
    (n,) = _U32.unpack_from(buf, pos)
    pos += 4
    if pos + n > end:
        raise _Corrupt("a string runs past its record")
    try:
        return bytes(buf[pos : pos + n]).decode(), pos + n
    except UnicodeDecodeError:
        raise _Corrupt("a string is not UTF-8") from None


def _string_map(buf: Any, pos: int, end: int) -> tuple[dict[str, str], int]:
    if pos + 4 > end:
        raise _Corrupt("a map runs past its record")
    (n,) = _U32.unpack_from(buf, pos)
    pos += 4
    stop = pos + n
    if stop > end:
        raise _Corrupt("a map runs past its record")
    out: dict[str, str] = {}
    while pos < stop:
        k, pos = _string(buf, pos, stop)
        v, pos = _string(buf, pos, stop)
        out[k] = v
    return out, stop


def _blob(buf: Any, pos: int, end: int, width: struct.Struct) -> tuple[Any, int]:
    if pos + width.size > end:
        raise _Corrupt("a byte array runs past its record")
    (n,) = width.unpack_from(buf, pos)
    pos += width.size
    if pos + n > end:
        raise _Corrupt("a byte array runs past its record")
    return buf[pos : pos + n], pos + n


class _Walker:
    """The state of one scan: definitions, metadata, kept messages."""

    def __init__(self, p: Path, buf: bytes, topics: Collection[str] | None, limits: ScanLimits,
                 *, fast: bool = False):
        self.p = p
        #: chunks through :meth:`chunk_fast` (any doubt raises; the caller then walks again
        #: with ``fast=False``, which names any problem)
        self.fast = fast
        #: fast walk: (record offset, body, end) of each chunk, read at the end (finish_fast)
        self.deferred: list[tuple[int, int, int]] = []
        #: fast walk: offsets of the top-level message index records, and how many came before
        #: each chunk (those after chunk k and before chunk k + 1 follow chunk k)
        self.index_at: Any = []
        self.index_mark: Any = []
        #: the deferred chunks as an (n, 3) array and the message index records before
        #: ``index_at``, when :meth:`walk_fast` laid them out at once
        self.spans: np.ndarray | None = None
        self.index_np = np.empty(0, np.int64)
        self.buf = buf
        self.topics = None if topics is None else frozenset(topics)
        self.limits = limits
        self.schemas: dict[int, SchemaRecord] = {}
        self.channels: dict[int, ChannelRecord] = {}
        self.metadata: dict[str, dict[str, str]] = {}
        self.attachments: dict[str, bytes] = {}
        # channel id -> [times, payloads, file order]; None: a known channel not wanted
        self.buckets: dict[int, list[list] | None] = {}
        self.count = 0
        self.idle = 0
        self.decompressed = 0
        self.profile = ""
        self.library = ""
        self._zstd: Any = None
        #: chunk record offset -> its records decompressed ahead (:func:`_prefetch_zstd`)
        self.prefetched: dict[int, bytes] = {}

    # -- definitions --------------------------------------------------------------------------
    def definition(self, buf: Any, op: int, body: int, end: int) -> None:
        if op == _OP_SCHEMA:
            if body + 2 > end:
                raise _Corrupt("a schema record is too short")
            (sid,) = _U16.unpack_from(buf, body)
            name, q = _string(buf, body + 2, end)
            enc, q = _string(buf, q, end)
            data, _ = _blob(buf, q, end, _U32)
            rec = SchemaRecord(sid, name, enc, bytes(data))
            old = self.schemas.get(sid)
            if old is not None and old != rec:
                raise _Corrupt(f"schema id {sid} is defined twice, differently")
            self.schemas[sid] = rec
            return
        if body + 4 > end:
            raise _Corrupt("a channel record is too short")
        cid, sid = _SCHEMA_CHANNEL.unpack_from(buf, body)
        topic, q = _string(buf, body + 4, end)
        enc, q = _string(buf, q, end)
        meta, _ = _string_map(buf, q, end)
        ch = ChannelRecord(cid, sid, topic, enc, meta)
        old_ch = self.channels.get(cid)
        if old_ch is not None:
            if old_ch != ch:
                raise _Corrupt(f"channel id {cid} is defined twice, differently")
            return
        self.channels[cid] = ch
        wanted = self.topics is None or topic in self.topics
        if cid in self.buckets:  # its messages came first: keep or drop them now
            if not wanted:
                self.buckets[cid] = None
        else:
            self.buckets[cid] = [[], [], []] if wanted else None

    # -- records --------------------------------------------------------------------------------
    def records(self, data: Any, start: int, stop: int) -> int:
        """Walk the top-level records of ``data[start:stop]``; returns where the walk ended (the
        end of the data-end record, or the footer). A record past ``stop`` is a cut."""
        unpack_rec = _REC.unpack_from
        fast = self.fast
        chunk = self.defer_chunk if fast else self.chunk
        off = start
        while off < stop:
            if off + 9 > stop:
                raise _Cut()
            op, length = unpack_rec(data, off)
            body = off + 9
            nxt = body + length
            if nxt > stop:
                raise _Cut()
            if op == _OP_MESSAGE_INDEX:
                if fast:  # where the chunk's messages are said to start (checked, see finish_fast)
                    self.index_at.append(off)
            elif op == _OP_CHUNK:
                chunk(off, body, nxt)
            elif op == _OP_MESSAGE:
                if fast:  # a message outside chunks: the general walk reads the file
                    raise _Unsure()
                self.chunk_records(data, body - 9, nxt)
            elif op == _OP_SCHEMA or op == _OP_CHANNEL:
                if fast and self.deferred:  # after a chunk: its order with the chunks' matters
                    raise _Unsure()
                self.definition(data, op, body, nxt)
            elif op == _OP_METADATA:
                name, q = _string(data, body, nxt)
                meta, _ = _string_map(data, q, nxt)
                old = self.metadata.get(name)
                if old is not None and old != meta:
                    raise _Corrupt(f"two {name!r} metadata records disagree")
                self.metadata[name] = meta
            elif op == _OP_ATTACHMENT:
                self.attachment(data, body, nxt)
            elif op == _OP_HEADER:
                self.profile, q = _string(data, body, nxt)
                self.library, _ = _string(data, q, nxt)
            elif op == _OP_DATA_END:
                if length < 4:
                    raise _Corrupt("the data-end record is too short")
                (crc,) = _U32.unpack_from(data, body)
                if crc and zlib.crc32(memoryview(data)[:off]) != crc:
                    raise LogError(
                        f"{self.p}: corrupt MCAP: the data section fails its CRC check; "
                        "re-record the mission"
                    )
                return nxt
            elif op == _OP_FOOTER:
                return off
            # anything else (indexes, statistics, private opcodes) is skipped by its length
            off = nxt
        return off

    def chunk_records(self, data: Any, start: int, stop: int) -> None:
        """Walk the records of a decompressed chunk (or one top-level message): messages are
        kept per channel as zero-copy views, definitions read, anything else counted as idle."""
        unpack_rec, unpack_head, unpack_time = _REC.unpack_from, _HEAD.unpack_from, _U64.unpack_from
        get = self.buckets.get
        view = memoryview(data)
        off = start
        count = self.count
        while off < stop:
            if off + 11 <= stop:  # opcode, length and (for a message) its channel id at once
                op, length, cid = unpack_head(data, off)
            elif off + 9 <= stop:
                (op, length), cid = unpack_rec(data, off), -1
            else:
                raise _Corrupt("a record header runs past the end of its chunk")
            body = off + 9
            nxt = body + length
            if nxt > stop:
                raise _Corrupt(f"a record (opcode {op:#x}) runs past the end of its chunk")
            if op == _OP_MESSAGE:
                if length < _MSG_HEADER:
                    raise _Corrupt("a message record is too short")
                b = get(cid, _UNDEFINED)
                if b is not None:
                    if b is _UNDEFINED:  # a message before its channel: keep until defined
                        b = self.buckets[cid] = [[], [], []]
                    b[0].append(unpack_time(data, body + 6)[0])
                    b[1].append(view[body + _MSG_HEADER : nxt])
                    b[2].append(count)
                count += 1
            elif op == _OP_SCHEMA or op == _OP_CHANNEL:
                self.definition(data, op, body, nxt)
            else:
                self.idle += 1
                if self.idle > self.limits.max_idle_records:
                    raise LogError(
                        f"{self.p}: its chunks hold more than {self.limits.max_idle_records} "
                        "records that are neither messages nor definitions "
                        "(ScanLimits.max_idle_records); refusing to walk them"
                    )
            off = nxt
        self.count = count

    def attachment(self, data: Any, body: int, end: int) -> None:
        q = body + 16
        if q > end:
            raise _Corrupt("an attachment record is too short")
        name, q = _string(data, q, end)
        _media, q = _string(data, q, end)
        blob, q = _blob(data, q, end, _U64)
        if q + 4 > end:
            raise _Corrupt("an attachment record is too short")
        (crc,) = _U32.unpack_from(data, q)
        if crc and zlib.crc32(memoryview(data)[body:q]) != crc:
            raise LogError(f"{self.p}: corrupt MCAP: attachment {name!r} fails its CRC check")
        self.attachments[name] = bytes(blob)

    def chunk(self, start: int, body: int, end: int) -> None:
        buf = self.buf
        if body + _CHUNK_HEAD.size + 4 > end:
            raise _Corrupt("a chunk record is too short")
        _t0, _t1, usize, crc = _CHUNK_HEAD.unpack_from(buf, body)
        q = body + _CHUNK_HEAD.size
        (n,) = _U32.unpack_from(buf, q)
        q += 4
        if q + n + 8 > end:
            raise _Corrupt("a chunk record is too short")
        compression = buf[q : q + n]
        q += n
        (rlen,) = _U64.unpack_from(buf, q)
        q += 8
        if q + rlen > end:
            raise _Corrupt("a chunk's records run past its record")
        limits = self.limits
        if usize > limits.max_chunk_bytes:
            raise LogError(
                f"{self.p}: the chunk at byte {start} declares {usize} uncompressed bytes, more "
                f"than the reader's cap of {limits.max_chunk_bytes} (ScanLimits.max_chunk_bytes)"
            )
        self.decompressed += usize
        if self.decompressed > limits.max_decompressed_bytes:
            raise LogError(
                f"{self.p}: its chunks declare more than {limits.max_decompressed_bytes} "
                "uncompressed bytes in all (ScanLimits.max_decompressed_bytes)"
            )
        records = memoryview(buf)[q : q + rlen]
        data = self.prefetched.pop(start, None)  # checked below like any other
        if data is not None:
            pass
        elif compression == b"zstd":
            zstd = self._zstd
            if zstd is None:
                import zstandard

                zstd = self._zstd = zstandard.ZstdDecompressor()
            try:
                if zstd_frame_size(records) == usize:
                    data = zstd.decompress(records)  # allocates the declared (capped) size
                else:  # no or another size in the frame: stream, stopping past the declared size
                    with zstd.stream_reader(records, read_across_frames=True) as r:
                        data = r.read(usize + 1)
            except zstd_error as exc:
                raise LogError(f"{self._bad(start)} does not decompress (zstd: {exc})") from None
        elif compression == b"":
            data = records
        else:
            data = self.decompress(start, compression, records, usize)
        if len(data) != usize:
            raise LogError(f"{self._bad(start)} holds {len(data)} bytes once decompressed, not "
                           f"the {usize} it declares")
        if crc and zlib.crc32(data) != crc:
            raise LogError(f"{self._bad(start)} fails its CRC check (re-record the mission)")
        try:
            self.chunk_records(data, 0, usize)
        except _Corrupt as exc:
            raise LogError(f"{self._bad(start)}: {exc}") from None

    def walk_fast(self) -> None:
        """The fast walk's :meth:`records` of the whole file.

        The summary's chunk index records say where every chunk and message index record of
        the data section starts. Never trusted, only checked: when those offsets, sorted, are
        records one after the other (each starting where the one before ends, every one a
        chunk or a message index record, opcode 0x06 or 0x07), the records before the first
        are walked up to exactly its start and the records after the last from exactly its end,
        the general walk would meet exactly these records between them, and only note them
        (:meth:`defer_chunk`; a message index record is passed over): so they are noted at
        once, with a few numpy calls. The run ends at the first record the summary does not
        list (a metadata record written before the last chunk, say); what follows is walked
        record by record, as is the whole file without a summary that says where a chunk is.
        """
        buf = self.buf
        plan = self._summary_plan()
        if plan is None:
            self.records(buf, len(MAGIC), len(buf))
            return
        first, after, chunks, index = plan
        if self.records(buf, len(MAGIC), first) != first or self.deferred or len(self.index_at):
            raise _Unsure()  # a data end before the first chunk, or chunks the summary missed
        self.spans = np.stack([chunks, chunks + 9, self._plan_ends], axis=1)
        self.deferred = [(0, 0, 0)] * chunks.size  # counted and tested for truth only
        self.index_np = index  # records after ``after`` may add to index_at
        self.index_mark = np.searchsorted(index, chunks)
        self.records(buf, after, len(buf))

    def _summary_plan(self) -> tuple[int, int, np.ndarray, np.ndarray] | None:
        """``(first, after, chunk starts, message index starts)`` of the checked run of chunks
        and message indexes from ``first`` to ``after`` (see :meth:`walk_fast`), or None."""
        buf = self.buf
        footer_at = len(buf) - len(MAGIC) - _FOOTER_LENGTH
        summary_start = _U64.unpack_from(buf, footer_at + 9)[0]
        if not len(MAGIC) < summary_start < footer_at:
            return None
        at, off, unpack = [], summary_start, _REC.unpack_from
        while off < footer_at:
            op, length = unpack(buf, off)
            nxt = off + 9 + length
            if nxt > footer_at:
                return None
            if op == 0x08:  # a chunk index
                at.append(off)
            off = nxt
        if len(at) < 2:
            return None
        top = _rows(buf)
        p = np.asarray(at, np.int64)
        length = top[p + 1]
        if np.any(length < 44):
            return None
        starts = top[p + 25]
        map_len = (top[p + 41] & 0xFFFFFFFF).astype(np.int64)
        if np.any(map_len.astype(np.uint64) + 44 > length) or np.any(map_len % 10):
            return None
        entries = map_len // 10
        m = int(entries.sum())
        before = np.cumsum(entries) - entries
        pos = np.repeat(p + 47 - 10 * before, entries) + 10 * np.arange(m)  # each entry's offset
        index = top[pos]
        limit = np.uint64(summary_start)
        if np.any(starts >= limit) or np.any(index >= limit):
            return None
        cand = np.sort(np.concatenate([starts, index]).astype(np.int64))  # a repeat: no chain
        head = top[cand]
        op = head & 0xFF
        rec_len = top[cand + 1]
        if np.any((op != _OP_CHUNK) & (op != _OP_MESSAGE_INDEX)) or np.any(
                rec_len > (summary_start - 9 - cand).astype(np.uint64)):
            return None
        nxt = cand + 9 + rec_len.astype(np.int64)
        gap = np.flatnonzero(nxt[:-1] != cand[1:])
        if gap.size:  # the run ends at the first record the summary does not list
            cand, op, nxt = cand[: gap[0] + 1], op[: gap[0] + 1], nxt[: gap[0] + 1]
        chunk = op == _OP_CHUNK
        if not chunk.any():
            return None
        self._plan_ends = nxt[chunk]
        return int(cand[0]), int(nxt[-1]), cand[chunk], cand[~chunk]

    def defer_chunk(self, start: int, body: int, end: int) -> None:
        """The fast walk's :meth:`chunk`: note where the chunk is; :meth:`finish_fast` reads it."""
        if self.spans is not None:  # a chunk after the run the summary vouched for
            self.deferred = [tuple(r) for r in self.spans.tolist()]
            self.index_mark = np.asarray(self.index_mark).tolist()
            self.spans = None
        self.deferred.append((start, body, end))
        self.index_mark.append(len(self.index_np) + len(self.index_at))

    def finish_fast(self) -> None:
        """Read the chunks noted by the fast walk, in file order, as :meth:`chunk` would.

        Only the plain case: every chunk zstd (its frame declaring the chunk's size), lz4 or
        uncompressed, its records filling the chunk record, within the caps, all of them
        declaring no more than :data:`_BATCH_MAX_BYTES`; anything else raises
        :class:`_Unsure` (the caller then walks the file again with the general walk, which
        names any problem). Each chunk is decompressed and its size and CRC checked exactly as
        :meth:`chunk` does.

        Records inside the chunks. The message index records after each chunk say where its
        messages start; they are never trusted, only checked: a chunk whose claimed offsets,
        sorted, start at 0, each at the end of the record before, the last ending at the
        chunk's end, every one a message record (opcode 0x05, at least the 22 bytes of a
        message header) holds exactly the records the general walk would find there, one after
        the other, and nothing else. Such chunks are read with a few numpy calls for the whole
        file; the chunks up to the last one that fails the check (or has no index) are walked
        one record at a time first (:meth:`chunk_records_fast`), so every definition and
        message is taken in file order. A message on a channel not defined by then raises.
        """
        chunks = self.deferred
        if not chunks:
            return
        buf, limits = self.buf, self.limits
        n = len(chunks)
        spans = self.spans if self.spans is not None else np.array(chunks, np.int64).reshape(n, 3)
        body, end = spans[:, 1], spans[:, 2]
        if np.any(body + 40 > end):  # the chunk header with an empty name
            raise _Unsure()
        top = _rows(buf)
        usize = _u64(top, body + 16)
        name_len = _u64(top, body + 28) & 0xFFFFFFFF
        zstd = _u64(top, body + 28) == _ZSTD_NAME
        lz4 = (_u64(top, body + 28) & 0xFFFFFFFFFFFFFF) == _LZ4_NAME
        if not np.all(zstd | lz4 | (name_len == 0)) or np.any(usize > limits.max_chunk_bytes):
            raise _Unsure()
        q = body + 32 + name_len.astype(np.int64)
        if np.any(q + 8 > end):
            raise _Unsure()
        rlen = _u64(top, q)
        q += 8
        if np.any(rlen != (end - q).astype(np.uint64)):
            raise _Unsure()
        sizes = usize.astype(np.int64)
        total = self.decompressed + int(sizes.sum())
        if total > min(limits.max_decompressed_bytes, _BATCH_MAX_BYTES):
            raise _Unsure()
        view = memoryview(buf)
        records = [view[a:b] for a, b in zip(q.tolist(), end.tolist())]
        sizes_l = sizes.tolist()
        datas: list[Any]
        if zstd.all():
            try:
                if list(map(zstd_frame_size, records)) != sizes_l:
                    raise _Unsure()
                z = self._zstd
                if z is None:
                    import zstandard

                    z = self._zstd = zstandard.ZstdDecompressor()
                datas = list(map(z.decompress, records))
            except zstd_error:
                raise _Unsure() from None
        else:
            datas = [self._one(r, u, k) for r, u, k in
                     zip(records, sizes_l, (zstd + 2 * lz4).tolist())]
        if list(map(len, datas)) != sizes_l:
            raise _Unsure()
        crc = _u64(top, body + 24) & 0xFFFFFFFF
        got = np.fromiter(map(zlib.crc32, datas), np.int64, n)
        if np.any((crc != 0) & (got != crc.astype(np.int64))):
            raise _Unsure()
        self.decompressed = total
        cat = datas[0] if n == 1 else b"".join(datas)  # the chunks' records laid end to end
        bases = np.zeros(n + 1, np.int64)
        np.cumsum(sizes, out=bases[1:])
        rows = _rows(cat)
        first, g, nxt = self._checked_index(top, rows, bases)
        for k in range(first):  # chunks the index does not vouch for: one record at a time
            self.chunk_records_fast(datas[k], sizes_l[k])
        if g.size == 0:
            return
        cids = _u64(rows, g + 9) & 0xFFFF
        defined = np.zeros(1 << 16, bool)
        defined[list(self.buckets)] = True
        if not defined[cids].all():
            raise _Unsure()  # a message before its channel: the general walk's business
        count = self.count
        self.count = count + int(g.size)
        times = _u64(rows, g + 15)
        mv = memoryview(cat)
        buckets = self.buckets
        for cid in np.flatnonzero(np.bincount(cids)).tolist():
            b = buckets[cid]
            if b is None:
                continue
            idx = np.flatnonzero(cids == cid)
            b[0].extend(times[idx].tolist())
            b[1].extend([mv[a:e] for a, e in zip((g[idx] + (9 + _MSG_HEADER)).tolist(),
                                                  nxt[idx].tolist())])
            b[2].extend((idx + count).tolist())

    def _one(self, records: Any, usize: int, kind: int) -> Any:
        """One chunk's records decompressed as :meth:`chunk` does (kind 1 zstd, 2 lz4, 0 none)."""
        if kind == 0:
            return records
        if kind == 1:
            z = self._zstd
            if z is None:
                import zstandard

                z = self._zstd = zstandard.ZstdDecompressor()
            try:
                if zstd_frame_size(records) != usize:
                    raise _Unsure()
                return z.decompress(records)
            except zstd_error:
                raise _Unsure() from None
        return self.decompress(0, b"lz4", records, usize)

    def _checked_index(self, top: np.ndarray, rows: np.ndarray,
                       bases: np.ndarray) -> tuple[int, np.ndarray, np.ndarray]:
        """``(first, starts, ends)``: chunks ``first:`` are vouched for by their message indexes
        (see :meth:`finish_fast`); ``starts`` / ``ends`` are where their message records start
        and end in the chunks' records laid end to end (chunk ``k`` at ``bases[k]``), in file
        order. ``top`` / ``rows``: :func:`_rows` of the file and of the records."""
        n = bases.size - 1
        none = np.empty(0, np.int64)
        at = self.index_np
        if self.index_at:
            at = np.concatenate([at, np.asarray(self.index_at, np.int64)])
        filled = bases[1:] > bases[:-1]
        if at.size == 0:
            return (int(np.flatnonzero(filled)[-1]) + 1 if filled.any() else 0), none, none
        # the chunk each index record follows (-1: one before the first chunk)
        owner = np.searchsorted(np.asarray(self.index_mark, np.int64), np.arange(at.size),
                                side="right") - 1
        # the walk read each record whole, and the footer follows: 8 bytes at +11 are inside
        length = _u64(top, at + 1)
        arrlen = (_u64(top, at + 11) & 0xFFFFFFFF).astype(np.int64)
        ok = (length >= 6) & (owner >= 0)
        entries = np.where(ok & (arrlen.astype(np.uint64) <= length - 6), arrlen // 16, 0)
        m = int(entries.sum())
        bad = filled.copy()  # until a message is found at the chunk's start
        if m:
            before = np.cumsum(entries) - entries
            pos = np.repeat(at + 23 - 16 * before, entries) + 16 * np.arange(m)
            offset = _u64(top, pos)
            c = np.repeat(owner, entries)
            inside = offset < (bases[c + 1] - bases[c]).astype(np.uint64)
            bad[c[~inside]] = True
            c = c[inside]
            g = bases[c] + offset[inside].astype(np.int64)
            order = np.argsort(g, kind="stable")
            g, c = g[order], c[order]
            end = bases[c + 1]
            room = end - g
            head = _u64(rows, np.minimum(g, rows.shape[0] - 1))  # opcode and 7 length bytes
            length = _u64(rows, np.minimum(g + 1, rows.shape[0] - 1))
            good = ((room >= 9 + _MSG_HEADER) & ((head & 0xFF) == _OP_MESSAGE)
                    & (length >= _MSG_HEADER) & (length <= (room - 9).astype(np.uint64)))
            nxt = g + 9 + np.where(good, length, 0).astype(np.int64)
            last = np.ones(g.size, bool)
            last[:-1] = c[1:] != c[:-1]
            target = np.where(last, end, np.append(g[1:], 0))
            first_of = np.ones(g.size, bool)
            first_of[1:] = last[:-1]
            good &= (nxt == target) & (~first_of | (g == bases[c]))
            bad[c[first_of & good]] = False
            bad[c[~good]] = True
        failed = np.flatnonzero(bad)
        first = int(failed[-1]) + 1 if failed.size else 0
        if first == n or not m:
            return first, none, none
        keep = c >= first
        return first, g[keep], nxt[keep]

    def chunk_records_fast(self, data: Any, stop: int) -> None:
        """:meth:`chunk_records` of a whole decompressed chunk holding only messages on defined
        channels and schema/channel definitions (what every writer puts in a chunk); anything
        else (a message before its channel, a padding or private record, a record that does not
        fit) raises :class:`_Unsure`. One ``unpack`` per message reads its opcode, length,
        channel and log time at once."""
        unpack = _MSG_FAST_HEAD.unpack_from
        get = self.buckets.get
        view = memoryview(data)
        count = self.count
        last = stop - 23  # every message and definition record is at least 23 bytes
        off = 0
        while off < stop:
            if off > last:
                raise _Unsure()
            op, length, cid, _seq, log_time = unpack(data, off)
            nxt = off + 9 + length
            if nxt > stop:
                raise _Unsure()
            if op == _OP_MESSAGE and length >= _MSG_HEADER:
                b = get(cid, _UNDEFINED)
                if b is not None:
                    if b is _UNDEFINED:
                        raise _Unsure()
                    b[0].append(log_time)
                    b[1].append(view[off + 31 : nxt])
                    b[2].append(count)
                count += 1
            elif op == _OP_SCHEMA or op == _OP_CHANNEL:
                self.definition(data, op, off + 9, nxt)
            else:
                raise _Unsure()
            off = nxt
        self.count = count

    def _bad(self, start: int) -> str:
        return f"{self.p}: corrupt MCAP: the chunk at byte {start}"

    def decompress(self, start: int, compression: bytes, records: Any, usize: int) -> Any:
        name = compression.decode("utf-8", "replace")
        if name == "lz4":
            try:
                import lz4.frame
            except ImportError:
                raise LogError(f"{self.p}: the chunk at byte {start} is lz4-compressed; install "
                               "the lz4 package to read it") from None
            try:
                return lz4.frame.LZ4FrameDecompressor().decompress(bytes(records), max_length=usize + 1)
            except RuntimeError as exc:
                raise LogError(f"{self._bad(start)} does not decompress (lz4: {exc})") from None
        raise LogError(f"{self.p}: the chunk at byte {start} uses compression {name!r}, which this "
                       "reader does not know (it reads zstd, lz4 and uncompressed chunks)")


try:
    from zstandard import ZstdError as zstd_error
    from zstandard import frame_content_size as zstd_frame_size
except ImportError:  # pragma: no cover - zstandard is a dependency
    zstd_error = OSError

    def zstd_frame_size(data: Any) -> int:
        raise LogError("a chunk is zstd-compressed; install the zstandard package to read it")


#: decompress a file's zstd chunks on several threads when they declare at least this much in all
PREFETCH_MIN_BYTES = 8 << 20
#: and at most this much (the chunks are then held at once, not one after another)
PREFETCH_MAX_BYTES = 512 << 20
#: a file smaller than ``PREFETCH_MIN_BYTES / _PREFETCH_FILE_RATIO`` is not looked at for
#: prefetching (its chunks would have to compress more than 8×: telemetry JSON compresses 1.3–5×);
#: only the speed of such a file's read depends on this, never what is read
_PREFETCH_FILE_RATIO = 8


def _rows(buf: Any) -> np.ndarray:
    """The bytes ``buf`` as the little-endian uint64 starting at each of its offsets ``0 ..
    len - 8`` (overlapping, unaligned; no copy)."""
    if len(buf) < 8:
        buf = bytes(8)
    return np.ndarray(shape=(len(buf) - 7,), dtype="<u8", buffer=buf, strides=(1,))


def _u64(rows: np.ndarray, pos: np.ndarray) -> np.ndarray:
    """The little-endian uint64 at each of ``pos`` (each ``< len(rows)``) of :func:`_rows`."""
    return rows[pos]


_ZSTD_NAME = np.uint64(int.from_bytes(b"\x04\x00\x00\x00zstd", "little"))
_LZ4_NAME = np.uint64(int.from_bytes(b"\x03\x00\x00\x00lz4", "little"))


#: the fast walk reads files whose chunks declare at most this much in all (their records are
#: then held at once); larger files go through the general walk, one chunk after another
_BATCH_MAX_BYTES = 64 << 20

#: walk whole files (ending in a footer) with :meth:`_Walker.chunk_fast` first; False: the
#: general walk only (the tests compare the two, the benchmark times both)
_FAST_WALK = True


def _prefetch_zstd(buf: bytes, limits: ScanLimits) -> dict[int, bytes]:
    """Decompress the top-level zstd chunks of ``buf`` ahead, on up to 4 threads (zstd releases
    the GIL): ``{chunk record offset: records}``.

    Only an optimisation: it reads the record framing without judging it and stops at the first
    thing it does not expect (a cut, a footer, a chunk whose frame does not declare the chunk's
    size, a chunk above the caps); a chunk that fails to decompress is left out. The walk then
    uses a prefetched chunk only where it reaches that very record, after the same size, cap
    and CRC checks as any chunk, and decompresses everything else itself (naming any problem).
    Small files (< :data:`PREFETCH_MIN_BYTES` declared) and one-core machines do not use it;
    a file under ``PREFETCH_MIN_BYTES / 8`` bytes is not even walked for it (a 176-step log's
    framing costs about 1.5 ms to walk, for nothing).
    """
    threads = min(4, os.cpu_count() or 1)
    if threads < 2 or len(buf) * _PREFETCH_FILE_RATIO < PREFETCH_MIN_BYTES:
        return {}
    try:
        import zstandard
    except ImportError:  # pragma: no cover - zstandard is a dependency
        return {}
    jobs: list[tuple[int, Any, int]] = []
    total = 0
    off, end = len(MAGIC), len(buf)
    try:
        while off + 9 <= end:
            op, length = _REC.unpack_from(buf, off)
            body, nxt = off + 9, off + 9 + length
            if nxt > end or op == _OP_FOOTER or op == _OP_DATA_END:
                break
            if op == _OP_CHUNK:
                _t0, _t1, usize, _crc = _CHUNK_HEAD.unpack_from(buf, body)
                q = body + _CHUNK_HEAD.size
                (n,) = _U32.unpack_from(buf, q)
                q += 4
                compression = buf[q : q + n]
                q += n
                (rlen,) = _U64.unpack_from(buf, q)
                q += 8
                if q + rlen > nxt or usize > limits.max_chunk_bytes:
                    break
                if compression == b"zstd":
                    records = memoryview(buf)[q : q + rlen]
                    if zstd_frame_size(records) != usize:
                        break
                    total += usize
                    if total > min(limits.max_decompressed_bytes, PREFETCH_MAX_BYTES):
                        return {}
                    jobs.append((off, records, usize))
            off = nxt
    except (struct.error, zstd_error, ValueError, LogError):
        pass
    if total < PREFETCH_MIN_BYTES or len(jobs) < 2:
        return {}
    import threading
    from concurrent.futures import ThreadPoolExecutor

    local = threading.local()

    def one(job: tuple[int, Any, int]) -> tuple[int, bytes | None]:
        z = getattr(local, "z", None)
        if z is None:
            z = local.z = zstandard.ZstdDecompressor()
        try:
            return job[0], z.decompress(job[1])
        except zstd_error:
            return job[0], None

    with ThreadPoolExecutor(max_workers=threads) as pool:
        return {k: v for k, v in pool.map(one, jobs) if v is not None}


def scan_mcap(
    path: str | os.PathLike[str],
    *,
    topics: Collection[str] | None = None,
    limits: ScanLimits = DEFAULT_LIMITS,
) -> McapScan:
    """Walk one MCAP file front to back, keeping the messages of ``topics``.

    Parameters
    ----------
    path : path-like
        A regular file.
    topics : collection of str or None, keyword-only
        Topics whose messages to keep (None: every topic). Every schema, channel, metadata and
        attachment record is read whatever the filter, from wherever it sits.
    limits : ScanLimits, keyword-only

    Returns
    -------
    McapScan

    Raises
    ------
    LogError
        Not a regular file, not MCAP, a failed CRC, a record that does not parse before the end
        of the file, a chunk above the caps or of an unknown compression.
    """
    p = Path(path)
    if not isinstance(limits, ScanLimits):
        raise TypeError(f"limits must be a ScanLimits, not {type(limits).__name__}")
    buf = _read_file(p, limits)
    if len(buf) < len(MAGIC) or buf[: len(MAGIC)] != MAGIC:
        what = "an empty file" if not buf else "its first bytes are not the MCAP magic"
        raise LogError(f"{p}: not an MCAP file ({what})")
    whole = _ends_with_footer(buf)
    prefetched = _prefetch_zstd(buf, limits)
    w = None
    if _FAST_WALK and whole and not prefetched:
        w = _Walker(p, buf, topics, limits, fast=True)
        w.prefetched = dict(prefetched)
        try:
            w.walk_fast()
            w.finish_fast()
        except (_Unsure, _Cut, _Corrupt, LogError):
            w = None  # read again by the general walk below, which names any problem
    if w is not None:
        truncated = False
        _check_summary_crc(p, buf)
    else:
        w = _Walker(p, buf, topics, limits)
        w.prefetched = prefetched
        truncated = False
        try:
            w.records(buf, len(MAGIC), len(buf))
        except _Cut:
            if whole:
                raise LogError(f"{p}: corrupt MCAP: a record runs past the end of the file") from None
            truncated = True
        except _Corrupt as exc:
            raise LogError(f"{p}: corrupt MCAP: {exc}") from None
        else:
            if not whole:
                truncated = True  # the data end read, the summary or footer cut
            else:
                _check_summary_crc(p, buf)
    messages: dict[int, tuple[np.ndarray, list[memoryview]]] = {}
    order: dict[int, np.ndarray] = {}
    for cid, b in w.buckets.items():
        if b is None:
            continue
        if cid not in w.channels:  # messages on a channel never defined
            raise LogError(f"{p}: corrupt MCAP: messages on channel {cid}, which has no channel record")
        times = np.fromiter(b[0], dtype=np.uint64, count=len(b[0])).astype(np.int64)
        seq = np.asarray(b[2], dtype=np.int64)
        payloads = b[1]
        if times.size > 1 and np.any(times[1:] < times[:-1]):
            idx = np.argsort(times, kind="stable")
            times, seq, payloads = times[idx], seq[idx], [payloads[i] for i in idx]
        messages[cid] = (times, payloads)
        order[cid] = seq
    return McapScan(p, len(buf), truncated, w.profile, w.library, w.schemas, w.channels,
                    w.metadata, w.attachments, w.count, messages, order)


def _check_summary_crc(p: Path, data: bytes) -> None:
    footer_at = len(data) - len(MAGIC) - _FOOTER_LENGTH
    summary_start, _offset_start, crc = struct.unpack_from("<QQI", data, footer_at + 9)
    if crc == 0:
        return
    start = summary_start or footer_at
    if not len(MAGIC) <= start <= footer_at:
        raise LogError(f"{p}: corrupt MCAP: the footer's summary start {summary_start} is outside the file")
    got = zlib.crc32(memoryview(data)[start : footer_at + _FOOTER_LENGTH - 4])
    if got != crc:
        raise LogError(f"{p}: corrupt MCAP: the summary section fails its CRC check "
                       f"(expected {crc}, calculated {got})")


# ------------------------------------------------------------------------------------------------
# the contract


@dataclass(frozen=True)
class LogArrays:
    """One log read through the contract (:func:`read_log`).

    Attributes
    ----------
    path : str
    config : dict
        The ``mission`` metadata, each value JSON-decoded and checked
        (:func:`pursuit_replay.schema.decode_config`).
    status : {"complete", "failed", "incomplete"}
    error : str or None
        The recorder's error text of a failed mission.
    truncated : bool
        The file was cut before its footer.
    steps_recorded : int or None
    topics : tuple of str
        Topics of the pursuit schema present in the log, in schema order.
    message_count : int
        Messages in the file, every channel.
    arrays : dict
        ``{topic: {field: ndarray}}`` for the topics decoded, plus ``"step"`` and
        ``"log_time_ns"`` per topic, ordered by step (which the checks require to increase
        with log time). Per-site fields are ``(T, N)``; ``/field`` gives ``x`` ``(nx,)``, ``y``
        ``(ny,)`` and ``phi`` ``(T, ny, nx)``.
    schema_version : str
    ignored_topics : tuple of str
        Topics outside the pursuit schema (ignored, named in one :class:`ForeignTopicWarning`).
    attachments : dict
        Attachment bytes by name.
    time_range_ns : tuple of int
        Earliest and latest log time of the messages of pursuit topics ((0, 0) if none).
    message_counts : dict
        Messages per pursuit topic present.
    """

    path: str
    config: dict[str, Any]
    status: schema.Status
    error: str | None
    truncated: bool
    steps_recorded: int | None
    topics: tuple[str, ...]
    message_count: int
    arrays: dict[str, dict[str, np.ndarray]] = field(repr=False)
    schema_version: str = ""
    ignored_topics: tuple[str, ...] = ()
    attachments: dict[str, bytes] = field(default_factory=dict, repr=False)
    time_range_ns: tuple[int, int] = (0, 0)
    message_counts: dict[str, int] = field(default_factory=dict)


def read_log(
    path: str | os.PathLike[str],
    topics: Sequence[str] | None = None,
    *,
    messages: bool = True,
    partial: bool = True,
    require: bool = False,
    limits: ScanLimits = DEFAULT_LIMITS,
    warn: bool = True,
) -> LogArrays:
    """Read one mission log through the contract: configuration, status and checked arrays.

    Parameters
    ----------
    path : path-like
    topics : sequence of str or None
        Topics of the schema to decode (None: every one). Others are not decoded.
    messages : bool, keyword-only
        False decodes no message (configuration, status and topics only).
    partial : bool, keyword-only
        Decode the messages of a truncated log too (every complete chunk before the cut);
        False returns a truncated log with no arrays.
    require : bool, keyword-only
        Raise if a topic asked for is not in a log that is not truncated.
    limits : ScanLimits, keyword-only
    warn : bool, keyword-only
        Emit :class:`TruncatedLogWarning` / :class:`ForeignTopicWarning`.

    Raises
    ------
    LogError
        Everything :func:`scan_mcap` refuses; a configuration, status, schema record, channel
        or message value outside the contract (the message names the field); a topic asked
        for missing (with ``require``).
    """
    spath = str(path)
    if topics is None:
        topics = tuple(schema.TOPICS)
    topics = tuple(topics)
    for t in topics:
        if t not in schema.TOPICS:
            raise ValueError(f"{t!r} is not a topic of the log contract")
    with _gc_paused(_FAST_WALK):  # the scan builds no cycle either (lists, views, records)
        sc = scan_mcap(path, topics=topics if messages else (), limits=limits)
    src = spath
    if warn and sc.truncated:
        warnings.warn(
            f"{spath}: the log is truncated (cut at byte {sc.size} before its footer); "
            "reading every complete message before the cut", TruncatedLogWarning, stacklevel=2)
    config = schema.decode_config(sc.metadata.get(schema.MISSION_METADATA), source=src,
                                  truncated=sc.truncated)
    version = config["schema_version"]
    status, error, steps_recorded = schema.decode_status(sc.metadata.get(schema.STATUS_METADATA),
                                                         source=src)
    schema.check_status(status, steps_recorded, config, source=src)
    by_topic: dict[str, int] = {}
    foreign: set[str] = set()
    for cid in sorted(sc.channels):
        ch = sc.channels[cid]
        rec = sc.schemas.get(ch.schema_id)
        ours = schema.check_channel(
            ch.topic, ch.message_encoding,
            None if rec is None else (rec.name, rec.encoding, rec.data), source=src,
        )
        if not ours:
            foreign.add(ch.topic)
            continue
        if ch.topic in by_topic:
            raise LogError(f"{src}: topic {ch.topic} is registered on two channels "
                           f"({by_topic[ch.topic]} and {cid}); the contract has one per topic")
        by_topic[ch.topic] = cid
    present = tuple(t for t in schema.TOPICS if t in by_topic)
    if warn and foreign:
        warnings.warn(f"{spath}: ignoring topic(s) not in schema version {version}: "
                      f"{', '.join(sorted(foreign))}", ForeignTopicWarning, stacklevel=2)
    arrays: dict[str, dict[str, np.ndarray]] = {}
    counts: dict[str, int] = {}
    lo, hi = None, None
    if messages and (partial or not sc.truncated):
        n_sites = config["n_sites"]
        with _gc_paused():
            _decode_topics(src, sc, topics, by_topic, present, n_sites, require, arrays, counts)
        for t in arrays:
            times = arrays[t]["log_time_ns"]
            if times.size:
                lo = int(times[0]) if lo is None else min(lo, int(times[0]))
                hi = int(times[-1]) if hi is None else max(hi, int(times[-1]))
        if status == "complete" and not sc.truncated:
            for t in topics:
                if t in arrays and schema.TOPICS[t].required and steps_recorded is not None:
                    got = arrays[t]["step"].size
                    if got and got != steps_recorded:  # a channel registered, never used: none
                        raise LogError(
                            f"{src}: mission_status steps_recorded = {steps_recorded} but topic "
                            f"{t} holds {got} steps; the log is inconsistent")
    return LogArrays(
        spath, config, status, error, sc.truncated, steps_recorded, present, sc.message_count,
        arrays, version, tuple(sorted(foreign)), sc.attachments,
        (lo, hi) if lo is not None else (0, 0), counts,
    )


@contextmanager
def _gc_paused(pause: bool = True) -> Iterator[None]:
    """Pause the cyclic garbage collector while a log is scanned and its JSON becomes arrays.

    Decoding a ``/field`` topic makes millions of floats inside thousands of lists; each
    collection the allocations trigger walks every list built so far (about a sixth of the
    decoding time, measured; about 6 % of a 176-step log's analysis, scan included). Nothing
    built here is cyclic, so reference counting frees it all the same; the collector is
    restored on any exit, as it was.
    """
    was = gc.isenabled()
    if pause:
        gc.disable()
    try:
        yield
    finally:
        if was:
            gc.enable()


def _decode_topics(src: str, sc: McapScan, topics: Sequence[str], by_topic: dict[str, int],
                   present: tuple[str, ...], n_sites: int, require: bool,
                   arrays: dict[str, dict[str, np.ndarray]], counts: dict[str, int]) -> None:
    """Decode and check the messages of ``topics`` into ``arrays`` / ``counts``."""
    for t in topics:
        if t not in by_topic:
            if require and not sc.truncated:
                raise LogError(f"{src}: topic {t} is missing; the log has "
                               f"{', '.join(present) or 'no topic of the schema'}")
            continue
        times, payloads = sc.messages.get(by_topic[t], (np.empty(0, np.int64), []))
        arr = field_arrays_fast(times, payloads) if t == "/field" else None
        if arr is None:  # any other topic, or a /field the fast path is not sure of
            arr = schema.topic_arrays(t, times, payloads, n_sites=n_sites, source=src)
        arrays[t] = arr
        counts[t] = int(times.size)

_FIELD_KEYS = frozenset({"step", "x", "y", "phi"})


def field_arrays_fast(log_times: Any, payloads: Sequence[Any]) -> dict[str, np.ndarray] | None:
    """The ``/field`` arrays of :func:`pursuit_replay.schema.topic_arrays`, or None when unsure.

    A field snapshot is one JSON object holding ``ny × nx`` numbers; the general checker
    (:func:`~pursuit_replay.schema.topic_arrays`) looks at the Python type of every one of them
    after decoding. This path proves the same on the bytes instead, with ``memchr``-speed
    searches, and returns exactly what the general checker returns, or None whenever a message is
    not of the plain shape it can prove (the caller then runs the general checker, which names
    the problem or accepts the message):

    * each message decodes (orjson) to an object with exactly the keys ``step``, ``x``, ``y``,
      ``phi``, and its bytes hold no more than those keys' 8 quotes (so no string value: every
      string is a key), one ``{`` (no nested object), no ``r`` and no ``a`` (no ``true``, no
      ``false``; none of the four keys has either letter). Every value is then a number, null
      or an array of them;
    * ``step`` an int ≥ 0, strictly increasing; the axes arrays of ints/floats (no null), equal
      in every message; ``phi`` ny lists of nx values that numpy turns into a finite-or-NaN
      ``(T, ny, nx)`` float array (null read as NaN, as the general checker does).
    """
    import orjson

    m = len(payloads)
    if m == 0:
        return None
    msgs = []
    for p in payloads:
        b = bytes(p)
        try:
            d = orjson.loads(b)
        except orjson.JSONDecodeError:
            return None
        if type(d) is not dict or len(d) != 4 or d.keys() != _FIELD_KEYS:
            return None
        q = -1
        for _ in range(9):  # a 9th quote: a string value (or an escaped quote in a key)
            q = b.find(b'"', q + 1)
            if q < 0:
                break
        if q >= 0 or b.find(b"{", b.find(b"{") + 1) >= 0 or b.find(b"r") >= 0 or b.find(b"a") >= 0:
            return None
        msgs.append(d)
    steps = [d["step"] for d in msgs]
    if set(map(type, steps)) != {int}:
        return None
    st = np.array(steps, dtype=np.int64)
    if st.min() < 0 or (m > 1 and np.any(np.diff(st) <= 0)):
        return None
    out: dict[str, np.ndarray] = {"log_time_ns": np.asarray(log_times, dtype=np.int64), "step": st}
    for name in ("x", "y"):
        first = msgs[0][name]
        if type(first) is not list or not first or not set(map(type, first)) <= {int, float}:
            return None
        if any(d[name] != first for d in msgs):
            return None
        a = np.array(first, dtype=np.float64)
        if np.isinf(a).any():
            return None
        out[name] = a
    nx, ny = out["x"].size, out["y"].size
    values = [d["phi"] for d in msgs]
    if set(map(type, values)) != {list} or set(map(len, values)) != {ny}:
        return None
    from itertools import chain

    rows = list(chain.from_iterable(values))
    if set(map(type, rows)) != {list} or set(map(len, rows)) != {nx}:
        return None
    try:
        phi = np.array(values, dtype=np.float64)
    except (ValueError, TypeError, OverflowError):
        return None
    if phi.shape != (m, ny, nx) or np.isinf(phi).any():
        return None
    out["phi"] = phi
    return out


@dataclass(frozen=True)
class LogStatus:
    """What resume needs to know of a log, read cheaply (no message decoded).

    Attributes
    ----------
    path : str
    config : dict
        The checked configuration (every key of the ``mission`` record).
    status : {"complete", "failed", "incomplete"}
    steps_recorded : int or None
    error : str or None
        The recorder's error text of a failed mission (not a reading error: those raise).
    truncated : bool
    schema_version : str
    topics : tuple of str
        Topics of the pursuit schema present.
    message_count : int
    """

    path: str
    config: dict[str, Any]
    status: schema.Status
    steps_recorded: int | None
    error: str | None
    truncated: bool
    schema_version: str
    topics: tuple[str, ...]
    message_count: int

    @property
    def complete(self) -> bool:
        """A finished log a resume can keep: status complete, not cut, every required topic,
        and as many steps recorded as the configuration's ``n_steps``."""
        return (self.status == "complete" and not self.truncated
                and all(t in self.topics for t in schema.REQUIRED_TOPICS)
                and self.steps_recorded == self.config.get("n_steps"))


def log_status(path: str | os.PathLike[str], *, limits: ScanLimits = DEFAULT_LIMITS) -> LogStatus:
    """The configuration and status of one log through the same scan and checks, decoding no
    message: every chunk is still decompressed and its CRC checked (definitions may sit in any
    chunk), about a millisecond for a 176-step mission.

    Raises
    ------
    LogError
        As :func:`read_log`: the log cannot be read or breaks the contract.
    """
    log = read_log(path, (), messages=False, limits=limits, warn=False)
    return LogStatus(log.path, log.config, log.status, log.steps_recorded, log.error,
                     log.truncated, log.schema_version, log.topics, log.message_count)
