"""Export one mission log to a Rerun recording (``.rrd``), headless, for review.

Everything comes from the log (DESIGN.md), through :func:`pursuit_replay.scene.read_scene`: the
scene of the paper's Figs. 2 and 6 — the field φ_o, the true front φ_o = Φ, the reference front,
reference, true and estimated frontal points, the C2 lines along which each FP and vehicle moves
(§3.1, Fig. 2), the vehicles and the packets they lost (§6.1) — and the time series of Fig. 11:
p̃, p̃ˆ ± 2σ and p̃ˆ − p̃ per site.

Layout (entity paths). A ``Transform3D`` in Rerun applies to its entity **and every
descendant**, so the only transform above world-coordinate data is the world frame's own:

``/map/world`` (static ``Transform3D`` scale (1, −1, 1) when ``y_up``: Rerun's 2D views draw y
downward, rerun-io/rerun#1387, so this flip puts north up; the data underneath stay in the
log's coordinates)
    ``field``             φ_o snapshots, a ``DepthImage`` (light greyscale so the glyphs on top
                          stay readable; range fixed over the mission; NaN cells at the range
                          minimum), placed by its own static pixel → world ``Transform3D``. It is
                          a leaf: nothing in world coordinates lies under it.
    ``front/true``        the true front φ_o = Φ of each snapshot (``LineStrips2D``, contourpy)
    ``front/reference``   polyline through the reference FPs p̄_j
    ``reference``         p̄_j
    ``c2``                C2 lines: segments p̄_j ± L ḡn_j
    ``fp/true``           true FPs p_o,j (white, outlined by ``fp/true_outline``)
    ``fp/estimate``       estimated FPs p̄_j + ḡn_j p̃ˆ_j (gold)
    ``vehicles``          vehicles q_j, labelled with their site number, coloured by packet fate
                          (delivered: blue; sensor lost: orange "S✗"; command lost: red "C✗";
                          both: purple)
    ``trails``            the last ``trail`` positions of each vehicle, one colour per site
``/series/site{j}/{truth,estimate,upper,lower}`` p̃, p̃ˆ and p̃ˆ ± 2σ of site j (``Scalars``)
``/series/error/site{j}`` p̃ˆ − p̃ of site j
``/events``  ``TextLog`` of every step with a lost packet, and of a failed or cut mission
``/mission`` ``TextDocument`` with the configuration and status (static)

Timelines: ``mission_time`` (real time since the mission start: ``step · dt_s · time_unit_s``,
the default in the blueprint), ``step`` (sequence) and, where the log has a ``start_time``
(schema version 2), ``utc`` (timestamps). The blueprint opens the map framed on the front's
sector (:func:`pursuit_replay.scene.sector_bounds`), with the per-site series in tabs, the
errors of all sites and the events beside it.

One explicit :class:`rerun.RecordingStream` per export (never the global one), recorded into
memory and written to disk by this module, through a temporary file renamed into place, so a
failed write (disk full, file-size limit) raises :class:`OSError` and leaves nothing behind.
Every per-step entity goes through :meth:`rerun.RecordingStream.send_columns` (one call per
entity, partitioned by step); only static styling goes through ``log``.

The files are written with rerun-sdk 0.46 and open in the Rerun viewer 0.46 (``rerun FILE.rrd``
from the same wheel, or app.rerun.io at version 0.46).
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .errors import PursuitError
from .scene import Scene, read_scene

__all__ = ["ExportResult", "export_rrd", "recording_bytes", "build_blueprint", "write_output",
           "series_time_range", "series_value_range", "LEGEND_ROOM",
           "MAP_ORIGIN", "WORLD", "MAP_KEY", "SITE_PALETTE", "FATE_COLORS", "ENVIRONMENT_ERRNOS"]

MAP_ORIGIN = "/map"
WORLD = "/map/world"

#: vehicle colour by packet fate: delivered, sensor lost, command lost, both lost (RGBA)
FATE_COLORS = np.array([(31, 119, 180, 255), (255, 140, 0, 255), (214, 39, 40, 255),
                        (148, 60, 200, 255)], dtype=np.uint8)
#: one colour per site, none near a packet-fate colour nor another site's (CIE76 ΔE ≥ 25 in
#: CIELAB; ``tests/test_rerun_export.py`` checks it): tab10's green, brown, pink, olive and cyan,
#: then navy, magenta, lime, dark olive and light brown
SITE_PALETTE = np.array(
    [(44, 160, 44), (140, 86, 75), (227, 119, 194), (188, 189, 34), (23, 190, 207),
     (0, 0, 128), (200, 0, 150), (120, 220, 0), (110, 110, 0), (196, 156, 148)],
    dtype=np.uint8,
)


#: the map's colour key (its title)
MAP_KEY = ("vehicles: blue delivered, orange sensor lost, red command lost, purple both · "
           "○ true FP, gold estimate, grey p̄")


@dataclass(frozen=True)
class ExportResult:
    """What an export wrote."""

    path: Path
    steps: int
    n_sites: int
    field_frames: int
    status: str
    truncated: bool
    seconds: float


def build_blueprint(scene: Scene, *, y_up: bool = True):
    """The default blueprint: the map (framed on the front's sector) beside the time series."""
    import rerun.blueprint as rrb

    n = scene.n_sites
    x0, x1, y0, y1 = scene.sector
    y_range = [-y1, -y0] if y_up else [y0, y1]
    t0, t1 = series_time_range(scene)
    # the whole mission on the default timeline (mission_time), from its first to its last step
    whole = rrb.TimeRange(start=rrb.TimeRangeBoundary.absolute(seconds=t0),
                          end=rrb.TimeRangeBoundary.absolute(seconds=t1))
    series = dict(  # every step's data queried, whatever the cursor
        time_ranges=[rrb.VisibleTimeRange(tl, start=rrb.TimeRangeBoundary.infinite(),
                                          end=rrb.TimeRangeBoundary.infinite())
                     for tl in ("mission_time", "step", "utc")],
        plot_legend=rrb.Corner2D.RightTop,
    )
    site_views = [
        rrb.TimeSeriesView(name=f"site {j}", origin=f"/series/site{j}",
                           axis_x=rrb.TimeAxis(view_range=whole),
                           axis_y=rrb.ScalarAxis(range=series_value_range(scene, j)), **series)
        for j in range(n)
    ]
    controller = str(scene.config.get("controller", "mission"))
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial2DView(name=f"{controller}: map · {MAP_KEY}", origin=MAP_ORIGIN,
                              visual_bounds=rrb.VisualBounds2D(x_range=[x0, x1], y_range=y_range)),
            rrb.Vertical(
                rrb.Tabs(*site_views, name="per site: p̃, p̃ˆ ± 2σ"),
                # one line per site in its site's colour (as in its tab and its trail); a legend of
                # N entries would cover most of this short plot, so it has none
                rrb.TimeSeriesView(name="estimation error p̃ˆ − p̃, all sites (site colours)",
                                   origin="/series/error", axis_x=rrb.TimeAxis(view_range=whole),
                                   axis_y=rrb.ScalarAxis(range=series_value_range(scene, None)),
                                   **{**series, "plot_legend": rrb.PlotLegend(visible=False)}),
                rrb.Tabs(
                    rrb.TextLogView(name="events", origin="/events"),
                    rrb.TextDocumentView(name="configuration", origin="/mission"),
                ),
                row_shares=[3, 2, 1],
            ),
            column_shares=[3, 2],
        ),
        rrb.TimePanel(timeline="mission_time"),
        collapse_panels=True,
    )


