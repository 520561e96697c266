"""Tests of recorders.mcap_writer: the fast MCAP writer is byte-identical to mcap's own.

The decisive check is an independent implementation: for the same calls, ``mcap.writer.Writer``
(mcap 1.6, the reference for the byte layout) and :class:`recorders.mcap_writer.Writer` must
write the same bytes. The call sequences cover the recorder's real pattern (with and without
``/field``), flushes every step and every k steps, chunks split by ``chunk_size``, an empty
mission, attachments and metadata (also while a chunk is open), every writer option, and
seeded random sequences with out-of-order log times. Files are also read back by mcap's
``SeekingReader``/``NonSeekingReader`` with CRC validation and checked by ``rerun mcap check``.
Finally the recorder itself is run on both writers, and the seed-0 synthetic mission must
reproduce the committed ``fixtures/golden.mcap`` (written by mcap's writer) byte for byte.
"""

from __future__ import annotations

import io
import shutil
import subprocess
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import orjson
import pytest
import zstandard
from mcap.reader import NonSeekingReader, SeekingReader
from mcap.records import Header
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, IndexType
from mcap.writer import Writer as McapWriter

from pursuit_replay import schema
from recorders import mcap_writer
from recorders import recorder as recorder_module
from recorders.mcap_writer import Writer as FastWriter

GOLDEN = Path(__file__).resolve().parent.parent / "fixtures" / "golden.mcap"
RERUN = shutil.which("rerun")
DT_NS = 500_000_000
N_SITES = 8


# -- call sequences ----------------------------------------------------------------------------
# A sequence is a function of a writer; it is run once on mcap's writer and once on ours. It may
# call ``add_messages`` only through ``_add_step`` (mcap has no such method: it gets the loop
# that the fast method is documented to equal).


def _add_step(w: Any, log_time: int, sequence: int, messages: list[tuple[int, bytes]]) -> None:
    if isinstance(w, FastWriter):
        w.add_messages(log_time, log_time, sequence, messages)
    else:
        for channel_id, data in messages:
            w.add_message(channel_id, log_time, data, log_time, sequence)


def _step_messages(
    rng: np.random.Generator, step: int, channel_ids: dict[str, int], field: bool
) -> list[tuple[int, bytes]]:
    out = []
    for topic in schema.REQUIRED_TOPICS:
        doc: dict[str, Any] = {"step": step}
        for f in schema.TOPICS[topic].fields:
            doc[f.name] = (
                rng.random(N_SITES) < 0.75 if f.kind == "boolean" else rng.normal(size=N_SITES)
            )
        out.append((channel_ids[topic], orjson.dumps(doc, option=orjson.OPT_SERIALIZE_NUMPY)))
    if field:
        doc = {"step": step, "x": np.arange(16.0), "y": np.arange(10.0),
               "phi": rng.normal(size=(10, 16))}
        out.append((channel_ids["/field"], orjson.dumps(doc, option=orjson.OPT_SERIALIZE_NUMPY)))
    return out


def recorder_pattern(
    *, n_steps: int = 176, field: bool = False, flush_every: int = 1, seed: int = 0,
    extra_attachment: bool = False,
) -> Callable[[Any], None]:
    """What MissionRecorder does: header, mission metadata, model.npz, one schema and channel
    per topic, one message per topic per step (log time = publish time, sequence = step), a
    flush every ``flush_every`` steps, mission_status metadata after a last flush, finish."""

    def run(w: Any) -> None:
        rng = np.random.default_rng(seed)
        w.start(profile="", library=recorder_module._LIBRARY)
        w.add_metadata(schema.MISSION_METADATA, {"dataset": '"bench"', "n_sites": "8",
                                                 "dt_s": "0.5", "seeds": '{"m":1}'})
        w.add_attachment(create_time=0, log_time=0, name=schema.MODEL_ATTACHMENT,
                         media_type="application/x-npz", data=rng.bytes(3000))
        if extra_attachment:
            w.add_attachment(create_time=7, log_time=9, name="gains.npz",
                             media_type="application/x-npz", data=b"")
        topics = schema.REQUIRED_TOPICS + (schema.OPTIONAL_TOPICS if field else ())
        ids = {}
        for topic in topics:
            sid = w.register_schema(name=schema.schema_name(topic), encoding="jsonschema",
                                    data=schema.schema_bytes(topic))
            ids[topic] = w.register_channel(topic=topic, message_encoding="json", schema_id=sid)
        for step in range(n_steps):
            _add_step(w, step * DT_NS, step, _step_messages(rng, step, ids, field))
            if (step + 1) % flush_every == 0:
                w.flush()
        w.flush()
        w.add_metadata(schema.STATUS_METADATA, {"error": "null", "status": '"complete"',
                                                "steps_recorded": str(n_steps)})
        w.finish()

    return run


