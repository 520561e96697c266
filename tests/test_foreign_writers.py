"""A log written by any producer that follows the schema reads the same (DESIGN.md, the log
contract): the golden log and a freshly recorded one, re-encoded by mcap's Python ``Writer`` in
many profiles and by the TypeScript ``@mcap/core`` ``McapWriter``, must give ``open_log``,
``analyze``, ``info`` and the Rerun export identical results to the original.

The re-encoder (``tests/_reencode.py``) reads records with mcap's own ``StreamReader``, never with
the reader under test. Expected values are the original file read by the same public functions;
the original itself is held against independent implementations in ``test_replay.py`` and
``test_analysis.py``.
"""

from __future__ import annotations

import functools
import json
import warnings
from pathlib import Path

import numpy as np
import pytest
import xarray.testing as xrt
from _reencode import (
    FOREIGN_TOPIC,
    Profile,
    npm_mcap_core,
    read_content,
    write_python,
    write_typescript,
)

from pursuit_replay import schema
from pursuit_replay.analysis import analyze_logs, read_log_arrays
from pursuit_replay.cli import main
from pursuit_replay.replay import ForeignTopicWarning, open_log
from pursuit_replay.rerun_export import export_rrd
from recorders.synthetic import record_synthetic_mission

FIXTURES = Path(__file__).resolve().parent.parent / "fixtures"
GOLDEN = FIXTURES / "golden.mcap"

PYTHON_PROFILES = [
    Profile("zstd-1MiB"),
    Profile("lz4-4KiB", compression="lz4", chunk_size=4096),
    Profile("none-1KiB", compression="none", chunk_size=1024),
    Profile("zstd-64B", chunk_size=64),
    Profile("unchunked", chunked=False),
    Profile("unchunked-bare", chunked=False, summary=False, indexes=False, crcs=False),
    Profile("no-summary", summary=False),
    Profile("no-indexes", indexes=False, chunk_size=2048),
    Profile("no-crcs", crcs=False, compression="lz4"),
    Profile("lazy-1KiB", lazy=True, chunk_size=1024),
    Profile("lazy-flush", lazy=True),
    Profile("lazy-flush-foreign-64B", lazy=True, foreign=True, chunk_size=64),
    Profile("reversed-ids", reverse_ids=True, chunk_size=3000),
    Profile("shuffled", order="shuffled", compression="lz4", chunk_size=2048, seed=7),
    Profile("backwards-unchunked", order="backwards", chunked=False),
    Profile("backwards-zstd", order="backwards", chunk_size=5000),
    Profile("metadata-before", metadata="before"),
    Profile("metadata-after", metadata="after", chunk_size=1024),
    Profile("foreign", foreign=True),
    Profile("kitchen-sink", foreign=True, foreign_binary=True, lazy=True, order="shuffled",
            reverse_ids=True, metadata="after", chunk_size=700, compression="none",
            summary=False, seed=3),
]
TS_PROFILES = [
    Profile("ts-chunked-lazy-foreign", lazy=True, foreign=True, chunk_size=1024),
    Profile("ts-unchunked-backwards", chunked=False, order="backwards", foreign_binary=True),
    Profile("ts-reversed-metadata-after", reverse_ids=True, metadata="after", order="shuffled"),
]


