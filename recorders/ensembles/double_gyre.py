"""The wind-driven double gyre of paper §5.2: a barotropic vorticity solver and its ensemble.

Also here (supporting §5.2's "just starting to become unstable"): the tilted steady branch by
Newton continuation with the exact sparse Jacobian, and its linear stability (eigenvalues of the
linearised operator by shift-invert Arnoldi), which locate the Hopf bifurcation the default
regime sits just past.

Reed & Hover (2014) study "a 176-timestep period that takes place when the gyre system is just
starting to become unstable, soon after which all structure is lost", and follow a vorticity
contour. Their ensemble came from a finite-volume Navier–Stokes code (Ueckermann & Lermusiaux
2012), which is not available; this module computes the same canonical problem here.

Equations (nondimensional, basin ``[0, 1] × [0, 2]``, β-plane, rigid lid)
------------------------------------------------------------------------
.. math::

    \\zeta_t + J(\\psi, \\zeta) + \\beta \\psi_x = F(y) - r \\zeta + \\nu \\nabla^2 \\zeta,
    \\qquad \\zeta = \\nabla^2 \\psi, \\qquad (u, v) = (-\\psi_y, \\psi_x),

with ``J(ψ, ζ) = ψ_x ζ_y − ψ_y ζ_x``, ``β = 1/Ro``, ``ν = 1/Re`` and the wind forcing
``F = (1/Ro) curl τ``. The wind stress is the paper's ``τx = −cos(2πy')/(2π)`` in the basin
coordinate ``y' = y/L_y ∈ [0, 1]``; its curl in that coordinate is ``−sin(2πy')``, so
``F(y) = −(A/Ro) sin(π y)`` with amplitude ``A = 1`` (``wind``). Walls are free slip:
``ψ = 0`` and ``ζ = 0`` on all four walls. Scales (Greatbatch & Nadiga 2000; San et al.
2011): ``L`` the basin width, ``U = τ0/(ρ H β L)`` the Sverdrup velocity, time ``L/U``,
``Ro = U/(β L²)``, ``Re = U L / A_h`` (``A_h`` lateral viscosity), ``r = r* L/U`` bottom drag.
The boundary-layer widths are the Munk width ``δ_M = (Ro/Re)^{1/3}`` and the inertial width
``δ_I = Ro^{1/2}``. The interior obeys Sverdrup balance ``β ψ_x ≈ F``, i.e.
``ψ ≈ (1 − x) sin(πy)``, closed by a western boundary current.

Regimes
-------
Both regimes hold the Munk width ``δ_M = (Ro/Re)^{1/3} = 0.04`` (2.5 cells at ``n = 64``) and
differ in the inertial width ``δ_I = √Ro``. Measured here with this module's own solver: the
steady symmetric double gyre (``ζ(x, 2 − y) = −ζ(x, y)``, inter-gyre jet along ``y = 1``) loses
stability at ``δ_I ≈ 0.033`` to a real, jet-shifting mode (a pitchfork); past it the stable
states are two mirror-image *tilted* steady branches. On the tilted branch the least-damped
eigenmode is oscillatory and crosses into instability at ``δ_I ≈ 0.0386`` (a Hopf
bifurcation): by :func:`linear_stability` on the Newton-continued branch, its growth rate is
σ = −1.50 at δ_I = 0.037, −0.52 at 0.038, −0.107 at 0.0385, +0.259 at 0.039 and +0.579 at
0.0395, with period 0.47–0.44 (23.7–21.8 outputs of 0.02).

* ``regime = "hopf"`` (default) — the paper's "period … when the gyre system is just starting to
  become unstable": ``δ_I = 0.0395`` (``Ro = 1.56025e-3``, ``Re = 24.379``), just past the Hopf
  point. The leading mode has σ = +0.579 (e-folding time 1.73 = 86 outputs) and
  ω = 14.41 (period 0.436 = 21.8 outputs); the next mode is damped at σ = −8.0. Members start
  from the unstable tilted steady state (:func:`tilted_steady_state`: relaxation at
  ``δ_I = 0.037`` where the branch is stable, then Newton continuation; cached) plus a smooth
  random vorticity perturbation (:func:`smooth_perturbations`, member ``m``'s own generator) of
  ``perturbation = 5 %`` of the state's RMS vorticity — the ensemble's uncertainty is in the
  initial conditions (§2.7) — and are integrated ``burn_in = 10`` outputs before recording, with
  the steady wind. The meander grows along the jet and lengthens its period as it saturates
  towards a limit cycle. The projector's suggested front is the rim of the northern
  recirculation, ``Φ = 90`` (:data:`HOPF_LEVEL`), in the region ``x ∈ [0.25, 0.5]``,
  ``y ∈ [0.9, 1.5]`` (:data:`DEFAULT_REGION`); the zero-vorticity line reconnects with the
  meander's next crest in members with a large meander, and its FPs jump (P5). Measured on the
  study's 25 identification members (seed 0, references over all 25, ``integrator = "rk3"``):
  0 of 25 members excluded, FP RMS 1.27–2.49 grid cells (≥ 2 at 6 of 8 sites; seed 1: 0 of 25,
  1.31–2.56, ≥ 2 at 6 of 8), no reference step clipped (P2), |Δp̄|/|Δp̃| ≈ 0.6 (P4), a spectral
  peak at 25.1 outputs (39× the power of the lowest frequency), coherence ≥ 0.999 between
  neighbouring sites and a phase lag of 12–18° per site, one sign from site 0 to site 7: a wave
  travelling along the front. The identified model's slowest poles are complex with period
  24.1 outputs, and with PC weighting the Hankel singular values break after the second
  (paper Fig. 4).
* ``regime = "stochastic-wind"`` — the earlier design, ``Ro = 0.001``, ``Re = 16`` (δ_I ≈
  0.032, just *below* the pitchfork), members started from the spun-up symmetric state and
  driven by red wind noise: each member's wind curl is ``F_m(y, t) = F(y) + (1/Ro) Σ_j a_mj(t)
  S_j(y)`` with the shapes :func:`wind_shapes` (``−sin(jπy/2)``, j = 1..3) and independent
  Ornstein–Uhlenbeck coefficients of standard deviation ``wind_noise = 0.03`` of the mean curl
  and memory ``τ = 0.15`` (:func:`red_wind_coefficients`), after a ``burn_in = 50``-output
  burn-in. Its least-damped mode is real (σ ≈ −2.9), so its FP perturbations are red noise
  (≈ 0.9 grid cells RMS, a seesaw across the jet), not a travelling wave.

The scalar of the ensemble is the relative vorticity ζ. Its suggested level Φ (attribute
``level``) is the regime's: 90, the recirculation's rim, for ``"hopf"``; 0, the line of zero
vorticity between the gyres where the jet is, for ``"stochastic-wind"``.

Numerics
--------
Second-order finite differences on ``n × 2n`` cells (``n`` a power of two, spacing
``d = 1/n``): the Poisson problem ``∇²ψ = ζ`` is inverted exactly for the 5-point Laplacian by
type-1 discrete sine transforms (fast because ``n`` and ``2n`` are powers of two); the
Jacobian is Arakawa's (1966) nine-point form, which conserves the discrete energy and enstrophy
(``Σ ψ J = Σ ζ J = 0``) and is antisymmetric; time stepping is the three-stage, third-order
strong-stability-preserving Runge–Kutta scheme of Shu & Osher (1988) (``integrator = "rk3"``,
the default; ``"ab3"`` is the third-order Adams–Bashforth scheme started by two RK3 steps, the
earlier default). The step is chosen at every output from the current velocities so that
``Δt λ`` lies inside the scheme's stability region for every grid mode (advection, β and
viscosity), times a safety factor ``cfl`` (:func:`stable_dt`). The stiffest modes here have
viscous and advective parts of similar size, where RK3's region reaches ≈ 4× as far as AB3's
for 3× the tendency evaluations: at the Hopf regime's speeds RK3 needs ≈ 1.4× fewer
evaluations (58 against 82 per output); both are third order (tested) and at their own steps
differ by less than their truncation errors, which over 10 outputs are ~10⁻⁴ of the
perturbations (float32 round-off: ~5·10⁻⁶). A run that blows up anyway raises
:class:`~pursuit_replay.errors.EnsembleError` naming the member and
output step. Members are integrated in blocks of a few (vectorised over the block), in float32
by default for the ensemble (float64 for the spin-up); the stencils work on flattened,
contiguous padded arrays so that NumPy runs long loops.

References
----------
A. Arakawa, "Computational design for long-term numerical integration of the equations of fluid
motion: two-dimensional incompressible flow. Part I", J. Comput. Phys. 1, 119–143, 1966.
R. J. Greatbatch and B. T. Nadiga, "Four-gyre circulation in a barotropic model with
double-gyre wind forcing", J. Phys. Oceanogr. 30, 1461–1471, 2000.
O. San, A. E. Staples, Z. Wang and T. Iliescu, "Approximate deconvolution large eddy simulation
of a barotropic ocean circulation model", Ocean Modelling 40, 120–132, 2011.
C.-W. Shu and S. Osher, "Efficient implementation of essentially non-oscillatory shock-capturing
schemes", J. Comput. Phys. 77, 439–471, 1988.
M. P. Ueckermann and P. F. J. Lermusiaux, "2.29 Finite Volume MATLAB Framework Documentation",
MIT MSEAS report, 2012. B. Reed and F. Hover, Methods in Oceanography 10, 21–43, 2014, §5.2.
"""

from __future__ import annotations

import json
import math
import os
import time as _time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from functools import lru_cache
from typing import Any, Final, Literal

import numpy as np
import scipy.fft
import scipy.sparse
import scipy.sparse.linalg
import xarray as xr

from pursuit_replay.errors import EnsembleError

from ..threads import single_threaded_blas
from . import cache as _cache
from .base import make_ensemble

__all__ = [
    "Regime",
    "REGIMES",
    "MUNK_WIDTH",
    "HOPF_INERTIAL_WIDTH",
    "HOPF_LEVEL",
    "TILT_START_INERTIAL_WIDTH",
    "GyreParameters",
    "PoissonSolver",
    "arakawa_jacobian",
    "laplacian",
    "Integrator",
    "INTEGRATORS",
    "stable_dt",
    "ab3_stable_dt",
    "SpinUp",
    "spin_up",
    "integrate",
    "SteadyState",
    "steady_state",
    "steady_residual",
    "steady_jacobian",
    "newton_steady_state",
    "tilted_steady_state",
    "LinearStability",
    "linear_stability",
    "smooth_perturbations",
    "wind_shapes",
    "red_wind_coefficients",
    "double_gyre",
    "DEFAULT_REGION",
]

FloatName = Literal["float32", "float64"]

Integrator = Literal["rk3", "ab3"]
"""Time stepping: ``"rk3"`` the three-stage SSP Runge–Kutta scheme of Shu & Osher (the default),
``"ab3"`` third-order Adams–Bashforth started by two RK3 steps (the earlier default)."""

