"""The closed-loop mission: vehicles pursue a held-out instance of the front (§4.3, §6.1–6.2).

One mission runs a designed controller (:mod:`recorders.controllers`) against a physical
instance φ_o that was never used for identification, with ground truth p̃_o from the
omniscient projector on that instance. Each step t:

1. the vehicles sit at ``q_j = p̄_j(t) + ḡn_j(t) · q̃_j(t)`` (they ride the reference and
   perturb along C2,j);
2. each measures the *actual* field there, ``z^φ_j = φ_o(t, q_j) + ν^φ_j − Φ`` with
   ``ν^φ ~ N(0, R_φ)`` — nonlinear, as at sea, not the linearised eq. (5) — and its own
   position ``z^q_j = q̃_j + ν^q_j``;
3. the channel decides which sensor packets reach the fusion centre and which command packets
   come back (:mod:`recorders.channels`);
4. the controller updates its estimate with the packets that arrived and sends ``u``;
5. vehicle j applies ``u_j`` only if its command arrived (else it holds, ``u_j = 0``) and moves,
   ``x_q⁺ = A_q x_q + B_q u_applied + w_q``.

Every step writes every topic of the log contract (:mod:`pursuit_replay.schema`) through the
recorder's ``write_step``: truth, reference, estimate (``p̃̂`` and the filter's standard
deviation), vehicle state, measurements as produced (before the channel), the packet fates, the
command sent and the one applied, and ``/field`` when asked for and available.

Random streams: ``SeedSequence(seed).spawn(4)`` gives the sensor noise ν^φ (child 0), the
navigation noise ν^q (1), the vehicle process noise w_q (2) and the channel (3, which spawns
its sensor and command directions). The packet-loss sequence therefore depends on the seed
alone, not on the controller, so controllers are compared on the same losses (§6.2.2).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from pursuit_replay import __version__ as _package_version
from pursuit_replay import schema
from pursuit_replay.errors import DesignError, PursuitError

from .channels import ChannelName, make_channel, probability_vector
from .controllers import ControllerDesign

__all__ = [
    "Scenario",
    "MissionResult",
    "MissionSpec",
    "run_mission",
    "mission_config",
    "mission_attachments",
    "mission_seeds",
    "chained_mass_scenario",
]


def _frozen(a: Any, dtype: Any = float) -> np.ndarray:
    arr = np.array(a, dtype=dtype)
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True)
class Scenario:
    """Everything a mission needs about one held-out instance (INTERFACES.md).

    Attributes
    ----------
    dataset : str
    instance : int
        Index of the held-out member (never used for identification).
    dt_s : float
        Step length in the dataset's time unit.
    p_bar, g_n : ndarray, (T, N, 2)
        Reference FPs and unit reference gradients (x, y).
    G : ndarray, (T, N)
        Reference gradient magnitudes ``|∇φ̄(p̄_j)|``.
    level : float
        Target level Φ.
    truth_p_tilde : ndarray, (T, N)
        Omniscient projector on the instance (NaN where no FP was found).
    measure : callable
        ``measure(t, positions (N, 2)) -> φ_o(t, positions) (N,)`` without noise.
    model, local_model : StochasticModel
        Coupled and local identified models.
    exact : tuple or None
        ``(A_d, C_d, Q_d)`` for the chained mass.
    identification_rms : float
        RMS of p̃ on the identification members (the Fig. 10 normaliser).
    length_units, scalar_name, scalar_units : str
    field_snapshot : callable, optional
        ``field_snapshot(t) -> (x (nx,), y (ny,), phi (ny, nx))`` for ``/field``.
    identification_members, excluded_members : tuple of int
        Member positions that identified the models, and those left out as outliers.
    """

    dataset: str
    instance: int
    dt_s: float
    p_bar: np.ndarray
    g_n: np.ndarray
    G: np.ndarray
    level: float
    truth_p_tilde: np.ndarray
    measure: Callable[[int, np.ndarray], np.ndarray]
    model: Any
    local_model: Any
    exact: tuple | None
    identification_rms: float
    length_units: str
    scalar_name: str
    scalar_units: str
    field_snapshot: Callable[[int], tuple[np.ndarray, np.ndarray, np.ndarray]] | None = None
    #: member positions that identified the models, and the outliers left out (P5)
    identification_members: tuple[int, ...] = ()
    excluded_members: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        truth = _frozen(self.truth_p_tilde)
        if truth.ndim != 2:
            raise PursuitError(
                f"scenario {self.dataset}/{self.instance}: truth_p_tilde must be (T, N), "
                f"got shape {truth.shape}"
            )
        t, n = truth.shape
        for name in ("p_bar", "g_n"):
            arr = _frozen(getattr(self, name))
            if arr.shape != (t, n, 2):
                raise PursuitError(
                    f"scenario {self.dataset}/{self.instance}: {name} has shape {arr.shape}, "
                    f"expected {(t, n, 2)}"
                )
            if not np.all(np.isfinite(arr)):
                raise PursuitError(
                    f"scenario {self.dataset}/{self.instance}: {name} contains NaN; reference "
                    "frontal points must be defined at every step"
                )
            object.__setattr__(self, name, arr)
        g = _frozen(self.G)
        if g.shape != (t, n):
            raise PursuitError(
                f"scenario {self.dataset}/{self.instance}: G has shape {g.shape}, expected {(t, n)}"
            )
        object.__setattr__(self, "G", g)
        object.__setattr__(self, "truth_p_tilde", truth)
        if not callable(self.measure):
            raise PursuitError(f"scenario {self.dataset}: measure must be callable")
        object.__setattr__(self, "level", float(self.level))
        object.__setattr__(self, "dt_s", float(self.dt_s))
        object.__setattr__(self, "instance", int(self.instance))
        object.__setattr__(self, "identification_rms", float(self.identification_rms))

    @property
    def n_steps(self) -> int:
        return int(self.truth_p_tilde.shape[0])

    @property
    def n_sites(self) -> int:
        return int(self.truth_p_tilde.shape[1])

    @property
    def mean_abs_G(self) -> float:
        """mean(|G|) over sites and steps (the paper's noise-axis scale)."""
        return float(np.nanmean(np.abs(self.G)))


@dataclass(frozen=True)
class MissionResult:
    """What one mission did, step by step (arrays ``(T, N)`` unless noted).

    Attributes
    ----------
    config : dict
        The mission configuration (every key of :data:`pursuit_replay.schema.CONFIG_FIELDS`).
    dt_s : float
    p_tilde, p_tilde_hat, p_tilde_std : ndarray
        Truth, estimate and its standard deviation.
    q_tilde : ndarray
        Vehicle perturbation along C2 at the step's start.
    vehicle_xy, truth_xy : ndarray, (T, N, 2)
        Vehicle and true FP positions in the plane.
    z_phi, z_q : ndarray
        Measurements as produced (before the channel).
    sensor_delivered, command_delivered : ndarray of bool
    u_commanded, u_applied : ndarray
    """

    config: dict[str, Any]
    dt_s: float
    p_tilde: np.ndarray
    p_tilde_hat: np.ndarray
    p_tilde_std: np.ndarray
    q_tilde: np.ndarray
    vehicle_xy: np.ndarray
    truth_xy: np.ndarray
    z_phi: np.ndarray
    z_q: np.ndarray
    sensor_delivered: np.ndarray
    command_delivered: np.ndarray
    u_commanded: np.ndarray
    u_applied: np.ndarray

    @property
    def estimation_error(self) -> np.ndarray:
        """``p̃̂ − p̃`` (T, N)."""
        return self.p_tilde_hat - self.p_tilde

    @property
    def estimation_rms_per_site(self) -> np.ndarray:
        """RMS over time of ``p̃̂ − p̃`` per site (N,) (Fig. 10's statistic before averaging)."""
        return np.sqrt(np.nanmean(self.estimation_error**2, axis=0))

    @property
    def estimation_rms(self) -> float:
        """RMS over time of ``p̃̂ − p̃``, averaged across sites (Fig. 10)."""
        return float(np.mean(self.estimation_rms_per_site))

    @property
    def positioning_rms(self) -> float:
        """RMS over time of ``q̃ − p̃``, averaged across sites (the control objective)."""
        return float(np.mean(np.sqrt(np.nanmean((self.q_tilde - self.p_tilde) ** 2, axis=0))))

    def to_xarray(self) -> Any:
        """An :class:`xarray.Dataset` with dims ``(time, site)`` (``xy`` for positions)."""
        import xarray as xr

        t, n = self.p_tilde.shape
        coords = {
            "time": ("time", np.arange(t) * self.dt_s),
            "step": ("time", np.arange(t)),
            "site": ("site", np.arange(n)),
            "xy": ("xy", ["x", "y"]),
        }
        dims = ("time", "site")
        data = {
            "p_tilde": (dims, self.p_tilde),
            "p_tilde_hat": (dims, self.p_tilde_hat),
            "p_tilde_std": (dims, self.p_tilde_std),
            "q_tilde": (dims, self.q_tilde),
            "vehicle_xy": (("time", "site", "xy"), self.vehicle_xy),
            "truth_xy": (("time", "site", "xy"), self.truth_xy),
            "z_phi": (dims, self.z_phi),
            "z_q": (dims, self.z_q),
            "sensor_delivered": (dims, self.sensor_delivered),
            "command_delivered": (dims, self.command_delivered),
            "u_commanded": (dims, self.u_commanded),
            "u_applied": (dims, self.u_applied),
        }
        attrs = {k: v for k, v in self.config.items() if isinstance(v, (str, int, float))}
        attrs["estimation_rms"] = self.estimation_rms
        attrs["positioning_rms"] = self.positioning_rms
        return xr.Dataset(data, coords=coords, attrs=attrs)


def mission_seeds(seed: int) -> dict[str, Any]:
    """The spawned random streams of a mission, as recorded in the ``seeds`` config key."""
    return {
        "mission": int(seed),
        "sensor_noise": [int(seed), 0],
        "navigation_noise": [int(seed), 1],
        "vehicle_noise": [int(seed), 2],
        "channel_sensor": [int(seed), 3, 0],
        "channel_command": [int(seed), 3, 1],
        "scheme": "numpy SeedSequence(mission).spawn(4); [seed, i, ...] is the spawn key path",
    }


def _check_seed(seed: Any) -> int:
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise PursuitError(f"mission seed must be a non-negative int, got {seed!r}")
    return int(seed)


_CHANNELS = ("NC", "PC", "IL", "TL", "GE")


@dataclass(frozen=True)
class MissionSpec:
    """What a mission is flown with, besides its scenario and its design (§6.2.2).

    Built once per mission (:meth:`recorders.campaign.Campaign.spec`, or
    :meth:`for_scenario`); the noise level is carried both ways, as the paper's axis value
    ``r_phi_scaled`` = Rφ/mean(|G|)² and as the variance ``r_phi`` = Rφ in Φ² that the sensors
    draw with, so it is scaled exactly once.

    Attributes
    ----------
    channel : {"NC", "PC", "IL", "TL", "GE"}
        The channel simulated.
    alpha, beta : tuple of float
        Command / sensor packet success probabilities (one per site, or one for all).
    r_phi, r_phi_scaled : float
        Scalar-measurement noise variance Rφ, and Rφ/mean(|G|)².
    r_q, q_q : float
        Navigation and vehicle process noise variances.
    seed : int
        Mission seed (see the module docstring for the spawned streams).
    burst_length : float or None
        Mean loss-burst length of the recipe's Gilbert–Elliott channel, in steps; used by the
        ``GE`` channel only.
    r_phi_multipliers : tuple of float or None
        A heterogeneous fleet (§7): vehicle j's sensors draw with variance ``r_phi · m_j``, so
        ``R_φ = diag(r_phi · m_j)``; ``r_phi`` stays the base level. None: identical sensors.
    """

    channel: ChannelName
    alpha: tuple[float, ...]
    beta: tuple[float, ...]
    r_phi: float
    r_phi_scaled: float
    r_q: float = 0.01
    q_q: float = 0.01
    seed: int = 0
    burst_length: float | None = None
    r_phi_multipliers: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        if self.channel not in _CHANNELS:
            raise PursuitError(f"unknown channel {self.channel!r}; choose one of {_CHANNELS}")
        for name in ("alpha", "beta"):
            v = getattr(self, name)
            vals = (v,) if np.ndim(v) == 0 else tuple(v)
            object.__setattr__(self, name, tuple(float(x) for x in vals))
        for name in ("r_phi", "r_phi_scaled", "r_q", "q_q"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)):
                raise PursuitError(f"{name}={v!r} must be a number")
            if not (np.isfinite(v) and v >= 0):
                raise PursuitError(f"{name}={v!r} must be a finite variance ≥ 0")
            object.__setattr__(self, name, float(v))
        object.__setattr__(self, "seed", _check_seed(self.seed))
        if self.burst_length is not None:
            object.__setattr__(self, "burst_length", float(self.burst_length))
        if self.r_phi_multipliers is not None:
            m = tuple(float(v) for v in np.ravel(self.r_phi_multipliers))
            if not m or not all(np.isfinite(v) and v > 0 for v in m):
                raise PursuitError(f"r_phi_multipliers={list(m)} must be finite numbers > 0, one "
                                   "per vehicle")
            object.__setattr__(self, "r_phi_multipliers", m)

    @classmethod
    def for_scenario(
        cls,
        scenario: Scenario,
        *,
        channel: ChannelName,
        alpha: Any,
        beta: Any,
        r_phi: float,
        r_q: float = 0.01,
        q_q: float = 0.01,
        seed: int,
        burst_length: float | None = None,
        r_phi_multipliers: Any = None,
    ) -> MissionSpec:
        """A spec whose Rφ is given in Φ²; ``r_phi_scaled`` follows from the scenario's
        mean(|G|)."""
        return cls(channel=channel, alpha=alpha, beta=beta, r_phi=r_phi,
                   r_phi_scaled=float(r_phi) / scenario.mean_abs_G**2, r_q=r_q, q_q=q_q,
                   seed=seed, burst_length=burst_length, r_phi_multipliers=r_phi_multipliers)

    def probabilities(self, n_sites: int) -> tuple[np.ndarray, np.ndarray]:
        """``(α, β)`` as length-N vectors: one value given for all sites is broadcast."""
        def vec(name: str, v: tuple[float, ...]) -> np.ndarray:
            return probability_vector(name, v[0] if len(v) == 1 else v, n_sites)

        return vec("alpha", self.alpha), vec("beta", self.beta)

    def r_phi_vector(self, n_sites: int) -> float | np.ndarray:
        """The true R_φ the sensors draw with: the scalar ``r_phi``, or ``(N,)`` per vehicle."""
        return _per_vehicle_r_phi(self.r_phi, self.r_phi_multipliers, n_sites)

    @property
    def channel_burst_length(self) -> float | None:
        """The burst length the simulated channel takes (``None`` unless ``GE``)."""
        return self.burst_length if self.channel == "GE" else None

    def to_config(self) -> dict[str, Any]:
        """This spec's keys of the mission configuration record (``alpha``/``beta`` as given;
        :func:`mission_config` broadcasts them to the sites)."""
        return {
            "channel": self.channel,
            "alpha": list(self.alpha),
            "beta": list(self.beta),
            "r_phi": self.r_phi,
            "r_phi_scaled": self.r_phi_scaled,
            "r_q": self.r_q,
            "q_q": self.q_q,
            "seeds": mission_seeds(self.seed),
            # only a heterogeneous fleet's logs carry the key (ordinary logs are unchanged)
            **({} if self.r_phi_multipliers is None
               else {"r_phi_multipliers": list(self.r_phi_multipliers)}),
        }


