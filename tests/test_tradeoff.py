"""Deployment trade-off studies (§7): axes, validation, per-vehicle R_φ, records and theory.

Theory checked here:

* with perfect links (α = β = 1) the lossy controllers are Lower Bound: the same filter (no
  packet is lost, so the missed-measurement and Garone adjustments vanish) and the same gains
  (the modified Riccati equations with ᾱ = 1 are the LQR Riccati equation), hence the same
  estimates to round-off on the same noise streams;
* with perfect links coupling can only help: Lower Bound's expected error is at most Loners'
  (the coupled Kalman filter is the best linear estimator for the coupled model, of which the
  local one is a restriction); tested per grid point by a paired one-sided t bound over
  instances (common random numbers), Bonferroni-corrected;
* a heterogeneous fleet's R_φ = diag(r_φ m_j) is what the sensors draw (a χ² interval per
  vehicle) and what the filter assumes (a decoupled design's per-site blocks equal the scalar
  designs at r_φ m_j).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import xarray as xr
from scipy import stats
from scipy.linalg import block_diag, solve_discrete_are

from pursuit_replay.analysis import read_estimates, read_log_arrays
from pursuit_replay.cli import main
from pursuit_replay.errors import RecipeError
from pursuit_replay.tradeoff import (
    StudyAnalysis,
    _communication,
    _group,
    _crossings,
    _equal_cost,
    _vehicles,
    analyze_study,
)
from recorders.controllers import design_controller
from recorders.estimators import integrated_system, frontal_point_model
from recorders.recipes import PAPER_ALPHA, PAPER_BETA
from recorders.tradeoff import (
    check_front_capacity,
    load_study,
    parse_axis_option,
    parse_sensor_mix,
    parse_study,
    run_study,
    sensor_mix_label,
)
from recorders.vehicles import integrator_vehicle, make_fleet

import tomllib

TINY = """
name = "chained-mass"
seed = 7
n_sites = 8
controllers = ["loners", "naive", "all-or-none", "mixed-loss", "lower-bound"]
[dataset]
source = "chained-mass"
members = 31
steps = 176
seed = 0
[split]
identification = 25
simulation = 6
[noise]
r_phi = [0.1, 3.0]
[tradeoff.axes]
link_quality = [1.0]
r_phi_multipliers = [1.0, "4x0.1 + 4x4"]
[tradeoff.cost]
vehicle = 4.0
sensor = [[0.1, 1.6], [1.0, 1.0], [4.0, 0.4]]
"""


def _study(text: str = TINY, **kw):
    return parse_study(tomllib.loads(text), origin="tiny.toml", **kw)


# --------------------------------------------------------------------------------------------
# Axes and validation (nothing runs)
# --------------------------------------------------------------------------------------------


def test_link_quality_scales_alpha_beta_toward_one():
    st = _study(TINY.replace("link_quality = [1.0]", "link_quality = [0.0, 0.5, 1.0]"))
    by_q = {p.link_quality: p.recipe.channel for p in st.points if "4x" not in p.id}
    a0, b0 = np.array(PAPER_ALPHA), np.array(PAPER_BETA)
    np.testing.assert_array_equal(by_q[0.0].alpha, a0)
    np.testing.assert_array_equal(by_q[0.0].beta, b0)
    np.testing.assert_allclose(by_q[0.5].alpha, 1 - 0.5 * (1 - a0), rtol=0, atol=1e-12)
    np.testing.assert_allclose(by_q[0.5].beta, 1 - 0.5 * (1 - b0), rtol=0, atol=1e-12)
    assert by_q[1.0].alpha == (1.0,) * 8 and by_q[1.0].beta == (1.0,) * 8


def test_uniform_link_mode_sets_every_probability():
    st = _study(TINY.replace("[tradeoff.axes]", "[tradeoff]\nlink_mode = \"uniform\"\n"
                             "[tradeoff.axes]").replace("link_quality = [1.0]",
                                                        "link_quality = [0.6]"))
    for p in st.points:
        assert p.recipe.channel.alpha == (0.6,) * 8 == p.recipe.channel.beta
        assert p.config_keys()["link_mode"] == "uniform"


def test_grid_points_config_keys_and_costs():
    st = _study()
    assert st.axis_names == ("link_quality", "r_phi_multipliers")
    assert len(st.points) == 2 and len(st.tasks()) == 2 * 2 * 5 * 6
    mixed = next(p for p in st.points if "4x" in p.id)
    keys = mixed.config_keys()
    assert keys["axes"] == ["link_quality", "r_phi_multipliers"]
    assert keys["r_phi_multipliers"] == [0.1] * 4 + [4.0] * 4
    assert keys["fleet"] == "4×0.1 + 4×4" and keys["n_sites"] == 8
    # N·vehicle + Σ sensor: 8·4 + 4·1.6 + 4·0.4 = 40 = 8·4 + 8·1.0
    assert all(math.isclose(p.fleet_cost, 40.0) for p in st.points)
    # every task's log goes to its point's folder, and names are unique
    names = [t.filename for t in st.tasks()]
    assert len(set(names)) == len(names) and all(n.startswith(("link_quality-1_",)) for n in names)


def test_sensor_mix_parsing_and_labels():
    assert parse_sensor_mix("2x0.25 + 6×4", where="t") == (0.25,) * 2 + (4.0,) * 6
    assert parse_sensor_mix(0.5, where="t") == 0.5
    assert sensor_mix_label((0.25, 0.25, 4.0, 4.0, 4.0, 4.0, 4.0, 4.0)) == "2×0.25 + 6×4"
    name, values = parse_axis_option("r_phi_multipliers=1,4x0.1+4x4")
    assert name == "r_phi_multipliers" and values == [1.0, (0.1,) * 4 + (4.0,) * 4]
    assert parse_axis_option("n_sites=4,6") == ("n_sites", [4, 6])


@pytest.mark.parametrize("change, words", [
    (("link_quality = [1.0]", "link_quality = [0.5, 1.5]"), "outside [0, 1]"),
    (("r_phi_multipliers = [1.0, \"4x0.1 + 4x4\"]", "r_phi_multipliers = [[1.0, 2.0, 3.0]]"),
     "has 3 values but n_sites = 8"),
    (("link_quality = [1.0]", "link_quality = [1.0]\nn_sites = [6, 8]"), "exactly 8 masses"),
    (("link_quality = [1.0]", "link_quality = [1.0]\nburst_length = [4.0]"),
     "only by the Gilbert–Elliott channel"),
    (("link_quality = [1.0]", "link_quality = [1.0]\nr_q = [nan]"), "finite number"),
    (("r_phi_multipliers = [1.0, \"4x0.1 + 4x4\"]", "r_phi_multipliers = [1.0, 0.5]"),
     "no sensor cost for multiplier(s) 0.5"),
    (("link_quality = [1.0]", "link_qualty = [1.0]"), "did you mean 'link_quality'"),
])
def test_invalid_combinations_are_refused_with_the_reason(change, words):
    with pytest.raises(RecipeError) as err:
        _study(TINY.replace(*change))
    assert words in str(err.value)


def test_alpha_beyond_one_at_a_point_is_refused_by_the_recipe_rules():
    # uniform mode with q outside [0, 1] never gets that far; a bad recipe α is caught per point
    bad = TINY.replace("[noise]", "[channel]\nalpha = [1.2, 0.8, 0.6, 0.9, 0.7, 0.8, 0.6, 0.9]\n"
                       "[noise]")
    with pytest.raises(RecipeError, match=r"outside \[0, 1\]"):
        _study(bad)


def test_n_sites_axis_sets_order_2n_and_cycles_alpha_beta(tmp_path):
    st = load_study("tradeoff-kuroshio-front", axes=[("n_sites", [4, 10])])
    by_n = {p.recipe.n_sites: p.recipe for p in st.points}
    assert by_n[4].identification.order == 8 and by_n[10].identification.order == 20
    assert by_n[10].channel.alpha == tuple(np.resize(PAPER_ALPHA, 10))
    assert by_n[4].channel.beta == PAPER_BETA[:4]


def test_front_capacity_rule_is_twice_p3b_radius():
    """Sites on a straight front spaced d apart: refused exactly when d < 2r = 4 cells."""
    h = 4.5
    grid = xr.Dataset(coords={"x": np.arange(60) * h, "y": np.arange(40) * h})

    def sset(d, n=6):
        p = np.zeros((5, n, 2))
        p[:, :, 0] = np.arange(n) * d
        return SimpleNamespace(source=grid, p_bar=p, length_units="km")

    assert check_front_capacity(sset(4 * h)) is None
    why = check_front_capacity(sset(4 * h - 0.01))
    assert why is not None and "closer than 2r = 18 km" in why
    # L ≈ N/(N−1) Σ gaps = 6/5 · 5 · 17.99 = 107.94 km holds floor(107.94 / 18) = 5 sites
    assert "holds at most 5 sites" in why
    assert check_front_capacity(SimpleNamespace(source=None, p_bar=np.zeros((3, 8, 2)))) is None


def test_command_line_refuses_bad_axes_in_one_line(tmp_path, capsys):
    rc = main(["tradeoff", "tradeoff-chained-mass", "--axis", "link_quality=0.5,2",
               "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "outside [0, 1]" in err[0]
    assert not (tmp_path / "o").exists()  # refused before anything ran
    rc = main(["tradeoff", "tradeoff-chained-mass", "--axis", "fleet=1", "--out",
               str(tmp_path / "o")])
    assert rc == 2 and "unknown axis 'fleet'" in capsys.readouterr().err


def test_built_in_studies_validate():
    cm = load_study("tradeoff-chained-mass")
    assert cm.axis_names == ("link_quality", "r_phi_multipliers")
    assert {round(p.fleet_cost, 9) for p in cm.points} == {40.0}
    kf = load_study("tradeoff-kuroshio-front")
    assert kf.axis_names == ("n_sites", "r_phi_multipliers")
    costs = {(p.recipe.n_sites, p.fleet): p.fleet_cost for p in kf.points}
    assert costs[(4, "4×0.25")] == costs[(8, "8×1")] == 8.0  # four good cost eight cheap


# --------------------------------------------------------------------------------------------
# Per-vehicle R_φ in the designs
# --------------------------------------------------------------------------------------------


def _local_model(n=4):
    blk = [np.array([[1.5, 1.0], [-0.8, 0.0]])] * n
    return SimpleNamespace(A=block_diag(*blk), K=block_diag(*[np.array([[1.5], [-0.8]])] * n),
                           C=block_diag(*[np.array([[1.0, 0.0]])] * n), Re=0.05 * np.eye(n))


def test_vector_r_phi_is_diagonal_and_equal_entries_match_the_scalar_bit_for_bit():
    fp = frontal_point_model(_local_model())
    fleet = make_fleet(integrator_vehicle(), 4)
    G = np.array([1.0, 2.0, 0.5, 1.5])
    r = np.array([0.01, 0.02, 0.3, 4.0])
    s = integrated_system(fp, fleet, G=G, r_phi=r)
    np.testing.assert_array_equal(s.R[:4, :4], G[:, None] * fp.Rv * G[None, :] + np.diag(r))
    same = integrated_system(fp, fleet, G=G, r_phi=np.full(4, 0.2))
    scalar = integrated_system(fp, fleet, G=G, r_phi=0.2)
    np.testing.assert_array_equal(same.R, scalar.R)
    with pytest.raises(Exception, match="one per vehicle"):
        integrated_system(fp, fleet, G=G, r_phi=np.ones(3))


def test_heterogeneous_loners_design_is_the_scalar_designs_site_by_site():
    """Loners' model is decoupled: site j's filter depends on r_φ,j only, so each diagonal
    block of the heterogeneous design equals the homogeneous design at r_φ,j (and the DARE
    solution of scipy for the stacked system)."""
    model = _local_model()
    G = np.array([1.0, 2.0, 0.5, 1.5])
    r = np.array([0.01, 0.05, 0.3, 2.0])
    het = design_controller("loners", model=model, local_model=model, G=G, r_phi=r)
    n_p = 8
    for j in range(4):
        hom = design_controller("loners", model=model, local_model=model, G=G, r_phi=float(r[j]))
        blk = slice(2 * j, 2 * j + 2)
        np.testing.assert_allclose(het.P_est[blk, blk], hom.P_est[blk, blk], rtol=1e-9, atol=1e-12)
        q = n_p + j  # the vehicle state
        np.testing.assert_allclose(het.P_est[q, q], hom.P_est[q, q], rtol=1e-9, atol=1e-12)
    s = het.system
    P = solve_discrete_are(s.A.T, s.H.T, s.Q, s.R, s=s.S)
    np.testing.assert_allclose(het.P_est, P, rtol=1e-8, atol=1e-12)


# --------------------------------------------------------------------------------------------
# Recorded studies
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("tradeoff")
    st = _study()
    out = root / "logs"
    res = run_study(st, out_dir=out, progress=False, in_process=True)
    assert (res.n_tasks, res.n_recorded, res.failures) == (120, 120, ())
    return {"study": st, "out": out, "result": res}


def test_every_log_carries_its_point(tiny):
    st = tiny["study"]
    for p in st.points:
        log = next((tiny["out"] / p.id).rglob("*.mcap"))
        cfg = read_log_arrays(log, (), messages=False).config
        for k, v in p.config_keys().items():
            assert cfg[k] == v, k
        assert cfg["alpha"] == [1.0] * 8 and cfg["beta"] == [1.0] * 8


def test_sensor_noise_per_vehicle_is_r_phi_times_m(tiny):
    """ν^φ_j = z^φ_j − G_j (q̃_j − p̃_j) on the chained mass's linear ramp: its sample variance
    over T = 176 steps and 6 instances lies in the 99.9 % χ² interval of r_φ m_j, per vehicle."""
    from pursuit_replay.replay import open_log

    st = tiny["study"]
    mixed = next(p for p in st.points if "4x" in p.id)
    folder = tiny["out"] / mixed.id / "chained-mass" / "loners" / "rphi-3"
    nus, r_phi = [], None
    for log in sorted(folder.glob("*.mcap")):
        m = open_log(log)
        r_phi = m.config["r_phi"]
        G = m["/frontal_points/reference"]["G"].values
        z = m["/vehicles/measurement"]["z_phi"].values
        q = m["/vehicles/state"]["q_tilde"].values
        p = m["/frontal_points/truth"]["p_tilde"].values
        nus.append(z - G * (q - p))
    nu = np.concatenate(nus)
    dof = nu.shape[0]
    expected = r_phi * np.asarray(mixed.r_phi_multipliers)
    lo = stats.chi2.ppf(0.0005, dof) / dof
    hi = stats.chi2.ppf(0.9995, dof) / dof
    ratio = np.mean(nu**2, axis=0) / expected  # the noise has mean zero
    assert np.all((lo < ratio) & (ratio < hi)), ratio


def test_perfect_links_make_the_lossy_controllers_lower_bound(tiny):
    """α = β = 1: naive, all-or-none and mixed-loss estimate exactly as Lower Bound (same
    filter, same gains), up to the round-off of the iterated modified Riccati solutions: Naïve
    bit for bit (its design is Lower Bound's), the others to round-off."""
    out = tiny["out"]
    worst = 0.0
    for lb in sorted(out.rglob("lower-bound/*/*.mcap")):
        ref = read_estimates(lb)["p_tilde_hat"].values
        scale = float(np.max(np.abs(ref)))
        for c in ("naive", "all-or-none", "mixed-loss"):
            other = Path(str(lb).replace("/lower-bound/", f"/{c}/"))
            est = read_estimates(other)["p_tilde_hat"].values
            if c == "naive":
                np.testing.assert_array_equal(est, ref)
            worst = max(worst, float(np.max(np.abs(est - ref))) / scale)
    # measured ~3e-16; a few thousand ulp allow round-off accumulated over 176 steps
    assert worst < 1e-12, worst


def test_with_perfect_links_coupling_only_helps(tiny):
    """Lower Bound ≤ Loners at every point: the paired mean difference (LB − Loners) over the
    instances stays below its one-sided 99 % t bound (Bonferroni over the points)."""
    out = tiny["out"]
    sa = analyze_study(out)
    groups = {}
    for lb in sorted(out.rglob("lower-bound/*/*.mcap")):
        lo = Path(str(lb).replace("/lower-bound/", "/loners/"))
        e = [np.mean(_mission_error(p)) for p in (lb, lo)]
        groups.setdefault(lb.parent, []).append(e[0] - e[1])
    k = len(groups)
    assert k == 4
    for where, d in groups.items():
        d = np.asarray(d)
        n = d.size
        bound = stats.t.ppf(1 - 0.01 / k, n - 1) * d.std(ddof=1) / math.sqrt(n)
        assert d.mean() <= bound, (where, d.mean(), bound)
    # and the analysis agrees in words: communication pays at every noise level
    assert "communicating pays at every noise level" in sa.answers_text()


def _mission_error(path):
    from pursuit_replay.analysis import mission_rms

    return mission_rms(path).normalized_rms_error


def test_resume_keeps_every_complete_log(tiny):
    st = tiny["study"]
    before = {p: p.stat().st_mtime_ns for p in tiny["out"].rglob("*.mcap")}
    res = run_study(st, out_dir=tiny["out"], progress=False, in_process=True)
    assert (res.n_kept, res.n_recorded) == (120, 0)
    assert {p: p.stat().st_mtime_ns for p in tiny["out"].rglob("*.mcap")} == before


def test_analysis_by_axis_json_csv_and_pooling(tiny, capsys, tmp_path):
    out = tiny["out"]
    plots = tmp_path / "plots"
    rc = main(["analyze", str(out), "--json", "--no-progress", "--plots", str(plots)])
    rows = json.loads(capsys.readouterr().out)
    assert rc == 0
    summary = [r for r in rows if r["kind"] == "summary"]
    assert len(summary) == 2 * 5 * 2
    assert all(r["link_quality"] == 1.0 and r["n_missions"] == 6 for r in summary)
    assert {tuple(r["r_phi_multipliers"]) for r in summary} == {(1.0,) * 8, (0.1,) * 4 + (4.0,) * 4}
    # 95 % interval: t_{0.975, 5} s / √6 from the per-mission errors
    r0 = summary[0]
    assert r0["ci95"] == pytest.approx(stats.t.ppf(0.975, 5) * r0["std"] / math.sqrt(6))
    assert any(r["kind"] == "equal_cost" for r in rows)
    # --by link_quality pools the two fleets: twice the missions per row
    rc = main(["analyze", str(out), "--csv", "--by", "link_quality", "--no-progress"])
    text = capsys.readouterr().out.splitlines()
    assert rc == 0 and text[0].startswith("dataset,controller,channel,r_phi_scaled,link_quality,")
    assert all(line.split(",")[8] == "12" for line in text[1:])
    rc = main(["analyze", str(out), "--by", "fleet_size"])
    assert rc == 2 and "axes found: link_quality, r_phi_multipliers" in capsys.readouterr().err
    pngs = sorted(p.name for p in plots.glob("*.png"))
    assert "tradeoff-communication.png" in pngs and "tradeoff-equal-cost.png" in pngs
    assert all((plots / p).stat().st_size > 10_000 for p in pngs)


# --------------------------------------------------------------------------------------------
# The deployment answers on rows with known values
# --------------------------------------------------------------------------------------------


def _row(controller, r, err, ci=0.001, **axes):
    return {"kind": "summary", "dataset": "d", "controller": controller, "channel": "",
            "r_phi_scaled": r, "normalized_rms_error": err, "std": None, "ci95": ci,
            "n_missions": 10, "fleet": axes.pop("fleet", None),
            "fleet_cost": axes.pop("fleet_cost", None), "pooled": [], "length_units": "km",
            **axes}


def test_communication_crossover_is_the_log_linear_zero():
    """Loners − best lossy = log10(r) − log10(r*) on the grid: the crossing is r* exactly."""
    r = np.array([0.01, 0.1, 1.0, 10.0])
    rstar = 0.5
    rows = []
    for q in (0.0, 1.0):
        for rv in r:
            gap = math.log10(rv) - math.log10(rstar) + q * 10  # q = 1: always positive
            rows += [_row("loners", rv, 1.0, link_quality=q),
                     _row("all-or-none", rv, 1.0 - gap, link_quality=q),
                     _row("naive", rv, 1.0 - gap + 0.1, link_quality=q)]
    cells = _communication(rows, ["link_quality"])
    assert len(cells) == 8 and {c.best for c in cells} == {"all-or-none"}
    line0 = sorted((c for c in cells if c.link_quality == 0.0), key=lambda c: c.r_phi_scaled)
    xs = _crossings(np.array([c.r_phi_scaled for c in line0]), np.array([c.benefit for c in line0]))
    assert len(xs) == 1 and xs[0][1] is True and xs[0][0] == pytest.approx(rstar, rel=1e-12)
    sa = StudyAnalysis(tuple(rows), ("link_quality",), ("link_quality",), (), 80, None,
                       tuple(cells), (), ())
    text = sa.answers_text()
    assert "communication pays above Rφ/mean(|G|)² ≈ 0.5" in text
    assert "link quality 1: communicating pays at every noise level" in text


def test_vehicles_needed_and_equal_cost_answers():
    rows = []
    for n, e, ci in ((4, 0.30, 0.02), (6, 0.22, 0.03), (8, 0.19, 0.02), (10, 0.15, 0.01)):
        rows.append(_row("lower-bound", 1.0, e, ci, n_sites=n, r_phi_multipliers=[1.0] * n,
                         fleet=f"{n}×1", fleet_cost=float(n)))
    rows.append(_row("lower-bound", 1.0, 0.25, 0.01, n_sites=4, r_phi_multipliers=[0.25] * 4,
                     fleet="4×0.25", fleet_cost=8.0))
    need = _vehicles(rows, ["n_sites", "r_phi_multipliers"], 0.2)
    cheap = next(v for v in need if v.group == (("r_phi_multipliers", 1.0),))
    assert (cheap.n_mean, cheap.n_sure) == (8, 10)  # 0.19 ≤ 0.2 but 0.19 + 0.02 > 0.2
    good = next(v for v in need if v.group == (("r_phi_multipliers", 0.25),))
    assert (good.n_mean, good.n_sure) == (None, None)
    eq = _equal_cost(rows, ["n_sites", "r_phi_multipliers"])
    assert len(eq) == 1 and eq[0].cost == 8.0 and eq[0].best == "8×1"


# --------------------------------------------------------------------------------------------
# The engines: a process pool and Dask write what the calling process writes
# --------------------------------------------------------------------------------------------

SMALL = dict(instances=2, controllers=["loners", "all-or-none"], r_phi=[1.0])


def _small_study():
    return _study(TINY.replace('r_phi_multipliers = [1.0, "4x0.1 + 4x4"]',
                               'r_phi_multipliers = ["4x0.1 + 4x4"]'), **SMALL)


def _bytes(folder):
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*.mcap"))}


def test_process_pool_writes_the_same_logs_as_the_calling_process(tmp_path):
    st = _small_study()
    here = run_study(st, out_dir=tmp_path / "here", progress=False, in_process=True)
    pool = run_study(st, out_dir=tmp_path / "pool", workers=2, progress=False)
    assert here.n_recorded == pool.n_recorded == 4 and not pool.failures
    assert _bytes(tmp_path / "here") == _bytes(tmp_path / "pool")


def test_dask_records_the_same_missions(tmp_path):
    distributed = pytest.importorskip("distributed")
    st = _small_study()
    run_study(st, out_dir=tmp_path / "here", progress=False, in_process=True)
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=False,
                                  dashboard_address=":0") as cluster:
        res = run_study(st, out_dir=tmp_path / "dask", scheduler=cluster.scheduler_address,
                        progress=False)
    assert res.n_recorded == 4 and not res.failures
    a, b = _bytes(tmp_path / "here"), _bytes(tmp_path / "dask")
    assert sorted(a) == sorted(b)
    for name in a:  # a Dask thread's BLAS is not pinned: equal to round-off
        x = read_estimates(tmp_path / "here" / name)["p_tilde_hat"].values
        y = read_estimates(tmp_path / "dask" / name)["p_tilde_hat"].values
        np.testing.assert_allclose(y, x, rtol=0, atol=1e-12 * np.max(np.abs(x)))


