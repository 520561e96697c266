"""The mission scene both exporters draw: one log's arrays, aligned by step (paper Figs. 2, 6, 11).

A log holds, per step, the reference frontal points p̄_j with their unit gradients ḡn_j (§3.1),
the true FPs p_o,j and perturbations p̃_o,j, the estimate p̃ˆ_j and its standard deviation, the
vehicles q_j and q̃_j, the fate of every sensor and command packet (§6.1), and optionally a
snapshot of the field φ_o. :func:`read_scene` reads them with :func:`pursuit_replay.replay.open_log`
and aligns every topic on the steps of ``/frontal_points/reference`` **by the ``step`` each
message carries** (never by log time, never by position): a step a topic lacks is NaN (not lost,
for packets). It also derives what a picture needs and the log does not state:

* the estimated FPs p̄_j + ḡn_j p̃ˆ_j;
* the true front φ_o = Φ of each field snapshot (contourpy), in world coordinates;
* the front's sector — the box the map opens on — holding every reference, true and estimated
  FP and every vehicle of the whole mission with a margin (where the pursuit is, not the whole
  basin nor the whole contour, which may run across the basin);
* the time of each step: mission time ``step · dt_s · time_unit_s`` in seconds, and UTC where the
  configuration has a ``start_time`` (schema version 2).

The Rerun exporter (:mod:`pursuit_replay.rerun_export`) and the Foxglove exporter
(:mod:`pursuit_replay.foxglove_export`) both draw this one object, so they agree by construction.
"""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from . import schema
from .errors import LogError

__all__ = ["Scene", "Field", "read_scene", "front_contours", "sector_bounds"]


@dataclass(frozen=True)
class Field:
    """The ``/field`` snapshots: ``phi`` (F, ny, nx) on axes ``x`` (nx,), ``y`` (ny,); ``rows``
    (F,) indexes the scene's steps each snapshot belongs to; ``contours[k]`` the level-Φ lines of
    snapshot k (a list of (n, 2) arrays in world coordinates)."""

    x: np.ndarray
    y: np.ndarray
    phi: np.ndarray
    rows: np.ndarray
    contours: tuple[tuple[np.ndarray, ...], ...]
    level: float

    @property
    def cell(self) -> tuple[float, float]:
        """Grid spacing (dx, dy)."""
        dx = float(self.x[-1] - self.x[0]) / max(self.x.size - 1, 1)
        dy = float(self.y[-1] - self.y[0]) / max(self.y.size - 1, 1)
        return dx, dy


@dataclass(frozen=True)
class Scene:
    """One mission, aligned on ``steps`` (T,). Positions are (T, N, 2) in the log's x, y."""

    path: Path
    config: dict[str, Any]
    status: str
    error: str | None
    truncated: bool
    steps: np.ndarray
    time_s: np.ndarray
    utc_ns: np.ndarray | None
    p_bar: np.ndarray
    g_n: np.ndarray
    level: np.ndarray
    p_true: np.ndarray
    p_tilde: np.ndarray
    p_est: np.ndarray
    p_tilde_hat: np.ndarray
    p_tilde_std: np.ndarray
    q: np.ndarray
    q_tilde: np.ndarray
    lost_sensor: np.ndarray
    lost_command: np.ndarray
    #: (T,) masks: the steps each topic holds (a truncated log may end mid-step)
    has_truth: np.ndarray
    has_estimate: np.ndarray
    has_vehicles: np.ndarray
    field: Field | None
    sector: tuple[float, float, float, float]

    @property
    def n_sites(self) -> int:
        return int(self.p_bar.shape[1])

    @property
    def n_steps(self) -> int:
        return int(self.steps.size)

    @property
    def title(self) -> str:
        c = self.config
        return f"{c.get('dataset', '?')} / {c.get('controller', '?')} / instance {c.get('instance', '?')}"

    def c2_half_length(self) -> float:
        """Half length L of a drawn C2 segment: 1.5 × the largest |p̃|, |p̃ˆ|, |q̃| (else 5 % of
        the sector)."""
        amps = [np.nanmax(np.abs(a)) for a in (self.p_tilde, self.p_tilde_hat, self.q_tilde)
                if np.isfinite(a).any()]
        amp = max(amps) if amps else 0.0
        if amp > 0:
            return 1.5 * float(amp)
        x0, x1, y0, y1 = self.sector
        return 0.05 * ((x1 - x0) + (y1 - y0))


