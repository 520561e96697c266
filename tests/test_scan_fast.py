"""The reader's fast paths give exactly what its general paths give, and refuse exactly what they
refuse.

Three fast paths (pursuit_replay.scan, pursuit_replay.schema):

* the fast walk of a whole file (``scan._FAST_WALK``): chunks read in one pass at the end, the
  records of each chunk located through its message index records (checked, never trusted)
  with a few numpy calls; any doubt reads the file again through the general walk;
* the per-site number topics' checks on the bytes (``schema._FAST_SITES``);
* the prefetch of zstd chunks not even looked at for a small file.

Each is compared with its general path on the same input, every field of the result and the
text of every error: logs of the project's recorder, logs of mcap's Python ``Writer`` in every
profile of ``test_foreign_writers``, thousands of logs built record by record here (lying
message indexes, definitions and padding anywhere, every compression, with valid CRCs so the
damage reaches the parser), thousands of random byte edits. Expected results are the general
paths' (themselves held against mcap's readers in ``test_scan``, ``test_foreign_writers``);
each test also checks that the fast path really answered on most inputs.
"""

from __future__ import annotations

import json
import struct
import warnings
import zlib
from pathlib import Path

import numpy as np
import pytest
from _reencode import Profile, read_content, write_python
from test_foreign_writers import PYTHON_PROFILES
from test_scan import random_byte_edits
from test_hostile_logs import MAGIC, chunk, mcap_file, metadata_record, record, string
from test_scan import channel_rec, message_index, message_rec, schema_rec

import pursuit_replay.scan as scan_mod
from pursuit_replay import schema
from pursuit_replay.analysis import analyze_logs
from pursuit_replay.errors import LogError
from pursuit_replay.scan import read_log, scan_mcap
from recorders.synthetic import record_synthetic_mission


# ------------------------------------------------------------------------------------------------
# the fast walk against the general walk
class _Count:
    """How often the fast walk answered (finish_fast returned) and read chunks through the index."""

    def __init__(self, monkeypatch):
        self.answered = self.indexed = 0
        finish, checked = scan_mod._Walker.finish_fast, scan_mod._Walker._checked_index
        count = self

        def finish_fast(w):
            finish(w)
            count.answered += 1

        def _checked_index(w, top, rows, bases):
            out = checked(w, top, rows, bases)
            count.indexed += out[0] < bases.size - 1
            return out

        monkeypatch.setattr(scan_mod._Walker, "finish_fast", finish_fast)
        monkeypatch.setattr(scan_mod._Walker, "_checked_index", _checked_index)


def _scan(path: Path, topics, fast: bool, limits=scan_mod.DEFAULT_LIMITS):
    """Everything scan_mcap returns (dict orders, payload bytes, types), or the error's text."""
    scan_mod._FAST_WALK = fast
    try:
        sc = scan_mcap(path, topics=topics, limits=limits)
    except LogError as exc:
        return ("LogError", str(exc))
    finally:
        scan_mod._FAST_WALK = True
    return (sc.truncated, sc.size, sc.profile, sc.library, sc.message_count,
            list(sc.schemas.items()), list(sc.channels.items()),
            list(sc.metadata.items()), list(sc.attachments.items()),
            [(cid, t.dtype.str, t.tolist(), [type(p).__name__ for p in ps], [bytes(p) for p in ps],
              sc.order[cid].tolist()) for cid, (t, ps) in sc.messages.items()],
            list(sc.order))


def _same_scans(path: Path, topic_sets, limits=scan_mod.DEFAULT_LIMITS) -> str:
    """Assert both walks agree for each topic filter; the outcome's kind."""
    kind = ""
    for topics in topic_sets:
        fast, general = _scan(path, topics, True, limits), _scan(path, topics, False, limits)
        assert fast == general, f"fast walk differs from the general walk ({topics})"
        kind = fast[0] if fast[0] == "LogError" else "read"
    return kind


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory) -> Path:
    return record_synthetic_mission(tmp_path_factory.mktemp("fast") / "s.mcap", n_sites=3,
                                    n_steps=12, seed=4)


