"""Physics of the double-gyre solver (paper §5.2): operators, steady limits, instability.

Everything is checked against closed forms (sine modes of the discrete Laplacian, the AB3
and RK3 stability polynomials, Sverdrup balance), against independent computations (a slicing
implementation of Arakawa's formula, a sparse direct steady solve vs time stepping) or against
the scheme's known order — never against the code's own earlier output. Small grids and short
times keep the file well under a minute.
"""

from __future__ import annotations

import json
import importlib
import math

import numpy as np
import pytest

from pursuit_replay.errors import EnsembleError
from recorders.ensembles.double_gyre import (
    GyreParameters,
    PoissonSolver,
    ab3_stable_dt,
    arakawa_jacobian,
    integrate,
    laplacian,
    spin_up,
    steady_state,
)

# the package re-exports the function double_gyre under the module's name: get the module
dg = importlib.import_module("recorders.ensembles.double_gyre")


@pytest.fixture(scope="module")
def gyre_cache(tmp_path_factory: pytest.TempPathFactory) -> str:
    return str(tmp_path_factory.mktemp("gyre-cache"))


@pytest.fixture()
def cache_env(monkeypatch: pytest.MonkeyPatch, gyre_cache: str) -> str:
    monkeypatch.setenv("PURSUIT_REPLAY_CACHE", gyre_cache)
    return gyre_cache


# ------------------------------------------------------------------------------------------
# Poisson solver
# ------------------------------------------------------------------------------------------


def _mode(p: GyreParameters, k: int, l: int) -> np.ndarray:
    x, y = p.grid(walls=False)
    return np.sin(l * np.pi * y / 2.0)[:, None] * np.sin(k * np.pi * x)[None, :]


def test_poisson_inverts_a_discrete_sine_mode_exactly() -> None:
    p = GyreParameters(n=16, rossby=1e-3, reynolds=1.0)
    ny, nx = p.interior_shape
    d = p.dx
    for k, l in ((1, 1), (3, 5), (15, 31), (7, 2)):
        psi = _mode(p, k, l)
        # closed-form eigenvalue of the 5-point Laplacian for this mode
        lam = (2 * math.cos(k * math.pi * d) - 2 + 2 * math.cos(l * math.pi * d / 2) - 2) / d**2
        got = PoissonSolver(nx, ny, d).solve(lam * psi)
        assert np.max(np.abs(got - psi)) < 1e-12


def test_poisson_inverts_the_five_point_laplacian_of_random_data() -> None:
    p = GyreParameters(n=32, rossby=1e-3, reynolds=1.0)
    ny, nx = p.interior_shape
    zeta = np.random.default_rng(4).standard_normal((3, ny, nx))
    psi = PoissonSolver(nx, ny, p.dx).solve(zeta)
    pad = np.zeros((3, ny + 2, nx + 2))
    pad[:, 1:-1, 1:-1] = psi
    # the 5-point stencil written out here, independently of the module
    lap = (pad[:, 2:, 1:-1] + pad[:, :-2, 1:-1] + pad[:, 1:-1, 2:] + pad[:, 1:-1, :-2]
           - 4 * pad[:, 1:-1, 1:-1]) / p.dx**2
    assert np.max(np.abs(lap - zeta)) < 1e-9 * np.max(np.abs(zeta))


def test_poisson_is_second_order_against_the_continuous_laplacian() -> None:
    errs = []
    for n in (16, 32, 64):
        p = GyreParameters(n=n, rossby=1e-3, reynolds=1.0)
        ny, nx = p.interior_shape
        psi = _mode(p, 2, 3)
        zeta = -(4 * math.pi**2 + 9 * math.pi**2 / 4) * psi  # continuous ∇² of the mode
        errs.append(np.max(np.abs(PoissonSolver(nx, ny, p.dx).solve(zeta) - psi)))
    orders = [math.log2(errs[i] / errs[i + 1]) for i in range(2)]
    assert all(1.9 < o < 2.1 for o in orders), orders


# ------------------------------------------------------------------------------------------
# Arakawa Jacobian
# ------------------------------------------------------------------------------------------


def _arakawa_reference(p: np.ndarray, z: np.ndarray, d: float) -> np.ndarray:
    """Arakawa (1966) eq. (46) written with slices, independently of the module's kernel."""
    def at(a: np.ndarray, di: int, dj: int) -> np.ndarray:  # value at (y + dj, x + di)
        ny, nx = a.shape[-2] - 2, a.shape[-1] - 2
        return a[..., 1 + dj : 1 + dj + ny, 1 + di : 1 + di + nx]

    E, W_, N, S = (1, 0), (-1, 0), (0, 1), (0, -1)
    NE, NW, SE, SW = (1, 1), (-1, 1), (1, -1), (-1, -1)
    P = lambda o: at(p, *o)  # noqa: E731
    Z = lambda o: at(z, *o)  # noqa: E731
    jpp = (P(E) - P(W_)) * (Z(N) - Z(S)) - (P(N) - P(S)) * (Z(E) - Z(W_))
    jpx = (P(E) * (Z(NE) - Z(SE)) - P(W_) * (Z(NW) - Z(SW))
           - P(N) * (Z(NE) - Z(NW)) + P(S) * (Z(SE) - Z(SW)))
    jxp = (Z(N) * (P(NE) - P(NW)) - Z(S) * (P(SE) - P(SW))
           - Z(E) * (P(NE) - P(SE)) + Z(W_) * (P(NW) - P(SW)))
    out = np.zeros_like(p)
    out[..., 1:-1, 1:-1] = (jpp + jpx + jxp) / (12 * d * d)
    return out