def mission_config(
    scenario: Scenario, design: ControllerDesign, spec: MissionSpec
) -> dict[str, Any]:
    """The configuration record of a mission: every key of ``schema.CONFIG_FIELDS``.

    Values are plain JSON-able Python objects (the recorder JSON-encodes each one).
    """
    n = scenario.n_sites
    cfg = spec.to_config()
    alpha_v, beta_v = spec.probabilities(n)
    cfg["alpha"] = [float(v) for v in alpha_v]
    cfg["beta"] = [float(v) for v in beta_v]
    cfg.update({
        "schema_version": schema.SCHEMA_VERSION,
        "package_version": _package_version,
        "dataset": scenario.dataset,
        "instance": scenario.instance,
        "controller": design.name,
        "n_sites": n,
        "n_steps": scenario.n_steps,
        "dt_s": scenario.dt_s,
        "vehicle_u_max": None if design.fleet.umax is None else float(design.fleet.umax),
        "mean_abs_G": scenario.mean_abs_G,
        "identification_rms": scenario.identification_rms,
        "length_units": scenario.length_units,
        "scalar_name": scenario.scalar_name,
        "scalar_units": scenario.scalar_units,
    })
    missing = set(schema.CONFIG_FIELDS) - set(cfg)
    if missing:  # the schema grew a key this producer does not know
        raise PursuitError(f"mission config lacks schema keys {sorted(missing)}")
    out = {k: cfg[k] for k in schema.CONFIG_FIELDS}
    if "r_phi_multipliers" in cfg:  # a heterogeneous fleet's optional key
        out["r_phi_multipliers"] = cfg["r_phi_multipliers"]
    return out


