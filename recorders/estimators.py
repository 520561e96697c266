"""Estimation of the integrated frontal-point + vehicle system (paper §4.3–4.4, eqs. 4–6).

The frontal-point (FP) model is taken in the general noise form

.. math::

    x_p(t+1) = A_p x_p(t) + w(t), \\qquad \\tilde p(t) = C_p x_p(t) + v(t), \\qquad
    \\mathrm{Cov}\\begin{bmatrix} w \\\\ v \\end{bmatrix} =
    \\begin{bmatrix} Q_w & S \\\\ S^T & R_v \\end{bmatrix},

which covers both sources of a model: an innovations model from stochastic identification
(§4.2; ``w = K e``, ``v = e``, so ``Q_w = K R_e Kᵀ``, ``S = K R_e``, ``R_v = R_e``) and the
chained mass's exact discretisation (``Q_w = Q_d``, ``S = 0``, ``R_v = 0``).

Integrated system (eqs. 4–5). With the fleet of :mod:`recorders.vehicles`
(``A_q, B_q, C_q, Q_q, R_q``) and ``G = diag(|∇φ̄(p̄_j)|)``, the state ``x = [x_p; x_q]`` obeys

.. math::

    x(t+1) = \\underbrace{\\begin{bmatrix} A_p & 0 \\\\ 0 & A_q \\end{bmatrix}}_{A} x(t)
      + \\underbrace{\\begin{bmatrix} 0 \\\\ B_q \\end{bmatrix}}_{B} u(t)
      + \\underbrace{\\begin{bmatrix} w \\\\ w_q \\end{bmatrix}}_{w_{tot}}, \\qquad
    z = \\begin{bmatrix} z^\\phi \\\\ z^q \\end{bmatrix}
      = \\underbrace{\\begin{bmatrix} -G C_p & G C_q \\\\ 0 & C_q \\end{bmatrix}}_{H} x
      + \\underbrace{\\begin{bmatrix} -G v + \\nu^\\phi \\\\ \\nu^q \\end{bmatrix}}_{\\nu},

and the joint noise covariance of eq. (6), written for the general form, is

.. math::

    \\mathrm{Cov}\\begin{bmatrix} w_{tot} \\\\ \\nu \\end{bmatrix} =
    \\begin{bmatrix}
      Q_w & Q_{eq} & -S G & 0 \\\\
      Q_{eq}^T & Q_q & 0 & 0 \\\\
      -G S^T & 0 & G R_v G + R_\\phi I & 0 \\\\
      0 & 0 & 0 & R_q I
    \\end{bmatrix}

(``Q_eq = 0``: no FP/vehicle disturbance correlation is modelled). For an innovations model
the ``−SG = −K R_e G`` blocks are the cross terms between ``K e`` and ``−G e`` of eq. (6). The
estimated quantity is ``p̃ = C_y x + v`` with ``C_y = [C_p, 0]``; ``Cov(v, ν) = [−R_v G, 0]``.

The filter (:class:`NetworkedKalmanFilter`) is the exact linear-MMSE recursion for this
system when noise ``w_tot(t)`` and ``ν(t)`` are correlated at the same step (the one-step
predictor form, Simon 2006 §7.1; Anderson & Moore 1979 §5.5), with

* missed measurements: a vehicle whose sensor packet is lost contributes neither its
  ``z^φ_j`` nor its ``z^q_j`` row; the matching columns of the cross-covariance ``S`` are
  dropped with them, so the noise estimate ``ŵ = S_a Σ_a⁻¹ (z_a − H_a x̂⁻)`` uses the arrived
  rows ``a`` only (Sinopoli et al. 2004);
* uncertain control (Garone et al. 2010): when the command's fate is unknown (no
  acknowledgement) the vehicle applies ``ν_j u_j`` with ``ν_j ~ Bernoulli(α_j)``, so the prior
  is ``x̂⁻ = A x̂ + ŵ + B E[ν ∘ u]`` and its covariance gains ``B Cov(ν ∘ u) Bᵀ``:
  ``α(1 − α) B u uᵀ Bᵀ`` for one all-or-none packet, ``B diag(α_j(1 − α_j) u_j²) Bᵀ`` for
  independent packets.

References
----------
.. [1] Reed, B. and Hover, F. (2014). Oceanographic pursuit. Methods in Oceanography 10,
   21–43, §4.3–4.4.
.. [2] Simon, D. (2006). Optimal State Estimation. Wiley, §7.1 (correlated process and
   measurement noise).
.. [3] Anderson, B. D. O. and Moore, J. B. (1979). Optimal Filtering. Prentice-Hall, §5.5.
.. [4] Sinopoli, B., Schenato, L., Franceschetti, M., Poolla, K., Jordan, M. I. and Sastry,
   S. S. (2004). Kalman filtering with intermittent observations. IEEE TAC 49(9), 1453–1464.
.. [5] Garone, E., Sinopoli, B., Goldsmith, A. and Casavola, A. (2010). LQG control for MIMO
   systems over multiple TCP-like erasure channels (arXiv:0909.2172; IEEE TAC 57(2), 2012);
   cited by Reed & Hover (2014, §6.1) for the prior adjustment under an unknown command fate.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from scipy.linalg import LinAlgError, lapack, solve_discrete_are, solve_discrete_lyapunov

from pursuit_replay.errors import DesignError, PursuitError

from .vehicles import Fleet

__all__ = [
    "ControlUncertainty",
    "FrontalPointModel",
    "frontal_point_model",
    "IntegratedSystem",
    "integrated_system",
    "LinearSystem",
    "linear_system",
    "NetworkedKalmanFilter",
    "joseph_prior",
    "steady_state_prior",
    "intermittent_prior",
]

#: How the estimator treats the command it sent: ``applied`` (assumed delivered: PC, NC and the
#: naïve design), ``all-or-none`` (one Bernoulli(α) for the whole fleet, Garone prior with scalar
#: α) or ``independent`` (Bernoulli(α_j) per vehicle, Garone prior with per-vehicle α_j).
ControlUncertainty = Literal["applied", "all-or-none", "independent"]


def _as_matrix(name: str, value: Any, shape: tuple[int | None, int | None]) -> np.ndarray:
    arr = np.array(value, dtype=float)
    if arr.ndim == 0:
        arr = arr.reshape(1, 1)
    if arr.ndim != 2 or any(s is not None and s != a for s, a in zip(shape, arr.shape)):
        want = tuple("?" if s is None else s for s in shape)
        raise DesignError(f"matrix {name} has shape {arr.shape}, expected {want}")
    if not np.all(np.isfinite(arr)):
        raise DesignError(f"matrix {name} contains NaN or infinity")
    arr.setflags(write=False)
    return arr


def _spectral_radius(a: np.ndarray) -> float:
    return float(np.max(np.abs(np.linalg.eigvals(a)))) if a.size else 0.0


@dataclass(frozen=True)
class FrontalPointModel:
    """An FP model ``x⁺ = A x + w``, ``p̃ = C x + v``, ``Cov[w; v] = [[Qw, S], [Sᵀ, Rv]]``.

    Attributes
    ----------
    A : ndarray, (n, n)
    C : ndarray, (N, n)
    Qw : ndarray, (n, n)
    S : ndarray, (n, N)
    Rv : ndarray, (N, N)
    source : str
        ``innovations`` (from an identified ``A, K, C, Re``), ``exact`` or ``general``.
    """

    A: np.ndarray
    C: np.ndarray
    Qw: np.ndarray
    S: np.ndarray
    Rv: np.ndarray
    source: str = "general"

    def __post_init__(self) -> None:
        a = _as_matrix("A_p", self.A, (None, None))
        n = a.shape[0]
        if a.shape != (n, n):
            raise DesignError(f"matrix A_p must be square, got shape {a.shape}")
        c = _as_matrix("C_p", self.C, (None, n))
        big_n = c.shape[0]
        object.__setattr__(self, "A", a)
        object.__setattr__(self, "C", c)
        object.__setattr__(self, "Qw", _as_matrix("Q_w", self.Qw, (n, n)))
        object.__setattr__(self, "S", _as_matrix("S", self.S, (n, big_n)))
        object.__setattr__(self, "Rv", _as_matrix("R_v", self.Rv, (big_n, big_n)))
        joint = np.block([[self.Qw, self.S], [self.S.T, self.Rv]])
        lam = np.linalg.eigvalsh(0.5 * (joint + joint.T))
        if lam.min() < -1e-9 * max(1.0, lam.max()):
            raise DesignError(
                "the FP noise covariance [[Q_w, S], [Sᵀ, R_v]] is not positive semidefinite "
                f"(smallest eigenvalue {lam.min():.3g}); check the model's K and Re"
            )

    @classmethod
    def from_innovations(cls, A: Any, K: Any, C: Any, Re: Any) -> FrontalPointModel:
        """From an innovations model ``x⁺ = A x + K e``, ``p̃ = C x + e``, ``Cov e = Re``."""
        k = np.asarray(K, dtype=float)
        re = np.asarray(Re, dtype=float)
        re = 0.5 * (re + re.T)
        qw = k @ re @ k.T
        qw = 0.5 * (qw + qw.T)  # exactly symmetric: Riccati solvers check it to ~100 ulp
        return cls(A=A, C=C, Qw=qw, S=k @ re, Rv=re, source="innovations")

    @classmethod
    def exact(cls, A: Any, C: Any, Q: Any) -> FrontalPointModel:
        """The true linear system ``x⁺ = A x + w``, ``p̃ = C x`` (``S = 0``, ``R_v = 0``)."""
        a = np.asarray(A, dtype=float)
        c = np.asarray(C, dtype=float)
        n, big_n = a.shape[0], c.shape[0]
        return cls(
            A=a, C=c, Qw=Q, S=np.zeros((n, big_n)), Rv=np.zeros((big_n, big_n)), source="exact"
        )

    @property
    def n_states(self) -> int:
        return int(self.A.shape[0])

    @property
    def n_sites(self) -> int:
        return int(self.C.shape[0])

    def stationary_covariance(self, *, name: str = "model") -> np.ndarray:
        """``Π = A Π Aᵀ + Q_w``, the stationary state covariance (needs ρ(A) < 1)."""
        rho = _spectral_radius(self.A)
        if not rho < 1.0:
            raise DesignError(
                f"{name}: matrix A_p has spectral radius {rho:.6g} ≥ 1, so the FP model has no "
                "stationary covariance and the FP modes (uncontrollable by the vehicles) cannot "
                "be stabilised; identify a stable model"
            )
        pi = solve_discrete_lyapunov(self.A, self.Qw)
        return 0.5 * (pi + pi.T)

    def to_arrays(self, prefix: str = "fp_") -> dict[str, np.ndarray]:
        """Plain arrays for the log's model attachment."""
        return {
            f"{prefix}A": np.array(self.A),
            f"{prefix}C": np.array(self.C),
            f"{prefix}Qw": np.array(self.Qw),
            f"{prefix}S": np.array(self.S),
            f"{prefix}Rv": np.array(self.Rv),
            f"{prefix}source": np.array(self.source),
        }


