"""The LTI chained mass of paper §5.1 (Table 2): exact discretisation and ideal projector.

Eight unit masses sit nominally on a line and move laterally. Each is tied to ground by a
spring ``kg`` and a damper ``bg``, to its neighbours by springs ``kn`` and dampers ``bn``, and
forced by zero-mean white noise of intensity ``w_j`` (0.13 on masses 1–7, 0.26 on mass 8). With
the state ``s = [p_1..p_N, ṗ_1..ṗ_N]``

.. math::

    \\dot s = A_c s + B_w w,\\qquad
    A_c = \\begin{bmatrix} 0 & I \\\\ -K & -B \\end{bmatrix},\\quad
    K = k_g I + k_n L,\\; B = b_g I + b_n L,\\quad B_w = \\begin{bmatrix} 0 \\\\ I \\end{bmatrix},

where ``L`` is the Laplacian of the path graph (free ends). Sampled at ``dt = 1`` the exact
discrete-time system is ``s(t+1) = A_d s(t) + w_d(t)``, ``A_d = e^{A_c dt}``,
``Q_d = ∫_0^dt e^{A_c τ} B_w W B_wᵀ e^{A_cᵀ τ} dτ`` (Van Loan's method), and the frontal point
perturbations are the positions, ``p̃ = C_d s`` with ``C_d = [I 0]`` — the paper's ideal
projector. The initial condition is ``p_j(0) = 0.1 sin(2πj/(N−1)) + 0.5 η`` with η ~ N(0, 1)
independently per mass and member, ``ṗ_j(0) = 0``.

The field rendition lets the same mission code serve every dataset: along the line
``x = site_x[j]`` the field is the ramp ``φ = Φ + G_j (y − p_j)`` of known gradient ``G_j`` and
unit reference gradient ``ḡn = (0, 1)``; between the lines ``p`` and ``G`` are blended with a
smoothstep, whose zero slope at the lines keeps ``∂φ/∂x = 0`` there.
"""

from __future__ import annotations

from dataclasses import dataclass, field as dc_field
from typing import Any

import numpy as np
import scipy.linalg
import xarray as xr

from pursuit_replay.errors import EnsembleError

from .base import make_ensemble

__all__ = [
    "ChainedMassParameters",
    "ChainedMass",
    "chained_mass",
    "chained_mass_continuous",
    "van_loan",
]


@dataclass(frozen=True)
class ChainedMassParameters:
    """Physical parameters of the chained mass (paper Table 2).

    Attributes
    ----------
    n_masses : int
        Number of masses N (= number of frontal points).
    kn, kg : float
        Neighbour and ground spring constants.
    bn, bg : float
        Neighbour and ground damping constants.
    w : float
        White-noise force intensity on masses 1 … N−1.
    w_last : float
        White-noise force intensity on mass N.
    dt : float
        Sampling interval of the discrete-time system.
    ic_amplitude, ic_noise : float
        The initial condition ``p_j(0) = ic_amplitude · sin(2πj/(N−1)) + ic_noise · η``.
    """

    n_masses: int = 8
    kn: float = 0.02
    kg: float = 0.048
    bn: float = 0.3
    bg: float = 0.01
    w: float = 0.13
    w_last: float = 0.26
    dt: float = 1.0
    ic_amplitude: float = 0.1
    ic_noise: float = 0.5

    def __post_init__(self) -> None:
        if int(self.n_masses) < 2:
            raise EnsembleError(f"n_masses = {self.n_masses}; the chain needs at least 2 masses")
        for name in ("kn", "kg", "bn", "bg", "w", "w_last", "ic_noise"):
            v = float(getattr(self, name))
            if not (np.isfinite(v) and v >= 0):
                raise EnsembleError(f"chained-mass parameter {name} = {v}; it must be >= 0")
        if not (np.isfinite(self.dt) and self.dt > 0):
            raise EnsembleError(f"chained-mass dt = {self.dt}; it must be positive")


def chained_mass_continuous(
    params: ChainedMassParameters = ChainedMassParameters(),
) -> tuple[np.ndarray, np.ndarray]:
    """The continuous-time system ``(A_c, Q_c)`` with ``Q_c = B_w W B_wᵀ``.

    Returns
    -------
    A_c : ndarray, shape (2N, 2N)
    Q_c : ndarray, shape (2N, 2N)
        Intensity of the white noise driving the state (non-zero in the velocity block only).
    """
    n = int(params.n_masses)
    lap = np.diag(np.r_[1.0, 2.0 * np.ones(n - 2), 1.0]) - np.eye(n, k=1) - np.eye(n, k=-1)
    K = params.kg * np.eye(n) + params.kn * lap
    B = params.bg * np.eye(n) + params.bn * lap
    A_c = np.block([[np.zeros((n, n)), np.eye(n)], [-K, -B]])
    W = np.diag(np.r_[np.full(n - 1, params.w), params.w_last])
    Bw = np.vstack([np.zeros((n, n)), np.eye(n)])
    return A_c, Bw @ W @ Bw.T