def random_sequence(seed: int) -> Callable[[Any], None]:
    """Random interleavings: schemas and channels registered late, messages on random channels
    with out-of-order log times and extreme values, random flushes, metadata and attachments
    while a chunk is open, channel metadata, schema-less channels."""

    def run(w: Any) -> None:
        rng = np.random.default_rng(seed)
        w.start(profile="ros2" if seed % 2 else "", library=f"lib-{seed}")
        channels: list[int] = []
        n_schemas = 0
        for _ in range(int(rng.integers(50, 400))):
            op = rng.random()
            if op < 0.05 or not channels:
                if n_schemas == 0 or rng.random() < 0.5:
                    n_schemas = w.register_schema(f"s{n_schemas}", "jsonschema",
                                                  rng.bytes(int(rng.integers(0, 300))))
                meta = {"k": "v", "ünï": "cødé"} if rng.random() < 0.3 else {}
                channels.append(w.register_channel(
                    f"/t{len(channels)}", "json", int(rng.integers(0, n_schemas + 1)), meta))
            elif op < 0.80:
                t = [0, 2**64 - 1, int(rng.integers(0, 10**12))][
                    int(rng.choice(3, p=[0.05, 0.05, 0.9]))
                ]
                seq = int(rng.integers(0, 2**32))
                msgs = [(int(rng.choice(channels)), rng.bytes(int(rng.integers(0, 600))))
                        for _ in range(int(rng.integers(1, 6)))]
                if rng.random() < 0.5:
                    _add_step(w, t, seq, msgs)
                else:
                    for cid, data in msgs:
                        w.add_message(cid, t, data, int(rng.integers(0, 2**63)), seq)
            elif op < 0.88:
                w.flush()
            elif op < 0.94:
                w.add_metadata(f"m{op:.3f}",
                               {f"k{i}": "é" * i for i in range(int(rng.integers(0, 4)))})
            else:
                w.add_attachment(int(rng.integers(0, 2**40)), int(rng.integers(0, 2**40)),
                                 f"a{op:.3f}.bin", "application/octet-stream",
                                 rng.bytes(int(rng.integers(0, 2000))))
        w.finish()

    return run


def write_both(sequence: Callable[[Any], None], **options: Any) -> tuple[bytes, bytes]:
    """The bytes mcap's writer and ours produce for the same calls and options."""
    out = []
    for cls in (McapWriter, FastWriter):
        buf = io.BytesIO()
        sequence(cls(buf, **options))
        out.append(buf.getvalue())
    return out[0], out[1]


def assert_same_bytes(reference: bytes, ours: bytes) -> None:
    if reference != ours:
        first = next((i for i, (a, b) in enumerate(zip(reference, ours)) if a != b),
                     min(len(reference), len(ours)))
        pytest.fail(f"outputs differ from byte {first} (lengths: mcap {len(reference)}, "
                    f"ours {len(ours)})")


RECORDER_OPTIONS = dict(chunk_size=64 * 1024, compression=CompressionType.ZSTD,
                        index_types=IndexType.ALL, enable_data_crcs=True)


