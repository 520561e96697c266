"""Tests of recorders.recorder.MissionRecorder (issue 2, items 4 and 8).

The round trips compare what open_log returns with Datasets built here, independently, from the
arrays fed to the recorder (the contract of pursuit_replay.schema written out by hand), and the
bytes on disk are checked with mcap's own reader and the standard-library json module.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import warnings
from pathlib import Path

import numpy as np
import pytest
import xarray as xr
import xarray.testing as xrt
from mcap.reader import make_reader

from pursuit_replay import schema
from pursuit_replay.errors import LogError
from pursuit_replay.replay import TruncatedLogWarning, open_log
from recorders.recorder import MissionRecorder
from recorders.synthetic import simulate_synthetic_mission

GOLDEN = Path(__file__).resolve().parent.parent / "fixtures" / "golden.mcap"

UNITS = {"L": "km", "Φ": "degC", "Φ/L": "degC/km", "1": "1"}


def base_config(n_sites: int = 3, n_steps: int = 4, **extra) -> dict:
    cfg = {
        "dataset": "test",
        "instance": 1,
        "controller": "naive",
        "channel": "IL",
        "n_sites": n_sites,
        "n_steps": n_steps,
        "dt_s": 0.1,
        "r_phi": 0.01,
        "r_phi_scaled": 0.02,
        "identification_rms": 0.5,
        "length_units": "km",
        "scalar_units": "degC",
    }
    cfg.update(extra)
    return cfg


def random_step(rng: np.random.Generator, n: int) -> dict[str, dict[str, np.ndarray]]:
    return {
        topic: {
            f.name: (rng.random(n) < 0.5) if f.kind == "boolean" else rng.normal(size=n)
            for f in schema.TOPICS[topic].fields
        }
        for topic in schema.REQUIRED_TOPICS
    }


def expected_dataset(topic: str, steps: np.ndarray, dt_s: float, fields: dict) -> xr.Dataset:
    """The contract, written out by hand: dims (time, site), time = round(step·dt·1e9)/1e9 s."""
    spec = schema.TOPICS[topic]
    t_ns = np.array([int(round(s * dt_s * 1e9)) for s in steps], dtype=np.int64)
    coords = {
        "time": ("time", t_ns / 1e9, {"units": "s", "long_name": "mission time (log time / 1e9)"}),
        "step": ("time", np.asarray(steps, dtype=np.int64), {"long_name": "mission step"}),
    }
    data_vars = {}
    if topic == "/field":
        coords["y"] = ("y", fields["y"], {"units": "km", "description": "grid y coordinates"})
        coords["x"] = ("x", fields["x"], {"units": "km", "description": "grid x coordinates"})
        data_vars["phi"] = (
            ("time", "y", "x"),
            fields["phi"],
            {"units": "degC", "description": "φ_o on the grid, rows along y"},
        )
    else:
        n = next(iter(fields.values())).shape[1]
        coords["site"] = ("site", np.arange(n), {"long_name": "site / vehicle j"})
        for f in spec.fields:
            data_vars[f.name] = (
                ("time", "site"),
                fields[f.name],
                {"units": UNITS[f.units], "description": f.description},
            )
    return xr.Dataset(
        data_vars, coords=coords, attrs={"topic": topic, "description": spec.description}
    )


def test_synthetic_round_trip_is_identical(tmp_path):
    """record → reopen → assert_identical against Datasets built from the recorder's input."""
    mission = simulate_synthetic_mission(n_sites=5, n_steps=12, seed=7)
    path = tmp_path / "m.mcap"
    with MissionRecorder(path, mission.config, attachments={"model.npz": mission.model},
                         field_topic=True) as rec:
        for t in range(12):
            rec.write_step(t, mission.messages(t))
    log = open_log(path)
    assert log.status == "complete" and log.error is None and not log.truncated
    assert log.steps_recorded == 12
    dt = mission.config["dt_s"]
    for topic in schema.REQUIRED_TOPICS:
        xrt.assert_identical(
            log[topic], expected_dataset(topic, np.arange(12), dt, mission.topics[topic])
        )
    xrt.assert_identical(
        log["/field"], expected_dataset("/field", mission.field_steps, dt, mission.topics["/field"])
    )
    # every configuration value comes back, plus the two filled in
    assert {k: log.config[k] for k in mission.config} == mission.config
    assert log.config["package_version"] == __import__("pursuit_replay").__version__
    assert set(log.model) == set(mission.model)
    for key, arr in mission.model.items():
        np.testing.assert_array_equal(log.model[key], arr)
    assert log.time_range_ns == (0, int(round(11 * dt * 1e9)))


