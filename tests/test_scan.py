"""Tests of the one MCAP scan core (pursuit_replay.scan) on layouts built by hand.

Files are made with the small independent record builder of ``test_hostile_logs`` (mcap.dev/spec)
or with mcap's own ``Writer``; expected messages come from mcap's own readers or from the
records the test wrote, never from the scanner under test.
"""

from __future__ import annotations

import io
import json
import struct
import warnings
import zlib
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import NonSeekingReader, make_reader
from test_hostile_logs import MAGIC, chunk, mcap_file, metadata_record, record, string

from pursuit_replay import schema
from pursuit_replay.analysis import analyze_logs
from pursuit_replay.errors import LogError
from pursuit_replay.replay import TruncatedLogWarning, open_log
from pursuit_replay.scan import LogStatus, log_status, read_log, scan_mcap

ROOT = Path(__file__).resolve().parent.parent
GOLDEN = ROOT / "fixtures" / "golden.mcap"


def schema_rec(sid: int, name: str, data: bytes = b"{}", enc: str = "jsonschema", pad: bytes = b"") -> bytes:
    return record(0x03, struct.pack("<H", sid) + string(name) + string(enc)
                  + struct.pack("<I", len(data)) + data + pad)


def channel_rec(cid: int, sid: int, topic: str, enc: str = "json", pad: bytes = b"") -> bytes:
    return record(0x04, struct.pack("<HH", cid, sid) + string(topic) + string(enc)
                  + struct.pack("<I", 0) + pad)


def message_rec(cid: int, log_time: int, data: bytes, seq: int = 0) -> bytes:
    return record(0x05, struct.pack("<HIQQ", cid, seq, log_time, log_time) + data)


def message_index(cid: int, entries: list[tuple[int, int]]) -> bytes:
    body = b"".join(struct.pack("<QQ", t, o) for t, o in entries)
    return record(0x07, struct.pack("<H", cid) + struct.pack("<I", len(body)) + body)


def zchunk(records: bytes) -> bytes:
    import zstandard

    return chunk(zstandard.ZstdCompressor().compress(records), usize=len(records),
                 compression="zstd", crc=zlib.crc32(records))


def test_definitions_in_a_chunk_of_unwanted_messages_are_read():
    """Channel B is defined in a chunk holding only A's messages (its index names A only);
    reading B alone must still find B's messages in the next chunk."""
    c1 = (schema_rec(1, "sa") + channel_rec(1, 1, "/a") + message_rec(1, 10, b'{"a":1}')
          + schema_rec(2, "sb") + channel_rec(2, 2, "/b") + message_rec(1, 20, b'{"a":2}'))
    c2 = message_rec(2, 15, b'{"b":1}') + message_rec(2, 25, b'{"b":2}')
    data = mcap_file(zchunk(c1), message_index(1, [(10, 0), (20, 0)]), zchunk(c2),
                     message_index(2, [(15, 0), (25, 0)]))
    path = Path("/tmp") / f"defs-{id(data)}.mcap"
    path.write_bytes(data)
    try:
        sc = scan_mcap(path, topics=("/b",))
        times, payloads = sc.topic_messages("/b")
        assert times.tolist() == [15, 25] and [bytes(p) for p in payloads] == [b'{"b":1}', b'{"b":2}']
        assert sc.message_count == 4 and sc.topic_messages("/a")[0].size == 0
        # mcap's own reader agrees on the file
        got = [(c.topic, m.log_time) for _s, c, m in NonSeekingReader(io.BytesIO(data)).iter_messages()]
        assert sorted(got) == [("/a", 10), ("/a", 20), ("/b", 15), ("/b", 25)]
    finally:
        path.unlink()