def series_time_range(scene: Scene) -> tuple[float, float]:
    """``(first, last)`` mission time (s) of the time series, with 1 % of the span beyond the
    last step, so the mission's end is in view and off the plot's edge."""
    rows = np.flatnonzero(scene.has_truth & scene.has_estimate)
    times = scene.time_s[rows] if rows.size else scene.time_s
    t0, t1 = float(times[0]), float(times[-1])
    return t0, t1 + 0.01 * max(t1 - t0, 1e-9)


#: share of a plot's height left empty above the data for the legend (top right), per entry
LEGEND_ROOM = 0.12


def series_value_range(scene: Scene, site: int | None) -> tuple[float, float]:
    """The y range of a time-series view: all its values (site ``site``: p̃ and p̃ˆ ± 2σ; None:
    the errors of every site) with room above them for the legend's entries, so the legend in
    the top-right corner covers no data."""
    rows = np.flatnonzero(scene.has_truth & scene.has_estimate)
    hat, std, truth = scene.p_tilde_hat[rows], scene.p_tilde_std[rows], scene.p_tilde[rows]
    if site is None:  # the errors' plot: no legend
        values, entries = hat - truth, 0
    else:
        h, s = hat[:, site], std[:, site]
        values, entries = np.concatenate([truth[:, site], h + 2 * s, h - 2 * s]), 4
    values = values[np.isfinite(values)]
    lo, hi = (float(values.min()), float(values.max())) if values.size else (-1.0, 1.0)
    span = max(hi - lo, 1e-9)
    room = min(LEGEND_ROOM * entries, 1.2)  # legend height / data height, at most 1.2
    return lo - 0.03 * span, hi + max(room, 0.03) * span


