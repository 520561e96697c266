"""Stochastic subspace identification (paper §4.2) proven against theory.

Everything the identified model is compared with is computed here in closed form from the TRUE
generating system (Lyapunov solutions, Riccati closed forms, Bartlett's formula), never from
the code's own earlier output. Models are compared by invariants only: eigenvalues, output
covariances, canonical correlations, correlation coefficients, impulse responses.

Data are simulated by a loop written in this file (not by ``StochasticModel.simulate``, which is
itself tested against the closed form below).
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import scipy.linalg as sla
from scipy.optimize import linear_sum_assignment

from pursuit_replay.errors import IdentificationError
from recorders.identification import (
    WEIGHTINGS,
    IdentificationWarning,
    StochasticModel,
    correlation_coefficients,
    covariance_to_innovations,
    hankel_singular_values,
    identify_local,
    identify_stochastic,
    load_model,
    save_model,
)

N_OUT, N_STATE = 8, 16
RADIUS = 0.9  # every pole of the test model has |λ| = 0.9
R_BIG, T_BIG = 200, 500  # realizations × steps of the decisive data set


# --------------------------------------------------------------------------------------------
# the true systems and their closed forms
# --------------------------------------------------------------------------------------------


def random_innovations_model(rng: np.random.Generator, radius: float = RADIUS):
    """A random minimal innovations model (A, K, C, Re), n = 16, p = 8.

    A = U diag(R(θ_k)) Uᵀ with 2×2 rotation blocks of radius ``radius`` at angles θ_k equally
    spaced in [0.2, π − 0.2] and a random orthogonal U, so every |λ| = radius. C is random. K and
    Re are those of the Kalman filter of x⁺ = Ax + w, y = Cx + v with Cov w = I, Cov v = 0.1 I,
    so A − KC is stable (a valid innovations model, ρ(A − KC) ≈ 0.48 for the seed used).
    """
    n, p = N_STATE, N_OUT
    blocks = [
        radius * np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
        for a in np.linspace(0.2, math.pi - 0.2, n // 2)
    ]
    U, _ = np.linalg.qr(rng.standard_normal((n, n)))
    A = U @ sla.block_diag(*blocks) @ U.T
    C = rng.standard_normal((p, n)) / math.sqrt(n)
    Pi = sla.solve_discrete_are(A.T, C.T, np.eye(n), 0.1 * np.eye(p))
    Re = C @ Pi @ C.T + 0.1 * np.eye(p)
    K = A @ Pi @ C.T @ np.linalg.inv(Re)
    return A, K, C, Re


def true_covariances(A, K, C, Re, lags):
    """Closed form: P = APAᵀ + KReKᵀ, G = APCᵀ + KRe, Λ0 = CPCᵀ + Re, Λk = CA^{k-1}G, Λ-k = Λkᵀ."""
    P = sla.solve_discrete_lyapunov(A, K @ Re @ K.T)
    G = A @ P @ C.T + K @ Re
    L0 = C @ P @ C.T + Re
    out = []
    for k in lags:
        if k == 0:
            out.append(L0)
        else:
            M = C @ np.linalg.matrix_power(A, abs(k) - 1) @ G
            out.append(M if k > 0 else M.T)
    return np.stack(out), P, G, L0


def simulate_innovations(A, K, C, Re, R, T, rng):
    """R stationary realizations of T steps: x(0) ~ N(0, P), e ~ N(0, Re)."""
    n, p = A.shape[0], C.shape[0]
    P = sla.solve_discrete_lyapunov(A, K @ Re @ K.T)
    x = rng.multivariate_normal(np.zeros(n), P, size=R)
    e = rng.standard_normal((R, T, p)) @ np.linalg.cholesky(Re).T
    y = np.empty((R, T, p))
    for t in range(T):
        y[:, t] = x @ C.T + e[:, t]
        x = x @ A.T + e[:, t] @ K.T
    return y


def eigenvalue_standard_errors(A, K, Re, N):
    r"""Known-state least-squares standard error of each pole, E|δλ_k|² = (u_kᴴ Q u_k)(v_kᴴ P⁻¹ v_k)/N.

    Derivation: with the states known, Â = A + W Xᵀ(XXᵀ)⁻¹ and XXᵀ ≈ N P; first-order
    perturbation of a simple eigenvalue gives δλ_k = u_kᴴ δA v_k (rows u_kᴴ of V⁻¹, columns v_k
    of V), whose mean square is (u_kᴴ Q u_k)(v_kᴴ P⁻¹ v_k)/N with Q = K Re Kᵀ the state noise
    covariance and P the state covariance. Subspace identification estimates the states from
    finite horizons, which inflates this variance by a modest factor (VODM §3.3; about 1.2–1.5
    in trials with this model); the tests allow a factor of 2 (see ``EIG_Z``).
    """
    lam, V = np.linalg.eig(A)
    Vi = np.linalg.inv(V)
    P = sla.solve_discrete_lyapunov(A, K @ Re @ K.T)
    Q = K @ Re @ K.T
    uQu = np.real(np.einsum("ki,ij,kj->k", Vi, Q, Vi.conj()))
    vPv = np.real(np.einsum("ik,ij,jk->k", V.conj(), np.linalg.inv(P), V))
    return lam, np.sqrt(uQu * vPv / N)


# |δλ|² / E|δλ|² is ~Exp(1) for a complex-Gaussian error, so P(|δλ| > c σ) = exp(−c²). With σ up
# to 2× the known-state SE, c = 4 gives 8 SE and a per-pole false-alarm probability e⁻¹⁶ ≈ 1e-7.
EIG_Z = 8.0


def bartlett_standard_errors(A, K, C, Re, N, lags, M=400):
    r"""Standard error of the sample autocovariance γ̂_ij(k) from N samples (Bartlett 1946).

    N Var γ̂_ij(k) → Σ_m [γ_ii(m) γ_jj(m) + γ_ij(m+k) γ_ji(m−k)] for a Gaussian process, with the
    true γ from the closed form. The sum is truncated at |m| ≤ M = 400, where |λ|^M = 0.9^400
    ≈ 5e-19 makes the tail negligible. Independent realizations pooled give N = R · (columns).
    """
    kmax = max(lags)
    ms = np.arange(-M - kmax, M + kmax + 1)
    lam = true_covariances(A, K, C, Re, ms)[0]
    off = M + kmax
    core = np.arange(-M, M + 1)
    out = []
    for k in lags:
        g = lam[off + core]
        d = np.einsum("mii->mi", g)
        v = np.einsum("mi,mj->ij", d, d) + np.einsum("mij,mji->ij", lam[off + core + k], lam[off + core - k])
        out.append(np.sqrt(v / N))
    return np.stack(out)


# Bonferroni over the 6 lags × 64 entries = 384 (correlated) comparisons: with |z| ≤ 5 the
# Gaussian false-alarm probability is at most 384 · 2Φ(−5) ≈ 2e-4.
COV_Z = 5.0


def match_poles(true, est):
    """Optimal one-to-one pairing of two pole sets (Hungarian): (true, est, |difference|)."""
    D = np.abs(true[:, None] - est[None, :])
    r, c = linear_sum_assignment(D)
    return r, c, D[r, c]


def chained_mass_table2():
    """The chained mass of §5.1 built here from Table 2 (8 unit masses), exact dt = 1.

    ẍ = −K x − B ẋ + w, K = kg I + kn L, B = bg I + bn L (L: path-graph Laplacian, free ends),
    w white with intensities 0.13 (masses 1–7) and 0.26 (mass 8). A_d = expm(A_c), Q_d by
    Van Loan's method; state [positions, velocities]; outputs the positions.
    """
    N, kn, kg, bn, bg = 8, 0.02, 0.048, 0.3, 0.01
    lap = np.diag(np.r_[1.0, 2.0 * np.ones(N - 2), 1.0]) - np.eye(N, k=1) - np.eye(N, k=-1)
    Ac = np.block([[np.zeros((N, N)), np.eye(N)], [-(kg * np.eye(N) + kn * lap), -(bg * np.eye(N) + bn * lap)]])
    Bw = np.vstack([np.zeros((N, N)), np.eye(N)])
    Qc = Bw @ np.diag([0.13] * 7 + [0.26]) @ Bw.T
    n = 2 * N
    F = sla.expm(np.block([[-Ac, Qc], [np.zeros((n, n)), Ac.T]]))
    Ad = F[n:, n:].T
    Qd = Ad @ F[:n, n:]
    return Ac, Qc, Ad, 0.5 * (Qd + Qd.T), np.hstack([np.eye(N), np.zeros((N, N))])


def simulate_chained_mass(Ad, Qd, Cd, R, T, rng):
    P = sla.solve_discrete_lyapunov(Ad, Qd)
    x = rng.multivariate_normal(np.zeros(Ad.shape[0]), P, size=R)
    Lq = np.linalg.cholesky(Qd)
    y = np.empty((R, T, Cd.shape[0]))
    for t in range(T):
        y[:, t] = x @ Cd.T
        x = x @ Ad.T + rng.standard_normal((R, Ad.shape[0])) @ Lq.T
    return y


def assert_valid_model(m: StochasticModel) -> None:
    """Stable, Re ≻ 0, positive real (the forward Riccati equation has its stabilising solution)."""
    assert m.spectral_radius < 1.0
    assert np.linalg.eigvalsh(m.Re).min() > 0.0
    assert m.is_positive_real()
    K, Re = covariance_to_innovations(m.A, m.C, m.G, m.L0)  # raises if not positive real
    np.testing.assert_allclose(Re, m.Re, rtol=1e-7, atol=1e-9 * np.abs(m.Re).max())


# --------------------------------------------------------------------------------------------
# fixtures
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def truth():
    return random_innovations_model(np.random.default_rng(1))


@pytest.fixture(scope="module")
def big_data(truth):
    return simulate_innovations(*truth, R_BIG, T_BIG, np.random.default_rng(7))


@pytest.fixture(scope="module")
def chained():
    return chained_mass_table2()


@pytest.fixture(scope="module")
def chained_data(chained):
    # Stationary start: the paper's small initial condition (p_j(0) ~ 0.1–0.5 against a
    # stationary std of ~5) makes the data a transient; the identified model and its
    # simulations are stationary, so a stationary start compares like with like.
    _, _, Ad, Qd, Cd = chained
    return simulate_chained_mass(Ad, Qd, Cd, 25, 176, np.random.default_rng(3))


# --------------------------------------------------------------------------------------------
# covariance → innovations
# --------------------------------------------------------------------------------------------


def test_covariance_to_innovations_scalar_closed_form():
    # x⁺ = a x + w, y = x + v, Var w = q, Var v = r. Σ = q/(1−a²), G = aΣ, Λ0 = Σ + r; the
    # Kalman prediction variance solves Π² + (r − a²r − q)Π − qr = 0, Re = Π + r, K = aΠ/Re.
    a, q, r = 0.8, 0.5, 0.3
    Sigma = q / (1 - a * a)
    b = q + (a * a - 1) * r
    Pi = 0.5 * (b + math.sqrt(b * b + 4 * q * r))
    K, Re = covariance_to_innovations(np.array([[a]]), np.array([[1.0]]), np.array([[a * Sigma]]), np.array([[Sigma + r]]))
    assert abs(Re[0, 0] - (Pi + r)) < 1e-12
    assert abs(K[0, 0] - a * Pi / (Pi + r)) < 1e-12


def test_covariance_to_innovations_recovers_K_and_Re(truth):
    A, K, C, Re = truth
    _, _, G, L0 = true_covariances(A, K, C, Re, [0])
    K2, Re2 = covariance_to_innovations(A, C, G, L0)
    np.testing.assert_allclose(K2, K, rtol=0, atol=1e-10)
    np.testing.assert_allclose(Re2, Re, rtol=0, atol=1e-10)


def test_covariance_to_innovations_recovers_chained_mass(chained):
    # the chained mass has no measurement noise; its innovations form comes from the Kalman DARE
    _, _, Ad, Qd, Cd = chained
    Pi = sla.solve_discrete_are(Ad.T, Cd.T, Qd, 1e-13 * np.eye(8))
    Re = Cd @ Pi @ Cd.T
    K = Ad @ Pi @ Cd.T @ np.linalg.inv(Re)
    Sigma = sla.solve_discrete_lyapunov(Ad, Qd)
    K2, Re2 = covariance_to_innovations(Ad, Cd, Ad @ Sigma @ Cd.T, Cd @ Sigma @ Cd.T)
    # Re here is ~0.03–0.13 against Λ0 ~ 25: agreement to 1e-8 relative of Λ0
    np.testing.assert_allclose(Re2, Re, atol=1e-8 * np.abs(Cd @ Sigma @ Cd.T).max())
    np.testing.assert_allclose(K2, K, atol=1e-6)


def test_covariance_to_innovations_rejects_non_positive_real(truth):
    A, K, C, Re = truth
    _, _, G, L0 = true_covariances(A, K, C, Re, [0])
    with pytest.raises(IdentificationError, match="not positive real"):
        covariance_to_innovations(A, C, G, 0.2 * L0)
    with pytest.raises(IdentificationError, match="shapes"):
        covariance_to_innovations(A, C, G.T, L0)


# --------------------------------------------------------------------------------------------
# the 8-output, order-16 model: eigenvalues, covariances, canonical correlations
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("weighting", WEIGHTINGS)
def test_identified_poles_match_truth(truth, big_data, weighting):
    # A and C from the state least squares are consistent for any finite horizons (the
    # innovation y_i − C X̂_i is orthogonal to X̂_i), so the paper's 4/4 horizons are used.
    A, K, C, Re = truth
    m = identify_stochastic(big_data, N_STATE, future=4, past=4, weighting=weighting)
    assert_valid_model(m)
    assert m.order == N_STATE and m.weighting == weighting
    J = R_BIG * (T_BIG - 8 + 1)
    lam, se = eigenvalue_standard_errors(A, K, Re, J)
    r, c, d = match_poles(lam, m.eigenvalues)
    # typical SE here is ~1.5e-3, so the test pins every pole to about ±0.012
    assert np.all(d <= EIG_Z * se[r]), (d / se[r]).max()
    assert abs(m.spectral_radius - RADIUS) <= EIG_Z * se.max()


def test_identified_covariances_match_truth(truth, big_data):
    # Algorithm 3's covariances carry a bias of order ρ(A − KC)^(2·past) (the non-steady Kalman
    # states of a finite past). With ρ(A − KC) ≈ 0.48 and past = 8 it is ~1e-5 of Λ0, far below
    # the sampling error (~1% of Λ0), so the comparison below is against sampling error alone.
    A, K, C, Re = truth
    assert np.max(np.abs(np.linalg.eigvals(A - K @ C))) ** 16 < 1e-4
    m = identify_stochastic(big_data, N_STATE, future=4, past=8, weighting="cva")
    assert_valid_model(m)
    lags = list(range(6))
    lam_true = true_covariances(A, K, C, Re, lags)[0]
    J = R_BIG * (T_BIG - 12 + 1)
    se = bartlett_standard_errors(A, K, C, Re, J, lags)
    z = np.abs(m.output_covariances(lags) - lam_true) / se
    assert z.max() <= COV_Z, z.max(axis=(1, 2))
    # and as a whole: the mean squared standardised error is ~1 for an efficient estimate
    # (χ² of 384 correlated terms; 2 is far in its tail), i.e. it matches the sample covariance
    assert np.mean(z**2) <= 2.0
    # negative lags are transposes
    np.testing.assert_allclose(m.output_covariances([-3])[0], m.output_covariances(3).T)


def test_cva_singular_values_are_canonical_correlations(truth, big_data):
    # Population canonical correlations between past and future from the exact block-Toeplitz
    # covariance: singular values of L_f⁻¹ Σ_fp L_p⁻ᵀ. The first n are those of the model, the
    # rest are exactly zero (rank n).
    A, K, C, Re = truth
    f = p = 4
    lam = true_covariances(A, K, C, Re, range(f + p))[0]
    k = f + p
    T = np.block([[lam[a - b] if a >= b else lam[b - a].T for b in range(k)] for a in range(k)])
    P = p * N_OUT
    Lp = np.linalg.cholesky(T[:P, :P])
    Lf = np.linalg.cholesky(T[P:, P:])
    rho = np.linalg.svd(np.linalg.solve(Lf, T[P:, :P]) @ np.linalg.inv(Lp).T, compute_uv=False)
    assert rho[N_STATE - 1] > 0.5 and rho[N_STATE] < 1e-8
    s = hankel_singular_values(big_data, future=f, past=p, weighting="cva")
    J = R_BIG * (T_BIG - k + 1)
    # The asymptotic SE of a non-zero sample canonical correlation is (1 − ρ²)/√N for i.i.d.
    # columns (Hotelling 1936); overlapping Hankel columns are serially dependent, which
    # inflates it modestly (~1.3× in trials). Allow 3σ at 2× inflation: 6 (1 − ρ²)/√J.
    tol = 6 * (1 - rho[:N_STATE] ** 2) / math.sqrt(J)
    assert np.all(np.abs(s[:N_STATE] - rho[:N_STATE]) <= tol)
    # the null ones: the largest of q × q null sample canonical correlations is near
    # (√q + √q)/√N (edge of the Wachter law); allow twice that for the dependence.
    assert s[N_STATE:].max() <= 2 * (2 * math.sqrt(P)) / math.sqrt(J)

def test_model_carries_hankel_singular_values(chained_data):
    for w in WEIGHTINGS:
        s = hankel_singular_values(chained_data, future=5, past=3, weighting=w)
        m = identify_stochastic(chained_data, 16, future=5, past=3, weighting=w)
        np.testing.assert_allclose(m.hankel_singular_values, s)
        assert s.size == 3 * 8 and np.all(np.diff(s) <= 0)
        if w == "cva":  # canonical correlations
            assert 0.0 <= s[-1] and s[0] <= 1.0 + 1e-12


def test_simulate_matches_closed_form(truth):
    A, K, C, Re = truth
    m = StochasticModel(A=A, K=K, C=C, Re=Re, hankel_singular_values=[], order=16, future=0, past=0, weighting="exact")
    lags = [0, 1, 2]
    np.testing.assert_allclose(m.output_covariances(lags), true_covariances(A, K, C, Re, lags)[0], atol=1e-12)
    R, T = 100, 400
    y = m.simulate(T, rng=np.random.default_rng(11), realizations=R)
    assert y.shape == (R, T, N_OUT)
    samp = np.stack([np.einsum("rti,rtj->ij", y[:, k:], y[:, : T - k]) / (R * (T - k)) for k in lags])
    se = bartlett_standard_errors(A, K, C, Re, R * (T - max(lags)), lags)
    assert (np.abs(samp - m.output_covariances(lags)) / se).max() <= COV_Z
    # impulse response of the innovations filter: I, CK, CAK, ...
    h = m.impulse_response(3)
    np.testing.assert_allclose(h[0], np.eye(N_OUT))
    np.testing.assert_allclose(h[2], C @ A @ K, atol=1e-12)
    # spectrum = H Re Hᴴ integrates to Λ0 (Parseval): mean over a fine uniform grid
    w = np.linspace(-math.pi, math.pi, 4096, endpoint=False)
    np.testing.assert_allclose(m.spectral_density(w).mean(axis=0).real, m.L0, atol=1e-9)
    with pytest.raises(TypeError):
        m.simulate(10, rng=0)  # type: ignore[arg-type]


# --------------------------------------------------------------------------------------------
# the chained mass (§5.1, Fig. 3)
# --------------------------------------------------------------------------------------------


def test_chained_mass_builder_is_exact(chained):
    # the exact discretisation preserves the stationary covariance: dlyap(A_d, Q_d) equals the
    # continuous Lyapunov solution A_c P + P A_cᵀ + Q_c = 0
    Ac, Qc, Ad, Qd, _ = chained
    Pc = sla.solve_continuous_lyapunov(Ac, -Qc)
    np.testing.assert_allclose(sla.solve_discrete_lyapunov(Ad, Qd), Pc, rtol=1e-8, atol=1e-10)
    # slowest pole: uniform mode, Re s = −bg/2, so |λ| = e^(−0.005) (LIBRARY-NOTES: 0.995)
    assert abs(np.abs(np.linalg.eigvals(Ad)).max() - math.exp(-0.005)) < 1e-12


def test_chained_mass_identification_reproduces_correlations(chained, chained_data):
    _, _, Ad, Qd, Cd = chained
    y = chained_data  # 25 realizations × 176 steps, the paper's setting
    m = identify_stochastic(y, 16, future=4, past=4, weighting="cva")
    assert_valid_model(m)
    # the true innovations form of the chained mass, for the pole standard errors
    Pi = sla.solve_discrete_are(Ad.T, Cd.T, Qd, 1e-13 * np.eye(8))
    Re = Cd @ Pi @ Cd.T
    K = Ad @ Pi @ Cd.T @ np.linalg.inv(Re)
    lam, se = eigenvalue_standard_errors(Ad, K, Re, 25 * (176 - 7))
    k = np.argmax(np.abs(lam))
    assert abs(m.spectral_radius - abs(lam[k])) <= EIG_Z * se[k]  # 0.995 ± ~0.012
    # Fig. 3b: correlation coefficients of site 1 with the others, per instance, in the data
    # and in 400 simulated instances of the identified model of the same length. Each mean's
    # sampling error: sd/√25 for the data and sd/√400 for the simulations; |z| ≤ 4 over the 7
    # sites is a false alarm with probability < 7 · 6e-5. (The model was fitted to these data,
    # which makes the comparison, if anything, tighter than the independent-sample SE.)
    sims = m.simulate(176, rng=np.random.default_rng(5), realizations=400)
    rd = correlation_coefficients(y)[:, 0, 1:]
    rm = correlation_coefficients(sims)[:, 0, 1:]
    se_c = np.sqrt(rd.var(axis=0, ddof=1) / rd.shape[0] + rm.var(axis=0, ddof=1) / rm.shape[0])
    z = (rd.mean(axis=0) - rm.mean(axis=0)) / se_c
    assert np.all(np.abs(z) <= 4.0), z
    assert rd.mean(axis=0)[0] > 0.8  # strong neighbour coupling, as in Fig. 3b


def test_chained_mass_local_models_lose_coupling(chained, chained_data):
    _, _, Ad, Qd, Cd = chained
    y = chained_data
    loc = identify_local(y, order=2)
    assert_valid_model(loc)
    assert loc.order == 16 and len(loc.blocks) == 8
    for b in loc.blocks:
        assert b.order == 2 and b.n_outputs == 1
        assert_valid_model(b)
    # block structure: no coupling between sites in the stationary covariances (Fig. 3a right)
    L = loc.output_covariances([0, 1, 5])
    assert np.abs(L * (1 - np.eye(8))).max() == 0.0
    # each site's block is the single-site identification
    b3 = identify_stochastic(y[:, :, 3:4], 2)
    np.testing.assert_allclose(np.sort_complex(b3.eigenvalues), np.sort_complex(loc.blocks[3].eigenvalues))
    # per-site variances agree with the true stationary variance within sampling error
    # (Bartlett: N Var γ̂(0) = 2 Σ_m γ(m)², from the true chained mass; pooled N = 25 · 176;
    # 4 SE each for the 8 sites, plus the model's own bias is well inside that)
    P = sla.solve_discrete_lyapunov(Ad, Qd)
    g, AkP = [], P
    for _ in range(2000):  # γ(k) = C A^k P Cᵀ; 0.995^2000 ≈ 4e-5
        g.append(np.diag(Cd @ AkP @ Cd.T))
        AkP = Ad @ AkP
    g = np.array(g)
    se = np.sqrt(2 * (2 * (g**2).sum(axis=0) - g[0] ** 2) / (25 * 176))
    assert np.all(np.abs(np.diag(L[0]) - g[0]) <= 4 * se)


# --------------------------------------------------------------------------------------------
# an independent implementation (single series)
# --------------------------------------------------------------------------------------------


def test_poles_agree_with_nfoursid_single_series(truth):
    nfoursid = pytest.importorskip("nfoursid.nfoursid")
    pd = pytest.importorskip("pandas")
    A, K, C, Re = truth
    T = 2000
    y = simulate_innovations(A, K, C, Re, 1, T, np.random.default_rng(21))[0]
    df = pd.DataFrame(y, columns=[f"y{j}" for j in range(N_OUT)])
    nf = nfoursid.NFourSID(df, output_columns=list(df.columns), num_block_rows=4)
    nf.subspace_identification()
    ss, _ = nf.system_identification(rank=N_STATE)
    ours = identify_stochastic(y[None], N_STATE, future=4, past=4)
    assert_valid_model(ours)
    lam, se = eigenvalue_standard_errors(A, K, Re, T - 7)
    for est in (np.linalg.eigvals(ss.a), ours.eigenvalues):
        r, c, d = match_poles(lam, est)
        assert np.all(d <= EIG_Z * se[r])
    # and with each other, loosely (both errors add)
    _, _, d = match_poles(np.linalg.eigvals(ss.a), ours.eigenvalues)
    assert d.max() <= 2 * EIG_Z * se.max()


# --------------------------------------------------------------------------------------------
# stability enforcement, prefilter, input forms, storage, errors
# --------------------------------------------------------------------------------------------


def test_unstable_least_squares_pole_is_reflected():
    # An explosive AR(1), y(t+1) = 1.03 y(t) + e: the least-squares pole is ≈ 1.03 (SE
    # ≈ √(1/Σy²) tiny), so the returned model must reflect it to ≈ 1/1.03 and warn.
    rng = np.random.default_rng(2)
    R, T, a = 10, 150, 1.03
    y = np.zeros((R, T, 1))
    y[:, 0, 0] = rng.standard_normal(R)
    for t in range(1, T):
        y[:, t, 0] = a * y[:, t - 1, 0] + rng.standard_normal(R)
    with pytest.warns(IdentificationWarning, match="unstable"):
        m = identify_stochastic(y, 1, future=2, past=2)
    assert_valid_model(m)
    assert abs(m.eigenvalues[0].real - 1 / a) < 0.01


def test_prefilter(chained_data):
    from scipy import signal

    # chained mass (power below 0.1 of Nyquist) plus white noise of variance 4
    y = chained_data + 2.0 * np.random.default_rng(8).standard_normal(chained_data.shape)
    m = identify_stochastic(y, 16, prefilter=0.2)
    assert_valid_model(m)
    # it is a zero-phase 2nd-order Butterworth low-pass along time, nothing else
    b, a = signal.butter(2, 0.2)
    ref = identify_stochastic(signal.filtfilt(b, a, y, axis=1), 16)
    np.testing.assert_allclose(m.eigenvalues, ref.eigenvalues)
    np.testing.assert_allclose(m.L0, ref.L0)
    # Without the prefilter the white noise makes the model's Kalman predictor slow, and the
    # finite-past bias ρ(A − KC)^(2·past) of the covariance step large: that is reported.
    raw = identify_stochastic(y, 16, future=4, past=4)
    assert raw.finite_past_bias > 0.05 > m.finite_past_bias
    assert raw.finite_past_bias == pytest.approx(raw.predictor_radius**8)
    for bad in (0.0, 1.0, -0.2):
        with pytest.raises(IdentificationError, match="prefilter"):
            identify_stochastic(chained_data, 16, prefilter=bad)


def test_xarray_input_any_dim_order(chained_data):
    xr = pytest.importorskip("xarray")
    da = xr.DataArray(
        chained_data, dims=("member", "time", "site"),
        coords={"member": np.arange(100, 125), "site": [f"fp{j}" for j in range(8)]},
    ).transpose("site", "member", "time")
    m_np = identify_stochastic(chained_data, 16)
    m_xr = identify_stochastic(da, 16)
    np.testing.assert_allclose(np.sort_complex(m_xr.eigenvalues), np.sort_complex(m_np.eigenvalues), atol=1e-12)
    # a NaN is reported with the member and site labels
    bad = da.copy()
    bad.loc[dict(member=107, site="fp5")] = np.nan
    with pytest.raises(IdentificationError, match=r"member 107, site fp5, time step 0"):
        identify_stochastic(bad, 16)
    with pytest.raises(IdentificationError, match="dims"):
        identify_stochastic(da.rename(site="fp"), 16)


def test_bad_input_errors(chained_data):
    y = chained_data.copy()
    y[3, 40, 5] = np.inf
    with pytest.raises(IdentificationError, match=r"member 3, site 5, time step 40"):
        identify_stochastic(y, 16)
    with pytest.raises(IdentificationError, match="too short"):
        identify_stochastic(chained_data[:, :6], 4)
    with pytest.raises(IdentificationError, match="too little data"):
        identify_stochastic(chained_data[:1, :20], 4)
    with pytest.raises(IdentificationError, match="order 25 is too large"):
        identify_stochastic(chained_data, 25)
    with pytest.raises(IdentificationError, match="weighting"):
        identify_stochastic(chained_data, 16, weighting="moesp")  # type: ignore[arg-type]
    with pytest.raises(IdentificationError, match="shape"):
        identify_stochastic(chained_data[0], 16)
    with pytest.raises(TypeError):
        identify_stochastic(chained_data, 16, horizon=4)  # type: ignore[call-arg]
    with pytest.raises(TypeError):
        identify_stochastic(chained_data, 16, 4)  # type: ignore[misc]  # options keyword-only
    flat = chained_data.copy()
    flat[:, :, 2] = 1.5
    with pytest.raises(IdentificationError, match="site 2 is constant"):
        identify_stochastic(flat, 8)


def test_save_load_round_trip(tmp_path, chained_data):
    m = identify_stochastic(chained_data, 16, future=5, past=4, weighting="pc")
    loc = identify_local(chained_data)
    for model in (m, loc):
        path = tmp_path / "model.npz"
        save_model(path, model)
        with np.load(path, allow_pickle=False) as z:  # plain arrays only
            assert all(z[k].dtype != object for k in z.files)
        back = load_model(path)
        for name in ("A", "K", "C", "Re", "hankel_singular_values"):
            np.testing.assert_array_equal(getattr(back, name), getattr(model, name))
        assert (back.order, back.future, back.past, back.weighting) == (model.order, model.future, model.past, model.weighting)
        assert len(back.blocks) == len(model.blocks)
    assert back.blocks[4].order == 2
    # prefixed arrays (several models in one attachment)
    d = {**m.to_arrays("coupled_"), **loc.to_arrays("local_")}
    assert StochasticModel.from_arrays(d, prefix="local_").order == 16
    with pytest.raises(IdentificationError, match="coupled_A"):
        StochasticModel.from_arrays({k: v for k, v in d.items() if k != "coupled_A"}, prefix="coupled_")
    ds = m.to_xarray()
    assert ds["A"].dims == ("state", "state_") and ds.attrs["weighting"] == "pc"
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not an npz")
    with pytest.raises(IdentificationError, match="bad.npz"):
        load_model(bad)


def test_model_is_immutable(chained_data):
    m = identify_stochastic(chained_data, 4)
    with pytest.raises(ValueError):
        m.A[0, 0] = 1.0
    with pytest.raises(AttributeError):
        m.order = 3  # type: ignore[misc]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert m.is_positive_real()


# --------------------------------------------------------------------------------------------
# figures and the command line
# --------------------------------------------------------------------------------------------


def test_figures(tmp_path, chained_data):
    pytest.importorskip("matplotlib")
    xr = pytest.importorskip("xarray")
    from recorders import plots

    m = identify_stochastic(chained_data, 16)
    fig = plots.hankel_singular_values_figure(m.hankel_singular_values, 16)
    bars = fig.axes[0].patches
    assert len(bars) == 32
    assert sum(1 for b in bars if b.get_facecolor()[:3] == (1.0, 1.0, 1.0)) == 16  # Fig. 4: white = order
    s = np.linspace(-1, 1, 11)
    slices = xr.DataArray(
        np.random.default_rng(0).standard_normal((3, 8, 11)), dims=("member", "site", "s"),
        coords={"s": s, "G": ("site", np.ones(8))}, attrs={"level": 0.0, "step": 30},
    )
    written = plots.identification_figures(
        tmp_path, data=chained_data, model=m, local_model=identify_local(chained_data),
        rng=np.random.default_rng(1), slices=slices, n_simulations=10,
    )
    assert set(written) == {"hankel_singular_values", "correlations", "traces", "c2_slices"}
    for path in written.values():
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(TypeError):
        plots.identification_figures(tmp_path, data=chained_data, model=m, rng=1)  # type: ignore[arg-type]


def test_command_rejects_unknown_ensemble(capsys):
    from pursuit_replay.cli import main

    assert main(["identify", "no-such-ensemble.nc"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no-such-ensemble.nc" in err[0]


def _has_build() -> bool:
    try:
        from recorders import ensembles
    except ImportError:
        return False
    return hasattr(ensembles, "build")


@pytest.mark.skipif(not _has_build(), reason="recorders.ensembles.build not available yet")
def test_command_chained_mass(tmp_path, capsys):
    from pursuit_replay.cli import main

    model_path = tmp_path / "m.npz"
    rc = main(["identify", "chained-mass", "--members", "25", "--plots", str(tmp_path / "png"),
               "--save-model", str(model_path)])
    out = capsys.readouterr().out
    assert rc == 0
    assert "P5" in out and "P6" in out  # the constraint report
    assert "order 16" in out and "positive real: yes" in out
    m = load_model(model_path)
    assert_valid_model(m)
    assert abs(m.spectral_radius - math.exp(-0.005)) < 0.02
    assert {p.name for p in (tmp_path / "png").iterdir()} == {
        "hankel_singular_values.png", "hankel_weightings.png", "correlations.png", "traces.png",
        "c2_slices.png"}
    # the amplitude per site and the singular values under both weightings, the model's marked
    assert "FP amplitude per site [grid cells]:" in out
    assert "Hankel singular values, cva (the model's):" in out
    assert "Hankel singular values, pc:" in out