def _model_arrays(obj: Any, prefix: str) -> dict[str, np.ndarray]:
    if obj is None:
        return {}
    if hasattr(obj, "to_arrays"):
        return {k: np.asarray(v) for k, v in obj.to_arrays(prefix=prefix).items()}
    if isinstance(obj, (tuple, list)):
        names = ("A", "C", "Qw", "S", "Rv")[: len(obj)]
        return {f"{prefix}{k}": np.asarray(v, dtype=float) for k, v in zip(names, obj)}
    return {}


def mission_attachments(
    scenario: Scenario, design: ControllerDesign, spec: MissionSpec
) -> dict[str, dict[str, np.ndarray]]:
    """The ``model.npz`` attachment: identified models, controller gains, channel parameters
    and the identification split (it depends on the models and the design, never on the
    instance, so one encoding serves every mission of a design)."""
    arrays: dict[str, np.ndarray] = {}
    for name, value in (
        *_model_arrays(scenario.model, "model_").items(),
        *_model_arrays(scenario.local_model, "local_").items(),
        *_model_arrays(scenario.exact, "exact_").items(),
        *design.to_arrays("controller_").items(),
    ):
        # the recorder wants array names that are identifiers: "model.A" -> "model_A"
        arrays[name.replace(".", "_")] = value
    alpha_v, beta_v = spec.probabilities(scenario.n_sites)
    arrays["channel_alpha"] = np.asarray(alpha_v, float)
    arrays["channel_beta"] = np.asarray(beta_v, float)
    if spec.burst_length is not None:
        arrays["channel_burst_length"] = np.asarray(spec.burst_length, float)
    if spec.r_phi_multipliers is not None:
        arrays["r_phi_multipliers"] = np.asarray(spec.r_phi_multipliers, float)
    arrays["identification_members"] = np.asarray(scenario.identification_members, np.int64)
    arrays["excluded_members"] = np.asarray(scenario.excluded_members, np.int64)
    arrays["identification_rms"] = np.asarray(scenario.identification_rms, float)
    arrays["mean_abs_G"] = np.asarray(scenario.mean_abs_G, float)
    return {schema.MODEL_ATTACHMENT: arrays}


