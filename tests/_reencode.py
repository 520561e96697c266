"""Test helper: re-encode a mission log with other MCAP writers, as other producers would.

The records of a log are read with mcap's own public ``StreamReader`` (never with the reader
under test), then written again with mcap's Python ``Writer`` in a chosen profile
(:func:`write_python`) or with the TypeScript ``@mcap/core`` ``McapWriter``
(:func:`write_typescript`). Foreign topics can be added; message order in the file, ids,
registration time and metadata placement can be changed. The log's content (the messages of the
schema's topics, their log times, the metadata, the attachment) is never changed.
"""

from __future__ import annotations

import base64
import io
import json
import random
import shutil
import struct
import subprocess
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.records import Attachment, Channel, DataEnd, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, IndexType, Writer

__all__ = ["LogContent", "read_content", "Profile", "write_python", "write_typescript",
           "strip_summary", "npm_mcap_core", "FOREIGN_TOPIC"]

FOREIGN_TOPIC = "/diagnostics/cpu"
FOREIGN_SCHEMA = "foreign.Diagnostics"


@dataclass
class LogContent:
    schemas: dict[int, Schema]
    channels: dict[int, Channel]
    messages: list[Message]  # file order
    metadata: list[Metadata]
    attachments: list[Attachment]
    profile: str = ""
    library: str = ""


def read_content(data: bytes) -> LogContent:
    """Every record of the data section, through mcap's public StreamReader."""
    c = LogContent({}, {}, [], [], [])
    for rec in StreamReader(io.BytesIO(data), validate_crcs=True).records:
        if isinstance(rec, DataEnd):
            break
        if isinstance(rec, Schema):
            c.schemas[rec.id] = rec
        elif isinstance(rec, Channel):
            c.channels[rec.id] = rec
        elif isinstance(rec, Message):
            c.messages.append(rec)
        elif isinstance(rec, Metadata):
            c.metadata.append(rec)
        elif isinstance(rec, Attachment):
            c.attachments.append(rec)
        elif type(rec).__name__ == "Header":
            c.profile, c.library = rec.profile, rec.library
    return c


@dataclass(frozen=True)
class Profile:
    """How to write a log again. ``order``: "file", "shuffled" or "backwards" (message order in
    the file; log times unchanged); ``metadata``: "as-is", "before" or "after" the messages."""

    name: str
    compression: str = "zstd"
    chunk_size: int = 1 << 20
    chunked: bool = True
    indexes: bool = True
    crcs: bool = True
    summary: bool = True
    lazy: bool = False  # register each channel when it first publishes, then flush()
    reverse_ids: bool = False
    order: str = "file"
    metadata: str = "as-is"
    foreign: bool = False  # /diagnostics/cpu, JSON Schema foreign.Diagnostics
    foreign_binary: bool = False  # a protobuf topic and a schemaless binary topic
    seed: int = 0
    extra: dict[str, Any] = field(default_factory=dict)


def _messages_in_order(c: LogContent, p: Profile) -> list[Message]:
    msgs = list(c.messages)
    if p.order == "shuffled":
        random.Random(p.seed).shuffle(msgs)
    elif p.order == "backwards":
        msgs.sort(key=lambda m: m.log_time, reverse=True)
    return msgs


def _foreign_items(c: LogContent, p: Profile) -> list[tuple[str, dict]]:
    """Foreign channels and their messages, one per step of the log (by log time)."""
    times = sorted({m.log_time for m in c.messages})
    out: list[tuple[str, dict]] = []
    if p.foreign:
        schema = json.dumps({"type": "object", "title": FOREIGN_SCHEMA,
                             "properties": {"load": {"type": "number"}}}).encode()
        out.append(("channel", {"topic": FOREIGN_TOPIC, "schema": (FOREIGN_SCHEMA, "jsonschema", schema),
                                "encoding": "json"}))
        for k, t in enumerate(times):
            out.append(("message", {"topic": FOREIGN_TOPIC, "log_time": t,
                                    "data": json.dumps({"load": 0.25 + 0.01 * k}).encode()}))
    if p.foreign_binary:
        out.append(("channel", {"topic": "/camera/raw",
                                "schema": ("foreign.RawImage", "protobuf", b"\x0a\x05fake\x12\x00"),
                                "encoding": "protobuf"}))
        out.append(("channel", {"topic": "/raw/bytes", "schema": None, "encoding": "application/octet-stream"}))
        for k, t in enumerate(times):
            out.append(("message", {"topic": "/camera/raw", "log_time": t, "data": bytes([k % 256]) * 7}))
            out.append(("message", {"topic": "/raw/bytes", "log_time": t, "data": b"\x00\xff" * 3}))
    return out