def test_nan_is_null_on_disk_and_nan_on_reading(tmp_path):
    rng = np.random.default_rng(1)
    path = tmp_path / "nan.mcap"
    step = random_step(rng, 3)
    step["/frontal_points/truth"]["p_tilde"] = np.array([np.nan, 1.5, np.inf])
    with MissionRecorder(path, base_config(n_steps=1)) as rec:
        rec.write_step(0, step)
    with open(path, "rb") as f:  # mcap's own reader + the standard json module
        raw = {ch.topic: json.loads(m.data) for _, ch, m in make_reader(f).iter_messages()}
    assert raw["/frontal_points/truth"]["p_tilde"] == [None, 1.5, None]
    assert raw["/network/sensor"]["delivered"] == step["/network/sensor"]["delivered"].tolist()
    assert all(isinstance(v, bool) for v in raw["/network/sensor"]["delivered"])
    assert raw["/vehicles/state"]["step"] == 0
    p = open_log(path)["/frontal_points/truth"]["p_tilde"].values[0]
    np.testing.assert_array_equal(p, [np.nan, 1.5, np.nan])


def test_schema_records_and_encodings_on_disk(tmp_path):
    path = tmp_path / "s.mcap"
    with MissionRecorder(path, base_config(n_steps=1), field_topic=True) as rec:
        rec.write_step(0, random_step(np.random.default_rng(0), 3))
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    topics = {ch.topic: ch for ch in summary.channels.values()}
    assert set(topics) == set(schema.TOPICS)
    for topic, ch in topics.items():
        sch = summary.schemas[ch.schema_id]
        assert ch.message_encoding == "json" and sch.encoding == "jsonschema"
        assert sch.name == schema.schema_name(topic)
        assert json.loads(sch.data)["x-schema-version"] == schema.SCHEMA_VERSION
    # every metadata value is JSON
    mission = {k: json.loads(v) for k, v in meta["mission"].items()}
    assert mission["schema_version"] == schema.SCHEMA_VERSION
    assert mission["dataset"] == "test"
    status = {k: json.loads(v) for k, v in meta["mission_status"].items()}
    assert status == {"status": "complete", "error": None, "steps_recorded": 1}


def test_same_seed_gives_byte_identical_files(tmp_path):
    from recorders.synthetic import record_synthetic_mission

    a = record_synthetic_mission(tmp_path / "a.mcap", seed=4).read_bytes()
    b = record_synthetic_mission(tmp_path / "b.mcap", seed=4).read_bytes()
    c = record_synthetic_mission(tmp_path / "c.mcap", seed=5).read_bytes()
    assert a == b
    assert a != c
    # the golden fixture reads back the same as a fresh seed-0 recording
    g = open_log(GOLDEN)
    fresh = open_log(record_synthetic_mission(tmp_path / "g.mcap", seed=0))
    for topic in g.topics:
        xrt.assert_identical(g[topic], fresh[topic])