def test_the_recorders_logs_take_the_fast_walk_and_read_the_same(synthetic, monkeypatch):
    count = _Count(monkeypatch)
    topics = [None, (), ("/frontal_points/truth", "/frontal_points/estimate"), ("/field",),
              ("/nope",)]
    assert _same_scans(synthetic, topics) == "read"
    assert count.answered == len(topics) and count.indexed == len(topics)
    # and through the contract, every topic decoded
    for fast in (True, False):
        scan_mod._FAST_WALK = fast
        try:
            log = read_log(synthetic)
        finally:
            scan_mod._FAST_WALK = True
        if fast:
            first = log
    assert first.arrays.keys() == log.arrays.keys()
    for t in log.arrays:
        for k, v in log.arrays[t].items():
            assert first.arrays[t][k].dtype == v.dtype
            np.testing.assert_array_equal(first.arrays[t][k], v)


@pytest.mark.parametrize("profile", PYTHON_PROFILES, ids=lambda p: p.name)
def test_mcap_python_writer_profiles_read_the_same(profile, synthetic, tmp_path):
    data = write_python(read_content(synthetic.read_bytes()), profile)
    path = tmp_path / "p.mcap"
    path.write_bytes(data)
    assert _same_scans(path, [None, (), ("/frontal_points/truth",)]) == "read"


def test_two_steps_per_chunk_take_the_index(synthetic, tmp_path, monkeypatch):
    """Chunks of 2 (or more) steps: index records of 2 entries each; the index still vouches
    (a log of one chunk holds the definitions too: it is walked record by record)."""
    count = _Count(monkeypatch)
    for size in (2500, 9000, 1 << 20):
        path = tmp_path / f"c{size}.mcap"
        path.write_bytes(write_python(read_content(synthetic.read_bytes()),
                                      Profile("z", chunk_size=size)))
        assert _same_scans(path, [None, ("/frontal_points/estimate",)]) == "read"
    assert count.answered == 6 and count.indexed == 4


# ---- logs built record by record: every layout the fast walk must read or hand over -----------
def _lz4(records: bytes) -> bytes:
    import lz4.frame

    return chunk(lz4.frame.compress(records), usize=len(records), compression="lz4",
                 crc=zlib.crc32(records))


def _zstd(records: bytes, *, crc: bool = True, content_size: bool = True) -> bytes:
    import zstandard

    z = zstandard.ZstdCompressor(write_content_size=content_size).compress(records)
    return chunk(z, usize=len(records), compression="zstd", crc=zlib.crc32(records) if crc else 0)


def _random_log(rng: np.random.Generator) -> bytes:
    """A small MCAP file of random layout: 1-4 channels, 1-6 chunks of random compression, the
    message indexes sometimes lying (an offset moved, an entry dropped or added, a record
    missing or repeated), definitions in any chunk or at top level (also after chunks),
    padding and private records, top-level messages, empty chunks, raw byte damage inside a
    chunk's records (then compressed, with a valid CRC)."""
    n_ch = int(rng.integers(1, 5))
    defs = [schema_rec(1, "s1")] + [channel_rec(c, 1, f"/t{c}") for c in range(1, n_ch + 1)]
    top: list[bytes] = [metadata_record("m", {"k": "v"})]
    if rng.random() < 0.3:
        top += defs
        defs = []
    t = 0
    for k in range(int(rng.integers(1, 7))):
        recs: list[bytes] = []
        if defs and (k == 0 or rng.random() < 0.3):
            take = int(rng.integers(1, len(defs) + 1))
            recs += defs[:take]
            defs = defs[take:]
        index: dict[int, list[tuple[int, int]]] = {}
        for _ in range(int(rng.integers(0, 6))):
            off = sum(map(len, recs))
            cid = int(rng.integers(1, n_ch + 2 if rng.random() < 0.05 else n_ch + 1))
            t += int(rng.integers(0, 3))
            recs.append(message_rec(cid, t, json.dumps({"v": k}).encode() * int(rng.integers(0, 3))))
            index.setdefault(cid, []).append((t, off))
            if rng.random() < 0.05:
                recs.append(record(0x80, b"pad" * int(rng.integers(0, 3))))
        if defs and rng.random() < 0.2:
            recs.append(defs.pop(0))
        raw = bytearray(b"".join(recs))
        if raw and rng.random() < 0.15:
            for i in rng.integers(0, len(raw), size=int(rng.integers(1, 3))):
                raw[i] = int(rng.integers(0, 256))
        raw = bytes(raw)
        kind = rng.random()
        if kind < 0.6:
            top.append(_zstd(raw, crc=rng.random() < 0.8, content_size=rng.random() < 0.95))
        elif kind < 0.8:
            top.append(_lz4(raw))
        else:
            top.append(chunk(raw, usize=len(raw), crc=zlib.crc32(raw) if rng.random() < 0.5 else 0))
        items = list(index.items())
        if items and rng.random() < 0.25:  # the index lies
            j = int(rng.integers(len(items)))
            cid, entries = items[j]
            what = rng.random()
            if what < 0.4:
                e = int(rng.integers(len(entries)))
                entries[e] = (entries[e][0], max(0, entries[e][1] + int(rng.integers(-9, 10))))
            elif what < 0.6:
                entries.pop(int(rng.integers(len(entries))))
            elif what < 0.8:
                entries.append((0, int(rng.integers(0, len(raw) + 40))))
            else:
                items.pop(j)
        if items and rng.random() < 0.05:
            items.append(items[0])
        top += [message_index(cid, entries) for cid, entries in items]
        if rng.random() < 0.05:
            top.append(message_rec(1, t, b'{"top":1}'))
        if rng.random() < 0.1:
            top.append(metadata_record(f"m{k}", {"k": str(k)}))
        if defs and rng.random() < 0.1:
            top.append(defs.pop(0))
    top += defs
    return mcap_file(*top)


