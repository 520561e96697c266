"""Hostile and malformed inputs: what a log may and may not make the reader do.

Every input is built here: hand-made MCAP records (a tiny independent record builder below,
checked against mcap's own reader), mutations of the golden log re-encoded with mcap's
``Writer``, FIFOs, devices, directories and symlinks. Each must give one line naming the problem
and exit 2 from ``info``, ``analyze`` and ``export`` — never a traceback — within bounded memory:
the resource-hungry cases run in a subprocess whose address space is capped (``RLIMIT_AS``, set
after every command's imports) and whose CPU time is capped (``RLIMIT_CPU``), so a bomb that
allocated or looped would be killed instead of passing.
"""

from __future__ import annotations

import copy
import io
import json
import os
import struct
import subprocess
import sys
import zlib
from pathlib import Path

import pytest
from _reencode import LogContent, Profile, read_content, write_python
from mcap.records import Message, Metadata
from mcap.stream_reader import StreamReader
from mcap.writer import Writer

from pursuit_replay import schema
from pursuit_replay.analysis import analyze_logs
from pursuit_replay.cli import main
from pursuit_replay.errors import LogError
from pursuit_replay.replay import open_log
from pursuit_replay.scan import ScanLimits, log_status, scan_mcap

ROOT = Path(__file__).resolve().parent.parent
GOLDEN = ROOT / "fixtures" / "golden.mcap"

# ------------------------------------------------------------------------------------------------
# an independent MCAP record builder (mcap.dev/spec)

MAGIC = b"\x89MCAP0\r\n"


def record(op: int, body: bytes) -> bytes:
    return bytes([op]) + struct.pack("<Q", len(body)) + body


def string(x: str) -> bytes:
    b = x.encode()
    return struct.pack("<I", len(b)) + b


def chunk(payload: bytes, *, usize: int, compression: str = "", crc: int = 0) -> bytes:
    body = struct.pack("<QQQI", 0, 0, usize, crc) + string(compression)
    return record(0x06, body + struct.pack("<Q", len(payload)) + payload)


def mcap_file(*records: bytes, footer: bool = True) -> bytes:
    head = MAGIC + record(0x01, string("") + string("hostile-test"))
    tail = record(0x0F, struct.pack("<I", 0)) + record(0x02, struct.pack("<QQI", 0, 0, 0)) + MAGIC
    return head + b"".join(records) + (tail if footer else b"")


def metadata_record(name: str, values: dict[str, str]) -> bytes:
    pairs = b"".join(string(k) + string(v) for k, v in values.items())
    return record(0x0C, string(name) + struct.pack("<I", len(pairs)) + pairs)


def test_the_record_builder_writes_mcap_that_mcap_reads():
    data = mcap_file(metadata_record("x", {"a": "1"}), chunk(b"", usize=0))
    kinds = [type(r).__name__ for r in StreamReader(io.BytesIO(data), validate_crcs=True).records]
    assert kinds == ["Header", "Metadata", "Chunk", "DataEnd", "Footer"] or kinds == [
        "Header", "Metadata", "DataEnd", "Footer"]


# ------------------------------------------------------------------------------------------------
# crafted bombs


def zstd_zeros(n: int, *, content_size: bool) -> bytes:
    import zstandard

    out = io.BytesIO()
    cctx = zstandard.ZstdCompressor(level=3, write_content_size=content_size)
    with cctx.stream_writer(out, size=n if content_size else -1, closefd=False) as w:
        block = bytes(1 << 20)
        for _ in range(n >> 20):
            w.write(block)
    return out.getvalue()


def lz4_zeros(n: int) -> bytes:
    import lz4.frame

    c = lz4.frame.LZ4FrameCompressor()
    parts = [c.begin()]
    block = bytes(1 << 20)
    parts += [c.compress(block) for _ in range(n >> 20)]
    parts.append(c.flush())
    return b"".join(parts)