def test_message_order_does_not_depend_on_dict_order(tmp_path):
    rng = np.random.default_rng(2)
    steps = [random_step(rng, 3) for _ in range(3)]
    with MissionRecorder(tmp_path / "a.mcap", base_config()) as rec:
        for t, s in enumerate(steps):
            rec.write_step(t, s)
    with MissionRecorder(tmp_path / "b.mcap", base_config()) as rec:
        for t, s in enumerate(steps):
            rec.write_step(t, {k: dict(reversed(v.items())) for k, v in reversed(s.items())})
    assert (tmp_path / "a.mcap").read_bytes() == (tmp_path / "b.mcap").read_bytes()


def test_exception_in_block_finishes_log_as_failed(tmp_path):
    rng = np.random.default_rng(3)
    path = tmp_path / "failed.mcap"
    with pytest.raises(RuntimeError, match="diverged"):
        with MissionRecorder(path, base_config(n_steps=10)) as rec:
            for t in range(3):
                rec.write_step(t, random_step(rng, 3))
            raise RuntimeError("estimator diverged at step 3")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a properly finished file: no truncation warning
        log = open_log(path)
    assert log.status == "failed"
    assert log.error == "RuntimeError: estimator diverged at step 3"
    assert log.steps_recorded == 3 and not log.truncated
    assert set(log.message_counts.values()) == {3}
    with open(path, "rb") as f:  # and mcap's summary-driven reader agrees the file is whole
        assert make_reader(f, validate_crcs=True).get_summary().statistics.message_count == 24


def test_rejected_step_writes_nothing(tmp_path):
    rng = np.random.default_rng(4)
    path = tmp_path / "r.mcap"
    with MissionRecorder(path, base_config()) as rec:
        rec.write_step(0, random_step(rng, 3))
        bad = random_step(rng, 3)
        bad["/controller/command"]["u_applied"] = np.zeros(4)  # wrong length, last topic
        with pytest.raises(LogError, match=r"step 1: /controller/command field u_applied .*\(3,\)"):
            rec.write_step(1, bad)
        rec.write_step(1, random_step(rng, 3))
    log = open_log(path)
    assert set(log.message_counts.values()) == {2}
    np.testing.assert_array_equal(log["/vehicles/state"]["step"].values, [0, 1])


@pytest.mark.parametrize(
    ("mutate", "pattern"),
    [
        (lambda s: s.update({"/nope": {}}), "topic '/nope' is not recorded"),
        (lambda s: s.update({"/field": {}}), "field_topic=True"),
        (lambda s: s["/vehicles/state"].pop("x"), "missing field.* x"),
        (lambda s: s["/vehicles/state"].update(z=np.zeros(3)), "unknown field.* z"),
        (lambda s: s["/network/sensor"].update(delivered=np.ones(3)), "must be boolean"),
        (lambda s: s["/vehicles/state"].update(x=np.array(["a", "b", "c"])), "real numbers"),
        (lambda s: s["/vehicles/state"].update(x=np.zeros((3, 1))), r"shape \(3,\)"),
    ],
)
def test_write_step_rejects_bad_messages(tmp_path, mutate, pattern):
    step = random_step(np.random.default_rng(5), 3)
    mutate(step)
    with MissionRecorder(tmp_path / "bad.mcap", base_config()) as rec:
        with pytest.raises(LogError, match=pattern):
            rec.write_step(0, step)


def test_steps_must_increase(tmp_path):
    rng = np.random.default_rng(6)
    with MissionRecorder(tmp_path / "s.mcap", base_config()) as rec:
        rec.write_step(2, random_step(rng, 3))
        with pytest.raises(LogError, match="step 2 does not follow step 2"):
            rec.write_step(2, random_step(rng, 3))
        with pytest.raises(LogError, match="non-negative and strictly increasing"):
            rec.write_step(1, random_step(rng, 3))


def test_write_outside_with_block_is_an_error(tmp_path):
    rec = MissionRecorder(tmp_path / "x.mcap", base_config())
    with pytest.raises(LogError, match="not open"):
        rec.write_step(0, {})
    assert not (tmp_path / "x.mcap").exists()