def _events(c: LogContent, p: Profile) -> list[tuple[str, Any]]:
    """The write sequence: ("schema"/"channel"/"message"/"metadata"/"attachment", payload)."""
    msgs = _messages_in_order(c, p)
    foreign = _foreign_items(c, p)
    ev: list[tuple[str, Any]] = []
    meta_first = [m for m in c.metadata if p.metadata in ("before",) or
                  (p.metadata == "as-is" and m.name != "mission_status")]
    meta_last = [m for m in c.metadata if m not in meta_first]
    if p.metadata == "after":
        meta_first, meta_last = [], list(c.metadata)
    ev += [("metadata", m) for m in meta_first]
    ev += [("attachment", a) for a in c.attachments]
    channels = sorted(c.channels.values(), key=lambda ch: ch.id, reverse=p.reverse_ids)
    fch = [x for kind, x in foreign if kind == "channel"]
    fmsg = [x for kind, x in foreign if kind == "message"]
    if not p.lazy:
        if p.reverse_ids:
            ev += [("channel", ("foreign", f)) for f in fch]
        ev += [("channel", ("own", ch)) for ch in channels]
        if not p.reverse_ids:
            ev += [("channel", ("foreign", f)) for f in fch]
    by_time: dict[int, list[dict]] = {}
    for f in fmsg:
        by_time.setdefault(f["log_time"], []).append(f)
    for m in msgs:
        ev.append(("message", ("own", m)))
        for f in by_time.pop(m.log_time, []):
            ev.append(("message", ("foreign", f)))
    if p.lazy:  # channels come just before their first message
        seen: set[Any] = set()
        lazy: list[tuple[str, Any]] = []
        chan_of = {ch.id: ch for ch in channels}
        fchan = {f["topic"]: f for f in fch}
        for kind, x in ev:
            if kind == "message":
                key = ("own", x[1].channel_id) if x[0] == "own" else ("foreign", x[1]["topic"])
                if key not in seen:
                    seen.add(key)
                    lazy.append(("channel", ("own", chan_of[key[1]]) if key[0] == "own"
                                 else ("foreign", fchan[key[1]])))
                    lazy.append(("flush", None))
            lazy.append((kind, x))
        ev = lazy
    ev += [("metadata", m) for m in meta_last]
    return ev


def write_python(c: LogContent, p: Profile) -> bytes:
    """Write ``c`` with mcap's Python ``Writer`` in profile ``p``."""
    out = io.BytesIO()
    w = Writer(
        out,
        chunk_size=p.chunk_size,
        compression={"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
                     "none": CompressionType.NONE}[p.compression],
        index_types=IndexType.ALL if p.indexes else IndexType.NONE,
        use_chunking=p.chunked,
        enable_crcs=p.crcs,
        enable_data_crcs=p.crcs,
        repeat_channels=p.summary,
        repeat_schemas=p.summary,
        use_statistics=p.summary,
        use_summary_offsets=p.summary,
    )
    w.start(c.profile or "", "test-reencoder/python")
    sid: dict[Any, int] = {}
    cid: dict[Any, int] = {}

    def schema_id(key: Any, name: str, enc: str, data: bytes) -> int:
        if key not in sid:
            sid[key] = w.register_schema(name, enc, data)
        return sid[key]

    for kind, x in _events(c, p):
        if kind == "metadata":
            w.add_metadata(x.name, dict(x.metadata))
        elif kind == "attachment":
            w.add_attachment(x.create_time, x.log_time, x.name, x.media_type, x.data)
        elif kind == "flush":
            w.flush()
        elif kind == "channel":
            src, ch = x
            if src == "own":
                s = c.schemas.get(ch.schema_id)
                s_id = 0 if s is None else schema_id(("own", s.id), s.name, s.encoding, s.data)
                cid[("own", ch.id)] = w.register_channel(ch.topic, ch.message_encoding, s_id,
                                                         dict(ch.metadata))
            else:
                s_id = 0 if ch["schema"] is None else schema_id(("foreign", ch["topic"]), *ch["schema"])
                cid[("foreign", ch["topic"])] = w.register_channel(ch["topic"], ch["encoding"], s_id)
        elif kind == "message":
            src, m = x
            if src == "own":
                w.add_message(cid[("own", m.channel_id)], m.log_time, m.data, m.publish_time,
                              m.sequence)
            else:
                w.add_message(cid[("foreign", m["topic"])], m["log_time"], m["data"], m["log_time"])
    w.finish()
    data = out.getvalue()
    return data if p.summary else strip_summary(data)


def strip_summary(data: bytes) -> bytes:
    """The same file without its summary section: the footer then points at no summary."""
    footer_at = len(data) - 8 - 29
    (summary_start,) = struct.unpack_from("<Q", data, footer_at + 9)
    if summary_start == 0:
        return data
    footer = bytes([0x02]) + struct.pack("<QQQI", 20, 0, 0, 0)
    return data[:summary_start] + footer + data[-8:]


# ------------------------------------------------------------------------------------------------
# TypeScript @mcap/core