#: The time-stepping schemes.
INTEGRATORS: Final[tuple[str, ...]] = ("rk3", "ab3")

Regime = Literal["hopf", "stochastic-wind"]
"""``"hopf"``: members start near the tilted steady state just past its Hopf bifurcation (the
default, the paper's onset of instability). ``"stochastic-wind"``: members start from the
spun-up symmetric state below the pitchfork and are driven by red wind noise."""

#: Munk width (Ro/Re)^(1/3) of both regimes, and the inertial width √Ro of the Hopf regime.
MUNK_WIDTH: Final[float] = 0.04
HOPF_INERTIAL_WIDTH: Final[float] = 0.0395

#: Default level Φ of the Hopf regime (relative vorticity, units U/L): the rim of the
#: recirculation, ≈ 1.5 × the tilted state's RMS vorticity (61) and a third of its peak (265).
#: The zero-vorticity line lies in the weak-gradient gap between the recirculation and the
#: next crest of the meander downstream; where a member's meander is large that gap pinches
#: and the zero line reconnects with the crest, so its FP jumps by ten cells or more in one
#: step (P5 excludes the member). The rim has a strong gradient and is displaced smoothly.
HOPF_LEVEL: Final[float] = 90.0

#: Defaults of each regime: the dynamics (each can be overridden by its keyword of
#: :func:`double_gyre`) and the projector's suggested level Φ and region (ensemble attributes).
REGIMES: Final[dict[str, dict[str, Any]]] = {
    "hopf": dict(rossby=HOPF_INERTIAL_WIDTH**2, reynolds=HOPF_INERTIAL_WIDTH**2 / MUNK_WIDTH**3,
                 perturbation=0.05, wind_noise=0.0, burn_in=10, region=(0.25, 0.5, 0.9, 1.5),
                 level=HOPF_LEVEL),
    "stochastic-wind": dict(rossby=1.0e-3, reynolds=16.0, perturbation=1e-4, wind_noise=0.03,
                            burn_in=50, region=(0.05, 0.5, 0.75, 1.25), level=0.0),
}

#: Suggested region of interest for the reference front of the default (Hopf) regime, basin
#: units: the eastern end of the northern gyre's inertial recirculation, where the jet wraps
#: around it and the meander is largest (west of x = 0.25 the rim runs into the western
#: boundary layer, where the perturbations are small).
DEFAULT_REGION: Final[tuple[float, float, float, float]] = (0.25, 0.5, 0.9, 1.5)

_SOLVER_VERSION: Final[int] = 2