def _random_fields(shape: tuple[int, ...], seed: int, walls_zero: bool) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    a, b = rng.standard_normal(shape), rng.standard_normal(shape)
    if walls_zero:
        for f in (a, b):
            f[..., 0, :] = f[..., -1, :] = f[..., :, 0] = f[..., :, -1] = 0.0
    return a, b


def test_arakawa_matches_the_textbook_formula_for_any_boundary_values() -> None:
    a, b = _random_fields((2, 21, 13), 0, walls_zero=False)
    d = 0.05
    assert np.allclose(arakawa_jacobian(a, b, d), _arakawa_reference(a, b, d), rtol=0, atol=1e-11)


def test_arakawa_conserves_energy_and_enstrophy_and_is_antisymmetric() -> None:
    psi, zeta = _random_fields((3, 33, 17), 1, walls_zero=True)
    d = 1 / 16
    J = arakawa_jacobian(psi, zeta, d)
    scale = np.sum(np.abs(psi * J))  # the sum of magnitudes: round-off is ~1e-16 of it
    for m in range(3):
        assert abs(np.sum(psi[m] * J[m])) < 1e-13 * scale  # energy
        assert abs(np.sum(zeta[m] * J[m])) < 1e-13 * np.sum(np.abs(zeta * J))  # enstrophy
    assert np.max(np.abs(J + arakawa_jacobian(zeta, psi, d))) < 1e-12 * np.max(np.abs(J))
    assert np.max(np.abs(arakawa_jacobian(psi, psi, d))) < 1e-12 * np.max(np.abs(J))


def test_arakawa_is_second_order_for_smooth_fields() -> None:
    errs = []
    for n in (16, 32, 64):
        p = GyreParameters(n=n, rossby=1e-3, reynolds=1.0)
        x, y = p.grid()
        X, Y = np.meshgrid(x, y)
        a = np.sin(np.pi * X) * np.sin(np.pi * Y / 2)
        b = np.cos(2 * X + Y) * X * (1 - X)
        # analytic a_x b_y - a_y b_x
        ax, ay = np.pi * np.cos(np.pi * X) * np.sin(np.pi * Y / 2), np.pi / 2 * np.sin(np.pi * X) * np.cos(np.pi * Y / 2)
        bx = -2 * np.sin(2 * X + Y) * X * (1 - X) + np.cos(2 * X + Y) * (1 - 2 * X)
        by = -np.sin(2 * X + Y) * X * (1 - X)
        exact = ax * by - ay * bx
        errs.append(np.max(np.abs(arakawa_jacobian(a, b, p.dx) - exact)[1:-1, 1:-1]))
    orders = [math.log2(errs[i] / errs[i + 1]) for i in range(2)]
    assert all(1.8 < o < 2.2 for o in orders), orders


def test_laplacian_of_a_quadratic_is_exact() -> None:
    p = GyreParameters(n=16, rossby=1e-3, reynolds=1.0)
    x, y = p.grid()
    X, Y = np.meshgrid(x, y)
    lap = laplacian(3 * X**2 - Y**2 + X * Y, p.dx)
    assert np.allclose(lap[1:-1, 1:-1], 6 - 2, atol=1e-9)


# ------------------------------------------------------------------------------------------
# Time stepping: the AB3 region and the step control
# ------------------------------------------------------------------------------------------


def test_ab3_stability_radius_matches_the_known_limits() -> None:
    theta, radius = dg._ab3_radius_table()
    # AB3 is stable on the negative real axis up to 6/11 and on the imaginary axis up to
    # ~0.7236 (Durran, Numerical Methods for Fluid Dynamics, §2.4); the table scans in 0.0025.
    assert abs(radius[-1] - 6 / 11) <= 0.0026
    assert abs(radius[0] - 0.7236) <= 0.0026


