"""The §6.1 controllers: Riccati equations against closed forms and Monte Carlo, and the
chained-mass ranking of Fig. 10 (Lower Bound lowest, Exact at or below it).

Tolerances of Monte Carlo checks are 4 standard errors of the sample mean (sample std / √M),
or of the mean paired difference between two controllers flown on the same seeds.
"""

from __future__ import annotations

import io
from types import SimpleNamespace

import numpy as np
import pytest
from scipy.linalg import block_diag, expm, solve_discrete_are, solve_discrete_lyapunov

from pursuit_replay.errors import DesignError
from recorders.channels import PAPER_ALPHA, PAPER_BETA
from recorders.controllers import (
    CONTROLLER_NAMES,
    PAPER_PAIRING,
    design_controller,
    lqr,
    modified_riccati,
    tcp_like_finite_horizon,
)
from recorders.estimators import FrontalPointModel
from recorders.mission import MissionSpec, chained_mass_scenario, run_mission

# --- closed forms ------------------------------------------------------------------------------


def _scalar_riccati_root(a, b, q, r, alpha=1.0):
    # p = a²p + q − ᾱ a²b²p²/(r + b²p)
    #   ⇔ b²(1 − a² + ᾱa²) p² + (r(1 − a²) − q b²) p − q r = 0   (positive root)
    c2 = b**2 * (1 - a**2 + alpha * a**2)
    c1 = r * (1 - a**2) - q * b**2
    c0 = -q * r
    return (-c1 + np.sqrt(c1**2 - 4 * c2 * c0)) / (2 * c2)


def test_scalar_lqr_matches_quadratic_formula_and_python_control():
    import control

    a, b, q, r = 1.3, 0.7, 2.0, 0.5
    S, K = lqr(np.array([[a]]), np.array([[b]]), np.array([[q]]), np.array([[r]]))
    p = _scalar_riccati_root(a, b, q, r)
    np.testing.assert_allclose(S[0, 0], p, rtol=1e-12)
    np.testing.assert_allclose(K[0, 0], a * b * p / (r + b**2 * p), rtol=1e-12)
    Kc, Sc, _ = control.dlqr(a, b, q, r)  # an independent implementation
    np.testing.assert_allclose(S, Sc, rtol=1e-10)
    np.testing.assert_allclose(K, Kc, rtol=1e-10)


@pytest.mark.parametrize("alpha", [0.5, 0.8, 1.0])
def test_scalar_tcp_like_riccati_matches_quadratic_formula(alpha):
    a, b, q, r = 1.3, 0.7, 2.0, 0.5
    S, K = modified_riccati([[a]], [[b]], [[q]], [[r]], alpha)
    p = _scalar_riccati_root(a, b, q, r, alpha)
    np.testing.assert_allclose(S[0, 0], p, rtol=1e-10)
    # TCP-like gain is the usual form at the modified S (Imer et al. 2006)
    np.testing.assert_allclose(K[0, 0], a * b * p / (r + b**2 * p), rtol=1e-10)


def test_tcp_like_riccati_diverges_below_critical_probability():
    # scalar, b ≠ 0: a solution exists iff ᾱ > 1 − 1/a² (Schenato et al. 2007) = 0.408 here
    with pytest.raises(DesignError, match="no stabilising solution"):
        modified_riccati([[1.3]], [[0.7]], [[2.0]], [[0.5]], 0.35)
    S, _ = modified_riccati([[1.3]], [[0.7]], [[2.0]], [[0.5]], 0.45)
    assert np.isfinite(S).all()


def test_multichannel_riccati_with_one_channel_equals_single_channel():
    A = np.array([[1.1, 0.4], [-0.2, 0.9]])
    B = np.array([[0.3], [1.0]])
    W, U = np.diag([2.0, 1.0]), np.array([[0.7]])
    S1, K1 = modified_riccati(A, B, W, U, 0.65)  # scalar: all-or-none
    Sm, Km = modified_riccati(A, B, W, U, np.array([0.65]), mode="independent")
    np.testing.assert_allclose(Sm, S1, rtol=1e-10)
    np.testing.assert_allclose(Km, K1, rtol=1e-10)
    # with α = 1 both are the standard DARE
    S_d = solve_discrete_are(A, B, W, U)
    np.testing.assert_allclose(modified_riccati(A, B, W, U, np.array([1.0]))[0], S_d, rtol=1e-9)