def _short_message(cid: int, length: int) -> bytes:
    return record(0x05, struct.pack("<HIQQ", cid, 0, 5, 5)[:length])


_DEFS = schema_rec(1, "s") + channel_rec(1, 1, "/a") + channel_rec(2, 1, "/b")
_M = [message_rec(1, 10, b'{"a":1}'), message_rec(2, 11, b'{"b":1}'), message_rec(1, 12, b"x" * 40)]


def _indexed(records: list[bytes], cids: list[int], pack=_zstd, extra: bytes = b"") -> list[bytes]:
    """A chunk of ``records`` and a true index of the messages among them (``cids``, None: not a
    message)."""
    offs, entries = 0, {}
    for r, c in zip(records, cids):
        if c is not None:
            entries.setdefault(c, []).append((5, offs))
        offs += len(r)
    return [pack(b"".join(records) + extra)] + [message_index(c, e) for c, e in entries.items()]


def _padded(chunk_record: bytes) -> bytes:
    """The chunk record with 5 bytes after its records (its length grown, records' length kept)."""
    length = struct.unpack_from("<Q", chunk_record, 1)[0]
    return chunk_record[:1] + struct.pack("<Q", length + 5) + chunk_record[9:] + b"\xee" * 5


def _resized(chunk_record: bytes, more: int) -> bytes:
    """The chunk record declaring ``more`` uncompressed bytes than it holds, no CRC."""
    b = bytearray(chunk_record)
    usize = struct.unpack_from("<Q", b, 9 + 16)[0]
    struct.pack_into("<QI", b, 9 + 16, usize + more, 0)
    return bytes(b)


