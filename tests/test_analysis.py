"""Tests of pursuit_replay.analysis (paper §6.2.2, Fig. 10 statistics) and `pursuit-replay analyze`.

Logs are written by recorders.recorder.MissionRecorder (and, for a log without a
mission_status record, by a tiny independent mcap producer below) with the estimate equal to
the truth plus a known deterministic offset, so every RMS is known in closed form:

* a constant offset c gives RMS c exactly;
* a sinusoid a·sin(2πk t/T + θ) sampled at t = 0..T−1 over k whole periods (0 < k < T/2)
  gives mean sin² = 1/2 exactly (Σ_t cos(4πk t/T + 2θ) = 0), so RMS a/√2.

Only float round-off separates the code from these values, hence rtol 1e-12.
"""

from __future__ import annotations

import csv
import io
import json
import math
from pathlib import Path

import numpy as np
import pytest
import xarray as xr

from pursuit_replay import analysis as an
from pursuit_replay import schema
from pursuit_replay.cli import main
from pursuit_replay.errors import LogError

from recorders import recorder
MissionRecorder = recorder.MissionRecorder

FIXTURES = Path(__file__).resolve().parent.parent / "fixtures"
N = 4
T = 40
PAPER_ALPHA = [0.7, 0.8, 0.6, 0.9]


def config(**kw):
    c = dict(
        schema_version=schema.SCHEMA_VERSION, dataset="chained-mass", instance=0,
        controller="lower-bound", channel="PC", n_sites=N, n_steps=T, dt_s=0.5,
        alpha=PAPER_ALPHA, beta=PAPER_ALPHA, r_phi=0.1, r_phi_scaled=0.1, r_q=0.01, q_q=0.01,
        mean_abs_G=1.0, identification_rms=2.0, seeds={"mission": 0}, length_units="km",
        scalar_name="phi", scalar_units="1",
    )
    c.update(kw)
    return c


def truth_of(t: int) -> np.ndarray:
    return np.sin(0.3 * t + np.arange(N)) + 0.1 * np.arange(N)


def write_log(path: Path, cfg: dict, offset, *, fail_at: int | None = None, steps: int = T) -> Path:
    """A mission with p̃ˆ(t) = p̃(t) + offset(t) (offset -> (N,) array)."""
    with MissionRecorder(path, cfg) as rec:
        for t in range(steps):
            if fail_at is not None and t == fail_at:
                raise RuntimeError("simulated divergence")
            p = truth_of(t)
            rec.write_step(t, {
                "/frontal_points/truth": {"p_tilde": p, "x": np.arange(N, dtype=float), "y": p},
                "/frontal_points/estimate": {"p_tilde_hat": p + offset(t),
                                             "p_tilde_std": np.full(N, 0.1)},
            })
    return path


def const(c):
    return lambda t: np.broadcast_to(np.asarray(c, float), (N,))