def test_config_validation(tmp_path):
    cfg = base_config()
    del cfg["r_phi"], cfg["dt_s"]
    with pytest.raises(LogError, match="missing required key.*dt_s, r_phi"):
        MissionRecorder(tmp_path / "c.mcap", cfg)
    with pytest.raises(LogError, match="schema_version '999'"):
        MissionRecorder(tmp_path / "c.mcap", base_config(schema_version="999"))
    with pytest.raises(LogError, match="alpha must hold n_sites = 3"):
        MissionRecorder(tmp_path / "c.mcap", base_config(alpha=[0.5, 0.5]))
    with pytest.raises(LogError, match="'gains' cannot be encoded"):
        MissionRecorder(tmp_path / "c.mcap", base_config(gains=object()))
    with pytest.raises(LogError, match="dtype object"):
        MissionRecorder(tmp_path / "c.mcap", base_config(),
                        attachments={"model.npz": {"bad": np.array([{}], dtype=object)}})
    with pytest.raises(TypeError):
        MissionRecorder(tmp_path / "c.mcap", base_config(), chunksize=10)  # unknown keyword
    assert not (tmp_path / "c.mcap").exists()


def test_numpy_config_values_and_default_model(tmp_path):
    cfg = base_config(alpha=np.array([0.7, 0.8, 0.6]), r_phi=np.float64(0.25),
                      seeds={"mission": np.int64(3), "noise": 4})
    with MissionRecorder(tmp_path / "n.mcap", cfg) as rec:
        rec.write_step(0, random_step(np.random.default_rng(0), 3))
    log = open_log(tmp_path / "n.mcap")
    assert log.config["alpha"] == [0.7, 0.8, 0.6]
    assert log.config["r_phi"] == 0.25
    assert log.config["seeds"] == {"mission": 3, "noise": 4}
    assert log.model == {}  # an empty model.npz is always attached


_CHILD = textwrap.dedent(
    """
    import sys, time
    import numpy as np
    from recorders.recorder import MissionRecorder
    from tests_child_support import config, step_messages
    path, seed = sys.argv[1], int(sys.argv[2])
    rng = np.random.default_rng(seed)
    with MissionRecorder(path, config(), field_topic=True) as rec:
        for t in range(176):
            msgs = step_messages(rng, t)
            print("start", t, flush=True)
            rec.write_step(t, msgs)
            print("done", t, flush=True)
            time.sleep(0.001)   # the mission's own computation
    """
)

_CHILD_SUPPORT = textwrap.dedent(
    """
    import numpy as np
    from pursuit_replay import schema
    def config():
        return {"dataset": "kill", "instance": 0, "controller": "naive", "channel": "IL",
                "n_sites": 8, "n_steps": 176, "dt_s": 0.5, "r_phi": 0.01, "r_phi_scaled": 0.01,
                "identification_rms": 1.0}
    def step_messages(rng, t):
        msgs = {topic: {f.name: (rng.random(8) < 0.7) if f.kind == "boolean"
                        else rng.normal(size=8) for f in schema.TOPICS[topic].fields}
                for topic in schema.REQUIRED_TOPICS}
        msgs["/field"] = {"x": np.arange(16.0), "y": np.arange(10.0),
                          "phi": rng.normal(size=(10, 16))}
        return msgs
    """
)