def run_mission(
    scenario: Scenario,
    design: ControllerDesign,
    spec: MissionSpec,
    recorder: Any = None,
    *,
    record_field: bool = False,
) -> MissionResult:
    """Fly one closed-loop mission on the held-out instance and (optionally) record it.

    Parameters
    ----------
    scenario : Scenario
    design : ControllerDesign
        A design from :func:`~recorders.controllers.design_controller` (a sweep designs once
        per controller and noise level and passes the design to every instance).
    spec : MissionSpec
        Channel, α, β, noise variances, seed.
    recorder : MissionRecorder, optional
        An open recorder (built with :func:`mission_config` / :func:`mission_attachments`);
        ``write_step`` is called once per step. :func:`recorders.campaign.record_mission`
        opens one and closes it.
    record_field : bool
        Also write ``/field`` when the scenario has a ``field_snapshot`` (the ``recorder``
        must then have been created with ``field_topic=True``).

    Returns
    -------
    MissionResult
    """
    if not isinstance(design, ControllerDesign):
        raise PursuitError(f"design must be a ControllerDesign, got {type(design).__name__}")
    if not isinstance(spec, MissionSpec):
        raise PursuitError(f"spec must be a MissionSpec, got {type(spec).__name__}")
    n = scenario.n_sites
    alpha_v, beta_v = spec.probabilities(n)
    if design.n_sites != n:
        raise DesignError(
            f"controller {design.name} was designed for N={design.n_sites} sites, the scenario "
            f"{scenario.dataset}/{scenario.instance} has N={n}"
        )
    config = mission_config(scenario, design, spec)
    streams = np.random.SeedSequence(spec.seed).spawn(4)
    chan = make_channel(
        spec.channel, n_sites=n, seed=streams[3], alpha=alpha_v, beta=beta_v,
        burst_length=spec.channel_burst_length,
    )
    return _fly(scenario, design, chan, streams, config, spec.r_phi_vector(n), spec.r_q,
                spec.q_q, recorder, record_field)