_NODE_SCRIPT = r"""
const fs = require("fs");
const { McapWriter } = require("@mcap/core");
class FileWritable {
  constructor(fd) { this.fd = fd; this.pos = 0n; }
  async write(buf) { fs.writeSync(this.fd, buf); this.pos += BigInt(buf.byteLength); }
  position() { return this.pos; }
}
async function main() {
  const spec = JSON.parse(fs.readFileSync(process.argv[2], "utf8"));
  const fd = fs.openSync(process.argv[3], "w");
  const w = new McapWriter({ writable: new FileWritable(fd), useChunks: spec.useChunks,
                             chunkSize: spec.chunkSize });
  await w.start({ profile: spec.profile, library: "test-reencoder/@mcap/core" });
  const b = (s) => Buffer.from(s, "base64");
  const ids = {};
  for (const e of spec.events) {
    if (e.kind === "schema") {
      ids["s" + e.key] = await w.registerSchema({ name: e.name, encoding: e.encoding, data: b(e.data) });
    } else if (e.kind === "channel") {
      ids["c" + e.key] = await w.registerChannel({ topic: e.topic, messageEncoding: e.encoding,
        schemaId: e.schema === null ? 0 : ids["s" + e.schema], metadata: new Map() });
    } else if (e.kind === "message") {
      await w.addMessage({ channelId: ids["c" + e.channel], sequence: e.sequence,
        logTime: BigInt(e.logTime), publishTime: BigInt(e.publishTime), data: b(e.data) });
    } else if (e.kind === "metadata") {
      await w.addMetadata({ name: e.name, metadata: new Map(Object.entries(e.metadata)) });
    } else if (e.kind === "attachment") {
      await w.addAttachment({ name: e.name, mediaType: e.mediaType, logTime: BigInt(e.logTime),
        createTime: BigInt(e.createTime), data: b(e.data) });
    }
  }
  await w.end();
  fs.closeSync(fd);
}
main().catch((err) => { console.error(err); process.exit(1); });
"""


def npm_mcap_core(directory: Path) -> Path | None:
    """Install ``@mcap/core`` with npm into ``directory``; the writer script's path (None when
    node or npm is absent). An npm failure is an error, not a skip."""
    node, npm = shutil.which("node"), shutil.which("npm")
    if node is None or npm is None:
        return None
    directory.mkdir(parents=True, exist_ok=True)
    if not (directory / "node_modules" / "@mcap" / "core").is_dir():
        (directory / "package.json").write_text('{"name": "reencode", "private": true}\n')
        subprocess.run([npm, "install", "--no-audit", "--no-fund", "--loglevel=error",
                        "@mcap/core@2"], cwd=directory, check=True, capture_output=True,
                       timeout=300)
    script = directory / "write.cjs"
    script.write_text(_NODE_SCRIPT)
    return script


def write_typescript(c: LogContent, p: Profile, script: Path, workdir: Path) -> bytes:
    """Write ``c`` with ``@mcap/core``'s ``McapWriter`` (uncompressed chunks, or none)."""
    enc = lambda data: base64.b64encode(bytes(data)).decode()  # noqa: E731
    events: list[dict] = []
    schema_keys: dict[Any, str] = {}

    def schema_event(key: Any, name: str, encoding: str, data: bytes) -> str:
        if key not in schema_keys:
            schema_keys[key] = str(len(schema_keys))
            events.append({"kind": "schema", "key": schema_keys[key], "name": name,
                           "encoding": encoding, "data": enc(data)})
        return schema_keys[key]

    for kind, x in _events(c, p):
        if kind == "metadata":
            events.append({"kind": "metadata", "name": x.name, "metadata": dict(x.metadata)})
        elif kind == "attachment":
            events.append({"kind": "attachment", "name": x.name, "mediaType": x.media_type,
                           "logTime": str(x.log_time), "createTime": str(x.create_time),
                           "data": enc(x.data)})
        elif kind == "channel":
            src, ch = x
            if src == "own":
                s = c.schemas.get(ch.schema_id)
                key = None if s is None else schema_event(("own", s.id), s.name, s.encoding, s.data)
                events.append({"kind": "channel", "key": f"own{ch.id}", "topic": ch.topic,
                               "encoding": ch.message_encoding, "schema": key})
            else:
                key = None if ch["schema"] is None else schema_event(("f", ch["topic"]), *ch["schema"])
                events.append({"kind": "channel", "key": f"f{ch['topic']}", "topic": ch["topic"],
                               "encoding": ch["encoding"], "schema": key})
        elif kind == "message":
            src, m = x
            if src == "own":
                events.append({"kind": "message", "channel": f"own{m.channel_id}",
                               "sequence": m.sequence, "logTime": str(m.log_time),
                               "publishTime": str(m.publish_time), "data": enc(m.data)})
            else:
                events.append({"kind": "message", "channel": f"f{m['topic']}", "sequence": 0,
                               "logTime": str(m["log_time"]), "publishTime": str(m["log_time"]),
                               "data": enc(m["data"])})
    spec_path = workdir / f"{p.name}.json"
    out_path = workdir / f"{p.name}.ts.mcap"
    spec_path.write_text(json.dumps({"useChunks": p.chunked, "chunkSize": p.chunk_size,
                                     "profile": c.profile, "events": events}))
    subprocess.run([shutil.which("node") or "node", str(script), str(spec_path), str(out_path)],
                   cwd=script.parent, check=True, capture_output=True, timeout=120)
    return out_path.read_bytes()
