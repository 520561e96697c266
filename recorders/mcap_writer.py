"""A small, fast MCAP writer: the bytes of mcap's Python ``Writer`` at a fraction of its cost.

The mission recorder (DESIGN.md "The log contract", paper §6.1) writes one chunk per mission
step so that a SIGKILL loses at most one step. With ``mcap.writer.Writer`` that costs more than
the simulation itself: every record goes through a ``BytesIO`` record builder, field by field
(``write2``/``write4``/``write8``, then a seek back to patch the record length), and every
chunk finalisation builds several more record objects and builders. :class:`Writer` here keeps
mcap's public interface for what :class:`recorders.recorder.MissionRecorder` uses and produces
**the same bytes** (``tests/test_mcap_writer.py`` checks byte identity against mcap 1.6):

* each record is packed in one :func:`struct.pack` (plus the variable-length payload), with the
  length known up front instead of patched afterwards;
* an open chunk is a list of record byte strings, a running uncompressed length and, per channel,
  a flat ``[log_time, offset, log_time, offset, ...]`` list for its message index; statistics
  (message counts, time range) are folded in once per chunk, not once per message;
* a finished chunk, its message indexes and nothing else are joined and handed to the stream in
  one ``write``; the chunk is compressed by one reused :class:`zstandard.ZstdCompressor` at
  mcap's level (3), which gives the same frame as the ``zstandard.compress`` mcap calls.

Record layout (MCAP format version 0; all integers little-endian; a string or byte array is a
``uint32`` length then the bytes, a map is a ``uint32`` byte length then its entries)::

    record        = opcode:uint8  length:uint64  body[length]
    Header   0x01 = profile:str library:str
    Footer   0x02 = summary_start:u64 summary_offset_start:u64 summary_crc:u32
    Schema   0x03 = id:u16 name:str encoding:str data:bytes(u32)
    Channel  0x04 = id:u16 schema_id:u16 topic:str message_encoding:str metadata:map<str,str>
    Message  0x05 = channel_id:u16 sequence:u32 log_time:u64 publish_time:u64 data[rest]
    Chunk    0x06 = start:u64 end:u64 uncompressed_size:u64 uncompressed_crc:u32
                    compression:str records:bytes(u64)
    MessageIndex 0x07 = channel_id:u16 records:array<(log_time:u64, offset:u64)>(u32 bytes)
    ChunkIndex   0x08 = start:u64 end:u64 chunk_start_offset:u64 chunk_length:u64
                    message_index_offsets:map<u16,u64> message_index_length:u64
                    compression:str compressed_size:u64 uncompressed_size:u64
    Attachment   0x09 = log_time:u64 create_time:u64 name:str media_type:str data:bytes(u64)
                    crc:u32   (CRC-32 of the body before it)
    AttachmentIndex 0x0A = offset:u64 length:u64 log_time:u64 create_time:u64 data_size:u64
                    name:str media_type:str
    Statistics   0x0B = message_count:u64 schema_count:u16 channel_count:u32
                    attachment_count:u32 metadata_count:u32 chunk_count:u32
                    message_start_time:u64 message_end_time:u64
                    channel_message_counts:map<u16,u64>
    Metadata     0x0C = name:str metadata:map<str,str>
    MetadataIndex 0x0D = offset:u64 length:u64 name:str
    SummaryOffset 0x0E = group_opcode:u8 group_start:u64 group_length:u64
    DataEnd      0x0F = data_section_crc:u32

    file = magic header data-records DataEnd [summary] [summary-offsets] footer magic,
    magic = 0x89 "MCAP0" "\\r\\n"

The summary CRC covers the summary section, the summary offsets and the footer up to (not
including) its own CRC field. The data-section CRC (``enable_data_crcs``) covers every byte from
the leading magic up to the DataEnd record. Differences from mcap's writer that do not change a
byte of output: records outside chunks are written when they are added (as mcap does), a chunk
is written in one piece; statistics are kept per chunk; offsets are tracked by counting bytes
from the stream position at :meth:`Writer.start` rather than by ``tell()`` calls.

References
----------
.. [1] MCAP file format specification, version 0, https://mcap.dev/spec (record layout as
   implemented by the ``mcap`` 1.6 Python package: ``mcap/records.py``, ``mcap/writer.py``).
"""