LAYOUTS = {
    "plain": lambda: [_zstd(_DEFS)] + _indexed(_M, [1, 2, 1]) + _indexed(_M[::-1], [1, 2, 1]),
    "short message vouched": lambda: [_zstd(_DEFS)] + _indexed(
        [_M[0], _short_message(2, 10), _M[1]], [1, 2, 2]),
    "zero-length message vouched": lambda: [_zstd(_DEFS)] + _indexed(
        [_short_message(1, 0), _M[1]], [1, 2]),
    "message before its channel": lambda: _indexed(_M[:2], [1, 2]) + [_zstd(_DEFS)],
    "channel defined in a later chunk": lambda: [_zstd(_DEFS[: len(schema_rec(1, "s")) + len(
        channel_rec(1, 1, "/a"))])] + _indexed([_M[0]], [1]) + _indexed(
        [channel_rec(2, 1, "/b"), _M[1]], [None, 2]) + _indexed([_M[1]], [2]),
    "definition at top level after a chunk": lambda: [_zstd(schema_rec(1, "s") + channel_rec(
        1, 1, "/a"))] + _indexed([_M[0]], [1]) + [channel_rec(2, 1, "/b")] + _indexed([_M[1]], [2]),
    "message at top level": lambda: [_zstd(_DEFS)] + _indexed([_M[0]], [1]) + [_M[1]],
    "private record in a chunk": lambda: [_zstd(_DEFS)] + _indexed(
        [_M[0], record(0x80, b"v"), _M[1]], [1, None, 2]),
    "padding after a chunk's records": lambda: [_zstd(_DEFS)] + _indexed(_M, [1, 2, 1],
                                                                          extra=b"\x00" * 3),
    "no content size in the frame": lambda: [_zstd(_DEFS)] + _indexed(
        _M, [1, 2, 1], pack=lambda r: _zstd(r, content_size=False)),
    "a failed chunk CRC": lambda: [_zstd(_DEFS)] + _indexed(
        _M, [1, 2, 1], pack=lambda r: chunk(r, usize=len(r), crc=zlib.crc32(r) ^ 1)),
    "an empty chunk": lambda: [_zstd(_DEFS), chunk(b"", usize=0)] + _indexed(_M, [1, 2, 1]),
    "an empty chunk with an index": lambda: [_zstd(_DEFS), chunk(b"", usize=0),
                                             message_index(1, [(5, 0)])] + _indexed(_M, [1, 2, 1]),
    "index into the next chunk": lambda: [_zstd(_DEFS), _zstd(_M[0]), message_index(
        1, [(5, 0), (5, len(_M[0]))])] + _indexed(_M, [1, 2, 1]),
    "index before any chunk": lambda: [message_index(1, [(5, 0)]), _zstd(_DEFS)] + _indexed(
        _M, [1, 2, 1]),
    "lz4 and none and zstd": lambda: [_zstd(_DEFS)] + _indexed(_M, [1, 2, 1], pack=_lz4) + _indexed(
        _M, [1, 2, 1], pack=lambda r: chunk(r, usize=len(r))) + _indexed(_M, [1, 2, 1]),
    "records shorter than their chunk record": lambda: [_zstd(_DEFS)] + _indexed(
        _M, [1, 2, 1], pack=lambda r: _padded(_zstd(r))) + _indexed(
        _M, [1, 2, 1], pack=lambda r: _padded(chunk(r, usize=len(r)))) + _indexed(
        _M, [1, 2, 1], pack=lambda r: _padded(_lz4(r))),
    "lz4 declaring more than it holds": lambda: [_zstd(_DEFS)] + _indexed(
        _M, [1, 2, 1], pack=lambda r: _resized(_lz4(r), 7)),
    "none declaring more or less than it holds": lambda: [_zstd(_DEFS)] + _indexed(
        _M, [1, 2, 1], pack=lambda r: chunk(r, usize=len(r) + 3)) + _indexed(
        _M, [1, 2, 1], pack=lambda r: chunk(r, usize=len(r) - 3)),
    "a chunk's declared size too small": lambda: [_zstd(_DEFS)] + _indexed(
        _M, [1, 2, 1], pack=lambda r: chunk(r, usize=len(r) - 1)),
    "an unknown compression": lambda: [_zstd(_DEFS)] + _indexed(
        _M, [1, 2, 1], pack=lambda r: chunk(r, usize=len(r), compression="brotli")),
    "an index entry repeated": lambda: [_zstd(_DEFS), _zstd(_M[0] + _M[1]),
                                        message_index(1, [(5, 0), (5, 0)]),
                                        message_index(2, [(5, len(_M[0]))])],
    "definitions twice, differently": lambda: [_zstd(_DEFS)] + _indexed(_M, [1, 2, 1]) + [
        _zstd(channel_rec(1, 1, "/other"))],
}


@pytest.mark.parametrize("name", sorted(LAYOUTS))
def test_layouts_read_and_fail_the_same(name, tmp_path, monkeypatch):
    count = _Count(monkeypatch)
    path = tmp_path / "layout.mcap"
    for footer in (True, False):
        path.write_bytes(mcap_file(metadata_record("m", {"k": "v"}), *LAYOUTS[name](),
                                   footer=footer))
        _same_scans(path, [None, ("/a",), ()])
    if name in ("plain", "lz4 and none and zstd", "an empty chunk", "channel defined in a later chunk",
                "index before any chunk"):
        assert count.indexed == 3  # the fast walk read it, through the index (whole files only)


_SIZE_CAPPED = ["LogError", "LogError", "read"]  # the synthetic log (two chunkings) refused


