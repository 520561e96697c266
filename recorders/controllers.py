"""The controllers of §6.1 (plus mixed-loss): design once, run per mission.

Every controller is an LQG: a Kalman filter on the integrated system of eqs. (4)–(6)
(:mod:`recorders.estimators`) and a linear feedback on the filter's one-step prediction. The
LQR weights the positioning error ten times the control effort (§6.1),

.. math::

    J = \\sum_t \\; 10\\,\\|\\tilde q(t) - \\tilde p(t)\\|^2 + \\|u(t)\\|^2 ,

with ``q̃ − p̃ = W_e x − v`` (``W_e = [−C_p, C_q]``); the white part ``v`` of ``p̃`` is
uncontrollable, so the state weight is ``W = 10 W_eᵀ W_e`` (for Non-reacting, which holds the
vehicles on their reference FPs, ``W = 10 H_qᵀ H_q``, i.e. ``q̃² ``). The plant has the block
structure ``A = blkdiag(A_p, A_q)``, ``B = [0; B_q]``: the FP modes are uncontrollable and must
be stable.

Certainty equivalence with correlated noise. The next state is ``x(t+1) = A x + B N u + w``
with ``E[w | Z_t] = ŵ ≠ 0`` when the FP model is in innovations form (``w = K e`` and ``e``
enters the measurement), so the dynamic-programming minimiser is a gain on the one-step
prediction before control, ``x̂⁰ = A x̂(t|t) + ŵ(t|t)``:

.. math::

    u = -D\\, B^T S\\, \\hat x^0 = -L \\hat x(t|t) - D B^T S\\, \\hat w(t|t),
    \\qquad L = D B^T S A,

with ``D = (U + BᵀSB)⁻¹`` for lossless or all-or-none commands and
``D = E[N M N]⁻¹ N̄`` for independent command losses (below). Without cross-covariance
(``ŵ = 0``) this is the textbook ``u = −L x̂(t|t)``.

The seven designs (names as on the command line and in logs):

``non-reacting``
    Local models (one second-order model per site, NC), LQR holding q̃ → 0 (standard DARE).
    Estimates p̃ but never pursues it: the practical upper bound on estimation error.
``loners``
    The same local models and filter, LQR on ``q̃ − p̃``: N independent LQGs. With a
    block-diagonal local model every Riccati solution is block diagonal, so the fleet-level
    solve *is* N independent solves.
``naive``
    Coupled model, standard LQG designed for PC (standard DARE); run under IL with the
    missed-measurement filter, assuming every command arrives.
``all-or-none``
    Imer, Yüksel & Başar (2006) TCP-like dynamic programming for TL with ᾱ = mean(α_j): the
    modified Riccati equation ``S = AᵀSA + W − ᾱ AᵀSB (U + BᵀSB)⁻¹ BᵀSA``, gain
    ``(U + BᵀSB)⁻¹ BᵀSA``; estimator design with β̄ = mean(β_j) (the intermittent-observation
    Riccati fixed point, Sinopoli et al. 2004); run under IL with the missed-measurement filter
    and the Garone et al. (2010) prior for an unknown command fate with scalar ᾱ.
``lower-bound``
    Coupled model, standard LQG designed and run under PC.
``exact``
    Lower Bound designed from the true system and noise (chained mass: ``A_d, C_d, Q_d``).
``mixed-loss``
    Independent command channels (Garone et al. 2010; Reed & Hover 2013): with
    ``N = diag(ν_j)``, ``ν_j ~ Bernoulli(α_j)`` independent, ``M = U + BᵀSB``,
    ``E[N M N] = N̄ M N̄ + (N̄ − N̄²) ∘ diag(M)`` and
    ``S = AᵀSA + W − AᵀSB N̄ E[N M N]⁻¹ N̄ BᵀSA``; gain ``E[N M N]⁻¹ N̄ BᵀSA``; run under IL
    with the per-vehicle Garone prior. With one channel (or all-or-none arrivals)
    ``E[N M N] = ᾱ M`` and this is the all-or-none equation.

Both modified Riccati equations assume the control cost is paid only for applied commands,
``(N u)ᵀ U (N u)``, as in Imer et al. (2006) and Schenato et al. (2007).

References
----------
.. [1] Reed, B. and Hover, F. (2014). Oceanographic pursuit: Networked control of multiple
   vehicles tracking dynamic ocean features. Methods in Oceanography 10, 21–43, §6.1.
.. [2] Reed, B. and Hover, F. (2013). Tracking ocean fronts with multiple vehicles and mixed
   communication losses. IEEE/RSJ IROS.
.. [3] Imer, O. C., Yüksel, S. and Başar, T. (2006). Optimal control of LTI systems over
   unreliable communication links. Automatica 42(9), 1429–1439.
.. [4] Garone, E., Sinopoli, B., Goldsmith, A. and Casavola, A. (2010). LQG control for MIMO
   systems over multiple TCP-like erasure channels. arXiv:0909.2172; IEEE TAC 57(2), 2012
   ("... with perfect acknowledgment").
.. [5] Sinopoli, B., Schenato, L., Franceschetti, M., Poolla, K., Jordan, M. I. and Sastry,
   S. S. (2004). Kalman filtering with intermittent observations. IEEE TAC 49(9), 1453–1464.
.. [6] Schenato, L., Sinopoli, B., Franceschetti, M., Poolla, K. and Sastry, S. S. (2007).
   Foundations of control and estimation over lossy networks. Proc. IEEE 95(1), 163–187.
.. [7] Simon, D. (2006). Optimal State Estimation. Wiley, §7.1.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from scipy.linalg import LinAlgError, solve_discrete_are, solve_discrete_lyapunov
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components

from pursuit_replay.errors import DesignError

from .channels import probability_vector
from .estimators import (
    ControlUncertainty,
    FrontalPointModel,
    IntegratedSystem,
    NetworkedKalmanFilter,
    frontal_point_model,
    integrated_system,
    intermittent_prior,
    steady_state_prior,
)
from .vehicles import Fleet, VehicleModel, integrator_vehicle, make_fleet
from .threads import single_threaded_blas

__all__ = [
    "ControllerName",
    "CONTROLLER_NAMES",
    "PAPER_PAIRING",
    "ControllerDesign",
    "ControllerRuntime",
    "runtime_gradient",
    "design_controller",
    "lqr",
    "modified_riccati",
    "modified_riccati_step",
    "tcp_like_finite_horizon",
]

ControllerName = Literal[
    "non-reacting", "loners", "naive", "all-or-none", "lower-bound", "exact", "mixed-loss"
]
CONTROLLER_NAMES: tuple[str, ...] = (
    "non-reacting", "loners", "naive", "all-or-none", "lower-bound", "exact", "mixed-loss"
)

#: §6.1: controller -> (channel it is designed for, channel it is simulated under).
PAPER_PAIRING: dict[str, tuple[str, str]] = {
    "non-reacting": ("NC", "NC"),
    "loners": ("NC", "NC"),
    "naive": ("PC", "IL"),
    "all-or-none": ("TL", "IL"),
    "lower-bound": ("PC", "PC"),
    "exact": ("PC", "PC"),
    "mixed-loss": ("IL", "IL"),
}

LossModel = Literal["all-or-none", "independent"]


# ---------------------------------------------------------------------------------------------
# Riccati equations


def _spectral_radius(a: np.ndarray) -> float:
    return float(np.max(np.abs(np.linalg.eigvals(a)))) if a.size else 0.0


def lqr(
    A: np.ndarray, B: np.ndarray, W: np.ndarray, U: np.ndarray, *, name: str = "controller"
) -> tuple[np.ndarray, np.ndarray]:
    """Infinite-horizon discrete LQR: ``S = AᵀSA + W − AᵀSB (U + BᵀSB)⁻¹ BᵀSA``.

    Solved with :func:`scipy.linalg.solve_discrete_are`.

    Returns
    -------
    S : ndarray, (n, n)
    K : ndarray, (m, n)
        ``u = −K x``, ``K = (U + BᵀSB)⁻¹ BᵀSA``.

    Raises
    ------
    DesignError
        Naming ``name`` and the matrix when no stabilising solution exists.
    """
    try:
        S = solve_discrete_are(A, B, W, U)
    except (LinAlgError, ValueError) as exc:
        raise DesignError(
            f"{name}: the control Riccati equation for S has no stabilising solution ({exc}); "
            "the FP modes (A_p) are uncontrollable and must be stable"
        ) from exc
    S = 0.5 * (S + S.T)
    if not np.all(np.isfinite(S)):
        raise DesignError(f"{name}: the control Riccati solution S contains NaN or infinity")
    K = np.linalg.solve(U + B.T @ S @ B, B.T @ S @ A)
    rho = _spectral_radius(A - B @ K)
    if not rho < 1.0:
        raise DesignError(
            f"{name}: the control Riccati solution S is not stabilising (ρ(A − B K) = "
            f"{rho:.6g}); the FP modes (A_p) are uncontrollable and must be stable"
        )
    return S, K


def _loss_model(alpha: Any, m: int, mode: LossModel | None) -> tuple[LossModel, Any]:
    a = np.asarray(alpha, dtype=float)
    if mode is None:
        mode = "all-or-none" if a.ndim == 0 else "independent"
    if mode == "all-or-none":
        if a.ndim != 0:
            raise DesignError(f"all-or-none losses need a scalar alpha, got shape {a.shape}")
        if not 0.0 <= float(a) <= 1.0:
            raise DesignError(f"alpha={float(a)!r} is not a probability")
        return mode, float(a)
    if mode != "independent":
        raise DesignError(f"unknown loss model {mode!r}; use all-or-none or independent")
    return mode, np.array(probability_vector("alpha", a, m))


def _gain_and_drop(
    S: np.ndarray, A: np.ndarray, B: np.ndarray, U: np.ndarray, alpha: Any, mode: LossModel
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For value ``S``: ``D`` (u = −D BᵀS x⁰), gain ``K = D BᵀSA`` and the Riccati drop term."""
    BS = B.T @ S
    M = U + BS @ B
    BSA = BS @ A
    if mode == "all-or-none":
        D = np.linalg.inv(M)
        K = D @ BSA
        drop = alpha * BSA.T @ K
        return D, K, drop
    a = alpha
    E = a[:, None] * M * a[None, :]
    E[np.diag_indices_from(E)] += (a - a * a) * np.diag(M)
    dead = a == 0.0
    if dead.any():  # a channel that never delivers: decouple it (its gain is zeroed by N̄)
        E[dead, :] = 0.0
        E[:, dead] = 0.0
        E[dead, dead] = np.diag(M)[dead]
    D = np.linalg.solve(E, np.diag(a))
    K = D @ BSA
    drop = BSA.T @ (a[:, None] * K)
    return D, K, drop