def test_sigkill_mid_mission_loses_at_most_the_step_in_progress(tmp_path):
    """A child records a 176-step, 9-topic mission and is SIGKILLed inside write_step(120).

    It prints "start t" before and "done t" after each write_step. Messages handed to the
    recorder: at most those of steps 0..t_start; every step up to t_done was flushed. The log
    must hold exactly the whole steps 0..k−1 with t_done + 1 ≤ k ≤ t_start + 1, i.e. it loses at
    most the step in progress: 9 messages, 0.57 % of the mission's 1,584 and, killed at step
    ≥ 120, under 1 % of the ≥ 1,089 written. The values are the ones the child wrote.
    """
    (tmp_path / "tests_child_support.py").write_text(_CHILD_SUPPORT)
    path = tmp_path / "killed.mcap"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(tmp_path), *sys.path]))
    child = subprocess.Popen(
        [sys.executable, "-c", _CHILD, str(path), "11"],
        stdout=subprocess.PIPE, text=True, env=env,
    )
    lines = []
    assert child.stdout is not None
    for line in child.stdout:
        lines.append(line.split())
        if line.startswith("start") and int(line.split()[1]) >= 120:
            break  # the child is inside write_step(120) now: kill it there
    child.send_signal(signal.SIGKILL)
    rest, _ = child.communicate(timeout=30)
    lines += [ln.split() for ln in rest.splitlines()]
    assert child.returncode == -signal.SIGKILL
    t_start = max(int(t) for kind, t in lines if kind == "start")
    t_done = max(int(t) for kind, t in lines if kind == "done")
    assert 119 <= t_done < 175, "the child was not killed mid-mission"

    with pytest.warns(TruncatedLogWarning, match="killed.mcap"):
        log = open_log(path)
    assert log.truncated and log.status == "incomplete" and log.steps_recorded is None
    counts = set(log.message_counts.values())
    assert len(counts) == 1, "every recovered step is whole"
    k = counts.pop()
    assert t_done + 1 <= k <= t_start + 1
    written = 9 * (t_start + 1)  # messages handed to the recorder, at most
    assert written - 9 * k <= 9 <= 0.01 * 9 * 176
    assert 9 * k >= 0.99 * written
    # the values are the child's: regenerate its stream
    sys.path.insert(0, str(tmp_path))
    try:
        from tests_child_support import step_messages
    finally:
        sys.path.remove(str(tmp_path))
    rng = np.random.default_rng(11)
    expected = [step_messages(rng, t) for t in range(k)]
    got = log["/vehicles/measurement"]["z_phi"].values
    np.testing.assert_array_equal(got, [e["/vehicles/measurement"]["z_phi"] for e in expected])
    np.testing.assert_array_equal(
        log["/field"]["phi"].values, [e["/field"]["phi"] for e in expected]
    )


def test_pre_encoded_attachment_bytes_equal_the_arrays_path(tmp_path):
    # A sweep encodes a design's model.npz once and shares the bytes between its missions: the
    # log must be byte-identical to one recorded from the arrays, and non-npz bytes refused.
    from recorders.recorder import npz_bytes

    arrays = {"A": np.eye(3), "K": np.arange(6.0).reshape(3, 2)}
    paths = []
    for i, att in enumerate((arrays, npz_bytes(schema.MODEL_ATTACHMENT, arrays))):
        path = tmp_path / f"m{i}.mcap"
        with MissionRecorder(path, base_config(), attachments={schema.MODEL_ATTACHMENT: att}):
            pass
        paths.append(path)
    assert paths[0].read_bytes() == paths[1].read_bytes()
    np.testing.assert_array_equal(open_log(paths[1]).model["K"], arrays["K"])
    with pytest.raises(LogError, match="not an .npz"):
        MissionRecorder(tmp_path / "bad.mcap", base_config(),
                        attachments={schema.MODEL_ATTACHMENT: b"#!/bin/sh\n"})


def test_closing_before_the_last_step_is_a_failure_not_complete(tmp_path):
    """'complete' means every step of n_steps is in the log (the readers refuse anything else),
    so a recorder closed early without an error says failed, with how far it got."""
    path = tmp_path / "short.mcap"
    with MissionRecorder(path, base_config(n_steps=4)) as rec:
        rec.write_step(0, random_step(np.random.default_rng(2), 3))
    log = open_log(path)
    assert log.status == "failed"
    assert log.error == "closed after 1 of n_steps = 4 steps"