def _recording_id(path: Path, config: dict[str, Any]) -> str:
    h = hashlib.sha1(json.dumps(config, sort_keys=True, default=str).encode())
    h.update(path.name.encode())
    return h.hexdigest()[:32]


def write_output(path: Path, chunks: Any) -> int:
    """Write ``chunks`` (bytes, or an iterable of bytes) to ``path``; the number of bytes.

    A regular file is written to a temporary name beside it and renamed into place, so a
    failure (disk full, a file-size limit) leaves neither a partial file nor the temporary one;
    an existing non-regular target (a device such as ``/dev/null``) is written in place.

    Raises
    ------
    PursuitError
        ``path`` is a directory or its folder does not exist.
    OSError
        The write failed (the environment: disk full, file too large, permission).
    """
    if isinstance(chunks, (bytes, bytearray, memoryview)):
        chunks = (chunks,)
    if path.is_dir():
        raise PursuitError(f"{path}: is a directory; give the file to write, e.g. {path / 'mission.rrd'}")
    parent = path.parent
    if not parent.is_dir():
        raise PursuitError(f"{path}: folder {parent} does not exist")
    if path.exists() and not path.is_file():  # a device or FIFO: write through
        n = 0
        with open(path, "wb") as f:
            for c in chunks:
                n += f.write(c)
        return n
    tmp = parent / f".{path.name}.{os.getpid()}.partial"
    n = 0
    try:
        with open(tmp, "xb") as f:
            for c in chunks:
                n += f.write(c)
        os.replace(tmp, path)
    except BaseException:
        try:
            tmp.unlink()
        except OSError:
            pass
        raise
    return n


def export_rrd(
    log_path: str | os.PathLike[str],
    rrd_path: str | os.PathLike[str],
    *,
    trail: int = 20,
    c2_half_length: float | None = None,
    y_up: bool = True,
    application_id: str = "pursuit_replay",
) -> ExportResult:
    """Export a mission log to a Rerun ``.rrd`` file.

    Parameters
    ----------
    log_path : path-like
        A mission log (pursuit_replay.schema). A truncated log exports what it holds.
    rrd_path : path-like
        The ``.rrd`` to write (replaced only once complete).
    trail : int, keyword-only
        Number of recent positions in each vehicle's trail.
    c2_half_length : float, optional, keyword-only
        Half length L of the drawn C2 segments; default :meth:`Scene.c2_half_length`.
    y_up : bool, keyword-only
        Flip the map so that y grows upward (see the module docstring).
    application_id : str, keyword-only

    Raises
    ------
    LogError
        The log cannot be read, or lacks the topics a map needs (``/frontal_points/reference``).
    PursuitError
        ``rrd_path`` is a directory, or its folder does not exist.
    OSError
        Writing failed (nothing is left at ``rrd_path``).
    """
    t0 = time.perf_counter()
    if isinstance(trail, bool) or not isinstance(trail, int) or trail < 1:
        raise ValueError(f"trail must be a positive integer, not {trail!r}")
    rrd_path = Path(rrd_path)
    if rrd_path.is_dir():
        raise PursuitError(f"{rrd_path}: is a directory; give the file to write, e.g. "
                           f"{rrd_path / 'mission.rrd'}")
    scene = read_scene(log_path)
    data = recording_bytes(scene, trail=trail, c2_half_length=c2_half_length, y_up=y_up,
                           application_id=application_id)
    write_output(rrd_path, data)
    return ExportResult(rrd_path, scene.n_steps, scene.n_sites,
                        0 if scene.field is None else int(scene.field.phi.shape[0]),
                        scene.status, scene.truncated, time.perf_counter() - t0)


