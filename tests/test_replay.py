"""Tests of pursuit_replay.replay (through the one scan core). Every test reads fixtures/golden.mcap.

Expected values come from elsewhere than the reader under test: the arrays the synthetic mission
fed the recorder, mcap's own summary-driven reader (chunk indexes, metadata indexes) with the
standard-library json module, and hand-written Datasets following the contract.
"""

from __future__ import annotations

import io
import json
import warnings
from pathlib import Path

import numpy as np
import pytest
import xarray as xr
import xarray.testing as xrt
from mcap.reader import make_reader
from mcap.records import (
    Attachment,
    Channel,
    Chunk,
    DataEnd,
    Header,
    Message,
    Metadata,
    Schema,
)
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import Writer

from pursuit_replay import schema
from pursuit_replay.errors import LogError
from pursuit_replay.replay import TruncatedLogWarning, channel_statistics, open_log
from recorders.synthetic import simulate_synthetic_mission

FIXTURES = Path(__file__).resolve().parent.parent / "fixtures"
GOLDEN = FIXTURES / "golden.mcap"
UNITS = {"L": "km", "Φ": "degC", "Φ/L": "degC/km", "1": "1"}


@pytest.fixture(scope="module")
def golden_bytes() -> bytes:
    return GOLDEN.read_bytes()


@pytest.fixture(scope="module")
def golden_layout(golden_bytes):
    """From mcap's summary of the full file: each chunk's (end offset, {topic: messages}) and
    the end offsets of the two metadata records."""
    f = io.BytesIO(golden_bytes)
    reader = make_reader(f, validate_crcs=True)
    summary = reader.get_summary()
    topic_of = {cid: ch.topic for cid, ch in summary.channels.items()}
    chunks = []
    for index in summary.chunk_indexes:
        f.seek(index.chunk_start_offset)
        chunk = next(StreamReader(f, skip_magic=True, emit_chunks=True).records)
        assert isinstance(chunk, Chunk)
        counts: dict[str, int] = {}
        for rec in breakup_chunk(chunk, validate_crc=True):
            if isinstance(rec, Message):
                counts[topic_of[rec.channel_id]] = counts.get(topic_of[rec.channel_id], 0) + 1
        chunks.append((index.chunk_start_offset, index.chunk_length, counts))
    meta_end = {m.name: m.offset + m.length for m in summary.metadata_indexes}
    return {"chunks": chunks, "meta_end": meta_end, "summary_start": None, "summary": summary}


def expected_dataset(topic: str, steps: np.ndarray, dt_s: float, fields: dict) -> xr.Dataset:
    """The contract written out by hand (see pursuit_replay.schema and MissionLog)."""
    spec = schema.TOPICS[topic]
    t_ns = np.array([int(round(s * dt_s * 1e9)) for s in steps], dtype=np.int64)
    coords = {
        "time": ("time", t_ns / 1e9, {"units": "s", "long_name": "mission time (log time / 1e9)"}),
        "step": ("time", np.asarray(steps, dtype=np.int64), {"long_name": "mission step"}),
    }
    if topic == "/field":
        coords["y"] = ("y", fields["y"], {"units": "km", "description": "grid y coordinates"})
        coords["x"] = ("x", fields["x"], {"units": "km", "description": "grid x coordinates"})
        data_vars = {
            "phi": (("time", "y", "x"), fields["phi"],
                    {"units": "degC", "description": "φ_o on the grid, rows along y"})
        }
    else:
        n = next(iter(fields.values())).shape[1]
        coords["site"] = ("site", np.arange(n), {"long_name": "site / vehicle j"})
        data_vars = {
            f.name: (("time", "site"), fields[f.name],
                     {"units": UNITS[f.units], "description": f.description})
            for f in spec.fields
        }
    return xr.Dataset(data_vars, coords=coords,
                      attrs={"topic": topic, "description": spec.description})