def _per_vehicle_r_phi(
    r_phi: float, multipliers: Sequence[float] | np.ndarray | None, n: int
) -> float | np.ndarray:
    """The true R_φ the sensors draw from: ``r_phi`` (all vehicles) or ``r_phi · m_j`` (N,)."""
    if multipliers is None:
        return r_phi
    m = np.asarray(multipliers, dtype=float)
    if m.shape != (n,) or not np.all(np.isfinite(m) & (m > 0)):
        raise PursuitError(
            f"r_phi_multipliers must hold {n} finite numbers > 0 (one per vehicle), got "
            f"{np.asarray(multipliers).tolist()}"
        )
    return float(r_phi) * m


def _fly(
    scenario: Scenario,
    design: ControllerDesign,
    chan: Any,
    streams: list[np.random.SeedSequence],
    config: dict[str, Any],
    r_phi: float | np.ndarray,
    r_q: float,
    q_q: float,
    recorder: Any,
    record_field: bool,
) -> MissionResult:
    n, t_steps = scenario.n_sites, scenario.n_steps
    fleet = design.fleet
    k = fleet.vehicle.order
    nu_phi = np.random.default_rng(streams[0]).standard_normal((t_steps, n))
    nu_phi *= np.sqrt(r_phi)  # r_phi: a float, or (N,) per vehicle (broadcast over sites)
    nu_q = np.random.default_rng(streams[1]).standard_normal((t_steps, n))
    nu_q *= np.sqrt(r_q)
    w_q = np.random.default_rng(streams[2]).standard_normal((t_steps, n * k))
    w_q *= np.sqrt(q_q)
    sensor, command = chan.sample(t_steps)

    p_bar, g_n, G = scenario.p_bar, scenario.g_n, scenario.G
    truth = scenario.truth_p_tilde
    truth_xy = p_bar + g_n * truth[:, :, None]
    level = scenario.level
    measure = scenario.measure
    runtime = design.start(G=G)

    q_tilde = np.empty((t_steps, n))
    vehicle_xy = np.empty((t_steps, n, 2))
    z_phi = np.empty((t_steps, n))
    z_q = np.empty((t_steps, n))
    p_hat = np.empty((t_steps, n))
    p_std = np.empty((t_steps, n))
    u_cmd = np.empty((t_steps, n))
    u_app = np.empty((t_steps, n))

    integrator = fleet.is_integrator
    umax = fleet.umax
    A_q, B_q, C_q = fleet.A, fleet.B, fleet.C
    xq = np.zeros(n * k)
    want_field = bool(record_field and scenario.field_snapshot is not None and recorder is not None)
    if recorder is not None:
        level_row = np.full(n, level)
        # Contiguous (T, N) copies, once per mission: orjson serialises a contiguous row
        # directly, while a strided view would fall back to tolist() on every message.
        ref_x, ref_y = np.ascontiguousarray(p_bar[:, :, 0]), np.ascontiguousarray(p_bar[:, :, 1])
        gn_x, gn_y = np.ascontiguousarray(g_n[:, :, 0]), np.ascontiguousarray(g_n[:, :, 1])
        tr_x = np.ascontiguousarray(truth_xy[:, :, 0])
        tr_y = np.ascontiguousarray(truth_xy[:, :, 1])
        write = recorder.write_step

    for t in range(t_steps):
        q = xq if integrator else C_q @ xq
        q_tilde[t] = q
        pos = vehicle_xy[t]
        np.multiply(g_n[t], q[:, None], out=pos)
        pos += p_bar[t]
        phi = np.asarray(measure(t, pos), dtype=float)
        zp = z_phi[t]
        np.add(phi, nu_phi[t], out=zp)
        zp -= level
        zq = z_q[t]
        np.add(q, nu_q[t], out=zq)
        u, ph, ps = runtime.step(t, zp, zq, sensor[t])
        u_cmd[t] = u
        p_hat[t] = ph
        p_std[t] = ps
        ua = u_app[t]
        np.multiply(u, command[t], out=ua)
        if umax is not None:
            np.clip(ua, -umax, umax, out=ua)
        if recorder is not None:
            msgs = {
                "/frontal_points/truth": {"p_tilde": truth[t], "x": tr_x[t], "y": tr_y[t]},
                "/frontal_points/reference": {
                    "p_bar_x": ref_x[t], "p_bar_y": ref_y[t], "g_n_x": gn_x[t],
                    "g_n_y": gn_y[t], "G": G[t], "level": level_row,
                },
                "/frontal_points/estimate": {"p_tilde_hat": p_hat[t], "p_tilde_std": p_std[t]},
                "/vehicles/state": {"x": pos[:, 0].copy(), "y": pos[:, 1].copy(),
                                    "q_tilde": q_tilde[t]},
                "/vehicles/measurement": {"z_phi": zp, "z_q": zq},
                "/network/sensor": {"delivered": sensor[t]},
                "/network/command": {"delivered": command[t]},
                "/controller/command": {"u_commanded": u_cmd[t], "u_applied": ua},
            }
            if want_field:
                fx, fy, fphi = scenario.field_snapshot(t)  # type: ignore[misc]
                msgs["/field"] = {"x": fx, "y": fy, "phi": fphi}
            write(t, msgs)
        if integrator:
            xq = xq + ua
            xq += w_q[t]
        else:
            xq = A_q @ xq + B_q @ ua + w_q[t]

    out = dict(
        p_tilde=truth, p_tilde_hat=p_hat, p_tilde_std=p_std, q_tilde=q_tilde,
        vehicle_xy=vehicle_xy, truth_xy=truth_xy, z_phi=z_phi, z_q=z_q,
        sensor_delivered=sensor, command_delivered=command, u_commanded=u_cmd,
        u_applied=u_app,
    )
    for v in out.values():
        if v.flags.writeable:
            v.setflags(write=False)
    return MissionResult(config=config, dt_s=scenario.dt_s, **out)


