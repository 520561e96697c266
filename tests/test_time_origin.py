"""The log's real time origin (schema version 2): ``start_time`` and ``time_unit_s`` in the
configuration, from the recipe or the ensemble's time coordinate, used for MCAP log times.

Independent checks: the log times are read back with mcap's own reader and compared with the
calendar arithmetic of :mod:`datetime`; ``rerun mcap info`` (another MCAP implementation) must
show the mission's start date, not 1970; a version-1 log (the committed fixture) still reads.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import tomllib
from datetime import datetime, timedelta, timezone
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from pursuit_replay import schema
from pursuit_replay.errors import LogError, RecipeError
from pursuit_replay.replay import open_log
from recorders.recipes import load_recipe, mission_geo_origin, mission_time_origin, parse_recipe
from recorders.recorder import MissionRecorder
from test_recorder import base_config, random_step

FIXTURES = Path(__file__).resolve().parent.parent / "fixtures"
RERUN = shutil.which("rerun") or str(Path(sys.executable).with_name("rerun"))
EPOCH = datetime(1970, 1, 1, tzinfo=timezone.utc)


def record(path: Path, steps: int = 5, **cfg) -> Path:
    rng = np.random.default_rng(0)
    with MissionRecorder(path, base_config(n_steps=steps, **cfg)) as rec:
        for t in range(steps):
            rec.write_step(t, random_step(rng, 3))
    return path


def log_times(path: Path) -> list[int]:
    with open(path, "rb") as f:
        return sorted({m.log_time for _, _, m in make_reader(f).iter_messages()})


def test_version_one_log_still_reads():
    log = open_log(FIXTURES / "golden.mcap")
    assert log.schema_version == "1" and "1" in schema.SUPPORTED_SCHEMA_VERSIONS
    assert log.status == "complete" and log.time_range_ns[0] == 0
    assert schema.time_origin(log.config) == (0, 1.0)


def test_log_times_start_at_start_time(tmp_path):
    path = record(tmp_path / "m.mcap", start_time="2014-06-01T06:30:00+02:00", time_unit_s=3600.0)
    log = open_log(path)
    assert log.schema_version == "2" == log.config["schema_version"]
    assert log.config["start_time"] == "2014-06-01T04:30:00Z"  # canonical UTC
    start = datetime(2014, 6, 1, 4, 30, tzinfo=timezone.utc)
    want = [(start + timedelta(hours=0.1 * k) - EPOCH) // timedelta(microseconds=1) * 1000 for k in range(5)]
    assert log_times(path) == want  # dt_s = 0.1 (hours here), steps 0..4
    np.testing.assert_array_equal(log["/vehicles/state"]["step"].values, np.arange(5))


def test_no_start_time_keeps_mission_time(tmp_path):
    path = record(tmp_path / "m.mcap")
    assert log_times(path) == [round(k * 0.1 * 1e9) for k in range(5)]


@pytest.mark.skipif(not Path(RERUN).is_file(), reason="the rerun CLI of the rerun-sdk wheel is not installed")
def test_rerun_mcap_info_shows_the_start_date(tmp_path):
    path = record(tmp_path / "m.mcap", start_time="2014-06-01T00:00:00Z")
    proc = subprocess.run([RERUN, "mcap", "info", str(path)], capture_output=True, text=True, timeout=120,
                          env={"RERUN_ANALYTICS": "0", "PATH": "/usr/bin:/bin"})
    assert proc.returncode == 0, proc.stderr
    assert "2014-06-01" in proc.stdout and "1970" not in proc.stdout


@pytest.mark.parametrize("bad, msg", [
    ({"start_time": "2014-06-01T00:00:00"}, "no UTC offset"),
    ({"start_time": "yesterday"}, "not an ISO-8601"),
    ({"start_time": 5}, "ISO-8601 text"),
    ({"time_unit_s": 0}, "time_unit_s"),
    ({"time_unit_s": True}, "time_unit_s"),
])
def test_recorder_refuses_bad_time_origins(tmp_path, bad, msg):
    with pytest.raises(LogError, match=msg):
        MissionRecorder(tmp_path / "x.mcap", base_config(**bad))


def test_recipe_start_time_and_geo_origin():
    doc = tomllib.loads('start_time = 2009-08-26T03:00:00+08:00\ngeo_origin = { lat = 24.9, lon = 121.9 }\n'
                        '[dataset]\nsource = "kuroshio-front"\n')
    r = parse_recipe(doc)
    assert r.start_time == "2009-08-25T19:00:00Z"
    assert mission_time_origin(r, {"time_units": "h"}) == {"start_time": "2009-08-25T19:00:00Z",
                                                            "time_unit_s": 3600.0}
    g = mission_geo_origin(r, {}, length_units="km", extent_y=180.0)["geo_origin"]
    assert (g["lat"], g["lon"]) == (24.9, 121.9)
    assert g["lat0"] == pytest.approx(24.9 + np.degrees(90.0 / 6371.0088))
    assert mission_geo_origin(r, {}, length_units="L") == {}
    with pytest.raises(RecipeError, match="no UTC offset"):
        parse_recipe(tomllib.loads('start_time = 2014-06-01T00:00:00\n[dataset]\nsource = "chained-mass"\n'))
    with pytest.raises(RecipeError, match="geo_origin"):
        parse_recipe(tomllib.loads('geo_origin = { lat = 95, lon = 0 }\n[dataset]\nsource = "chained-mass"\n'))
    for name in ("chained-mass", "double-gyre", "kuroshio-front", "demo"):
        assert load_recipe(name).start_time is not None


def test_ensemble_time_coordinate_gives_the_start_time():
    r = parse_recipe(tomllib.loads('[dataset]\nsource = "chained-mass"\n'))
    assert r.start_time is None
    # the CF loader's attrs: time_origin from the file's first time, hours
    got = mission_time_origin(r, {"time_origin": "2011-03-01T12:00:00", "time_units": "h"})
    assert got == {"start_time": "2011-03-01T12:00:00Z", "time_unit_s": 3600.0}
    assert mission_time_origin(r, {"time_origin": "0 hours since a strange calendar", "time_units": "1"}) \
        == {"start_time": None, "time_unit_s": 1.0}


def test_cf_ensemble_file_with_dates(tmp_path):
    """A CF NetCDF ensemble with a dated time axis: its first date becomes the start time."""
    import xarray as xr

    from recorders.ensembles.loader import load_ensemble

    t = np.datetime64("2012-09-15T06:00:00") + np.arange(6) * np.timedelta64(3, "h")
    lon, lat = np.linspace(121.0, 122.0, 12), np.linspace(25.0, 25.8, 10)
    temp = 20 + np.random.default_rng(0).normal(size=(3, 6, 10, 12))
    ds = xr.Dataset({"temp": (("realization", "time", "lat", "lon"), temp, {"units": "degC"})},
                    coords={"realization": np.arange(3), "time": t,
                            "lat": ("lat", lat, {"units": "degrees_north", "standard_name": "latitude"}),
                            "lon": ("lon", lon, {"units": "degrees_east", "standard_name": "longitude"})})
    path = tmp_path / "ens.nc"
    ds.to_netcdf(path, engine="h5netcdf")
    ens = load_ensemble(path)
    r = parse_recipe(tomllib.loads(f'[dataset]\nsource = "{path}"\n'))
    got = mission_time_origin(r, ens.attrs)
    assert got == {"start_time": "2012-09-15T06:00:00Z", "time_unit_s": 3600.0}
    g = mission_geo_origin(r, ens.attrs, length_units="km")["geo_origin"]
    assert (g["lat"], g["lon"]) == (pytest.approx(25.0), pytest.approx(121.0))
    # the Foxglove export's inverse projection gives back the file's own lon/lat
    from pursuit_replay.foxglove_export import geo_of

    xy = np.stack(np.meshgrid(ens["x"].values, ens["y"].values), -1)
    la, lo = geo_of(xy, g)
    np.testing.assert_allclose(lo[0], lon, atol=1e-9)
    np.testing.assert_allclose(la[:, 0], lat, atol=1e-9)