@pytest.mark.parametrize("limits, expected", [
    (scan_mod.ScanLimits(max_chunk_bytes=200), _SIZE_CAPPED),
    (scan_mod.ScanLimits(max_decompressed_bytes=3000), _SIZE_CAPPED),
    (scan_mod.ScanLimits(max_chunk_bytes=1000, max_decompressed_bytes=20_000), _SIZE_CAPPED),
    (scan_mod.ScanLimits(max_idle_records=1), ["read", "read", "read"])])  # one private record
def test_caps_refuse_the_same(limits, expected, synthetic, tmp_path):
    """Caps below what a log declares: the same refusal (or read) through either walk."""
    kinds = []
    for size in (900, 1 << 20):
        path = tmp_path / f"caps{size}.mcap"
        path.write_bytes(write_python(read_content(synthetic.read_bytes()), Profile("z", chunk_size=size)))
        kinds.append(_same_scans(path, [None, ()], limits))
    path.write_bytes(mcap_file(*LAYOUTS["private record in a chunk"]()))
    kinds.append(_same_scans(path, [None], limits))
    assert kinds == expected  # and both walks refuse (or read) alike, every time


def _with_summary(data: bytes, rng: np.random.Generator) -> bytes:
    """The file ``data`` (of :func:`mcap_file`) with a summary of chunk index records, true or
    (sometimes) lying: a chunk's start moved, a chunk or an index offset left out, one added."""
    records, off = [], len(MAGIC)
    while True:
        op, length = struct.unpack_from("<BQ", data, off)
        if op == 0x0F:
            break
        records.append((op, off, 9 + length))
        off += 9 + length
    data_end = off + 9 + struct.unpack_from("<Q", data, off + 1)[0]
    chunks: list[list] = []
    for op, at, size in records:
        if op == 0x06:
            chunks.append([at, size, {}, 0])
        elif op == 0x07 and chunks:
            chunks[-1][2][struct.unpack_from("<H", data, at + 9)[0]] = at
            chunks[-1][3] += size
    others = [at for op, at, _size in records if op not in (0x06, 0x07)]
    if chunks and others and rng.random() < 0.15:  # another record listed as a message index
        chunks[int(rng.integers(len(chunks)))][2][998] = others[int(rng.integers(len(others)))]
    if chunks and rng.random() < 0.3:
        c = chunks[int(rng.integers(len(chunks)))]
        what = rng.random()
        if what < 0.3:
            c[0] += int(rng.integers(-12, 13))
        elif what < 0.5:
            chunks.remove(c)
        elif what < 0.7 and c[2]:
            c[2].pop(next(iter(c[2])))
        elif what < 0.85:
            c[2][999] = int(rng.integers(0, data_end))
        else:
            chunks.append(list(c))
    summary = b""
    for start, size, offsets, index_len in chunks:
        pairs = b"".join(struct.pack("<HQ", k, v) for k, v in offsets.items())
        summary += record(0x08, struct.pack("<QQQQI", 0, 0, start, size, len(pairs)) + pairs
                          + struct.pack("<Q", index_len) + string("zstd") + struct.pack("<QQ", 0, 0))
    footer = record(0x02, struct.pack("<QQI", data_end, 0, 0))
    return data[:data_end] + summary + footer + MAGIC


def test_built_logs_read_and_fail_the_same(tmp_path, monkeypatch):
    """3,000 random layouts (fixed seed), with a summary (true or lying) or without, each read
    for every topic, some and none by both walks: the same result or the same error every time,
    and both kinds seen plenty."""
    count = _Count(monkeypatch)
    rng = np.random.default_rng(20261218)
    path = tmp_path / "built.mcap"
    kinds = {"read": 0, "LogError": 0}
    planned = 0
    plan = scan_mod._Walker._summary_plan

    def _summary_plan(w):
        nonlocal planned
        out = plan(w)
        planned += out is not None
        return out

    monkeypatch.setattr(scan_mod._Walker, "_summary_plan", _summary_plan)
    for k in range(3000):
        data = _random_log(rng)
        path.write_bytes(_with_summary(data, rng) if k % 2 else data)
        kinds[_same_scans(path, [None, ("/t1",), ()])] += 1
    assert kinds["read"] > 1000 and kinds["LogError"] > 200, kinds
    assert count.indexed > 1000 and count.answered > 1500 and planned > 1000, (vars(count), planned)