def frontal_point_model(obj: Any, *, name: str = "model") -> FrontalPointModel:
    """Coerce a model to :class:`FrontalPointModel`.

    Accepts a :class:`FrontalPointModel`; anything with attributes ``A, K, C, Re`` (an
    identified ``StochasticModel``, innovations form); or a tuple ``(A, C, Q)`` (exact, ``S =
    0``, ``R_v = 0``) or ``(A, C, Q, S, R_v)`` (general form).
    """
    if isinstance(obj, FrontalPointModel):
        return obj
    if all(hasattr(obj, k) for k in ("A", "K", "C", "Re")):
        return FrontalPointModel.from_innovations(obj.A, obj.K, obj.C, obj.Re)
    if isinstance(obj, (tuple, list)):
        if len(obj) == 3:
            return FrontalPointModel.exact(*obj)
        if len(obj) == 5:
            a, c, q, s, r = obj
            return FrontalPointModel(A=a, C=c, Qw=q, S=s, Rv=r, source="general")
    raise DesignError(
        f"{name}: expected a StochasticModel (A, K, C, Re), a FrontalPointModel, or a tuple "
        f"(A, C, Q) / (A, C, Q, S, R_v); got {type(obj).__name__}"
    )


def _gradient_vector(G: Any, n_sites: int, *, name: str = "G") -> np.ndarray:
    g = np.array(G, dtype=float)
    if g.ndim == 2:  # (T, N): a representative gradient for design
        g = np.nanmean(np.abs(g), axis=0)
    if g.ndim == 0:
        g = np.full(n_sites, float(g))
    if g.shape != (n_sites,):
        raise DesignError(f"{name} must have length N={n_sites} (or shape (T, N)), got {g.shape}")
    if not np.all(np.isfinite(g)) or np.any(g <= 0):
        j = int(np.flatnonzero(~(np.isfinite(g) & (g > 0)))[0])
        raise DesignError(
            f"{name}[{j}]={float(g[j])!r}: gradient magnitudes must be finite and > 0"
        )
    return g