# --------------------------------------------------------------------------------------------
# Resume by content, and studies kept apart from recipes
# --------------------------------------------------------------------------------------------


def _plan_reasons(study, out):
    from recorders.campaign import Campaign

    reasons = {}
    for p in study.points:
        tasks = [t for t in study.tasks() if t.point == p.id]
        plan = Campaign(p.recipe, config=p.config_keys()).plan(out, tasks)
        reasons.update(plan.reasons)
    return reasons


def test_editing_the_base_recipe_under_the_same_axes_makes_the_logs_stale(tmp_path):
    """Same axes, same points, same file names: a base-recipe edit (the vehicles' speed limit)
    changes recipe_sha256, a cost-table edit changes the points' fleet_cost; either way every
    log is stale and recorded again, and the unedited study then finds them stale in turn."""
    out = tmp_path / "logs"
    st = _small_study()
    first = run_study(st, out_dir=out, progress=False, in_process=True)
    assert (first.n_recorded, first.n_kept, first.n_stale) == (4, 0, 0)
    names = sorted(t.filename for t in st.tasks())

    edited = _study(TINY.replace('r_phi_multipliers = [1.0, "4x0.1 + 4x4"]',
                                 'r_phi_multipliers = ["4x0.1 + 4x4"]')
                    .replace("[noise]", "[vehicles]\nu_max = 50.0\n[noise]"), **SMALL)
    assert sorted(t.filename for t in edited.tasks()) == names
    assert _plan_reasons(edited, out) == {n: "recipe_sha256" for n in names}
    again = run_study(edited, out_dir=out, progress=False, in_process=True)
    assert (again.n_kept, again.n_stale, again.n_recorded, again.failures) == (0, 4, 4, ())
    assert run_study(edited, out_dir=out, progress=False, in_process=True).n_kept == 4
    assert _plan_reasons(st, out) == {n: "recipe_sha256" for n in names}

    costly = _study(TINY.replace('r_phi_multipliers = [1.0, "4x0.1 + 4x4"]',
                                 'r_phi_multipliers = ["4x0.1 + 4x4"]')
                    .replace("[noise]", "[vehicles]\nu_max = 50.0\n[noise]")
                    .replace("vehicle = 4.0", "vehicle = 5.0"), **SMALL)
    assert costly.points[0].recipe == edited.points[0].recipe
    assert _plan_reasons(costly, out) == {n: "fleet_cost" for n in names}


