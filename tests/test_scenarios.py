"""Tests of recorders.scenarios (recipe → Scenario) and ``pursuit-replay record`` end to end."""

from __future__ import annotations

import numpy as np
import pytest
import xarray as xr
from scipy.interpolate import RegularGridInterpolator
from scipy.optimize import brentq

from pursuit_replay import schema
from pursuit_replay.errors import RecipeError
from recorders import recipes as R
from recorders import scenarios as S


@pytest.fixture(autouse=True)
def _private_cache(tmp_path, monkeypatch):
    """Every test gets its own cache folder, so no test reads another's results."""
    monkeypatch.setenv("PURSUIT_REPLAY_CACHE", str(tmp_path / "cache"))


# --------------------------------------------------------------------------------------------
# A small analytic ensemble: a tanh front whose position is known in closed form
# --------------------------------------------------------------------------------------------

X = np.linspace(0.0, 2.0, 81)  # h = 0.025
Y = np.linspace(-1.0, 1.0, 81)
W = 0.3  # front width


def _basis(x):
    x = np.asarray(x, float)
    return np.stack([np.ones_like(x), np.cos(np.pi * x / 2), np.sin(np.pi * x / 2), np.cos(np.pi * x)])


def _front_coefficients(members, steps, seed):
    """Four independent AR(2) oscillators per member (poles 0.95·e^{±iθ})."""
    rng = np.random.default_rng(seed)
    r = 0.95
    theta = np.array([0.15, 0.22, 0.31, 0.4])
    sigma = np.array([0.003, 0.0025, 0.002, 0.0015])
    s = np.zeros((members, steps, 4))
    prev = np.zeros((members, 4))
    cur = 0.02 * rng.standard_normal((members, 4))
    for t in range(steps):
        s[:, t] = cur
        prev, cur = cur, 2 * r * np.cos(theta) * cur - r * r * prev + sigma * rng.standard_normal(
            (members, 4)
        )
    return s


def front_y(x, coeffs):
    """y_f(x) of one member at one step: Σ_i s_i b_i(x)."""
    return coeffs @ _basis(x)


def tanh_ensemble(members=14, steps=120, seed=3):
    """φ = tanh((y − y_f(x, t))/w): the Φ = 0 level is exactly the curve y = y_f(x, t)."""
    s = _front_coefficients(members, steps, seed)
    yf = np.einsum("mti,ix->mtx", s, _basis(X))
    phi = np.tanh((Y[None, None, :, None] - yf[:, :, None, :]) / W)
    ds = xr.Dataset(
        {"phi": (("member", "time", "y", "x"), phi)},
        coords={
            "member": np.arange(members),
            "time": ("time", np.arange(steps) * 1.0, {"units": "h"}),
            "y": ("y", Y, {"units": "km"}),
            "x": ("x", X, {"units": "km"}),
        },
        attrs=dict(source="analytic tanh front (test)", level=0.0, scalar_name="phi",
                   scalar_units="1", length_units="km", time_units="h", dt=1.0, synthetic=1),
    )
    return ds, s


FRONT_RECIPE = {
    "name": "tanh-front",
    "n_sites": 4,
    "controllers": ["loners", "lower-bound"],
    "dataset": {"source": "double-gyre", "members": 14, "steps": 120},
    "split": {"identification": 10, "simulation": 4},
    "projector": {"level": 0.0, "region": [0.2, 1.8, -0.8, 0.8]},
    "identification": {"order": 8, "future": 4, "past": 4, "prefilter": False},
    "channel": {"alpha": 0.8, "beta": 0.7},
    "noise": {"r_phi": [0.82]},
}


@pytest.fixture(scope="module")
def front(tmp_path_factory):
    """The analytic ensemble, its recipe, and its ScenarioSet built once into its own cache."""
    ds, coeffs = tanh_ensemble()
    recipe = R.parse_recipe(FRONT_RECIPE, origin="tanh-front test")
    cache = tmp_path_factory.mktemp("front-cache")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("PURSUIT_REPLAY_CACHE", str(cache))
        sset = S.build_scenarios(recipe, progress=False, ensemble=ds)
    return ds, coeffs, recipe, cache, sset


