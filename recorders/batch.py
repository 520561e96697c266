"""Batched closed-loop missions: many missions advance together (§4.3–4.4, §6.1).

A sweep of the paper's study (§6.2) flies many missions of one *design* — the same controller,
channel model and noise level — on different held-out instances with different random streams.
They share every matrix of eqs. (4)–(6) and of the controller, and differ only in their state.
:func:`run_batch` advances ``B`` such missions together: the states are ``(B, n)`` arrays and each
step is one set of NumPy calls for the whole batch, instead of one set per mission. A batch may
also hold several designs that drive the same vehicles (a sweep chunk: one controller at
consecutive noise levels): each run of one design's missions has its own batched filter, and
they share the mission loop, the measurements and the recorder; a mission's numbers are those
it has in a batch of its design alone.

What each mission computes is what :func:`recorders.mission.run_mission` computes:

* the random streams are the same Generators from the same seeds
  (``SeedSequence(seed).spawn(4)``: ν^φ, ν^q, w_q and the channel, drawn whole per mission), so
  the losses, noises and the instance are the mission's own whatever else is in the batch;
* vehicles, sensors and channel follow the same element-wise arithmetic;
* the filter (:class:`recorders.estimators.NetworkedKalmanFilter`, the Joseph-form time-varying
  Kalman filter with correlated noise, per-vehicle dropouts and the Garone prior) is the same
  update, per-vehicle losses as masks (a lost row is a zero row of ``H``, a unit diagonal of
  ``R``, a zero innovation), not branches.

Two arithmetics. By default (``exact=False``) the batch groups the filter's sums for speed:
every product with a matrix the batch shares (``H``, ``A_C``, ``R``, ``S``, the feedback and
input matrices) is one matrix product over the stacked missions' rows (``[H x̂⁻, A_C x̂⁻]`` one
product, ``[P Hᵀ, P C_yᵀ]`` another), the innovation covariances of the missions with their
own covariance are inverted together (``numpy.linalg.inv`` on the ``(k, m, m)`` stack, after a
stacked Cholesky factorisation as the positive-definiteness check), their Joseph form is
symmetrised once (``(K R − 2S) Kᵀ`` carries ``− S Kᵀ − K Sᵀ``; the result is exactly
symmetric, so the time update does not symmetrise it again), and lossless missions apply one
shared gain (below). With integrator vehicles
(``B = [0; I]``) the Garone terms ``B (·) Bᵀ`` of the uncertain-control prior are added to the
positions' diagonal block only — the dense product's other entries are sums of exact zeros, so
the numbers are the same. The numbers equal :func:`~recorders.mission.run_mission`'s to
round-off (relative ≲ T·n·κ(Σ)·ε; tests/test_batch.py checks every controller and channel
against that bound) and, because a stacked product computes each mission's rows with the same
kernel in the same order (row counts padded to a multiple of 8, see :func:`_rows`) and a
mission's arithmetic depends only on its own history (shared or own covariance), they do not
depend on the batch size or on the other missions of the batch. ``exact=True`` evaluates the
single filter's operations in its order instead — each product a stacked ``matmul`` whose
per-mission product is the single mission's BLAS call, the innovation solve one LAPACK
``dposv`` per mission — and gives
:func:`~recorders.mission.run_mission`'s numbers (and :class:`~recorders.recorder.MissionRecorder`'s
log bytes) bit for bit, at about half the speed.

One shortcut keeps lossless missions cheap: while a mission has lost no measurement and its
filter assumes the sent command is applied (NC, PC, and any step of a lossy channel before the
first loss), its covariance recursion does not depend on its data, so it is the same matrix
``P(t)`` for every such mission of the batch. That recursion is computed once per step, by the
single mission's own operations. By default the shared gain ``(M; Y) Σ⁻¹`` (one solve per step
for the batch) is applied to every mission's innovation; with ``exact=True`` each mission makes
the single filter's own solve ``Σ⁻¹ [ε, (M; Y)ᵀ]`` and its own ``x̂⁰ = A_C x̂⁻ + M (Σ⁻¹ ε)``.
A mission leaves the shared covariance at its first loss, by its own history only.

Batch size and memory. A batch holds, per mission, its pre-drawn streams and outputs (about
``14 · T · N`` floats: 160 kB for the chained mass) and, for missions off the shared covariance,
``P`` and a few ``n × n`` temporaries. :func:`batch_size_for` picks the batch size that keeps
this under a memory budget (default :data:`DEFAULT_MEMORY_BYTES`); ``batch_size`` sets it.
A batch's results are read-only views of one mission-major copy of each output (a result kept
alone keeps its batch's copy alive).

References
----------
.. [1] Reed, B. and Hover, F. (2014). Oceanographic pursuit: Networked control of multiple
   vehicles tracking dynamic ocean features. Methods in Oceanography 10, 21–43, §4.3–4.4, §6.1.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.linalg import lapack

from pursuit_replay.errors import DesignError, PursuitError

from .channels import make_channel
from .controllers import ControllerDesign, runtime_gradient
from .estimators import joseph_prior
from .mission import MissionResult, MissionSpec, Scenario, mission_config
from .scenarios import BilinearField, ChainedMassField
from .threads import single_threaded_blas

__all__ = [
    "DEFAULT_BATCH_SIZE",
    "DEFAULT_MEMORY_BYTES",
    "BatchMission",
    "BatchOutcome",
    "batch_size_for",
    "mission_bytes",
    "run_batch",
    "record_batch",
]

#: Missions per batch when neither ``batch_size`` nor a memory budget says otherwise: a sweep's
#: chunk (≤ 100 missions) is one batch. The fixed cost of a batch step (about 0.6 ms for the
#: chained mass) is then shared by all of them: a chunk of 100 recorded missions costs about
#: 7 % less as one batch than cut into 64 + 36.
DEFAULT_BATCH_SIZE = 100
#: Memory budget of one batch (bytes) for :func:`batch_size_for`.
DEFAULT_MEMORY_BYTES = 256 * 1024 * 1024

_dposv = lapack.dposv


@dataclass(frozen=True)
class BatchMission:
    """One mission of :func:`record_batch`: its held-out scenario, its
    :class:`~recorders.mission.MissionSpec` (seed, channel, noise, fleet), its log path and
    (optionally) its configuration record (default: :func:`~recorders.mission.mission_config`).
    """

    scenario: Scenario
    spec: MissionSpec
    path: str | os.PathLike[str]
    config: dict[str, Any] | None = None


@dataclass(frozen=True)
class BatchOutcome:
    """What happened to one mission of :func:`record_batch`.

    ``status`` is ``complete`` or ``failed`` (then ``error`` says why and the log, if any, is
    closed with status failed).
    """

    path: Path
    status: str
    error: str | None = None
    result: MissionResult | None = None


def mission_bytes(n_steps: int, n_sites: int, n_states: int, *, own_covariance: bool) -> int:
    """Bytes one mission holds in a batch (streams, outputs, and its covariance work space)."""
    per_step = 16 * n_sites * 8 + n_sites * 2  # 16 float rows and 2 bool rows per step
    cov = 10 * n_states * n_states * 8 if own_covariance else 0
    return int(n_steps * per_step + cov + 4 * n_states * n_states * 8)


def batch_size_for(
    n_missions: int,
    *,
    n_steps: int,
    n_sites: int,
    n_states: int,
    memory_bytes: int = DEFAULT_MEMORY_BYTES,
    batch_size: int | None = None,
) -> int:
    """The batch size: ``batch_size`` if given, else the largest one within ``memory_bytes``
    (at most :data:`DEFAULT_BATCH_SIZE` and ``n_missions``)."""
    if batch_size is not None:
        if isinstance(batch_size, bool) or int(batch_size) < 1:
            raise PursuitError(f"batch_size must be a positive integer, got {batch_size!r}")
        return max(1, min(int(batch_size), max(1, n_missions)))
    per = mission_bytes(n_steps, n_sites, n_states, own_covariance=True)
    fit = max(1, int(memory_bytes) // max(1, per))
    return max(1, min(DEFAULT_BATCH_SIZE, fit, max(1, n_missions)))


# ---------------------------------------------------------------------------------------------
# measurements, batched


class _Measure:
    """φ_o(t, q) of every mission of a batch at once (``positions`` (B, N, 2) -> (B, N)).

    The chained-mass ramp and the bilinear field are evaluated with the element-wise arithmetic
    of :class:`~recorders.scenarios.ChainedMassField` / :class:`~recorders.scenarios.BilinearField`
    for the whole batch; any other measurement function is called mission by mission.
    """

    def __init__(self, measures: Sequence[Callable[[int, np.ndarray], np.ndarray]]) -> None:
        self.measures = list(measures)
        self.kind = "generic"
        if all(type(m) is ChainedMassField for m in measures):
            self.kind = "ramp"
            m0 = measures[0]
            self.level = np.array([m.level for m in measures])[:, None]
            self.shared = all(
                m.G is m0.G and m.p_bar is m0.p_bar and m.g_n is m0.g_n for m in measures
            )
            if self.shared:
                self.G, self.p_bar, self.g_n = m0.G, m0.p_bar, m0.g_n
            else:
                self.G = np.stack([m.G for m in measures], axis=1)
                self.p_bar = np.stack([m.p_bar for m in measures], axis=1)
                self.g_n = np.stack([m.g_n for m in measures], axis=1)
            self.p_tilde = np.stack([m.p_tilde for m in measures], axis=1)  # (T, B, N)
        elif all(type(m) is BilinearField for m in measures) and all(
            np.array_equal(m.x, measures[0].x) and np.array_equal(m.y, measures[0].y)
            for m in measures
        ):
            self.kind = "bilinear"
            self.x, self.y = measures[0].x, measures[0].y
            self.clamped = np.zeros(len(measures), dtype=np.int64)
            # each mission's field as one flat array (a view: BilinearField keeps it
            # C-contiguous); a grid cell's four corners are at flat offsets 0, 1, nx, nx + 1
            nx = self.x.size
            self._flat = [np.ravel(m.phi) for m in measures]
            self._plane = self.y.size * nx
            self._corners = np.array([0, 1, nx, nx + 1])[:, None]  # (4, 1)
            self._nx = nx

    def __call__(self, t: int, pos: np.ndarray) -> np.ndarray:
        if self.kind == "ramp":
            if self.shared:
                pb, gn, g = self.p_bar[t], self.g_n[t], self.G[t]
            else:
                pb, gn, g = self.p_bar[t], self.g_n[t], self.G[t]
            q_tilde = ((pos - pb) * gn).sum(axis=-1)
            return self.level + g * (q_tilde - self.p_tilde[t])
        if self.kind == "bilinear":
            return self._bilinear(t, pos)
        return np.stack(
            [np.asarray(m(t, pos[b]), dtype=float) for b, m in enumerate(self.measures)]
        )

    def _bilinear(self, t: int, pos: np.ndarray) -> np.ndarray:
        qx = pos[..., 0]
        qy = pos[..., 1]
        x, y = self.x, self.y
        # np.clip's numbers (a minimum of a maximum), without its per-call overhead
        cx = np.minimum(np.maximum(qx, x[0]), x[-1])
        cy = np.minimum(np.maximum(qy, y[0]), y[-1])
        self.clamped += np.count_nonzero((cx != qx) | (cy != qy), axis=1)
        i = np.minimum(np.maximum(np.searchsorted(x, cx, side="right") - 1, 0), x.size - 2)
        j = np.minimum(np.maximum(np.searchsorted(y, cy, side="right") - 1, 0), y.size - 2)
        s = (cx - x[i]) / (x[i + 1] - x[i])
        r = (cy - y[j]) / (y[j + 1] - y[j])
        # the four corners φ[t, j, i], φ[t, j, i+1], φ[t, j+1, i], φ[t, j+1, i+1] of every
        # vehicle: one gather per mission from its flat field, (B, 4, N)
        at = int(t) * self._plane + j * self._nx + i  # (B, N) flat index of (t, j, i)
        at = at[:, None, :] + self._corners
        f = np.empty(at.shape)
        for b, flat in enumerate(self._flat):
            f[b] = flat[at[b]]
        f00, f01, f10, f11 = f[:, 0], f[:, 1], f[:, 2], f[:, 3]
        return (1.0 - r) * ((1.0 - s) * f00 + s * f01) + r * ((1.0 - s) * f10 + s * f11)

    def finish(self) -> None:
        """Add the clamped-position counts to each mission's measurement function."""
        if self.kind == "bilinear":
            for m, c in zip(self.measures, self.clamped.tolist()):
                m.n_clamped += int(c)


