"""The benchmark runner (benchmarks/), the ``bench`` command that finds it, and the CLI's loud
failure when a command module is missing. Speed itself is measured by ``pursuit-replay bench``,
not here: these tests check the plumbing and that every benchmark keeps the ``run`` contract."""

from __future__ import annotations

import importlib
import inspect
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

import benchmarks
from pursuit_replay import cli
from pursuit_replay.errors import PursuitError
from recorders.commands.bench import find_benchmarks

ROOT = Path(__file__).resolve().parent.parent


def test_every_benchmark_exposes_run_quick_keyword_only():
    areas = benchmarks.discover()
    assert {"mission", "log", "ident", "projector", "gyre", "sweep"} <= set(areas)
    for area in areas:
        mod = importlib.import_module(f"benchmarks.bench_{area}")
        sig = inspect.signature(mod.run)
        assert sig.parameters["quick"].kind is inspect.Parameter.KEYWORD_ONLY, area
        assert sig.parameters["quick"].default is False, area
        assert mod.__doc__ and "__all__" in vars(mod), area


def test_no_benchmark_code_left_in_the_packages():
    for pkg in ("recorders", "pursuit_replay"):
        left = [p.name for p in (ROOT / pkg).rglob("bench*.py")
                if p.parent.name != "commands" and p.name != "bench_export.py"]
        assert left == [], left


def test_runner_formats_figures_and_reports_a_failing_area(monkeypatch):
    def fake_run(*, quick=False):
        return {"figures": [benchmarks.figure("x_per_s", "thing", 40.0, "x/s", "bare thing",
                                               200.0, target="≥ 1")]}

    def broken_run(*, quick=False):
        raise RuntimeError("boom")

    mods = {"good": type(sys)("g"), "bad": type(sys)("b")}
    mods["good"].run, mods["bad"].run = fake_run, broken_run
    monkeypatch.setattr(benchmarks, "discover", lambda: ["bad", "good"])
    monkeypatch.setattr(benchmarks, "_module", lambda area: mods[area])
    report = benchmarks.run_all(quick=True, progress=False)
    f = report["areas"]["good"]["figures"][0]
    assert f["ratio"] == pytest.approx(0.2) and f["baseline"] == 200.0
    assert report["failed"]["bad"].startswith("RuntimeError: boom")
    text = benchmarks.format_report(report)
    assert "good: thing" in text and "200.0 x/s" in text and "bad: RuntimeError: boom" in text
    json.loads(benchmarks.to_json(report))
    with pytest.raises(ValueError, match="no benchmark nope"):
        benchmarks.run_all(only=["nope"], progress=False)


def test_bench_command_finds_the_checkout_and_says_when_it_is_absent(tmp_path):
    assert find_benchmarks().__file__ == str(ROOT / "benchmarks" / "__init__.py")
    with pytest.raises(PursuitError, match="no benchmarks/ folder at .*source checkout"):
        find_benchmarks(tmp_path)


def test_bench_sweep_reports_speedup_beside_its_ceiling_and_determinism(tmp_path, monkeypatch):
    from benchmarks.bench_sweep import bench_sweep

    monkeypatch.setenv("PURSUIT_REPLAY_CACHE", str(tmp_path / "cache"))
    d = bench_sweep(instances=2, r_phi=(1.0,), controllers=("loners", "all-or-none"),
                    ceiling_work=20_000, recipe="demo")
    assert d["missions"] == 4 and d["logs_identical"] is True
    assert d["speedup"] == pytest.approx(d["sweep_1_worker_s"] / d["sweep_2_workers_s"])
    assert d["parallel_ceiling"] > 0


def test_cli_fails_loudly_when_a_command_module_is_missing(monkeypatch, capsys):
    monkeypatch.setitem(cli.COMMANDS, "ghost", "recorders.commands.no_such_module")
    assert cli.main(["--help"]) == 1
    err = capsys.readouterr().err
    assert "the 'ghost' command cannot be loaded: recorders.commands.no_such_module" in err
    assert len(err.strip().splitlines()) == 1


def test_benchmarks_run_as_a_script():
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.run([sys.executable, "-m", "benchmarks", "--only", "nope"], cwd=ROOT,
                          env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0 and "no benchmark nope" in proc.stderr


def test_log_benchmark_runs_quick_with_the_recorders_writer_options():
    """bench_log drives MissionRecorder on mcap's own Writer: every option the recorder passes
    its writer (e.g. the zstd level) must be accepted there too, or the benchmark breaks."""
    from benchmarks import bench_log

    report = bench_log.run(quick=True)
    rates = report["msgs_per_s"]
    assert rates["record"] > 0 and rates["record_mcap_writer"] > 0