# --------------------------------------------------------------------------------------------
# Measurement functions and statistics
# --------------------------------------------------------------------------------------------


def test_bilinear_field_matches_scipy_and_counts_clamps():
    rng = np.random.default_rng(1)
    x = np.sort(rng.uniform(0, 5, 17))  # a non-uniform grid
    y = np.linspace(-2, 2, 11)[::-1]    # descending, as latitudes often are
    phi = rng.standard_normal((3, y.size, x.size))
    f = S.BilinearField(x, y, phi)
    pts = np.column_stack([rng.uniform(x[0], x[-1], 200), rng.uniform(-2, 2, 200)])
    ref = RegularGridInterpolator((y[::-1], x), phi[2, ::-1, :], method="linear")(pts[:, ::-1])
    np.testing.assert_allclose(f(2, pts), ref, rtol=0, atol=1e-12)
    # at the grid nodes it is the field itself
    jj, ii = np.meshgrid(np.arange(y.size), np.arange(x.size), indexing="ij")
    nodes = np.column_stack([x[ii.ravel()], y[jj.ravel()]])
    np.testing.assert_array_equal(f(1, nodes), phi[1][jj.ravel(), ii.ravel()])
    assert f.n_clamped == 0
    # outside the grid: clamped to the edge and counted
    out = np.array([[x[0] - 1.0, 0.3], [x[-1] + 2.0, 5.0], [x[3], y[4]]])
    clamped = np.array([[x[0], 0.3], [x[-1], 2.0], [x[3], y[4]]])
    np.testing.assert_allclose(f(0, out), f(0, clamped), atol=1e-12)
    assert f.n_clamped == 2


def test_bilinear_field_keeps_float32_without_a_copy_and_gives_the_float64_numbers():
    # a held-out member of a float32 ensemble is interpolated from a view of it, and the
    # numbers are those of the float64 field (float32 → float64 is exact; the arithmetic is
    # float64 either way)
    rng = np.random.default_rng(4)
    x, y = np.linspace(0.0, 2.0, 13), np.linspace(0.0, 1.0, 9)
    ens = rng.standard_normal((3, 5, y.size, x.size)).astype(np.float32)
    member = ens[1]
    f32 = S.BilinearField(x, y, member)
    f64 = S.BilinearField(x, y, member.astype(np.float64))
    assert f32.phi.dtype == np.float32 and np.shares_memory(f32.phi, ens)
    pts = np.column_stack([rng.uniform(-0.5, 2.5, 300), rng.uniform(-0.2, 1.2, 300)])
    for t in range(5):
        got = f32(t, pts)
        assert got.dtype == np.float64
        np.testing.assert_array_equal(got, f64(t, pts))
    assert f32.n_clamped == f64.n_clamped > 0
    # integer fields are converted
    assert S.BilinearField(x, y, np.ones((2, y.size, x.size), dtype=int)).phi.dtype == np.float64


def test_identification_rms_closed_form():
    # p̃_ij(t) = a_ij sin(2π t / 20) over 5 whole periods: RMS over time is a_ij/√2 exactly
    t = np.arange(100)
    a = np.array([[1.0, 2.0, 3.0], [0.5, 0.5, 4.0]])
    p = a[:, None, :] * np.sin(2 * np.pi * t / 20)[None, :, None]
    assert S.identification_rms(p) == pytest.approx(np.mean(a) / np.sqrt(2), rel=1e-12)


def test_field_snapshot_is_decimated():
    phi = np.zeros((2, 257, 129))
    snap = S._Snapshot(np.arange(129.0), np.arange(257.0), phi)
    x, y, f = snap(1)
    assert f.shape == (y.size, x.size) and f.size <= S.FIELD_SNAPSHOT_MAX_POINTS
    assert x[1] - x[0] == y[1] - y[0]  # the same stride on both axes