from __future__ import annotations

import os
import struct
import zlib
from collections.abc import Iterable, Mapping
from io import BufferedWriter, RawIOBase
from typing import IO, Any

from mcap.exceptions import UnsupportedCompressionError
from mcap.opcode import Opcode
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, IndexType

__all__ = ["Writer", "CompressionType", "IndexType", "LIBRARY_IDENTIFIER", "MCAP0_MAGIC"]

MCAP0_MAGIC = b"\x89MCAP0\r\n"

#: mcap's default zstd level (``zstandard.compress(data)`` uses level 3).
_ZSTD_LEVEL = 3

_pack = struct.pack
_crc32 = zlib.crc32
_U32 = struct.Struct("<I").pack
_U64 = struct.Struct("<Q").pack
# opcode, length, channel_id, sequence, log_time, publish_time: the 31 bytes before the data
_MESSAGE_HEAD = struct.Struct("<BQHIQQ").pack
_SUMMARY_OFFSET = struct.Struct("<BQBQQ").pack
_FOOTER_PREFIX = struct.Struct("<BQQQ").pack
_OP_MESSAGE = int(Opcode.MESSAGE)
_OP_CHUNK = int(Opcode.CHUNK)
_OP_MESSAGE_INDEX = int(Opcode.MESSAGE_INDEX)
_NO_MESSAGE_YET = 1 << 64  # a chunk's start time before its first message (above any uint64)
_MESSAGE_INDEXES_STRUCTS: dict[tuple[int, ...], struct.Struct] = {}


def _message_indexes_struct(layout: tuple[int, ...]) -> struct.Struct:
    """Packer of consecutive message index records, the i-th of ``layout[i] // 2`` entries."""
    packer = _MESSAGE_INDEXES_STRUCTS.get(layout)
    if packer is None:
        if len(_MESSAGE_INDEXES_STRUCTS) > 1024:  # many layouts (many channels): start over
            _MESSAGE_INDEXES_STRUCTS.clear()
        packer = struct.Struct("<" + "".join(f"BQHI{n}Q" for n in layout))
        _MESSAGE_INDEXES_STRUCTS[layout] = packer
    return packer


def _prefixed(value: str) -> bytes:
    raw = value.encode()
    return _U32(len(raw)) + raw


def _string_map(mapping: Mapping[str, str]) -> bytes:
    """A ``map<string, string>``: its byte length, then each key and value as a string."""
    body = b"".join(_prefixed(k) + _prefixed(v) for k, v in mapping.items())
    return _U32(len(body)) + body


def _record(opcode: int, *body: bytes) -> bytes:
    joined = b"".join(body)
    return _pack("<BQ", opcode, len(joined)) + joined