def test_step_control_is_sharp_for_pure_diffusion() -> None:
    # β ≈ 0 (huge Ro), no flow: the only constraint is viscous, ν σ_max Δt ≤ 6/11.
    p = GyreParameters(n=16, rossby=1e6, reynolds=0.05)
    limit = ab3_stable_dt(p, 0.0, cfl=1.0)
    d = p.dx
    sigma_max = (4 * math.sin(15 * math.pi / 32) ** 2 + 4 * math.sin(31 * math.pi / 64) ** 2) / d**2
    assert limit == pytest.approx((6 / 11) / (p.nu * sigma_max), rel=0.01)
    rng = np.random.default_rng(0)
    z0 = np.zeros(p.padded_shape)
    z0[1:-1, 1:-1] = rng.standard_normal(p.interior_shape)

    def grow(dt: float, n_steps: int = 400) -> float:
        b = dg._Block(p, 1, np.dtype("float64"))
        b.F_core[:] = 0.0
        z = z0.reshape(-1).copy()
        with np.errstate(over="ignore", invalid="ignore"):
            b.advance(z, n_steps, dt, started=0)
        return float(np.max(np.abs(z)))

    assert grow(0.9 * limit) < 1.0  # decays
    past = grow(1.1 * limit)
    assert not math.isfinite(past) or past > 1e3  # the checkerboard mode explodes


def test_rk3_stability_radius_matches_the_known_limits() -> None:
    theta, radius = dg._radius_table("rk3")
    # R(z) = 1 + z + z²/2 + z³/6: |R(iy)|² = 1 − y⁴/12 + y⁶/36 ≤ 1 iff |y| ≤ √3, and on the
    # negative real axis R(−x) = −1 at x = 2.5127 (Hairer & Wanner, Solving ODEs II, §IV.2)
    assert abs(radius[0] - math.sqrt(3.0)) <= 0.0026
    assert abs(radius[-1] - 2.5127) <= 0.0026
    # every tabulated point is inside the region, one scan step further is not
    z = radius * np.exp(1j * theta)
    assert np.all(dg._rk3_amplification(z) <= 1 + 1e-9)
    assert np.all(dg._rk3_amplification((radius + 0.0025) * np.exp(1j * theta)) > 1 - 1e-9)


def test_rk3_step_control_is_sharp_for_pure_diffusion() -> None:
    # as for AB3: only the viscous constraint, ν σ_max Δt ≤ 2.5127 (the real-axis limit)
    p = GyreParameters(n=16, rossby=1e6, reynolds=0.05)
    limit = dg.stable_dt(p, 0.0, cfl=1.0, integrator="rk3")
    d = p.dx
    sigma_max = (4 * math.sin(15 * math.pi / 32) ** 2 + 4 * math.sin(31 * math.pi / 64) ** 2) / d**2
    assert limit == pytest.approx(2.5127 / (p.nu * sigma_max), rel=0.01)
    z0 = np.zeros(p.padded_shape)
    z0[1:-1, 1:-1] = np.random.default_rng(0).standard_normal(p.interior_shape)

    def grow(dt: float, n_steps: int = 400) -> float:
        b = dg._Block(p, 1, np.dtype("float64"))
        b.F_core[:] = 0.0
        z = z0.reshape(-1).copy()
        with np.errstate(over="ignore", invalid="ignore"):
            b.advance_rk3(z, n_steps, dt)
        return float(np.max(np.abs(z)))

    assert grow(0.9 * limit) < 1.0
    past = grow(1.1 * limit)
    assert not math.isfinite(past) or past > 1e3


def test_rk3_and_ab3_are_third_order_and_agree_within_their_truncation_errors() -> None:
    # The default stepper (SSP-RK3) against the earlier one (AB3) on the full nonlinear
    # equations, from a vigorous smooth state (max |ζ| ≈ 60, advection and viscosity both
    # limiting the step), over 5 outputs of 0.02: each converges at third order to a
    # reference at a 16× smaller step, and at their own stability-limited steps they differ
    # by no more than the sum of their errors, each estimated by Richardson extrapolation
    # e(h) ≈ |z_h − z_{h/2}| / (1 − 2^−q) with the lowest order q = 2.7 the test admits.
    p = GyreParameters(n=32, rossby=1.6e-3, reynolds=25.0)
    z0 = 60.0 * dg.smooth_perturbations(p, [np.random.default_rng(7)])[0]
    b = dg._Block(p, 1, np.dtype("float64"))
    b.solve_psi(z0.reshape(-1).copy())
    speed = 1.1 * float(b.speeds().max())
    k = {i: math.ceil(0.02 / dg.stable_dt(p, speed, integrator=i)) for i in ("rk3", "ab3")}
    assert k["ab3"] > k["rk3"]  # RK3 takes fewer, longer steps

    def run(integrator: str, substeps: int) -> np.ndarray:
        return integrate(p, z0, steps=6, dt_out=0.02, integrator=integrator, substeps=substeps,
                         keep="last")

    ref = run("rk3", 16 * k["rk3"])
    scale = float(np.max(np.abs(ref)))
    estimate = 0.0
    z_at = {}
    for integrator, n in k.items():
        z1, z2, z4 = (run(integrator, n * f) for f in (1, 2, 4))
        e1, e2, e4 = (float(np.max(np.abs(z - ref))) for z in (z1, z2, z4))
        for coarse, fine in ((e1, e2), (e2, e4)):
            assert 2.7 <= math.log2(coarse / fine) <= 3.3, integrator
        assert e1 < 1e-2 * scale  # a small error at the stability-limited step
        estimate += float(np.max(np.abs(z1 - z2))) / (1 - 2**-2.7)
        z_at[integrator] = z1
    assert float(np.max(np.abs(z_at["rk3"] - z_at["ab3"]))) <= estimate