def write_without_status(path: Path, cfg: dict) -> Path:
    """An independent producer (plain mcap Writer) that finishes the file but never writes
    mission_status: what a producer that died between its last message and close leaves."""
    from mcap.writer import CompressionType, Writer

    with open(path, "wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start()
        w.add_metadata(schema.MISSION_METADATA, {k: json.dumps(v) for k, v in cfg.items()})
        ids = {}
        for topic in ("/frontal_points/truth", "/frontal_points/estimate"):
            sid = w.register_schema(schema.schema_name(topic), "jsonschema", schema.schema_bytes(topic))
            ids[topic] = w.register_channel(topic, "json", sid)
        for t in range(T):
            p = truth_of(t).tolist()
            ns = schema.step_to_ns(t, cfg["dt_s"])
            w.add_message(ids["/frontal_points/truth"], ns,
                          json.dumps({"step": t, "p_tilde": p, "x": p, "y": p}).encode(), ns)
            w.add_message(ids["/frontal_points/estimate"], ns,
                          json.dumps({"step": t, "p_tilde_hat": p, "p_tilde_std": p}).encode(), ns)
        w.finish()
    return path


# --------------------------------------------------------------------------------------------
# closed forms
# --------------------------------------------------------------------------------------------


def test_constant_offset_gives_rms_c_and_normalisation(tmp_path):
    c = np.array([0.5, -0.25, 1.0, 0.0])
    p = write_log(tmp_path / "a.mcap", config(identification_rms=2.0), const(c))
    m = an.mission_rms(p)
    assert m.reason is None and m.n_steps == T
    np.testing.assert_allclose(m.rms_error, np.abs(c), rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(m.normalized_rms_error, np.abs(c) / 2.0, rtol=1e-12, atol=1e-15)


def test_sinusoid_over_whole_periods_gives_a_over_sqrt2(tmp_path):
    a = np.array([0.3, 1.0, 2.0, 0.7])
    theta = np.array([0.0, 0.4, 1.3, 2.0])
    k = 3  # whole periods in T = 40 samples, 0 < k < T/2

    def offset(t):
        return a * np.sin(2 * np.pi * k * t / T + theta)

    m = an.mission_rms(write_log(tmp_path / "s.mcap", config(), offset))
    np.testing.assert_allclose(m.rms_error, a / math.sqrt(2), rtol=1e-12)


def test_dataset_dims_coords_and_summary_statistics(tmp_path):
    sigma = 0.5
    grid = [0.01, 0.1, 1.0]
    # instance i, noise r: constant offset c = (1 + i) * (1 + r) on every site
    for i in range(3):
        for r in grid:
            cfg = config(instance=i, r_phi_scaled=r, r_phi=3 * r, identification_rms=sigma)
            write_log(tmp_path / f"m_{i}_{r}.mcap", cfg, const((1 + i) * (1 + r)))
    res = an.analyze_logs(tmp_path)
    e = res.errors
    assert e["normalized_rms_error"].dims == ("dataset", "controller", "r_phi", "instance", "site")
    np.testing.assert_allclose(e["r_phi"].values, grid)
    assert list(e["instance"].values) == [0, 1, 2] and e.sizes["site"] == N
    s = res.summary
    from scipy import stats  # independent of the module's stdtrit

    for r in grid:
        vals = np.array([(1 + i) * (1 + r) / sigma for i in range(3)])
        row = s.sel(dataset="chained-mass", controller="lower-bound", r_phi=r)
        np.testing.assert_allclose(float(row["normalized_rms_error"]), vals.mean(), rtol=1e-12)
        np.testing.assert_allclose(float(row["std"]), vals.std(ddof=1), rtol=1e-12)
        np.testing.assert_allclose(float(row["ci95"]),
                                   stats.t.ppf(0.975, 2) * vals.std(ddof=1) / math.sqrt(3), rtol=1e-10)
        np.testing.assert_allclose(float(row["r_phi_abs"]), 3 * r, rtol=1e-12)
        assert int(row["n_missions"]) == 3
    rows = res.to_rows()
    assert len(rows) == 3
    for key in ("dataset", "controller", "r_phi_scaled", "normalized_rms_error", "n_missions", "std", "ci95"):
        assert key in rows[0]


def test_sites_averaged_before_instances(tmp_path):
    c = np.array([0.0, 1.0, 2.0, 3.0])
    write_log(tmp_path / "a.mcap", config(identification_rms=1.0), const(c))
    res = an.analyze_logs(tmp_path / "a.mcap")
    assert res.to_rows()[0]["normalized_rms_error"] == pytest.approx(c.mean(), rel=1e-12)


# --------------------------------------------------------------------------------------------
# left out, never averaged in
# --------------------------------------------------------------------------------------------


def test_failed_truncated_incomplete_duplicate_and_corrupt_are_left_out(tmp_path):
    good = write_log(tmp_path / "good.mcap", config(instance=0), const(0.2))
    with pytest.raises(RuntimeError):
        write_log(tmp_path / "failed.mcap", config(instance=1), const(50.0), fail_at=20)
    whole = write_log(tmp_path / "whole.mcap", config(instance=2), const(60.0)).read_bytes()
    (tmp_path / "whole.mcap").unlink()
    (tmp_path / "cut.mcap").write_bytes(whole[: len(whole) * 2 // 3])
    write_without_status(tmp_path / "nostatus.mcap", config(instance=3))
    (tmp_path / "sub").mkdir()
    write_log(tmp_path / "sub" / "zdup.mcap", config(instance=0), const(70.0))
    (tmp_path / "junk.mcap").write_bytes(b"not a log at all")

    res = an.analyze_logs(tmp_path)
    reasons = {Path(lo.path).name: lo.category for lo in res.left_out}
    assert reasons == {"failed.mcap": "failed", "cut.mcap": "truncated", "nostatus.mcap": "incomplete",
                       "zdup.mcap": "duplicate", "junk.mcap": "unreadable"}
    failed = next(lo for lo in res.left_out if lo.category == "failed")
    assert "simulated divergence" in failed.reason and failed.instance == 1
    assert res.n_logs == 6
    rows = res.to_rows()
    assert len(rows) == 1 and rows[0]["n_missions"] == 1
    assert rows[0]["normalized_rms_error"] == pytest.approx(0.2 / 2.0, rel=1e-12)  # only good.mcap
    text = res.to_markdown()
    for name in reasons:
        assert name in text
    assert str(good) not in {lo.path for lo in res.left_out}
    assert str(good) in next(lo.reason for lo in res.left_out if lo.category == "duplicate")


def test_fixtures_corrupt_wrong_version_and_not_mcap_are_unreadable():
    res = an.analyze_logs(FIXTURES)
    reasons = {Path(lo.path).name: lo.category for lo in res.left_out}
    assert reasons == {"corrupt.mcap": "unreadable", "not_mcap.mcap": "unreadable",
                       "wrong_version.mcap": "unreadable", "truncated.mcap": "truncated"}
    assert "999" in next(lo.reason for lo in res.left_out if "wrong_version" in lo.path)
    assert "CRC" in next(lo.reason for lo in res.left_out if "corrupt" in lo.path)


def test_no_usable_log_and_missing_path_raise(tmp_path):
    (tmp_path / "junk.mcap").write_bytes(b"junk")
    with pytest.raises(LogError, match="none of the 1 logs is usable"):
        an.analyze_logs(tmp_path)
    with pytest.raises(LogError, match="no such file"):
        an.analyze_logs(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(LogError, match="no \\*.mcap"):
        an.analyze_logs(tmp_path / "empty")


def test_options_are_keyword_only_and_checked(tmp_path):
    p = write_log(tmp_path / "a.mcap", config(), const(0.1))
    with pytest.raises(TypeError):
        an.analyze_logs(p, 2)  # type: ignore[misc]
    with pytest.raises(TypeError):
        an.analyze_logs(p, wokers=2)  # type: ignore[call-arg]
    with pytest.raises(ValueError, match="workers"):
        an.analyze_logs(p, workers=0)
    with pytest.raises(ValueError, match="reader"):
        an.analyze_logs(p, reader="slow")  # type: ignore[arg-type]


# --------------------------------------------------------------------------------------------
# golden log, independent readers
# --------------------------------------------------------------------------------------------


def _rms_with_plain_mcap(path: Path) -> tuple[np.ndarray, float]:
    """Independent computation: mcap's own reader, json.loads, numpy."""
    from mcap.reader import make_reader

    cols: dict[str, dict[int, list]] = {"/frontal_points/truth": {}, "/frontal_points/estimate": {}}
    with open(path, "rb") as f:
        reader = make_reader(f)
        for _s, ch, m in reader.iter_messages(topics=list(cols)):
            msg = json.loads(m.data)
            key = "p_tilde" if ch.topic.endswith("truth") else "p_tilde_hat"
            cols[ch.topic][msg["step"]] = msg[key]
        meta = {r.name: r.metadata for r in reader.iter_metadata()}
    steps = sorted(cols["/frontal_points/truth"])
    tr = np.array([cols["/frontal_points/truth"][s] for s in steps], float)
    es = np.array([cols["/frontal_points/estimate"][s] for s in steps], float)
    return np.sqrt(np.mean((es - tr) ** 2, axis=0)), float(json.loads(meta["mission"]["identification_rms"]))


def test_golden_log_matches_an_independent_computation():
    golden = FIXTURES / "golden.mcap"
    expected, sigma = _rms_with_plain_mcap(golden)
    m = an.mission_rms(golden)
    np.testing.assert_allclose(m.rms_error, expected, rtol=1e-12)
    res = an.analyze_logs(golden)
    assert res.to_rows()[0]["normalized_rms_error"] == pytest.approx(expected.mean() / sigma, rel=1e-12)
    assert res.n_messages == sum(1 for _ in _all_messages(golden))


def _all_messages(path: Path):
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        yield from make_reader(f).iter_messages()


def test_fast_reader_replay_reader_and_workers_agree(tmp_path):
    for i in range(2):
        for ctrl in ("loners", "all-or-none"):
            write_log(tmp_path / f"{ctrl}_{i}.mcap", config(instance=i, controller=ctrl, channel="IL"),
                      lambda t, i=i: 0.1 * (1 + i) * np.cos(0.2 * t + np.arange(N)))
    fast = an.analyze_logs(tmp_path)
    slow = an.analyze_logs(tmp_path, reader="replay")
    par = an.analyze_logs(tmp_path, workers=2)
    xr.testing.assert_identical(fast.errors, slow.errors)
    xr.testing.assert_identical(fast.errors, par.errors)
    xr.testing.assert_identical(fast.summary, slow.summary)
    golden = FIXTURES / "golden.mcap"
    a, b = an.read_log_arrays(golden, tuple(schema.TOPICS)), an._read_with_replay(golden, tuple(schema.TOPICS))
    for topic in schema.TOPICS:
        for name, v in a.arrays[topic].items():
            np.testing.assert_array_equal(v, b.arrays[topic][name], err_msg=f"{topic} {name}")
    assert (a.status, a.truncated, a.steps_recorded, a.config) == (b.status, b.truncated, b.steps_recorded, b.config)
    # a cut log read partially: the same complete messages as the contract's reader keeps
    cut = FIXTURES / "truncated.mcap"
    a = an.read_log_arrays(cut, tuple(schema.TOPICS), partial=True, require=False)
    import warnings

    from pursuit_replay.replay import open_log

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        log = open_log(cut)
    assert a.truncated and log.truncated
    assert {t: v["step"].size for t, v in a.arrays.items()} == log.message_counts
    assert a.message_count == sum(log.message_counts.values())


def test_controller_under_two_channels_is_split(tmp_path):
    write_log(tmp_path / "a.mcap", config(controller="naive", channel="IL"), const(0.1))
    write_log(tmp_path / "b.mcap", config(controller="naive", channel="TL"), const(0.3))
    res = an.analyze_logs(tmp_path)
    assert list(res.errors["controller"].values) == ["naive (IL)", "naive (TL)"]
    assert list(res.errors["channel"].values) == ["IL", "TL"]


# --------------------------------------------------------------------------------------------
# crossovers
# --------------------------------------------------------------------------------------------


def test_crossover_on_a_constructed_sweep(tmp_path):
    # normalised errors (σ_id = 2): all-or-none ε = 0.35 − 0.1 log10 r, loners ε = 0.3 + 0.05 log10 r.
    # d = ε_aon − ε_loners = 0.05 − 0.15 log10 r is linear in log10 r, so interpolation on the
    # log grid is exact: d = 0 at log10 r* = 1/3, r* = 10^(1/3); ε there = 0.3 + 0.05/3.
    sigma = 2.0
    grid = [0.01, 0.1, 1.0, 10.0]
    for r in grid:
        x = math.log10(r)
        for ctrl, eps in (("all-or-none", 0.35 - 0.1 * x), ("loners", 0.3 + 0.05 * x)):
            write_log(tmp_path / f"{ctrl}_{r}.mcap",
                      config(controller=ctrl, channel="IL", r_phi_scaled=r, identification_rms=sigma),
                      const(eps * sigma))
    res = an.analyze_logs(tmp_path)
    assert len(res.crossovers) == 1
    c = res.crossovers[0]
    assert (c.dataset, c.better_above, c.better_below) == ("chained-mass", "all-or-none", "loners")
    assert c.r_phi_scaled == pytest.approx(10 ** (1 / 3), rel=1e-10)
    assert c.normalized_rms_error == pytest.approx(0.3 + 0.05 / 3, rel=1e-10)
    assert (c.r_lo, c.r_hi) == (pytest.approx(1.0), pytest.approx(10.0))
    assert c.main
    assert "all-or-none beats loners above" in res.crossover_text()
    rows = json.loads(res.to_json())
    cross = [r for r in rows if r["kind"] == "crossover"]
    assert len(cross) == 1 and cross[0]["controller"] == "all-or-none" and cross[0]["other"] == "loners"
    assert cross[0]["r_phi_scaled"] == pytest.approx(10 ** (1 / 3), rel=1e-10)


def _summary(r, curves: dict[str, list[float]]) -> xr.Dataset:
    ctrls = list(curves)
    e = np.array([curves[c] for c in ctrls], float)[None]
    return xr.Dataset(
        {"normalized_rms_error": (("dataset", "controller", "r_phi"), e),
         "n_missions": (("dataset", "controller", "r_phi"), np.full(e.shape, 5))},
        coords={"dataset": ["d"], "controller": ctrls, "r_phi": np.asarray(r, float)},
    )


def test_find_crossovers_interpolates_in_log_r_and_handles_zeros_and_gaps():
    # d = a − b at x = log10 r: [1, −3] -> x* = 0 + 1·1/(1+3) = 0.25 (log interpolation, not r).
    s = _summary([1.0, 10.0], {"a": [2.0, 1.0], "b": [1.0, 4.0]})
    (c,) = an.find_crossovers(s)
    assert c.r_phi_scaled == pytest.approx(10 ** 0.25, rel=1e-12)
    assert (c.better_above, c.better_below) == ("a", "b")
    assert c.normalized_rms_error == pytest.approx(2.0 - 0.25, rel=1e-12)
    # a touch (d = 0 without a sign change) is not a crossing
    s = _summary([0.1, 1.0, 10.0], {"a": [2.0, 1.0, 2.0], "b": [1.0, 1.0, 1.0]})
    assert an.find_crossovers(s) == []
    # a run of zeros between opposite signs: the crossing sits in the middle of the run
    s = _summary([0.01, 0.1, 1.0, 10.0], {"a": [2.0, 1.0, 1.0, 0.0], "b": [1.0, 1.0, 1.0, 1.0]})
    (c,) = an.find_crossovers(s)
    assert c.r_phi_scaled == pytest.approx(10 ** -0.5, rel=1e-12)
    # a grid point missing for one controller is skipped, the crossing found across the gap
    s = _summary([0.01, 0.1, 1.0], {"a": [1.0, np.nan, 0.0], "b": [0.5, 0.5, 0.5]})
    (c,) = an.find_crossovers(s)
    assert c.r_phi_scaled == pytest.approx(10 ** -1, rel=1e-12)


# --------------------------------------------------------------------------------------------
# command line
# --------------------------------------------------------------------------------------------


@pytest.fixture()
def sweep_dir(tmp_path):
    for r in (0.1, 1.0):
        for ctrl, c in (("lower-bound", 0.1), ("loners", 0.4 if r > 0.5 else 0.2),
                        ("all-or-none", 0.3)):
            write_log(tmp_path / f"{ctrl}_{r}.mcap", config(controller=ctrl, r_phi_scaled=r), const(c))
    with pytest.raises(RuntimeError):
        write_log(tmp_path / "failed.mcap", config(controller="naive"), const(1.0), fail_at=3)
    return tmp_path


def test_cli_json(sweep_dir, capsys):
    assert main(["analyze", str(sweep_dir), "--json"]) == 0
    out = capsys.readouterr()
    rows = json.loads(out.out)
    assert isinstance(rows, list)
    summary = [r for r in rows if r["kind"] == "summary"]
    assert len(summary) == 6
    for r in summary:
        assert {"dataset", "controller", "r_phi_scaled", "normalized_rms_error", "n_missions"} <= r.keys()
    lb = next(r for r in summary if r["controller"] == "lower-bound" and r["r_phi_scaled"] == 0.1)
    assert lb["normalized_rms_error"] == pytest.approx(0.05, rel=1e-12) and lb["n_missions"] == 1
    assert [r["category"] for r in rows if r["kind"] == "left_out"] == ["failed"]
    cross = [r for r in rows if r["kind"] == "crossover"]
    assert [(c["controller"], c["other"]) for c in cross] == [("all-or-none", "loners")]
    assert "1 of 7 logs left out" in out.err


def test_cli_csv_and_markdown(sweep_dir, capsys):
    assert main(["analyze", str(sweep_dir), "--csv"]) == 0
    out = capsys.readouterr()
    table = list(csv.DictReader(io.StringIO(out.out)))
    assert len(table) == 6 and float(table[0]["normalized_rms_error"]) > 0
    assert "failed.mcap" in out.err and "all-or-none beats loners" in out.err
    assert main(["analyze", str(sweep_dir)]) == 0
    md = capsys.readouterr().out
    assert md.startswith("| dataset | controller |")
    assert md.count("\n| chained-mass |") == 6
    assert "all-or-none beats loners above" in md and "failed.mcap: failed" in md


def test_cli_bad_input_exits_2(tmp_path, capsys):
    assert main(["analyze", str(tmp_path / "missing")]) == 2
    assert "no such file" in capsys.readouterr().err


def test_crossover_flags_differences_within_the_intervals():
    # d = [0.3, −0.3]; combined half width √(ci_a² + ci_b²) = √0.02 ≈ 0.141 < 0.3: clear.
    s = _summary([0.1, 1.0], {"a": [1.3, 0.7], "b": [1.0, 1.0]})
    s["ci95"] = xr.full_like(s["normalized_rms_error"], 0.1)
    (c,) = an.find_crossovers(s)
    assert c.clear is True
    s["ci95"] = xr.full_like(s["normalized_rms_error"], 0.25)  # √0.125 ≈ 0.354 > 0.3
    (c,) = an.find_crossovers(s)
    assert c.clear is False and "may be noise" in c.describe()
    # a crossing close to a grid point (d = 0.01 there) is still clear when the curves are
    # well apart further out on that side: d = [0.5, 0.01, −0.5], half width 0.141
    s = _summary([0.01, 0.1, 1.0], {"a": [1.5, 1.01, 0.5], "b": [1.0, 1.0, 1.0]})
    s["ci95"] = xr.full_like(s["normalized_rms_error"], 0.1)
    (c,) = an.find_crossovers(s)
    assert c.clear is True and (c.r_lo, c.r_hi) == (pytest.approx(0.1), pytest.approx(1.0))