def empty_records(count: int) -> bytes:
    """``count`` private-opcode records of length 0, zstd-compressed in one chunk."""
    import zstandard

    one = bytes([0x80]) + bytes(8)
    out = io.BytesIO()
    with zstandard.ZstdCompressor(level=19).stream_writer(out, closefd=False) as w:
        block = one * 100_000
        for _ in range(count // 100_000):
            w.write(block)
    return chunk(out.getvalue(), usize=count * 9, compression="zstd")


@pytest.fixture(scope="module")
def hostile(tmp_path_factory) -> dict[str, tuple[Path, str]]:
    """name -> (path, regex of the one-line reason)."""
    d = tmp_path_factory.mktemp("hostile")
    cases: dict[str, tuple[bytes, str]] = {
        "declared-2-40": (mcap_file(chunk(zstd_zeros(1 << 20, content_size=True)[:60],
                                          usize=2**40, compression="zstd")),
                          r"declares 1099511627776 uncompressed bytes, more than the reader's cap"),
        "zstd-bomb-lying": (mcap_file(chunk(zstd_zeros(1 << 30, content_size=True), usize=4096,
                                            compression="zstd")),
                            r"holds 4097 bytes once decompressed, not the 4096 it declares"),
        "zstd-bomb-no-size": (mcap_file(chunk(zstd_zeros(1 << 30, content_size=False), usize=4096,
                                              compression="zstd")),
                              r"holds 4097 bytes once decompressed, not the 4096 it declares"),
        "zstd-bomb-honest": (mcap_file(chunk(zstd_zeros(1 << 30, content_size=True), usize=1 << 30,
                                             compression="zstd")),
                             r"declares 1073741824 uncompressed bytes, more than the reader's cap"),
        "lz4-bomb-lying": (mcap_file(chunk(lz4_zeros(256 << 20), usize=4096, compression="lz4")),
                           r"holds 4097 bytes once decompressed, not the 4096 it declares"),
        "empty-records": (mcap_file(empty_records(7_000_000)),
                          r"more than 100000 records that are neither messages nor definitions"),
        "record-2-62": (mcap_file(record(0x0C, b"")[:1] + struct.pack("<Q", 2**62)),
                        r"corrupt MCAP: a record runs past the end of the file"),
    }
    out = {}
    for name, (data, reason) in cases.items():
        p = d / f"{name}.mcap"
        p.write_bytes(data)
        out[name] = (p, reason)
    assert out["empty-records"][0].stat().st_size < 20_000  # a tiny file ...
    assert out["zstd-bomb-lying"][0].stat().st_size < 100_000  # ... and a bomb
    # n_sites = 10**9 in otherwise good metadata
    c = read_content(GOLDEN.read_bytes())
    c.metadata = [Metadata(m.name, {**m.metadata, "n_sites": "1000000000"}) if m.name == "mission"
                  else m for m in c.metadata]
    p = d / "n-sites-1e9.mcap"
    p.write_bytes(write_python(c, Profile("x")))
    out["n-sites-1e9"] = (p, r"n_sites = 1000000000 is more than the 100000 sites")
    fifo = d / "fifo.mcap"
    os.mkfifo(fifo)
    out["fifo"] = (fifo, r"it is a FIFO \(named pipe\), not a regular file")
    out["dev-zero"] = (Path("/dev/zero"), r"it is a character device, not a regular file")
    return out


DRIVER = r"""
import contextlib, io, json, os, resource, sys
import numpy, xarray, rerun  # every command's heavy imports, before the cap
import pursuit_replay.analysis, pursuit_replay.replay, pursuit_replay.rerun_export
from pursuit_replay.cli import main
def vsz():
    return int(open("/proc/self/statm").read().split()[0]) * os.sysconf("SC_PAGE_SIZE")
limit = vsz() + int(sys.argv[1]) * 2**20
resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
used = resource.getrusage(resource.RUSAGE_SELF)
cpu = int(used.ru_utime + used.ru_stime) + int(sys.argv[2])
resource.setrlimit(resource.RLIMIT_CPU, (cpu, cpu))
out = []
for argv in json.loads(sys.argv[3]):
    o, e = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(o), contextlib.redirect_stderr(e):
        try:
            rc = main(argv)
        except SystemExit as exc:
            rc = exc.code
        except BaseException as exc:
            rc = "raised " + type(exc).__name__ + ": " + str(exc)[:300]
    out.append({"rc": rc, "stdout": o.getvalue()[-1000:], "stderr": e.getvalue()})
print(json.dumps(out))
"""

EXTRA_MB = 384  # address space allowed beyond the imports: far below any bomb above
CPU_S = 90  # CPU seconds for all the cases of one process together


def run_capped(argvs: list[list[str]]) -> list[dict]:
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    r = subprocess.run([sys.executable, "-c", DRIVER, str(EXTRA_MB), str(CPU_S), json.dumps(argvs)],
                       capture_output=True, text=True, timeout=300, env=env, cwd=ROOT)
    assert r.returncode == 0, f"driver died ({r.returncode}): {r.stderr[-2000:]}"
    return json.loads(r.stdout)


def test_the_capped_driver_still_runs_every_command_on_a_good_log(tmp_path):
    res = run_capped([["info", str(GOLDEN)], ["analyze", str(GOLDEN)],
                      ["export", str(GOLDEN), "-o", str(tmp_path / "g.rrd")]])
    assert [r["rc"] for r in res] == [0, 0, 0], res
    assert (tmp_path / "g.rrd").stat().st_size > 0


HOSTILE = ["declared-2-40", "zstd-bomb-lying", "zstd-bomb-no-size", "zstd-bomb-honest",
           "lz4-bomb-lying", "empty-records", "record-2-62", "n-sites-1e9", "fifo", "dev-zero"]


@pytest.fixture(scope="module")
def hostile_results(hostile, tmp_path_factory) -> dict[str, list[dict]]:
    """Every hostile input through info, analyze and export, in one capped process."""
    out = tmp_path_factory.mktemp("rrd")
    argvs = []
    for name in HOSTILE:
        path = str(hostile[name][0])
        argvs += [["info", path], ["analyze", path], ["export", path, "-o", str(out / f"{name}.rrd")]]
    res = run_capped(argvs)
    assert not list(out.iterdir())  # no partial .rrd left behind
    return {name: res[3 * k: 3 * k + 3] for k, name in enumerate(HOSTILE)}


@pytest.mark.parametrize("name", HOSTILE)
def test_hostile_input_is_one_line_exit_2_in_bounded_memory(name, hostile, hostile_results):
    import re

    reason = hostile[name][1]
    for cmd, r in zip(("info", "analyze", "export"), hostile_results[name]):
        lines = r["stderr"].strip().splitlines()
        assert r["rc"] == 2, (cmd, r)
        assert len(lines) == 1 and lines[0].startswith(f"pursuit-replay {cmd}: error: "), (cmd, r)
        assert "Traceback" not in r["stderr"]
        assert re.search(reason, lines[0]), (cmd, lines[0])


def test_hostile_log_beside_good_ones_is_left_out_with_its_reason(hostile, tmp_path):
    import shutil

    d = tmp_path / "logs"
    d.mkdir()
    shutil.copy(GOLDEN, d / "good.mcap")
    for name in ("declared-2-40", "empty-records", "n-sites-1e9", "zstd-bomb-lying"):
        shutil.copy(hostile[name][0], d / f"{name}.mcap")
    res = run_capped([["analyze", "--json", str(d)]] +
                     [["info", str(d / f"{n}.mcap")] for n in ("declared-2-40", "empty-records",
                                                              "n-sites-1e9", "zstd-bomb-lying")])
    assert res[0]["rc"] == 0, res[0]
    assert res[0]["stderr"].count("\n") == 1  # the one-line note of the left-out count
    an = analyze_logs(d)
    assert an.n_logs == 5 and len(an.left_out) == 4
    for lo, info in zip(sorted(an.left_out, key=lambda lo: lo.path), res[1:]):
        assert info["rc"] == 2
        assert info["stderr"].strip() == f"pursuit-replay info: error: {lo.path}: {lo.reason}"


def test_a_directory_and_a_symlink(tmp_path, capsys):
    (tmp_path / "d").mkdir()
    for argv in (["info", str(tmp_path / "d")], ["export", str(tmp_path / "d"), "-o",
                                                  str(tmp_path / "x.rrd")]):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "it is a directory, not a regular file" in err[0], err
    assert main(["analyze", str(tmp_path / "d")]) == 2
    assert "no *.mcap logs in this directory" in capsys.readouterr().err
    link = tmp_path / "link.mcap"
    link.symlink_to(GOLDEN)
    assert main(["info", "--json", str(link)]) == 0
    assert json.loads(capsys.readouterr().out)["status"] == "complete"
    assert not analyze_logs([link]).left_out
    assert open_log(link).config == open_log(GOLDEN).config


def test_limits_are_configurable_and_checked(tmp_path):
    with pytest.raises(LogError, match=r"declares \d+ uncompressed bytes, more than the reader's cap of 1000"):
        scan_mcap(GOLDEN, limits=ScanLimits(max_chunk_bytes=1000))
    with pytest.raises(LogError, match=r"more than the reader's cap of 1000 \(ScanLimits.max_file_bytes\)"):
        open_log(GOLDEN, limits=ScanLimits(max_file_bytes=1000))
    with pytest.raises(LogError, match=r"max_decompressed_bytes"):
        scan_mcap(GOLDEN, limits=ScanLimits(max_decompressed_bytes=20_000))
    with pytest.raises(ValueError, match="max_idle_records must be a positive integer"):
        ScanLimits(max_idle_records=0)


# ------------------------------------------------------------------------------------------------
# valid MCAP, not a pursuit log


def _write(path: Path, fill) -> Path:
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        fill(w)
        w.finish()
    return path


@pytest.fixture(scope="module")
def not_pursuit(tmp_path_factory) -> dict[str, tuple[Path, str]]:
    d = tmp_path_factory.mktemp("foreign")

    def only_foreign(w):
        sid = w.register_schema("foreign.Diagnostics", "jsonschema", b'{"type": "object"}')
        cid = w.register_channel("/diagnostics/cpu", "json", sid)
        for t in range(5):
            w.add_message(cid, t, b'{"load": 0.5}', t)

    def other_mission(w):
        w.add_metadata("mission", {"robot": '"turtle"'})

    return {
        "empty": (_write(d / "empty.mcap", lambda w: None), r"no 'mission' metadata record; this "
                  r"file is not a mission log"),
        "only-foreign": (_write(d / "only-foreign.mcap", only_foreign), r"no 'mission' metadata record"),
        "other-mission": (_write(d / "other-mission.mcap", other_mission),
                          r"mission metadata has no schema_version"),
    }


@pytest.mark.parametrize("name", ["empty", "only-foreign", "other-mission"])
def test_valid_mcap_that_is_not_a_pursuit_log_exits_2_with_its_reason(name, not_pursuit, tmp_path,
                                                                      capsys):
    import re

    path, reason = not_pursuit[name]
    for argv in (["info", str(path)], ["analyze", str(path)],
                 ["export", str(path), "-o", str(tmp_path / "x.rrd")]):
        assert main(argv) == 2, argv
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and re.search(reason, err[0]), (argv, err)


# ------------------------------------------------------------------------------------------------
# values outside the schema: every field named, the same line from every reader


def _variant(content: LogContent, *, config=None, status=None, message=None) -> LogContent:
    c = copy.copy(content)
    c.metadata = []
    for m in content.metadata:
        values = dict(m.metadata)
        if m.name == "mission" and config:
            values.update({k: json.dumps(v) for k, v in config.items()})
        if m.name == "mission_status" and status:
            values.update({k: json.dumps(v) for k, v in status.items()})
        c.metadata.append(Metadata(m.name, values))
    if message is not None:
        topic, fn = message
        cid = next(i for i, ch in content.channels.items() if ch.topic == topic)
        msgs = []
        for m in content.messages:
            if m.channel_id == cid:
                msg = json.loads(m.data)
                data = fn(msg)
                data = data if isinstance(data, bytes) else json.dumps(data).encode()
                m = Message(channel_id=m.channel_id, sequence=m.sequence, log_time=m.log_time,
                            publish_time=m.publish_time, data=data)
            msgs.append(m)
        c.messages = msgs
    return c


def _set(field_name, value, *, at=None):
    def fn(msg):
        if at is None or msg["step"] == at:
            if isinstance(value, tuple) and value[0] == "site0":
                msg[field_name] = [value[1]] + msg[field_name][1:]
            else:
                msg[field_name] = value
        return msg
    return fn


TRUTH, EST = "/frontal_points/truth", "/frontal_points/estimate"
MALFORMED = {
    # mission metadata
    "instance-abc": (dict(config={"instance": "abc"}), r"mission metadata instance = a string \('abc'\) must be an integer"),
    "identification-rms-null": (dict(config={"identification_rms": None}), r"identification_rms = null must be a finite number > 0"),
    "identification-rms-str": (dict(config={"identification_rms": "0.24"}), r"identification_rms = a string \('0.24'\)"),
    "r-phi-scaled-null": (dict(config={"r_phi_scaled": None}), r"r_phi_scaled = null must be a finite number"),
    "r-phi-str": (dict(config={"r_phi": "0.01"}), r"mission metadata r_phi = a string"),
    "r-phi-null": (dict(config={"r_phi": None}), r"mission metadata r_phi = null"),
    "n-sites-str": (dict(config={"n_sites": "8"}), r"n_sites = a string \('8'\) must be an integer"),
    "n-sites-bool": (dict(config={"n_sites": True}), r"n_sites = a boolean \(True\) must be an integer"),
    "n-sites-9": (dict(config={"n_sites": 9}), r"mission metadata alpha has 8 values but n_sites = 9"),
    "alpha-letters": (dict(config={"alpha": ["a"] * 8}), r"alpha = .* must be a list of success probabilities in \[0, 1\]"),
    "alpha-5": (dict(config={"alpha": [5.0] * 8}), r"alpha = .* must be a list of success probabilities"),
    "beta-negative": (dict(config={"beta": [-0.1] * 8}), r"beta = .* must be a list of success probabilities"),
    "dt-zero": (dict(config={"dt_s": 0}), r"dt_s = an integer \(0\) must be > 0"),
    "dt-negative": (dict(config={"dt_s": -0.5}), r"dt_s = a number \(-0.5\) must be > 0"),
    "n-steps-zero": (dict(config={"n_steps": 0}), r"n_steps = an integer \(0\) must be at least 1"),
    "start-time-bad": (dict(config={"start_time": "yesterday"}), r"start_time = a string \('yesterday'\).*ISO-8601"),
    "geo-origin-north-of-the-pole": (dict(config={"geo_origin": {"lat": 91.0, "lon": 0.0, "lat0": 0.0}}),
                                     r"geo_origin = an object .*\(latitudes in \[-90, 90\]"),
    "recipe-sha-short": (dict(config={"recipe_sha256": "abc"}), r"recipe_sha256 = a string \('abc'\) must be 64 lower-case hexadecimal"),
    "schema-version-newer": (dict(config={"schema_version": "999"}), r"the mission metadata has schema version '999'"),
    # mission status
    "steps-many": (dict(status={"steps_recorded": "many"}), r"mission_status steps_recorded = a string \('many'\)"),
    "steps-fraction": (dict(status={"steps_recorded": 49.5}), r"steps_recorded = a number \(49.5\) must be a non-negative integer"),
    "complete-10-of-50": (dict(status={"steps_recorded": 10}), r"mission_status says complete with steps_recorded = 10 of n_steps = 50"),
    "steps-over": (dict(status={"status": "failed", "steps_recorded": 60}), r"steps_recorded = 60 is more than n_steps = 50"),
    "status-done": (dict(status={"status": "done"}), r"mission_status status = a string \('done'\) must be 'complete' or 'failed'"),
    "error-number": (dict(status={"status": "failed", "error": 5}), r"mission_status error = an integer \(5\) must be a string or null"),
    # message values (topics the analyzer reads)
    "p-tilde-hat-booleans": (dict(message=(EST, _set("p_tilde_hat", [True] * 8))),
                             r"topic /frontal_points/estimate: field 'p_tilde_hat' at step 0, index 0: a boolean \(True\) is not a number or null"),
    "p-tilde-numeric-string": (dict(message=(TRUTH, _set("p_tilde", ("site0", "0.5"), at=3))),
                               r"field 'p_tilde' at step 3, index 0: a string \('0.5'\) is not a number"),
    "step-fraction": (dict(message=(TRUTH, lambda m: {**m, "step": m["step"] + 0.5} if m["step"] == 7 else m)),
                      r"topic /frontal_points/truth: message 7 has step = a number \(7.5\); a step is a whole number"),
    "step-repeated": (dict(message=(EST, lambda m: {**m, "step": 4} if m["step"] == 5 else m)),
                      r"topic /frontal_points/estimate: step 4 follows step 4 in log time"),
    "seven-sites": (dict(message=(TRUTH, _set("x", [0.0] * 7, at=9))),
                    r"field 'x' at step 9 has 7 values; expected one value per site \(n_sites = 8\)"),
    "field-missing": (dict(message=(EST, lambda m: {k: v for k, v in m.items() if k != "p_tilde_std"})),
                      r"the message at step 0 lacks field 'p_tilde_std'"),
    "not-an-object": (dict(message=(TRUTH, lambda m: [1, 2])), r"topic /frontal_points/truth: message 0 is an array"),
    "not-json": (dict(message=(EST, lambda m: b"{not json")), r"topic /frontal_points/estimate: message 0 is not valid JSON"),
    # message values (topics only info, replay and export read)
    "delivered-no": (dict(message=("/network/sensor", _set("delivered", ["no"] * 8))),
                     r"topic /network/sensor: field 'delivered' at step 0, index 0: a string \('no'\) is not a boolean"),
    "delivered-int": (dict(message=("/network/command", _set("delivered", ("site0", 1), at=1))),
                      r"field 'delivered' at step 1, index 0: an integer \(1\) is not a boolean"),
    "field-grid-moves": (dict(message=("/field", lambda m: {**m, "x": m["x"][::-1]} if m["step"] == 10 else m)),
                         r"topic /field: grid axis 'x' changes at step 10"),
}
ANALYZED = {k for k, (kw, _r) in MALFORMED.items() if "message" not in kw or kw["message"][0] in (TRUTH, EST)}


@pytest.fixture(scope="module")
def malformed(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("malformed")
    content = read_content(GOLDEN.read_bytes())
    for name, (kw, _reason) in MALFORMED.items():
        (d / f"{name}.mcap").write_bytes(write_python(_variant(content, **kw), Profile(name)))
    import shutil

    shutil.copy(GOLDEN, d / "good.mcap")
    return d


@pytest.mark.parametrize("name", sorted(MALFORMED))
def test_malformed_value_is_named_the_same_by_every_reader(name, malformed, tmp_path, capsys):
    import re

    path = malformed / f"{name}.mcap"
    reason = MALFORMED[name][1]
    lines = {}
    for cmd, argv in (("info", ["info", str(path)]),
                      ("export", ["export", str(path), "-o", str(tmp_path / "x.rrd")])):
        assert main(argv) == 2, cmd
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith(f"pursuit-replay {cmd}: error: {path}: "), err
        assert re.search(reason, err[0]), (cmd, err[0])
        lines[cmd] = err[0].split(": error: ", 1)[1]
    assert lines["info"] == lines["export"]
    with pytest.raises(LogError) as exc:
        open_log(path)
    assert str(exc.value) == lines["info"]
    if "message" in MALFORMED[name][0]:  # resume decodes no message: it sees a good status
        assert log_status(path).status == "complete"
    else:  # the configuration and status: the same line from the cheap reader
        with pytest.raises(LogError) as exc2:
            log_status(path)
        assert str(exc2.value) == lines["info"]
    assert not (tmp_path / "x.rrd").exists()


def test_one_malformed_log_never_stops_the_table(malformed, tmp_path, capsys):
    """analyze over the malformed logs and one good one: a table of the good one, every other
    log left out with exactly the line info prints for it. The replay reader decodes every
    topic and sees every malformed value; the fast reader decodes the two topics of the table
    and is given the logs malformed there (the others are, for it, copies of the good log)."""
    fast_dir = tmp_path / "fast"
    fast_dir.mkdir()
    for name in sorted(ANALYZED) + ["good"]:
        (fast_dir / f"{name}.mcap").symlink_to(malformed / f"{name}.mcap")
    for reader, folder in (("fast", fast_dir), ("replay", malformed)):
        capsys.readouterr()
        assert main(["analyze", "--json", "--reader", reader, str(folder)]) == 0
        rows = json.loads(capsys.readouterr().out)
        summary = [r for r in rows if r["kind"] == "summary"]
        assert len(summary) == 1 and summary[0]["n_missions"] == 1
        left = {Path(r["path"]).stem: r for r in rows if r["kind"] == "left_out"}
        expected = set(MALFORMED) if reader == "replay" else ANALYZED
        assert set(left) == expected
        for name, row in left.items():
            assert main(["info", row["path"]]) == 2
            err = capsys.readouterr().err.strip()
            assert err == f"pursuit-replay info: error: {row['path']}: {row['reason']}"
            assert row["category"] == "unreadable"
    # text and CSV companions name the same reasons
    assert main(["analyze", "--csv", str(fast_dir)]) == 0
    out, err = capsys.readouterr()
    assert out.count("\n") == 2  # header and the one row
    for name in ANALYZED:
        assert f"{name}.mcap: unreadable: " in err