def test_blow_up_is_an_ensemble_error_naming_member_and_step(monkeypatch: pytest.MonkeyPatch) -> None:
    p = GyreParameters(n=16, rossby=1e-3, reynolds=1.0)
    monkeypatch.setattr(dg, "stable_dt", lambda *a, **k: 0.05)  # far past any limit
    z0 = np.zeros(p.padded_shape)
    with pytest.raises(EnsembleError, match=r"member 0, output step \d+.*Lower cfl"):
        integrate(p, z0, steps=20, dt_out=0.05)


def test_parameters_are_checked() -> None:
    with pytest.raises(EnsembleError, match="power of two"):
        GyreParameters(n=48)
    with pytest.raises(EnsembleError, match="Munk layer"):
        GyreParameters(n=16, rossby=1e-4, reynolds=100.0)
    # GyreParameters' defaults (the "stochastic-wind" regime): Munk width (Ro/Re)^(1/3) =
    # (1e-3/16)^(1/3) ≈ 0.0397 (2.5 cells at n = 64), inertial width √Ro ≈ 0.0316, just below
    # the pitchfork threshold δ_I ≈ 0.033
    dflt = GyreParameters()
    assert dflt.munk_width == pytest.approx(0.04, rel=0.01)
    assert dflt.inertial_width == pytest.approx(math.sqrt(1e-3))
    assert dflt.munk_width > 2 * dflt.dx


# ------------------------------------------------------------------------------------------
# Steady low-Reynolds limit: Sverdrup balance, convergence, time stepping reaches it
# ------------------------------------------------------------------------------------------


def test_sverdrup_balance_in_the_interior_of_the_steady_low_reynolds_limit() -> None:
    # Munk width 0.03, inertial width 0.003: a linear, viscous western boundary layer whose
    # tail e^{-x/2δ} has decayed to ~1 % by x = 0.4; east of it β ψ_x = curl τ (Sverdrup).
    ro = 1e-5
    p = GyreParameters(n=64, rossby=ro, reynolds=ro / 0.03**3)
    s = steady_state(p)
    assert s.residual < 1e-8  # the time stepper's own tendency vanishes there
    x, y = p.grid()
    psi_x = (s.psi[1:-1, 2:] - s.psi[1:-1, :-2]) / (2 * p.dx)
    F = p.forcing()[1:-1, 1:-1]
    east = np.broadcast_to(x[1:-1] > 0.4, F.shape)
    rel = np.abs(p.beta * psi_x - F) / np.max(np.abs(F))
    assert rel[east].max() < 0.03
    # the interior streamfunction is Sverdrup's (1 - x) sin(πy)
    X, Y = np.meshgrid(x, y)
    sverdrup = (1 - X) * np.sin(np.pi * Y)
    assert np.max(np.abs(s.psi - sverdrup)[X > 0.4]) < 0.03
    # ... and the western boundary layer is where it fails
    west = np.broadcast_to(x[1:-1] < 0.1, F.shape)
    assert rel[west].max() > 1.0


def test_steady_solution_converges_at_second_order_under_grid_refinement() -> None:
    # wide Munk layer (0.1) with some inertia (Ro = 1e-3): coarse grid nodes are fine-grid
    # nodes, so differences of successive grids shrink by 4 at second order.
    ro = 1e-3
    sols = {n: steady_state(GyreParameters(n=n, rossby=ro, reynolds=ro / 0.1**3)).psi
            for n in (16, 32, 64)}
    e1 = np.max(np.abs(sols[16] - sols[32][::2, ::2]))
    e2 = np.max(np.abs(sols[32] - sols[64][::2, ::2]))
    assert 1.8 < math.log2(e1 / e2) < 2.2


def test_time_stepping_reaches_the_sparse_steady_solution() -> None:
    p = GyreParameters(n=32, rossby=1e-3, reynolds=1.0)
    s = steady_state(p)
    z = integrate(p, np.zeros(p.padded_shape), steps=9, dt_out=0.05, keep="last")
    # slowest viscous decay rate ν π² (1 + 1/4) ≈ 12: after t = 0.4 the transient is < 1e-2
    # of its start; the Rossby basin modes decay at least as fast
    assert np.max(np.abs(z - s.zeta)) < 1e-2 * np.max(np.abs(s.zeta))


def test_steady_state_refuses_a_strongly_inertial_case() -> None:
    with pytest.raises(EnsembleError, match="did not converge"):
        steady_state(GyreParameters(n=32, rossby=1.6e-3, reynolds=25.0), max_iter=15)