def test_multichannel_differs_from_all_or_none_with_two_channels():
    # E[N M N] = N̄MN̄ + (N̄ − N̄²)∘diag(M) ≠ ᾱM when the channels are independent
    A = np.array([[1.1, 0.4], [-0.2, 0.9]])
    B, W, U = np.eye(2), np.eye(2), np.eye(2)
    S_tl, _ = modified_riccati(A, B, W, U, 0.7)
    S_il, _ = modified_riccati(A, B, W, U, np.array([0.7, 0.7]))
    assert np.abs(S_tl - S_il).max() > 1e-3


def _simulate_tcp_cost(A, B, W, U, gains, Qw, x0, alpha, mode, M, seed):
    """Monte Carlo cost of the time-varying state feedback with command losses."""
    rng = np.random.default_rng(seed)
    T = gains.shape[0]
    n, m = B.shape
    x = np.tile(x0, (M, 1))
    F = np.linalg.cholesky(Qw)
    cost = np.zeros(M)
    for t in range(T):
        u = -x @ gains[t].T
        if mode == "all-or-none":
            nu = (rng.random((M, 1)) < alpha) * np.ones((1, m))
        else:
            nu = rng.random((M, m)) < alpha
        ua = nu * u
        cost += np.einsum("ij,jk,ik->i", x, W, x) + np.einsum("ij,jk,ik->i", ua, U, ua)
        x = x @ A.T + ua @ B.T + rng.standard_normal((M, n)) @ F.T
    cost += np.einsum("ij,jk,ik->i", x, W, x)
    return cost


@pytest.mark.parametrize(
    "alpha, mode", [(0.7, "all-or-none"), (np.array([0.8, 0.5]), "independent")]
)
def test_tcp_like_predicted_cost_matches_monte_carlo(alpha, mode):
    A = np.array([[1.05, 0.3], [0.0, 0.9]])
    B = np.eye(2)
    W, U, Qw = np.eye(2), 0.5 * np.eye(2), 0.2 * np.eye(2)
    x0 = np.array([2.0, -1.0])
    T, M = 40, 4000
    J, gains = tcp_like_finite_horizon(A, B, W, U, alpha, Qw, x0, T, mode=mode)
    cost = _simulate_tcp_cost(A, B, W, U, gains, Qw, x0, alpha, mode, M, seed=17)
    se = cost.std(ddof=1) / np.sqrt(M)
    assert abs(cost.mean() - J) <= 4 * se, (cost.mean(), J, se)
    # power: the loss-blind LQR gains cost decisively more on the same loss process
    _, K_std = lqr(A, B, W, U)
    blind = _simulate_tcp_cost(A, B, W, U, np.repeat(K_std[None], T, 0), Qw, x0, alpha, mode,
                               M, seed=17)
    d = blind - cost
    assert d.mean() > 4 * d.std(ddof=1) / np.sqrt(M)


# --- the designs on a small integrated system ----------------------------------------------


def _coupled_model(rng, n_p=4, n_sites=3):
    A = rng.normal(size=(n_p, n_p))
    A *= 0.9 / np.max(np.abs(np.linalg.eigvals(A)))
    K = 0.4 * rng.normal(size=(n_p, n_sites))
    C = rng.normal(size=(n_sites, n_p))
    Re = 0.1 * np.eye(n_sites) + 0.02
    return SimpleNamespace(A=A, K=K, C=C, Re=Re)