def rewrite(data: bytes, *, metadata=None, schema_record=None, channel=None, attachment=None,
            extra_topic: str | None = None) -> bytes:
    """Copy an MCAP file record by record through mcap's Writer, transforming some records."""
    out = io.BytesIO()
    w: Writer | None = None
    sids: dict[int, int] = {}
    cids: dict[int, int] = {}
    for rec in StreamReader(io.BytesIO(data)).records:
        if isinstance(rec, DataEnd):
            break  # the summary section repeats schemas and channels: the Writer makes its own
        if isinstance(rec, Header):
            w = Writer(out)
            w.start(rec.profile, rec.library)
        elif isinstance(rec, Metadata):
            w.add_metadata(rec.name, metadata(rec.name, dict(rec.metadata)) if metadata
                           else rec.metadata)
        elif isinstance(rec, Attachment):
            body = attachment(rec.data) if attachment else rec.data
            w.add_attachment(rec.create_time, rec.log_time, rec.name, rec.media_type, body)
        elif isinstance(rec, Schema):
            name, enc, body = schema_record(rec) if schema_record else (rec.name, rec.encoding,
                                                                          rec.data)
            sids[rec.id] = w.register_schema(name, enc, body)
        elif isinstance(rec, Channel):
            topic, enc = channel(rec) if channel else (rec.topic, rec.message_encoding)
            cids[rec.id] = w.register_channel(topic, enc, sids[rec.schema_id])
        elif isinstance(rec, Message):
            if extra_topic and extra_topic not in cids:
                cids[extra_topic] = w.register_channel(extra_topic, "json", 0)
                w.add_message(cids[extra_topic], 0, b"{}", 0)
            w.add_message(cids[rec.channel_id], rec.log_time, rec.data, rec.publish_time)
    w.finish()
    return out.getvalue()


# ------------------------------------------------------------------------------------------------