def test_padded_records_private_opcodes_and_order(tmp_path):
    """Records padded past their known fields, private opcodes at top level and inside a chunk,
    messages out of log-time order with ties: handed back by (log time, file order)."""
    msgs = [(1, 30, b"m0"), (2, 10, b"m1"), (1, 10, b"m2"), (2, 30, b"m3"), (1, 20, b"m4"),
            (2, 10, b"m5")]
    topic = {1: "/x", 2: "/y"}
    expect = sorted(range(len(msgs)), key=lambda i: (msgs[i][1], i))
    for pad in (b"", b"\xaa" * 5):
        private = record(0x81, b"vendor data")
        body = (schema_rec(1, "s", pad=pad) + channel_rec(1, 1, "/x", pad=pad) + private
                + channel_rec(2, 1, "/y", pad=pad)
                + b"".join(message_rec(c, t, d) for c, t, d in msgs[:3]) + record(0x80, b""))
        body2 = b"".join(message_rec(c, t, d) for c, t, d in msgs[3:])
        data = mcap_file(private, metadata_record("m", {"k": "v"}), zchunk(body), private,
                         chunk(body2, usize=len(body2)))
        path = tmp_path / "padded.mcap"
        path.write_bytes(data)
        sc = scan_mcap(path)
        assert sc.metadata == {"m": {"k": "v"}} and not sc.truncated
        got = [(ch.topic, t, bytes(p)) for ch, t, p in sc.iter_messages()]
        assert got == [(topic[msgs[i][0]], msgs[i][1], msgs[i][2]) for i in expect]
        for cid, name in topic.items():
            want = [msgs[i][2] for i in expect if msgs[i][0] == cid]
            assert [bytes(p) for p in sc.topic_messages(name)[1]] == want
        if not pad:  # mcap 1.6's own reader misreads padded definitions in a chunk (0 messages)
            theirs = sorted((c.topic, m.log_time, m.data) for _s, c, m in
                            NonSeekingReader(io.BytesIO(data)).iter_messages(log_time_order=False))
            assert sorted(got) == theirs


def test_two_channels_on_one_topic_merge_in_order(tmp_path):
    body = (schema_rec(1, "s") + channel_rec(1, 1, "/x") + channel_rec(2, 1, "/x")
            + message_rec(2, 5, b"b5") + message_rec(1, 5, b"a5") + message_rec(1, 3, b"a3"))
    path = tmp_path / "two.mcap"
    path.write_bytes(mcap_file(chunk(body, usize=len(body))))
    times, payloads = scan_mcap(path).topic_messages("/x")
    assert times.tolist() == [3, 5, 5] and [bytes(p) for p in payloads] == [b"a3", b"b5", b"a5"]


def test_crc_compression_and_structure_errors(tmp_path):
    good = schema_rec(1, "s") + channel_rec(1, 1, "/x") + message_rec(1, 1, b"{}")
    cases = {
        "chunk-crc": (chunk(good, usize=len(good), crc=zlib.crc32(good) ^ 1),
                      r"corrupt MCAP: the chunk at byte \d+ fails its CRC check"),
        "compression": (chunk(good, usize=len(good), compression="brotli"),
                        r"uses compression 'brotli', which this reader does not know"),
        "size": (chunk(good, usize=len(good) + 3), r"holds \d+ bytes once decompressed, not the \d+ it declares"),
        "inner": (chunk(good[:-1], usize=len(good) - 1), r"corrupt MCAP: the chunk at byte \d+: a record "
                  r"\(opcode 0x5\) runs past the end of its chunk"),
        "short-message": (record(0x05, b"\x01\x00"), r"corrupt MCAP: a message record is too short"),
        "orphan": (message_rec(9, 1, b"{}"), r"messages on channel 9, which has no channel record"),
        "redefined": (schema_rec(1, "s") + schema_rec(1, "t"), r"schema id 1 is defined twice, differently"),
        "bad-utf8": (record(0x0C, struct.pack("<I", 2) + b"\xff\xfe" + struct.pack("<I", 0)),
                     r"a string is not UTF-8"),
    }
    att_body = struct.pack("<QQ", 0, 0) + string("a.bin") + string("x") + struct.pack("<Q", 3) + b"abc"
    cases["attachment-crc"] = (record(0x09, att_body + struct.pack("<I", zlib.crc32(att_body) ^ 1)),
                               r"attachment 'a.bin' fails its CRC check")
    for name, (rec, pattern) in cases.items():
        path = tmp_path / f"{name}.mcap"
        path.write_bytes(mcap_file(rec))
        with pytest.raises(LogError, match=rf"{name}.mcap: .*{pattern}"):
            scan_mcap(path)
    # the same attachment with its right CRC reads
    path = tmp_path / "att.mcap"
    path.write_bytes(mcap_file(record(0x09, att_body + struct.pack("<I", zlib.crc32(att_body)))))
    assert scan_mcap(path).attachments == {"a.bin": b"abc"}