@dataclass(frozen=True)
class LinearSystem:
    """A generic linear-Gaussian system for :class:`NetworkedKalmanFilter`.

    ``x⁺ = A x + B u + w``, ``z = H x + ν``, ``Cov[w; ν] = [[Q, S], [Sᵀ, R]]``, and an output
    ``y = C_y x + v`` to estimate with ``Cov v = R_v``, ``Cov(v, ν) = S_v``. Every measurement
    row is its own packet. Build it with :func:`linear_system`; the integrated system of
    eqs. (4)–(6) is :class:`IntegratedSystem`.
    """

    A: np.ndarray
    B: np.ndarray
    Q: np.ndarray
    H: np.ndarray
    R: np.ndarray
    S: np.ndarray
    Cy: np.ndarray
    Rv: np.ndarray
    Sv: np.ndarray

    @property
    def n_states(self) -> int:
        return int(self.A.shape[0])

    @property
    def n_inputs(self) -> int:
        return int(self.B.shape[1])

    @property
    def packet_of_row(self) -> np.ndarray:
        """Packet index of each measurement row (here: one packet per row)."""
        return np.arange(self.H.shape[0])

    def stationary_prior(self) -> np.ndarray:
        """``Π = A Π Aᵀ + Q`` (needs ρ(A) < 1; otherwise pass ``P0`` to the filter)."""
        rho = _spectral_radius(self.A)
        if not rho < 1.0:
            raise DesignError(
                f"matrix A has spectral radius {rho:.6g} ≥ 1: no stationary prior; give P0"
            )
        pi = solve_discrete_lyapunov(self.A, self.Q)
        return 0.5 * (pi + pi.T)