def recording_bytes(scene: Scene, *, trail: int = 20, c2_half_length: float | None = None,
                    y_up: bool = True, application_id: str = "pursuit_replay") -> bytes:
    """The ``.rrd`` bytes of a scene (a recording with its default blueprint)."""
    import rerun as rr

    cfg = scene.config
    n, T = scene.n_sites, scene.n_steps
    rec = rr.RecordingStream(application_id, recording_id=_recording_id(scene.path, cfg),
                             make_default=False, make_thread_default=False, send_properties=False)
    mem = rec.memory_recording()
    rec.send_blueprint(build_blueprint(scene, y_up=y_up), make_active=False, make_default=True)
    rec.send_recording_name(f"{scene.title} — {scene.path.name}")

    def index(rows: np.ndarray | slice = slice(None)) -> list:
        idx = [rr.TimeColumn("step", sequence=scene.steps[rows]),
               rr.TimeColumn("mission_time", duration=scene.time_s[rows])]
        if scene.utc_ns is not None:
            idx.append(rr.TimeColumn("utc", timestamp=scene.utc_ns[rows].astype("datetime64[ns]")))
        return idx

    def static(entity: str, *archetypes: Any) -> None:
        rec.log(entity, *archetypes, static=True)

    # ---- static: configuration, world frame -------------------------------------------------
    doc = [f"# {scene.title}", "", f"log: `{scene.path.name}`  ", f"status: **{scene.status}**"
           + (f" — {scene.error}" if scene.error else ""), "", "| key | value |", "|---|---|"]
    doc += [f"| {k} | `{json.dumps(v)}` |" for k, v in sorted(cfg.items())]
    static("/mission", rr.TextDocument("\n".join(doc), media_type=rr.MediaType.MARKDOWN))
    if y_up:
        static(WORLD, rr.Transform3D(scale=[1.0, -1.0, 1.0]))

    # ---- field and the true front -----------------------------------------------------------
    fld = scene.field
    if fld is not None:
        phi = fld.phi.astype(np.float32)
        finite = np.isfinite(phi)
        lo, hi = (float(phi[finite].min()), float(phi[finite].max())) if finite.any() else (0.0, 1.0)
        if hi <= lo:
            hi = lo + 1.0
        if not finite.all():
            phi = np.where(finite, phi, np.float32(lo))
        F, ny, nx = phi.shape
        dx, dy = fld.cell
        # greyscale from 60 % to white: the field reads as a light background
        static(f"{WORLD}/field",
               rr.Transform3D(translation=[fld.x[0] - dx / 2, fld.y[0] - dy / 2, 0.0],
                              scale=[dx, dy, 1.0]),
               rr.DepthImage.from_fields(
                   format=rr.components.ImageFormat(width=nx, height=ny, channel_datatype="F32"),
                   colormap=rr.components.Colormap.Grayscale,
                   depth_range=[lo - 1.5 * (hi - lo), hi], meter=1.0, draw_order=-10.0))
        rec.send_columns(f"{WORLD}/field", indexes=index(fld.rows),
                         columns=rr.DepthImage.columns(buffer=phi.reshape(F, -1).view(np.uint8)))
        strips = [ln for frame in fld.contours for ln in frame]
        counts = [len(frame) for frame in fld.contours]
        static(f"{WORLD}/front/true",
               rr.LineStrips2D.from_fields(colors=[(20, 20, 90, 255)], radii=[-1.5], draw_order=5.0))
        rec.send_columns(f"{WORLD}/front/true", indexes=index(fld.rows),
                         columns=rr.LineStrips2D.columns(strips=strips).partition(counts))

    # ---- reference front, reference FPs, C2 lines ---------------------------------------------
    p_bar, g_n = scene.p_bar, scene.g_n
    static(f"{WORLD}/front/reference",
           rr.LineStrips2D.from_fields(colors=[(90, 90, 90, 200)], radii=[-0.75], draw_order=6.0))
    rec.send_columns(f"{WORLD}/front/reference", indexes=index(),
                     columns=rr.LineStrips2D.columns(strips=np.ascontiguousarray(p_bar)).partition([1] * T))
    static(f"{WORLD}/reference",
           rr.Points2D.from_fields(colors=[(70, 70, 70, 255)], radii=[-2.5], draw_order=30.0))
    rec.send_columns(f"{WORLD}/reference", indexes=index(),
                     columns=rr.Points2D.columns(positions=p_bar.reshape(-1, 2)).partition([n] * T))
    L = c2_half_length if c2_half_length is not None else scene.c2_half_length()
    seg = np.stack([p_bar - L * g_n, p_bar + L * g_n], axis=2)  # (T, N, 2, 2)
    static(f"{WORLD}/c2",
           rr.LineStrips2D.from_fields(colors=[(110, 110, 110, 170)], radii=[-1.0], draw_order=7.0))
    rec.send_columns(f"{WORLD}/c2", indexes=index(),
                     columns=rr.LineStrips2D.columns(strips=seg.reshape(T * n, 2, 2)).partition([n] * T))

    # ---- frontal points ----------------------------------------------------------------------
    rows = np.flatnonzero(scene.has_truth)
    if rows.size:
        pos = scene.p_true[rows].reshape(-1, 2)
        static(f"{WORLD}/fp/true",
               rr.Points2D.from_fields(colors=[(255, 255, 255, 255)], radii=[-4.5], draw_order=40.0))
        static(f"{WORLD}/fp/true_outline",
               rr.Points2D.from_fields(colors=[(0, 0, 0, 255)], radii=[-6.0], draw_order=39.0))
        for ent in ("fp/true", "fp/true_outline"):
            rec.send_columns(f"{WORLD}/{ent}", indexes=index(rows),
                             columns=rr.Points2D.columns(positions=pos).partition([n] * rows.size))
    rows = np.flatnonzero(scene.has_estimate)
    if rows.size:
        static(f"{WORLD}/fp/estimate",
               rr.Points2D.from_fields(colors=[(240, 180, 0, 255)], radii=[-3.5], draw_order=45.0))
        rec.send_columns(f"{WORLD}/fp/estimate", indexes=index(rows),
                         columns=rr.Points2D.columns(positions=scene.p_est[rows].reshape(-1, 2))
                         .partition([n] * rows.size))

    # ---- vehicles, trails, dropped packets ---------------------------------------------------
    rows = np.flatnonzero(scene.has_vehicles)
    if rows.size:
        q = scene.q[rows]
        Tv = rows.size
        ls, lc = scene.lost_sensor[rows], scene.lost_command[rows]
        fate = ls.astype(int) + 2 * lc.astype(int)
        # short labels (the site number) stay apart at the sector's scale; the fate is the colour
        # (the map's title is its key) and the events log spells it out
        labels = [str(j) for j in range(n)] * Tv
        static(f"{WORLD}/vehicles", rr.Points2D.from_fields(radii=[-5.0], draw_order=50.0))
        rec.send_columns(f"{WORLD}/vehicles", indexes=index(rows),
                         columns=rr.Points2D.columns(positions=q.reshape(-1, 2),
                                                     colors=FATE_COLORS[fate].reshape(-1, 4),
                                                     labels=labels).partition([n] * Tv))
        # trail of vehicle j at step t: q[t-K+1 .. t, j], the first point repeated before
        # step K-1 so that every strip has K points (one (T·N, K, 2) array: rerun's fast path)
        k = min(trail, Tv)
        back = np.maximum(np.arange(Tv)[:, None] - (k - 1) + np.arange(k)[None, :], 0)  # (T, K)
        strips = np.ascontiguousarray(q[back].transpose(0, 2, 1, 3).reshape(Tv * n, k, 2))
        static(f"{WORLD}/trails",
               rr.LineStrips2D.from_fields(colors=[tuple(c) + (220,) for c in SITE_PALETTE[np.arange(n) % len(SITE_PALETTE)]],
                                           radii=[-1.25], draw_order=20.0))
        rec.send_columns(f"{WORLD}/trails", indexes=index(rows),
                         columns=rr.LineStrips2D.columns(strips=strips).partition([n] * Tv))
        ev = np.flatnonzero(ls.any(1) | lc.any(1))
        if ev.size:
            texts = [_event_text(ls[t], lc[t]) for t in ev]
            rec.send_columns("/events", indexes=index(rows[ev]),
                             columns=rr.TextLog.columns(text=texts, level=["WARN"] * len(texts)))
    if scene.truncated or scene.status != "complete":
        msg = ("log truncated: the file was cut before its footer; this recording holds the "
               "complete steps before the cut" if scene.truncated
               else f"mission {scene.status}: {scene.error or 'no mission_status record'}")
        last = T - 1
        rec.set_time("step", sequence=int(scene.steps[last]))
        rec.set_time("mission_time", duration=float(scene.time_s[last]))
        rec.log("/events", rr.TextLog(msg, level="ERROR"))

    # ---- time series -------------------------------------------------------------------------
    rows = np.flatnonzero(scene.has_truth & scene.has_estimate)
    if rows.size:
        idx = index(rows)
        truth, hat, std = scene.p_tilde[rows], scene.p_tilde_hat[rows], scene.p_tilde_std[rows]
        for j in range(n):
            c = tuple(int(v) for v in SITE_PALETTE[j % len(SITE_PALETTE)])
            band = tuple(int(v) for v in (np.asarray(c) * 0.45 + 255 * 0.55))
            for ent, values, color, width, name in (
                (f"/series/site{j}/truth", truth[:, j], (0, 0, 0), 2.0, f"p̃ true, site {j}"),
                (f"/series/site{j}/estimate", hat[:, j], c, 2.0, f"p̃ˆ estimate, site {j}"),
                (f"/series/site{j}/upper", hat[:, j] + 2 * std[:, j], band, 1.0, "p̃ˆ + 2σ"),
                (f"/series/site{j}/lower", hat[:, j] - 2 * std[:, j], band, 1.0, "p̃ˆ − 2σ"),
                (f"/series/error/site{j}", hat[:, j] - truth[:, j], c, 1.25, f"error p̃ˆ − p̃, site {j}"),
            ):
                static(ent, rr.SeriesLines(colors=[color], widths=[width], names=[name]))
                rec.send_columns(ent, indexes=idx, columns=rr.Scalars.columns(scalars=values))
    rec.flush()
    data = mem.drain_as_bytes()
    rec.disconnect()
    return bytes(data)


def _event_text(lost_s: np.ndarray, lost_c: np.ndarray) -> str:
    parts = []
    if lost_s.any():
        parts.append("sensor packet lost from vehicle(s) " + ", ".join(map(str, np.flatnonzero(lost_s))))
    if lost_c.any():
        parts.append("command packet lost to vehicle(s) " + ", ".join(map(str, np.flatnonzero(lost_c))))
    return "; ".join(parts)


#: errno values of a write that failed because of the environment (exit 1), not the input
ENVIRONMENT_ERRNOS = frozenset({errno.ENOSPC, errno.EFBIG, errno.EDQUOT, errno.EACCES, errno.EPERM,
                                errno.EROFS, errno.EIO})