def van_loan(A_c: np.ndarray, Q_c: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact discretisation of ``ds = A_c s dt + dβ``, ``E[dβ dβᵀ] = Q_c dt``.

    .. math::

        \\exp\\left(\\begin{bmatrix} -A_c & Q_c \\\\ 0 & A_c^T \\end{bmatrix} dt\\right)
        = \\begin{bmatrix} \\cdot & F_{12} \\\\ 0 & F_{22} \\end{bmatrix},\\qquad
        A_d = F_{22}^T,\\quad Q_d = F_{22}^T F_{12}.

    Returns
    -------
    A_d, Q_d : ndarray
        ``A_d = e^{A_c dt}`` and ``Q_d = ∫_0^dt e^{A_c τ} Q_c e^{A_cᵀ τ} dτ`` (symmetrised).

    References
    ----------
    C. F. Van Loan, "Computing integrals involving the matrix exponential", IEEE Trans.
    Automatic Control 23(3), 395–404, 1978.
    """
    A_c = np.asarray(A_c, float)
    Q_c = np.asarray(Q_c, float)
    n = A_c.shape[0]
    M = np.zeros((2 * n, 2 * n))
    M[:n, :n] = -A_c
    M[:n, n:] = Q_c
    M[n:, n:] = A_c.T
    F = scipy.linalg.expm(M * float(dt))
    A_d = F[n:, n:].T
    Q_d = A_d @ F[:n, n:]
    return A_d, 0.5 * (Q_d + Q_d.T)


@dataclass(frozen=True, eq=False)
class ChainedMass:
    """An ensemble of chained-mass runs: the ideal projector's output and the true system.

    Attributes
    ----------
    p_tilde : xarray.DataArray, dims (member, time, site)
        Frontal-point perturbations p̃_ij(t) (the mass positions).
    state : xarray.DataArray, dims (member, time, state)
        The full state ``[p, ṗ]``.
    A_d, Q_d : ndarray, shape (2N, 2N)
        Exact discrete-time dynamics and process-noise covariance (Van Loan).
    C_d : ndarray, shape (N, 2N)
        Position selector ``[I 0]``: ``p̃ = C_d s``.
    A_c, Q_c : ndarray, shape (2N, 2N)
        The continuous-time system.
    G : ndarray, shape (N,)
        Gradient magnitude of the field rendition at each site.
    site_x : ndarray, shape (N,)
        The x position of each site's line (``p̄_j = (site_x[j], 0)``, ``ḡn = (0, 1)``).
    level : float
        The level Φ of the rendition.
    dt : float
        Step length.
    parameters : ChainedMassParameters
    seed : int or None
    """

    p_tilde: xr.DataArray
    state: xr.DataArray
    A_d: np.ndarray
    Q_d: np.ndarray
    C_d: np.ndarray
    A_c: np.ndarray
    Q_c: np.ndarray
    G: np.ndarray
    site_x: np.ndarray
    level: float
    dt: float
    parameters: ChainedMassParameters = dc_field(default_factory=ChainedMassParameters)
    seed: int | None = None

    @property
    def members(self) -> int:
        return int(self.p_tilde.sizes["member"])

    @property
    def steps(self) -> int:
        return int(self.p_tilde.sizes["time"])

    @property
    def attrs(self) -> dict[str, Any]:
        """The ensemble attributes of the field rendition (``level``, ``dt``, units, …)."""
        return {
            "source": "chained-mass",
            "level": float(self.level),
            "scalar_name": "phi",
            "scalar_units": "1",
            "length_units": "1",
            "time_units": "1",
            "dt": float(self.dt),
            "synthetic": 1,
        }

    def given_projection(self) -> Any:
        """The chained mass's own (ideal) projection of every member (§5.1).

        The field rendition is the linear ramp across each site's line, so the projector is
        ideal: ``p̄_j = (site_x[j], 0)``, ``ḡn = (0, 1)``, ``G_j`` the ramp's slope and
        ``p̃ = positions`` of the masses. A field ensemble has no such method; its projection
        is computed by :func:`recorders.projector.project` (see
        :func:`recorders.ensembles.given_projection`).

        Returns
        -------
        recorders.projector.Projection
            ``references.method == "given"``; no member excluded.
        """
        from recorders import projector as proj

        p = self.p_tilde.transpose("member", "time", "site")
        m, t, n = p.shape
        p_bar = np.zeros((t, n, 2))
        p_bar[:, :, 0] = np.asarray(self.site_x, dtype=float)
        g_n = np.zeros((t, n, 2))
        g_n[:, :, 1] = 1.0
        refs = proj.References(
            p_bar=p_bar, g_n=g_n,
            G=np.broadcast_to(np.asarray(self.G, dtype=float), (t, n)).copy(),
            level=float(self.level), time=np.asarray(p["time"].values, dtype=float),
            method="given", length_units=str(self.attrs["length_units"]),
        )
        values = np.asarray(p.values, dtype=float)
        return proj.Projection(
            references=refs, p_tilde=values, positions=p_bar[None] + values[..., None] * g_n[None],
            members=np.asarray(p["member"].values), excluded=np.zeros(m, dtype=bool),
        )

    def stationary_covariance(self) -> np.ndarray:
        """``P = A_d P A_dᵀ + Q_d``, the stationary state covariance (discrete Lyapunov)."""
        return scipy.linalg.solve_discrete_lyapunov(self.A_d, self.Q_d)

    def field(self, *, points_per_site: int = 4, ny: int = 21) -> xr.Dataset:
        """The field rendition as an ensemble in the one form.

        ``φ(x, y) = Φ + G(x) (y − p(x))``, where ``p(x)`` and ``G(x)`` equal ``p_j`` and
        ``G_j`` on the line ``x = site_x[j]`` and are blended by the smoothstep
        ``3u² − 2u³`` in between (constant beyond the end lines). ``φ`` is linear in ``y``,
        so any ``y`` grid represents it exactly under linear interpolation; the grid holds
        every site line as a column.

        Parameters
        ----------
        points_per_site : int, keyword-only
            Grid columns per site spacing.
        ny : int, keyword-only
            Rows of the ``y`` grid (spanning 1.2 × the largest |p̃|).
        """
        if int(points_per_site) < 1 or int(ny) < 2:
            raise EnsembleError("field() needs points_per_site >= 1 and ny >= 2")
        sx = np.asarray(self.site_x, float)
        spacing = float(np.min(np.diff(sx)))
        step = spacing / int(points_per_site)
        x = np.arange(sx[0] - spacing / 2, sx[-1] + spacing / 2 + step / 2, step)
        x = np.round(x / step) * step
        p = np.asarray(self.p_tilde.values, float)  # (M, T, N)
        half = 1.2 * float(np.max(np.abs(p))) + 1.0 / max(float(np.min(np.abs(self.G))), 1e-12)
        y = np.linspace(-half, half, int(ny))
        w = _blend_weights(sx, x)  # (nx, N): p(x) = w @ p_j
        px = p @ w.T  # (M, T, nx)
        gx = w @ np.asarray(self.G, float)  # (nx,)
        phi = self.level + gx[None, None, None, :] * (
            y[None, None, :, None] - px[:, :, None, :]
        )
        region = (float(x[0]), float(x[-1]), float(y[0]), float(y[-1]))
        return make_ensemble(
            phi,
            x=x,
            y=y,
            dt=self.dt,
            t0=float(self.p_tilde.time.values[0]),
            members=self.p_tilde.member.values,
            source="chained-mass",
            level=self.level,
            scalar_name="phi",
            scalar_units="1",
            length_units="1",
            time_units="1",
            synthetic=True,
            region=region,
            attrs={
                "description": "linear-ramp rendition phi = level + G_j (y - p_j) of the "
                "chained mass (Reed & Hover 2014, section 5.1)",
                "seed": -1 if self.seed is None else int(self.seed),
            },
        )

    def to_xarray(self) -> xr.Dataset:
        """The field rendition plus ``p_tilde``, ``A_d``, ``Q_d``, ``C_d``, ``G``, ``site_x``."""
        ds = self.field()
        ds["p_tilde"] = self.p_tilde
        ds["A_d"] = (("state", "state_col"), self.A_d)
        ds["Q_d"] = (("state", "state_col"), self.Q_d)
        ds["C_d"] = (("site", "state_col"), self.C_d)
        ds["A_c"] = (("state", "state_col"), self.A_c)
        ds["Q_c"] = (("state", "state_col"), self.Q_c)
        ds["G"] = (("site",), np.asarray(self.G, float))
        ds["site_x"] = (("site",), np.asarray(self.site_x, float))
        for k, v in vars(self.parameters).items():
            ds.attrs[f"param_{k}"] = v
        return ds


def _blend_weights(sx: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Weights ``(len(x), N)`` of the smoothstep blend of per-site values onto ``x``."""
    n = sx.size
    w = np.zeros((x.size, n))
    k = np.clip(np.searchsorted(sx, x, side="right") - 1, 0, n - 2)
    u = np.clip((x - sx[k]) / (sx[k + 1] - sx[k]), 0.0, 1.0)
    s = u * u * (3.0 - 2.0 * u)
    rows = np.arange(x.size)
    w[rows, k] = 1.0 - s
    w[rows, k + 1] += s
    return w


def chained_mass(
    members: int = 25,
    steps: int = 176,
    seed: int | np.random.Generator = 0,
    *,
    parameters: ChainedMassParameters | None = None,
    gradient: float | np.ndarray = 1.0,
    spacing: float = 1.0,
    level: float = 0.0,
) -> ChainedMass:
    """Simulate an ensemble of the chained mass with its exact discrete-time system (§5.1).

    Parameters
    ----------
    members : int
        Ensemble size M.
    steps : int
        Number of output times T (``t = 0, dt, …, (T−1) dt``; ``t = 0`` is the initial
        condition).
    seed : int or numpy.random.Generator
        Source of all randomness (initial positions and the process noise); member ``i``
        draws from the ``i``-th spawned child generator, so the first members of a larger
        ensemble equal a smaller one's.
    parameters : ChainedMassParameters, keyword-only
        Table 2 values by default.
    gradient : float or array of N, keyword-only
        ``G_j`` of the field rendition.
    spacing : float, keyword-only
        Distance between the site lines, ``site_x = spacing · arange(N)``.
    level : float, keyword-only
        Level Φ of the rendition.

    Returns
    -------
    ChainedMass

    References
    ----------
    B. Reed and F. Hover, "Oceanographic pursuit: Networked control of multiple vehicles
    tracking dynamic ocean features", Methods in Oceanography 10, 21–43, 2014, §5.1, Table 2.
    """
    prm = ChainedMassParameters() if parameters is None else parameters
    members, steps = int(members), int(steps)
    if members < 1 or steps < 1:
        raise EnsembleError(f"chained mass needs members >= 1 and steps >= 1 (got {members}, {steps})")
    n = int(prm.n_masses)
    G = np.broadcast_to(np.asarray(gradient, float), (n,)).copy()
    if not np.all(np.isfinite(G)) or np.any(G == 0):
        raise EnsembleError(f"gradient {gradient!r}: every G_j must be finite and non-zero")
    if not (np.isfinite(spacing) and spacing > 0):
        raise EnsembleError(f"spacing = {spacing}; it must be positive")
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    seed_int = None if isinstance(seed, np.random.Generator) else int(seed)

    A_c, Q_c = chained_mass_continuous(prm)
    A_d, Q_d = van_loan(A_c, Q_c, prm.dt)
    C_d = np.hstack([np.eye(n), np.zeros((n, n))])
    L = scipy.linalg.cholesky(Q_d, lower=True)

    j = np.arange(1, n + 1)
    s = np.zeros((members, steps, 2 * n))
    eta = np.empty((members, n))
    noise = np.empty((members, max(steps - 1, 0), 2 * n))
    for i, g in enumerate(rng.spawn(members)):  # member i does not depend on the ensemble size
        eta[i] = g.standard_normal(n)
        noise[i] = g.standard_normal((max(steps - 1, 0), 2 * n))
    s[:, 0, :n] = prm.ic_amplitude * np.sin(2 * np.pi * j / (n - 1)) + prm.ic_noise * eta
    noise = noise @ L.T
    for t in range(1, steps):
        s[:, t] = s[:, t - 1] @ A_d.T + noise[:, t - 1]

    time = prm.dt * np.arange(steps)
    coords = {
        "member": ("member", np.arange(members, dtype=np.int64)),
        "time": ("time", time, {"units": "1"}),
    }
    p_tilde = xr.DataArray(
        s[:, :, :n],
        dims=("member", "time", "site"),
        coords={**coords, "site": ("site", np.arange(n, dtype=np.int64))},
        name="p_tilde",
        attrs={"long_name": "frontal point perturbation (mass position)", "units": "1"},
    )
    state = xr.DataArray(
        s,
        dims=("member", "time", "state"),
        coords={**coords, "state": ("state", np.arange(2 * n, dtype=np.int64))},
        name="state",
        attrs={"long_name": "chained-mass state [positions, velocities]"},
    )
    return ChainedMass(
        p_tilde=p_tilde,
        state=state,
        A_d=A_d,
        Q_d=Q_d,
        C_d=C_d,
        A_c=A_c,
        Q_c=Q_c,
        G=G,
        site_x=float(spacing) * np.arange(n, dtype=float),
        level=float(level),
        dt=float(prm.dt),
        parameters=prm,
        seed=seed_int,
    )