# ------------------------------------------------------------------------------------------
# Parameters and grid
# ------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class GyreParameters:
    """Nondimensional parameters and grid of the double gyre.

    Attributes
    ----------
    n : int
        Cells across the basin (``x``); ``2n`` along ``y``. A power of two (fast transforms);
        the grid has ``(n − 1) × (2n − 1)`` interior points plus the walls.
    rossby : float
        ``Ro = U / (β L²)``; ``β = 1/Ro``.
    reynolds : float
        ``Re = U L / A_h``; ``ν = 1/Re``.
    friction : float
        Linear bottom drag ``r`` (in units of ``U/L``).
    wind : float
        Amplitude ``A`` of the wind-stress curl, ``F = −(A/Ro) sin(πy)``.
    """

    n: int = 64
    rossby: float = 1.0e-3
    reynolds: float = 16.0
    friction: float = 0.0
    wind: float = 1.0

    def __post_init__(self) -> None:
        n = int(self.n)
        if n < 4 or n & (n - 1):
            raise EnsembleError(
                f"double gyre n = {self.n}: the number of cells across the basin must be a "
                "power of two >= 4 (the sine-transform Poisson solver is fast only then)"
            )
        for name in ("rossby", "reynolds"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v > 0):
                raise EnsembleError(f"double gyre {name} = {v}; it must be positive")
        if not (math.isfinite(self.friction) and self.friction >= 0):
            raise EnsembleError(f"double gyre friction = {self.friction}; it must be >= 0")
        if not math.isfinite(self.wind):
            raise EnsembleError(f"double gyre wind = {self.wind}; it must be finite")
        if self.munk_width < self.dx:
            raise EnsembleError(
                f"double gyre: the Munk layer (Ro/Re)^(1/3) = {self.munk_width:.4f} is thinner "
                f"than one grid cell ({self.dx:.4f}); raise n or lower the Reynolds number"
            )

    @property
    def dx(self) -> float:
        """Grid spacing ``d = 1/n`` (the same in x and y)."""
        return 1.0 / int(self.n)

    @property
    def beta(self) -> float:
        return 1.0 / float(self.rossby)

    @property
    def nu(self) -> float:
        return 1.0 / float(self.reynolds)

    @property
    def munk_width(self) -> float:
        """``δ_M = (Ro/Re)^{1/3}`` (= (ν/β)^{1/3})."""
        return (float(self.rossby) / float(self.reynolds)) ** (1.0 / 3.0)

    @property
    def inertial_width(self) -> float:
        """``δ_I = Ro^{1/2}``."""
        return math.sqrt(float(self.rossby))

    @property
    def interior_shape(self) -> tuple[int, int]:
        """``(ny, nx)`` of the interior points."""
        return 2 * int(self.n) - 1, int(self.n) - 1

    @property
    def padded_shape(self) -> tuple[int, int]:
        """``(ny + 2, nx + 2)``: interior plus the walls."""
        return 2 * int(self.n) + 1, int(self.n) + 1

    def grid(self, *, walls: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """``(x, y)`` node coordinates, with or without the wall nodes."""
        n = int(self.n)
        x = np.arange(n + 1) / n
        y = np.arange(2 * n + 1) / n
        return (x, y) if walls else (x[1:-1], y[1:-1])

    def forcing(self) -> np.ndarray:
        """``F = −(A/Ro) sin(πy)`` on the padded grid (zero on the walls)."""
        x, y = self.grid()
        F = np.zeros(self.padded_shape)
        F[1:-1, 1:-1] = (-(self.wind / self.rossby) * np.sin(np.pi * y[1:-1]))[:, None]
        return F

    def as_dict(self) -> dict[str, float | int]:
        return {
            "n": int(self.n),
            "rossby": float(self.rossby),
            "reynolds": float(self.reynolds),
            "friction": float(self.friction),
            "wind": float(self.wind),
        }


# ------------------------------------------------------------------------------------------
# Operators
# ------------------------------------------------------------------------------------------


class PoissonSolver:
    """Exact inverse of the 5-point Laplacian with ψ = 0 on the walls (type-1 DST).

    For interior values ``ζ[..., ny, nx]`` on a grid of spacing ``dx`` (the same in both
    directions), ``solve`` returns ψ with ``Δ_h ψ = ζ``, where the sine modes
    ``sin(kπ i/(nx+1)) sin(lπ j/(ny+1))`` are eigenvectors of ``Δ_h`` with eigenvalues
    ``λ_kl = (2 cos(kπ/(nx+1)) − 2 + 2 cos(lπ/(ny+1)) − 2) / dx²``.

    References
    ----------
    W. H. Press et al., Numerical Recipes, 3rd ed., §20.4 (Fourier methods for Poisson).
    """

    def __init__(self, nx: int, ny: int, dx: float, *, dtype: FloatName = "float64") -> None:
        self.nx, self.ny, self.dx = int(nx), int(ny), float(dx)
        self.dtype = np.dtype(dtype)
        kx = np.arange(1, self.nx + 1)
        ky = np.arange(1, self.ny + 1)
        lam = (
            (2.0 * np.cos(np.pi * ky / (self.ny + 1)) - 2.0)[:, None]
            + (2.0 * np.cos(np.pi * kx / (self.nx + 1)) - 2.0)[None, :]
        ) / self.dx**2
        self.eigenvalues = lam
        self._inv = (1.0 / lam).astype(self.dtype)

    def solve(self, zeta: np.ndarray, *, workers: int | None = None) -> np.ndarray:
        """ψ for interior ``zeta`` of shape ``(..., ny, nx)`` (returns the interior)."""
        h = scipy.fft.dstn(zeta, type=1, axes=(-2, -1), workers=workers)
        h *= self._inv
        return scipy.fft.idstn(h, type=1, axes=(-2, -1), overwrite_x=True, workers=workers)


def _jacobian_flat(p: np.ndarray, z: np.ndarray, width: int, out: np.ndarray, work: dict) -> None:
    """12 d² × Arakawa J(p, z) at the flat indices ``width+1 … size−width−2`` into ``out``.

    ``p`` and ``z`` are flattened contiguous arrays of stacked padded grids (rows of length
    ``width``). With ``Dx a = a_E − a_W`` and ``Dy a = a_N − a_S``,

    ``12 d² J = Dxψ Dyζ − Dyψ Dxζ + (ψ Dyζ − ζ Dyψ)_E − (…)_W + (ζ Dxψ − ψ Dxζ)_N − (…)_S``,

    which is term by term Arakawa's ``J++ + J+× + J×+`` (each ``/4d²``). Values that wrap
    across a row or a member only ever land on wall positions, which callers discard.
    """
    n = p.size
    W = width
    lc = n - 2 * W - 2
    dxp, dxz, dyp, dyz = work["dxp"], work["dxz"], work["dyp"], work["dyz"]
    ps, rq, t1 = work["ps"], work["rq"], work["t1"]
    np.subtract(p[2:], p[:-2], out=dxp)
    np.subtract(z[2:], z[:-2], out=dxz)
    np.subtract(p[2 * W :], p[: -2 * W], out=dyp)
    np.subtract(z[2 * W :], z[: -2 * W], out=dyz)
    tw = t1[: n - 2 * W]
    np.multiply(p[W : n - W], dyz, out=ps)
    np.multiply(z[W : n - W], dyp, out=tw)
    ps -= tw
    np.multiply(z[1 : n - 1], dxp, out=rq)
    np.multiply(p[1 : n - 1], dxz, out=t1)
    rq -= t1
    t = t1[:lc]
    np.multiply(dxp[W : n - W - 2], dyz[1 : n - 2 * W - 1], out=out)
    np.multiply(dyp[1 : n - 2 * W - 1], dxz[W : n - W - 2], out=t)
    out -= t
    out += ps[2:]
    out -= ps[:-2]
    out += rq[2 * W :]
    out -= rq[: n - 2 * W - 2]


def _work_buffers(size: int, width: int, dtype: np.dtype) -> dict[str, np.ndarray]:
    return {
        "dxp": np.empty(size - 2, dtype),
        "dxz": np.empty(size - 2, dtype),
        "dyp": np.empty(size - 2 * width, dtype),
        "dyz": np.empty(size - 2 * width, dtype),
        "ps": np.empty(size - 2 * width, dtype),
        "rq": np.empty(size - 2, dtype),
        "t1": np.empty(size - 2, dtype),
        "t2": np.empty(size - 2, dtype),
    }


def arakawa_jacobian(psi: np.ndarray, zeta: np.ndarray, dx: float) -> np.ndarray:
    """Arakawa's energy- and enstrophy-conserving Jacobian ``J(ψ, ζ) = ψ_x ζ_y − ψ_y ζ_x``.

    Parameters
    ----------
    psi, zeta : ndarray, shape (..., ny + 2, nx + 2)
        Fields on the grid *including* the boundary ring (any boundary values).
    dx : float
        Grid spacing (equal in x and y; axis −1 is x, axis −2 is y).

    Returns
    -------
    ndarray, same shape
        ``J`` at the interior points, zero on the boundary ring.

    Notes
    -----
    ``J = (J++ + J+× + J×+)/3`` (Arakawa 1966, eq. 46). With ψ = ζ = 0 on the boundary
    ``Σ ψ J = Σ ζ J = 0`` exactly (up to round-off), and ``J(a, b) = −J(b, a)`` always.

    References
    ----------
    A. Arakawa, J. Comput. Phys. 1, 119–143, 1966.
    """
    psi = np.asarray(psi)
    zeta = np.asarray(zeta)
    if psi.shape != zeta.shape or psi.ndim < 2:
        raise EnsembleError(f"arakawa_jacobian: psi {psi.shape} and zeta {zeta.shape} differ")
    dtype = np.result_type(psi.dtype, zeta.dtype, np.float32)
    ny2, nx2 = psi.shape[-2:]
    lead = psi.shape[:-2]
    p = np.ascontiguousarray(psi, dtype).reshape(-1)
    z = np.ascontiguousarray(zeta, dtype).reshape(-1)
    n, W = p.size, nx2
    out_flat = np.zeros(n, dtype)
    _jacobian_flat(p, z, W, out_flat[W + 1 : n - W - 1], _work_buffers(n, W, dtype))
    out_flat *= 1.0 / (12.0 * dx * dx)
    out = out_flat.reshape(lead + (ny2, nx2))
    out[..., 0, :] = 0
    out[..., -1, :] = 0
    out[..., :, 0] = 0
    out[..., :, -1] = 0
    return out


def laplacian(a: np.ndarray, dx: float) -> np.ndarray:
    """5-point Laplacian at the interior points of ``a[..., ny+2, nx+2]`` (zero on the ring)."""
    a = np.asarray(a, float)
    out = np.zeros_like(a)
    out[..., 1:-1, 1:-1] = (
        a[..., 2:, 1:-1] + a[..., :-2, 1:-1] + a[..., 1:-1, 2:] + a[..., 1:-1, :-2]
        - 4.0 * a[..., 1:-1, 1:-1]
    ) / dx**2
    return out


# ------------------------------------------------------------------------------------------
# Time-step control: the stability regions of SSP-RK3 and AB3
# ------------------------------------------------------------------------------------------


def _rk3_amplification(z: np.ndarray) -> np.ndarray:
    """|R(z)| of every three-stage third-order Runge–Kutta scheme: R = 1 + z + z²/2 + z³/6."""
    return np.abs(1.0 + z * (1.0 + z * (0.5 + z / 6.0)))


def _ab3_amplification(z: np.ndarray) -> np.ndarray:
    """Largest root modulus of ``ζ³ − ζ² = z (23 ζ² − 16 ζ + 5)/12`` (AB3's characteristic roots)."""
    z = np.asarray(z, complex).ravel()
    comp = np.zeros((z.size, 3, 3), complex)
    # monic cubic ζ^3 + a2 ζ^2 + a1 ζ + a0
    comp[:, 0, 0] = 1.0 + 23.0 * z / 12.0
    comp[:, 0, 1] = -16.0 * z / 12.0
    comp[:, 0, 2] = 5.0 * z / 12.0
    comp[:, 1, 0] = 1.0
    comp[:, 2, 1] = 1.0
    return np.abs(np.linalg.eigvals(comp)).max(axis=1)


@lru_cache(maxsize=4)
def _radius_table(integrator: Integrator = "rk3") -> tuple[np.ndarray, np.ndarray]:
    """Radius of a scheme's stability region along rays at angles 90°…180° (left half plane).

    ``λΔt = ρ e^{iθ}`` is stable when the amplification factor (RK3: ``|R(λΔt)|``; AB3: every
    characteristic root) is ≤ 1. For each ray the first unstable radius is found by a fine
    scan from the origin (ρ step 0.0025) and then reduced by one step, so the table is never
    larger than the region.
    """
    if integrator not in INTEGRATORS:
        raise EnsembleError(f"integrator = {integrator!r}; use one of {', '.join(INTEGRATORS)}")
    theta = np.deg2rad(np.linspace(90.0, 180.0, 91))
    top, amp = (1200, _rk3_amplification) if integrator == "rk3" else (480, _ab3_amplification)
    rho = np.arange(1, top + 1) * 0.0025
    lam = (rho[None, :] * np.exp(1j * theta)[:, None]).ravel()
    rad = amp(lam).reshape(theta.size, rho.size)
    unstable = rad > 1.0 + 1e-9
    first = np.where(unstable.any(axis=1), unstable.argmax(axis=1), rho.size)
    radius = rho[np.maximum(first - 1, 0)]
    return theta, radius


def _ab3_radius_table() -> tuple[np.ndarray, np.ndarray]:
    """The AB3 stability radius table (:func:`_radius_table` with ``"ab3"``)."""
    return _radius_table("ab3")


def stable_dt(
    params: GyreParameters,
    speed: float,
    *,
    cfl: float = 0.9,
    integrator: Integrator = "rk3",
) -> float:
    """Largest step of ``integrator`` that keeps every grid mode in its stability region, × ``cfl``.

    Frozen-coefficient analysis: for the sine/Fourier mode ``(k_x, k_y)`` the tendency has
    eigenvalue ``λ = −(ν σ + r) + i b`` with the viscous symbol
    ``σ = (4 sin²(k_x d/2) + 4 sin²(k_y d/2))/d²`` and
    ``b = S max(|sin k_x d|, |sin k_y d|)/d + β |sin k_x d|/(d σ)``, where ``S`` is the largest
    ``|u| + |v|`` on the grid: the Arakawa Jacobian's symbol for a uniform flow is bounded mode
    by mode by the centred one, ``(|u||sin k_x d| + |v||sin k_y d|)/d`` (checked numerically),
    and the second term is the β term. The step is ``cfl · min_k ρ(arg λ)/|λ|``, ρ being the
    radius of the scheme's region along that ray (:func:`_radius_table`).

    Per tendency evaluation SSP-RK3 goes further than AB3 here: the double gyre's stiffest
    modes have viscous and advective parts of similar size (``arg λ`` ≈ 130°), where the RK3
    region's radius (≈ 2.4) is about 4× AB3's (≈ 0.6) for 3× the evaluations.

    Parameters
    ----------
    params : GyreParameters
    speed : float
        Largest ``|u| + |v|`` on the grid.
    cfl : float, keyword-only
        Safety factor in (0, 1].
    integrator : {"rk3", "ab3"}, keyword-only
        The time-stepping scheme whose region applies.
    """
    if not (0 < cfl <= 1):
        raise EnsembleError(f"cfl = {cfl}; it must be in (0, 1]")
    a, smax, beta_term = _mode_symbols(params)
    b = abs(float(speed)) * smax + beta_term
    mag = np.hypot(a, b)
    ang = np.pi - np.arctan2(b, a)  # in [π/2, π]
    theta, radius = _radius_table(integrator)
    # conservative: the smaller radius of the two table rays around each angle
    idx = np.clip(np.searchsorted(theta, ang), 1, theta.size - 1)
    rho = np.minimum(radius[idx - 1], radius[idx])
    return float(cfl * np.min(rho / mag))


def ab3_stable_dt(params: GyreParameters, speed: float, *, cfl: float = 0.9) -> float:
    """:func:`stable_dt` for the AB3 scheme."""
    return stable_dt(params, speed, cfl=cfl, integrator="ab3")


@lru_cache(maxsize=16)
def _mode_symbols(params: GyreParameters) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per grid mode: ``ν σ + r``, ``max(|sin k_x d|, |sin k_y d|)/d`` and the β term."""
    d = params.dx
    ny, nx = params.interior_shape
    kx = np.pi * np.arange(1, nx + 1) / (nx + 1)
    ky = np.pi * np.arange(1, ny + 1) / (ny + 1)
    sx, sy = np.abs(np.sin(kx))[None, :], np.abs(np.sin(ky))[:, None]
    sigma = (4 * np.sin(kx / 2)[None, :] ** 2 + 4 * np.sin(ky / 2)[:, None] ** 2) / d**2
    a = params.nu * sigma + params.friction
    return a, np.maximum(sx, sy) / d, params.beta * sx / (d * sigma)


# ------------------------------------------------------------------------------------------
# A block of members: flattened padded state, tendency, AB3 / RK3 stepping
# ------------------------------------------------------------------------------------------


class _Block:
    """``m`` members on stacked padded grids, flattened; ζ is zero on the walls."""

    def __init__(
        self,
        params: GyreParameters,
        m: int,
        dtype: np.dtype,
        wind_scale: np.ndarray | None = None,
    ) -> None:
        self.params = params
        self.m = int(m)
        self.dtype = np.dtype(dtype)
        ny2, nx2 = params.padded_shape
        self.shape = (self.m, ny2, nx2)
        self.W = nx2
        self.size = self.m * ny2 * nx2
        n, W = self.size, self.W
        d = params.dx
        self.poisson = PoissonSolver(nx2 - 2, ny2 - 2, d, dtype=self.dtype.name)
        scale = np.ones(self.m) if wind_scale is None else np.asarray(wind_scale, float)
        self.wind_scale = scale
        F = params.forcing()[None] * scale[:, None, None]
        mask = np.zeros((ny2, nx2))
        mask[1:-1, 1:-1] = 1.0
        self.c0, self.c1 = W + 1, n - W - 1
        self.F_core = F.reshape(-1)[self.c0 : self.c1].astype(self.dtype)
        self._F_mean = self.F_core.copy()
        self._shapes: np.ndarray | None = None
        self.mask_core = np.tile(mask.reshape(-1), self.m)[self.c0 : self.c1].astype(self.dtype)
        self.cJ = self.dtype.type(-1.0 / (12.0 * d * d))
        self.cB = self.dtype.type(-params.beta / (2.0 * d))
        self.cV = self.dtype.type(params.nu / (d * d))
        self.r = self.dtype.type(params.friction)
        self.psi = np.zeros(n, self.dtype)
        self.work = _work_buffers(n, W, self.dtype)
        self.hist = [np.zeros(n, self.dtype) for _ in range(3)]
        self.stage = [np.zeros(n, self.dtype) for _ in range(2)]
        self.n_poisson = 0

    def set_wind_anomaly(self, coefficients: np.ndarray) -> None:
        """Forcing ``F_m = s_m F + (1/Ro) Σ_k a_mk S_k(y)`` with the shapes of :func:`wind_shapes`.

        ``coefficients`` has shape ``(m, K)``; it stays in force until the next call.
        """
        a = np.asarray(coefficients, float)
        if self._shapes is None:
            S = wind_shapes(self.params, a.shape[1])  # (K, ny+2, nx+2)
            self._shapes = S / float(self.params.rossby)
        ny2, nx2 = self.shape[1:]
        anom = np.einsum("mk,kyx->myx", a, self._shapes)
        core = anom.reshape(-1)[self.c0 : self.c1].astype(self.dtype)
        np.add(self._F_mean, core, out=self.F_core)

    # --- the tendency ------------------------------------------------------------------
    def solve_psi(self, z: np.ndarray) -> np.ndarray:
        zi = z.reshape(self.shape)[:, 1:-1, 1:-1]
        self.psi.reshape(self.shape)[:, 1:-1, 1:-1] = self.poisson.solve(zi)
        self.n_poisson += 1
        return self.psi

    def tendency(self, z: np.ndarray, f: np.ndarray) -> np.ndarray:
        """``f = −J(ψ, ζ) − β ψ_x + F − r ζ + ν ∇²ζ`` (zero on the walls); ψ left in self.psi."""
        p = self.solve_psi(z)
        W, c0, c1 = self.W, self.c0, self.c1
        lc = c1 - c0
        fc = f[c0:c1]
        _jacobian_flat(p, z, W, fc, self.work)
        fc *= self.cJ
        t1 = self.work["t1"][:lc]
        t2 = self.work["t2"][:lc]
        np.multiply(self.work["dxp"][W : self.size - W - 2], self.cB, out=t1)
        fc += t1
        np.add(z[c0 + 1 : c1 + 1], z[c0 - 1 : c1 - 1], out=t1)
        t1 += z[c0 + W : c1 + W]
        t1 += z[c0 - W : c1 - W]
        np.multiply(z[c0:c1], 4.0, out=t2)
        t1 -= t2
        t1 *= self.cV
        fc += t1
        if self.r:
            np.multiply(z[c0:c1], self.r, out=t2)
            fc -= t2
        fc += self.F_core
        fc *= self.mask_core
        f[:c0] = 0
        f[c1:] = 0
        return f

    def speeds(self) -> np.ndarray:
        """Per-member max of ``|u| + |v|`` from the last ψ (centred differences)."""
        p = self.psi.reshape(self.shape)
        s = np.abs(p[:, 2:, 1:-1] - p[:, :-2, 1:-1])
        s += np.abs(p[:, 1:-1, 2:] - p[:, 1:-1, :-2])
        return s.reshape(self.m, -1).max(axis=1).astype(float) / (2.0 * self.params.dx)

    # --- stepping ------------------------------------------------------------------------
    def rk3_step(self, z: np.ndarray, dt: float, f0: np.ndarray) -> None:
        """SSP-RK3 (Shu–Osher); ``f0`` receives f(z) at the start of the step."""
        s1, s2 = self.stage
        self.tendency(z, f0)
        np.multiply(f0, dt, out=s1)
        s1 += z  # z1
        self.tendency(s1, s2)
        s2 *= dt
        s2 += s1  # z1 + dt f(z1)
        s2 *= 0.25
        s1[:] = z
        s1 *= 0.75
        s1 += s2  # z2
        self.tendency(s1, s2)
        s2 *= dt
        s2 += s1  # z2 + dt f(z2)
        z *= 1.0 / 3.0
        s2 *= 2.0 / 3.0
        z += s2

    def advance_rk3(self, z: np.ndarray, n_steps: int, dt: float) -> None:
        """``n_steps`` steps of SSP-RK3 (self-starting: the step may change between calls)."""
        f0 = self.hist[0]
        for _ in range(int(n_steps)):
            self.rk3_step(z, dt, f0)

    def advance(self, z: np.ndarray, n_steps: int, dt: float, started: int) -> int:
        """``n_steps`` steps of AB3 (RK3 until two past tendencies exist). Returns the count."""
        h = self.hist
        c2, c1, c0 = (self.dtype.type(v * dt / 12.0) for v in (23.0, -16.0, 5.0))
        s1 = self.stage[0]
        for _ in range(int(n_steps)):
            h.insert(0, h.pop())  # h[0] will hold f(z_n), h[1] f(z_{n-1}), h[2] f(z_{n-2})
            if started < 2:
                self.rk3_step(z, dt, h[0])
            else:
                self.tendency(z, h[0])
                np.multiply(h[0], c2, out=s1)
                z += s1
                np.multiply(h[1], c1, out=s1)
                z += s1
                np.multiply(h[2], c0, out=s1)
                z += s1
            started += 1
        return started


def _run_block(
    block: _Block,
    z: np.ndarray,
    n_out: int,
    dt_out: float,
    *,
    cfl: float,
    on_output: Callable[[int, np.ndarray], None] | None,
    first_member: int = 0,
    growth: float = 1.1,
    wind: np.ndarray | None = None,
    integrator: Integrator = "rk3",
    substeps: int | None = None,
) -> dict[str, Any]:
    """Integrate one block over ``n_out`` output intervals; step chosen per interval.

    The number of sub-steps of each interval comes from :func:`stable_dt` at ``growth`` × the
    block's largest current speed (or is ``substeps``, fixed). AB3 restarts its history (two
    RK3 steps) whenever that number changes much; RK3 needs no history.

    ``wind`` (shape ``(m, n_out, K)``), if given, holds the wind-anomaly coefficients in force
    during each output interval (:meth:`_Block.set_wind_anomaly`).
    """
    if integrator not in INTEGRATORS:
        raise EnsembleError(f"integrator = {integrator!r}; use one of {', '.join(INTEGRATORS)}")
    if substeps is not None and int(substeps) < 1:
        raise EnsembleError(f"substeps = {substeps}; it must be >= 1")
    prm = block.params
    block.solve_psi(z)
    started = 0
    n_sub = 0
    subs: list[int] = []
    zmax0 = max(float(np.max(np.abs(z))), 1e-30)
    for k in range(1, int(n_out) + 1):
        if wind is not None:
            block.set_wind_anomaly(wind[:, k - 1])
        if substeps is not None:
            need = int(substeps)
        else:
            dt_max = stable_dt(prm, growth * float(block.speeds().max()), cfl=cfl,
                               integrator=integrator)
            need = max(1, math.ceil(dt_out / dt_max - 1e-9))
        with np.errstate(over="ignore", invalid="ignore"):  # a blow-up is reported below
            if integrator == "rk3":
                n_sub = need
                block.advance_rk3(z, n_sub, dt_out / n_sub)
            else:
                if need > n_sub or need < 0.85 * n_sub:
                    n_sub = need
                    started = 0  # restart the multistep history with RK3
                started = block.advance(z, n_sub, dt_out / n_sub, started)
        subs.append(n_sub)
        zz = z.reshape(block.shape)
        amp = np.abs(zz).reshape(block.m, -1).max(axis=1)
        bad = ~np.isfinite(amp) | (amp > 1e3 * zmax0 + 1e3)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise EnsembleError(
                f"double gyre blew up at member {first_member + i}, output step {k} "
                f"(t = {k * dt_out:g} after the start, {n_sub} sub-steps of "
                f"{dt_out / n_sub:.3g}): max |ζ| = {amp[i]:.3g}. Lower cfl (now {cfl}), raise "
                f"the resolution n (now {prm.n}) or lower the Reynolds number (now "
                f"{prm.reynolds})"
            )
        if on_output is not None:
            on_output(k, z)
    return {"substeps": subs}


def integrate(
    params: GyreParameters,
    zeta0: np.ndarray,
    *,
    steps: int,
    dt_out: float,
    dtype: FloatName = "float64",
    cfl: float = 0.9,
    wind_scale: np.ndarray | None = None,
    keep: Literal["all", "last"] = "all",
    integrator: Integrator = "rk3",
    substeps: int | None = None,
) -> np.ndarray:
    """Integrate members of the double gyre from ``zeta0`` (one block, no cache).

    Parameters
    ----------
    params : GyreParameters
    zeta0 : ndarray, shape (M, ny + 2, nx + 2) or (ny + 2, nx + 2)
        Initial vorticity on the padded grid (the wall values are set to zero).
    steps : int
        Number of outputs, the first being ``zeta0`` itself; outputs are ``dt_out`` apart.
    dt_out : float
        Output interval (the time step is chosen inside it).
    dtype, cfl, wind_scale : keyword-only
        Precision, safety factor on the stability limit, per-member wind amplitude multipliers.
    keep : {"all", "last"}
        Return every output ``(M, steps, ny+2, nx+2)`` or only the last ``(M, ny+2, nx+2)``.
    integrator : {"rk3", "ab3"}, keyword-only
        Time-stepping scheme (:data:`Integrator`).
    substeps : int, keyword-only
        Fixed sub-steps per output instead of the stability-limited choice (convergence tests;
        a step past the stability limit blows up and raises).
    """
    z0 = np.asarray(zeta0, float)
    single = z0.ndim == 2
    if single:
        z0 = z0[None]
    if z0.shape[1:] != params.padded_shape:
        raise EnsembleError(
            f"zeta0 has grid {z0.shape[1:]}; GyreParameters(n={params.n}) needs "
            f"{params.padded_shape} (walls included)"
        )
    m = z0.shape[0]
    block = _Block(params, m, np.dtype(dtype), wind_scale)
    z = np.ascontiguousarray(z0, block.dtype).copy()
    z[:, 0, :] = z[:, -1, :] = z[:, :, 0] = z[:, :, -1] = 0
    z = z.reshape(-1)
    steps = int(steps)
    out = np.empty((m, steps) + params.padded_shape, float) if keep == "all" else None
    if out is not None and steps > 0:
        out[:, 0] = z.reshape(block.shape)

    def record(k: int, zc: np.ndarray) -> None:
        if out is not None:
            out[:, k] = zc.reshape(block.shape)

    _run_block(block, z, steps - 1, dt_out, cfl=cfl, on_output=record, integrator=integrator,
               substeps=substeps)
    if out is not None:
        return out[0] if single else out
    zf = z.reshape(block.shape).astype(float)
    return zf[0] if single else zf


# ------------------------------------------------------------------------------------------
# Spin-up (cached)
# ------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class SpinUp:
    """The spun-up state of the double gyre.

    Attributes
    ----------
    zeta : ndarray, shape (ny + 2, nx + 2)
        Vorticity at ``time`` (walls included, float64).
    psi : ndarray, same shape
        Streamfunction.
    time : float
        Spin-up duration.
    params : GyreParameters
    asymmetry : float
        ``max|ζ(x, y) + ζ(x, 2 − y)| / max|ζ|`` (zero for the mirror-symmetric state).
    seconds : float
        Wall time of the computation (0 when read from the cache).
    from_cache : bool
    """

    zeta: np.ndarray
    psi: np.ndarray
    time: float
    params: GyreParameters
    asymmetry: float
    seconds: float
    from_cache: bool


def _spin_key(params: GyreParameters, duration: float, cfl: float,
              integrator: Integrator) -> dict[str, Any]:
    return {**params.as_dict(), "duration": float(duration), "cfl": float(cfl),
            "integrator": str(integrator), "solver": _SOLVER_VERSION}


def spin_up(
    params: GyreParameters = GyreParameters(),
    *,
    duration: float = 2.5,
    cfl: float = 0.9,
    cache: bool = True,
    progress: bool = True,
    integrator: Integrator = "rk3",
) -> SpinUp:
    """Spin the double gyre up from rest (float64, one member), with an on-disk cache.

    The step is re-chosen every 0.002 time units (velocities grow quickly from rest).
    """
    if not (math.isfinite(duration) and duration > 0):
        raise EnsembleError(f"spin-up duration = {duration}; it must be positive")
    key = _spin_key(params, duration, cfl, integrator)
    if cache:
        hit = _cache.load_cached("double-gyre-spinup", key)
        if hit is not None:
            zeta = np.asarray(hit["zeta"].values, float)
            return SpinUp(
                zeta=zeta,
                psi=np.asarray(hit["psi"].values, float),
                time=float(duration),
                params=params,
                asymmetry=_asymmetry(zeta),
                seconds=0.0,
                from_cache=True,
            )
    t0 = _time.perf_counter()
    check = 0.002
    n_out = max(1, int(round(duration / check)))
    block = _Block(params, 1, np.dtype("float64"))
    z = np.zeros(block.size)
    bar = _cache.progress(n_out, "double-gyre spin-up", enabled=progress)
    try:
        _run_block(block, z, n_out, duration / n_out, cfl=cfl, integrator=integrator,
                   on_output=lambda k, zc: bar.update(1))
    finally:
        bar.close()
    block.solve_psi(z)
    zeta = z.reshape(block.shape)[0].copy()
    psi = block.psi.reshape(block.shape)[0].copy()
    seconds = _time.perf_counter() - t0
    if cache:
        x, y = params.grid()
        ds = xr.Dataset(
            {"zeta": (("y", "x"), zeta), "psi": (("y", "x"), psi)},
            coords={"y": y, "x": x},
            attrs={"seconds": seconds},
        )
        _cache.store_cached("double-gyre-spinup", key, ds, compress=False)
    return SpinUp(zeta=zeta, psi=psi, time=float(duration), params=params,
                  asymmetry=_asymmetry(zeta), seconds=seconds, from_cache=False)


def _asymmetry(zeta: np.ndarray) -> float:
    return float(np.max(np.abs(zeta + zeta[::-1, :])) / max(np.max(np.abs(zeta)), 1e-300))


# ------------------------------------------------------------------------------------------
# Steady state (for verification): sparse direct solve + Picard iteration
# ------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class SteadyState:
    """A steady solution of the discrete equations.

    Attributes
    ----------
    psi, zeta : ndarray, shape (ny + 2, nx + 2)
        Streamfunction and vorticity (walls included).
    iterations : int
        Picard iterations used.
    residual : float
        ``max|tendency| / max|F|`` of the time stepper's own tendency at the solution.
    params : GyreParameters
    """

    psi: np.ndarray
    zeta: np.ndarray
    iterations: int
    residual: float
    params: GyreParameters


def _sparse_operators(params: GyreParameters) -> tuple[Any, Any]:
    ny, nx = params.interior_shape
    d = params.dx

    def second(k: int) -> Any:
        return scipy.sparse.diags([1.0, -2.0, 1.0], [-1, 0, 1], shape=(k, k)) / d**2

    ix, iy = scipy.sparse.identity(nx), scipy.sparse.identity(ny)
    lap = scipy.sparse.kron(iy, second(nx)) + scipy.sparse.kron(second(ny), ix)
    d1 = scipy.sparse.diags([-1.0, 1.0], [-1, 1], shape=(nx, nx)) / (2 * d)
    dx_op = scipy.sparse.kron(iy, d1)
    return lap.tocsr(), dx_op.tocsr()


def steady_state(
    params: GyreParameters,
    *,
    tol: float = 1e-11,
    max_iter: int = 200,
    relax: float = 1.0,
) -> SteadyState:
    """The steady state of the discrete double gyre, by Picard iteration on the Jacobian.

    With ``Δ_h`` the 5-point Laplacian (Dirichlet), ``D_x`` the centred difference and ``J``
    Arakawa's Jacobian — the time stepper's operators — the steady equations
    ``0 = −J(ψ, Δ_hψ) − β D_x ψ + F − r Δ_hψ + ν Δ_h Δ_h ψ`` are solved as
    ``L ψ_{k+1} = J(ψ_k, Δ_h ψ_k) − F`` with ``L = ν Δ_h² − r Δ_h − β D_x`` factorised once
    (sparse LU). This converges when inertia is weak (the low-Reynolds, low-Rossby limit the
    Sverdrup and convergence checks use) and raises otherwise.
    """
    ny, nx = params.interior_shape
    lap, dx_op = _sparse_operators(params)
    L = (params.nu * (lap @ lap) - params.friction * lap - params.beta * dx_op).tocsc()
    lu = scipy.sparse.linalg.splu(L)
    F = params.forcing()
    f_int = F[1:-1, 1:-1].ravel()
    psi = lu.solve(-f_int)
    pad = np.zeros(params.padded_shape)
    zpad = np.zeros(params.padded_shape)
    change = math.inf
    k = 0
    for k in range(1, int(max_iter) + 1):
        pad[1:-1, 1:-1] = psi.reshape(ny, nx)
        zpad[1:-1, 1:-1] = (lap @ psi).reshape(ny, nx)
        with np.errstate(over="ignore", invalid="ignore"):  # divergence is reported below
            J = arakawa_jacobian(pad, zpad, params.dx)[1:-1, 1:-1].ravel()
            new = lu.solve(J - f_int)
            change = float(np.max(np.abs(new - psi)) / max(np.max(np.abs(new)), 1e-300))
            psi = (1 - relax) * psi + relax * new
        if not (np.all(np.isfinite(psi)) and math.isfinite(change)):
            change = math.inf
            break
        if change < tol:
            break
    if not (change < tol):
        raise EnsembleError(
            f"steady_state did not converge (relative change {change:.2g} after {k} Picard "
            f"iterations) for Ro = {params.rossby}, Re = {params.reynolds}: inertia is too "
            "strong for a steady solution here; lower Ro or Re, or integrate in time"
        )
    pad[1:-1, 1:-1] = psi.reshape(ny, nx)
    zeta = np.zeros(params.padded_shape)
    zeta[1:-1, 1:-1] = (lap @ psi).reshape(ny, nx)
    block = _Block(params, 1, np.dtype("float64"))
    f = block.tendency(zeta.reshape(-1).copy(), np.zeros(block.size))
    residual = float(np.max(np.abs(f)) / max(np.max(np.abs(F)), 1e-300))
    return SteadyState(psi=pad.copy(), zeta=zeta, iterations=k, residual=residual, params=params)


# ------------------------------------------------------------------------------------------
# The tilted steady branch: Newton continuation, linear stability (the Hopf bifurcation)
# ------------------------------------------------------------------------------------------


def _pad(a: np.ndarray, params: GyreParameters) -> np.ndarray:
    out = np.zeros(params.padded_shape)
    out[1:-1, 1:-1] = np.asarray(a, float).reshape(params.interior_shape)
    return out


def _interior(psi: np.ndarray, params: GyreParameters) -> np.ndarray:
    """Flattened interior values of an interior or padded grid field."""
    psi = np.asarray(psi, float)
    if psi.shape == params.padded_shape:
        psi = psi[1:-1, 1:-1]
    return psi.reshape(-1)


def _probe_sparse(op: Callable[[np.ndarray], np.ndarray], shape: tuple[int, int],
                  radius: int) -> Any:
    """The sparse matrix of a linear stencil operator on ``shape`` grids, by coloured probing.

    ``op`` maps an interior field ``(ny, nx)`` to one; its output at a point depends only on
    inputs within ``radius`` points in each direction. Points are coloured by
    ``(i mod w, j mod w)``, ``w = 2·radius + 1``: each window holds one point of each colour, so
    ``w²`` applications of ``op`` to the colour indicators give every entry exactly.
    """
    ny, nx = shape
    w = 2 * int(radius) + 1
    I, J = np.meshgrid(np.arange(ny), np.arange(nx), indexing="ij")
    colour = (I % w) * w + (J % w)
    out = np.stack([np.asarray(op((colour == c).astype(float)), float) for c in range(w * w)])
    rows, cols, vals = [], [], []
    p = I * nx + J
    for di in range(-radius, radius + 1):
        for dj in range(-radius, radius + 1):
            qi, qj = I + di, J + dj
            ok = (qi >= 0) & (qi < ny) & (qj >= 0) & (qj < nx)
            v = out[((qi % w) * w + (qj % w))[ok], I[ok], J[ok]]
            nz = v != 0
            rows.append(p[ok][nz])
            cols.append((qi * nx + qj)[ok][nz])
            vals.append(v[nz])
    n = ny * nx
    return scipy.sparse.csr_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n)
    )


def steady_residual(params: GyreParameters, psi: np.ndarray) -> np.ndarray:
    """The time stepper's tendency ``∂ζ/∂t`` at ``ζ = Δ_h ψ`` (interior points, flattened).

    ``R(ψ) = −J(ψ, Δ_hψ) − β D_x ψ + F − r Δ_hψ + ν Δ_h Δ_h ψ`` with the stepper's operators
    (Arakawa's Jacobian, centred ``D_x``, 5-point ``Δ_h`` with ψ = ζ = 0 on the walls); a
    steady state is a root.
    """
    lap, dx_op = _sparse_operators(params)
    psi = _interior(psi, params)
    z = lap @ psi
    J = arakawa_jacobian(_pad(psi, params), _pad(z, params), params.dx)[1:-1, 1:-1].ravel()
    F = params.forcing()[1:-1, 1:-1].ravel()
    return -J - params.beta * (dx_op @ psi) + F + params.nu * (lap @ z) - params.friction * z


def steady_jacobian(params: GyreParameters, psi: np.ndarray) -> Any:
    """The exact Jacobian ``∂R/∂ψ`` of :func:`steady_residual` at ψ, as a sparse matrix.

    Arakawa's Jacobian is bilinear, so
    ``∂R/∂ψ · δψ = −J(δψ, ζ) − J(ψ, Δ_h δψ) − β D_x δψ − r Δ_h δψ + ν Δ_h² δψ`` (ζ = Δ_h ψ);
    the two Jacobian terms are 9-point stencils, assembled by coloured probing.
    The linearised time stepper is ``Δ_h δψ_t = (∂R/∂ψ) δψ``.
    """
    lap, dx_op = _sparse_operators(params)
    psi = _interior(psi, params)
    Z = _pad(lap @ psi, params)
    Ps = _pad(psi, params)
    shape = params.interior_shape
    J1 = _probe_sparse(lambda a: arakawa_jacobian(_pad(a, params), Z, params.dx)[1:-1, 1:-1],
                       shape, 1)
    J2 = _probe_sparse(lambda b: arakawa_jacobian(Ps, _pad(b, params), params.dx)[1:-1, 1:-1],
                       shape, 1)
    A = -J1 - J2 @ lap - params.beta * dx_op + params.nu * (lap @ lap) - params.friction * lap
    return A.tocsc()


class _BandedLU:
    """LU factors of a sparse banded matrix (LAPACK ``?gbtrf`` / ``?gbtrs``, partial pivoting).

    In row-major order the 5×5 stencil of :func:`steady_jacobian` has bandwidth ``nx + 2``
    (plus the Jacobian's diagonal neighbours): the n = 64 system (8001 unknowns, half-bandwidth
    127) factorises in ~0.2 s on one BLAS thread, against ~0.7 s for SuperLU in the natural
    order and ~15 s with its fill-reducing COLAMD order. Callers run it on one BLAS thread
    (a multithreaded band LU on a busy machine took 4–17 s).
    """

    def __init__(self, A: Any) -> None:
        import scipy.linalg.lapack as lapack

        A = scipy.sparse.coo_matrix(A)
        n = A.shape[0]
        offs = A.col.astype(np.int64) - A.row.astype(np.int64)
        kl = int(max(0, -offs.min())) if offs.size else 0
        ku = int(max(0, offs.max())) if offs.size else 0
        complex_ = np.iscomplexobj(A.data)
        ab = np.zeros((2 * kl + ku + 1, n), complex if complex_ else float)
        ab[kl + ku + A.row - A.col, A.col] = A.data  # LAPACK band storage (with kl spare rows)
        prefix = "z" if complex_ else "d"
        trf = getattr(lapack, f"{prefix}gbtrf")
        self._trs = getattr(lapack, f"{prefix}gbtrs")
        self.lu, self.piv, info = trf(ab, kl, ku)
        if info != 0:
            raise EnsembleError(f"the linearised double gyre is singular (LAPACK gbtrf info={info})")
        self.kl, self.ku = kl, ku

    def solve(self, b: np.ndarray) -> np.ndarray:
        x, info = self._trs(self.lu, self.kl, self.ku, b, self.piv)
        if info != 0:  # pragma: no cover - gbtrs only fails on bad arguments
            raise EnsembleError(f"banded solve failed (LAPACK gbtrs info={info})")
        return x


def _lu(A: Any) -> _BandedLU:
    return _BandedLU(A)


@single_threaded_blas
def newton_steady_state(
    params: GyreParameters,
    psi0: np.ndarray,
    *,
    tol: float = 1e-10,
    max_iter: int = 25,
) -> SteadyState:
    """A steady state of the discrete double gyre by Newton's method from ``psi0``.

    Each iteration solves ``(∂R/∂ψ) δ = −R(ψ)`` (:func:`steady_jacobian`, sparse LU) and sets
    ψ ← ψ + δ, until ``max|R| / max|F| < tol``. Newton converges quadratically from a guess
    close to a root — on any branch, stable or not — which is what continuation needs.

    Parameters
    ----------
    params : GyreParameters
    psi0 : ndarray
        Interior ``(ny, nx)`` or padded streamfunction guess.
    tol, max_iter : keyword-only
        Convergence threshold on the relative residual; iteration limit.

    Raises
    ------
    EnsembleError
        When Newton does not converge (the guess is too far from a steady state).
    """
    psi = _interior(psi0, params).copy()
    fmax = max(float(np.max(np.abs(params.forcing()))), 1e-300)
    res = math.inf
    for k in range(int(max_iter) + 1):
        R = steady_residual(params, psi)
        res = float(np.max(np.abs(R))) / fmax
        if not math.isfinite(res):
            break
        if res < tol:
            lap, _ = _sparse_operators(params)
            return SteadyState(psi=_pad(psi, params), zeta=_pad(lap @ psi, params),
                               iterations=k, residual=res, params=params)
        if k == max_iter:
            break
        psi -= _lu(steady_jacobian(params, psi)).solve(R)
    raise EnsembleError(
        f"Newton's method found no steady state of the double gyre (Ro = {params.rossby}, Re = "
        f"{params.reynolds}): relative residual {res:.3g} after {max_iter} iterations; start "
        "closer to the branch (smaller continuation steps)"
    )


@dataclass(frozen=True, eq=False)
class LinearStability:
    """The least-damped eigenmodes of the double gyre linearised about a steady state.

    Attributes
    ----------
    eigenvalues : ndarray (k,) complex
        Eigenvalues λ of the linearised tendency (per unit time ``L/U``), in decreasing real
        part; one of each complex-conjugate pair (Im λ ≥ 0).
    modes : ndarray (k, ny + 2, nx + 2) complex
        Their vorticity eigenvectors (walls included, unit RMS).
    params : GyreParameters
    """

    eigenvalues: np.ndarray
    modes: np.ndarray
    params: GyreParameters

    @property
    def growth_rate(self) -> float:
        """Re λ of the leading mode (> 0: unstable)."""
        return float(self.eigenvalues[0].real)

    @property
    def frequency(self) -> float:
        """|Im λ| of the leading mode (angular, per unit time)."""
        return float(abs(self.eigenvalues[0].imag))

    @property
    def period(self) -> float:
        """2π / |Im λ| of the leading mode (``inf`` for a real mode)."""
        return 2 * math.pi / self.frequency if self.frequency > 0 else math.inf

    def period_outputs(self, dt_out: float) -> float:
        """The leading mode's period in output steps of ``dt_out``."""
        return self.period / float(dt_out)


@single_threaded_blas
def linear_stability(
    params: GyreParameters,
    state: SteadyState,
    *,
    k: int = 6,
    shift: complex = 0.5 + 14.0j,
) -> LinearStability:
    """Eigenvalues of the linearised double gyre nearest ``shift``, by shift-invert Arnoldi.

    With ``A = ∂R/∂ψ`` (:func:`steady_jacobian`) and ``B = Δ_h``, small perturbations obey
    ``B δψ_t = A δψ``, so the modes ``δψ e^{λt}`` solve the generalised problem ``A v = λ B v``.
    ARPACK (``scipy.sparse.linalg.eigs``) runs on ``(A − σB)⁻¹ B`` (one sparse LU), whose
    largest eigenvalues ``μ = 1/(λ − σ)`` are the λ nearest σ. The default σ sits near the
    oscillatory (Hopf) mode of the tilted branch, period ≈ 0.44 (ω ≈ 14).

    Parameters
    ----------
    params : GyreParameters
    state : SteadyState
        The steady state (e.g. from :func:`tilted_steady_state`).
    k : int, keyword-only
        Eigenvalues computed (conjugates are merged, so fewer may be returned).
    shift : complex, keyword-only
        σ.

    References
    ----------
    R. B. Lehoucq, D. C. Sorensen and C. Yang, *ARPACK Users' Guide*, SIAM, 1998, §3.2
    (shift-invert spectral transformation).
    """
    A = steady_jacobian(params, state.psi)
    lap, _ = _sparse_operators(params)
    sigma = complex(shift)
    lu = _lu((A - sigma * lap).astype(complex))
    n = A.shape[0]
    op = scipy.sparse.linalg.LinearOperator(
        (n, n), matvec=lambda v: lu.solve(lap @ np.asarray(v, complex)), dtype=complex
    )
    mu, V = scipy.sparse.linalg.eigs(op, k=int(k), which="LM", ncv=max(2 * int(k) + 1, 30),
                                     v0=np.ones(n, complex) / math.sqrt(n))
    lam = sigma + 1.0 / mu
    Z = lap @ V  # vorticity of each mode
    keep: list[int] = []
    for i in np.argsort(-lam.real):
        if any(abs(lam[i] - np.conj(lam[j])) < 1e-6 * max(1.0, abs(lam[i])) for j in keep):
            continue
        keep.append(int(i))
    modes = []
    vals = []
    for i in keep:
        v = Z[:, i]
        if lam[i].imag < 0:
            lam[i], v = np.conj(lam[i]), np.conj(v)
        v = v / np.sqrt(np.mean(np.abs(v) ** 2))
        m = np.zeros(params.padded_shape, complex)
        m[1:-1, 1:-1] = v.reshape(params.interior_shape)
        modes.append(m)
        vals.append(lam[i])
    return LinearStability(eigenvalues=np.asarray(vals), modes=np.stack(modes), params=params)


def _with_inertial_width(params: GyreParameters, delta_i: float) -> GyreParameters:
    """Parameters with inertial width ``δ_I`` and the same Munk width (Ro = δ_I², Re = Ro/δ_M³)."""
    ro = float(delta_i) ** 2
    return GyreParameters(n=params.n, rossby=ro, reynolds=ro / params.munk_width**3,
                          friction=params.friction, wind=params.wind)


#: Inertial width at which the continuation starts from a relaxed (time-integrated) tilted
#: state: past the pitchfork (δ_I ≈ 0.033) and below the Hopf point (δ_I ≈ 0.0386), where the
#: tilted branch is stable and time stepping converges to it.
TILT_START_INERTIAL_WIDTH: Final[float] = 0.037
#: Largest continuation step in δ_I.
TILT_STEP: Final[float] = 0.0005


def _tilt_key(params: GyreParameters, start: float, step: float, relax: float, push: float,
              branch: int) -> dict[str, Any]:
    return {**params.as_dict(), "start_inertial_width": float(start), "step": float(step),
            "relax_time": float(relax), "push_amplitude": float(push), "branch": int(branch),
            "solver": _SOLVER_VERSION}


def tilted_steady_state(
    params: GyreParameters,
    *,
    start_inertial_width: float = TILT_START_INERTIAL_WIDTH,
    step: float = TILT_STEP,
    relax_time: float = 1.0,
    push_amplitude: float = 0.05,
    branch: Literal[1, -1] = 1,
    cache: bool = True,
    progress: bool = False,
) -> SteadyState:
    """The steady state on the tilted (symmetry-broken) branch, by relaxation and continuation.

    1. At ``δ_I = start_inertial_width`` (same Munk width and grid as ``params``) the
       symmetric steady state is found by Newton from the linear (Munk) solution; it is unstable
       there (a real, jet-shifting mode). Pushed by the mirror-symmetric vorticity anomaly
       ``branch · push_amplitude · max|ζ| · sin(πx) sin(πy/2)`` and integrated for
       ``relax_time`` (the time stepper, float64), the flow approaches the stable tilted branch
       and Newton converges to it.
    2. Natural-parameter continuation in ``δ_I`` (``Ro = δ_I²``, ``Re = Ro/δ_M³``) in steps
       of at most ``step`` to the target ``params``, Newton at each (the previous solution is
       the guess). Past the Hopf point the branch is unstable and only Newton can follow it.

    ``branch = −1`` gives the mirror image ``ζ(x, y) ↦ −ζ(x, 2 − y)``. The result is cached
    (``double-gyre-tilted``, keyed by every parameter here).

    Raises
    ------
    EnsembleError
        When a Newton solve fails (step too large for the branch's curvature).
    """
    if branch not in (1, -1):
        raise EnsembleError(f"branch = {branch!r}; use 1 or -1")
    if not (0 < step and math.isfinite(step) and relax_time > 0):
        raise EnsembleError(f"step = {step} and relax_time = {relax_time} must be positive")
    key = _tilt_key(params, start_inertial_width, step, relax_time, push_amplitude, branch)
    if cache:
        hit = _cache.load_cached("double-gyre-tilted", key)
        if hit is not None:
            psi = np.asarray(hit["psi"].values, float)
            return SteadyState(psi=psi, zeta=np.asarray(hit["zeta"].values, float),
                               iterations=int(hit.attrs.get("iterations", 0)),
                               residual=float(hit.attrs.get("residual", 0.0)), params=params)
    t0 = _time.perf_counter()
    p0 = _with_inertial_width(params, start_inertial_width)
    lap, dx_op = _sparse_operators(p0)
    linear = _lu(p0.nu * (lap @ lap) - p0.friction * lap - p0.beta * dx_op).solve(
        -p0.forcing()[1:-1, 1:-1].ravel())
    sym = newton_steady_state(p0, linear)
    x, y = p0.grid()
    push = np.sin(np.pi * y / 2.0)[:, None] * np.sin(np.pi * x)[None, :]
    z0 = sym.zeta + branch * push_amplitude * float(np.max(np.abs(sym.zeta))) * push
    dt_relax = 0.05
    n_out = max(1, int(math.ceil(relax_time / dt_relax)))
    # the relaxation only gives Newton its first guess (Newton then finds the root to 1e-10
    # whatever the stepper); AB3 keeps the cached tilted states of earlier versions valid
    z = integrate(p0, z0, steps=n_out + 1, dt_out=relax_time / n_out, keep="last",
                  integrator="ab3")
    ny, nx = p0.interior_shape
    psi = PoissonSolver(nx, ny, p0.dx).solve(z[1:-1, 1:-1])
    state = newton_steady_state(p0, psi)
    d_from, d_to = float(start_inertial_width), params.inertial_width
    n_steps = max(1, int(math.ceil(abs(d_to - d_from) / float(step) - 1e-9)))
    iterations = state.iterations
    previous: np.ndarray | None = None
    for d in np.linspace(d_from, d_to, n_steps + 1)[1:]:
        p = params if d == d_to else _with_inertial_width(params, float(d))
        # secant predictor along the branch (equal steps): ψ_{k+1} ≈ 2 ψ_k − ψ_{k−1}
        guess = state.psi if previous is None else 2.0 * state.psi - previous
        previous = state.psi
        state = newton_steady_state(p, guess)
        iterations += state.iterations
    state = SteadyState(psi=state.psi, zeta=state.zeta, iterations=iterations,
                        residual=state.residual, params=params)
    if cache:
        xg, yg = params.grid()
        ds = xr.Dataset(
            {"zeta": (("y", "x"), state.zeta), "psi": (("y", "x"), state.psi)},
            coords={"y": yg, "x": xg},
            attrs={"seconds": _time.perf_counter() - t0, "iterations": iterations,
                   "residual": state.residual},
        )
        _cache.store_cached("double-gyre-tilted", key, ds, compress=False)
    return state


# ------------------------------------------------------------------------------------------
# The ensemble
# ------------------------------------------------------------------------------------------


def wind_shapes(params: GyreParameters, k: int) -> np.ndarray:
    """Wind-curl anomaly shapes ``S_j = −sin(jπy/2)``, ``j = 1..k``, on the padded grid.

    ``S_2`` is the mean wind's own shape (an amplitude anomaly); the odd ``j`` are mirror-
    symmetric in ``y ↦ 2 − y`` — unlike the mean curl — so they move the zero-curl line off
    ``y = 1`` and force the antisymmetric (jet-shifting) modes; ``S_3``, ``S_4`` change the
    gyres' shape. Zero on the walls.
    """
    x, y = params.grid()
    j = np.arange(1, int(k) + 1)
    S = np.zeros((int(k),) + params.padded_shape)
    S[:, 1:-1, 1:-1] = -np.sin(np.pi * j[:, None] * y[None, 1:-1] / 2.0)[:, :, None]
    return S


def red_wind_coefficients(
    rngs: Sequence[np.random.Generator],
    n_intervals: int,
    *,
    spread: float,
    memory: float,
    dt_out: float,
    shapes: int,
    burn_in: int = 0,
) -> np.ndarray:
    """Per-member red-noise (Ornstein–Uhlenbeck) wind-anomaly coefficients.

    For member ``m`` and shape ``j`` the coefficient over output interval ``k`` is
    ``a_mjk = spread · η_mjk`` with ``η_{k+1} = ρ η_k + √(1 − ρ²) ξ_k``, ``ρ = e^{−Δt/τ}``
    (``τ = memory``), ``ξ ~ N(0, 1)`` from ``rngs[m]`` and ``η_0 ~ N(0, 1)`` (stationary
    from the start), so that ``a`` has standard deviation ``spread`` and autocorrelation
    ``e^{−|lag|/τ}``. Returns shape ``(M, burn_in + n_intervals, shapes)``.
    """
    n = int(burn_in) + int(n_intervals)
    rho = math.exp(-float(dt_out) / float(memory)) if memory > 0 else 0.0
    c = math.sqrt(max(1.0 - rho * rho, 0.0))
    out = np.empty((len(rngs), n, int(shapes)))
    for m, g in enumerate(rngs):
        xi = g.standard_normal((n + 1, int(shapes)))
        eta = xi[0]
        for k in range(n):
            eta = rho * eta + c * xi[k + 1]
            out[m, k] = eta
    return float(spread) * out


def smooth_perturbations(
    params: GyreParameters,
    rngs: Sequence[np.random.Generator],
    *,
    modes: tuple[int, int] = (6, 12),
) -> np.ndarray:
    """Smooth random fields ``δζ_m`` (padded grid, zero on the walls), unit RMS each.

    ``δζ = Σ_{k≤Kx, l≤Ky} c_kl sin(kπx) sin(lπy/2)`` with ``c_kl ~ N(0, 1)/(k² + l²/4)``
    drawn from member ``m``'s own generator ``rngs[m]``, so that large scales dominate; each
    member is normalised to unit RMS over the interior.
    """
    kx_n, ky_n = (int(v) for v in modes)
    x, y = params.grid()
    sx = np.sin(np.pi * np.arange(1, kx_n + 1)[:, None] * x[None, :])  # (Kx, nx+2)
    sy = np.sin(np.pi * np.arange(1, ky_n + 1)[:, None] * y[None, :] / 2.0)  # (Ky, ny+2)
    k2 = np.arange(1, kx_n + 1)[None, :] ** 2 + (np.arange(1, ky_n + 1)[:, None] ** 2) / 4.0
    c = np.stack([g.standard_normal((ky_n, kx_n)) for g in rngs]) / k2[None]
    field = np.einsum("mlk,ly,kx->myx", c, sy, sx)
    field[:, 0, :] = field[:, -1, :] = field[:, :, 0] = field[:, :, -1] = 0.0
    rms = np.sqrt(np.mean(field[:, 1:-1, 1:-1] ** 2, axis=(1, 2)))
    return field / rms[:, None, None]


def _ensemble_key(**kw: Any) -> dict[str, Any]:
    return {**kw, "solver": _SOLVER_VERSION}


def double_gyre(
    members: int = 25,
    steps: int = 176,
    seed: int | np.random.Generator = 0,
    *,
    regime: Regime = "hopf",
    n: int = 64,
    rossby: float | None = None,
    reynolds: float | None = None,
    friction: float = 0.0,
    spinup: float = 2.5,
    dt_out: float = 0.02,
    perturbation: float | None = None,
    wind_spread: float = 0.0,
    wind_noise: float | None = None,
    wind_memory: float = 0.15,
    wind_modes: int = 3,
    burn_in: int | None = None,
    length_scale_km: float | None = 1000.0,
    dtype: FloatName = "float32",
    block: int = 5,
    workers: int | None = None,
    cfl: float = 0.9,
    integrator: Integrator = "rk3",
    cache: bool | Literal["spin-up"] = True,
    progress: bool = True,
) -> xr.Dataset:
    """An ensemble of the wind-driven double gyre at the onset of instability (§5.2).

    Parameters
    ----------
    members : int
        Ensemble size M.
    steps : int
        Output steps T (the first is the perturbed initial state), ``dt_out`` apart.
    seed : int or numpy.random.Generator
        Source of the initial perturbations and wind perturbations; member ``i`` draws from
        the ``i``-th spawned child generator, so the first members do not depend on
        ``members``.
    regime : {"hopf", "stochastic-wind"}, keyword-only
        The regime (module docstring): ``"hopf"`` starts members near the tilted steady state
        just past its Hopf bifurcation; ``"stochastic-wind"`` from the spun-up symmetric state,
        driven by red wind noise. It sets the defaults of ``rossby``, ``reynolds``,
        ``perturbation``, ``wind_noise``, ``burn_in`` and the region (:data:`REGIMES`).
    n, rossby, reynolds, friction : keyword-only
        Grid and nondimensional parameters (see :class:`GyreParameters` and the module
        docstring); ``None`` takes the regime's value.
    spinup : float, keyword-only
        Spin-up time from rest (float64, one member, cached; ``"stochastic-wind"`` only).
    dt_out : float, keyword-only
        Output interval in units of ``L/U``.
    perturbation : float, keyword-only
        RMS of each member's smooth initial vorticity perturbation, relative to the RMS of
        the initial state's vorticity (the regime's default if ``None``).
    wind_spread : float, keyword-only
        Relative standard deviation of a per-member wind amplitude ``1 + wind_spread·η``.
    dtype : {"float32", "float64"}, keyword-only
        Precision of the ensemble integration (and of ``phi``).
    block : int, keyword-only
        Members integrated together (vectorised).
    workers : int, keyword-only
        Threads integrating blocks concurrently (NumPy and the FFTs release the GIL); default
        one per CPU, at most one per block. The results do not depend on it.
    cfl : float, keyword-only
        Safety factor on the time stepper's stability limit (:func:`stable_dt`).
    integrator : {"rk3", "ab3"}, keyword-only
        Time-stepping scheme (:data:`Integrator`); part of the cache key.
    cache : bool or "spin-up", keyword-only
        Read and write the initial state (spin-up or tilted steady state) and the ensemble in
        the user cache folder (``$PURSUIT_REPLAY_CACHE`` or ``~/.cache/pursuit_replay``); the
        ensemble only for an integer seed. ``"spin-up"`` caches the initial state only.
    progress : bool, keyword-only
        Show a progress bar on stderr.
    length_scale_km : float or None, keyword-only
        The basin width L in km used to express positions (``x``, ``y``, ``region``) in km;
        ``None`` keeps the nondimensional basin [0,1]×[0,2]. The flow is computed
        nondimensionally either way; only the coordinates change (and with them the gradient
        G in ζ per km). The paper's vehicle noise Rq = Qq = 0.01 is a length² (§6.2.2): 0.01 km²
        (100 m navigation error) is physical for a basin of 1000 km, while 0.01 basin² would be
        a navigation error of a tenth of the basin. Default 1000 km (a mid-latitude basin).

    Returns
    -------
    xarray.Dataset
        The ensemble in the one form: ``phi`` = relative vorticity ζ at the interior grid
        points (``x ∈ [d, 1 − d]``, ``y ∈ [d, 2 − d]``), the regime's level Φ and
        ``region`` (attributes), the model parameters in the attributes.
    """
    if regime not in REGIMES:
        raise EnsembleError(f"regime = {regime!r}; use one of {', '.join(REGIMES)}")
    if integrator not in INTEGRATORS:
        raise EnsembleError(f"integrator = {integrator!r}; use one of {', '.join(INTEGRATORS)}")
    dflt = REGIMES[regime]
    rossby = float(dflt["rossby"] if rossby is None else rossby)
    reynolds = float(dflt["reynolds"] if reynolds is None else reynolds)
    perturbation = float(dflt["perturbation"] if perturbation is None else perturbation)
    wind_noise = float(dflt["wind_noise"] if wind_noise is None else wind_noise)
    burn_in = int(dflt["burn_in"] if burn_in is None else burn_in)
    members, steps, block = int(members), int(steps), int(block)
    n_blocks = -(-members // max(block, 1))
    workers = min(os.cpu_count() or 1, n_blocks) if workers is None else int(workers)
    if members < 1 or steps < 1:
        raise EnsembleError(f"double gyre needs members >= 1 and steps >= 1 (got {members}, {steps})")
    if block < 1 or workers < 1:
        raise EnsembleError(f"block = {block} and workers = {workers} must be >= 1")
    if not (math.isfinite(dt_out) and dt_out > 0):
        raise EnsembleError(f"dt_out = {dt_out}; it must be positive")
    if not (math.isfinite(perturbation) and perturbation >= 0):
        raise EnsembleError(f"perturbation = {perturbation}; it must be >= 0")
    if not (math.isfinite(wind_spread) and wind_spread >= 0):
        raise EnsembleError(f"wind_spread = {wind_spread}; it must be >= 0")
    if not (math.isfinite(wind_noise) and wind_noise >= 0):
        raise EnsembleError(f"wind_noise = {wind_noise}; it must be >= 0")
    if not (math.isfinite(wind_memory) and wind_memory > 0):
        raise EnsembleError(f"wind_memory = {wind_memory}; it must be positive")
    if int(wind_modes) < 1 or int(burn_in) < 0:
        raise EnsembleError(f"wind_modes = {wind_modes} must be >= 1 and burn_in = {burn_in} >= 0")
    burn_in, wind_modes = int(burn_in), int(wind_modes)
    if dtype not in ("float32", "float64"):
        raise EnsembleError(f"dtype = {dtype!r}; use 'float32' or 'float64'")
    params = GyreParameters(n=n, rossby=rossby, reynolds=reynolds, friction=friction)
    if cache not in (True, False, "spin-up"):
        raise EnsembleError(f"cache = {cache!r}; use True, False or 'spin-up'")
    use_cache = cache is True and not isinstance(seed, np.random.Generator)
    key = _ensemble_key(
        **params.as_dict(), regime=regime, members=members,
        steps=steps,
        seed=None if isinstance(seed, np.random.Generator) else int(seed),
        spinup=float(spinup), dt_out=float(dt_out), perturbation=float(perturbation),
        wind_spread=float(wind_spread), wind_noise=float(wind_noise),
        wind_memory=float(wind_memory), wind_modes=wind_modes, burn_in=burn_in,
        dtype=dtype, cfl=float(cfl), integrator=str(integrator),
    )
    if use_cache:
        hit = _cache.load_cached("double-gyre", key)
        if hit is not None:
            hit.attrs["from_cache"] = 1
            # the level and region are suggestions for the projector, not part of the numbers
            # (nor of the cache key): always the regime's current ones
            hit.attrs["level"] = float(dflt["level"])
            hit.attrs["region"] = json.dumps([float(v) for v in dflt["region"]])
            return _in_km(hit, length_scale_km)
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    tilt: SteadyState | None = None
    spin: SpinUp | None = None
    if regime == "hopf":
        tilt = tilted_steady_state(params, cache=bool(cache), progress=progress)
        base = tilt.zeta
    else:
        spin = spin_up(params, duration=spinup, cfl=cfl, cache=bool(cache), progress=progress,
                       integrator=integrator)
        base = spin.zeta
    t_start = _time.perf_counter()
    rms = float(np.sqrt(np.mean(base[1:-1, 1:-1] ** 2)))
    children = rng.spawn(members)  # member i's draws do not depend on the ensemble size
    dz = smooth_perturbations(params, children) * (perturbation * rms)
    wind_scale = 1.0 + wind_spread * np.array([g.standard_normal() for g in children])
    n_int = burn_in + max(steps - 1, 0)
    wind = (
        red_wind_coefficients(children, n_int, spread=wind_noise, memory=wind_memory,
                              dt_out=dt_out, shapes=wind_modes)
        if wind_noise > 0 and n_int > 0 else None
    )
    ny, nx = params.interior_shape
    phi = np.empty((members, steps, ny, nx), np.dtype(dtype))
    bar = _cache.progress(members * max(steps - 1, 0), "double-gyre ensemble", enabled=progress,
                          unit="member-step")
    stats: dict[str, list[Any]] = {"poisson": [], "substeps": []}

    def run(b0: int) -> None:
        b1 = min(members, b0 + block)
        blk = _Block(params, b1 - b0, np.dtype(dtype), wind_scale[b0:b1])
        z = np.ascontiguousarray(base[None] + dz[b0:b1], blk.dtype).reshape(-1)
        if burn_in == 0:
            phi[b0:b1, 0] = z.reshape(blk.shape)[:, 1:-1, 1:-1]

        def record(k: int, zc: np.ndarray) -> None:
            if k >= burn_in:
                phi[b0:b1, k - burn_in] = zc.reshape(blk.shape)[:, 1:-1, 1:-1]
                bar.update(b1 - b0)

        info = _run_block(blk, z, n_int, dt_out, cfl=cfl, on_output=record, first_member=b0,
                          integrator=integrator,
                          wind=None if wind is None else wind[b0:b1])
        stats["poisson"].append(blk.n_poisson)
        stats["substeps"].append(info["substeps"])

    try:
        starts = list(range(0, members, block))
        if workers == 1:
            for b0 in starts:
                run(b0)
        else:
            with ThreadPoolExecutor(max_workers=workers) as ex:
                list(ex.map(run, starts))
    finally:
        bar.close()
    seconds = _time.perf_counter() - t_start
    subs = np.concatenate([np.asarray(s, float) for s in stats["substeps"]]) if steps > 1 else np.zeros(1)
    x, y = params.grid(walls=False)
    ds = make_ensemble(
        phi,
        x=x,
        y=y,
        dt=dt_out,
        source="double-gyre",
        level=float(dflt["level"]),
        scalar_name="relative vorticity",
        scalar_units="U/L",
        length_units="L",
        time_units="L/U",
        synthetic=False,
        region=tuple(dflt["region"]),
        attrs={
            "description": "wind-driven double gyre, barotropic vorticity on a beta-plane, "
            "free-slip closed basin [0,1]x[0,2] (Reed & Hover 2014, section 5.2)",
            "equations": "zeta_t + J(psi,zeta) + beta psi_x = F - r zeta + nu lap(zeta), "
            "zeta = lap(psi), beta = 1/Ro, nu = 1/Re, F = -(wind/Ro) sin(pi y)",
            "grid_n": int(params.n),
            "rossby": float(params.rossby),
            "reynolds": float(params.reynolds),
            "friction": float(params.friction),
            "munk_width": params.munk_width,
            "inertial_width": params.inertial_width,
            "regime": regime,
            "initial_state": "tilted steady state (Newton continuation)" if tilt is not None
            else f"spin-up from rest to t = {float(spinup):g}",
            "initial_asymmetry": _asymmetry(base),
            "initial_state_residual": float(tilt.residual) if tilt is not None else float("nan"),
            "perturbation": float(perturbation),
            "wind_spread": float(wind_spread),
            "wind_noise": float(wind_noise),
            "wind_memory": float(wind_memory),
            "wind_modes": wind_modes,
            "burn_in_outputs": burn_in,
            "seed": -1 if isinstance(seed, np.random.Generator) else int(seed),
            "precision": dtype,
            "cfl": float(cfl),
            "integrator": str(integrator),
            "mean_substeps_per_output": float(subs.mean()),
            "compute_seconds": float(seconds),
            "spinup_seconds": float(spin.seconds) if spin is not None else 0.0,
            "poisson_solves": int(sum(stats["poisson"])),
            "from_cache": 0,
        },
    )
    ds.time.attrs["long_name"] = "time since the end of the spin-up"
    if use_cache:
        _cache.store_cached("double-gyre", key, ds)
    return _in_km(ds, length_scale_km)


def _in_km(ds: xr.Dataset, length_scale_km: float | None) -> xr.Dataset:
    """Express a nondimensional double-gyre ensemble's positions in km (see ``double_gyre``)."""
    if length_scale_km is None:
        return ds
    scale = float(length_scale_km)
    if not (math.isfinite(scale) and scale > 0):
        raise EnsembleError(f"length_scale_km = {length_scale_km}; it must be positive")
    import json as _json

    out = ds.assign_coords(
        x=ds.x * scale, y=ds.y * scale
    )
    out.x.attrs.update(ds.x.attrs, units="km")
    out.y.attrs.update(ds.y.attrs, units="km")
    region = _json.loads(ds.attrs["region"]) if "region" in ds.attrs else None
    out.attrs.update(
        length_units="km",
        length_scale_km=scale,
        scalar_units="U/L (nondimensional)",
    )
    if region is not None:
        out.attrs["region"] = _json.dumps([float(v) * scale for v in region])
    return out