def linear_system(
    A: Any,
    B: Any,
    H: Any,
    Q: Any,
    R: Any,
    *,
    S: Any = None,
    Cy: Any = None,
    Rv: Any = None,
    Sv: Any = None,
) -> LinearSystem:
    """Build a :class:`LinearSystem` (defaults ``S = 0``, ``C_y = I``, ``R_v = 0``, ``S_v = 0``)."""
    a = _as_matrix("A", A, (None, None))
    n = a.shape[0]
    h = _as_matrix("H", H, (None, n))
    m = h.shape[0]
    b = _as_matrix("B", B, (n, None))
    cy = _as_matrix("Cy", np.eye(n) if Cy is None else Cy, (None, n))
    p = cy.shape[0]
    return LinearSystem(
        A=a,
        B=b,
        Q=_as_matrix("Q", Q, (n, n)),
        H=h,
        R=_as_matrix("R", R, (m, m)),
        S=_as_matrix("S", np.zeros((n, m)) if S is None else S, (n, m)),
        Cy=cy,
        Rv=_as_matrix("Rv", np.zeros((p, p)) if Rv is None else Rv, (p, p)),
        Sv=_as_matrix("Sv", np.zeros((p, m)) if Sv is None else Sv, (p, m)),
    )


@dataclass(frozen=True)
class IntegratedSystem(LinearSystem):
    """The integrated FP + vehicle system of eqs. (4)–(6) at one gradient ``G``: a
    :class:`LinearSystem` (its matrices ``A … Sv``) with the models it was built from.

    State ``x = [x_p; x_q]`` (``n = n_p + n_q``), control ``u`` (N), measurement
    ``z = [z^φ; z^q]`` (2N), estimated output ``p̃ = C_y x + v``.

    Attributes
    ----------
    fp : FrontalPointModel
    fleet : Fleet
    G : ndarray, (N,)
    r_phi : float or ndarray (N,)
        ``R_φ``: one variance for all vehicles, or one per vehicle (``R_φ = diag(r_φ,j)``).
    A, B, Q : ndarray
        ``(n, n)``, ``(n, N)``, ``(n, n)``.
    H, R : ndarray
        ``(2N, n)``, ``(2N, 2N)`` at this ``G``.
    S : ndarray
        ``(n, 2N)``, ``Cov(w_tot, ν)``.
    Cy, Rv, Sv : ndarray
        ``(N, n)``, ``(N, N)``, ``(N, 2N)``: ``p̃ = C_y x + v``, ``Cov v``, ``Cov(v, ν)``.
    H_phi0, H_q : ndarray
        ``(N, n)`` rows ``[−C_p, C_q]`` (before scaling by G) and ``[0, C_q]``.
    W_error : ndarray
        ``(N, n)``, the positioning error ``q̃ − C_p x_p = W_error x`` (the ``v`` part of
        ``p̃`` is white and uncontrollable).
    """

    fp: FrontalPointModel
    fleet: Fleet
    G: np.ndarray
    r_phi: float | np.ndarray
    H_phi0: np.ndarray
    H_q: np.ndarray
    W_error: np.ndarray

    @property
    def n_p(self) -> int:
        return self.fp.n_states

    @property
    def n_sites(self) -> int:
        return int(self.B.shape[1])

    @property
    def packet_of_row(self) -> np.ndarray:
        """Packet (vehicle) of each measurement row: ``z^φ_j`` and ``z^q_j`` travel together."""
        return np.concatenate([np.arange(self.n_sites), np.arange(self.n_sites)])

    def with_gradient(self, G: Any) -> IntegratedSystem:
        """The same system at another gradient ``G`` (N,)."""
        return integrated_system(self.fp, self.fleet, G=G, r_phi=self.r_phi)

    def noise_covariance(self) -> np.ndarray:
        """Eq. (6): ``Cov[w_tot; ν]``, ``(n + 2N, n + 2N)``."""
        return np.block([[self.Q, self.S], [self.S.T, self.R]])

    def stationary_prior(self) -> np.ndarray:
        """An initial prior covariance: ``blkdiag(Π_p, Q_q)`` (FP stationary, vehicle ~ Q_q)."""
        n_p = self.n_p
        p0 = np.zeros((self.n_states, self.n_states))
        p0[:n_p, :n_p] = self.fp.stationary_covariance()
        p0[n_p:, n_p:] = self.fleet.Q
        return p0

    def to_arrays(self, prefix: str = "system_") -> dict[str, np.ndarray]:
        """Plain arrays for the log's model attachment."""
        names = ("A", "B", "Q", "H", "R", "S", "Cy", "Rv", "Sv", "G")
        d = {f"{prefix}{k}": np.array(getattr(self, k)) for k in names}
        d[f"{prefix}r_phi"] = np.array(self.r_phi)
        return d


