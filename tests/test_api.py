"""Tests of the public consumer API: ``pursuit_replay.open_log``, ``analyze``, ``log_status``,
``export_rrd``, the error types and the schema version.

Values are checked against the modules they come from and, for the table, against its rows
computed by hand from the per-mission errors.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import xarray as xr

import pursuit_replay as pr
from pursuit_replay import analysis, errors, replay, rerun_export, scan, schema

ROOT = Path(__file__).resolve().parent.parent
GOLDEN = ROOT / "fixtures" / "golden.mcap"


def _python(code: str) -> str:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          check=True, env=env, cwd=ROOT).stdout.strip()


def test_import_is_light_and_names_resolve_lazily():
    out = _python("import sys, pursuit_replay as pr; "
                  "print(sorted(m for m in ('xarray', 'rerun', 'pandas', 'mcap') if m in sys.modules)); "
                  "pr.open_log; print('xarray' in sys.modules, 'rerun' in sys.modules)")
    assert out.splitlines() == ["[]", "True False"]


def test_exports_are_the_modules_own_objects():
    assert pr.open_log is replay.open_log
    assert pr.analyze is analysis.analyze_logs
    assert pr.log_status is scan.log_status
    assert pr.export_rrd is rerun_export.export_rrd
    assert pr.SCHEMA_VERSION == schema.SCHEMA_VERSION
    assert pr.SUPPORTED_SCHEMA_VERSIONS == schema.SUPPORTED_SCHEMA_VERSIONS
    assert pr.SCHEMA_VERSION in pr.SUPPORTED_SCHEMA_VERSIONS
    for name in ("PursuitError", "LogError", "EnsembleError", "ProjectionError",
                 "IdentificationError", "DesignError", "RecipeError"):
        assert getattr(pr, name) is getattr(errors, name)
        assert name in pr.__all__
    assert set(pr.__all__) <= set(dir(pr))
    with pytest.raises(AttributeError, match="has no attribute 'nope'"):
        pr.nope  # noqa: B018
    assert "bench_analysis" not in analysis.__all__ and not hasattr(analysis, "bare_mcap_read")


def test_open_log_and_log_status():
    log = pr.open_log(GOLDEN)
    assert log.status == "complete" and log.n_sites == 8
    st = pr.log_status(GOLDEN)
    assert st.complete and st.config == log.config
    with pytest.raises(pr.LogError, match="not an MCAP file"):
        pr.open_log(ROOT / "fixtures" / "not_mcap.mcap")


def test_analyze_to_xarray_and_to_dataframe():
    an = pr.analyze([GOLDEN])
    ds = an.to_xarray()
    assert isinstance(ds, xr.Dataset)
    assert set(ds.dims) == {"dataset", "controller", "r_phi", "instance"}
    # the table value is the mean over sites of the per-mission normalised error (one mission)
    want = float(an.errors["normalized_rms_error"].mean("site").values.ravel()[0])
    assert float(ds["normalized_rms_error"].values.ravel()[0]) == pytest.approx(want, rel=1e-15)
    assert float(ds["mission_normalized_rms_error"].values.ravel()[0]) == pytest.approx(want, rel=1e-15)
    assert int(ds["n_missions"].values.ravel()[0]) == 1 and ds.attrs["n_left_out"] == 0
    df = an.to_dataframe()
    assert list(df.columns)[:3] == ["dataset", "controller", "channel"]
    assert len(df) == 1 and df["normalized_rms_error"].iloc[0] == pytest.approx(want, rel=1e-15)
    assert df.to_dict("records") == [{k: r[k] for k in df.columns} for r in an.to_rows()]


def test_to_dataframe_without_pandas_says_so():
    # xarray itself imports pandas, so hide it only once the table is built
    out = _python("import sys\n"
                  "import pursuit_replay as pr\n"
                  "an = pr.analyze(['fixtures/golden.mcap'])\n"
                  "sys.modules['pandas'] = None\n"
                  "an.to_xarray()\n"
                  "try:\n    an.to_dataframe()\n"
                  "except ModuleNotFoundError as e:\n    print(e)\n")
    assert out == ("Analysis.to_dataframe needs pandas, which is not installed (pip install "
                   "pandas); to_xarray() and to_rows() work without it")


def test_export_rrd_through_the_package(tmp_path):
    res = pr.export_rrd(GOLDEN, tmp_path / "g.rrd")
    assert res.path.stat().st_size > 0 and res.steps == 50
    assert np.isfinite(res.seconds)