# ------------------------------------------------------------------------------------------
# The unstable regime: spin-up symmetry, members diverge, stable just below the threshold
# ------------------------------------------------------------------------------------------


def _spread(ds) -> np.ndarray:  # type: ignore[no-untyped-def]
    return np.asarray(ds.phi.astype(float).std("member").mean(("y", "x")).values)


def test_spin_up_keeps_the_mirror_symmetry_and_is_cached(cache_env: str) -> None:
    p = GyreParameters(n=32, rossby=1.6e-3, reynolds=25.0)
    first = spin_up(p, progress=False)
    assert first.asymmetry < 1e-8  # ζ(x, 2 − y) = −ζ(x, y) up to round-off
    assert np.max(np.abs(first.zeta)) > 50  # a spun-up gyre, not rest
    again = spin_up(p, progress=False)
    assert again.from_cache and np.array_equal(again.zeta, first.zeta)


def test_members_diverge_just_past_the_first_instability(cache_env: str) -> None:
    # the deterministic pitchfork regime: δ_M = δ_I = 0.04, no wind noise, no burn-in
    ds = dg.double_gyre(members=3, steps=56, seed=3, n=32, rossby=1.6e-3, reynolds=25.0,
                        regime="stochastic-wind", wind_noise=0.0, burn_in=0, progress=False,
                        workers=1)
    sp = _spread(ds)
    assert sp[55] > 10 * sp[15]
    assert np.all(np.diff(sp[20:56]) > 0)  # exponential phase: monotone growth
    rate = np.polyfit(ds.time.values[20:56], np.log(sp[20:56]), 1)[0]
    # e-folding time of the symmetry-breaking mode: ~0.2 L/U (a modest, just-past-onset rate)
    assert 2.0 < rate < 8.0
    assert ds.attrs["level"] == 0.0 and ds.attrs["source"] == "double-gyre"
    assert np.isfinite(ds.phi.values).all()


def test_below_the_threshold_members_converge(cache_env: str) -> None:
    # inertial width √Ro = 0.03 < ~0.033: the symmetric double gyre is stable
    ro = 9e-4
    ds = dg.double_gyre(members=3, steps=56, seed=3, n=32, rossby=ro, reynolds=ro / 0.04**3,
                        regime="stochastic-wind", wind_noise=0.0, burn_in=0, progress=False,
                        workers=1)
    sp = _spread(ds)
    assert sp[55] < 0.2 * sp[15]


def test_ensemble_results_do_not_depend_on_blocks_or_threads(cache_env: str) -> None:
    kw = dict(members=3, steps=4, seed=5, n=16, rossby=1e-3, reynolds=1.0, spinup=0.1,
              progress=False, cache=False, dtype="float64", regime="stochastic-wind")
    a = dg.double_gyre(block=1, workers=1, **kw)
    b = dg.double_gyre(block=2, workers=2, **kw)
    c = dg.double_gyre(members=2, steps=4, seed=5, n=16, rossby=1e-3, reynolds=1.0, spinup=0.1,
                       progress=False, cache=False, dtype="float64", regime="stochastic-wind")
    np.testing.assert_allclose(a.phi.values, b.phi.values, rtol=0, atol=1e-12 * float(np.abs(a.phi).max()))
    np.testing.assert_allclose(a.phi.values[:2], c.phi.values, rtol=0, atol=1e-12 * float(np.abs(a.phi).max()))


def test_ensemble_cache_round_trip(cache_env: str) -> None:
    kw = dict(members=2, steps=3, seed=1, n=16, rossby=1e-3, reynolds=1.0, spinup=0.05,
              progress=False, regime="stochastic-wind")
    a = dg.double_gyre(**kw)
    b = dg.double_gyre(**kw)
    assert a.attrs["from_cache"] == 0 and b.attrs["from_cache"] == 1
    np.testing.assert_array_equal(a.phi.values, b.phi.values)
    with pytest.raises(EnsembleError, match="perturbation"):
        dg.double_gyre(perturbation=-1.0, **{k: v for k, v in kw.items()})


def test_red_wind_is_an_ornstein_uhlenbeck_process_with_the_requested_statistics() -> None:
    dt, tau, spread = 0.02, 0.15, 0.04
    rngs = np.random.default_rng(11).spawn(200)
    a = dg.red_wind_coefficients(rngs, 2000, spread=spread, memory=tau, dt_out=dt, shapes=1)[..., 0]
    rho = math.exp(-dt / tau)
    # N = 4e5 AR(1) samples: N_eff = N(1 − ρ²)/(1 + ρ²) ≈ 5.3e4 for the variance, so the relative
    # standard error of the std is ≈ √(1/(2 N_eff)) ≈ 0.003; that of the lag-1 correlation is
    # ≈ √((1 − ρ²)/N) ≈ 8e-4. Tolerances are 5 standard errors.
    assert np.std(a) == pytest.approx(spread, rel=0.015)
    r1 = np.mean(a[:, 1:] * a[:, :-1]) / np.mean(a * a)
    assert r1 == pytest.approx(rho, abs=0.004)
    # members are independent draws (each from its own generator)
    c = np.corrcoef(a[0], a[1])[0, 1]
    assert abs(c) < 5 * math.sqrt((1 + rho**2) / (1 - rho**2) / 2000)