# -- byte identity -----------------------------------------------------------------------------
def test_zstd_reused_compressor_equals_one_shot_compress():
    """mcap calls zstandard.compress(data) per chunk; we reuse one ZstdCompressor (level 3)."""
    rng = np.random.default_rng(0)
    compressor = zstandard.ZstdCompressor(level=mcap_writer._ZSTD_LEVEL)
    for size in (0, 1, 31, 500, 4096, 70_000, 300_000):
        # half random, half repetitive, like JSON numbers
        data = rng.bytes(size // 2) + b'{"x":[1.25,2.5]}' * (size // 32)
        assert compressor.compress(data) == zstandard.compress(data)


@pytest.mark.parametrize(
    "field, flush_every, chunk_size",
    [
        (False, 1, 64 * 1024),  # the recorder's default
        (True, 1, 64 * 1024),   # with /field
        (False, 5, 64 * 1024),  # a flush every 5 steps
        (True, 10**9, 64 * 1024),  # never flushed: chunks closed by size only
        (True, 1, 4096),        # /field steps split over several chunks
        (False, 7, 1000),       # a chunk per ~2 messages
        (False, 1, 1),          # every message closes its chunk
    ],
)
def test_recorder_pattern_is_byte_identical(field, flush_every, chunk_size):
    options = dict(RECORDER_OPTIONS, chunk_size=chunk_size)
    ref, ours = write_both(recorder_pattern(field=field, flush_every=flush_every), **options)
    assert_same_bytes(ref, ours)


def test_empty_mission_and_empty_file_are_byte_identical():
    # schemas and channels registered, no message: mcap writes them in the summary only
    ref, ours = write_both(recorder_pattern(n_steps=0, extra_attachment=True), **RECORDER_OPTIONS)
    assert_same_bytes(ref, ours)

    def bare(w: Any) -> None:
        w.start()
        w.finish()

    for options in ({}, {"use_chunking": False}, {"index_types": IndexType.NONE,
                                                  "use_statistics": False}):
        ref, ours = write_both(bare, **options)
        assert_same_bytes(ref, ours)


@pytest.mark.parametrize(
    "options",
    [
        {},
        {"enable_data_crcs": True},
        {"compression": CompressionType.NONE},
        {"compression": CompressionType.LZ4},
        {"index_types": IndexType.NONE},
        {"index_types": IndexType.CHUNK | IndexType.METADATA},
        {"index_types": IndexType.MESSAGE | IndexType.ATTACHMENT},
        {"use_chunking": False, "enable_data_crcs": True},
        {"repeat_channels": False, "repeat_schemas": False},
        {"use_statistics": False, "use_summary_offsets": False},
        {"enable_crcs": False, "chunk_size": 2000},
    ],
    ids=repr,
)
def test_random_sequences_are_byte_identical(options):
    if options.get("compression") == CompressionType.LZ4:
        pytest.importorskip("lz4.frame")
    for seed in range(3):
        ref, ours = write_both(random_sequence(seed), **options)
        assert_same_bytes(ref, ours)


def test_outputs_file_name_raw_stream_and_offset_stream(tmp_path):
    seq = recorder_pattern(n_steps=12, field=True)
    ref, _ = write_both(seq, **RECORDER_OPTIONS)
    # a file name: the writer opens and closes the file
    seq(FastWriter(str(tmp_path / "named.mcap"), **RECORDER_OPTIONS))
    assert (tmp_path / "named.mcap").read_bytes() == ref
    # a raw stream is wrapped in a BufferedWriter (as mcap does)
    with open(tmp_path / "raw.mcap", "wb", buffering=0) as raw:
        seq(FastWriter(raw, **RECORDER_OPTIONS))
    assert (tmp_path / "raw.mcap").read_bytes() == ref
    # a stream that already holds bytes: offsets are absolute, as mcap's tell() makes them
    outs = []
    for cls in (McapWriter, FastWriter):
        buf = io.BytesIO()
        buf.write(b"preamble")
        seq(cls(buf, **RECORDER_OPTIONS))
        outs.append(buf.getvalue())
    assert_same_bytes(outs[0], outs[1])


def test_add_messages_equals_add_message_loop():
    """add_messages (ours only) against our own add_message and against mcap's, for every
    chunk_size up to a step's size: batches that overflow chunk_size in the middle, and chunks
    that reach exactly chunk_size (closed only once they exceed it)."""
    payloads = [(1 + i % 3, bytes([i]) * (1 + 5 * i)) for i in range(12)]

    def run(w: Any, batched: bool) -> None:
        w.start()
        for i in range(3):
            w.register_channel(f"/c{i}", "json", 0)
        for t in (5, 3, 9):
            if batched:
                w.add_messages(t, t + 1, t, payloads)
            else:
                for cid, data in payloads:
                    w.add_message(cid, t, data, t + 1, t)
            if t == 5:  # a channel registered into an open chunk may close it too
                w.register_channel("/late", "json", 0, {"k": "v"})
        w.finish()

    for chunk_size in [*range(1, 1000), 10**6]:
        outs = []
        for cls, batched in ((McapWriter, False), (FastWriter, False), (FastWriter, True)):
            buf = io.BytesIO()
            run(cls(buf, chunk_size=chunk_size), batched)
            outs.append(buf.getvalue())
        assert_same_bytes(outs[0], outs[1])
        assert_same_bytes(outs[0], outs[2])


# -- read back by mcap's readers and by rerun ---------------------------------------------------
def _expected_messages(field: bool, n_steps: int = 176) -> list[tuple[str, int, int, bytes]]:
    rng = np.random.default_rng(0)
    rng.bytes(3000)  # the attachment drawn first by recorder_pattern
    topics = schema.REQUIRED_TOPICS + (schema.OPTIONAL_TOPICS if field else ())
    ids = {t: i + 1 for i, t in enumerate(topics)}
    names = {i: t for t, i in ids.items()}
    return [
        (names[cid], step * DT_NS, step, data)
        for step in range(n_steps)
        for cid, data in _step_messages(rng, step, ids, field)
    ]


@pytest.mark.parametrize("field", [False, True])
def test_mcap_readers_read_every_message_with_crcs(field):
    buf = io.BytesIO()
    recorder_pattern(field=field)(FastWriter(buf, **dict(RECORDER_OPTIONS, chunk_size=4096)))
    data = buf.getvalue()
    expected = _expected_messages(field)

    seeking = SeekingReader(io.BytesIO(data), validate_crcs=True)
    got = [(c.topic, m.log_time, m.sequence, m.data) for _, c, m in seeking.iter_messages()]
    assert got == expected
    summary = seeking.get_summary()
    assert summary is not None and summary.statistics is not None
    assert summary.statistics.message_count == len(expected)
    assert summary.statistics.message_start_time == 0
    assert summary.statistics.message_end_time == 175 * DT_NS
    assert sum(summary.statistics.channel_message_counts.values()) == len(expected)
    assert len(summary.chunk_indexes) == summary.statistics.chunk_count >= 176
    assert [a.name for a in summary.attachment_indexes] == [schema.MODEL_ATTACHMENT]
    assert [m.name for m in summary.metadata_indexes] == [schema.MISSION_METADATA,
                                                          schema.STATUS_METADATA]
    assert [a.name for a in seeking.iter_attachments()] == [schema.MODEL_ATTACHMENT]
    assert [m.name for m in seeking.iter_metadata()] == [schema.MISSION_METADATA,
                                                         schema.STATUS_METADATA]

    non_seeking = NonSeekingReader(io.BytesIO(data), validate_crcs=True)
    got = [(c.topic, m.log_time, m.sequence, m.data)
           for _, c, m in non_seeking.iter_messages(log_time_order=False)]
    assert got == expected

    # every record, the data-section CRC (DataEnd) and the summary CRC (footer) validated
    records = list(StreamReader(io.BytesIO(data), validate_crcs=True).records)
    assert isinstance(records[0], Header)


def test_a_flipped_byte_is_caught_by_mcaps_crc_check():
    """The CRCs we write are checked: one flipped message byte inside an uncompressed chunk."""
    buf = io.BytesIO()
    recorder_pattern(n_steps=3)(FastWriter(buf, **dict(RECORDER_OPTIONS,
                                                       compression=CompressionType.NONE)))
    data = bytearray(buf.getvalue())
    at = data.index(b'{"step":1')
    data[at + 3] ^= 0x01
    with pytest.raises(Exception, match="(?i)crc"):
        list(SeekingReader(io.BytesIO(bytes(data)), validate_crcs=True).iter_messages())


@pytest.mark.skipif(RERUN is None, reason="the rerun CLI (rerun-sdk) is not installed")
@pytest.mark.parametrize("field", [False, True])
def test_rerun_mcap_check_passes(tmp_path, field):
    path = tmp_path / "mission.mcap"
    recorder_pattern(field=field)(FastWriter(str(path), **RECORDER_OPTIONS))
    done = subprocess.run([RERUN, "mcap", "check", str(path)], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "/controller/command" in done.stdout


# -- the recorder on both writers ---------------------------------------------------------------
class _McapWriterWithBatch(McapWriter):
    """mcap's writer with the loop that FastWriter.add_messages is documented to equal (and
    mcap's own zstd level, 3: the recorder's ``zstd_level`` is set to it for the comparison)."""

    def __init__(self, *args, zstd_level=3, **kwargs):
        assert zstd_level == 3
        super().__init__(*args, **kwargs)

    def add_messages(self, log_time, publish_time, sequence, messages):
        for channel_id, data in messages:
            self.add_message(channel_id, log_time, data, publish_time, sequence)


class _McapRecorder(recorder_module.MissionRecorder):
    _writer_class = _McapWriterWithBatch


def _record_both(tmp_path: Path, make: Callable[[Path, type], None]) -> tuple[bytes, bytes]:
    """``make(path, recorder_class)`` run with the recorder on mcap's writer and on ours (both
    at mcap's zstd level, 3)."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(recorder_module, "ZSTD_LEVEL", 3)
        make(tmp_path / "mcap.mcap", _McapRecorder)
        make(tmp_path / "fast.mcap", recorder_module.MissionRecorder)
    return (tmp_path / "mcap.mcap").read_bytes(), (tmp_path / "fast.mcap").read_bytes()


def _config() -> dict[str, Any]:
    return {"dataset": "test", "instance": 3, "controller": "loners", "channel": "IL",
            "n_sites": N_SITES, "n_steps": 40, "dt_s": 0.25, "r_phi": 0.01,
            "r_phi_scaled": 0.02, "identification_rms": 1.5, "alpha": [0.9] * N_SITES}


def _messages(rng: np.random.Generator, views: bool) -> dict[str, dict[str, Any]]:
    """A step's messages; with ``views`` every per-site array is a strided column view (what
    ``positions[:, 0]`` gives), which orjson hands to the recorder's fallback encoder."""
    out: dict[str, dict[str, Any]] = {}
    for topic in reversed(schema.REQUIRED_TOPICS):  # caller's order is not file order
        fields = {}
        for f in reversed(schema.TOPICS[topic].fields):
            value = (rng.random(N_SITES) < 0.5 if f.kind == "boolean"
                     else rng.normal(size=N_SITES) * 10.0 ** rng.integers(-300, 300, N_SITES))
            if f.kind == "number":
                value[rng.integers(N_SITES)] = rng.choice([np.nan, np.inf, -0.0, 5e-324])
            fields[f.name] = np.stack([value, value], axis=1)[:, 0] if views else value
        out[topic] = fields
    return out


@pytest.mark.parametrize("flush_every, chunk_size", [(1, 64 * 1024), (4, 2000), (10**6, 64)])
def test_recorder_writes_the_same_bytes_on_both_writers(tmp_path, flush_every, chunk_size):
    def make(path: Path, recorder_class: type) -> None:
        rng = np.random.default_rng(11)
        with recorder_class(
            path, _config(), attachments={"model.npz": {"A": np.eye(3)}}, field_topic=True,
            flush_every=flush_every, chunk_size=chunk_size,
        ) as rec:
            for t in range(40):
                msgs = _messages(rng, views=False)
                if t % 4 == 0:
                    msgs["/field"] = {"x": np.arange(16.0), "y": np.linspace(0, 1, 10),
                                      "phi": rng.normal(size=(10, 16))}
                rec.write_step(t, msgs)

    ref, ours = _record_both(tmp_path, make)
    assert_same_bytes(ref, ours)


def test_recorder_failed_and_empty_missions_on_both_writers(tmp_path):
    def failed(path: Path, recorder_class: type) -> None:
        rng = np.random.default_rng(2)
        with pytest.raises(RuntimeError):
            with recorder_class(path, _config()) as rec:
                for t in range(5):
                    rec.write_step(t, _messages(rng, views=False))
                raise RuntimeError("controller diverged at step 5")

    def empty(path: Path, recorder_class: type) -> None:
        with recorder_class(path, _config()):
            pass

    for make in (failed, empty):
        ref, ours = _record_both(tmp_path, make)
        assert_same_bytes(ref, ours)


def test_recorder_column_views_write_the_same_bytes_as_contiguous_arrays(tmp_path):
    """The fast path hands non-contiguous float64/bool arrays to orjson, which falls back to
    the recorder's ``tolist()`` encoder: the bytes must equal those of contiguous copies
    (shortest round-trip floats, NaN/inf as null, -0.0 and subnormals alike)."""
    paths = []
    for views in (False, True):
        rng = np.random.default_rng(5)
        path = tmp_path / f"views{views}.mcap"
        with recorder_module.MissionRecorder(path, _config()) as rec:
            for t in range(30):
                rec.write_step(t, _messages(rng, views=views))
        paths.append(path)
    assert_same_bytes(paths[0].read_bytes(), paths[1].read_bytes())


def test_synthetic_mission_reproduces_the_golden_fixture(tmp_path, monkeypatch):
    """fixtures/golden.mcap was recorded through mcap's own writer; the recorder on the fast
    writer must reproduce it exactly (same mcap version named in the header). The fixture is a
    schema-version-1 log (no start time), so the recording is made as version 1."""
    from pursuit_replay import schema
    from recorders.synthetic import record_synthetic_mission

    monkeypatch.setattr(schema, "SCHEMA_VERSION", "1")
    monkeypatch.setattr(recorder_module, "ZSTD_LEVEL", 3)  # mcap's level, the fixture's

    golden = GOLDEN.read_bytes()
    header = next(iter(StreamReader(io.BytesIO(golden)).records))
    assert isinstance(header, Header)
    if header.library != recorder_module._LIBRARY:
        pytest.skip(f"golden.mcap was written by {header.library!r}, this is "
                    f"{recorder_module._LIBRARY!r}")
    fresh = record_synthetic_mission(tmp_path / "golden.mcap", n_sites=8, n_steps=50, seed=0)
    assert_same_bytes(golden, fresh.read_bytes())


# -- the trimmed validation still rejects what the contract rejects ------------------------------
def _one_step(rng: np.random.Generator) -> dict[str, dict[str, Any]]:
    return _messages(rng, views=False)


def test_recorder_field_set_shape_and_kind_checks_on_the_fast_path(tmp_path):
    from collections import defaultdict

    from pursuit_replay.errors import LogError

    rng = np.random.default_rng(8)
    with recorder_module.MissionRecorder(tmp_path / "v.mcap", _config()) as rec:
        rec.write_step(0, _one_step(rng))
        bad_cases = []
        msgs = _one_step(rng)  # same number of fields, one renamed
        msgs["/vehicles/state"]["q_tlide"] = msgs["/vehicles/state"].pop("q_tilde")
        bad_cases.append((msgs, "missing field\\(s\\) q_tilde; unknown field\\(s\\) q_tlide"))
        msgs = _one_step(rng)  # a defaultdict must not invent the missing field
        state = defaultdict(lambda: np.zeros(N_SITES), msgs["/vehicles/state"])
        del state["x"]
        state["z"] = np.zeros(N_SITES)
        msgs["/vehicles/state"] = state
        bad_cases.append((msgs, "missing field\\(s\\) x"))
        msgs = _one_step(rng)
        msgs["/controller/command"]["u_applied"] = np.zeros(N_SITES + 1)
        bad_cases.append((msgs, "must have shape \\(8,\\)"))
        msgs = _one_step(rng)
        msgs["/network/sensor"]["delivered"] = np.ones(N_SITES)  # float, not boolean
        bad_cases.append((msgs, "must be boolean"))
        msgs = _one_step(rng)
        msgs["/frontal_points/truth"]["x"] = np.zeros((N_SITES, 1))
        bad_cases.append((msgs, "must have shape"))
        for msgs, match in bad_cases:
            with pytest.raises(LogError, match=match):
                rec.write_step(1, msgs)
        assert "x" not in state  # the defaultdict was not given the missing key
        rec.write_step(1, _one_step(rng))
    messages = list(SeekingReader(open(tmp_path / "v.mcap", "rb")).iter_messages())
    assert [m.sequence for _, _, m in messages] == [0] * 8 + [1] * 8  # nothing of a bad step


@pytest.mark.parametrize(
    "first, later, accepted",
    [
        (np.arange(16.0), np.arange(16.0), True),
        (np.arange(16.0), np.arange(16.0).astype(np.float32), True),  # equal values
        (np.arange(16.0), np.arange(16), True),                       # equal values
        (np.zeros(16), -np.zeros(16), True),                           # -0.0 == 0.0
        (np.arange(16.0), np.arange(16.0) + 1e-12, False),
        (np.arange(16.0), np.arange(17.0), False),
        (np.r_[np.nan, np.arange(15.0)], np.r_[np.nan, np.arange(15.0)], False),  # NaN != NaN
        (np.arange(1.0, 17.0), np.arange(1.0, 17.0).view(np.int64), False),  # same bytes only
    ],
)
def test_recorder_grid_check_is_array_equal(tmp_path, first, later, accepted):
    """The /field grid must be the first snapshot's by numpy.array_equal; the byte comparison
    that usually decides it must agree with that rule."""
    from pursuit_replay.errors import LogError

    rng = np.random.default_rng(0)
    y = np.linspace(0.0, 1.0, 10)
    with recorder_module.MissionRecorder(tmp_path / "g.mcap", _config(), field_topic=True) as rec:
        rec.write_step(0, {"/field": {"x": first, "y": y, "phi": rng.normal(size=(10, 16))}})
        later_msg = {"/field": {"x": later, "y": y.copy(),
                                "phi": rng.normal(size=(10, later.shape[0]))}}
        if accepted:
            rec.write_step(1, later_msg)
        else:
            with pytest.raises(LogError, match="grid differs"):
                rec.write_step(1, later_msg)