def _local_model(n_sites=3, seed=0):
    rng = np.random.default_rng(seed)
    blocks = []
    for _ in range(n_sites):
        a1, a2 = rng.uniform(1.2, 1.6), -0.8
        blocks.append((np.array([[a1, 1.0], [a2, 0.0]]), np.array([[a1], [a2]]),
                       np.array([[1.0, 0.0]]), np.array([[0.2]])))
    A = block_diag(*[b[0] for b in blocks])
    K = block_diag(*[b[1] for b in blocks])
    C = block_diag(*[b[2] for b in blocks])
    Re = block_diag(*[b[3] for b in blocks])
    return SimpleNamespace(A=A, K=K, C=C, Re=Re)


@pytest.fixture(scope="module")
def small_models():
    rng = np.random.default_rng(3)
    return _coupled_model(rng), _local_model()


def _design(name, small_models, **kw):
    model, local = small_models
    args = dict(model=model, local_model=local, G=[1.0, 2.0, 0.5], r_phi=0.2,
                alpha=[0.7, 0.8, 0.6], beta=[0.6, 0.9, 0.7])
    args.update(kw)
    return design_controller(name, **args)


@pytest.mark.parametrize("name, alpha", [("all-or-none", None), ("mixed-loss", "vector")])
def test_structured_design_equals_full_value_iteration(small_models, name, alpha):
    d = _design(name, small_models)
    sysm = d.system
    W = 10.0 * sysm.W_error.T @ sysm.W_error
    U = np.eye(3)
    a = np.mean(d.alpha) if alpha is None else np.array(d.alpha)
    S, K = modified_riccati(sysm.A, sysm.B, W, U, a)
    np.testing.assert_allclose(d.S, S, rtol=1e-8, atol=1e-9)
    np.testing.assert_allclose(d.gain, K, rtol=1e-7, atol=1e-9)


def test_standard_designs_solve_the_dare(small_models):
    for name in ("naive", "lower-bound"):
        d = _design(name, small_models)
        sysm = d.system
        W = 10.0 * sysm.W_error.T @ sysm.W_error
        S = solve_discrete_are(sysm.A, sysm.B, W, np.eye(3))
        np.testing.assert_allclose(d.S, S, rtol=1e-8, atol=1e-10)
        np.testing.assert_allclose(
            d.P_est, solve_discrete_are(sysm.A.T, sysm.H.T, sysm.Q, sysm.R, s=sysm.S),
            rtol=1e-8, atol=1e-10,
        )
        assert d.control == "applied"


def test_all_or_none_uses_mean_probabilities(small_models):
    d = _design("all-or-none", small_models)
    assert d.alpha_prior == pytest.approx(np.mean([0.7, 0.8, 0.6]))
    assert d.control == "all-or-none"
    m = _design("mixed-loss", small_models)
    np.testing.assert_allclose(m.alpha_prior, [0.7, 0.8, 0.6])
    assert m.control == "independent"


def test_non_reacting_holds_and_loners_are_independent(small_models):
    nr = _design("non-reacting", small_models)
    lo = _design("loners", small_models)
    n_p = nr.system.n_p
    # ignores the FP estimate (zero up to rounding): holds on the reference
    assert np.abs(nr.K_pred[:, :n_p]).max() < 1e-12 * np.abs(nr.K_pred).max()
    assert np.abs(lo.K_pred[:, :n_p]).max() > 0.1  # pursues
    # site j's command depends on site j's states only: N independent LQGs
    site_of_state = np.r_[np.repeat(np.arange(3), 2), np.arange(3)]
    cross = site_of_state[None, :] != np.arange(3)[:, None]
    assert np.abs(lo.K_pred[cross]).max() < 1e-10
    assert np.abs(lo.P_est[np.ix_(site_of_state == 0, site_of_state == 1)]).max() < 1e-10