# --------------------------------------------------------------------------------------------
# The chained mass
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def chained(tmp_path_factory):
    import os

    old = os.environ.get("PURSUIT_REPLAY_CACHE")
    os.environ["PURSUIT_REPLAY_CACHE"] = str(tmp_path_factory.mktemp("cm-cache"))
    try:
        recipe = R.apply_overrides(R.load_recipe("demo"), instances=2)
        sset = S.build_scenarios(recipe, progress=False)
    finally:
        if old is None:
            os.environ.pop("PURSUIT_REPLAY_CACHE")
        else:
            os.environ["PURSUIT_REPLAY_CACHE"] = old
    return recipe, sset


def test_chained_mass_measure_is_exactly_G_times_q_minus_p(chained):
    from recorders import ensembles

    recipe, sset = chained
    d = recipe.dataset
    cm = ensembles.chained_mass(members=d.members, steps=d.steps, seed=d.seed)
    k = recipe.split.simulation[0]
    sc = sset.scenario(k)
    truth = np.asarray(cm.p_tilde)[k]
    np.testing.assert_array_equal(sc.truth_p_tilde, truth)
    # the ideal projector's geometry: p̄_j = (x_j, 0), ḡn = (0, 1), G_j the ramp's gradient
    np.testing.assert_array_equal(sc.p_bar[..., 0], np.broadcast_to(cm.site_x, sc.G.shape))
    np.testing.assert_array_equal(sc.p_bar[..., 1], 0.0)
    np.testing.assert_array_equal(sc.g_n, np.broadcast_to([0.0, 1.0], sc.g_n.shape))
    np.testing.assert_array_equal(sc.G, np.broadcast_to(np.asarray(cm.G), sc.G.shape))
    rng = np.random.default_rng(0)
    for t in (0, 17, sc.n_steps - 1):
        q_tilde = rng.normal(scale=0.5, size=sc.n_sites)
        pos = sc.p_bar[t] + sc.g_n[t] * q_tilde[:, None]
        expected = sc.level + np.asarray(cm.G) * (q_tilde - truth[t])
        np.testing.assert_array_equal(sc.measure(t, pos), expected)
    A, C, Q = sc.exact
    np.testing.assert_array_equal(A, cm.A_d)
    np.testing.assert_array_equal(C, cm.C_d)
    np.testing.assert_array_equal(Q, cm.Q_d)
    # Fig. 10's normaliser, recomputed from the identification members' p̃
    p_id = np.asarray(cm.p_tilde)[list(recipe.split.identification)]
    assert sset.identification_rms == pytest.approx(
        np.mean(np.sqrt(np.mean(p_id**2, axis=1))), rel=1e-12
    )
    assert sset.mean_abs_G == pytest.approx(np.mean(np.abs(cm.G)), rel=1e-12)


def test_identification_and_simulation_members_are_disjoint(chained):
    recipe, sset = chained
    assert not set(sset.identification_members) & set(sset.instances)
    assert set(sset.identification_members) <= set(recipe.split.identification)
    with pytest.raises(RecipeError) as info:
        sset.scenario(recipe.split.identification[0])
    assert "was used for identification; missions run only on held-out instances" in str(info.value)
    with pytest.raises(RecipeError, match="is not one of the recipe's simulation instances"):
        sset.scenario(10_000)


def test_cache_round_trip_gives_identical_arrays(monkeypatch):
    recipe = R.apply_overrides(R.load_recipe("demo"), instances=1)
    first = S.build_scenarios(recipe, progress=False)
    files = list(S.cache_dir().glob(f"{recipe.name}-{first.key}.npz"))
    assert len(files) == 1
    with np.load(files[0], allow_pickle=False) as z:  # plain arrays only: no pickle needed
        assert "model_A" in z.files and "local_A" in z.files

    def no_identification(*args, **kwargs):
        raise AssertionError("the cache was not used: identification ran again")

    monkeypatch.setattr(S, "_identify", no_identification)
    second = S.build_scenarios(recipe, progress=False)
    for name in ("p_bar", "g_n", "G"):
        np.testing.assert_array_equal(getattr(second, name), getattr(first, name))
    for name in ("A", "K", "C", "Re", "hankel_singular_values"):
        np.testing.assert_array_equal(getattr(second.model, name), getattr(first.model, name))
        np.testing.assert_array_equal(getattr(second.local_model, name),
                                      getattr(first.local_model, name))
    assert second.identification_rms == first.identification_rms
    assert second.mean_abs_G == first.mean_abs_G
    assert second.identification_members == first.identification_members
    # without the cache, identification runs
    with pytest.raises(AssertionError, match="identification ran again"):
        S.build_scenarios(recipe, progress=False, use_cache=False)


