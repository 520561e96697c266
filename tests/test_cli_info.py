"""Tests of ``pursuit-replay info`` (topics, counts, configuration, status, reasons).

The fixtures are run through the real console script (a subprocess), as a user would; the
remaining cases call ``pursuit_replay.cli.main`` in-process to stay fast.
"""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from pursuit_replay import schema
from pursuit_replay.cli import main
from pursuit_replay.replay import open_log
from recorders.synthetic import simulate_synthetic_mission

FIXTURES = Path(__file__).resolve().parent.parent / "fixtures"
GOLDEN = FIXTURES / "golden.mcap"
SCRIPT = shutil.which("pursuit-replay")
needs_script = pytest.mark.skipif(SCRIPT is None, reason="pursuit-replay is not installed")


def run_script(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([SCRIPT, *args], capture_output=True, text=True, timeout=120)


@needs_script
def test_info_golden_text():
    res = run_script("info", str(GOLDEN))
    assert res.returncode == 0, res.stderr
    assert res.stderr == ""
    out = res.stdout
    assert "status       complete (50 steps recorded)" in out
    assert "truncated    no" in out
    assert "time range   0 s – 24.5 s (410 messages)" in out
    for topic in schema.REQUIRED_TOPICS:
        assert f"{topic}" in out
    assert "/field" in out and "10 messages" in out
    assert "controller           lower-bound" in out and "channel              IL" in out
    # the per-vehicle table: site 0's sensor fraction is the synthetic mission's
    mission = simulate_synthetic_mission(seed=0)
    frac = mission.topics["/network/sensor"]["delivered"].mean(axis=0)
    row0 = next(line for line in out.splitlines() if line.strip().startswith("0 "))
    assert f"{frac[0]:.2f}" in row0 and "0.60" in row0  # β̂_0 and β_0 = 0.6 (paper §6.2.2)


@needs_script
def test_info_golden_json():
    res = run_script("info", str(GOLDEN), "--json")
    assert res.returncode == 0, res.stderr
    doc = json.loads(res.stdout)
    log = open_log(GOLDEN)
    assert doc["status"] == "complete" and doc["error"] is None and doc["truncated"] is False
    assert doc["topics"] == log.message_counts
    assert doc["time_range_ns"] == list(log.time_range_ns)
    assert doc["config"] == log.config
    mission = simulate_synthetic_mission(seed=0)
    np.testing.assert_allclose(
        doc["channel_statistics"]["command_delivered_fraction"],
        mission.topics["/network/command"]["delivered"].mean(axis=0),
    )
    assert doc["channel_statistics"]["alpha"] == mission.config["alpha"]


@needs_script
def test_info_truncated_fixture():
    res = run_script("info", str(FIXTURES / "truncated.mcap"))
    assert res.returncode == 0, res.stderr
    assert "truncated    yes" in res.stdout and "status       incomplete" in res.stdout
    lines = res.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("pursuit-replay info: truncated: ")
    assert "Traceback" not in res.stderr
    doc = json.loads(run_script("info", str(FIXTURES / "truncated.mcap"), "--json").stdout)
    assert doc["truncated"] is True and doc["status"] == "incomplete"
    assert doc["messages"] < open_log(GOLDEN).message_counts["/vehicles/state"] * 8


@needs_script
def test_info_corrupt_fixture_is_one_line_and_exit_2():
    res = run_script("info", str(FIXTURES / "corrupt.mcap"))
    assert res.returncode == 2
    assert res.stdout == ""
    lines = res.stderr.splitlines()
    assert len(lines) == 1
    assert lines[0].startswith("pursuit-replay info: error: ")
    assert "corrupt.mcap" in lines[0] and "crc" in lines[0].lower()
    assert "Traceback" not in res.stderr


@pytest.mark.parametrize(
    ("name", "pattern"),
    [
        ("wrong_version.mcap", "schema version '999'"),
        ("not_mcap.mcap", "not an MCAP file"),
        ("absent.mcap", "cannot read the log"),
    ],
)
def test_info_bad_inputs_exit_2(capsys, name, pattern):
    assert main(["info", str(GOLDEN)]) == 0
    capsys.readouterr()
    assert main(["info", str(FIXTURES / name)]) == 2
    err = capsys.readouterr().err
    assert len(err.splitlines()) == 1 and pattern in err and name in err


def test_info_failed_mission_shows_the_error(tmp_path, capsys):
    from recorders.recorder import MissionRecorder

    mission = simulate_synthetic_mission(n_steps=5, seed=2)
    path = tmp_path / "failed.mcap"
    with pytest.raises(ValueError):
        with MissionRecorder(path, mission.config) as rec:
            rec.write_step(0, {k: v for k, v in mission.messages(0).items() if k != "/field"})
            raise ValueError("Riccati iteration did not converge")
    assert main(["info", str(path)]) == 0
    out = capsys.readouterr().out
    assert "status       failed (1 steps recorded)" in out
    assert "error        ValueError: Riccati iteration did not converge" in out
    assert main(["info", str(GOLDEN)]) == 0  # and the golden log next to it


def test_help_of_info(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["info", "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert "usage: pursuit-replay info" in out and "--json" in out
    assert main(["info", str(GOLDEN)]) == 0


def test_info_prints_the_time_range_in_utc_for_a_log_with_a_start_time(tmp_path, capsys):
    """A schema-2 log with a start time: the range in ISO 8601 UTC beside the duration, each
    end computed here from the start time with datetime arithmetic; the JSON has both."""
    from datetime import datetime, timedelta, timezone

    from test_rerun_export import write_front_log

    steps, dt_s, unit = 12, 3.0, 3600.0  # write_front_log: 12 steps of 3 units of an hour
    log = write_front_log(tmp_path / "utc.mcap", steps=steps, start_time="2014-06-01T06:30:00+02:00",
                          time_unit_s=unit)
    assert main(["info", str(log)]) == 0
    out = capsys.readouterr().out
    start = datetime(2014, 6, 1, 4, 30, tzinfo=timezone.utc)
    end = start + timedelta(seconds=(steps - 1) * dt_s * unit)
    assert end.isoformat() == "2014-06-02T13:30:00+00:00"
    line = next(ln for ln in out.splitlines() if ln.startswith("time range"))
    assert line.startswith("time range   2014-06-01T04:30:00Z – 2014-06-02T13:30:00Z UTC, "
                           "118800 s (1 d 9 h)"), line
    assert main(["info", str(log), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["time_range_utc"] == ["2014-06-01T04:30:00Z", "2014-06-02T13:30:00Z"]
    assert doc["duration_s"] == (steps - 1) * dt_s * unit


def test_info_keeps_the_relative_range_for_a_version_1_log(capsys):
    assert open_log(GOLDEN).schema_version == "1"
    assert main(["info", str(GOLDEN)]) == 0
    out = capsys.readouterr().out
    assert "time range   0 s – 24.5 s (410 messages)" in out and "UTC" not in out
    assert main(["info", str(GOLDEN), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["time_range_utc"] is None and doc["duration_s"] == 24.5


def test_utc_and_duration_text():
    from pursuit_replay.commands.info import duration_text, utc_text

    assert utc_text(0) == "1970-01-01T00:00:00Z"
    assert utc_text(1_401_580_800_000_000_000) == "2014-06-01T00:00:00Z"  # date -ud @1401580800
    assert utc_text(1_401_580_800_250_000_000) == "2014-06-01T00:00:00.25Z"
    assert utc_text(1_401_580_800_000_000_001) == "2014-06-01T00:00:00.000000001Z"
    assert duration_text(24.5) == "24.5 s"
    assert duration_text(3600) == "3600 s (1 h)"
    assert duration_text(7 * 86400 + 90) == "604890 s (7 d 2 min)"


def test_info_on_a_foxglove_export_says_what_the_file_is(tmp_path, capsys):
    # an export of the golden log: one line naming it a Foxglove export, exit 2
    from pursuit_replay.foxglove_export import export_foxglove

    out = tmp_path / "golden.foxglove.mcap"
    export_foxglove(GOLDEN, out)
    assert main(["info", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert "a Foxglove export (" in err and "foxglove.SceneUpdate" in err
    assert "not a mission log" in err
    # a damaged mission log still gets the reader's own reason, not the export hint
    bad = tmp_path / "bad.mcap"
    data = bytearray(GOLDEN.read_bytes())
    data[-20] ^= 0xFF
    bad.write_bytes(bytes(data))
    assert main(["info", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "Foxglove export" not in err and "error" in err