def test_design_errors_name_the_controller_and_matrix(small_models):
    model, local = small_models
    bad = SimpleNamespace(A=np.diag([1.02, 0.5, 0.5, 0.5]), K=model.K, C=model.C, Re=model.Re)
    with pytest.raises(DesignError, match=r"lower-bound.*(A_p|stabilising)"):
        _design("lower-bound", small_models, model=bad)
    with pytest.raises(DesignError, match=r"all-or-none.*A_p"):
        _design("all-or-none", small_models, model=bad)
    with pytest.raises(DesignError, match="unknown controller"):
        _design("optimal", small_models)
    with pytest.raises(DesignError, match="couples sites"):
        _design("loners", small_models, local_model=model)
    with pytest.raises(DesignError, match="exact needs"):
        _design("exact", small_models)
    with pytest.raises(DesignError, match="needs alpha"):
        _design("mixed-loss", small_models, alpha=None)
    with pytest.raises(DesignError, match=r"alpha\[1\]"):
        _design("mixed-loss", small_models, alpha=[0.5, 1.5, 0.5])
    with pytest.raises(DesignError, match="no stabilising solution"):
        _design("all-or-none", small_models, alpha=[0.0, 0.0, 0.0])
    with pytest.raises(TypeError):
        _design("naive", small_models, weight=3)  # unknown keyword


def test_design_arrays_round_trip_without_pickle(small_models):
    d = _design("mixed-loss", small_models)
    arrays = d.to_arrays()
    assert all(k.isidentifier() for k in arrays)
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    buf.seek(0)
    back = np.load(buf, allow_pickle=False)
    np.testing.assert_array_equal(back["controller_K_pred"], d.K_pred)
    assert str(back["controller_name"]) == "mixed-loss"


# --- chained-mass Monte Carlo (Fig. 10, left: Lower Bound lowest, Exact at or below) ---------


def _table2_chained_mass(members, steps, seed, n=8):
    """Paper §5.1, Table 2: kn = 0.02, kg = 0.048, bn = 0.3, bg = 0.01, w = 0.13 (0.26 last)."""
    kn, kg, bn, bg = 0.02, 0.048, 0.3, 0.01
    w = np.array([0.13] * (n - 1) + [0.26])
    lap = 2 * np.eye(n) - np.eye(n, k=1) - np.eye(n, k=-1)
    lap[0, 0] = lap[-1, -1] = 1.0
    ac = np.block([[np.zeros((n, n)), np.eye(n)],
                   [-(kg * np.eye(n) + kn * lap), -(bg * np.eye(n) + bn * lap)]])
    wc = np.zeros((2 * n, 2 * n))
    wc[n:, n:] = np.diag(w)
    e = expm(np.block([[-ac, wc], [np.zeros_like(ac), ac.T]]))  # Van Loan, dt = 1
    a_d = e[2 * n :, 2 * n :].T
    q_d = a_d @ e[: 2 * n, 2 * n :]
    q_d = 0.5 * (q_d + q_d.T)
    c_d = np.hstack([np.eye(n), np.zeros((n, n))])
    rng = np.random.default_rng(seed)
    x = np.zeros((members, 2 * n))
    j = np.arange(1, n + 1)
    x[:, :n] = 0.1 * np.sin(j * 2 * np.pi / (n - 1)) + 0.5 * rng.standard_normal((members, n))
    f = np.linalg.cholesky(q_d)
    p = np.empty((members, steps, n))
    for t in range(steps):
        p[:, t] = x[:, :n]
        x = x @ a_d.T + rng.standard_normal((members, 2 * n)) @ f.T
    return SimpleNamespace(p_tilde=p, A_d=a_d, Q_d=q_d, C_d=c_d, G=np.ones(n),
                           site_x=np.arange(n, dtype=float))