@pytest.fixture(scope="module")
def sources(tmp_path_factory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("sources")
    fresh = record_synthetic_mission(d / "fresh.mcap", n_sites=5, n_steps=30, seed=3)
    return {"golden": GOLDEN, "fresh": fresh}


@functools.lru_cache(maxsize=None)
def original_analysis(path: Path, reader: str):
    """The original's analysis, computed once per file and reader."""
    return analyze_logs([path], reader=reader)


def info_json(path: Path, capsys) -> tuple[dict, str]:
    capsys.readouterr()
    assert main(["info", "--json", str(path)]) == 0
    out, err = capsys.readouterr()
    summary = json.loads(out)
    summary.pop("path")
    return summary, err


def assert_same_log(path: Path, original: Path, capsys, *, foreign: tuple[str, ...] = ()) -> None:
    """open_log, analyze (both readers), info and the exporter's arrays: identical."""
    want, got = open_log(original), None
    if foreign:
        with pytest.warns(ForeignTopicWarning) as caught:
            got = open_log(path)
        msgs = [str(w.message) for w in caught if issubclass(w.category, ForeignTopicWarning)]
        assert len(msgs) == 1 and all(t in msgs[0] for t in foreign), msgs
    else:
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # no warning at all for a clean re-encoding
            got = open_log(path)
    assert got.config == want.config
    assert (got.status, got.error, got.steps_recorded, got.truncated) == (
        want.status, want.error, want.steps_recorded, False)
    assert got.topics == want.topics and got.message_counts == want.message_counts
    assert got.time_range_ns == want.time_range_ns
    assert got.model.keys() == want.model.keys()
    for k in want.model:
        np.testing.assert_array_equal(got.model[k], want.model[k])
    for topic in want.topics:
        xrt.assert_identical(got[topic], want[topic])
    assert set(got.ignored_topics) == set(foreign)

    for reader in ("fast", "replay"):
        a, b = analyze_logs([path], reader=reader), original_analysis(original, reader)
        assert not a.left_out and not b.left_out
        xrt.assert_identical(a.errors.drop_vars("path"), b.errors.drop_vars("path"))
        xrt.assert_identical(a.summary, b.summary)
        # every message counted (foreign ones too), as mcap's own reader counts them
        assert a.n_messages == len(read_content(path.read_bytes()).messages)
        assert set(a.ignored_topics) == set(foreign)

    got_info, err = info_json(path, capsys)
    want_info, _ = info_json(original, capsys)
    got_info.pop("messages"), want_info.pop("messages")
    assert got_info == want_info
    for t in foreign:
        assert t in err
    assert ("warning" in err) == bool(foreign)

    ga = read_log_arrays(path, tuple(schema.TOPICS), partial=True, require=False)
    wa = read_log_arrays(original, tuple(schema.TOPICS), partial=True, require=False)
    assert ga.arrays.keys() == wa.arrays.keys() and ga.config == wa.config
    for topic, fields in wa.arrays.items():
        for name, arr in fields.items():
            np.testing.assert_array_equal(ga.arrays[topic][name], arr, err_msg=f"{topic} {name}")


def _foreign_topics(p: Profile) -> tuple[str, ...]:
    return ((FOREIGN_TOPIC,) if p.foreign else ()) + (
        ("/camera/raw", "/raw/bytes") if p.foreign_binary else ())


@pytest.mark.parametrize("profile", PYTHON_PROFILES, ids=lambda p: p.name)
@pytest.mark.parametrize("source", ["golden", "fresh"])
def test_python_writer_profiles_read_identically(profile, source, sources, tmp_path, capsys):
    original = sources[source]
    data = write_python(read_content(original.read_bytes()), profile)
    path = tmp_path / f"{profile.name}.mcap"
    path.write_bytes(data)
    assert data != original.read_bytes()
    assert_same_log(path, original, capsys, foreign=_foreign_topics(profile))


def test_profiles_really_differ_in_layout(sources):
    """The profiles exercise what they claim (read back with mcap's own readers)."""
    from mcap.reader import make_reader
    import io

    content = read_content(GOLDEN.read_bytes())
    tiny = write_python(content, Profile("t", chunk_size=64))
    unchunked = write_python(content, Profile("u", chunked=False))
    bare = write_python(content, Profile("b", summary=False))
    shuffled = write_python(content, Profile("s", order="shuffled", chunked=False, seed=7))
    assert len(make_reader(io.BytesIO(tiny)).get_summary().chunk_indexes) > 400
    assert not make_reader(io.BytesIO(unchunked)).get_summary().chunk_indexes
    assert make_reader(io.BytesIO(bare)).get_summary() is None
    times = [m.log_time for m in read_content(shuffled).messages]
    assert times != sorted(times)
    lazy = read_content(write_python(content, Profile("l", lazy=True, chunk_size=1024)))
    assert len(lazy.channels) == len(content.channels)


def test_export_of_reencoded_logs_draws_the_same(sources, tmp_path):
    """Shuffled and backwards file order (log time not file order) export the same drawing."""
    from rerun.chunk import RrdReader

    def columns(rrd: Path) -> dict:
        """Every per-step row of every entity, by entity then step (row ids left out)."""
        out: dict = {}
        for c in RrdReader(rrd).stream().to_chunks():
            b = c.to_record_batch()
            if "step" not in b.schema.names:
                continue
            entity = b.schema.metadata[b"rerun:entity_path"].decode()
            names = [n for n in b.schema.names if "rowid" not in n.lower().replace("_", "")]
            cols = {n: b.column(n).to_pylist() for n in names}
            out.setdefault(entity, []).extend(
                (cols["step"][i], {n: cols[n][i] for n in names}) for i in range(b.num_rows))
        for rows in out.values():
            rows.sort(key=lambda r: (r[0], repr(r[1])))
        assert sum(len(r) for r in out.values()) > 100
        return out

    (tmp_path / "orig").mkdir()
    want = columns(export_rrd(GOLDEN, tmp_path / "orig" / "golden.rrd").path)
    for prof in (Profile("shuffled", order="shuffled", seed=11, chunk_size=2000),
                 Profile("backwards", order="backwards", chunked=False, foreign=True)):
        d = tmp_path / prof.name
        d.mkdir()
        log = d / "golden.mcap"  # the same name: the same recording id
        log.write_bytes(write_python(read_content(GOLDEN.read_bytes()), prof))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ForeignTopicWarning)
            got = columns(export_rrd(log, d / "golden.rrd").path)
        assert got == want, prof.name


@pytest.fixture(scope="module")
def ts_writer(tmp_path_factory):
    script = npm_mcap_core(tmp_path_factory.mktemp("npm-mcap-core"))
    if script is None:
        pytest.skip("node and npm are not installed: the TypeScript @mcap/core writer is not tested")
    return script


@pytest.mark.parametrize("profile", TS_PROFILES, ids=lambda p: p.name)
@pytest.mark.parametrize("source", ["golden", "fresh"])
def test_typescript_mcap_core_writer_reads_identically(profile, source, sources, ts_writer,
                                                        tmp_path, capsys):
    original = sources[source]
    data = write_typescript(read_content(original.read_bytes()), profile, ts_writer, tmp_path)
    path = tmp_path / f"{profile.name}.mcap"
    path.write_bytes(data)
    assert b"@mcap/core" in data[:200]  # really written by the TypeScript writer
    assert_same_log(path, original, capsys, foreign=_foreign_topics(profile))