def modified_riccati_step(
    S: np.ndarray,
    A: np.ndarray,
    B: np.ndarray,
    W: np.ndarray,
    U: np.ndarray,
    alpha: Any,
    *,
    mode: LossModel | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """One backward step of the TCP-like (acknowledged) modified Riccati recursion.

    For ``x⁺ = A x + B N u + w`` with cost ``xᵀWx + (Nu)ᵀU(Nu)`` and ``M = U + BᵀSB``:

    * ``all-or-none`` (``N = ν I``, scalar ᾱ; Imer et al. 2006):
      ``S⁻ = AᵀSA + W − ᾱ AᵀSB M⁻¹ BᵀSA``, ``K = M⁻¹ BᵀSA``;
    * ``independent`` (``N = diag(ν_j)``, vector ᾱ; Garone et al. 2010):
      ``E[N M N] = N̄ M N̄ + (N̄ − N̄²) ∘ diag(M)``,
      ``S⁻ = AᵀSA + W − AᵀSB N̄ E[NMN]⁻¹ N̄ BᵀSA``, ``K = E[NMN]⁻¹ N̄ BᵀSA``.

    Returns
    -------
    S_prev, K : ndarray
        The value matrix one step earlier and the gain to use at that step (``u = −K x``).
    """
    m = B.shape[1]
    mode, a = _loss_model(alpha, m, mode)
    _, K, drop = _gain_and_drop(S, A, B, U, a, mode)
    S_prev = A.T @ S @ A + W - drop
    return 0.5 * (S_prev + S_prev.T), K


def modified_riccati(
    A: np.ndarray,
    B: np.ndarray,
    W: np.ndarray,
    U: np.ndarray,
    alpha: Any,
    *,
    mode: LossModel | None = None,
    name: str = "controller",
    rtol: float = 1e-12,
    max_iter: int = 100_000,
) -> tuple[np.ndarray, np.ndarray]:
    """Stationary solution of the TCP-like modified Riccati equation (value iteration).

    Iterates :func:`modified_riccati_step` from ``S = W`` to its fixed point; ``alpha = 1``
    gives the standard DARE. A scalar ``alpha`` means all-or-none command losses, a vector one
    independent losses per input channel (``mode`` overrides the inference).

    From ``S_0 = W`` the iterates are the finite-horizon optimal costs, a non-decreasing
    sequence that converges geometrically (at the closed loop's mean-square rate) iff a
    stabilising solution exists. The iteration therefore stops with an error when the value
    explodes, when successive increments stop shrinking (ratio ≥ 1 − 1e-7 over 200 iterations:
    linear or faster growth, the marginal case), or after ``max_iter`` iterations.

    Returns
    -------
    S : ndarray
    K : ndarray
        ``u = −K x``.

    Raises
    ------
    DesignError
        Naming ``name`` when the iteration diverges (ᾱ below the critical probability).

    References
    ----------
    .. [1] Imer, O. C., Yüksel, S. and Başar, T. (2006). Automatica 42(9), 1429–1439.
    .. [2] Schenato, L. et al. (2007). Proc. IEEE 95(1), 163–187, §IV.
    .. [3] Garone, E., Sinopoli, B., Goldsmith, A. and Casavola, A. (2010). LQG control for
       MIMO systems over multiple TCP-like erasure channels. arXiv:0909.2172.
    """
    A = np.asarray(A, dtype=float)
    B = np.asarray(B, dtype=float)
    W = np.asarray(W, dtype=float)
    U = np.asarray(U, dtype=float)
    mode, a = _loss_model(alpha, B.shape[1], mode)
    S = np.array(W)
    scale0 = max(1.0, float(np.abs(W).max()))
    prev_step = np.inf
    stalled = 0
    for _ in range(max_iter):
        _, K, drop = _gain_and_drop(S, A, B, U, a, mode)
        S_new = A.T @ S @ A + W - drop
        S_new = 0.5 * (S_new + S_new.T)
        big = float(np.abs(S_new).max())
        if not np.isfinite(big) or big > 1e14 * scale0:
            break
        step = float(np.abs(S_new - S).max())
        if step <= rtol * big:
            _, K, _ = _gain_and_drop(S_new, A, B, U, a, mode)
            return S_new, K
        stalled = stalled + 1 if step >= (1.0 - 1e-7) * prev_step else 0
        if stalled >= 200:
            break
        prev_step = step
        S = S_new
    raise DesignError(
        f"{name}: the modified (packet-loss) Riccati equation for S has no stabilising solution "
        f"with alpha={np.round(np.atleast_1d(a), 4).tolist()}: the command success probability "
        "is below the critical value for these dynamics; raise alpha"
    )


def tcp_like_finite_horizon(
    A: np.ndarray,
    B: np.ndarray,
    W: np.ndarray,
    U: np.ndarray,
    alpha: Any,
    Qw: np.ndarray,
    x0: np.ndarray,
    horizon: int,
    *,
    mode: LossModel | None = None,
) -> tuple[float, np.ndarray]:
    """Optimal expected cost and gains of the finite-horizon TCP-like problem (full state).

    Minimises ``E[Σ_{t<T} (x_tᵀ W x_t + (N_t u_t)ᵀ U (N_t u_t)) + x_Tᵀ W x_T]`` for
    ``x⁺ = A x + B N u + w``, ``w ~ N(0, Q_w)``, with the command fates acknowledged. Dynamic
    programming gives ``V_t(x) = xᵀ S_t x + c_t``, ``S_T = W``, ``S_t`` from
    :func:`modified_riccati_step` and ``c_t = c_{t+1} + tr(S_{t+1} Q_w)``, so

    .. math:: J^* = x_0^T S_0 x_0 + \\sum_{t=0}^{T-1} \\mathrm{tr}(S_{t+1} Q_w).

    Returns
    -------
    cost : float
        ``J*``.
    gains : ndarray, (T, m, n)
        ``u_t = −K_t x_t``.
    """
    S = np.array(W, dtype=float)
    Qw = np.asarray(Qw, dtype=float)
    x0 = np.asarray(x0, dtype=float)
    gains = np.empty((int(horizon), B.shape[1], A.shape[0]))
    c = 0.0
    for t in range(int(horizon) - 1, -1, -1):
        c += float(np.trace(S @ Qw))
        S, gains[t] = modified_riccati_step(S, A, B, W, U, alpha, mode=mode)
    return float(x0 @ S @ x0) + c, gains


def _structured_modified_riccati(
    system: IntegratedSystem,
    W: np.ndarray,
    U: np.ndarray,
    alpha: Any,
    mode: LossModel,
    *,
    name: str,
) -> tuple[np.ndarray, np.ndarray]:
    """Modified Riccati for ``A = blkdiag(A_p, A_q)``, ``B = [0; B_q]`` (uncontrollable FP).

    ``BᵀSB = B_qᵀ S_qq B_q`` involves ``S_qq`` only, so the equation splits:

    1. ``S_qq`` solves the (small) modified Riccati equation of ``(A_q, B_q, W_qq, U)``;
    2. with ``Γ = ᾱ M⁻¹`` (all-or-none) or ``N̄ E[NMN]⁻¹ N̄`` (independent) and the mean closed
       loop ``F = A_qᵀ (I − S_qq B_q Γ B_qᵀ)``, ``S_qp`` solves the Stein equation
       ``S_qp = F S_qp A_p + W_qp``;
    3. ``S_pp = A_pᵀ S_pp A_p + W_pp − A_pᵀ S_pq B_q Γ B_qᵀ S_qp A_p`` (discrete Lyapunov).

    The slow, uncontrollable FP modes are then solved directly instead of by value iteration
    (``ρ(A_p)`` near 1 would need thousands of iterations).

    Returns
    -------
    S : ndarray, (n, n)
    D_BS : ndarray, (N, n)
        ``u = −D_BS x̂⁰`` (``D BᵀS``).
    """
    n_p = system.n_p
    A, B = system.A, system.B
    Ap, Aq, Bq = A[:n_p, :n_p], A[n_p:, n_p:], B[n_p:]
    rho = _spectral_radius(Ap)
    if not rho < 1.0:
        raise DesignError(
            f"{name}: matrix A_p has spectral radius {rho:.6g} ≥ 1; the FP modes are "
            "uncontrollable, so the control Riccati equation has no stabilising solution"
        )
    Wpp, Wpq, Wqq = W[:n_p, :n_p], W[:n_p, n_p:], W[n_p:, n_p:]
    Sqq, _ = modified_riccati(Aq, Bq, Wqq, U, alpha, mode=mode, name=name)
    D, _, _ = _gain_and_drop(Sqq, Aq, Bq, U, alpha, mode)
    # Γ: the drop term is (BᵀSA)ᵀ Γ (BᵀSA); Γ = ᾱ M⁻¹ or N̄ E[NMN]⁻¹ N̄ = N̄ D
    Gamma = alpha * D if mode == "all-or-none" else alpha[:, None] * D
    Gamma = 0.5 * (Gamma + Gamma.T)
    nq = Aq.shape[0]
    F = Aq.T @ (np.eye(nq) - Sqq @ Bq @ Gamma @ Bq.T)
    kron = np.kron(Ap.T, F)
    vec = np.linalg.solve(np.eye(kron.shape[0]) - kron, Wpq.T.reshape(-1, order="F"))
    Sqp = vec.reshape(nq, n_p, order="F")
    Spq = Sqp.T
    rhs = Wpp - Ap.T @ Spq @ Bq @ Gamma @ Bq.T @ Sqp @ Ap
    Spp = solve_discrete_lyapunov(Ap.T, 0.5 * (rhs + rhs.T))
    S = np.block([[Spp, Spq], [Sqp, Sqq]])
    S = 0.5 * (S + S.T)
    if not np.all(np.isfinite(S)):
        raise DesignError(f"{name}: the modified Riccati solution S contains NaN or infinity")
    D_BS = D @ (B.T @ S)
    return S, D_BS


# ---------------------------------------------------------------------------------------------
# designs


def _check_decoupled(fp: FrontalPointModel, *, name: str) -> None:
    """A local model must not couple sites (else 'loners' would communicate implicitly)."""
    n, big_n = fp.n_states, fp.n_sites
    tol = 1e-12 * max(1.0, float(np.abs(fp.A).max()))
    adj = np.zeros((n + big_n, n + big_n), dtype=bool)
    adj[:n, :n] = (np.abs(fp.A) > tol) | (np.abs(fp.Qw) > tol)
    adj[n:, :n] = np.abs(fp.C) > tol
    adj[:n, n:] = np.abs(fp.S) > tol
    adj[n:, n:] = np.abs(fp.Rv) > tol
    adj |= adj.T
    _, labels = connected_components(csr_matrix(adj), directed=False)
    site_labels = labels[n:]
    if len(set(site_labels.tolist())) != big_n:
        first = {}
        for j, lab in enumerate(site_labels.tolist()):
            if lab in first:
                raise DesignError(
                    f"{name}: the local model couples sites {first[lab]} and {j} (through A, "
                    "Q_w, C, S or R_v); loners need one decoupled model per site "
                    "(identify_local)"
                )
            first[lab] = j


@dataclass(frozen=True)
class ControllerDesign:
    """A designed controller: filter model, gains and loss assumptions (frozen).

    Attributes
    ----------
    name : str
        One of :data:`CONTROLLER_NAMES`.
    designed_for : str
        The channel model the design assumes (NC, PC, TL or IL).
    model_kind : str
        ``local``, ``coupled`` or ``exact``: which model the filter and the LQR use.
    objective : str
        ``pursue`` (``q̃ → p̃``) or ``hold`` (``q̃ → 0``).
    system : IntegratedSystem
        Eqs. (4)–(6) at the design gradient.
    control : str
        The filter's treatment of sent commands (:data:`~recorders.estimators.ControlUncertainty`).
    alpha_prior : float, ndarray or None
        ᾱ (scalar) or α_j used by the Garone prior.
    S : ndarray, (n, n)
        Control Riccati solution (value matrix).
    K_pred : ndarray, (N, n)
        ``u = −K_pred x̂⁰`` with ``x̂⁰ = A x̂(t|t) + ŵ(t|t)``.
    P_est : ndarray, (n, n)
        Steady-state prior covariance the design predicts (lossless DARE; the intermittent
        fixed point with β̄ for all-or-none); NaN for mixed-loss, where independent sensor
        losses have no closed-form expected covariance.
    alpha, beta : ndarray, (N,)
        The per-vehicle success probabilities given to the design.
    error_weight, control_weight : float
    """

    name: str
    designed_for: str
    model_kind: str
    objective: str
    system: IntegratedSystem
    control: str
    alpha_prior: float | np.ndarray | None
    S: np.ndarray
    K_pred: np.ndarray
    P_est: np.ndarray
    alpha: np.ndarray
    beta: np.ndarray
    error_weight: float
    control_weight: float

    @property
    def n_sites(self) -> int:
        return self.system.n_sites

    @property
    def fleet(self) -> Fleet:
        return self.system.fleet

    @property
    def gain(self) -> np.ndarray:
        """``L = K_pred A``: ``u = −L x̂(t|t) − K_pred ŵ(t|t)``."""
        return self.K_pred @ self.system.A

    def start(
        self,
        *,
        G: np.ndarray | None = None,
        x0: np.ndarray | None = None,
        P0: np.ndarray | None = None,
    ) -> ControllerRuntime:
        """A fresh runtime for one mission.

        Parameters
        ----------
        G : ndarray, (T, N) or (N,), optional
            The mission's reference gradient magnitudes; the filter uses ``G[t]`` at step t
            (time-varying KF). Default: the design gradient.
        x0, P0 : ndarray, optional
            Initial prior (default 0 and the FP stationary covariance ⊕ Q_q).
        """
        return ControllerRuntime(self, G=G, x0=x0, P0=P0)

    def to_arrays(self, prefix: str = "controller_") -> dict[str, np.ndarray]:
        """Gains and models as plain arrays (``np.load(..., allow_pickle=False)`` safe)."""
        d: dict[str, np.ndarray] = {
            f"{prefix}name": np.array(self.name),
            f"{prefix}designed_for": np.array(self.designed_for),
            f"{prefix}model_kind": np.array(self.model_kind),
            f"{prefix}objective": np.array(self.objective),
            f"{prefix}control": np.array(self.control),
            f"{prefix}alpha_prior": np.array(
                np.nan if self.alpha_prior is None else self.alpha_prior, dtype=float
            ),
            f"{prefix}S": np.array(self.S),
            f"{prefix}K_pred": np.array(self.K_pred),
            f"{prefix}L": np.array(self.gain),
            f"{prefix}P_est": np.array(self.P_est),
            f"{prefix}alpha": np.array(self.alpha),
            f"{prefix}beta": np.array(self.beta),
            f"{prefix}error_weight": np.array(self.error_weight),
            f"{prefix}control_weight": np.array(self.control_weight),
        }
        d.update(self.system.to_arrays(f"{prefix}system_"))
        d.update(self.system.fp.to_arrays(f"{prefix}fp_"))
        d.update(self.system.fleet.to_arrays(f"{prefix}vehicles_"))
        return d


def runtime_gradient(system: Any, G: Any) -> np.ndarray:
    """The measured gradient magnitudes ``|G_j(t)|`` a runtime filter uses, as ``(T, N)``.

    A step and site with no usable gradient (not finite, or zero) keeps the design gradient
    ``system.G`` there.

    Raises
    ------
    DesignError
        ``G`` is not ``(N,)`` or ``(T, N)`` for the system's N sites.
    """
    big_n = system.n_sites
    g = np.asarray(G, dtype=float)
    if g.ndim == 1:
        g = g[None, :]
    if g.ndim != 2 or g.shape[1] != big_n:
        raise DesignError(f"runtime G must have shape (T, N={big_n}), got {g.shape}")
    g = np.abs(g)
    bad = ~(np.isfinite(g) & (g > 0))
    if bad.any():
        g = np.where(bad, np.broadcast_to(system.G, g.shape), g)
    return g


class ControllerRuntime:
    """One mission's running controller: the filter state and the feedback.

    Created by :meth:`ControllerDesign.start`. Each :meth:`step` takes this step's
    measurements and sensor-packet fates and returns the command to send.
    """

    def __init__(
        self,
        design: ControllerDesign,
        *,
        G: np.ndarray | None = None,
        x0: np.ndarray | None = None,
        P0: np.ndarray | None = None,
    ) -> None:
        self.design = design
        sysm = design.system
        big_n = sysm.n_sites
        self.filter = NetworkedKalmanFilter(
            sysm, control=design.control, alpha=design.alpha_prior, x0=x0, P0=P0
        )  # type: ignore[arg-type]
        self._K = np.ascontiguousarray(design.K_pred)
        self._umax = sysm.fleet.umax
        self._z = np.empty(2 * big_n)
        self._rows = np.empty(2 * big_n, dtype=bool)
        self._G: np.ndarray | None
        if G is None:
            self._G = None
        else:
            g = runtime_gradient(sysm, G)
            if np.all(g == g[0]):  # constant in time (chained mass): set it once
                self.filter.set_gradient(g[0])
                g = None
            self._G = g
        self.N = big_n

    def step(
        self,
        t: int,
        z_phi: np.ndarray,
        z_q: np.ndarray,
        sensor_delivered: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Update with step ``t``'s measurements, compute and send the command.

        Parameters
        ----------
        t : int
            Step index (selects ``G[t]``).
        z_phi, z_q : ndarray, (N,)
            Measurements as produced; a NaN ``z^φ_j`` is treated as a lost row.
        sensor_delivered : ndarray of bool, (N,), optional
            Which sensor packets reached the fusion centre (default all).

        Returns
        -------
        u : ndarray, (N,)
            The command sent (saturated to the vehicles' speed limit).
        p_hat, p_std : ndarray, (N,)
            ``E[p̃(t) | Z_t]`` and its standard deviation.
        """
        big_n = self.N
        z = self._z
        z[:big_n] = z_phi
        z[big_n:] = z_q
        rows: np.ndarray | None = sensor_delivered
        if not np.isfinite(z).all():
            r = self._rows
            if sensor_delivered is None:
                r[:] = True
            else:
                r[:big_n] = sensor_delivered
                r[big_n:] = sensor_delivered
            r &= np.isfinite(z)
            rows = r
        g = None
        if self._G is not None:
            g = self._G[t if self._G.shape[0] > 1 else 0]
        kf = self.filter
        p_hat, var, x0 = kf.update(z, rows, G=g)
        u = self._K @ x0
        np.negative(u, out=u)
        if self._umax is not None:
            np.clip(u, -self._umax, self._umax, out=u)
        kf.predict(u)
        return u, p_hat, np.sqrt(np.maximum(var, 0.0))


def _vehicle_model(
    vehicles: VehicleModel | None, q_q: float | None, r_q: float | None
) -> VehicleModel:
    if vehicles is None:
        return integrator_vehicle(
            q_q=0.01 if q_q is None else q_q, r_q=0.01 if r_q is None else r_q
        )
    if not isinstance(vehicles, VehicleModel):
        raise DesignError(f"vehicles must be a VehicleModel, got {type(vehicles).__name__}")
    if q_q is not None or r_q is not None:
        return vehicles.with_noise(
            q_q=vehicles.q_q if q_q is None else q_q, r_q=vehicles.r_q if r_q is None else r_q
        )
    return vehicles


@single_threaded_blas
def design_controller(
    name: ControllerName,
    *,
    model: Any,
    local_model: Any = None,
    exact: Any = None,
    G: Any,
    r_phi: float | np.ndarray,
    r_q: float | None = None,
    q_q: float | None = None,
    alpha: Any = None,
    beta: Any = None,
    vehicles: VehicleModel | None = None,
    error_weight: float = 10.0,
    control_weight: float = 1.0,
) -> ControllerDesign:
    """Design one of the §6.1 controllers.

    Parameters
    ----------
    name : str
        One of :data:`CONTROLLER_NAMES`.
    model : StochasticModel or FrontalPointModel or tuple
        The coupled FP model (identified, innovations form); used by naive, all-or-none,
        lower-bound and mixed-loss.
    local_model : same, optional
        The decoupled per-site model (``identify_local``); required by non-reacting, loners.
    exact : tuple or FrontalPointModel, optional
        ``(A_d, C_d, Q_d)`` (or the 5-tuple general form); required by exact.
    G : array_like
        ``(N,)`` or ``(T, N)`` gradient magnitudes (time-averaged for design).
    r_phi : float or array_like (N,)
        ``R_φ`` the filter assumes: one variance, or one per vehicle (a heterogeneous fleet,
        ``R_φ = diag(r_φ,j)``; see :func:`~recorders.estimators.integrated_system`).
    r_q, q_q : float, optional
        Vehicle noise variances (default 0.01 each, §6.2.2; override those of ``vehicles``).
    alpha, beta : array_like, optional
        ``(N,)`` command / sensor success probabilities. Required by all-or-none and
        mixed-loss; recorded (default 1) for the others.
    vehicles : VehicleModel, optional
        Per-vehicle model (default :func:`~recorders.vehicles.integrator_vehicle`).
    error_weight, control_weight : float
        LQR weights on ``(q̃ − p̃)²`` and ``u²`` (paper: 10 and 1).

    Returns
    -------
    ControllerDesign

    Raises
    ------
    DesignError
        Unknown name, missing model, bad probabilities, or a Riccati equation without a
        stabilising solution (the message names the controller and the matrix).
    """
    if name not in CONTROLLER_NAMES:
        raise DesignError(
            f"unknown controller {name!r}; choose one of {', '.join(CONTROLLER_NAMES)}"
        )
    designed_for, _ = PAPER_PAIRING[name]
    if name in ("non-reacting", "loners"):
        if local_model is None:
            raise DesignError(f"{name} needs local_model (one decoupled model per site)")
        fp = frontal_point_model(local_model, name=f"{name} local_model")
        _check_decoupled(fp, name=name)
        kind = "local"
    elif name == "exact":
        if exact is None:
            raise DesignError(
                "exact needs the true system (exact=(A_d, C_d, Q_d)); only the chained mass has one"
            )
        fp = frontal_point_model(exact, name="exact")
        kind = "exact"
    else:
        fp = frontal_point_model(model, name=f"{name} model")
        kind = "coupled"
    big_n = fp.n_sites
    fleet = make_fleet(_vehicle_model(vehicles, q_q, r_q), big_n)
    system = integrated_system(fp, fleet, G=G, r_phi=r_phi)
    if name in ("all-or-none", "mixed-loss") and (alpha is None or beta is None):
        raise DesignError(f"{name} needs alpha and beta (the IL success probabilities)")
    a_vec = np.array(probability_vector("alpha", 1.0 if alpha is None else alpha, big_n))
    b_vec = np.array(probability_vector("beta", 1.0 if beta is None else beta, big_n))
    ew, cw = float(error_weight), float(control_weight)
    if not (ew > 0 and cw > 0):
        raise DesignError(f"error_weight={ew!r} and control_weight={cw!r} must be > 0")

    objective = "hold" if name == "non-reacting" else "pursue"
    E = system.H_q if objective == "hold" else system.W_error
    W = ew * (E.T @ E)
    U = cw * np.eye(big_n)

    control: ControlUncertainty = "applied"
    alpha_prior: float | np.ndarray | None = None
    if name == "all-or-none":
        a_bar, b_bar = float(a_vec.mean()), float(b_vec.mean())
        S, K_pred = _structured_modified_riccati(system, W, U, a_bar, "all-or-none", name=name)
        P_est = intermittent_prior(system, b_bar, name=name)
        control, alpha_prior = "all-or-none", a_bar
    elif name == "mixed-loss":
        S, K_pred = _structured_modified_riccati(system, W, U, a_vec, "independent", name=name)
        steady_state_prior(system, name=name)  # the lossless filter must exist
        P_est = np.full((system.n_states, system.n_states), np.nan)
        control, alpha_prior = "independent", a_vec
    else:
        S, _ = lqr(system.A, system.B, W, U, name=name)
        K_pred = np.linalg.solve(U + system.B.T @ S @ system.B, system.B.T @ S)
        P_est = steady_state_prior(system, name=name)
    for arr in (S, K_pred, P_est, a_vec, b_vec):
        arr.setflags(write=False)
    return ControllerDesign(
        name=name,
        designed_for=designed_for,
        model_kind=kind,
        objective=objective,
        system=system,
        control=control,
        alpha_prior=alpha_prior,
        S=S,
        K_pred=K_pred,
        P_est=P_est,
        alpha=a_vec,
        beta=b_vec,
        error_weight=ew,
        control_weight=cw,
    )