def integrated_system(
    fp: FrontalPointModel, fleet: Fleet, *, G: Any, r_phi: float | np.ndarray
) -> IntegratedSystem:
    """Build eqs. (4)–(6) from an FP model, a fleet, the gradients and ``R_φ``.

    Parameters
    ----------
    fp : FrontalPointModel
        ``N`` outputs.
    fleet : Fleet
        ``N`` vehicles.
    G : array_like
        ``(N,)`` gradient magnitudes ``|∇φ̄(p̄_j)|`` (a ``(T, N)`` array is averaged in time).
    r_phi : float or array_like (N,)
        ``R_φ`` > 0, scalar-field measurement noise variance: one value for every vehicle, or
        one per vehicle (a heterogeneous fleet, ``R_φ = diag(r_φ,j)``).
    """
    big_n = fp.n_sites
    if fleet.n_vehicles != big_n:
        raise DesignError(
            f"the FP model has N={big_n} sites but the fleet has {fleet.n_vehicles} vehicles"
        )
    r_phi = _r_phi_value(r_phi, big_n)
    g = _gradient_vector(G, big_n)
    n_p, n_q = fp.n_states, fleet.order
    n = n_p + n_q
    A = np.zeros((n, n))
    A[:n_p, :n_p] = fp.A
    A[n_p:, n_p:] = fleet.A
    B = np.zeros((n, big_n))
    B[n_p:] = fleet.B
    Q = np.zeros((n, n))
    Q[:n_p, :n_p] = fp.Qw
    Q[n_p:, n_p:] = fleet.Q
    h_phi0 = np.zeros((big_n, n))
    h_phi0[:, :n_p] = -fp.C
    h_phi0[:, n_p:] = fleet.C
    h_q = np.zeros((big_n, n))
    h_q[:, n_p:] = fleet.C
    H = np.vstack([g[:, None] * h_phi0, h_q])
    R = np.zeros((2 * big_n, 2 * big_n))
    R[:big_n, :big_n] = g[:, None] * fp.Rv * g[None, :] + _r_phi_matrix(r_phi, big_n)
    R[big_n:, big_n:] = fleet.R
    S = np.zeros((n, 2 * big_n))
    S[:n_p, :big_n] = -fp.S * g[None, :]
    Cy = np.zeros((big_n, n))
    Cy[:, :n_p] = fp.C
    Sv = np.zeros((big_n, 2 * big_n))
    Sv[:, :big_n] = -fp.Rv * g[None, :]
    # Covariances exactly symmetric (sums of products are symmetric only to round-off, and
    # scipy's Riccati solvers refuse a Q or R that is not symmetric to ~100 ulp).
    Q = 0.5 * (Q + Q.T)
    R = 0.5 * (R + R.T)
    arrays = dict(A=A, B=B, Q=Q, H=H, R=R, S=S, Cy=Cy, Sv=Sv, H_phi0=h_phi0, H_q=h_q,
                  W_error=h_phi0.copy(), Rv=np.array(fp.Rv))
    for v in arrays.values():
        v.setflags(write=False)
    g.setflags(write=False)
    return IntegratedSystem(fp=fp, fleet=fleet, G=g, r_phi=r_phi, **arrays)


# --- per-vehicle R_φ (a heterogeneous fleet): a scalar stays a float, so a homogeneous fleet's
# matrices are bit for bit those of r_φ·I; a vector is kept as a read-only (N,) array.


def _r_phi_value(r_phi: Any, big_n: int) -> float | np.ndarray:
    """``r_phi`` checked: a finite float > 0, or an (N,) array of them."""
    if np.ndim(r_phi) == 0:
        value = float(r_phi)
        if not (np.isfinite(value) and value > 0):
            raise DesignError(f"r_phi={r_phi!r} must be a finite variance > 0")
        return value
    vec = np.array(r_phi, dtype=float)
    if vec.shape != (big_n,):
        raise DesignError(
            f"r_phi has shape {vec.shape}: give one variance, or one per vehicle ({big_n},)"
        )
    if not np.all(np.isfinite(vec) & (vec > 0)):
        raise DesignError(f"r_phi={vec.tolist()} must hold finite variances > 0")
    vec.setflags(write=False)
    return vec


def _r_phi_matrix(r_phi: float | np.ndarray, big_n: int) -> np.ndarray:
    """``R_φ`` as an (N, N) matrix: ``r_φ I`` or ``diag(r_φ,j)``."""
    if np.ndim(r_phi) == 0:
        return r_phi * np.eye(big_n)
    return np.diag(np.asarray(r_phi, dtype=float))


def _predictor_gain(system: IntegratedSystem | LinearSystem, P: np.ndarray) -> np.ndarray:
    A, H, R, S = system.A, system.H, system.R, system.S
    return np.linalg.solve(H @ P @ H.T + R, (A @ P @ H.T + S).T).T


def steady_state_prior(
    system: IntegratedSystem | LinearSystem, *, name: str = "estimator"
) -> np.ndarray:
    """Steady-state prior covariance of the lossless filter (β = 1).

    Solves the filter DARE with cross-covariance,

    .. math::

        P = A P A^T + Q - (A P H^T + S)(H P H^T + R)^{-1}(A P H^T + S)^T,

    with :func:`scipy.linalg.solve_discrete_are` on the dual problem ``(Aᵀ, Hᵀ, Q, R, s=S)``
    (python-control's ``dlqe`` refuses a cross-covariance).

    Raises
    ------
    DesignError
        Naming ``name`` when no stabilising solution exists.
    """
    try:
        P = solve_discrete_are(system.A.T, system.H.T, system.Q, system.R, s=system.S)
    except (LinAlgError, ValueError) as exc:
        raise DesignError(
            f"{name}: the filter Riccati equation (A, H, Q, R, S) has no stabilising solution "
            f"({exc}); check that A_p is stable and R_phi > 0"
        ) from exc
    P = 0.5 * (P + P.T)
    if not np.all(np.isfinite(P)):
        raise DesignError(f"{name}: the filter Riccati solution P contains NaN or infinity")
    rho = _spectral_radius(system.A - _predictor_gain(system, P) @ system.H)
    if not rho < 1.0:
        raise DesignError(
            f"{name}: the filter Riccati solution P is not stabilising (ρ(A − K H) = {rho:.6g})"
        )
    return P