def test_cut_files_keep_every_complete_chunk(tmp_path):
    bodies = [schema_rec(1, "s") + channel_rec(1, 1, "/x")] + [message_rec(1, t, b"%d" % t) for t in range(6)]
    chunks = [zchunk(b) for b in bodies]
    data = mcap_file(*chunks)
    ends = np.cumsum([len(MAGIC) + len(record(0x01, string("") + string("hostile-test")))]
                     + [len(c) for c in chunks])
    for cut in range(len(MAGIC), len(data)):
        path = tmp_path / "cut.mcap"
        path.write_bytes(data[:cut])
        sc = scan_mcap(path, topics=("/x",))
        whole = int(np.sum(ends[1:] <= cut))  # chunks that end before the cut
        assert sc.truncated == (cut < len(data)), cut
        assert sc.topic_messages("/x")[0].tolist() == list(range(max(0, whole - 1))), cut


def test_scan_of_golden_agrees_with_mcaps_reader():
    summary_reader = make_reader(io.BytesIO(GOLDEN.read_bytes()), validate_crcs=True)
    theirs: dict[str, list] = {}
    for _s, c, m in summary_reader.iter_messages(log_time_order=True):
        theirs.setdefault(c.topic, []).append((m.log_time, m.data))
    sc = scan_mcap(GOLDEN)
    assert sc.message_count == sum(len(v) for v in theirs.values())
    for topic, rows in theirs.items():
        times, payloads = sc.topic_messages(topic)
        assert list(zip(times.tolist(), map(bytes, payloads))) == rows
    for t in schema.TOPICS:  # a filter keeps exactly its topic
        only = scan_mcap(GOLDEN, topics=(t,))
        assert [ch.topic for ch, _t, _p in only.iter_messages()] == [t] * len(theirs[t])


def test_log_status_is_the_contract_without_messages():
    st = log_status(GOLDEN)
    full = open_log(GOLDEN)
    assert isinstance(st, LogStatus) and st.complete
    assert (st.config, st.status, st.steps_recorded, st.error, st.truncated, st.topics) == (
        full.config, full.status, full.steps_recorded, full.error, False, full.topics)
    assert st.schema_version == full.schema_version == full.config["schema_version"]
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # log_status warns of nothing: resume decides quietly
        cut = log_status(ROOT / "fixtures" / "truncated.mcap")
    assert cut.truncated and not cut.complete and cut.status == "incomplete"
    with pytest.raises(LogError, match="fails its CRC check"):
        log_status(ROOT / "fixtures" / "corrupt.mcap")
    with pytest.raises(LogError, match="schema version '999'"):
        log_status(ROOT / "fixtures" / "wrong_version.mcap")


def test_read_log_options_are_checked():
    with pytest.raises(ValueError, match="'/nope' is not a topic of the log contract"):
        read_log(GOLDEN, ["/nope"])
    with pytest.raises(TypeError):
        read_log(GOLDEN, None, True)  # type: ignore[misc]  # options are keyword-only
    with pytest.raises(TypeError, match="limits must be a ScanLimits"):
        scan_mcap(GOLDEN, limits={"max_chunk_bytes": 1})  # type: ignore[arg-type]