def test_a_corrupt_cache_file_is_recomputed():
    recipe = R.apply_overrides(R.load_recipe("demo"), instances=1)
    first = S.build_scenarios(recipe, progress=False)
    path = S.cache_dir() / f"{recipe.name}-{first.key}.npz"
    path.write_bytes(b"PK\x03\x04 not really a zip")
    second = S.build_scenarios(recipe, progress=False)
    np.testing.assert_array_equal(second.model.A, first.model.A)
    with np.load(path, allow_pickle=False) as z:  # rewritten whole
        assert str(z["key"]) == first.key


def test_unknown_dataset_option_is_an_error_before_building():
    recipe = R.parse_recipe({"dataset": {"source": "chained-mass", "members": 29,
                                         "options": {"gradiant": 2.0}},
                             "split": {"simulation": 4}}, origin="opt.toml")
    with pytest.raises(RecipeError) as info:
        S.build_scenarios(recipe, progress=False)
    assert str(info.value).startswith(
        "opt.toml: unknown key 'gradiant' in [dataset.options] (did you mean 'gradient'?)"
    )


def test_cache_key_follows_what_identification_depends_on():
    r = R.load_recipe("demo")
    k = S.scenario_key(r)
    assert S.scenario_key(R.apply_overrides(r, controllers=["loners"], r_phi=[3.0], seed=9)) == k
    other = R.parse_recipe({"dataset": {"source": "chained-mass", "members": 29},
                            "split": {"identification": 25, "simulation": 4},
                            "identification": {"order": 12}})
    assert S.scenario_key(other) != k


# --------------------------------------------------------------------------------------------
# A field dataset: the analytic front
# --------------------------------------------------------------------------------------------


def test_field_truth_fps_match_the_analytic_crossing(front):
    ds, coeffs, recipe, _, sset = front
    assert not set(sset.identification_members) & set(sset.instances)
    assert sset.n_sites == 4 and sset.n_steps == 120
    for k in sset.instances:
        sc = sset.scenario(k)
        p = sc.truth_p_tilde
        for t in range(0, 120, 7):
            for j in range(4):
                pb, g = sc.p_bar[t, j], sc.g_n[t, j]
                # the C2 line p̄ + s ḡn crosses the Φ = 0 level where y = y_f(x): solve it exactly
                s_true = brentq(
                    lambda s: pb[1] + s * g[1] - front_y(pb[0] + s * g[0], coeffs[k, t]), -0.9, 0.9
                )
                # Tolerance: Algorithm 1 meets C2 with the chord of the contour polyline between
                # grid-edge vertices. The chord error is ≤ κ h²/8 with κ = |y_f''| ≤ Σ|s_i| π² ≈ 0.5
                # and h = 0.025 (4e-5); the edge interpolation of tanh has no second-order term at
                # its zero. So 1e-4, four times the bound and 1/250 of a grid cell.
                assert abs(p[t, j] - s_true) <= 1e-4, (k, t, j, p[t, j], s_true)


def test_all_members_excluded_as_outliers_is_a_clear_error(front, tmp_path):
    ds, coeffs, _, _, _ = front
    strict = dict(FRONT_RECIPE, projector=dict(FRONT_RECIPE["projector"], outlier_z=1e-6))
    recipe = R.parse_recipe(strict, origin="strict.toml")
    with pytest.raises(RecipeError) as info:
        S.build_scenarios(recipe, progress=False, ensemble=ds)
    msg = str(info.value)
    assert msg.startswith("strict.toml: the projector excluded 10 of 10 identification members "
                          "as outliers (P5), leaving 0 (member 0: ")
    assert "loosen its outlier_z / excursion_z" in msg


