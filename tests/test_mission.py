"""The closed-loop mission (§4.3, §6.1–6.2) and its log.

The random streams are documented (SeedSequence(seed).spawn(4): ν^φ, ν^q, w_q, channel), so the
physics of every step is checked *exactly* by regenerating them here: the measurement is the
actual field at the vehicle's actual position plus ν^φ, the vehicle moves by the command it
actually received plus w_q, and a lost command leaves u_applied = 0.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import block_diag

from pursuit_replay import schema
from pursuit_replay.errors import DesignError, PursuitError
from recorders.channels import make_channel
from recorders.controllers import design_controller
from recorders.campaign import record_mission
from recorders.mission import MissionResult, MissionSpec, Scenario, mission_config, run_mission
from recorders.vehicles import integrator_vehicle

N, T = 4, 60
ALPHA = [0.7, 0.8, 0.6, 0.9]
BETA = [0.6, 0.9, 0.7, 0.6]
R_PHI = 0.05


def _spec(sc, channel="IL", *, seed, alpha=ALPHA, beta=BETA, r_phi=R_PHI, burst_length=None):
    return MissionSpec.for_scenario(sc, channel=channel, alpha=alpha, beta=beta, r_phi=r_phi,
                                    seed=seed, burst_length=burst_length)


def _models(seed=0):
    rng = np.random.default_rng(seed)
    n_p = 2 * N
    A = rng.normal(size=(n_p, n_p))
    A *= 0.95 / np.max(np.abs(np.linalg.eigvals(A)))
    K = 0.3 * rng.normal(size=(n_p, N))
    C = rng.normal(size=(N, n_p))
    Re = 0.02 * np.eye(N) + 0.005

    class M:  # a duck-typed StochasticModel
        def __init__(self, **kw):
            self.__dict__.update(kw)

    coupled = M(A=A, K=K, C=C, Re=Re)
    blk = [np.array([[1.5, 1.0], [-0.8, 0.0]])] * N
    local = M(A=block_diag(*blk), K=block_diag(*[np.array([[1.5], [-0.8]])] * N),
              C=block_diag(*[np.array([[1.0, 0.0]])] * N), Re=0.05 * np.eye(N))
    # truth: simulate the coupled model
    x = np.zeros(n_p)
    p = np.empty((T, N))
    Lre = np.linalg.cholesky(Re)
    for t in range(T):
        e = Lre @ rng.standard_normal(N)
        p[t] = C @ x + e
        x = A @ x + K @ e
    return coupled, local, p


def _scenario(nonlinear=False, measure=None, with_field=True):
    coupled, local, p = _models()
    G = np.array([1.0, 2.0, 0.5, 1.5])
    p_bar = np.zeros((T, N, 2))
    p_bar[:, :, 0] = np.arange(N)
    p_bar[:, :, 1] = 0.01 * np.arange(T)[:, None]  # the reference moves
    g_n = np.zeros((T, N, 2))
    ang = 0.3 * np.arange(N)
    g_n[:, :, 0], g_n[:, :, 1] = np.sin(ang), np.cos(ang)
    level = 3.0

    def ramp(t, pos):
        s = ((pos - p_bar[t]) * g_n[t]).sum(axis=1) - p[t]  # distance past the true FP
        return level + (G * np.tanh(s) if nonlinear else G * s)

    def snapshot(t):
        x = np.linspace(-1, 4, 6)
        y = np.linspace(-2, 2, 5)
        return x, y, level + np.outer(y, np.ones_like(x))

    return Scenario(
        dataset="unit-test", instance=7, dt_s=0.5, p_bar=p_bar, g_n=g_n,
        G=np.tile(G, (T, 1)), level=level, truth_p_tilde=p, measure=measure or ramp,
        model=coupled, local_model=local, exact=None, identification_rms=0.8,
        length_units="km", scalar_name="temperature", scalar_units="degC",
        field_snapshot=snapshot if with_field else None,
    )


def _design(sc, name="naive", **kw):
    return design_controller(name, model=sc.model, local_model=sc.local_model, G=sc.G,
                             r_phi=R_PHI, alpha=ALPHA, beta=BETA, **kw)


class FakeRecorder:
    def __init__(self):
        self.steps = []

    def write_step(self, step, messages):
        self.steps.append((step, {k: {f: np.array(v) for f, v in m.items()}
                                  for k, m in messages.items()}))


@pytest.mark.parametrize("nonlinear", [False, True])
def test_every_step_follows_the_physics_and_the_documented_streams(nonlinear):
    sc = _scenario(nonlinear=nonlinear)
    d = _design(sc, "all-or-none")
    seed = 31
    res = run_mission(sc, d, _spec(sc, seed=seed))
    ss = np.random.SeedSequence(seed).spawn(4)
    nu_phi = np.sqrt(R_PHI) * np.random.default_rng(ss[0]).standard_normal((T, N))
    nu_q = np.sqrt(0.01) * np.random.default_rng(ss[1]).standard_normal((T, N))
    w_q = np.sqrt(0.01) * np.random.default_rng(ss[2]).standard_normal((T, N))
    sensor, command = make_channel("IL", n_sites=N, seed=ss[3], alpha=ALPHA, beta=BETA).sample(T)
    np.testing.assert_array_equal(res.sensor_delivered, sensor)
    np.testing.assert_array_equal(res.command_delivered, command)
    # vehicles ride the reference and perturb along ḡn: q = p̄ + ḡn q̃
    np.testing.assert_allclose(
        res.vehicle_xy, sc.p_bar + sc.g_n * res.q_tilde[:, :, None], atol=1e-12)
    # the ACTUAL field at the actual position, plus ν^φ, minus Φ
    for t in range(T):
        phi = sc.measure(t, res.vehicle_xy[t])
        np.testing.assert_allclose(res.z_phi[t], phi + nu_phi[t] - sc.level, atol=1e-12)
    np.testing.assert_allclose(res.z_q, res.q_tilde + nu_q, atol=1e-12)
    # a lost command: u = 0, the vehicle holds (plus its process noise)
    np.testing.assert_array_equal(res.u_applied[~command], 0.0)
    np.testing.assert_array_equal(res.u_applied[command], res.u_commanded[command])
    np.testing.assert_allclose(res.q_tilde[0], 0.0)
    np.testing.assert_allclose(
        np.diff(res.q_tilde, axis=0), res.u_applied[:-1] + w_q[:-1], atol=1e-12)
    np.testing.assert_allclose(res.truth_xy, sc.p_bar + sc.g_n * sc.truth_p_tilde[:, :, None])
    assert (~command).sum() > 20 and np.abs(res.u_commanded).max() > 0.05  # not vacuous


def test_estimate_tracks_truth_better_than_doing_nothing():
    sc = _scenario()
    res = run_mission(sc, _design(sc, "lower-bound"), _spec(sc, "PC", seed=3))
    truth_rms = np.sqrt(np.mean(sc.truth_p_tilde**2))
    assert res.estimation_rms < 0.6 * truth_rms
    # the reported std is the filter's: the normalised error is O(1)
    # (chi-square per sample ~ 1 for a consistent filter on its own model; loose factor 3)
    z2 = np.mean((res.estimation_error / res.p_tilde_std) ** 2)
    assert 1 / 3 < z2 < 3


def test_speed_limit_saturates_commands():
    sc = _scenario()
    d = _design(sc, "lower-bound", vehicles=integrator_vehicle(umax=0.05))
    res = run_mission(sc, d, _spec(sc, "PC", seed=3))
    assert np.abs(res.u_commanded).max() <= 0.05 + 1e-15
    assert np.isclose(np.abs(res.u_commanded).max(), 0.05)


def test_controllers_see_the_same_losses_for_the_same_seed():
    sc = _scenario()
    a = run_mission(sc, _design(sc, "naive"), _spec(sc, seed=5))
    b = run_mission(sc, _design(sc, "mixed-loss"), _spec(sc, seed=5))
    np.testing.assert_array_equal(a.sensor_delivered, b.sensor_delivered)
    np.testing.assert_array_equal(a.command_delivered, b.command_delivered)
    assert not np.allclose(a.u_commanded, b.u_commanded)
    c = run_mission(sc, _design(sc, "naive"), _spec(sc, seed=5))
    np.testing.assert_array_equal(a.p_tilde_hat, c.p_tilde_hat)  # deterministic


def test_one_probability_for_all_sites_equals_the_same_value_given_per_site():
    """MissionSpec takes "one per site, or one for all": a scalar α, β flies (and records) the
    mission of the broadcast vector."""
    sc = _scenario()
    n = sc.n_sites
    one = _spec(sc, seed=5, alpha=0.8, beta=0.7)
    each = _spec(sc, seed=5, alpha=[0.8] * n, beta=[0.7] * n)
    assert one.alpha == (0.8,) and each.alpha == (0.8,) * n
    d = _design(sc, "naive")
    a, b = run_mission(sc, d, one), run_mission(sc, d, each)
    np.testing.assert_array_equal(a.sensor_delivered, b.sensor_delivered)
    np.testing.assert_array_equal(a.p_tilde_hat, b.p_tilde_hat)
    assert mission_config(sc, d, one)["alpha"] == [0.8] * n


def test_recorder_receives_every_topic_every_step():
    sc = _scenario()
    rec = FakeRecorder()
    res = run_mission(sc, _design(sc), _spec(sc, seed=2), rec, record_field=True)
    assert [s for s, _ in rec.steps] == list(range(T))
    for step, msgs in rec.steps:
        assert set(msgs) == set(schema.REQUIRED_TOPICS) | {"/field"}
        for topic, fields in msgs.items():
            assert set(fields) == set(schema.TOPICS[topic].field_names), topic
            if topic != "/field":
                assert all(v.shape == (N,) for v in fields.values()), topic
        cmd = msgs["/controller/command"]
        lost = ~msgs["/network/command"]["delivered"]
        np.testing.assert_array_equal(cmd["u_applied"][lost], 0.0)
        np.testing.assert_array_equal(msgs["/frontal_points/estimate"]["p_tilde_hat"],
                                      res.p_tilde_hat[step])
        np.testing.assert_array_equal(msgs["/vehicles/measurement"]["z_phi"], res.z_phi[step])
        np.testing.assert_array_equal(msgs["/frontal_points/reference"]["level"], sc.level)


def test_config_has_every_schema_key():
    sc = _scenario()
    d = _design(sc)
    cfg = mission_config(sc, d, _spec(sc, seed=9))
    assert list(cfg) == list(schema.CONFIG_FIELDS)
    assert cfg["controller"] == "naive" and cfg["n_sites"] == N and cfg["n_steps"] == T
    assert cfg["r_phi_scaled"] == pytest.approx(R_PHI / np.mean(np.abs(sc.G)) ** 2)
    assert cfg["seeds"]["mission"] == 9 and cfg["seeds"]["channel_command"] == [9, 3, 1]
    import json

    json.dumps(cfg)  # plain JSON values


def test_design_by_name_and_result_table():
    sc = _scenario()
    res = run_mission(sc, _design(sc, "loners"), _spec(sc, "NC", seed=1))
    assert res.config["controller"] == "loners"
    assert res.sensor_delivered.all() and res.command_delivered.all()
    ds = res.to_xarray()
    assert ds["p_tilde_hat"].dims == ("time", "site")
    np.testing.assert_allclose(ds["time"].values, np.arange(T) * 0.5)
    assert ds.attrs["estimation_rms"] == pytest.approx(res.estimation_rms)


@pytest.mark.parametrize("channel", ["TL", "GE"])
def test_other_channels_fly(channel):
    sc = _scenario()
    res = run_mission(sc, _design(sc, "all-or-none"),
                      _spec(sc, channel, seed=4, burst_length=5.0 if channel == "GE" else None))
    assert isinstance(res, MissionResult) and np.isfinite(res.p_tilde_hat).all()
    if channel == "TL":
        assert np.all(res.sensor_delivered == res.sensor_delivered[:, :1])


def test_nan_measurement_is_a_lost_row():
    sc0 = _scenario()

    def holes(t, pos):
        phi = sc0.measure(t, pos)
        if t % 3 == 0:
            phi = phi.copy()
            phi[1] = np.nan  # off the model grid / on land
        return phi

    sc = _scenario(measure=holes)
    res = run_mission(sc, _design(sc, "lower-bound"), _spec(sc, "PC", seed=4))
    assert np.isnan(res.z_phi[::3, 1]).all()
    assert np.isfinite(res.p_tilde_hat).all() and np.isfinite(res.u_commanded).all()


def test_bad_inputs_are_named():
    sc = _scenario()
    d = _design(sc)
    with pytest.raises(PursuitError, match="seed"):
        _spec(sc, seed=-3)
    with pytest.raises(PursuitError, match="unknown channel"):
        _spec(sc, "WIFI", seed=1)
    for bad in (float("inf"), float("nan"), -1.0):
        with pytest.raises(PursuitError, match="r_phi"):
            _spec(sc, seed=1, r_phi=bad)
    with pytest.raises(DesignError, match="alpha"):
        run_mission(sc, d, _spec(sc, seed=1, alpha=[0.5] * 3))
    with pytest.raises(PursuitError, match="ControllerDesign"):
        run_mission(sc, "naive", _spec(sc, seed=1))
    with pytest.raises(PursuitError, match="MissionSpec"):
        run_mission(sc, d, {"channel": "IL"})
    other = design_controller("naive", model=sc.model, G=np.ones(N), r_phi=R_PHI)
    small = Scenario(**{**sc.__dict__, "truth_p_tilde": sc.truth_p_tilde[:, :3],
                        "p_bar": sc.p_bar[:, :3], "g_n": sc.g_n[:, :3], "G": sc.G[:, :3]})
    with pytest.raises(DesignError, match="designed for N=4"):
        run_mission(small, other, _spec(small, seed=1, alpha=ALPHA[:3], beta=BETA[:3]))
    with pytest.raises(PursuitError, match="p_bar has shape"):
        Scenario(**{**sc.__dict__, "p_bar": sc.p_bar[:, :, :1]})
    with pytest.raises(TypeError):
        run_mission(sc, d, _spec(sc, seed=1), colour="red")


# --- the real recorder and reader (other engineers' modules) ---------------------------------


def test_log_round_trip_every_topic_and_dropped_commands(tmp_path):
    from pursuit_replay import replay
    sc = _scenario()
    d = _design(sc, "all-or-none")
    path = tmp_path / "m.mcap"
    res = record_mission(sc, d, _spec(sc, seed=12), path, record_field=True)
    log = replay.open_log(path)
    assert log.status == "complete"
    assert set(schema.REQUIRED_TOPICS) | {"/field"} <= set(log.topics)
    for topic in schema.REQUIRED_TOPICS:
        assert log.message_counts[topic] == T, topic
    cmd, net = log["/controller/command"], log["/network/command"]
    delivered = np.asarray(net["delivered"].values, bool)
    np.testing.assert_array_equal(delivered, res.command_delivered)
    np.testing.assert_array_equal(np.asarray(cmd["u_applied"].values)[~delivered], 0.0)
    np.testing.assert_array_equal(cmd["u_commanded"].values, res.u_commanded)
    np.testing.assert_array_equal(log["/frontal_points/estimate"]["p_tilde_hat"].values,
                                  res.p_tilde_hat)
    np.testing.assert_array_equal(log["/network/sensor"]["delivered"].values,
                                  res.sensor_delivered)
    assert log.config["controller"] == "all-or-none"
    assert log.config["seeds"] == res.config["seeds"]
    np.testing.assert_allclose(log.model["controller_K_pred"], d.K_pred)
    np.testing.assert_allclose(log.model["channel_alpha"], ALPHA)


def test_failed_mission_leaves_a_closed_log_saying_why(tmp_path):
    from pursuit_replay import replay
    sc0 = _scenario()

    def broken(t, pos):
        if t == 5:
            raise RuntimeError("sensor fault at step 5")
        return sc0.measure(t, pos)

    sc = _scenario(measure=broken)
    path = tmp_path / "failed.mcap"
    with pytest.raises(RuntimeError, match="sensor fault"):
        record_mission(sc, _design(sc), _spec(sc, seed=1), path)
    log = replay.open_log(path)
    assert log.status == "failed"
    assert "sensor fault" in (log.error or "")
    assert log.message_counts.get("/controller/command", 0) == 5