def test_readers_align_by_step_not_by_log_time(tmp_path):
    """Estimates stamped 3 ns after the truth, and both on a real time origin: the analysis is
    unchanged (matching is by step); the Datasets carry the log times they were given."""
    from _reencode import Profile, read_content, write_python
    from mcap.records import Message

    c = read_content(GOLDEN.read_bytes())
    est = next(i for i, ch in c.channels.items() if ch.topic == "/frontal_points/estimate")
    origin = 1_401_580_800 * 10**9  # 2014-06-01T00:00:00Z
    c.messages = [Message(channel_id=m.channel_id, sequence=m.sequence,
                          log_time=origin + m.log_time + (3 if m.channel_id == est else 0),
                          publish_time=m.publish_time, data=m.data) for m in c.messages]
    path = tmp_path / "stamped.mcap"
    path.write_bytes(write_python(c, Profile("stamped", order="shuffled", seed=5)))
    a, b = analyze_logs([path]), analyze_logs([GOLDEN])
    np.testing.assert_array_equal(a.errors["rms_error"].values, b.errors["rms_error"].values)
    log = open_log(path)
    np.testing.assert_array_equal(log["/frontal_points/estimate"]["step"].values, np.arange(50))
    assert log.time_range_ns[0] == origin
    # a step missing from one topic only: named, never silently shifted
    c2 = read_content(GOLDEN.read_bytes())
    c2.messages = [m for m in c2.messages
                   if not (m.channel_id == est and json.loads(m.data)["step"] == 17)]
    c2.metadata = [m for m in c2.metadata if m.name != "mission_status"]  # an incomplete log ...
    path2 = tmp_path / "gap.mcap"
    path2.write_bytes(write_python(c2, Profile("gap")))
    from pursuit_replay.analysis import read_estimates  # ... read as far as it goes

    with pytest.raises(LogError, match="no usable time series|cover different steps"):
        read_estimates(path2)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", TruncatedLogWarning)
        gap = open_log(path2)
    assert 17 not in gap["/frontal_points/estimate"]["step"].values
    assert 17 in gap["/frontal_points/truth"]["step"].values


@pytest.mark.parametrize("profile", ["zstd", "none-no-crc", "unchunked-no-crc"])
def test_random_corruption_is_a_log_error_or_a_good_read(profile, tmp_path):
    """400 random byte changes (fixed seed) in a small log without CRCs (so the parser itself
    meets the damage): every read either succeeds or raises LogError — never another exception."""
    from _reencode import Profile, read_content, write_python

    from recorders.synthetic import record_synthetic_mission

    src = record_synthetic_mission(tmp_path / "src.mcap", n_sites=3, n_steps=6, seed=1)
    prof = {"zstd": Profile("z", chunk_size=512),
            "none-no-crc": Profile("n", compression="none", crcs=False, chunk_size=512),
            "unchunked-no-crc": Profile("u", chunked=False, crcs=False)}[profile]
    data = bytearray(write_python(read_content(src.read_bytes()), prof))
    rng = np.random.default_rng(12345)
    path = tmp_path / "fuzz.mcap"
    outcomes = {"read": 0, "LogError": 0}
    for _ in range(400):
        b = bytearray(data)
        for i in rng.integers(0, len(b), size=int(rng.integers(1, 4))):
            b[i] = int(rng.integers(0, 256))
        if rng.random() < 0.2:  # and sometimes cut it too
            b = b[: int(rng.integers(8, len(b)))]
        path.write_bytes(bytes(b))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            try:
                open_log(path)
                log_status(path)
            except LogError:
                outcomes["LogError"] += 1
            else:
                outcomes["read"] += 1
    assert outcomes["LogError"] > 100  # the damage was real


# ---- the fast /field path: what the general checker says, or "not sure" -------------------------
def _field_payloads(n: int = 3, ny: int = 3, nx: int = 4, seed: int = 0) -> list[bytes]:
    rng = np.random.default_rng(seed)
    x, y = np.linspace(0, 1.5, nx).tolist(), np.linspace(-1, 1, ny).tolist()
    return [json.dumps({"step": 2 * k, "x": x, "y": y, "phi": rng.standard_normal((ny, nx)).tolist()},
                       separators=(",", ":")).encode() for k in range(n)]


def _both(payloads: list[bytes]):
    """(general checker's arrays or None if it refused, fast path's arrays or None)."""
    from pursuit_replay.scan import field_arrays_fast

    times = np.arange(len(payloads), dtype=np.int64) * 10
    views = [memoryview(p) for p in payloads]  # as the scan hands them over
    try:
        slow = schema.topic_arrays("/field", times, views, n_sites=1)
    except LogError:
        slow = None
    return slow, field_arrays_fast(times, views)