def test_summary_edits_read_the_same(synthetic, tmp_path):
    """Every kind of byte change in the summary's chunk index records (its CRC switched off, so
    the reader meets the lie): the summary is only a hint."""
    data = bytearray(synthetic.read_bytes())
    footer_at = len(data) - 8 - 29
    off = struct.unpack_from("<Q", data, footer_at + 9)[0]
    spots = []
    while off < footer_at:
        op, length = struct.unpack_from("<BQ", data, off)
        if op == 0x08:
            spots += range(off + 9 + 16, off + 9 + 60)  # chunk start, length, the offsets map
        off += 9 + length
    struct.pack_into("<I", data, len(data) - 8 - 4, 0)
    rng = np.random.default_rng(11)
    path = tmp_path / "summary.mcap"
    kinds = []
    for i in rng.choice(spots, size=500, replace=False):
        b = bytearray(data)
        b[i] = (b[i] + int(rng.integers(1, 256))) % 256
        path.write_bytes(bytes(b))
        kinds.append(_same_scans(path, [None, ("/frontal_points/truth",)]))
    # the data section is intact: a lying summary never stops the log from being read
    assert kinds == ["read"] * 500, sorted(set(kinds))


@pytest.mark.parametrize("crcs", [False, True])
def test_random_byte_edits_read_and_fail_the_same(crcs, synthetic, tmp_path, monkeypatch):
    """2,000 random byte changes (and cuts) of a log of the project's layout, without CRCs (the
    damage reaches the parser) and with them: both walks agree every time."""
    count = _Count(monkeypatch)
    data = write_python(read_content(synthetic.read_bytes()), Profile("z", chunk_size=900, crcs=crcs))
    rng = np.random.default_rng(7 + crcs)
    path = tmp_path / "edit.mcap"
    kinds = set()
    for _ in range(2000):
        b = bytearray(data)
        for i in rng.integers(0, len(b), size=int(rng.integers(1, 4))):
            b[i] = int(rng.integers(0, 256))
        if rng.random() < 0.1:
            b = b[: int(rng.integers(8, len(b)))]
        path.write_bytes(bytes(b))
        kinds.add(_same_scans(path, [None, ("/frontal_points/estimate",)]))
    assert kinds == {"read", "LogError"}
    assert count.answered > 200


def test_index_edits_with_valid_crcs_read_the_same(synthetic, tmp_path, monkeypatch):
    """Every byte of the message index records changed in turn (the data-end CRC made valid
    again): the index is only a hint, so every read is the general walk's."""
    count = _Count(monkeypatch)
    data = bytearray(synthetic.read_bytes())
    summary_start = struct.unpack_from("<Q", data, len(data) - 8 - 29 + 9)[0]
    spots, off = [], 8
    while off < summary_start:
        op, length = struct.unpack_from("<BQ", data, off)
        if op == 0x07:
            spots += range(off, off + 9 + length)
        if op == 0x0F:
            data_end = off
            break
        off += 9 + length
    rng = np.random.default_rng(3)
    path = tmp_path / "index.mcap"
    for i in rng.choice(spots, size=600, replace=False):
        b = bytearray(data)
        b[i] = (b[i] + int(rng.integers(1, 256))) % 256
        struct.pack_into("<I", b, data_end + 9, zlib.crc32(b[:data_end]))
        struct.pack_into("<I", b, len(b) - 8 - 4, 0)  # the summary CRC (covers nothing edited)
        path.write_bytes(bytes(b))
        _same_scans(path, [None, ("/frontal_points/truth",)])
    assert count.answered > 300 and count.indexed > 300


def test_large_logs_take_the_general_walk(synthetic, tmp_path, monkeypatch):
    count = _Count(monkeypatch)
    monkeypatch.setattr(scan_mod, "_BATCH_MAX_BYTES", 100)
    assert _same_scans(synthetic, [None]) == "read"
    assert count.answered == 0


def test_analysis_is_the_same_through_either_walk_and_checks(tmp_path):
    paths = [record_synthetic_mission(tmp_path / f"m{k}.mcap", n_sites=4, n_steps=20, seed=k)
             for k in range(3)]
    (tmp_path / "cut.mcap").write_bytes(paths[0].read_bytes()[:-300])
    tables = []
    for fast in (True, False):
        scan_mod._FAST_WALK = schema._FAST_SITES = fast
        try:
            tables.append(analyze_logs(tmp_path, workers=1).to_json())
        finally:
            scan_mod._FAST_WALK = schema._FAST_SITES = True
    assert tables[0] == tables[1] and "truncated" in tables[0]