class Writer:
    """Write an MCAP file; a drop-in for :class:`mcap.writer.Writer` (same bytes, less time).

    Parameters
    ----------
    output : str, os.PathLike or binary stream
        A file name (opened, and closed by :meth:`finish`) or a writable binary stream (a raw
        stream is wrapped in :class:`io.BufferedWriter`; any other stream is left open).
    chunk_size : int
        A chunk is closed as soon as its uncompressed records exceed this many bytes.
    compression : CompressionType
        ``ZSTD`` (default), ``LZ4`` (needs the ``lz4`` package) or ``NONE``.
    index_types : IndexType
        Which indexes to write (message, chunk, attachment, metadata).
    repeat_channels, repeat_schemas : bool
        Repeat channels / schemas in the summary section.
    use_chunking : bool
        Group messages in chunks.
    use_statistics, use_summary_offsets : bool
        Write the statistics record / the summary offset records.
    enable_crcs : bool
        Write chunk and summary CRCs (attachment CRCs are always written, as mcap does).
    enable_data_crcs : bool
        Write the data-section CRC in the DataEnd record.

    Notes
    -----
    The arguments, their defaults and the methods ``start``, ``register_schema``,
    ``register_channel``, ``add_message``, ``add_metadata``, ``add_attachment``, ``flush`` and
    ``finish`` are those of ``mcap.writer.Writer`` 1.6, and for the same calls the output is the
    same bytes (the header's default ``library`` is mcap's identifier for that reason).
    """

    def __init__(
        self,
        output: str | os.PathLike[str] | IO[Any] | BufferedWriter,
        chunk_size: int = 1024 * 1024,
        compression: CompressionType = CompressionType.ZSTD,
        index_types: IndexType = IndexType.ALL,
        repeat_channels: bool = True,
        repeat_schemas: bool = True,
        use_chunking: bool = True,
        use_statistics: bool = True,
        use_summary_offsets: bool = True,
        enable_crcs: bool = True,
        enable_data_crcs: bool = False,
        zstd_level: int = _ZSTD_LEVEL,
    ) -> None:
        self._should_close = False
        self._zstd_level = int(zstd_level)
        if isinstance(output, (str, os.PathLike)):
            self._stream: Any = open(output, "wb")  # noqa: SIM115 - closed in finish()
            self._should_close = True
        elif isinstance(output, RawIOBase):
            self._stream = BufferedWriter(output)
        else:
            self._stream = output
        if compression == CompressionType.ZSTD:
            try:
                import zstandard
            except ImportError:
                raise UnsupportedCompressionError("zstandard") from None
            self._compress: Any = zstandard.ZstdCompressor(level=self._zstd_level).compress
            self._compression = "zstd"
        elif compression == CompressionType.LZ4:
            try:
                import lz4.frame
            except ImportError:
                raise UnsupportedCompressionError("lz4") from None
            self._compress = lz4.frame.compress
            self._compression = "lz4"
        else:
            self._compress = None
            self._compression = ""
        self._compression_str = _prefixed(self._compression)
        # opcode, length, start, end, uncompressed size and CRC, compression, records length
        self._chunk_head = struct.Struct(f"<BQQQQI{len(self._compression_str)}sQ").pack
        self._chunk_index_structs: dict[int, struct.Struct] = {}  # by number of channels
        self._chunk_size = chunk_size
        self._message_indexes = bool(index_types & IndexType.MESSAGE)
        self._chunk_indexes = bool(index_types & IndexType.CHUNK)
        self._attachment_indexes = bool(index_types & IndexType.ATTACHMENT)
        self._metadata_indexes = bool(index_types & IndexType.METADATA)
        self._repeat_channels = repeat_channels
        self._repeat_schemas = repeat_schemas
        self._use_chunking = use_chunking
        self._use_statistics = use_statistics
        self._use_summary_offsets = use_summary_offsets
        self._enable_crcs = enable_crcs
        self._enable_data_crcs = enable_data_crcs
        self._data_crc = 0
        self._pos = 0  # absolute stream offset of the next byte written
        # summary material: packed records
        self._schemas: list[bytes] = []
        self._channels: list[bytes] = []
        self._chunk_index_records: list[bytes] = []
        self._attachment_index_records: list[bytes] = []
        self._metadata_index_records: list[bytes] = []
        # statistics
        self._message_count = 0
        self._message_start_time = 0
        self._message_end_time = 0
        self._channel_message_counts: dict[int, int] = {}
        self._attachment_count = 0
        self._metadata_count = 0
        self._chunk_count = 0
        # the open chunk
        self._chunk_parts: list[bytes] = []
        self._chunk_len = 0
        self._chunk_index: dict[int, list[int]] = {}  # channel -> [log_time, offset, ...]
        self._chunk_start = _NO_MESSAGE_YET  # log-time range of the open chunk's messages
        self._chunk_end = 0

    # -- output ------------------------------------------------------------------------------
    def _emit(self, data: bytes) -> None:
        """Write bytes of the data section (or, after DataEnd, of the summary) to the stream."""
        if self._enable_data_crcs:
            self._data_crc = _crc32(data, self._data_crc)
        self._stream.write(data)
        self._pos += len(data)

    # -- records outside chunks --------------------------------------------------------------
    def start(self, profile: str = "", library: str = LIBRARY_IDENTIFIER) -> None:
        """Write the magic and the header record.

        Parameters
        ----------
        profile : str
            The MCAP profile (``""``: none).
        library : str
            Free-form name of the writing library.
        """
        try:
            self._pos = self._stream.tell()
        except (AttributeError, OSError):  # a pipe: offsets count from here
            self._pos = 0
        self._emit(MCAP0_MAGIC + _record(Opcode.HEADER, _prefixed(profile), _prefixed(library)))

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        """Write a metadata record (``name`` and a string-to-string map), outside any chunk."""
        record = _record(Opcode.METADATA, _prefixed(name), _string_map(data))
        self._metadata_count += 1
        if self._metadata_indexes:
            self._metadata_index_records.append(
                _record(Opcode.METADATA_INDEX, _pack("<QQ", self._pos, len(record)),
                        _prefixed(name))
            )
        self._emit(record)

    def add_attachment(
        self, create_time: int, log_time: int, name: str, media_type: str, data: bytes
    ) -> None:
        """Write an attachment record (with its CRC), outside any chunk."""
        body = (
            _pack("<QQ", log_time, create_time) + _prefixed(name) + _prefixed(media_type)
            + _U64(len(data))
        )
        crc = _crc32(data, _crc32(body))
        length = len(body) + len(data) + 4
        offset = self._pos
        self._attachment_count += 1
        if self._attachment_indexes:
            self._attachment_index_records.append(
                _record(
                    Opcode.ATTACHMENT_INDEX,
                    _pack("<QQQQQ", offset, 9 + length, log_time, create_time, len(data)),
                    _prefixed(name),
                    _prefixed(media_type),
                )
            )
        self._emit(_pack("<BQ", Opcode.ATTACHMENT, length) + body)
        self._emit(data)
        self._emit(_U32(crc))

    # -- schemas and channels ----------------------------------------------------------------
    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        """Add a schema; returns its id (1, 2, ...). Goes into the open chunk when chunking."""
        schema_id = len(self._schemas) + 1
        record = _record(
            Opcode.SCHEMA, _pack("<H", schema_id), _prefixed(name), _prefixed(encoding),
            _U32(len(data)), data,
        )
        self._schemas.append(record)
        self._add_to_chunk(record)
        return schema_id

    def register_channel(
        self,
        topic: str,
        message_encoding: str,
        schema_id: int,
        metadata: Mapping[str, str] = {},  # noqa: B006 - mcap's signature; never mutated
    ) -> int:
        """Add a channel; returns its id (1, 2, ...). Goes into the open chunk when chunking."""
        channel_id = len(self._channels) + 1
        record = _record(
            Opcode.CHANNEL, _pack("<HH", channel_id, schema_id), _prefixed(topic),
            _prefixed(message_encoding), _string_map(metadata),
        )
        self._channels.append(record)
        self._add_to_chunk(record)
        return channel_id

    def _add_to_chunk(self, record: bytes) -> None:
        if not self._use_chunking:
            self._emit(record)
            return
        self._chunk_parts.append(record)
        self._chunk_len += len(record)
        if self._chunk_len > self._chunk_size:
            self._finalize_chunk()

    # -- messages ----------------------------------------------------------------------------
    def add_message(
        self,
        channel_id: int,
        log_time: int,
        data: bytes,
        publish_time: int,
        sequence: int = 0,
    ) -> None:
        """Add a message to the open chunk (closing it once it exceeds ``chunk_size``).

        Parameters
        ----------
        channel_id : int
            A channel from :meth:`register_channel`.
        log_time, publish_time : int
            Nanoseconds since a user-understood epoch.
        data : bytes
            The encoded message.
        sequence : int
            Publisher's message counter (uint32).
        """
        record = _MESSAGE_HEAD(
            _OP_MESSAGE, 22 + len(data), channel_id, sequence, log_time, publish_time
        ) + data
        if not self._use_chunking:
            self._count_message(channel_id, log_time)
            self._emit(record)
            return
        if log_time < self._chunk_start:
            self._chunk_start = log_time
        if log_time > self._chunk_end:
            self._chunk_end = log_time
        offset = self._chunk_len
        entries = self._chunk_index.get(channel_id)
        if entries is None:
            self._chunk_index[channel_id] = [log_time, offset]
        else:
            entries += (log_time, offset)
        self._chunk_parts.append(record)
        self._chunk_len = offset = offset + len(record)
        if offset > self._chunk_size:
            self._finalize_chunk()

    def add_messages(
        self,
        log_time: int,
        publish_time: int,
        sequence: int,
        messages: Iterable[tuple[int, bytes]],
    ) -> None:
        """Add messages that share their times and sequence number (one mission step).

        Not in mcap's interface: the same bytes as ``add_message(channel_id, log_time, data,
        publish_time, sequence)`` for each ``(channel_id, data)`` of ``messages`` in turn
        (a chunk is closed as soon as it exceeds ``chunk_size``, between two messages), for
        about a third of the cost per message.
        """
        if not self._use_chunking:
            for channel_id, data in messages:
                self.add_message(channel_id, log_time, data, publish_time, sequence)
            return
        head = _MESSAGE_HEAD
        parts = self._chunk_parts
        index = self._chunk_index
        offset = self._chunk_len
        limit = self._chunk_size
        note_time = True
        for channel_id, data in messages:
            if note_time:
                if log_time < self._chunk_start:
                    self._chunk_start = log_time
                if log_time > self._chunk_end:
                    self._chunk_end = log_time
                note_time = False
            record = head(
                _OP_MESSAGE, 22 + len(data), channel_id, sequence, log_time, publish_time
            ) + data
            entries = index.get(channel_id)
            if entries is None:
                index[channel_id] = [log_time, offset]
            else:
                entries += (log_time, offset)
            parts.append(record)
            offset += len(record)
            if offset > limit:
                self._chunk_len = offset
                self._finalize_chunk()
                parts = self._chunk_parts
                index = self._chunk_index
                offset = 0
                note_time = True
        self._chunk_len = offset

    def _count_message(self, channel_id: int, log_time: int) -> None:
        """Statistics of one message written outside chunks (``use_chunking=False``)."""
        if self._message_count == 0 or log_time < self._message_start_time:
            self._message_start_time = log_time
        if log_time > self._message_end_time:
            self._message_end_time = log_time
        counts = self._channel_message_counts
        counts[channel_id] = counts.get(channel_id, 0) + 1
        self._message_count += 1

    def _finalize_chunk(self) -> None:
        """Compress the open chunk and write it with its message indexes (if it has messages)."""
        index = self._chunk_index
        if not index:  # schemas/channels alone stay for the next chunk, as in mcap
            return
        chunk_data = b"".join(self._chunk_parts)
        start = self._chunk_start
        end = self._chunk_end
        # statistics, folded in per chunk (channel order: first message, as mcap's defaultdict)
        if self._message_count == 0 or start < self._message_start_time:
            self._message_start_time = start
        if end > self._message_end_time:
            self._message_end_time = end
        self._chunk_count += 1

        uncompressed_size = len(chunk_data)
        compressed = self._compress(chunk_data) if self._compress is not None else chunk_data
        crc = _crc32(chunk_data) if self._enable_crcs else 0
        compression_str = self._compression_str
        body_len = 36 + len(compression_str) + len(compressed)
        chunk_start = self._pos
        chunk_length = 9 + body_len
        head = self._chunk_head(
            _OP_CHUNK, body_len, start, end, uncompressed_size, crc, compression_str,
            len(compressed),
        )
        # message indexes (one record per channel, in order of first message) and statistics
        counts = self._channel_message_counts
        n_messages = 0
        offsets: list[int] = []  # channel id, offset of its message index, ...
        at = chunk_start + chunk_length
        if self._message_indexes:
            values: list[int] = []
            layout: list[int] = []
            for channel_id, entries in index.items():
                n = len(entries)  # 2 per message
                counts[channel_id] = counts.get(channel_id, 0) + (n >> 1)
                n_messages += n
                values += (_OP_MESSAGE_INDEX, 6 + 8 * n, channel_id, 8 * n)
                values += entries
                offsets += (channel_id, at)
                at += 15 + 8 * n
                layout.append(n)
            indexes = _message_indexes_struct(tuple(layout)).pack(*values)
        else:
            for channel_id, entries in index.items():
                n = len(entries)
                counts[channel_id] = counts.get(channel_id, 0) + (n >> 1)
                n_messages += n
            indexes = b""
        self._message_count += n_messages >> 1
        if self._chunk_indexes:
            k = len(offsets) >> 1
            packer = self._chunk_index_structs.get(k)
            if packer is None:
                packer = self._chunk_index_structs[k] = struct.Struct(
                    f"<BQQQQQI{'HQ' * k}Q{len(compression_str)}sQQ"
                )
            self._chunk_index_records.append(
                packer.pack(
                    Opcode.CHUNK_INDEX, 60 + 10 * k + len(compression_str), start, end,
                    chunk_start, chunk_length, 10 * k, *offsets, at - chunk_start - chunk_length,
                    compression_str, len(compressed), uncompressed_size,
                )
            )
        self._chunk_parts = []
        self._chunk_len = 0
        self._chunk_index = {}
        self._chunk_start = _NO_MESSAGE_YET
        self._chunk_end = 0
        self._emit(b"".join((head, compressed, indexes)))

    # -- flush and finish ----------------------------------------------------------------------
    def flush(self) -> None:
        """Close the open chunk (if it has messages), write it and flush the stream.

        This does not ``fsync``: the bytes reach the operating system, so they survive the
        process being killed but not a power loss.
        """
        self._finalize_chunk()
        self._stream.flush()

    def finish(self) -> None:
        """Close the open chunk, write DataEnd, the summary section, the footer and the magic.

        The stream is closed only if the writer opened it (``output`` was a file name).
        """
        self._finalize_chunk()
        self._emit(_record(Opcode.DATA_END, _U32(self._data_crc)))

        summary_start = self._pos
        groups: list[tuple[int, list[bytes]]] = []
        if self._repeat_schemas:
            groups.append((Opcode.SCHEMA, self._schemas))
        if self._repeat_channels:
            groups.append((Opcode.CHANNEL, self._channels))
        if self._use_statistics:
            groups.append((Opcode.STATISTICS, [self._statistics_record()]))
        if self._chunk_indexes:
            groups.append((Opcode.CHUNK_INDEX, self._chunk_index_records))
        if self._attachment_indexes:
            groups.append((Opcode.ATTACHMENT_INDEX, self._attachment_index_records))
        if self._metadata_indexes:
            groups.append((Opcode.METADATA_INDEX, self._metadata_index_records))
        parts: list[bytes] = []
        summary_offsets: list[bytes] = []
        at = summary_start
        for opcode, records in groups:
            group = b"".join(records)
            summary_offsets.append(_SUMMARY_OFFSET(Opcode.SUMMARY_OFFSET, 17, opcode, at,
                                                   len(group)))
            parts.append(group)
            at += len(group)
        summary_offset_start = 0
        if self._use_summary_offsets:
            summary_offset_start = at
            parts += summary_offsets
        summary = b"".join(parts)
        if not summary:
            summary_start = 0
        footer_prefix = _FOOTER_PREFIX(Opcode.FOOTER, 20, summary_start, summary_offset_start)
        summary_crc = _crc32(footer_prefix, _crc32(summary)) if self._enable_crcs else 0
        self._stream.write(summary + footer_prefix + _U32(summary_crc) + MCAP0_MAGIC)
        self._pos += len(summary) + 29 + 8
        if self._should_close:
            self._stream.close()

    def _statistics_record(self) -> bytes:
        counts = self._channel_message_counts
        flat = [x for item in counts.items() for x in item]
        return _record(
            Opcode.STATISTICS,
            _pack(
                f"<QHIIIIQQI{'HQ' * len(counts)}",
                self._message_count,
                len(self._schemas),
                len(self._channels),
                self._attachment_count,
                self._metadata_count,
                self._chunk_count,
                self._message_start_time,
                self._message_end_time,
                10 * len(counts),
                *flat,
            ),
        )