def _agree(payloads: list[bytes]) -> bool:
    """The fast path returns the general checker's arrays exactly, or None; never accepts what the
    general checker refuses. True when the fast path answered."""
    slow, fast = _both(payloads)
    if fast is None:
        return False
    assert slow is not None, "the fast path accepted a /field the contract refuses"
    assert fast.keys() == slow.keys()
    for k in slow:
        assert fast[k].dtype == slow[k].dtype and fast[k].shape == slow[k].shape, k
        np.testing.assert_array_equal(fast[k], slow[k])
    return True


@pytest.mark.parametrize("edit, answers", [
    (lambda p: p, True),
    (lambda p: p.replace(b'"phi":[[', b'"phi":[[null,', 1).replace(b"]],", b"]],", 1), None),
    (lambda p: p.replace(b'"phi":[[', b'"phi":[[null,').replace(b"],[", b"],[", 1), None),
    (lambda p: p.replace(b'"phi":[[', b'"phi":[[7,'), None),          # a row one value too long
    (lambda p: p.replace(b'"phi":[[', b'"phi":[[true,'), False),
    (lambda p: p.replace(b'"phi":[[', b'"phi":[["1",'), False),
    (lambda p: p.replace(b'"phi":[[', b'"phi":[[{},'), False),
    (lambda p: p.replace(b'"phi":[[', b'"phi":[[[1],'), False),
    (lambda p: p.replace(b'"x":[', b'"x":[null,'), False),
    (lambda p: p.replace(b'"x":[', b'"x":[1e999,'), False),
    (lambda p: p.replace(b'"step":', b'"step":-'), False),
    (lambda p: p.replace(b'"step":', b'"step":1.5,"s":'), False),
    (lambda p: p.replace(b'"step":', b'"extra":1,"step":'), False),
    (lambda p: p.replace(b'"phi"', b'"\\u0070hi"'), True),  # the same key, escaped
    (lambda p: p.replace(b",", b" , ").replace(b":", b" : "), True),
    (lambda p: p.replace(b'{"step":', b'{"step":0,"step":'), False),
])
def test_fast_field_path_agrees_with_the_general_checker(edit, answers):
    """Each edit of every message: where the general checker refuses, the fast path says "not
    sure"; where it answers, it answers the same arrays. ``answers``: whether the fast path must
    answer (True), must not (False), or either (None, shape-dependent edits)."""
    payloads = [edit(p) for p in _field_payloads()]
    got = _agree(payloads)
    if answers is not None:
        assert got is answers


def test_fast_field_path_nulls_integers_and_one_changed_message():
    base = _field_payloads(ny=2, nx=3)
    with_nulls = [p.replace(b'"phi":[[', b'"phi":[[null,').replace(b"],[", b"],[0,") for p in
                  [json.dumps({"step": k, "x": [0, 1, 2, 3], "y": [0, 1],
                               "phi": [[1, 2, 3], [4.5, 5, 6]]}, separators=(",", ":")).encode()
                   for k in range(3)]]
    assert _agree(with_nulls)  # null read as NaN, integers as floats, as the general checker does
    slow, _ = _both(with_nulls)
    assert np.isnan(slow["phi"][:, 0, 0]).all() and slow["phi"][0, 1, 0] == 0.0
    for bad in (b"true", b'"s"', b"[]", b"{}"):  # only the last message broken
        payloads = base[:-1] + [base[-1].replace(b'"phi":[[', b'"phi":[[' + bad + b",", 1)]
        slow, fast = _both(payloads)
        assert slow is None and fast is None
    moved = base[:-1] + [base[-1].replace(b'"x":[0.0', b'"x":[0.25')]
    assert _both(moved) == (None, None)
    assert _both([])[1] is None