def test_positions_in_km_scale_every_length_and_nothing_else():
    # length_scale_km changes the coordinates only: φ is untouched, the region scales, and the
    # omniscient projector (whose defaults are in grid cells) gives p̃ in km = L × nondim p̃.
    from recorders.projector import project, reference_frontal_points

    kw = dict(members=3, steps=4, seed=1, n=32, burn_in=3, progress=False, cache=False,
              workers=1, regime="stochastic-wind")
    nd = dg.double_gyre(length_scale_km=None, **kw)
    km = dg.double_gyre(length_scale_km=500.0, **kw)
    np.testing.assert_array_equal(km.phi.values, nd.phi.values)
    np.testing.assert_allclose(km.x.values, 500.0 * nd.x.values, rtol=1e-15)
    assert km.attrs["length_units"] == "km" and km.x.attrs["units"] == "km"
    np.testing.assert_allclose(json.loads(km.attrs["region"]),
                               500.0 * np.asarray(json.loads(nd.attrs["region"])))
    p_nd = project(nd, reference_frontal_points(nd, 4)).p_tilde
    p_km = project(km, reference_frontal_points(km, 4)).p_tilde
    np.testing.assert_allclose(p_km, 500.0 * p_nd, rtol=1e-9, atol=1e-9)


# ------------------------------------------------------------------------------------------
# The paper's regime: the tilted branch, its Hopf bifurcation, a travelling meander
# ------------------------------------------------------------------------------------------


def test_sparse_jacobian_is_the_time_steppers_linearisation() -> None:
    # The assembled ∂R/∂ψ against central differences of the time stepper's own tendency (the
    # flattened Arakawa kernel of _Block, a separate code path). Arakawa's Jacobian is bilinear,
    # so the central difference is exact up to round-off for any ε.
    p = GyreParameters(n=32, rossby=1.6e-3, reynolds=25.0)
    rng = np.random.default_rng(7)
    ny, nx = p.interior_shape
    psi = rng.standard_normal((ny, nx))
    v = rng.standard_normal((ny, nx))
    A = dg.steady_jacobian(p, psi)
    lap, _ = dg._sparse_operators(p)
    blk = dg._Block(p, 1, np.dtype("float64"))

    def f(ps: np.ndarray) -> np.ndarray:
        z = np.zeros(p.padded_shape)
        z[1:-1, 1:-1] = (lap @ ps.ravel()).reshape(ny, nx)
        out = blk.tendency(z.reshape(-1).copy(), np.zeros(blk.size)).reshape(p.padded_shape)
        return out[1:-1, 1:-1].ravel()

    eps = 1e-3
    fd = (f(psi + eps * v) - f(psi - eps * v)) / (2 * eps)
    jv = A @ v.ravel()
    assert np.max(np.abs(jv - fd)) < 1e-8 * np.max(np.abs(jv))
    # and the residual is the stepper's tendency itself
    np.testing.assert_allclose(dg.steady_residual(p, psi), f(psi), rtol=0,
                               atol=1e-9 * np.max(np.abs(f(psi))))


def test_newton_reproduces_the_picard_steady_state() -> None:
    # a weakly inertial case where the independent Picard solver converges: same root
    p = GyreParameters(n=32, rossby=1e-3, reynolds=1e-3 / 0.1**3)
    picard = steady_state(p)
    lap, dxo = dg._sparse_operators(p)
    newton = dg.newton_steady_state(p, np.zeros(p.interior_shape))
    assert newton.iterations <= 8  # quadratic convergence from the rest state
    assert np.max(np.abs(newton.psi - picard.psi)) < 1e-9 * np.max(np.abs(picard.psi))


@pytest.fixture(scope="module")
def hopf(tmp_path_factory: pytest.TempPathFactory):  # type: ignore[no-untyped-def]
    """The default regime's tilted steady state (computed afresh), its eigenmodes, and the
    default ensemble: 25 members × 176 outputs, seed 0, as `identify double-gyre` and the
    study's identification use it (the paper identifies from 25 members; with 6 the order-16
    fit is too loose to pin the slowest poles). The ensemble comes from the user cache, which is
    keyed by every parameter and by the solver."""
    cache = tmp_path_factory.mktemp("hopf-cache")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("PURSUIT_REPLAY_CACHE", str(cache))
        p = GyreParameters(n=64, rossby=dg.REGIMES["hopf"]["rossby"],
                           reynolds=dg.REGIMES["hopf"]["reynolds"])
        tilt = dg.tilted_steady_state(p)
        stab = dg.linear_stability(p, tilt)
    ens = dg.double_gyre(members=25, steps=176, seed=0, progress=False)
    return {"params": p, "tilt": tilt, "stability": stab, "ensemble": ens, "cache": str(cache)}