def test_heterogeneous_fleet_is_part_of_the_recipe_and_its_hash():
    from recorders.campaign import recipe_sha256

    st = _study()
    homo, mixed = sorted(st.points, key=lambda p: "4x" in p.id)
    assert homo.recipe.noise.r_phi_multipliers == (1.0,) * 8 == homo.r_phi_multipliers
    assert mixed.recipe.noise.r_phi_multipliers == (0.1,) * 4 + (4.0,) * 4
    assert recipe_sha256(homo.recipe) != recipe_sha256(mixed.recipe)
    doc = tomllib.loads(TINY.split("[tradeoff.axes]")[0])
    plain = parse_recipe_doc(doc)
    doc["noise"]["r_phi_multipliers"] = [1.0] * 7
    with pytest.raises(RecipeError, match="has 7 values but n_sites = 8"):
        parse_recipe_doc(doc)
    doc["noise"]["r_phi_multipliers"] = [1.0] * 7 + [0.0]
    with pytest.raises(RecipeError, match="not a finite multiplier > 0"):
        parse_recipe_doc(doc)
    assert plain.noise.r_phi_multipliers is None


def parse_recipe_doc(doc):
    from recorders.recipes import parse_recipe

    return parse_recipe(doc, origin="tiny.toml")


@pytest.mark.parametrize("command", ["record", "sweep"])
def test_record_and_sweep_send_a_study_to_the_tradeoff_command(command, tmp_path, capsys):
    rc = main([command, "tradeoff-chained-mass", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1, err
    assert "trade-off study" in err[0] and "pursuit-replay tradeoff tradeoff-chained-mass" in err[0]
    assert not list((tmp_path).rglob("*.mcap"))


def test_a_campaigns_static_config_is_json_and_never_replaces_the_content_hashes():
    from recorders.campaign import Campaign

    recipe = _study().points[0].recipe
    with pytest.raises(RecipeError, match="may not set model_sha256"):
        Campaign(recipe, config={"model_sha256": "0" * 64})
    with pytest.raises(RecipeError, match="JSON-able"):
        Campaign(recipe, config={"fleet_cost": float("nan")})
    c = Campaign(recipe, config={"axes": ("link_quality",), "fleet_cost": 40})
    assert c.static_config == {"axes": ["link_quality"], "fleet_cost": 40}


# --------------------------------------------------------------------------------------------
# Differences of rows are paired by instance (common held-out members)
# --------------------------------------------------------------------------------------------


def _synthetic_results(errors, *, axes, **cfg_extra):
    """MissionRms per (controller, axis values, instance) with a given site-mean error."""
    from pursuit_replay.analysis import MissionRms

    out = []
    for ctrl, extra, inst, e in errors:
        cfg = {"dataset": "d", "controller": ctrl, "channel": "ge", "r_phi_scaled": 0.1,
               "instance": inst, "identification_rms": 2.0, "axes": list(axes),
               **cfg_extra, **extra}
        out.append(MissionRms(f"{ctrl}-{sorted(extra.items())}-{inst}.mcap", cfg,
                              np.full(3, 2.0 * e), 176, 100))
    return out


def test_benefit_interval_is_the_paired_t_interval_over_instances():
    """Instances dominate the error (common to both controllers): the paired interval is
    scipy's ttest_rel interval, far tighter than the unpaired one."""


    rng = np.random.default_rng(7)
    n = 12
    instance_effect = rng.normal(0.0, 0.3, n)
    lon = 1.0 + instance_effect + rng.normal(0.0, 0.02, n)
    aon = 0.9 + instance_effect + rng.normal(0.0, 0.02, n)
    errors = [("loners", {"link_quality": 0.5}, i, lon[i]) for i in range(n)]
    errors += [("all-or-none", {"link_quality": 0.5}, i, aon[i]) for i in range(n)]
    rows, _, samples = _group(_synthetic_results(errors, axes=["link_quality"]),
                              by=["link_quality"])
    (cell,) = _communication(rows, ["link_quality"], samples)
    ci = stats.ttest_rel(lon, aon).confidence_interval(0.95)
    assert cell.benefit == pytest.approx(lon.mean() - aon.mean(), rel=1e-12)
    assert cell.half_width == pytest.approx((ci.high - ci.low) / 2, rel=1e-9)
    unpaired = math.hypot(*(stats.t.ppf(0.975, n - 1) * np.std(x, ddof=1) / math.sqrt(n)
                            for x in (lon, aon)))
    assert cell.half_width < unpaired / 5
    assert cell.clear


def test_pooled_axes_are_part_of_the_pairing_and_a_missing_mission_falls_back():


    rng = np.random.default_rng(3)
    n = 6
    base = rng.normal(1.0, 0.3, (2, n))  # burst length 1 and 4, pooled when grouping by q
    delta = rng.normal(0.1, 0.01, (2, n))
    errors = []
    for b, burst in enumerate((1, 4)):
        for i in range(n):
            errors.append(("loners", {"link_quality": 0.5, "burst_length": burst}, i, base[b, i]))
            errors.append(("naive", {"link_quality": 0.5, "burst_length": burst}, i,
                           base[b, i] - delta[b, i]))
    res = _synthetic_results(errors, axes=["link_quality", "burst_length"])
    rows, _, samples = _group(res, by=["link_quality"])
    (cell,) = _communication(rows, ["link_quality"], samples)
    ci = stats.ttest_rel(base.ravel(), (base - delta).ravel()).confidence_interval(0.95)
    assert cell.half_width == pytest.approx((ci.high - ci.low) / 2, rel=1e-9)
    # one Naïve mission left out: no one-to-one match, so the unpaired form
    rows, _, samples = _group(res[:-1], by=["link_quality"])
    (cell,) = _communication(rows, ["link_quality"], samples)
    lon_row = next(w for w in rows if w["controller"] == "loners")
    nai_row = next(w for w in rows if w["controller"] == "naive")
    assert cell.half_width == pytest.approx(math.hypot(lon_row["ci95"], nai_row["ci95"]),
                                            rel=1e-12)


def test_equal_cost_differences_are_paired():


    rng = np.random.default_rng(11)
    n = 10
    inst = rng.normal(0.0, 0.2, n)
    e4 = 0.30 + inst + rng.normal(0.0, 0.01, n)
    e8 = 0.27 + inst + rng.normal(0.0, 0.01, n)
    errors = [("lower-bound", {"n_sites": 4, "r_phi_multipliers": [0.25] * 4,
                               "fleet_cost": 8.0}, i, e4[i]) for i in range(n)]
    errors += [("lower-bound", {"n_sites": 8, "r_phi_multipliers": [1.0] * 8,
                                "fleet_cost": 8.0}, i, e8[i]) for i in range(n)]
    by = ["n_sites", "r_phi_multipliers"]
    rows, _, samples = _group(_synthetic_results(errors, axes=by), by=by)
    (eq,) = _equal_cost(rows, by, samples)
    (a, _, _, _), (b, _, _, _) = eq.fleets
    ci = stats.ttest_rel(e4, e8).confidence_interval(0.95)
    assert eq.difference_half_width(a, b) == pytest.approx((ci.high - ci.low) / 2, rel=1e-9)
    assert eq.difference_half_width(b, a) == eq.difference_half_width(a, b)