def test_golden_matches_the_synthetic_mission():
    """The golden log against the arrays the seed-0 synthetic mission fed the recorder."""
    mission = simulate_synthetic_mission(n_sites=8, n_steps=50, seed=0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        log = open_log(GOLDEN)
    assert (log.status, log.error, log.truncated, log.steps_recorded) == ("complete", None,
                                                                          False, 50)
    assert log.topics == tuple(schema.TOPICS)
    assert log.message_counts == {**{t: 50 for t in schema.REQUIRED_TOPICS}, "/field": 10}
    assert log.time_range_ns == (0, 49 * 500_000_000)
    dt = mission.config["dt_s"]
    for topic in schema.REQUIRED_TOPICS:
        xrt.assert_identical(log[topic],
                             expected_dataset(topic, np.arange(50), dt, mission.topics[topic]))
    xrt.assert_identical(log["/field"], expected_dataset("/field", mission.field_steps, dt,
                                                         mission.topics["/field"]))
    assert np.isnan(log["/field"]["phi"].values).sum() == 2 * 10  # the land cells, as NaN
    # the fixture is a schema-version-1 log (kept readable); the producer now writes version 2
    assert log.config["schema_version"] == "1"
    assert ({k: log.config[k] for k in mission.config if k != "schema_version"}
            == {k: v for k, v in mission.config.items() if k != "schema_version"})
    for key, arr in mission.model.items():
        np.testing.assert_array_equal(log.model[key], arr)


def test_golden_agrees_with_mcaps_own_reader():
    """mcap's summary-driven SeekingReader + stdlib json give the same numbers as open_log."""
    log = open_log(GOLDEN)
    by_topic: dict[str, list[dict]] = {}
    with open(GOLDEN, "rb") as f:
        for _, channel, message in make_reader(f, validate_crcs=True).iter_messages():
            by_topic.setdefault(channel.topic, []).append(json.loads(message.data))
    assert {t: len(v) for t, v in by_topic.items()} == log.message_counts
    for topic, messages in by_topic.items():
        ds = log[topic]
        np.testing.assert_array_equal(ds["step"].values, [m["step"] for m in messages])
        for f in schema.TOPICS[topic].fields:
            if topic == "/field" and f.name in ("x", "y"):
                np.testing.assert_array_equal(ds[f.name].values, messages[0][f.name])
                continue
            want = np.array([m[f.name] for m in messages],
                            dtype=bool if f.kind == "boolean" else float)
            np.testing.assert_array_equal(ds[f.name].values, want)


def test_cut_at_ten_offsets_recovers_every_complete_message(golden_bytes, golden_layout, tmp_path):
    """Cut the golden log at 11 offsets; the messages expected are exactly those of the chunks
    (per mcap's chunk index of the full file) that end at or before the cut."""
    chunks = golden_layout["chunks"]
    meta_end = golden_layout["meta_end"]
    size = len(golden_bytes)
    start0, len0, _ = chunks[0]
    s10, l10, _ = chunks[10]
    s25, l25, _ = chunks[25]
    s37, l37, _ = chunks[37]
    s_last, l_last, _ = chunks[-1]
    cuts = [
        start0 + 20,  # inside the first chunk: channels not even registered yet
        start0 + len0,  # exactly at the end of chunk 0
        start0 + len0 + 1,  # one byte into chunk 1
        s10 + 9,  # just the record header of chunk 10
        s10 + l10 // 2,
        s25 + l25 // 3,
        s25 + l25 - 1,  # one byte short of a whole chunk
        s37 + 2 * l37 // 3,
        s_last + l_last + 5,  # inside the mission_status metadata record
        meta_end["mission_status"] + 40,  # inside the summary section
        size - 1,  # inside the closing magic
    ]
    full = open_log(GOLDEN)
    for cut in cuts:
        expected: dict[str, int] = {t: 0 for t in schema.TOPICS}
        for start, length, counts in chunks:
            if start + length <= cut:
                for topic, n in counts.items():
                    expected[topic] += n
        path = tmp_path / f"cut{cut}.mcap"
        path.write_bytes(golden_bytes[:cut])
        with pytest.warns(TruncatedLogWarning, match=f"cut{cut}.mcap"):
            log = open_log(path)
        assert log.truncated
        got = {t: log.message_counts.get(t, 0) for t in schema.TOPICS}
        assert got == expected, f"cut at byte {cut}"
        assert log.status == ("complete" if cut >= meta_end["mission_status"] else "incomplete")
        for topic in log.topics:
            k = expected[topic]
            if k:
                xrt.assert_identical(log[topic], full[topic].isel(time=slice(0, k)))
            else:
                assert log[topic].sizes["time"] == 0


def test_cut_before_the_mission_metadata_is_an_error(golden_bytes, golden_layout, tmp_path):
    path = tmp_path / "early.mcap"
    path.write_bytes(golden_bytes[: golden_layout["meta_end"]["mission"] - 3])
    with pytest.warns(TruncatedLogWarning):
        with pytest.raises(LogError, match=r"early.mcap: no 'mission' metadata .*cut before it"):
            open_log(path)


def test_truncated_fixture(golden_bytes):
    with pytest.warns(TruncatedLogWarning, match="truncated.mcap"):
        log = open_log(FIXTURES / "truncated.mcap")
    golden = open_log(GOLDEN)
    assert log.truncated and log.status == "incomplete" and log.steps_recorded is None
    assert 0 < sum(log.message_counts.values()) < sum(golden.message_counts.values())
    assert log.config == golden.config
    k = log.message_counts["/vehicles/state"]
    xrt.assert_identical(log["/vehicles/state"], golden["/vehicles/state"].isel(time=slice(0, k)))
    cut = (FIXTURES / "truncated.mcap").read_bytes()
    assert golden_bytes.startswith(cut) and len(cut) < len(golden_bytes)  # a prefix of golden


def test_corrupt_fixture_fails_its_crc(golden_bytes, golden_layout):
    corrupt = (FIXTURES / "corrupt.mcap").read_bytes()
    diff = [i for i, (a, b) in enumerate(zip(golden_bytes, corrupt)) if a != b]
    assert len(corrupt) == len(golden_bytes) and len(diff) == 1  # golden with one byte changed
    assert bin(golden_bytes[diff[0]] ^ corrupt[diff[0]]).count("1") == 1  # ... by one bit
    assert any(start < diff[0] < start + length for start, length, _ in golden_layout["chunks"])
    with pytest.raises(LogError, match=r"corrupt.mcap: corrupt MCAP: the chunk at byte \d+ fails its CRC check"):
        open_log(FIXTURES / "corrupt.mcap")


def test_corruptions_of_golden_raise(golden_bytes, golden_layout, tmp_path):
    start, length, _ = golden_layout["chunks"][30]
    cases = {}
    b = bytearray(golden_bytes)  # compressed bytes smashed: zstd refuses the frame
    for i in range(start + length // 2, start + length // 2 + 4):
        b[i] ^= 0xFF
    cases["zstd"] = bytes(b)
    # a metadata value changed in place: only the data-section CRC (DataEnd) can tell
    i = golden_bytes.index(b'"synthetic"')
    cases["metadata"] = golden_bytes[:i] + b'"synthetiX"' + golden_bytes[i + 11:]
    b = bytearray(golden_bytes)  # a byte of the summary section: the footer's summary CRC
    b[golden_layout["meta_end"]["mission_status"] + 100] ^= 0x01
    cases["summary"] = bytes(b)
    for name, data in cases.items():
        path = tmp_path / f"{name}.mcap"
        path.write_bytes(data)
        with pytest.raises(LogError, match=rf"{name}.mcap: corrupt MCAP"):
            open_log(path)


def test_wrong_version_fixture_and_each_version_mark(golden_bytes, tmp_path):
    with pytest.raises(LogError, match=r"wrong_version.mcap: .*schema version '999'"):
        open_log(FIXTURES / "wrong_version.mcap")

    def meta(name, md):
        if name == "mission":
            md["schema_version"] = json.dumps("999")
        return md

    def name_only(rec):
        return rec.name.replace("@1", "@999"), rec.encoding, rec.data

    def json_only(rec):
        doc = json.loads(rec.data)
        doc["x-schema-version"] = "999"
        return rec.name, rec.encoding, json.dumps(doc).encode()

    for label, kwargs, where in [
        ("meta", {"metadata": meta}, "the mission metadata"),
        ("name", {"schema_record": name_only}, "schema pursuit_replay"),
        ("json", {"schema_record": json_only}, "JSON Schema pursuit_replay"),
    ]:
        path = tmp_path / f"{label}.mcap"
        path.write_bytes(rewrite(golden_bytes, **kwargs))
        with pytest.raises(LogError, match=rf"{label}.mcap: {where}.* version '999'"):
            open_log(path)


def test_not_mcap_missing_and_empty_files(tmp_path):
    assert open_log(GOLDEN).status == "complete"
    with pytest.raises(LogError, match=r"not_mcap.mcap: not an MCAP file"):
        open_log(FIXTURES / "not_mcap.mcap")
    (tmp_path / "empty.mcap").write_bytes(b"")
    with pytest.raises(LogError, match=r"empty.mcap: not an MCAP file \(an empty file\)"):
        open_log(tmp_path / "empty.mcap")
    with pytest.raises(LogError, match=r"nowhere.mcap: cannot read the log"):
        open_log(tmp_path / "nowhere.mcap")
    with pytest.raises(LogError, match="cannot read the log"):
        open_log(tmp_path)  # a directory


def test_pickled_attachment_is_refused(golden_bytes, tmp_path):
    """Nothing in a log is executed: an object array (pickle) in model.npz is an error."""
    def pickled(_data):
        buf = io.BytesIO()
        np.savez(buf, A=np.array([{"x": 1}], dtype=object), allow_pickle=True)
        return buf.getvalue()

    path = tmp_path / "pickle.mcap"
    path.write_bytes(rewrite(golden_bytes, attachment=pickled))
    with pytest.raises(LogError, match=r"pickle.mcap: attachment model.npz: array 'A.npy' holds "
                                       r"Python objects; only plain arrays are read"):
        open_log(path)


def test_attachment_array_sizes_are_checked_against_the_data(golden_bytes, tmp_path):
    """An .npy header declaring 10**10 float64 over a few stored bytes is refused unallocated."""
    import zipfile

    def lying(_data):
        buf = io.BytesIO()
        header = io.BytesIO()
        np.lib.format.write_array_header_1_0(
            header, {"descr": "<f8", "fortran_order": False, "shape": (10**10,)})
        with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
            zf.writestr("A.npy", header.getvalue() + bytes(64))  # the header writes the magic
        return buf.getvalue()

    path = tmp_path / "lying.mcap"
    path.write_bytes(rewrite(golden_bytes, attachment=lying))
    with pytest.raises(LogError, match=r"lying.mcap: attachment model.npz: array 'A.npy' declares "
                                       r"shape \(10000000000,\) \(80000000000 bytes\) but stores"):
        open_log(path)


def test_encodings_and_unknown_topics(golden_bytes, tmp_path):
    path = tmp_path / "cbor.mcap"
    path.write_bytes(rewrite(golden_bytes, channel=lambda c: (c.topic, "cbor")))
    with pytest.raises(LogError, match=r"cbor.mcap: topic /frontal_points/truth has message "
                                       r"encoding 'cbor'"):
        open_log(path)
    path = tmp_path / "extra.mcap"
    path.write_bytes(rewrite(golden_bytes, extra_topic="/someone/else"))
    with pytest.warns(UserWarning, match="ignoring topic.*/someone/else"):
        log = open_log(path)
    assert log.topics == tuple(schema.TOPICS)
    assert not log.truncated


def test_mission_log_mapping_interface():
    log = open_log(GOLDEN)
    assert "/field" in log and "/nope" not in log
    assert list(log) == list(schema.TOPICS)
    assert set(log.datasets()) == set(schema.TOPICS)
    with pytest.raises(KeyError, match="'/nope' is not in log"):
        log["/nope"]
    ds = log["/vehicles/state"]
    ds["x"].values[:] = -1.0  # a caller scribbling on the values ...
    ds2 = log["/vehicles/state"]
    assert ds2 is not ds
    assert log.n_sites == 8
    assert ds2["x"].attrs["units"] == "km" and log["/frontal_points/reference"]["G"].attrs[
        "units"] == "degC/km"


def test_channel_statistics_of_golden():
    mission = simulate_synthetic_mission(n_sites=8, n_steps=50, seed=0)
    stats = channel_statistics(open_log(GOLDEN))
    for short, topic, prob in (("sensor", "/network/sensor", "beta"),
                               ("command", "/network/command", "alpha")):
        d = mission.topics[topic]["delivered"]
        np.testing.assert_array_equal(stats[f"{short}_delivered"].values, d.sum(axis=0))
        np.testing.assert_allclose(stats[f"{short}_delivered_fraction"].values, d.mean(axis=0))
        p = d.mean(axis=0)
        np.testing.assert_allclose(stats[f"{short}_delivered_fraction_stderr"].values,
                                   np.sqrt(p * (1 - p) / 50))
        np.testing.assert_array_equal(stats[prob].values, mission.config[prob])
        assert int(stats[f"{short}_steps"]) == 50
    # The synthetic channel draws sensor packets with the configured β_j: β̂_j − β_j has
    # standard error √(β_j(1−β_j)/50) ≤ 0.071, so all 8 sites lie within 4 of them with
    # probability (1 − 6.3e-5)^8 > 0.999 (normal approximation); a channel drawn with another
    # probability vector (α instead of β, or a constant) would very likely fall outside.
    beta = np.asarray(mission.config["beta"])
    assert np.all(np.abs(stats["sensor_delivered_fraction"].values - beta)
                  <= 4 * np.sqrt(beta * (1 - beta) / 50))


def test_a_cut_anywhere_is_truncation_never_corruption(golden_bytes, tmp_path):
    # A cut inside the header, the metadata or the attachment (before any message) used to be
    # reported as corruption, because mcap refuses a record longer than the file before reading
    # it. A cut is a cut wherever it falls: the only error allowed is the one for a file cut
    # before its configuration is complete (nothing to analyze then).
    cut_file = tmp_path / "cut.mcap"
    offsets = list(range(9, 6000, 13)) + list(range(6000, len(golden_bytes) - 1, 997))
    for cut in offsets:
        cut_file.write_bytes(golden_bytes[:cut])
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", TruncatedLogWarning)
            try:
                log = open_log(cut_file)
            except LogError as exc:
                assert "cut before it" in str(exc), (cut, str(exc))
            else:
                assert log.truncated, cut