# ---------------------------------------------------------------------------------------------
# the filter and controller, batched


def _rows(x: np.ndarray, wt: np.ndarray) -> np.ndarray:
    """``x @ wt`` for a stack of rows ``x`` (M, K), each row's result independent of M and of
    the other rows. A matrix product computes a row with the same kernel, hence the same sums,
    wherever it sits when M is a multiple of 8 (OpenBLAS's kernels handle an odd remainder
    row differently), so M is padded to one; tests/test_batch.py checks the consequence (the
    same numbers whatever the batch size)."""
    r = -x.shape[0] % 8
    if r:
        return (np.concatenate([x, np.zeros((r, x.shape[1]))]) @ wt)[: x.shape[0]]
    return x @ wt


class _BatchFilter:
    """:class:`~recorders.estimators.NetworkedKalmanFilter` and the LQG feedback of
    :class:`~recorders.controllers.ControllerRuntime` for B missions (see the module docstring)."""

    def __init__(
        self, design: ControllerDesign, G: np.ndarray, n_missions: int, *, share: bool = True,
        exact: bool = False,
    ) -> None:
        sysm = design.system
        self.design = design
        big_n = sysm.n_sites
        n = sysm.n_states
        m = int(sysm.H.shape[0])
        p = int(sysm.Cy.shape[0])
        self.n, self.N, self.m, self.p = n, big_n, m, p
        self.B = n_missions
        self.control = design.control
        if self.control == "all-or-none":
            self.alpha = float(design.alpha_prior)  # type: ignore[arg-type]
        elif self.control == "independent":
            self.alpha = np.array(design.alpha_prior, dtype=float)
            if self.alpha.ndim == 0:
                self.alpha = np.full(big_n, float(self.alpha))
            self.alpha_var = self.alpha * (1.0 - self.alpha)
        self._A = np.ascontiguousarray(sysm.A)
        self._B = np.ascontiguousarray(sysm.B)
        self._BT = self._B.T
        self._Q = np.ascontiguousarray(sysm.Q)
        self._AC = np.ascontiguousarray(np.vstack([sysm.A, sysm.Cy]))
        self._Cy = np.ascontiguousarray(sysm.Cy)
        self._rv_diag = np.ascontiguousarray(np.diag(sysm.Rv))
        self._H = np.array(sysm.H)
        self._R = np.array(sysm.R)
        self._Sz = np.zeros((n + p, m))
        self._Sz[:n] = sysm.S
        self._Sz[n:] = sysm.Sv
        self._H_phi0 = sysm.H_phi0
        self._fp_S = sysm.fp.S
        self._fp_Rv = sysm.fp.Rv
        self._n_p = sysm.n_p
        self._r_phi = sysm.r_phi
        self._Gcur = np.array(sysm.G)
        self._K = np.ascontiguousarray(design.K_pred)
        self._umax = sysm.fleet.umax
        g = runtime_gradient(sysm, G)
        if np.all(g == g[0]):
            self._set_gradient(g[0])
            g = None
        self._Gt = g
        P0 = sysm.stationary_prior()
        self.x = np.zeros((n_missions, n))
        # covariance: shared by the missions in `shared` (lossless so far, applied control)
        self.can_share = share and self.control == "applied"
        self.exact = bool(exact)
        self.shared = np.full(n_missions, self.can_share)
        self.P_shared = P0.copy()
        self.P = np.empty((n_missions, n, n))
        self.P[:] = P0
        self._rhs = np.empty((m, 1 + n + p), order="F")
        self._zero_m = np.zeros(m)
        self._HCyT = np.ascontiguousarray(np.hstack([self._H.T, self._Cy.T]))  # [Hᵀ, C_yᵀ]
        self._S2 = 2.0 * self._Sz[:n]
        self._HACT = np.ascontiguousarray(np.hstack([self._H.T, self._AC.T]))  # [Hᵀ, A_Cᵀ]
        # B = [0; I] (integrator vehicles: the last N states are the positions): the Garone
        # terms B (·) Bᵀ of the time update touch only that diagonal block (exactly: the
        # other entries of the dense product are sums of zeros)
        nq = n - big_n
        self._sel = nq if (np.array_equal(self._B[nq:], np.eye(big_n))
                           and not np.any(self._B[:nq])) else None

    def _mv(self, mat: np.ndarray, x: np.ndarray) -> np.ndarray:
        """``mat @ x[b]`` for every mission: one product per mission when ``exact`` (the
        single filter's own matrix-vector products), else one for the stack (:func:`_rows`)."""
        if self.exact:
            return np.matmul(mat, x[:, :, None])[:, :, 0]
        return _rows(x, mat.T)

    def _set_gradient(self, g: np.ndarray) -> None:
        if np.array_equal(g, self._Gcur):
            return
        big_n, n_p, n = self.N, self._n_p, self.n
        self._Gcur = g.copy()
        np.multiply(g[:, None], self._H_phi0, out=self._H[:big_n])
        self._R[:big_n, :big_n] = g[:, None] * self._fp_Rv * g[None, :]
        self._R[:big_n, :big_n] += self._r_phi * np.eye(big_n)
        np.multiply(-self._fp_S, g[None, :], out=self._Sz[:n_p, :big_n])
        np.multiply(-self._fp_Rv, g[None, :], out=self._Sz[n:, :big_n])
        self._HACT = np.ascontiguousarray(np.hstack([self._H.T, self._AC.T]))
        self._HCyT = np.ascontiguousarray(np.hstack([self._H.T, self._Cy.T]))
        self._S2 = 2.0 * self._Sz[:n]

    def _solve(self, sigma: np.ndarray, innov: np.ndarray, MYT: np.ndarray, step: int) -> np.ndarray:
        """``Σ⁻¹ [ε, (M; Y)ᵀ]`` as the single filter's ``dposv`` gives it; returns its transpose."""
        rhs = self._rhs
        rhs[:, 0] = innov
        rhs[:, 1:] = MYT
        _, sol, info = _dposv(sigma, rhs)
        if info != 0:
            raise PursuitError(
                f"estimator step {step}: the innovation covariance Σ is not positive "
                f"definite (LAPACK dposv info={info}); check R_phi, R_q and the model noise"
            )
        return sol.T

    def _own_step(
        self, P: np.ndarray, rows: np.ndarray, innov: np.ndarray, acx: np.ndarray, t: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The update of the missions that keep their own covariance ``P`` (k, n, n), batched
        (``acx``: their ``A_C x̂⁻``).

        The single filter's Joseph-form update with the lost rows masked out, rewritten so
        that every product with a matrix the batch shares (``H``, ``A_C``, ``R``, ``S``) is
        one matrix product over the stacked missions, and per mission only what is its own:
        with ``D = diag(a)`` the delivered rows, ``Σ = D (H P Hᵀ + R) D + (I − D)``,
        ``(M; Y) = (A_C P Hᵀ + S_z) D``, the gain ``(M; Y) Σ⁻¹`` (zero on lost rows), and
        ``P⁰ = ½ (X + Xᵀ)``, ``X = F P Fᵀ + Q + (K R − 2 S) Kᵀ``, ``F = A − K H`` (``K D = K``:
        the same terms as the single filter's symmetrised
        ``F P Fᵀ + Q + K R_D Kᵀ − K S_Dᵀ − S_D Kᵀ``). Each mission's numbers
        therefore equal :func:`~recorders.mission.run_mission`'s to round-off (regrouped
        sums, an explicit ``Σ⁻¹``), and do not depend on which missions share the batch: a
        stacked product computes each mission's rows with the same kernel in the same order.

        Returns ``(A_C x̂⁻ + (M; Y) Σ⁻¹ ε, the p̂ variance, P⁰)`` of these missions; ``P⁰``
        is exactly symmetric (the single filter's ``½ (P⁰ + P⁰ᵀ)`` leaves it unchanged).
        """
        n, m, p = self.n, self.m, self.p
        H, R, Sz, AC = self._H, self._R, self._Sz, self._AC
        k = P.shape[0]
        a = rows.astype(float)
        Pf = P.reshape(k * n, n)
        # [P Hᵀ, P C_yᵀ]: the stacked missions' rows times the shared [Hᵀ, C_yᵀ]; H P is the
        # transpose of the first (P is symmetric), times Hᵀ and A_Cᵀ next
        X = _rows(Pf, self._HCyT).reshape(k, n, m + p)
        HP = np.ascontiguousarray(X[:, :, :m].transpose(0, 2, 1))
        HPf = HP.reshape(k * m, n)
        sigma = _rows(HPf, H.T).reshape(k, m, m)
        sigma += R
        MYT = _rows(HPf, AC.T).reshape(k, m, n + p)  # (A_C P Hᵀ)ᵀ
        MYT += Sz.T
        sigma *= a[:, :, None] * a[:, None, :]
        sigma.reshape(k, m * m)[:, :: m + 1] += 1.0 - a
        MYT *= a[:, :, None]
        try:
            np.linalg.cholesky(sigma)  # the single filter's positive-definiteness check
        except np.linalg.LinAlgError:
            raise PursuitError(
                f"estimator step {t}: the innovation covariance Σ is not positive definite "
                f"(Cholesky failed); check R_phi, R_q and the model noise"
            ) from None
        gainT = np.matmul(np.linalg.inv(sigma), MYT)  # Σ⁻¹ (M; Y)ᵀ = ((M; Y) Σ⁻¹)ᵀ
        inn = np.where(rows, innov, 0.0)
        pred = np.matmul(inn[:, None, :], gainT)[:, 0, :]
        pred += acx
        KT = gainT[:, :, :n]  # (k, m, n)
        K = np.ascontiguousarray(KT.transpose(0, 2, 1))
        Kf = K.reshape(k * n, m)
        F = self._A - _rows(Kf, H).reshape(k, n, n)
        P0 = np.matmul(np.matmul(F, P), F.transpose(0, 2, 1))
        P0 += self._Q
        V = _rows(Kf, R).reshape(k, n, m)
        V -= self._S2  # (K R − 2 S) Kᵀ, symmetrised below: K R Kᵀ − S Kᵀ − K Sᵀ
        P0 += np.matmul(V, KT)
        P0 += P0.transpose(0, 2, 1)
        P0 *= 0.5
        v = np.einsum("kji,ij->ki", X[:, :, m:], self._Cy)  # diag(C_y P C_yᵀ)
        v += self._rv_diag
        v -= np.einsum("kij,kij->kj", MYT[:, :, n:], gainT[:, :, n:])  # diag(Y Σ⁻¹ Yᵀ)
        np.maximum(v, 0.0, out=v)
        return pred, v, P0

    def _shared_moments(self, P: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``Σ = H P Hᵀ + R``, ``A_C P`` and ``(M; Y) = A_C P Hᵀ + S_z`` of the shared
        covariance ``P``, by the single filter's operations in its order."""
        H = self._H
        sigma = H @ (P @ H.T)
        sigma += self._R
        ACP = self._AC @ P
        MY = ACP @ H.T
        MY += self._Sz
        return sigma, ACP, MY

    def _measurements(
        self, t: int, z_phi: np.ndarray, z_q: np.ndarray, sensor: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """A step's measurements ``z`` (B, m), its delivered rows (a lost packet or a non-finite
        value: not delivered) and which missions have every row; the step's gradient set."""
        z = np.concatenate([z_phi, z_q], axis=1)
        rows = np.concatenate([sensor, sensor], axis=1)
        rows &= np.isfinite(z)
        if self._Gt is not None:
            self._set_gradient(self._Gt[t if self._Gt.shape[0] > 1 else 0])
        return z, rows, rows.all(axis=1)

    def step(
        self, t: int, z_phi: np.ndarray, z_q: np.ndarray, sensor: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One step for every mission: update, command, predict. Returns (u, p̂, std) (B, N)."""
        if not self.exact:
            return self._step_batched(t, z_phi, z_q, sensor)
        big_n, n, m, p = self.N, self.n, self.m, self.p
        nb = self.B
        z, rows, full = self._measurements(t, z_phi, z_q, sensor)
        H, R, Sz, AC = self._H, self._R, self._Sz, self._AC
        x = self.x
        innov = z - self._mv(H, x)
        x0 = np.empty((nb, n))
        p_hat = np.empty((nb, p))
        var = np.empty((nb, p))

        sh = self.shared & full
        leaving = self.shared & ~full
        if leaving.any():  # first loss: from now on the mission keeps its own covariance
            self.P[leaving] = self.P_shared
            self.shared &= full
        own = ~sh
        if sh.any():
            P = self.P_shared
            sigma, ACP, MY = self._shared_moments(P)
            idx = np.flatnonzero(sh)
            xs = x[idx]
            pred = self._mv(AC, xs)
            # each mission's own solve Σ⁻¹ [ε, (M; Y)ᵀ] (the single filter's one dposv):
            # its (M; Y) columns are the same for every mission (same Σ, same right-hand
            # side, same position), and x̂⁰ = A_C x̂⁻ + M (Σ⁻¹ ε) is its own product
            MYT = MY.T
            s0 = np.empty((idx.size, m))
            for k, i in enumerate(idx.tolist()):
                solT = self._solve(sigma, innov[i], MYT, t)
                s0[k] = solT[0]
            pred += np.matmul(MY, s0[:, :, None])[:, :, 0]
            x0[idx] = pred[:, :n]
            p_hat[idx] = pred[:, n:]
            var[idx] = self._advance_shared(P, ACP, MY, solT)
        if own.any():
            idx = np.flatnonzero(own)
            a = rows[idx].astype(float)
            P = self.P[idx]
            Hm = H[None, :, :] * a[:, :, None]
            Rm = R[None, :, :] * (a[:, :, None] * a[:, None, :])
            Rm += _diag_stack(1.0 - a)
            Szm = Sz[None, :, :] * a[:, None, :]
            inn = np.where(a > 0, innov[idx], 0.0)
            HmT = Hm.transpose(0, 2, 1)
            PHt = np.matmul(P, HmT)
            sigma = np.matmul(Hm, PHt)
            sigma += Rm
            ACP = np.matmul(AC, P)
            MY = np.matmul(ACP, HmT)
            MY += Szm
            MYT = MY.transpose(0, 2, 1)
            solT = np.empty((idx.size, 1 + n + p, m))
            for k in range(idx.size):
                solT[k] = self._solve(sigma[k], inn[k], MYT[k], t)
            s0 = solT[:, 0, :]
            pred = np.matmul(AC, x[idx][:, :, None])[:, :, 0]
            pred += np.matmul(MY, s0[:, :, None])[:, :, 0]
            x0[idx] = pred[:, :n]
            p_hat[idx] = pred[:, n:]
            K = solT[:, 1 : 1 + n, :]
            KT = K.transpose(0, 2, 1)
            F = self._A - np.matmul(K, Hm)
            P0 = np.matmul(np.matmul(F, P), F.transpose(0, 2, 1))
            P0 += self._Q
            KS = np.matmul(K, Szm[:, :n].transpose(0, 2, 1))
            P0 -= KS
            P0 -= KS.transpose(0, 2, 1)
            P0 += np.matmul(np.matmul(K, Rm), KT)
            P0 += P0.transpose(0, 2, 1)
            P0 *= 0.5
            v = (ACP[:, n:] * self._Cy).sum(axis=2)
            v += self._rv_diag
            v -= (MY[:, n:] * solT[:, 1 + n :]).sum(axis=2)
            np.maximum(v, 0.0, out=v)
            var[idx] = v
            self._P0_own = (idx, P0)
        # feedback u = −K_pred x̂⁰, saturated
        u = self._mv(self._K, x0)
        np.negative(u, out=u)
        if self._umax is not None:
            np.clip(u, -self._umax, self._umax, out=u)
        # time update (prior for the next step)
        Bm = self._B
        if self.control == "applied":
            self.x = x0 + self._mv(Bm, u)
            if own.any():
                idx, P0 = self._P0_own
                self.P[idx] = 0.5 * (P0 + P0.transpose(0, 2, 1))
        elif self.control == "all-or-none":
            al = self.alpha
            bu = self._mv(Bm, u)
            self.x = x0 + al * bu
            idx, P0 = self._P0_own
            Pn = P0 + (al * (1.0 - al)) * (bu[idx][:, :, None] * bu[idx][:, None, :])
            self.P[idx] = 0.5 * (Pn + Pn.transpose(0, 2, 1))
        else:
            au = self.alpha * u
            self.x = x0 + self._mv(Bm, au)
            idx, P0 = self._P0_own
            w = self.alpha_var * u[idx] * u[idx]
            Pn = P0 + np.matmul(Bm[None, :, :] * w[:, None, :], self._BT)
            self.P[idx] = 0.5 * (Pn + Pn.transpose(0, 2, 1))
        return u, p_hat, np.sqrt(np.maximum(var, 0.0))

    def _advance_shared(
        self, P: np.ndarray, ACP: np.ndarray, MY: np.ndarray, solT: np.ndarray
    ) -> np.ndarray:
        """The shared covariance's update by the single filter's operations (its Joseph form,
        ``K`` from ``solT``), stored as ``P_shared``; returns the p̂ variance (p,)."""
        n = self.n
        P0 = joseph_prior(self._A, solT[1 : 1 + n], self._H, P, self._Q, self._Sz[:n], self._R)
        v = (ACP[n:] * self._Cy).sum(axis=1)
        v += self._rv_diag
        v -= (MY[n:] * solT[1 + n :]).sum(axis=1)
        np.maximum(v, 0.0, out=v)
        # applied control: x⁻ = x̂⁰ + B u; P⁻ = ½ (P⁰ + P⁰ᵀ) is P⁰ itself, exactly symmetric
        # already (each entry of P⁰ + P⁰ᵀ is the same sum as its mirror's)
        self.P_shared = P0
        return v

    def _step_batched(
        self, t: int, z_phi: np.ndarray, z_q: np.ndarray, sensor: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`step` with the batched arithmetic (``exact=False``).

        ``[H x̂⁻, A_C x̂⁻]`` is one stacked product for every mission; the missions on the
        shared covariance get ``A_C x̂⁻ + (M; Y) Σ⁻¹ ε`` (one shared gain), the others
        :meth:`_own_step`. When every mission of the batch is on one side there is no gather
        or scatter of rows. A mission's arithmetic depends only on its own history (which
        side it is on), never on the other missions.
        """
        n, m, p = self.n, self.m, self.p
        nb = self.B
        z, rows, full = self._measurements(t, z_phi, z_q, sensor)
        H, R, Sz, AC = self._H, self._R, self._Sz, self._AC
        sh = self.shared
        n_sh = 0
        if self.can_share:
            leaving = sh & ~full
            if leaving.any():  # first loss: from now on the mission keeps its own covariance
                self.P[leaving] = self.P_shared
                sh &= full
            n_sh = int(np.count_nonzero(sh))
        hx = _rows(self.x, self._HACT)  # [H x̂⁻, A_C x̂⁻]
        innov = z - hx[:, :m]
        acx = hx[:, m:]
        if n_sh:  # the shared covariance: one recursion and one gain for these missions
            P = self.P_shared
            sigma, ACP, MY = self._shared_moments(P)
            solT = self._solve(sigma, self._zero_m, MY.T, t)
            gainT = solT[1:].T  # ((M; Y) Σ⁻¹)ᵀ
            v_sh = self._advance_shared(P, ACP, MY, solT)
        own_idx: np.ndarray | slice | None = None
        if n_sh == nb:
            pred = _rows(innov, gainT)
            pred += acx
            x0 = pred[:, :n]
            p_hat = np.ascontiguousarray(pred[:, n:])
            std = np.empty((nb, p))
            std[:] = np.sqrt(v_sh)
        elif n_sh == 0:
            own_idx = slice(None)
            pred, v, P0 = self._own_step(self.P, rows, innov, acx, t)
            x0 = pred[:, :n]
            p_hat = np.ascontiguousarray(pred[:, n:])
            std = np.sqrt(v)
        else:  # x̂⁰ in the same layout as above: a mission's numbers are its own
            idx = np.flatnonzero(sh)
            own_idx = np.flatnonzero(~sh)
            pred = np.empty((nb, n + p))
            var = np.empty((nb, p))
            ps = _rows(innov[idx], gainT)
            ps += acx[idx]
            pred[idx] = ps
            var[idx] = v_sh
            po, v, P0 = self._own_step(self.P[own_idx], rows[own_idx], innov[own_idx],
                                       acx[own_idx], t)
            pred[own_idx] = po
            var[own_idx] = v
            x0 = pred[:, :n]
            p_hat = np.ascontiguousarray(pred[:, n:])
            std = np.sqrt(var)
        # feedback u = −K_pred x̂⁰, saturated
        u = _rows(x0, self._K.T)
        np.negative(u, out=u)
        if self._umax is not None:
            np.clip(u, -self._umax, self._umax, out=u)
        # time update (prior for the next step); the own covariances P⁰ are exactly
        # symmetric, and so are the Garone terms below, so ½ (P + Pᵀ) would change nothing
        Bm, sel = self._B, self._sel
        if self.control == "applied":
            self.x = x0 + _rows(u, Bm.T)
        elif self.control == "all-or-none":
            al = self.alpha
            bu = _rows(u, Bm.T)
            self.x = x0 + al * bu
            c = al * (1.0 - al)
            if sel is not None:
                uo = bu[own_idx, sel:]
                P0[:, sel:, sel:] += c * (uo[:, :, None] * uo[:, None, :])
            else:
                bo = bu[own_idx]
                P0 += c * (bo[:, :, None] * bo[:, None, :])
        else:
            self.x = x0 + _rows(self.alpha * u, Bm.T)
            uo = u[own_idx]
            w = self.alpha_var * uo * uo
            if sel is not None:
                P0.reshape(P0.shape[0], n * n)[:, sel * (n + 1) :: n + 1] += w
            else:
                P0 += np.matmul(Bm[None, :, :] * w[:, None, :], self._BT)
                P0 = 0.5 * (P0 + P0.transpose(0, 2, 1))
        if isinstance(own_idx, slice):
            self.P = P0
        elif own_idx is not None:
            self.P[own_idx] = P0
        return u, p_hat, std


def _diag_stack(d: np.ndarray) -> np.ndarray:
    """``np.diag`` of each row of ``d`` (B, m) -> (B, m, m)."""
    b, m = d.shape
    out = np.zeros((b, m, m))
    out.reshape(b, m * m)[:, :: m + 1] = d
    return out


# ---------------------------------------------------------------------------------------------
# the batched mission loop


def _designs(design: ControllerDesign | Sequence[ControllerDesign], n: int) -> list[ControllerDesign]:
    """One design per mission: ``design`` for all, or the sequence given (one per mission).

    The designs of one call must share the vehicles (the fleet's dynamics and saturation), which
    the batch advances together; the filters and controllers may differ (a sweep chunk holds
    one controller at several noise levels)."""
    if isinstance(design, ControllerDesign):
        return [design] * n
    if isinstance(design, (str, bytes)) or not isinstance(design, Sequence):
        raise PursuitError(
            f"design must be a ControllerDesign or a sequence of them, got {type(design).__name__}"
        )
    designs = list(design)
    if len(designs) != n:
        raise PursuitError(f"{n} missions but {len(designs)} designs")
    for d in designs:
        if not isinstance(d, ControllerDesign):
            raise PursuitError(f"design must be a ControllerDesign, got {type(d).__name__}")
    f0 = designs[0].fleet if designs else None
    for d in designs[1:]:
        f = d.fleet
        if f is f0:
            continue
        same = (f.is_integrator == f0.is_integrator and f.vehicle.order == f0.vehicle.order
                and all(np.array_equal(np.asarray(a), np.asarray(b))
                        for a, b in ((f.A, f0.A), (f.B, f0.B), (f.C, f0.C)))
                and np.array_equal(np.asarray(f.umax if f.umax is not None else np.nan),
                                   np.asarray(f0.umax if f0.umax is not None else np.nan),
                                   equal_nan=True))
        if not same:
            raise DesignError(
                f"controllers {designs[0].name} and {d.name} drive different vehicles; missions "
                f"flown together must share the fleet"
            )
    return designs


def _runs(designs: Sequence[ControllerDesign]) -> list[tuple[int, int, ControllerDesign]]:
    """The runs of consecutive missions with the same design: ``(start, stop, design)``."""
    out: list[tuple[int, int, ControllerDesign]] = []
    for i, d in enumerate(designs):
        if out and out[-1][2] is d:
            out[-1] = (out[-1][0], i + 1, d)
        else:
            out.append((i, i + 1, d))
    return out


def _prepare(
    scenarios: Sequence[Scenario],
    specs: Sequence[MissionSpec],
    designs: Sequence[ControllerDesign],
    configs: Sequence[dict[str, Any] | None] | None = None,
) -> tuple[list[dict[str, Any]], list[_Draw]]:
    """Validate like :func:`~recorders.mission.run_mission`; each mission's configuration and
    the recipe of its random draws (``designs``: one per mission, :func:`_designs`)."""
    if len(scenarios) != len(specs):
        raise PursuitError(f"{len(scenarios)} scenarios but {len(specs)} mission specs")
    out_configs, draws = [], []
    for i, (sc, spec, design) in enumerate(zip(scenarios, specs, designs)):
        if not isinstance(spec, MissionSpec):
            raise PursuitError(f"spec must be a MissionSpec, got {type(spec).__name__}")
        n = sc.n_sites
        if design.n_sites != n:
            raise DesignError(
                f"controller {design.name} was designed for N={design.n_sites} sites, the "
                f"scenario {sc.dataset}/{sc.instance} has N={n}"
            )
        draw = _Draw(spec, n)  # checks α, β and the fleet's multipliers as run_mission does
        cfg = configs[i] if configs is not None else None
        out_configs.append(mission_config(sc, design, spec) if cfg is None else cfg)
        draws.append(draw)
    return out_configs, draws


class _Draw:
    """A mission's random streams and channel, as :func:`~recorders.mission.run_mission` makes
    them (``SeedSequence(seed).spawn(4)``); :meth:`streams` makes them afresh (spawning
    advances a SeedSequence), so a batch flown again gets exactly the same draws."""

    def __init__(self, spec: MissionSpec, n_sites: int) -> None:
        self.spec = spec
        self.n = n_sites
        self.alpha, self.beta = spec.probabilities(n_sites)
        self.r_phi = spec.r_phi_vector(n_sites)  # a float, or (N,) for a heterogeneous fleet

    def streams(self) -> tuple[list[np.random.SeedSequence], Any]:
        ss = np.random.SeedSequence(self.spec.seed).spawn(4)
        chan = make_channel(self.spec.channel, n_sites=self.n, seed=ss[3], alpha=self.alpha,
                            beta=self.beta, burst_length=self.spec.channel_burst_length)
        return ss, chan


def _same_reference(scenarios: Sequence[Scenario]) -> bool:
    s0 = scenarios[0]
    return all(
        (s.G is s0.G or np.array_equal(s.G, s0.G)) and s.n_steps == s0.n_steps
        for s in scenarios
    )


class _Filters:
    """The filters of a batch: one :class:`_BatchFilter` per run of consecutive missions with
    the same design, stepped one after the other on their rows (a mission's numbers are its
    own run's filter's, the same as in a batch of that design alone)."""

    def __init__(self, designs: Sequence[ControllerDesign], G: np.ndarray, *, share: bool,
                 exact: bool) -> None:
        self.runs = [(slice(a, b), _BatchFilter(d, G, b - a, share=share, exact=exact))
                     for a, b, d in _runs(designs)]
        self.B = len(designs)

    def step(self, t: int, z_phi: np.ndarray, z_q: np.ndarray, sensor: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if len(self.runs) == 1:
            return self.runs[0][1].step(t, z_phi, z_q, sensor)
        n = z_phi.shape[1]
        u, ph, ps = np.empty((self.B, n)), np.empty((self.B, n)), np.empty((self.B, n))
        for sl, f in self.runs:
            u[sl], ph[sl], ps[sl] = f.step(t, z_phi[sl], z_q[sl], sensor[sl])
        return u, ph, ps


@single_threaded_blas
def _fly_batch(
    scenarios: Sequence[Scenario],
    designs: Sequence[ControllerDesign],
    draws: Sequence[_Draw],
    configs: Sequence[dict[str, Any]],
    sink: Any,
    record_field: bool,
    share_covariance: bool = True,
    exact: bool = False,
) -> list[MissionResult]:
    nb = len(scenarios)
    sc0 = scenarios[0]
    n, t_steps = sc0.n_sites, sc0.n_steps
    fleet = designs[0].fleet  # every design's (checked by _designs)
    k = fleet.vehicle.order
    nu_phi = np.empty((t_steps, nb, n))
    nu_q = np.empty((t_steps, nb, n))
    w_q = np.empty((t_steps, nb, n * k))
    sensor = np.empty((t_steps, nb, n), dtype=bool)
    command = np.empty((t_steps, nb, n), dtype=bool)
    for b, draw in enumerate(draws):
        streams, chan = draw.streams()
        v = np.random.default_rng(streams[0]).standard_normal((t_steps, n))
        v *= np.sqrt(draw.r_phi)  # per vehicle for a heterogeneous fleet, as run_mission
        nu_phi[:, b] = v
        v = np.random.default_rng(streams[1]).standard_normal((t_steps, n))
        v *= np.sqrt(draw.spec.r_q)
        nu_q[:, b] = v
        v = np.random.default_rng(streams[2]).standard_normal((t_steps, n * k))
        v *= np.sqrt(draw.spec.q_q)
        w_q[:, b] = v
        s, c = chan.sample(t_steps)
        sensor[:, b] = s
        command[:, b] = c

    shared_ref = all(s.p_bar is sc0.p_bar and s.g_n is sc0.g_n for s in scenarios)
    if shared_ref:
        p_bar = sc0.p_bar[:, None]  # (T, 1, N, 2): broadcast over the batch
        g_n = sc0.g_n[:, None]
    else:
        p_bar = np.stack([s.p_bar for s in scenarios], axis=1)
        g_n = np.stack([s.g_n for s in scenarios], axis=1)
    truth = np.stack([s.truth_p_tilde for s in scenarios], axis=1)  # (T, B, N)
    level = np.array([s.level for s in scenarios])[:, None]  # (B, 1)
    measure = _Measure([s.measure for s in scenarios])
    filt = _Filters(designs, sc0.G, share=bool(share_covariance), exact=exact)

    q_tilde = np.empty((t_steps, nb, n))
    vehicle_xy = np.empty((t_steps, nb, n, 2))
    z_phi = np.empty((t_steps, nb, n))
    z_q = np.empty((t_steps, nb, n))
    p_hat = np.empty((t_steps, nb, n))
    p_std = np.empty((t_steps, nb, n))
    u_cmd = np.empty((t_steps, nb, n))
    u_app = np.empty((t_steps, nb, n))

    integrator = fleet.is_integrator
    umax = fleet.umax
    A_q, B_q, C_q = fleet.A, fleet.B, fleet.C
    xq = np.zeros((nb, n * k))
    if sink is not None:
        sink.begin(
            truth=truth,
            truth_xy=p_bar + g_n * truth[:, :, :, None],
            p_bar=p_bar, g_n=g_n, G=sc0.G, level=level,
            field=[s.field_snapshot for s in scenarios]
            if record_field and all(s.field_snapshot is not None for s in scenarios) else None,
        )
    for t in range(t_steps):
        q = xq if integrator else np.matmul(C_q, xq[:, :, None])[:, :, 0]
        q_tilde[t] = q
        pos = vehicle_xy[t]
        np.multiply(g_n[t], q[:, :, None], out=pos)
        pos += p_bar[t]
        phi = measure(t, pos)
        zp = z_phi[t]
        np.add(phi, nu_phi[t], out=zp)
        zp -= level
        zq = z_q[t]
        np.add(q, nu_q[t], out=zq)
        u, ph, ps = filt.step(t, zp, zq, sensor[t])
        u_cmd[t] = u
        p_hat[t] = ph
        p_std[t] = ps
        ua = u_app[t]
        np.multiply(u, command[t], out=ua)
        if umax is not None:
            np.clip(ua, -umax, umax, out=ua)
        if sink is not None:
            sink.step(t, pos=pos, q_tilde=q, p_hat=ph, p_std=ps, z_phi=zp, z_q=zq,
                      sensor=sensor[t], command=command[t], u_cmd=u, u_app=ua)
        if integrator:
            xq = xq + ua
            xq += w_q[t]
        else:
            xq = (np.matmul(A_q, xq[:, :, None])[:, :, 0]
                  + np.matmul(B_q, ua[:, :, None])[:, :, 0] + w_q[t])
    measure.finish()

    # each output mission-major, one copy per array for the whole batch; a mission's result
    # holds read-only views of them (its rows: the same numbers as its own copies)
    per_mission = {}
    for key, arr in (("p_tilde_hat", p_hat), ("p_tilde_std", p_std), ("q_tilde", q_tilde),
                     ("vehicle_xy", vehicle_xy), ("z_phi", z_phi), ("z_q", z_q),
                     ("sensor_delivered", sensor), ("command_delivered", command),
                     ("u_commanded", u_cmd), ("u_applied", u_app)):
        major = np.ascontiguousarray(np.swapaxes(arr, 0, 1))
        major.setflags(write=False)
        per_mission[key] = major
    results = []
    for b, sc in enumerate(scenarios):
        truth_b = sc.truth_p_tilde
        out = {key: major[b] for key, major in per_mission.items()}
        out["p_tilde"] = truth_b
        out["truth_xy"] = sc.p_bar + sc.g_n * truth_b[:, :, None]
        for v in (truth_b, out["truth_xy"]):
            if v.flags.writeable:
                v.setflags(write=False)
        results.append(MissionResult(config=configs[b], dt_s=sc.dt_s, **out))
    return results


def _groups(scenarios: Sequence[Scenario], size: int) -> list[list[int]]:
    """Indices of the batches: missions sharing the reference gradient G and T, in order,
    cut into pieces of ``size``."""
    by_ref: list[tuple[Scenario, list[int]]] = []
    for i, sc in enumerate(scenarios):
        for sc0, members in by_ref:
            if _same_reference([sc0, sc]):
                members.append(i)
                break
        else:
            by_ref.append((sc, [i]))
    out = []
    for _, members in by_ref:
        for j in range(0, len(members), size):
            out.append(members[j : j + size])
    return out


def _size(scenarios: Sequence[Scenario], designs: Sequence[ControllerDesign],
          batch_size: int | None) -> int:
    sc0 = scenarios[0]
    return batch_size_for(len(scenarios), n_steps=sc0.n_steps, n_sites=sc0.n_sites,
                          n_states=max(d.system.n_states for d in designs),
                          batch_size=batch_size)


def run_batch(
    scenarios: Sequence[Scenario],
    design: ControllerDesign | Sequence[ControllerDesign],
    specs: Sequence[MissionSpec],
    *,
    batch_size: int | None = None,
    share_covariance: bool = True,
    exact: bool = False,
) -> list[MissionResult]:
    """Fly missions batched (one design, or several driving the same vehicles); the same
    results as one
    :func:`~recorders.mission.run_mission` per mission (see the module docstring).

    Parameters
    ----------
    scenarios : sequence of Scenario
        Each mission's held-out scenario.
    design : ControllerDesign or sequence of ControllerDesign
        One design for every mission, or one per mission (designs that share the vehicles:
        consecutive missions of one design share its filter's batched arithmetic, and a batch
        of several designs shares the mission loop).
    specs : sequence of MissionSpec
        Each mission's :class:`~recorders.mission.MissionSpec` (its seed, channel, noise
        variances, burst length and per-vehicle Rφ multipliers, as ``run_mission`` takes it).
    batch_size : int, optional
        Missions advanced together (default: :func:`batch_size_for`). The results do not
        depend on it.
    share_covariance : bool
        ``True``: lossless missions share one covariance recursion (see the module
        docstring); ``False``: every mission keeps its own (the same numbers to round-off,
        slower).
    exact : bool
        ``False`` (default): the batched arithmetic, ``run_mission``'s numbers to round-off;
        ``True``: ``run_mission``'s operations in its order, its numbers bit for bit (slower).

    Returns
    -------
    list of MissionResult
        In the missions' order.
    """
    scenarios, specs = list(scenarios), list(specs)
    designs = _designs(design, len(scenarios))
    configs, draws = _prepare(scenarios, specs, designs)
    if not scenarios:
        return []
    size = _size(scenarios, designs, batch_size)
    results: list[MissionResult | None] = [None] * len(scenarios)
    for group in _groups(scenarios, size):
        res = _fly_batch(
            [scenarios[i] for i in group], [designs[i] for i in group], [draws[i] for i in group],
            [configs[i] for i in group], None, False, share_covariance, exact,
        )
        for i, r in zip(group, res):
            results[i] = r
    return results  # type: ignore[return-value]


def _error_text(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}"


def record_batch(
    missions: Sequence[BatchMission],
    design: ControllerDesign | Sequence[ControllerDesign],
    *,
    attachments: Any = None,
    record_field: bool = False,
    batch_size: int | None = None,
    compression: str = "zstd",
    flush_every: int = 1,
    chunk_size: int | None = None,
    share_covariance: bool = True,
    exact: bool = False,
    keep_results: bool = False,
    error_text: Callable[[BaseException], str] | None = None,
) -> list[BatchOutcome]:
    """Fly and record missions batched (one design, or several driving the same vehicles):
    one MCAP log per mission.

    Each ``mission.path`` receives the log :class:`recorders.recorder.MissionRecorder` would
    write for that mission (``mission.config``, or :func:`~recorders.mission.mission_config` of
    it, and ``attachments``), log times included (the configuration's time origin). A batch
    that raises is flown again mission by mission, so a failing mission leaves its own log with
    status ``failed`` and the error text, and the others are recorded as if alone (their
    results do not depend on the batch). A failure of the environment (disk full, a file-size
    limit: :func:`pursuit_replay.errors.is_environment_error`) is not a mission's: it closes
    what it can and propagates.

    Parameters
    ----------
    missions : sequence of BatchMission
        The missions, each with its scenario, spec and log path.
    design : ControllerDesign or sequence of ControllerDesign
        One for every mission, or one per mission (see :func:`run_batch`).
    attachments : mapping or sequence of mappings, optional
        ``{"model.npz": arrays or bytes}`` shared by every mission, or one per mission.
    record_field : bool
        Also write ``/field`` (when every scenario has a snapshot).
    batch_size : int, optional
        Missions per batch (default :func:`batch_size_for`); the logs do not depend on it.
    compression, flush_every, chunk_size
        See :class:`recorders.batch_recorder.BatchRecorder` (``chunk_size`` None: its default).
    share_covariance : bool
        ``True``: lossless missions share one covariance recursion (see the module
        docstring); ``False``: every mission keeps its own (the same numbers to round-off,
        slower).
    exact : bool
        ``False`` (default): the batched arithmetic, ``run_mission``'s numbers to round-off;
        ``True``: ``run_mission``'s operations in its order, its numbers bit for bit (slower). With ``True`` or ``False`` the logs are those of
        :func:`recorders.campaign.record_mission`, byte for byte.
    keep_results : bool
        Return each mission's :class:`~recorders.mission.MissionResult` in its outcome.
    error_text : callable, optional
        ``error_text(exc)`` is the text of a failed mission's outcome (default
        ``"Type: message"``).

    Returns
    -------
    list of BatchOutcome
        In the missions' order.
    """
    from pursuit_replay.errors import is_environment_error

    from .batch_recorder import BatchRecorder

    ms = list(missions)
    if not ms:
        return []
    scenarios = [m.scenario for m in ms]
    designs = _designs(design, len(ms))
    configs, draws = _prepare(scenarios, [m.spec for m in ms], designs, [m.config for m in ms])
    if attachments is None or isinstance(attachments, dict):
        atts = [attachments] * len(ms)
    else:
        atts = list(attachments)
    size = _size(scenarios, designs, batch_size)
    describe = error_text or _error_text
    outcomes: list[BatchOutcome | None] = [None] * len(ms)

    def fly(group: list[int]) -> None:
        scs = [scenarios[i] for i in group]
        field = bool(record_field and all(s.field_snapshot is not None for s in scs))
        rec = BatchRecorder(
            [ms[i].path for i in group], [configs[i] for i in group],
            attachments=[atts[i] for i in group], field_topic=field,
            compression=compression, flush_every=flush_every,
            **({} if chunk_size is None else {"chunk_size": chunk_size}),
        )
        rec.open()
        try:
            res = _fly_batch(scs, [designs[i] for i in group], [draws[i] for i in group],
                             [configs[i] for i in group], rec, field, share_covariance, exact)
        except BaseException as exc:
            try:
                rec.close(error=_error_text(exc))
            except Exception:  # noqa: BLE001 - the files are beyond repair: the original counts
                rec.abandon()
            raise
        rec.close()
        for i, r in zip(group, res):
            outcomes[i] = BatchOutcome(Path(ms[i].path), "complete", None,
                                       r if keep_results else None)

    for group in _groups(scenarios, size):
        try:
            fly(group)
        except Exception as exc:  # noqa: BLE001 - isolate the failing mission(s)
            if is_environment_error(exc):
                raise
            if len(group) == 1:
                i = group[0]
                outcomes[i] = BatchOutcome(Path(ms[i].path), "failed", describe(exc))
                continue
            for i in group:
                try:
                    fly([i])
                except Exception as exc1:  # noqa: BLE001
                    if is_environment_error(exc1):
                        raise
                    outcomes[i] = BatchOutcome(Path(ms[i].path), "failed", describe(exc1))
    return outcomes  # type: ignore[return-value]