def random_byte_edits(rng, base, alphabet, count):
    """``count`` copies of the payloads ``base``, each with one of them given one or two bytes
    drawn from ``alphabet`` at random places."""
    for _ in range(count):
        k = int(rng.integers(len(base)))
        p = bytearray(base[k])
        for _ in range(int(rng.integers(1, 3))):
            p[int(rng.integers(len(p)))] = alphabet[int(rng.integers(len(alphabet)))]
        payloads = list(base)
        payloads[k] = bytes(p)
        yield payloads


def test_fast_field_path_random_byte_edits():
    """Random one-byte edits with JSON-significant characters: never a disagreement (fixed seed;
    each of 3,000 edits is checked exactly, no statistics)."""
    rng = np.random.default_rng(2024)
    base = _field_payloads(n=2, ny=2, nx=3, seed=1)
    alphabet = b'0123456789-+.eE,[]{}":ntrueflsa \\'
    answered = 0
    for payloads in random_byte_edits(rng, base, alphabet, 3000):
        answered += _agree(payloads)
    assert answered > 100  # many edits keep a valid field (digits for digits): the path is used


# ---- zstd chunks decompressed ahead on threads: the same reads, the same errors ----------------
def _outcome(path: Path):
    """What read_log makes of a file: its arrays, or the error's text."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            log = read_log(path)
        except LogError as exc:
            return ("LogError", str(exc))
    return ("read", log.truncated, log.status,
            {t: {k: v.tobytes() for k, v in a.items()} for t, a in log.arrays.items()})


@pytest.mark.parametrize("crcs", [True, False])
def test_prefetched_chunks_read_and_fail_exactly_as_the_walk(monkeypatch, tmp_path, crcs):
    """Every chunk prefetched (threshold 0) or none (threshold ∞): the same arrays and the same
    error text, on a good log and on 150 damaged copies (bytes changed, cut; fixed seed) of a
    zstd log with CRCs and without (so damaged frames reach the decompressor and the walk)."""
    from _reencode import Profile, read_content, write_python

    import pursuit_replay.scan as scan_mod
    from recorders.synthetic import record_synthetic_mission

    src = record_synthetic_mission(tmp_path / "src.mcap", n_sites=3, n_steps=8, seed=2)
    data = bytearray(write_python(read_content(src.read_bytes()),
                                  Profile("z", chunk_size=700, crcs=crcs)))
    rng = np.random.default_rng(99)
    path = tmp_path / "p.mcap"
    kinds = set()
    for k in range(151):
        b = bytearray(data)
        if k:
            for i in rng.integers(0, len(b), size=int(rng.integers(1, 4))):
                b[i] = int(rng.integers(0, 256))
            if rng.random() < 0.2:
                b = b[: int(rng.integers(8, len(b)))]
        path.write_bytes(bytes(b))
        monkeypatch.setattr(scan_mod, "PREFETCH_MIN_BYTES", 0)
        ahead = _outcome(path)
        monkeypatch.setattr(scan_mod, "PREFETCH_MIN_BYTES", 1 << 62)
        walk = _outcome(path)
        assert ahead == walk
        kinds.add(ahead[0])
        if k == 0:
            assert ahead[0] == "read" and "/field" in ahead[3]
    assert kinds == {"read", "LogError"}


def test_prefetch_is_used_on_a_large_log_and_skips_small_ones(monkeypatch, tmp_path):
    import pursuit_replay.scan as scan_mod
    from recorders.synthetic import record_synthetic_mission

    src = record_synthetic_mission(tmp_path / "s.mcap", n_sites=3, n_steps=8, seed=2)
    buf = src.read_bytes()
    assert scan_mod._prefetch_zstd(buf, scan_mod.DEFAULT_LIMITS) == {}  # far below 8 MiB
    monkeypatch.setattr(scan_mod, "PREFETCH_MIN_BYTES", 0)
    got = scan_mod._prefetch_zstd(buf, scan_mod.DEFAULT_LIMITS)
    sc = scan_mod.scan_mcap(src)
    assert len(got) >= 2 and sc.message_count > 0
    # a cap below a chunk's declared size: nothing prefetched past it (the walk names it)
    tiny = scan_mod.ScanLimits(max_chunk_bytes=16)
    assert scan_mod._prefetch_zstd(buf, tiny) == {}