def test_field_measure_is_the_members_field(front):
    ds, coeffs, recipe, _, sset = front
    k = sset.instances[1]
    sc = sset.scenario(k)
    t = 33
    nodes = np.array([[X[10], Y[40]], [X[50], Y[47]], [X[70], Y[3]], [X[0], Y[80]]])
    expected = ds["phi"].isel(member=k, time=t).values[[40, 47, 3, 80], [10, 50, 70, 0]]
    np.testing.assert_allclose(sc.measure(t, nodes), expected, rtol=0, atol=1e-12)
    # between nodes: bilinear, against an independent interpolator
    rng = np.random.default_rng(2)
    pts = np.column_stack([rng.uniform(0, 2, 50), rng.uniform(-1, 1, 50)])
    ref = RegularGridInterpolator((Y, X), ds["phi"].isel(member=k, time=t).values)(pts[:, ::-1])
    np.testing.assert_allclose(sc.measure(t, pts), ref, rtol=0, atol=1e-12)
    assert sc.field_snapshot is None  # record_field is off in this recipe
    assert sc.length_units == "km"
    assert sset.mean_abs_G == pytest.approx(np.mean(np.abs(sset.G)), rel=1e-12)


def test_truth_of_field_instances_is_cached(front, monkeypatch):
    ds, coeffs, recipe, cache, first = front
    monkeypatch.setenv("PURSUIT_REPLAY_CACHE", str(cache))
    truths = {k: first.truth(k)[0] for k in first.instances}
    from recorders import projector

    def refuse(*a, **kw):
        raise AssertionError("projected again instead of reading the cache")

    monkeypatch.setattr(projector, "project_instance", refuse)
    monkeypatch.setattr(S, "_identify", refuse)
    second = S.build_scenarios(recipe, progress=False, ensemble=ds)
    for k, p in truths.items():
        np.testing.assert_array_equal(second.truth(k)[0], p)


# --------------------------------------------------------------------------------------------
# `pursuit-replay record` end to end
# --------------------------------------------------------------------------------------------


def test_record_demo_end_to_end(tmp_path, capsys):
    from pursuit_replay.cli import main
    from pursuit_replay.replay import open_log
    from recorders.campaign import Campaign

    out = tmp_path / "logs"
    rc = main(["record", "demo", "--instances", "1", "--out", str(out)])
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    recipe = R.apply_overrides(R.load_recipe("demo"), instances=1)
    tasks = R.expand(recipe)
    logs = sorted(out.rglob("*.mcap"))
    assert sorted(str(p.relative_to(out)) for p in logs) == sorted(t.filename for t in tasks)
    assert str(out.resolve()) in captured.out
    for c in recipe.controllers:  # one summary line per controller
        assert any(line.strip().startswith(c + " ") for line in captured.out.splitlines())
    for task in tasks:
        log = open_log(out / task.filename)
        assert log.status == "complete" and not log.truncated
        assert set(schema.REQUIRED_TOPICS) <= set(log.topics)
        assert "/field" in log.topics  # demo records the field rendition
        assert all(log.message_counts[t] == recipe.dataset.steps for t in log.topics)
        cfg = log.config
        assert cfg["controller"] == task.controller and cfg["instance"] == task.instance
        assert cfg["channel"] == task.channel
        assert cfg["r_phi_scaled"] == task.r_phi_scaled
        assert cfg["seeds"]["mission"] == task.seed
        assert cfg["identification_rms"] > 0
        assert "model_A" in log.model and "local_A" in log.model and "controller_name" in log.model
        est = log["/frontal_points/estimate"]
        assert est.sizes["time"] == recipe.dataset.steps and est.sizes["site"] == 8
    assert Campaign(recipe, progress=False).plan(out).todo == ()