@pytest.mark.slow
def test_the_default_regime_is_just_past_the_hopf_bifurcation_of_the_tilted_branch(hopf) -> None:  # type: ignore[no-untyped-def]
    p, tilt, stab = hopf["params"], hopf["tilt"], hopf["stability"]
    assert p.munk_width == pytest.approx(dg.MUNK_WIDTH) and p.inertial_width == pytest.approx(0.0395)
    assert tilt.residual < 1e-10  # a root of the time stepper's own tendency
    assert dg._asymmetry(tilt.zeta) > 1.0  # far from the mirror-symmetric branch
    # the leading mode: oscillatory, growing slowly — e-folding ≈ 1.7 time units (85 outputs),
    # period ≈ 21.8 outputs of 0.02 (the numbers quoted in the module docstring)
    assert 0.4 < stab.growth_rate < 0.8
    assert stab.period_outputs(0.02) == pytest.approx(21.8, abs=0.3)
    assert stab.eigenvalues[1].real < -5.0  # the next mode is strongly damped
    # the eigenpair against the time stepper's own tendency, matrix-free (exact central
    # differences, the Jacobian being bilinear): f(ζ + εm) − f(ζ − εm) = 2ε λ m
    blk = dg._Block(p, 1, np.dtype("float64"))
    m = stab.modes[0]
    lam = stab.eigenvalues[0]

    def jv(v: np.ndarray) -> np.ndarray:
        e = 1e-3 * np.max(np.abs(tilt.zeta)) / np.max(np.abs(v))
        a = blk.tendency((tilt.zeta + e * v).reshape(-1).copy(), np.zeros(blk.size))
        b = blk.tendency((tilt.zeta - e * v).reshape(-1).copy(), np.zeros(blk.size))
        return ((a - b) / (2 * e)).reshape(p.padded_shape)

    lhs = jv(m.real) + 1j * jv(m.imag)
    assert np.max(np.abs(lhs - lam * m)) < 1e-6 * abs(lam) * np.max(np.abs(m))
    # the crossing: continued down the branch, the mode is damped at δ_I = 0.0385 and growing
    # at 0.039 — the Hopf point lies between (≈ 0.0386 by linear interpolation)
    rates = {}
    state = tilt
    for d in (0.039, 0.0385):
        q = dg._with_inertial_width(p, d)
        state = dg.newton_steady_state(q, state.psi)
        rates[d] = dg.linear_stability(q, state).growth_rate
    assert rates[0.0385] < 0 < rates[0.039]


@pytest.fixture(scope="module")
def identify_default(hopf):  # type: ignore[no-untyped-def]
    """`pursuit-replay identify double-gyre --prefilter 0.5`, run once: the default double gyre
    exactly as the command builds it (25 members × 176 outputs, seed 0, the regime's level Φ and
    region; from the user cache, keyed by every parameter, where the hopf fixture put it). Its
    exit code and standard output, and the 8 reference FPs and the projection it computed —
    the projection tests below use that projection rather than project the same ensemble onto
    the same references a second time (the projection is most of a minute)."""
    import argparse
    import contextlib
    import io

    from recorders import projector as pj
    from recorders.commands import identify

    calls = []
    real = pj.project

    def spy(ens, refs, *args, **kwargs):  # type: ignore[no-untyped-def]
        out = real(ens, refs, *args, **kwargs)
        calls.append((ens, refs, out))
        return out

    parser = argparse.ArgumentParser()
    identify.add_arguments(parser)
    stdout = io.StringIO()
    with pytest.MonkeyPatch.context() as mp, contextlib.redirect_stdout(stdout):
        mp.setattr(pj, "project", spy)
        rc = identify.run(parser.parse_args(["double-gyre", "--prefilter", "0.5"]))
    ((ens, refs, proj),) = calls
    # the ensemble the command projected is the hopf fixture's, and it placed 8 sites
    assert np.array_equal(ens.phi.values, hopf["ensemble"].phi.values)
    assert proj.p_tilde.shape == (25, 176, 8)
    return {"rc": rc, "out": stdout.getvalue(), "refs": refs, "projection": proj}


@pytest.fixture(scope="module")
def hopf_fp(identify_default):  # type: ignore[no-untyped-def]
    return identify_default["refs"], identify_default["projection"]