def chained_mass_scenario(
    cm: Any,
    *,
    instance: int,
    model: Any,
    local_model: Any,
    identification_rms: float,
    level: float | None = None,
    dt_s: float | None = None,
    snapshot_rows: int = 33,
    length_units: str = "1",
    scalar_name: str = "phi",
    scalar_units: str = "1",
) -> Scenario:
    """A :class:`Scenario` for one member of a chained-mass ensemble (§5.1).

    Duck-typed on ``recorders.ensembles.chained_mass``'s result: ``p_tilde`` (member, time,
    site), ``A_d``, ``C_d``, ``Q_d``, ``G`` (N,), ``site_x`` (N,) and optionally ``level`` and
    ``dt`` (used when ``level`` / ``dt_s`` are not given). The field is the linear ramp
    ``φ = Φ + G_j (y − p_j(t))`` along the line ``x = site_x[j]`` with ``ḡn = (0, 1)``, so the
    projector is ideal: ``p̄_j = (site_x[j], 0)`` and ``p̃_o = p``.
    """
    pt = cm.p_tilde
    if hasattr(pt, "sel") and "member" in getattr(pt, "dims", ()):
        truth = np.asarray(pt.sel(member=instance), dtype=float)
    else:
        truth = np.asarray(pt, dtype=float)[instance]
    t_steps, n = truth.shape
    g = np.abs(np.asarray(cm.G, dtype=float).reshape(n))
    site_x = np.asarray(cm.site_x, dtype=float).reshape(n)
    p_bar = np.zeros((t_steps, n, 2))
    p_bar[:, :, 0] = site_x
    g_n = np.zeros((t_steps, n, 2))
    g_n[:, :, 1] = 1.0
    lvl = float(getattr(cm, "level", 0.0) if level is None else level)
    if dt_s is None:
        dt_s = float(getattr(cm, "dt", 1.0))

    def measure(t: int, positions: np.ndarray) -> np.ndarray:
        return lvl + g * (positions[:, 1] - truth[t])

    half = 4.0 * float(np.nanstd(truth)) + 1e-9
    ys = np.linspace(-half, half, int(snapshot_rows))

    def field_snapshot(t: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return site_x, ys, lvl + g[None, :] * (ys[:, None] - truth[t][None, :])

    return Scenario(
        dataset="chained-mass",
        instance=int(instance),
        dt_s=float(dt_s),
        p_bar=p_bar,
        g_n=g_n,
        G=np.broadcast_to(g, (t_steps, n)),
        level=lvl,
        truth_p_tilde=truth,
        measure=measure,
        model=model,
        local_model=local_model,
        exact=(np.asarray(cm.A_d), np.asarray(cm.C_d), np.asarray(cm.Q_d)),
        identification_rms=float(identification_rms),
        length_units=length_units,
        scalar_name=scalar_name,
        scalar_units=scalar_units,
        field_snapshot=field_snapshot,
    )