def _aligned(ds: Any, steps: np.ndarray, names: tuple[str, ...], n: int,
             fill: float | bool = np.nan) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Per-site variables of a topic's dataset on ``steps`` (by step value), and the (T,) mask
    of the steps the topic holds."""
    dtype = bool if isinstance(fill, bool) else float
    out = {k: np.full((steps.size, n), fill, dtype) for k in names}
    mask = np.zeros(steps.size, bool)
    if ds is None or ds["step"].size == 0:
        return out, mask
    have = np.asarray(ds["step"], np.int64)
    _, i_s, i_d = np.intersect1d(steps, have, return_indices=True)
    for k in names:
        out[k][i_s] = np.asarray(ds[k])[i_d]
    mask[i_s] = True
    return out, mask


def front_contours(x: np.ndarray, y: np.ndarray, phi: np.ndarray, level: float
                   ) -> tuple[tuple[np.ndarray, ...], ...]:
    """The level-Φ lines of each snapshot ``phi[k]`` (contourpy's serial algorithm, as
    ``contourpy.contour_generator`` makes it by default; NaN cells masked).

    The generator class is built directly with the grid's coordinates made once, since
    :func:`contourpy.contour_generator` would rebuild them and mask every frame again (two
    thirds of the time of 176 frames of 64 × 128).
    """
    import contourpy

    x, y = np.asarray(x, float), np.asarray(y, float)
    if phi.shape[0] == 0:
        return ()
    if x.ndim != 1 or y.ndim != 1 or phi.shape[1:] != (y.size, x.size):
        raise ValueError(f"phi has shape {phi.shape}; expected (F, {y.size}, {x.size})")
    xx, yy = np.meshgrid(x, y)
    options = dict(corner_mask=True, line_type=contourpy.LineType.Separate,
                   fill_type=contourpy.FillType.OuterOffset, quad_as_tri=False,
                   z_interp=contourpy.ZInterp.Linear, x_chunk_size=0, y_chunk_size=0)
    out = []
    for frame in np.asarray(phi, np.float64):
        finite = np.isfinite(frame)
        mask = None if finite.all() else ~finite
        gen = contourpy.SerialContourGenerator(xx, yy, frame, mask, **options)
        out.append(tuple(np.asarray(ln, float) for ln in gen.lines(level) if len(ln) > 1))
    return tuple(out)


def sector_bounds(*clouds: np.ndarray, pad: float = 0.15) -> tuple[float, float, float, float]:
    """``(xmin, xmax, ymin, ymax)`` holding every finite point of ``clouds`` (each (..., 2)),
    padded by ``pad`` of the larger side on every side."""
    pts = np.concatenate([np.asarray(c, float).reshape(-1, 2) for c in clouds])
    pts = pts[np.isfinite(pts).all(axis=1)]
    if pts.size == 0:
        return (-1.0, 1.0, -1.0, 1.0)
    (x0, y0), (x1, y1) = pts.min(axis=0), pts.max(axis=0)
    side = max(x1 - x0, y1 - y0, 1e-9)
    m = pad * side
    return (float(x0 - m), float(x1 + m), float(y0 - m), float(y1 + m))


def read_scene(log_path: str | os.PathLike[str]) -> Scene:
    """Read a mission log into a :class:`Scene` (a truncated log gives what it holds).

    Raises
    ------
    LogError
        The log cannot be read, or has no ``/frontal_points/reference`` messages (nothing to
        draw a map from).
    """
    from .replay import open_log

    path = Path(log_path)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a truncated log warns; the scene says so itself
        log = open_log(path)  # every topic decoded and checked, the model attachment too

    def topic(name: str) -> dict[str, np.ndarray] | None:  # the checked arrays, no xarray
        return log._arrays.get(name) if name in log.topics else None

    ref = topic("/frontal_points/reference")
    if ref is None or ref["step"].size == 0:
        raise LogError(f"{path}: no /frontal_points/reference messages; nothing to draw a map from")
    cfg = dict(log.config)
    try:
        n = int(log.n_sites)
    except (TypeError, ValueError):
        n = int(ref["p_bar_x"].shape[1])
    steps = np.asarray(ref["step"], np.int64)
    order = np.argsort(steps, kind="stable")
    steps = steps[order]
    r = {k: np.asarray(ref[k], float)[order] for k in ("p_bar_x", "p_bar_y", "g_n_x", "g_n_y", "level")}
    p_bar = np.stack([r["p_bar_x"], r["p_bar_y"]], -1)
    g_n = np.stack([r["g_n_x"], r["g_n_y"]], -1)
    tr, has_truth = _aligned(topic("/frontal_points/truth"), steps, ("p_tilde", "x", "y"), n)
    es, has_est = _aligned(topic("/frontal_points/estimate"), steps, ("p_tilde_hat", "p_tilde_std"), n)
    vs, has_veh = _aligned(topic("/vehicles/state"), steps, ("x", "y", "q_tilde"), n)
    sn, _ = _aligned(topic("/network/sensor"), steps, ("delivered",), n, fill=True)
    cm, _ = _aligned(topic("/network/command"), steps, ("delivered",), n, fill=True)
    p_true = np.stack([tr["x"], tr["y"]], -1)
    p_est = p_bar + g_n * es["p_tilde_hat"][..., None]
    q = np.stack([vs["x"], vs["y"]], -1)

    try:
        dt_s = float(cfg.get("dt_s", 1.0))
        origin_ns, unit_s = schema.time_origin(cfg)
    except (TypeError, ValueError) as exc:
        raise LogError(f"{path}: {exc}") from None
    time_s = steps * dt_s * unit_s
    utc_ns = None
    if cfg.get("start_time") is not None:
        utc_ns = np.asarray([schema.step_to_ns(int(s), dt_s, origin_ns=origin_ns, time_unit_s=unit_s)
                             for s in steps], np.int64)

    field = None
    fd = topic("/field")
    if fd is not None and fd["step"].size:
        fsteps = np.asarray(fd["step"], np.int64)
        keep = np.isin(fsteps, steps)
        x, y = np.asarray(fd["x"], float), np.asarray(fd["y"], float)
        phi = np.asarray(fd["phi"], float).reshape(fsteps.size, y.size, x.size)[keep]
        rows = np.searchsorted(steps, fsteps[keep])
        lv = r["level"][np.isfinite(r["level"])]
        level = float(np.mean(lv)) if lv.size else float(cfg.get("level", 0.0) or 0.0)
        field = Field(x, y, phi, rows, front_contours(x, y, phi, level), level)

    # the front's sector: every FP (reference, true, estimated) and vehicle of the mission
    sector = sector_bounds(p_bar, p_true, p_est, q)
    status = "truncated" if log.truncated else str(log.status)
    return Scene(
        path=path, config=cfg, status=status, error=log.error, truncated=bool(log.truncated),
        steps=steps, time_s=time_s, utc_ns=utc_ns, p_bar=p_bar, g_n=g_n, level=r["level"],
        p_true=p_true, p_tilde=tr["p_tilde"], p_est=p_est, p_tilde_hat=es["p_tilde_hat"],
        p_tilde_std=es["p_tilde_std"], q=q, q_tilde=vs["q_tilde"],
        lost_sensor=~sn["delivered"], lost_command=~cm["delivered"], has_truth=has_truth,
        has_estimate=has_est, has_vehicles=has_veh, field=field, sector=sector,
    )