@pytest.mark.slow
def test_fp_perturbations_are_a_travelling_wave(hopf, hopf_fp) -> None:  # type: ignore[no-untyped-def]
    ens, (refs, proj) = hopf["ensemble"], hopf_fp
    assert not proj.excluded.any()  # no member breaks down (P5) in the epoch
    h = float(ens.x[1] - ens.x[0])
    rms_cells = np.sqrt(np.mean(proj.p_tilde**2, axis=(0, 1))) / h
    assert np.mean(rms_cells >= 2.0) >= 0.5  # several cells at most sites (§5.2)
    y = proj.p_tilde - proj.p_tilde.mean(axis=1, keepdims=True)
    X = np.fft.rfft(y, axis=1)  # (member, frequency, site)
    S = np.mean(np.abs(X) ** 2, axis=(0, 2))
    T = y.shape[1]
    k = int(np.argmax(S[1:])) + 1
    # a peak, not red noise: each bin's power is a mean of 25 members × 8 (correlated) sites,
    # at least χ²(50)/50 per bin, so two bins of equal power differ by × 10 with p < 1e-12
    assert k > 1 and S[k] > 10 * S[1]
    # near the linear period (21.8 outputs), lengthened by the finite amplitude (the meander
    # saturates towards a limit cycle); not the record length (red noise would peak there)
    period = hopf["stability"].period_outputs(0.02)
    assert period - period**2 / T <= T / k <= 1.5 * period
    # travelling wave: the cross-spectral phase at the peak has one sign for every neighbouring
    # pair, of a few to tens of degrees, and the coherence is ≈ 1 (for K = 25 independent
    # realizations the coherence of unrelated signals is ≈ 1/√K ≈ 0.2)
    Xk = X[:, k, :]
    cs = np.mean(Xk[:, 1:] * np.conj(Xk[:, :-1]), axis=0)
    coh = np.abs(cs) / np.sqrt(np.mean(np.abs(Xk[:, 1:]) ** 2, 0) * np.mean(np.abs(Xk[:, :-1]) ** 2, 0))
    lag = np.degrees(np.angle(cs))
    assert np.all(coh > 0.9)
    assert np.all(np.sign(lag) == np.sign(lag[0])) and np.all((np.abs(lag) > 2) & (np.abs(lag) < 60))


@pytest.mark.slow
def test_identified_slowest_poles_are_complex_at_the_measured_period(hopf, hopf_fp) -> None:  # type: ignore[no-untyped-def]
    from recorders.identification import identify_stochastic

    _, proj = hopf_fp
    data = proj.for_identification()
    model = identify_stochastic(data, 16, future=4, past=4, weighting="cva", prefilter=0.5)
    lam = model.eigenvalues
    slow = lam[np.argsort(-np.abs(lam))[:2]]
    assert np.all(np.abs(slow.imag) > 0) and slow[0] == pytest.approx(np.conj(slow[1]))
    y = proj.p_tilde - proj.p_tilde.mean(axis=1, keepdims=True)
    T = y.shape[1]
    S = np.mean(np.abs(np.fft.rfft(y, axis=1)) ** 2, axis=(0, 2))
    measured = T / (int(np.argmax(S[1:])) + 1)
    period = 2 * math.pi / abs(np.angle(slow[0]))
    assert abs(period - measured) <= measured**2 / T  # within one frequency bin


@pytest.mark.slow
def test_pc_weighting_shows_one_oscillator_and_cva_does_not(hopf_fp, tmp_path) -> None:  # type: ignore[no-untyped-def]
    # Fig. 4 (middle): "only one clear break point, at a model order of two". With PC weighting
    # the singular values are those of the weighted covariance of future and past: one
    # oscillator (a travelling wave is one mode seen with a phase shift at each site) gives two
    # dominant values. CVA normalises every canonical direction to a correlation in [0, 1] and
    # flattens the break; the recipe's model uses CVA (and order 16, as the paper).
    from recorders import plots
    from recorders.identification import hankel_singular_values

    _, proj = hopf_fp
    data = proj.for_identification()
    pc = hankel_singular_values(data, weighting="pc", prefilter=0.5)
    cva = hankel_singular_values(data, weighting="cva", prefilter=0.5)
    ratios = pc[:6] / pc[1:7]
    assert int(np.argmax(ratios)) == 1 and ratios[1] > 10  # the break is after the second
    assert cva[2] > 0.9 * cva[1]  # no break at two with CVA
    out = plots.save_figure(plots.hankel_weightings_figure({"cva": cva, "pc": pc}, 16, used="cva"),
                            tmp_path / "hsv.png")
    assert out.stat().st_size > 10_000


@pytest.mark.slow
def test_identify_projects_the_default_ensemble_without_exclusions_at_several_cells(identify_default) -> None:  # type: ignore[no-untyped-def]
    # The default double gyre exactly as `pursuit-replay identify double-gyre` builds it
    # (25 members × 176 outputs, seed 0, the regime's level Φ and region; in the user cache,
    # which is keyed by every parameter): no member is excluded (P5), the FPs reach two grid
    # cells RMS at most sites, and identify reports the amplitude of every site.
    assert identify_default["rc"] == 0
    out = identify_default["out"]
    assert "P5  excluded realizations: 0 of 25" in out
    line = next(ln for ln in out.splitlines() if "FP amplitude per site [grid cells]:" in ln)
    cells = np.array([float(v) for v in line.split(":", 1)[1].split()])
    assert cells.size == 8
    assert np.sum(cells >= 2.0) >= 5  # "several cells", at most sites (§5.2)
    assert np.all(cells > 1.0)