def intermittent_prior(
    system: IntegratedSystem | LinearSystem,
    beta: float,
    *,
    name: str = "estimator",
    rtol: float = 1e-10,
    max_iter: int = 200_000,
) -> np.ndarray:
    """Fixed point of the modified algebraic Riccati equation for all-or-none arrivals.

    With every measurement arriving together with probability β̄, Sinopoli et al. (2004) bound
    the expected prior covariance by the fixed point of

    .. math::

        V = A V A^T + Q - \\bar\\beta (A V H^T + S)(H V H^T + R)^{-1}(A V H^T + S)^T,

    which exists iff β̄ exceeds a critical value λ_c (for a scalar system ``λ_c = 1 − 1/a²``).
    Iterated from the lossless DARE solution, the sequence increases monotonically to the
    fixed point or diverges.

    Raises
    ------
    DesignError
        Naming ``name`` and the matrix when the iteration diverges (β̄ below λ_c).

    References
    ----------
    .. [1] Sinopoli, B. et al. (2004). Kalman filtering with intermittent observations. IEEE
       TAC 49(9), 1453–1464, Theorems 2–3.
    """
    b = float(beta)
    if not (0.0 <= b <= 1.0):
        raise DesignError(f"{name}: beta={beta!r} is not a probability")
    V = steady_state_prior(system, name=name)
    if b == 1.0:
        return V
    A, H, Q, R, S = system.A, system.H, system.Q, system.R, system.S
    scale0 = max(1.0, float(np.abs(V).max()))
    for _ in range(max_iter):
        M = A @ V @ H.T + S
        V_new = A @ V @ A.T + Q - b * M @ np.linalg.solve(H @ V @ H.T + R, M.T)
        V_new = 0.5 * (V_new + V_new.T)
        big = float(np.abs(V_new).max())
        if not np.isfinite(big) or big > 1e12 * scale0:
            break
        if float(np.abs(V_new - V).max()) <= rtol * big:
            return V_new
        V = V_new
    raise DesignError(
        f"{name}: the intermittent-observation Riccati equation for the prior covariance V "
        f"does not converge with beta={b:.4g} (below the critical arrival rate); raise beta"
    )


def joseph_prior(A: np.ndarray, K: np.ndarray, H: np.ndarray, P: np.ndarray, Q: np.ndarray,
                 S: np.ndarray, R: np.ndarray) -> np.ndarray:
    """The predictor covariance with correlated noise in Joseph form, ``K = M Σ⁻¹``:
    ``½ (X + Xᵀ)``, ``X = (A − K H) P (A − K H)ᵀ + Q − K Sᵀ − S Kᵀ + K R Kᵀ``, by one fixed
    sequence of operations (the single filter's and the batch's shared covariance's, so their
    numbers are the same bit for bit)."""
    F = A - K @ H
    P0 = F @ P @ F.T
    P0 += Q
    KS = K @ S.T
    P0 -= KS
    P0 -= KS.T
    P0 += K @ R @ K.T
    P0 += P0.T
    P0 *= 0.5
    return P0