# ------------------------------------------------------------------------------------------------
# per-site number topics: the checks on the bytes against the checks on every value
TOPIC = "/frontal_points/estimate"


def _payloads(n: int = 4, sites: int = 3, seed: int = 0) -> list[bytes]:
    rng = np.random.default_rng(seed)
    return [json.dumps({"step": 2 * k, "p_tilde_hat": rng.standard_normal(sites).tolist(),
                        "p_tilde_std": rng.random(sites).tolist()}, separators=(",", ":")).encode()
            for k in range(n)]


def _arrays(topic: str, payloads: list[bytes], fast: bool, sites: int = 3):
    schema._FAST_SITES = fast
    try:
        out = schema.topic_arrays(topic, np.arange(len(payloads), dtype=np.int64) * 10,
                                  [memoryview(p) for p in payloads], n_sites=sites, source="x")
    except LogError as exc:
        return str(exc)
    finally:
        schema._FAST_SITES = True
    return {k: (v.dtype.str, v.shape, v.tobytes()) for k, v in out.items()}


def _fast_answers(topic: str, payloads: list[bytes], sites: int = 3) -> bool:
    """Both checks agree (arrays to the bit, or the error text); True if the fast one answered."""
    assert _arrays(topic, payloads, True, sites) == _arrays(topic, payloads, False, sites)
    spec = schema.TOPICS[topic]
    try:
        msgs, joined = schema._decode_messages(topic, payloads, "x")
    except LogError:  # not JSON: neither path gets as far
        return False
    return schema._number_arrays_fast(spec, np.arange(len(payloads)), msgs, len(payloads), joined,
                                      sites) is not None


@pytest.mark.parametrize("edit, answers", [
    (lambda p: p, True),
    (lambda p: p.replace(b",", b" ,\n").replace(b":", b"\t: "), True),
    (lambda p: p.replace(b'"p_tilde_hat":[', b'"p_tilde_hat":[null,', 1), False),
    (lambda p: p.replace(b'"p_tilde_hat":[', b'"p_tilde_hat":[true,', 1), False),
    (lambda p: p.replace(b'"p_tilde_hat":[', b'"p_tilde_hat":[false,', 1), False),
    (lambda p: p.replace(b'"p_tilde_hat":[', b'"p_tilde_hat":["1",', 1), False),
    (lambda p: p.replace(b'"p_tilde_hat":[', b'"p_tilde_hat":[[1],', 1), False),
    (lambda p: p.replace(b'"p_tilde_hat":[', b'"p_tilde_hat":[{},', 1), False),
    (lambda p: p.replace(b'"p_tilde_hat":[', b'"p_tilde_hat":[1e999,', 1), False),
    (lambda p: p.replace(b'"p_tilde_hat":[', b'"p_tilde_hat":[123456789012345678901,', 1), False),
    (lambda p: p.replace(b'"p_tilde_hat":[', b'"p_tilde_hat":[9007199254740993,', 1), False),
    (lambda p: p.replace(b'"p_tilde_hat":[', b'"p_tilde_hat":[-0,0,1E-400,', 1), False),
    (lambda p: p.replace(b'"p_tilde_hat"', b'"\\u0070_tilde_hat"'), False),
    (lambda p: p.replace(b'"step":', b'"step":1.0,"s":'), False),
    (lambda p: p.replace(b'"step":', b'"step":-'), False),
    (lambda p: p.replace(b'{"step":', b'{"step":0,"step":'), False),
    (lambda p: p.replace(b'{"step":', b'{"extra":1,"step":'), False),
    (lambda p: p.replace(b',"p_tilde_std"', b',"p_tilde_std":[],"q"'), False),
    (lambda p: p + b",{}", False),
    (lambda p: b'{"p_tilde_std":[0,0,0],' + p[1:].replace(b',"p_tilde_std"', b',"x"'), False),
])
def test_fast_number_checks_agree_with_the_general_checks(edit, answers):
    """Each edit of one message or all: the same arrays or the same error; ``answers``: whether
    the fast checks must answer."""
    base = _payloads()
    for payloads in ([edit(p) for p in base], base[:-1] + [edit(base[-1])]):
        assert _fast_answers(TOPIC, payloads) is (answers or payloads == base)