def _true_models(cm):
    """Coupled: the true system's innovations form. Local: per-site Yule–Walker AR(2)."""
    a, c, q = cm.A_d, cm.C_d, cm.Q_d
    r = 1e-9 * np.eye(c.shape[0])
    P = solve_discrete_are(a.T, c.T, q, r)
    re = c @ P @ c.T + r
    coupled = SimpleNamespace(A=a, K=a @ P @ c.T @ np.linalg.inv(re), C=c, Re=re)
    pi = solve_discrete_lyapunov(a, q)
    lam = [c @ np.linalg.matrix_power(a, k) @ pi @ c.T for k in range(3)]
    blocks = []
    for j in range(c.shape[0]):
        g0, g1, g2 = (lam[k][j, j] for k in range(3))
        a1, a2 = np.linalg.solve([[g0, g1], [g1, g0]], [g1, g2])
        s2 = g0 - a1 * g1 - a2 * g2
        blocks.append((np.array([[a1, 1.0], [a2, 0.0]]), np.array([[a1], [a2]]),
                       np.array([[1.0, 0.0]]), np.array([[s2]])))
    local = SimpleNamespace(A=block_diag(*[b[0] for b in blocks]),
                            K=block_diag(*[b[1] for b in blocks]),
                            C=block_diag(*[b[2] for b in blocks]),
                            Re=block_diag(*[b[3] for b in blocks]))
    return coupled, local


def _fly_all(cm, model, local, instances, r_phi_scaled=0.82):
    errs = {}
    sc0 = chained_mass_scenario(cm, instance=instances[0], model=model, local_model=local,
                                identification_rms=1.0)
    r_phi = r_phi_scaled * sc0.mean_abs_G**2
    for name in CONTROLLER_NAMES:
        d = design_controller(name, model=model, local_model=local, exact=sc0.exact, G=sc0.G,
                              r_phi=r_phi, alpha=PAPER_ALPHA, beta=PAPER_BETA)
        out = []
        for k in instances:
            sc = chained_mass_scenario(cm, instance=k, model=model, local_model=local,
                                       identification_rms=1.0)
            spec = MissionSpec.for_scenario(sc, channel=PAPER_PAIRING[name][1],
                                            alpha=PAPER_ALPHA, beta=PAPER_BETA, r_phi=r_phi,
                                            seed=1000 + k)
            res = run_mission(sc, d, spec)
            out.append(res.estimation_rms)
        errs[name] = np.array(out)
    return errs


def _assert_fig10_ranking(errs):
    lb = errs["lower-bound"]
    m = lb.size
    for name in ("non-reacting", "loners", "naive", "all-or-none", "mixed-loss"):
        d = errs[name] - lb  # paired: same instance, same seeds
        assert d.mean() > 4 * d.std(ddof=1) / np.sqrt(m), (name, d.mean(), d.std())
    d = errs["exact"] - lb
    assert d.mean() <= 4 * d.std(ddof=1) / np.sqrt(m) + 1e-12, d.mean()


def test_chained_mass_lower_bound_lowest_exact_at_or_below_true_models():
    cm = _table2_chained_mass(members=41, steps=176, seed=4)
    model, local = _true_models(cm)
    errs = _fly_all(cm, model, local, instances=list(range(25, 41)))
    _assert_fig10_ranking(errs)
    # with a linear field, estimation does not depend on positioning (§6.2.2): the two
    # local-model controllers estimate identically
    np.testing.assert_allclose(errs["non-reacting"], errs["loners"], rtol=1e-9)


@pytest.mark.slow
def test_chained_mass_ranking_with_project_ensemble_and_identification():
    from recorders import identification as ident
    from recorders.ensembles.chained_mass import chained_mass

    cm = chained_mass(members=41, steps=176, seed=4)
    data = np.asarray(cm.p_tilde)[:25]  # identification members; 25..40 are held out
    model = ident.identify_stochastic(data, 16)
    local = ident.identify_local(data)
    errs = _fly_all(cm, model, local, instances=list(range(25, 41)))
    _assert_fig10_ranking(errs)


def test_paper_pairing_covers_every_controller():
    assert set(PAPER_PAIRING) == set(CONTROLLER_NAMES)
    assert PAPER_PAIRING["naive"] == ("PC", "IL") and PAPER_PAIRING["all-or-none"] == ("TL", "IL")


def test_frontal_point_model_exact_has_no_cross_terms():
    cm = _table2_chained_mass(members=2, steps=3, seed=0)
    fp = FrontalPointModel.exact(cm.A_d, cm.C_d, cm.Q_d)
    assert not fp.S.any() and not fp.Rv.any()