class NetworkedKalmanFilter:
    """Time-varying Kalman filter: correlated noise, missed measurements, uncertain control.

    One step at time t, given the prior ``x̂⁻ = E[x(t) | Z_{t−1}]``, ``P⁻`` and the arrived
    rows ``a`` of ``z(t)``:

    .. math::

        \\Sigma &= H_a P^- H_a^T + R_{aa}, \\qquad \\epsilon = z_a - H_a \\hat x^-, \\\\
        M &= A P^- H_a^T + S_{:a}, \\qquad Y = C_y P^- H_a^T + S_{v,:a}, \\\\
        \\hat x(t|t) &= \\hat x^- + P^- H_a^T \\Sigma^{-1}\\epsilon, \\qquad
        \\hat{\\tilde p}(t|t) = C_y \\hat x^- + Y \\Sigma^{-1} \\epsilon, \\\\
        \\mathrm{Var}(\\tilde p | Z_t) &= C_y P^- C_y^T + R_v - Y \\Sigma^{-1} Y^T, \\\\
        \\hat x^0(t+1) &= A \\hat x^- + M \\Sigma^{-1} \\epsilon
          \\;(= A\\hat x(t|t) + \\hat w(t|t)), \\qquad
        P^0(t+1) = A P^- A^T + Q - M \\Sigma^{-1} M^T .

    :meth:`update` computes these; ``x̂⁰`` is the one-step prediction before the control, which
    the controllers of :mod:`recorders.controllers` feed back. :meth:`predict` then adds the
    control: ``x̂⁻(t+1) = x̂⁰ + B E[ν ∘ u]`` and ``P⁻(t+1) = P⁰ + B Cov(ν ∘ u) Bᵀ`` (Garone
    et al. 2010), see :data:`ControlUncertainty`.

    Missing rows are removed by masking, with fixed shapes: a lost row gets a zero row in
    ``H``, a zero column in ``S`` and ``S_v``, a unit diagonal entry (and no coupling) in
    ``R``, and a zero innovation — algebraically identical to deleting it.

    Parameters
    ----------
    system : IntegratedSystem or LinearSystem
    control : {"applied", "all-or-none", "independent"}
        How the prior treats the sent command (see :data:`ControlUncertainty`).
    alpha : float or array_like, optional
        Command success probability: a scalar for ``all-or-none``, ``(N,)`` for
        ``independent``. Unused (must be None) for ``applied``.
    x0, P0 : ndarray, optional
        Initial prior; default ``0`` and :meth:`IntegratedSystem.stationary_prior`.

    References
    ----------
    .. [1] Simon, D. (2006). Optimal State Estimation, §7.1.
    .. [2] Sinopoli, B. et al. (2004). Kalman filtering with intermittent observations.
    .. [3] Garone, E., Sinopoli, B., Goldsmith, A., Casavola, A. (2010). LQG control for MIMO
       systems over multiple TCP-like erasure channels. arXiv:0909.2172.
    """

    def __init__(
        self,
        system: IntegratedSystem | LinearSystem,
        *,
        control: ControlUncertainty = "applied",
        alpha: float | np.ndarray | None = None,
        x0: np.ndarray | None = None,
        P0: np.ndarray | None = None,
    ) -> None:
        self.system = system
        n = system.n_states
        m = int(system.H.shape[0])
        big_n = int(system.B.shape[1])  # inputs (vehicles)
        p = int(system.Cy.shape[0])  # estimated outputs
        self.n, self.N, self.m, self.p = n, big_n, m, p
        self._packet_of_row = np.asarray(system.packet_of_row)
        self._n_packets = int(self._packet_of_row.max()) + 1 if m else 0
        self._integrated = isinstance(system, IntegratedSystem)
        if control not in ("applied", "all-or-none", "independent"):
            raise DesignError(
                f"unknown control uncertainty {control!r}; use applied, all-or-none or "
                "independent"
            )
        self.control = control
        if control == "applied":
            if alpha is not None:
                raise DesignError("alpha is only meaningful for an uncertain control model")
            self._alpha = None
        elif control == "all-or-none":
            a = np.asarray(alpha, dtype=float)
            if a.ndim != 0 or not (0.0 <= float(a) <= 1.0):
                raise DesignError(
                    f"all-or-none control needs a scalar alpha in [0, 1], got {alpha!r}"
                )
            self._alpha = float(a)
        else:
            a = np.array(alpha, dtype=float)
            if a.ndim == 0:
                a = np.full(big_n, float(a))
            if a.shape != (big_n,) or np.any((a < 0) | (a > 1)):
                raise DesignError(
                    f"independent control needs alpha of length N={big_n} in [0, 1], got {alpha!r}"
                )
            self._alpha = a
            self._alpha_var = a * (1.0 - a)

        # fixed matrices
        self._A = np.ascontiguousarray(system.A)
        self._AT = np.ascontiguousarray(system.A.T)
        self._B = np.ascontiguousarray(system.B)
        self._Q = np.ascontiguousarray(system.Q)
        self._AC = np.ascontiguousarray(np.vstack([system.A, system.Cy]))
        self._Cy = np.ascontiguousarray(system.Cy)
        self._rv_diag = np.ascontiguousarray(np.diag(system.Rv))
        # gradient-dependent matrices (rebuilt in place when G changes)
        self._H = np.array(system.H)
        self._R = np.array(system.R)
        self._Sz = np.zeros((n + p, m))  # [S; S_v]: Cov([w_tot; v], ν)
        self._Sz[:n] = system.S
        self._Sz[n:] = system.Sv
        if self._integrated:
            self._H_phi0 = system.H_phi0
            self._fp_S = system.fp.S
            self._fp_Rv = system.fp.Rv
            self._n_p = system.n_p
            self._G = np.array(system.G)
        self._rhs = np.empty((m, 1 + n + p), order="F")  # LAPACK layout: no copy

        self.x = np.zeros(n) if x0 is None else np.array(x0, dtype=float).reshape(n)
        self.P = system.stationary_prior() if P0 is None else np.array(P0, dtype=float)
        if self.P.shape != (n, n):
            raise DesignError(f"P0 has shape {self.P.shape}, expected {(n, n)}")
        self.x_filtered = self.x.copy()
        self.x_pred0 = self.x.copy()
        self.P_pred0 = self.P.copy()
        self.p_hat = np.zeros(p)
        self.p_var = np.zeros(p)
        self.steps = 0

    def set_gradient(self, G: np.ndarray) -> None:
        """Use gradient magnitudes ``G`` (N,) in ``H``, ``R`` and ``S`` from now on."""
        if not self._integrated:
            raise DesignError("set_gradient needs an IntegratedSystem (eqs. 4–6)")
        g = np.asarray(G, dtype=float)
        if np.array_equal(g, self._G):
            return
        big_n, n_p, n = self.N, self._n_p, self.n
        self._G = g.copy()
        np.multiply(g[:, None], self._H_phi0, out=self._H[:big_n])
        self._R[:big_n, :big_n] = g[:, None] * self._fp_Rv * g[None, :]
        self._R[:big_n, :big_n] += _r_phi_matrix(self.system.r_phi, big_n)
        np.multiply(-self._fp_S, g[None, :], out=self._Sz[:n_p, :big_n])
        np.multiply(-self._fp_Rv, g[None, :], out=self._Sz[n:, :big_n])

    def update(
        self,
        z: np.ndarray,
        delivered: np.ndarray | None = None,
        *,
        G: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Measurement update with the arrived rows; one-step prediction before control.

        Parameters
        ----------
        z : ndarray, (m,)
            The measurement (``[z^φ; z^q]`` for the integrated system). Entries of lost rows
            are ignored (may be NaN).
        delivered : ndarray of bool, optional
            Per-packet flags (``(N,)`` vehicles for the integrated system: a vehicle's
            ``z^φ_j`` and ``z^q_j`` travel together) or per-row flags ``(m,)``; default all
            arrived.
        G : ndarray, (N,), optional
            This step's gradient magnitudes.

        Returns
        -------
        p_hat, p_var, x_pred0 : ndarray
            ``E[p̃(t) | Z_t]`` (the output ``y = C_y x + v``), its variance, and ``x̂⁰(t+1)``
            (n,). Fresh arrays each step.
        """
        if G is not None:
            self.set_gradient(G)
        x, P = self.x, self.P
        n = self.n
        H, R, Sz = self._H, self._R, self._Sz
        innov = z - H @ x
        if delivered is None or delivered.all():
            Hm, Rm, Szm = H, R, Sz
        else:
            a = delivered.astype(float)
            if a.shape[0] != self.m:
                a = a[self._packet_of_row]
            Hm = H * a[:, None]
            Rm = R * (a[:, None] * a[None, :])
            Rm += np.diag(1.0 - a)
            Szm = Sz * a[None, :]
            innov = np.where(a > 0, innov, 0.0)
        PHt = P @ Hm.T
        sigma = Hm @ PHt
        sigma += Rm
        ACP = self._AC @ P
        MY = ACP @ Hm.T
        MY += Szm
        rhs = self._rhs
        rhs[:, 0] = innov
        rhs[:, 1:] = MY.T
        _, sol, info = lapack.dposv(sigma, rhs)
        if info != 0:
            raise PursuitError(
                f"estimator step {self.steps}: the innovation covariance Σ is not positive "
                f"definite (LAPACK dposv info={info}); check R_phi, R_q and the model noise"
            )
        s0 = sol[:, 0]
        pred = self._AC @ x + MY @ s0
        self.x_filtered = x + PHt @ s0
        self.x_pred0 = pred[:n]
        self.p_hat = pred[n:]
        # Joseph form of the predictor covariance with correlated noise, K = M Σ⁻¹:
        #   P⁺ = (A − K H) P (A − K H)ᵀ + Q − K Sᵀ − S Kᵀ + K R Kᵀ,
        # equal to A P Aᵀ + Q − M Σ⁻¹ Mᵀ in exact arithmetic but a sum of positive
        # semidefinite terms ([I −K] [[Q S] [Sᵀ R]] [I −K]ᵀ and F P Fᵀ), so round-off cannot
        # make it indefinite. The difference form did, with precise sensors: a double-gyre
        # mission at Rφ/mean|G|² = 0.01 failed with an indefinite Σ at step 120.
        K = sol[:, 1 : 1 + n].T
        P0 = joseph_prior(self._A, K, Hm, P, self._Q, Szm[:n], Rm)
        self.P_pred0 = P0
        var = (ACP[n:] * self._Cy).sum(axis=1)
        var += self._rv_diag
        var -= (MY[n:] * sol[:, 1 + n :].T).sum(axis=1)
        np.maximum(var, 0.0, out=var)  # a variance; round-off may dip below zero
        self.p_var = var
        return self.p_hat, var, self.x_pred0

    def predict(self, u: np.ndarray, delivered: np.ndarray | None = None) -> None:
        """Time update with the command ``u`` sent at this step.

        Parameters
        ----------
        u : ndarray, (N,)
            The command sent (after saturation).
        delivered : ndarray of bool, (N,), optional
            An acknowledgement: when given, the fate of each command is known and the prior
            uses ``ν ∘ u`` exactly with no added covariance. Without it the prior follows the
            filter's :data:`ControlUncertainty`.
        """
        B = self._B
        P = self.P_pred0
        if delivered is not None:
            self.x = self.x_pred0 + B @ (u * delivered)
        elif self.control == "applied":
            self.x = self.x_pred0 + B @ u
        elif self.control == "all-or-none":
            a = self._alpha
            bu = B @ u
            self.x = self.x_pred0 + a * bu
            P = P + (a * (1.0 - a)) * np.outer(bu, bu)
        else:
            self.x = self.x_pred0 + B @ (self._alpha * u)
            P = P + (B * (self._alpha_var * u * u)) @ B.T
        self.P = 0.5 * (P + P.T)
        self.steps += 1