def test_fast_number_checks_integers_and_every_topic():
    ints = [json.dumps({"step": k, "p_tilde_hat": [1, -2, 2**53 + 1], "p_tilde_std": [0, 5, 7]},
                       separators=(",", ":")).encode() for k in range(3)]
    assert _fast_answers(TOPIC, ints)  # integers read as float64, as numpy.array reads them
    for topic in schema._PLAIN_NUMBER_TOPICS:
        spec = schema.TOPICS[topic]
        rng = np.random.default_rng(1)
        payloads = [json.dumps({"step": k, **{f.name: rng.standard_normal(2).tolist()
                                              for f in spec.fields}}).encode() for k in range(5)]
        assert _fast_answers(topic, payloads, sites=2)
        assert not _fast_answers(topic, payloads, sites=3)  # the wrong number of sites
        assert not _fast_answers(topic, payloads[::-1], sites=2)  # steps decreasing
    for topic in set(schema.TOPICS) - set(schema._PLAIN_NUMBER_TOPICS):
        assert schema.TOPICS[topic].fields[0].kind != "number" or topic == "/field"


def test_fast_number_checks_random_byte_edits():
    """4,000 random one- or two-byte edits with JSON-significant characters (fixed seed): never a
    disagreement, and the fast checks answer on many."""
    rng = np.random.default_rng(99)
    base = _payloads(n=3, sites=2, seed=5)
    alphabet = b'0123456789-+.eE,[]{}":ntrueflsa \\_p'
    answered = 0
    for payloads in random_byte_edits(rng, base, alphabet, 4000):
        answered += _fast_answers(TOPIC, payloads, sites=2)
    assert answered > 400


# ------------------------------------------------------------------------------------------------
# the prefetch: a small file is not walked for it
def test_a_small_file_is_not_walked_for_prefetch(synthetic, monkeypatch):
    buf = synthetic.read_bytes()

    class Untouchable:
        def unpack_from(self, *a):
            raise AssertionError("the framing was walked")

    monkeypatch.setattr(scan_mod, "_REC", Untouchable())
    assert scan_mod._prefetch_zstd(buf, scan_mod.DEFAULT_LIMITS) == {}
    monkeypatch.setattr(scan_mod, "PREFETCH_MIN_BYTES", 8 * len(buf) + 8)
    assert scan_mod._prefetch_zstd(buf, scan_mod.DEFAULT_LIMITS) == {}
    monkeypatch.setattr(scan_mod, "PREFETCH_MIN_BYTES", 8 * len(buf))  # now it looks
    with pytest.raises(AssertionError, match="walked"):
        scan_mod._prefetch_zstd(buf, scan_mod.DEFAULT_LIMITS)


@pytest.mark.parametrize("fast", [True, False])
def test_payloads_that_are_json_only_joined_are_refused(tmp_path, monkeypatch, fast):
    """A message whose payload is half an object, the next holding the rest and a second
    object: joined they decode to as many objects as there are messages (at the wrong log
    times), alone they are not JSON. Both checkers refuse it, naming the message."""
    from pursuit_replay import schema as schema_module
    from pursuit_replay.errors import LogError
    from pursuit_replay.scan import read_log

    monkeypatch.setattr(schema_module, "_FAST_SITES", fast)
    golden = Path(__file__).resolve().parent.parent / "fixtures" / "golden.mcap"
    content = read_content(golden.read_bytes())
    topic = "/frontal_points/estimate"
    cid = next(c.id for c in content.channels.values() if c.topic == topic)
    mine = [i for i, m in enumerate(content.messages) if m.channel_id == cid]
    data = [content.messages[i].data for i in mine[:3]]
    cut = data[0].index(b",", data[0].index(b"["))  # inside the first array of step 0
    # payloads 0 and 1: step 0 cut in two; payload 2: steps 1 and 2
    spliced = [data[0][:cut], data[0][cut + 1:], data[1] + b"," + data[2]]
    for i, payload in zip(mine, spliced):
        content.messages[i].data = payload
    path = tmp_path / "spliced.mcap"
    path.write_bytes(write_python(content, Profile("spliced")))
    with pytest.raises(LogError, match=r"topic /frontal_points/estimate: message 0 is not valid JSON"):
        read_log(path, [topic], warn=False)