def test_resume_reruns_truncated_failed_and_stale_logs(tmp_path):
    from recorders.campaign import Campaign

    recipe = R.apply_overrides(R.load_recipe("demo"), instances=1, controllers=["loners", "naive"],
                               r_phi=[0.82])
    tasks = R.expand(recipe)
    sset = S.build_scenarios(recipe, progress=False)
    campaign = Campaign(recipe, scenarios=sset)
    out = tmp_path / "logs"

    def missing_tasks(tasks, out):
        return list(campaign.plan(out, tasks).todo)

    def run_task(task, out):
        return campaign.record(task, out)[0]

    paths = [run_task(t, out) for t in tasks]
    assert missing_tasks(tasks, out) == []
    # same seed, same task: byte-identical log (nothing depends on the wall clock or the order)
    again = run_task(tasks[0], tmp_path / "again")
    assert again.read_bytes() == paths[0].read_bytes()
    # a cut log is truncated -> rerun
    data = paths[0].read_bytes()
    paths[0].write_bytes(data[: len(data) // 2])
    assert missing_tasks(tasks, out) == [tasks[0]]
    # a log of another seed is stale -> rerun
    reseeded = R.expand(R.apply_overrides(recipe, seed=recipe.seed + 1))
    assert missing_tasks(reseeded, out) == reseeded
    # garbage -> rerun
    paths[1].write_bytes(b"not an mcap file")
    assert missing_tasks(tasks, out) == tasks


def test_gilbert_elliott_recipe_records_bursty_missions(chained, tmp_path):
    import dataclasses

    from pursuit_replay.replay import open_log
    from recorders.campaign import Campaign

    recipe, sset = chained
    ge = dataclasses.replace(
        recipe, controllers=("naive", "lower-bound"), noise=dataclasses.replace(
            recipe.noise, r_phi_scaled=(0.82,)),
        channel=dataclasses.replace(recipe.channel, lossy="GE", burst_length=6.0),
    )
    ge_set = dataclasses.replace(sset, recipe=ge)  # same identification, other channel
    campaign = Campaign(ge, scenarios=ge_set)
    for task in R.expand(R.apply_overrides(ge, instances=1)):
        log = open_log(campaign.record(task, tmp_path)[0])
        assert log.config["channel"] == ("GE" if task.controller == "naive" else "PC")
        if task.controller == "naive":
            assert float(log.model["channel_burst_length"]) == 6.0
            lost = ~log["/network/sensor"]["delivered"].values
            # Bursts: in the Gilbert channel (s_G = 1, s_B = 0) a loss burst ends with
            # probability 1/L per step, so P(loss | loss) = 1 − 1/6 ≈ 0.83, while the marginal
            # loss rate is 1 − mean(β) = 0.25. About 0.25·176·8 ≈ 350 losses give the
            # conditional frequency a binomial sd of √(0.83·0.17/350) ≈ 0.02 (a few times that
            # with the bursts' correlation): 0.6 is more than 5 such sd below 0.83, and far above
            # the marginal rate.
            follow = (lost[1:] & lost[:-1]).sum() / max(lost[:-1].sum(), 1)
            assert follow > 0.6 > lost.mean()


def test_record_rejects_bad_overrides_before_running(tmp_path, capsys):
    from pursuit_replay.cli import main

    rc = main(["record", "demo", "--controllers", "loners,lowr-bound", "--out", str(tmp_path)])
    err = capsys.readouterr().err
    assert rc == 2
    assert "unknown controller 'lowr-bound' (did you mean 'lower-bound'?)" in err
    assert len(err.strip().splitlines()) == 1
    assert not any(tmp_path.rglob("*.mcap"))


def test_a_netcdf_ensemble_recipe_records_field_missions(front, tmp_path):
    """A recipe naming a NetCDF file: loaded by load_ensemble, same scenarios as in memory, and a
    field mission records every topic including the decimated /field."""
    from pursuit_replay.replay import open_log
    from recorders.campaign import Campaign

    ds, coeffs, _, _, in_memory = front
    ds.to_netcdf(tmp_path / "front.nc", engine="h5netcdf")
    (tmp_path / "front.toml").write_text(
        """
name = "tanh-front"
n_sites = 4
controllers = ["loners", "all-or-none"]
record_field = true
[dataset]
source = "front.nc"
variable = "phi"
[split]
identification = 10
simulation = 4
[projector]
level = 0.0
region = [0.2, 1.8, -0.8, 0.8]
[identification]
order = 8
[channel]
alpha = 0.8
beta = 0.7
[noise]
r_phi = [0.82]
"""
    )
    recipe = R.apply_overrides(R.load_recipe(tmp_path / "front.toml"), instances=1)
    assert recipe.dataset.kind == "file"
    from_file = S.build_scenarios(recipe, progress=False)
    k = recipe.split.simulation[0]
    np.testing.assert_allclose(from_file.p_bar, in_memory.p_bar, rtol=0, atol=1e-12)
    np.testing.assert_allclose(from_file.truth(k)[0], in_memory.truth(k)[0], rtol=0, atol=1e-12)
    campaign = Campaign(recipe, scenarios=from_file)
    for task in R.expand(recipe):
        log = open_log(campaign.record(task, tmp_path / "logs")[0])
        assert log.status == "complete" and not log.truncated
        assert set(schema.REQUIRED_TOPICS) | {"/field"} == set(log.topics)
        fld = log["/field"]
        # 81 × 81 points fit under the decimation limit: the member's field itself
        assert (fld.sizes["y"], fld.sizes["x"]) == (Y.size, X.size)
        np.testing.assert_allclose(fld["phi"].isel(time=5).values,
                                   ds["phi"].isel(member=k, time=5).values, rtol=0, atol=1e-12)
        assert log.config["length_units"] == "km"
        truth = log["/frontal_points/truth"]["p_tilde"].values
        np.testing.assert_allclose(truth, from_file.truth(k)[0], rtol=0, atol=1e-12)


# --------------------------------------------------------------------------------------------
# A field dataset's scenario set from the cache: the ensemble is loaded only when asked for
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def front_built(tmp_path_factory):
    """The analytic ensemble as a NetCDF file with time and geo attributes, its recipe, and a
    cache folder holding its scenario set built once (projection, truth, member fields)."""
    from recorders.ensembles.cache import netcdf_engine

    ds, _ = tanh_ensemble()
    ds.attrs.update(lat_origin=30.0, lon_origin=140.0, lat0=31.0)
    root = tmp_path_factory.mktemp("front-file")
    path = root / "front.nc"
    ds.to_netcdf(path, engine=netcdf_engine())
    recipe = R.parse_recipe(dict(FRONT_RECIPE, dataset={"source": str(path), "variable": "phi"}),
                            origin="front file")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("PURSUIT_REPLAY_CACHE", str(root / "cache"))
        S.build_scenarios(recipe, progress=False)
    return ds, recipe, root / "cache"


@pytest.fixture
def front_file(front_built, tmp_path):
    """:func:`front_built` with a copy of its cache as this test's own."""
    import shutil

    ds, recipe, cache = front_built
    shutil.copytree(cache, tmp_path / "cache")
    return ds, recipe


def _member(ds, k):
    return ds["phi"].isel(member=k).transpose("time", "y", "x").values


def _counting_loads(monkeypatch):
    calls = []
    real = S._load_source

    def counting(*args, **kwargs):
        calls.append(args[0].name)
        return real(*args, **kwargs)

    monkeypatch.setattr(S, "_load_source", counting)
    return calls


def test_a_cached_field_set_flies_without_loading_its_ensemble(front_file, monkeypatch):
    ds, recipe = front_file
    calls = _counting_loads(monkeypatch)
    sset = S.build_scenarios(recipe, progress=False)
    k = sset.instances[0]
    sc = sset.scenario(k)
    assert calls == []  # neither the set nor a scenario of a cached instance loaded it
    # the field is a read-only map of the member, and measures what the ensemble's own does
    assert not sc.measure.phi.flags.writeable
    np.testing.assert_array_equal(sc.measure.phi, _member(ds, k))
    own = S.BilinearField(ds["x"].values, ds["y"].values, _member(ds, k))
    rng = np.random.default_rng(5)
    q = np.stack([rng.uniform(0.1, 1.9, (7, 4)), rng.uniform(-0.9, 0.9, (7, 4))], axis=-1)
    for t in (0, 57, 119):
        np.testing.assert_array_equal(sc.measure(t, q[t % 7]), own(t, q[t % 7]))
    # what the logs take from the source: units, names, grid and origin attributes
    assert (sset.length_units, sset.scalar_name, sset.scalar_units) == ("km", "phi", "1")
    assert {k: sset.origin_attrs[k] for k in ("lat_origin", "lon_origin", "lat0")} == {
        "lat_origin": 30.0, "lon_origin": 140.0, "lat0": 31.0}
    assert sset.origin_attrs == S._source_meta(S._load_source(recipe)[0], None)["origin_attrs"]
    np.testing.assert_array_equal(sset.grid_x, ds["x"].values)
    np.testing.assert_array_equal(sset.grid_y, ds["y"].values)
    calls.clear()
    # asked for, the source is loaded once, and it is the ensemble
    np.testing.assert_array_equal(sset.source["phi"].values, ds["phi"].values)
    assert sset.source is sset.source and calls == [recipe.name]


def test_a_missing_or_damaged_field_cache_is_written_again(front_file, monkeypatch):
    ds, recipe = front_file
    calls = _counting_loads(monkeypatch)
    first = S.build_scenarios(recipe, instances=(), progress=False)
    k, j = first.instances[:2]
    path = S._field_path(recipe, first.source_key, k)
    path.unlink()  # a build for the instance notices, and loads the ensemble to write it
    S.build_scenarios(recipe, instances=[k], progress=False)
    assert calls == [recipe.name]
    np.testing.assert_array_equal(np.load(path, allow_pickle=False), _member(ds, k))
    bad = S._field_path(recipe, first.source_key, j)  # the wrong shape: a scenario writes it again
    np.save(bad, np.zeros((2, 2), np.float32))
    lazy = S.build_scenarios(recipe, instances=(), progress=False)  # a worker's set
    assert len(calls) == 1
    sc = lazy.scenario(j)
    assert len(calls) == 2
    np.testing.assert_array_equal(np.asarray(sc.measure.phi), _member(ds, j))
    np.testing.assert_array_equal(np.load(bad, allow_pickle=False), _member(ds, j))


def test_a_lazy_set_still_checks_the_split(front_file):
    _, recipe = front_file
    wide = R.parse_recipe(dict(FRONT_RECIPE, dataset={"source": recipe.dataset.source,
                                                      "variable": "phi"},
                               split={"identification": 10, "simulation": 40}), origin="wide")
    assert S.scenario_key(wide) == S.scenario_key(recipe)  # the simulation split is not in it
    for todo in (None, ()):  # (): nothing to project, so the ensemble is not even loaded
        with pytest.raises(RecipeError, match="has only 14 members"):
            S.build_scenarios(wide, instances=todo, progress=False)


def test_the_members_field_cache_is_shared_by_the_studies_of_a_dataset(front_file):
    """N and the projector change the scenario key, not what a member's field is cached under."""
    _, recipe = front_file
    sset = S.build_scenarios(recipe, instances=(), progress=False)
    other = R.parse_recipe(dict(FRONT_RECIPE, n_sites=3, projector={"level": 0.1},
                                dataset={"source": recipe.dataset.source, "variable": "phi"}),
                           origin="n3")
    assert S.scenario_key(other) != sset.key
    assert S.source_key(other) == sset.source_key
    k = sset.instances[0]
    assert S._field_path(other, S.source_key(other), k) == S._field_path(recipe, sset.source_key, k)
    moved = R.parse_recipe(dict(FRONT_RECIPE, dataset={"source": recipe.dataset.source,
                                                       "variable": "phi", "depth": 5.0}),
                           origin="another level")
    assert S.source_key(moved) != sset.source_key  # another field of the file: other members


def test_a_field_cache_that_cannot_be_written_costs_no_mission(front_file, monkeypatch):
    ds, recipe = front_file
    sset = S.build_scenarios(recipe, instances=(), progress=False)
    k = sset.instances[0]
    path = S._field_path(recipe, sset.source_key, k)
    path.unlink()

    def full(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(S.np, "save", full)
    lazy = S.build_scenarios(recipe, instances=(), progress=False)
    np.testing.assert_array_equal(lazy.scenario(k).measure.phi, _member(ds, k))
    assert not path.exists() and not list(path.parent.glob(f"{path.name}*.tmp"))
