"""Export one mission log to Foxglove's well-known schemas (MCAP, protobuf), and serve it live.

Foxglove's 3D, Map, Plot and Log panels understand only its well-known message schemas; a
mission log's own JSON channels give Raw Messages and Plot panels and nothing spatial. This
module draws the scene of :mod:`pursuit_replay.scene` (the paper's Figs. 2, 6 and 11: field,
true and reference fronts, reference/true/estimated FPs, C2 lines (§3.1), vehicles with trails
and the packets they lost (§6.1), p̃, p̃ˆ and p̃ˆ − p̃ per site) with the official ``foxglove-sdk``:

``/scene``            ``foxglove.SceneUpdate`` in frame ``world`` (the log's x, y; z = 0), per
                      step: entities ``vehicles`` (spheres coloured by packet fate: blue
                      delivered, orange sensor lost, red command lost, purple both, and their
                      site numbers), ``fp_true`` (white), ``fp_estimate`` (gold), ``reference``
                      (grey p̄ and the reference front), ``c2`` (the C2 segments), ``trails`` and
                      ``front`` (the true front φ_o = Φ, where the log has a field)
``/field``            ``foxglove.Grid`` of φ_o (field ``phi``, float32), where the log has one
``/geo/vehicle{j}``   ``foxglove.LocationFix`` of vehicle j, where the configuration has a
                      ``geo_origin`` (a geo-referenced dataset: the Kuroshio-like front, CF
                      ensembles with lon/lat)
``/geo/fp_true{j}``   ``foxglove.LocationFix`` of true FP j, likewise
``/series``           JSON per step: ``p_tilde``, ``p_tilde_hat``, ``p_tilde_std``, ``error``
                      arrays over the sites (Plot panel: ``/series.error[3]``)
``/events``           ``foxglove.Log``: every step with a lost packet, and a failed or cut mission

Message log times are the log's real times (its ``start_time`` plus mission time, schema
version 2; mission time from 0 for a version-1 log). :func:`export_foxglove` writes the file and a
layout (``*.layout.json``, import it in Foxglove: Layouts → Import) beside it;
:func:`serve_foxglove` replays the same messages live over Foxglove's WebSocket protocol on a
loopback port at a chosen speed.
"""

from __future__ import annotations

import io
import json
import math
import os
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np
import orjson

from .errors import PursuitError
from .rerun_export import FATE_COLORS, SITE_PALETTE, write_output
from .scene import Scene, read_scene

__all__ = ["FoxgloveResult", "export_foxglove", "serve_foxglove", "foxglove_layout",
           "layout_path", "geo_of", "EARTH_RADIUS_KM"]

#: radius of the equirectangular projection a ``geo_origin`` refers to (km)
EARTH_RADIUS_KM = 6371.0088  # IUGG mean radius, as the CF loader projects with
FRAME = "world"


@dataclass(frozen=True)
class FoxgloveResult:
    """What :func:`export_foxglove` wrote."""

    path: Path
    layout: Path
    steps: int
    n_sites: int
    field_frames: int
    geo: bool
    status: str
    seconds: float


def layout_path(path: Path) -> Path:
    """``MISSION.foxglove.mcap`` → ``MISSION.foxglove.layout.json`` (any ``.mcap``: the same)."""
    name = path.name[:-5] if path.name.endswith(".mcap") else path.name
    return path.with_name(name + ".layout.json")


def geo_of(xy: np.ndarray, origin: dict[str, float]) -> tuple[np.ndarray, np.ndarray]:
    """(lat, lon) in degrees of points ``xy`` (..., 2) in km east/north of ``origin``."""
    lat = origin["lat"] + np.degrees(xy[..., 1] / EARTH_RADIUS_KM)
    lon = origin["lon"] + np.degrees(xy[..., 0] / (EARTH_RADIUS_KM * math.cos(math.radians(origin["lat0"]))))
    return lat, lon


def _geo_origin(cfg: dict[str, Any]) -> dict[str, float] | None:
    g = cfg.get("geo_origin")
    if not isinstance(g, dict):
        return None
    try:
        out = {k: float(g[k]) for k in ("lat", "lon", "lat0")}
    except (KeyError, TypeError, ValueError):
        return None
    return out if all(math.isfinite(v) for v in out.values()) else None


def _stamp_ns(scene: Scene) -> np.ndarray:
    if scene.utc_ns is not None:
        return scene.utc_ns
    return np.round(scene.time_s * 1e9).astype(np.int64)


def _messages(scene: Scene, *, trail: int = 20) -> Iterator[tuple[str, Any, int]]:
    """``(topic, message, log_time_ns)`` of the whole mission, in time order."""
    import foxglove.messages as fm

    n = scene.n_sites
    stamps = _stamp_ns(scene)
    x0, x1, y0, y1 = scene.sector
    side = max(x1 - x0, y1 - y0)
    r_vehicle, r_fp, r_ref = 0.018 * side, 0.013 * side, 0.008 * side
    thin, thick = 0.002 * side, 0.004 * side
    L = scene.c2_half_length()

    def color(rgb: Any, a: float = 1.0) -> Any:
        return fm.Color(r=rgb[0] / 255, g=rgb[1] / 255, b=rgb[2] / 255, a=a)

    def pose(x: float, y: float, z: float = 0.0) -> Any:
        return fm.Pose(position=fm.Vector3(x=float(x), y=float(y), z=float(z)),
                       orientation=fm.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0))

    Point3 = fm.Point3

    def finite(points: np.ndarray) -> list[list[float]]:
        pts = np.asarray(points, float).reshape(-1, 2)
        return pts[np.isfinite(pts).all(axis=1)].tolist()

    def spheres(points: np.ndarray, size: float, colors: list[Any], z: float) -> list[Any]:
        ok = np.isfinite(points).all(axis=1)
        sz = fm.Vector3(x=size, y=size, z=size)
        return [fm.SpherePrimitive(pose=pose(p[0], p[1], z), size=sz, color=c)
                for p, c, good in zip(points.tolist(), colors, ok.tolist()) if good]

    def pts3(points: np.ndarray, z: float) -> list[Any]:
        return [Point3(x=x, y=y, z=z) for x, y in finite(points)]

    fate_colors = [color(c[:3]) for c in FATE_COLORS]
    site_colors = [color(c, 0.85) for c in SITE_PALETTE[np.arange(n) % 10]]
    white, gold, grey = color((255, 255, 255)), color((240, 180, 0)), color((70, 70, 70))
    front_c, black = color((20, 20, 90)), color((0, 0, 0))
    strip, segs = fm.LinePrimitiveLineType.LineStrip, fm.LinePrimitiveLineType.LineList
    geo = _geo_origin(scene.config)
    fld = scene.field
    field_at = {} if fld is None else {int(r): k for k, r in enumerate(fld.rows)}
    if fld is not None:
        dx, dy = fld.cell
        grid_fields = [fm.PackedElementField(name="phi", offset=0, type=fm.PackedElementFieldNumericType.Float32)]
        phi32 = fld.phi.astype(np.float32)
    vrows = np.flatnonzero(scene.has_vehicles)
    for t in range(scene.n_steps):
        ns = int(stamps[t])
        ts = fm.Timestamp(ns // 1_000_000_000, ns % 1_000_000_000)
        ents = []

        def entity(eid: str, **prims: Any) -> None:
            ents.append(fm.SceneEntity(timestamp=ts, frame_id=FRAME, id=eid, **prims))

        if t in field_at:
            lines = fld.contours[field_at[t]]
            entity("front", lines=[fm.LinePrimitive(type=strip, thickness=thick, color=front_c,
                                                    points=pts3(ln, 0.01)) for ln in lines])
        seg = np.stack([scene.p_bar[t] - L * scene.g_n[t], scene.p_bar[t] + L * scene.g_n[t]], 1)
        entity("c2", lines=[fm.LinePrimitive(type=segs, thickness=thin, color=color((110, 110, 110), 0.7),
                                             points=pts3(seg, 0.02))])
        entity("reference", spheres=spheres(scene.p_bar[t], r_ref, [grey] * n, 0.03),
               lines=[fm.LinePrimitive(type=strip, thickness=thin, color=color((90, 90, 90), 0.8),
                                       points=pts3(scene.p_bar[t], 0.03))])
        if scene.has_truth[t]:
            entity("fp_true", spheres=spheres(scene.p_true[t], r_fp, [white] * n, 0.05))
        if scene.has_estimate[t]:
            entity("fp_estimate", spheres=spheres(scene.p_est[t], r_fp * 0.8, [gold] * n, 0.06))
        if scene.has_vehicles[t]:
            fate = scene.lost_sensor[t].astype(int) + 2 * scene.lost_command[t].astype(int)
            q = scene.q[t]
            entity("vehicles", spheres=spheres(q, r_vehicle, [fate_colors[f] for f in fate], 0.08),
                   texts=[fm.TextPrimitive(pose=pose(p[0] + r_vehicle, p[1] + r_vehicle, 0.1), billboard=True,
                                           font_size=14.0, scale_invariant=True, color=black,
                                           text=str(j)) for j, p in enumerate(q.tolist())
                          if math.isfinite(p[0]) and math.isfinite(p[1])])
            k = int(np.searchsorted(vrows, t))
            back = vrows[max(0, k - trail + 1): k + 1]
            entity("trails", lines=[fm.LinePrimitive(type=strip, thickness=thin, color=site_colors[j],
                                                     points=pts3(scene.q[back, j], 0.04))
                                    for j in range(n)])
        yield "/scene", fm.SceneUpdate(entities=ents), ns
        if t in field_at:
            k = field_at[t]
            yield "/field", fm.Grid(timestamp=ts, frame_id=FRAME, pose=pose(fld.x[0] - dx / 2, fld.y[0] - dy / 2),
                                    column_count=int(fld.x.size), cell_size=fm.Vector2(x=dx, y=dy),
                                    row_stride=4 * int(fld.x.size), cell_stride=4, fields=grid_fields,
                                    data=phi32[k].tobytes()), ns
        if geo is not None:
            for name, pts, ok in (("vehicle", scene.q[t], scene.has_vehicles[t]),
                                  ("fp_true", scene.p_true[t], scene.has_truth[t])):
                if not ok:
                    continue
                lat, lon = geo_of(pts, geo)
                for j in range(n):
                    if np.isfinite(lat[j]) and np.isfinite(lon[j]):
                        c = (fate_colors[int(scene.lost_sensor[t, j]) + 2 * int(scene.lost_command[t, j])]
                             if name == "vehicle" else white)
                        yield f"/geo/{name}{j}", fm.LocationFix(timestamp=ts, frame_id=FRAME,
                                                                latitude=float(lat[j]), longitude=float(lon[j]),
                                                                color=c), ns
        if scene.has_truth[t] and scene.has_estimate[t]:
            yield "/series", orjson.dumps({  # pre-encoded JSON (NaN as null)
                "step": int(scene.steps[t]), "time_s": float(scene.time_s[t]),
                "p_tilde": _plain(scene.p_tilde[t]), "p_tilde_hat": _plain(scene.p_tilde_hat[t]),
                "p_tilde_std": _plain(scene.p_tilde_std[t]),
                "error": _plain(scene.p_tilde_hat[t] - scene.p_tilde[t]),
            }), ns
        ls, lc = scene.lost_sensor[t], scene.lost_command[t]
        if scene.has_vehicles[t] and (ls.any() or lc.any()):
            from .rerun_export import _event_text

            yield "/events", fm.Log(timestamp=ts, level=fm.LogLevel.Warning, name="network",
                                    message=f"step {int(scene.steps[t])}: {_event_text(ls, lc)}"), ns
    if scene.truncated or scene.status != "complete":
        ns = int(stamps[-1])
        msg = ("log truncated: the file was cut before its footer; the export holds the complete "
               "steps before the cut" if scene.truncated
               else f"mission {scene.status}: {scene.error or 'no mission_status record'}")
        yield "/events", fm.Log(timestamp=fm.Timestamp(ns // 1_000_000_000, ns % 1_000_000_000),
                                level=fm.LogLevel.Error, name="mission", message=msg), ns


def _plain(a: np.ndarray) -> list[float | None]:
    return [float(v) if math.isfinite(v) else None for v in np.asarray(a, float)]


_SERIES_SCHEMA = {
    "type": "object",
    "title": "pursuit_replay.SiteSeries",
    "properties": {
        "step": {"type": "integer"}, "time_s": {"type": "number"},
        **{k: {"type": "array", "items": {"type": ["number", "null"]}}
           for k in ("p_tilde", "p_tilde_hat", "p_tilde_std", "error")},
    },
}


def _channels(scene: Scene, context: Any) -> dict[str, Any]:
    import foxglove
    from foxglove.channels import GridChannel, LocationFixChannel, LogChannel, SceneUpdateChannel

    ch: dict[str, Any] = {
        "/scene": SceneUpdateChannel("/scene", context=context),
        "/series": foxglove.Channel("/series", schema=_SERIES_SCHEMA, message_encoding="json",
                                    context=context),
        "/events": LogChannel("/events", context=context),
    }
    if scene.field is not None:
        ch["/field"] = GridChannel("/field", context=context)
    if _geo_origin(scene.config) is not None:
        for j in range(scene.n_sites):
            ch[f"/geo/vehicle{j}"] = LocationFixChannel(f"/geo/vehicle{j}", context=context)
            ch[f"/geo/fp_true{j}"] = LocationFixChannel(f"/geo/fp_true{j}", context=context)
    return ch


def foxglove_layout(scene: Scene) -> dict[str, Any]:
    """A Foxglove layout: the 3D panel top-down on the front's sector, the map where the data are
    geo-referenced, the per-site plots and the events log."""
    x0, x1, y0, y1 = scene.sector
    n = scene.n_sites
    three_d = {
        "cameraState": {"perspective": False, "distance": 1.2 * max(x1 - x0, y1 - y0),
                        "phi": 0.0, "thetaOffset": 0.0, "targetOffset": [0, 0, 0],
                        "target": [(x0 + x1) / 2, (y0 + y1) / 2, 0.0], "fovy": 45, "near": 0.01,
                        "far": 1e7, "targetOrientation": [0, 0, 0, 1]},
        "followMode": "follow-none", "followTf": FRAME,
        "scene": {"enableStats": False, "backgroundColor": "#ffffff"},
        "transforms": {}, "imageMode": {},
        "topics": {"/scene": {"visible": True},
                   "/field": {"visible": True, "colorField": "phi", "colorMode": "colormap",
                              "colorMap": "turbo", "minValueAlpha": 0.6}},
        "layers": {},
    }
    plot = {
        "paths": [{"value": f"/series.error[{j}]", "enabled": True, "timestampMethod": "receiveTime",
                   "label": f"error p̃ˆ − p̃, site {j}"} for j in range(n)],
        "showLegend": True, "legendDisplay": "floating", "xAxisVal": "timestamp",
    }
    site0 = {
        "paths": [{"value": "/series.p_tilde[0]", "enabled": True, "timestampMethod": "receiveTime",
                   "label": "p̃ true, site 0"},
                  {"value": "/series.p_tilde_hat[0]", "enabled": True, "timestampMethod": "receiveTime",
                   "label": "p̃ˆ estimate, site 0"}],
        "showLegend": True, "legendDisplay": "floating", "xAxisVal": "timestamp",
    }
    config = {"3D!map": three_d, "Plot!site0": site0, "Plot!errors": plot,
              "RosOut!events": {"searchTerms": [], "minLogLevel": 1, "topicToRender": "/events"}}
    right: Any = {"first": "Plot!site0", "second": {"first": "Plot!errors", "second": "RosOut!events",
                                                      "direction": "column", "splitPercentage": 65},
                  "direction": "column", "splitPercentage": 40}
    left: Any = "3D!map"
    if _geo_origin(scene.config) is not None:
        config["map!geo"] = {"layer": "map", "topicColors": {}, "zoomLevel": 9, "maxNativeZoom": 18,
                             "followTopic": "/geo/vehicle0"}
        left = {"first": "3D!map", "second": "map!geo", "direction": "column", "splitPercentage": 65}
    return {"configById": config, "globalVariables": {}, "userNodes": {},
            "playbackConfig": {"speed": 1.0},
            "layout": {"first": left, "second": right, "direction": "row", "splitPercentage": 60}}


def export_foxglove(log_path: str | os.PathLike[str], out_path: str | os.PathLike[str], *,
                    trail: int = 20) -> FoxgloveResult:
    """Export a mission log to a Foxglove MCAP file (well-known protobuf schemas) and a layout.

    The file is written under a temporary name and renamed into place (see
    :func:`pursuit_replay.rerun_export.write_output`), so a failed write leaves nothing.

    Raises
    ------
    LogError
        The log cannot be read or has no ``/frontal_points/reference`` messages.
    PursuitError
        ``out_path`` is a directory or its folder does not exist.
    OSError
        Writing failed.
    """
    import foxglove

    t0 = time.perf_counter()
    if isinstance(trail, bool) or not isinstance(trail, int) or trail < 1:
        raise ValueError(f"trail must be a positive integer, not {trail!r}")
    out = Path(out_path)
    if out.is_dir():
        raise PursuitError(f"{out}: is a directory; give the file to write, e.g. {out / 'mission.foxglove.mcap'}")
    if not out.parent.is_dir():
        raise PursuitError(f"{out}: folder {out.parent} does not exist")
    scene = read_scene(log_path)
    buf = io.BytesIO()  # the SDK writes into memory; this module writes the file (clean failures)
    ctx = foxglove.Context()
    writer = foxglove.open_mcap(buf, context=ctx)
    try:
        ch = _channels(scene, ctx)
        writer.write_metadata("mission", {k: json.dumps(v) for k, v in scene.config.items()})
        for topic, msg, ns in _messages(scene, trail=trail):
            ch[topic].log(msg, log_time=ns)
    finally:
        writer.close()
    write_output(out, buf.getbuffer())
    layout = layout_path(out)
    if out.is_file():  # not beside a device such as /dev/null
        write_output(layout, json.dumps(foxglove_layout(scene), indent=1, ensure_ascii=False).encode())
    return FoxgloveResult(out, layout, scene.n_steps, scene.n_sites,
                          0 if scene.field is None else int(scene.field.phi.shape[0]),
                          _geo_origin(scene.config) is not None, scene.status, time.perf_counter() - t0)


def serve_foxglove(log_path: str | os.PathLike[str], *, host: str = "127.0.0.1", port: int = 8765,
                   speed: float = 1.0, loop: bool = False, stop: threading.Event | None = None,
                   on_ready: Callable[[str], None] | None = None) -> int:
    """Replay a mission log live over Foxglove's WebSocket protocol at ``speed`` × real time.

    Serves on ``host:port`` (loopback by default; port 0 picks a free one) until the replay ends
    (or forever with ``loop``) or ``stop`` is set; the server is stopped on any exit, including
    ``KeyboardInterrupt``. ``on_ready`` is called with the ``ws://`` URL once listening. The
    number of messages sent.
    """
    import foxglove

    if not (isinstance(speed, (int, float)) and math.isfinite(speed) and speed > 0):
        raise PursuitError(f"--speed must be a positive number, got {speed!r}")
    scene = read_scene(log_path)
    stop = stop or threading.Event()
    ctx = foxglove.Context()
    ch = _channels(scene, ctx)
    server = foxglove.start_server(name=f"pursuit_replay: {scene.title}", host=host, port=port,
                                   context=ctx)
    sent = 0
    try:
        if on_ready is not None:
            on_ready(f"ws://{host}:{server.port}")
        while not stop.is_set():
            msgs = list(_messages(scene))
            t_first = msgs[0][2] if msgs else 0
            wall0 = time.monotonic()
            for topic, msg, ns in msgs:
                due = wall0 + (ns - t_first) / 1e9 / speed
                while not stop.is_set() and time.monotonic() < due:
                    stop.wait(min(0.05, max(0.0, due - time.monotonic())))
                if stop.is_set():
                    break
                ch[topic].log(msg, log_time=ns)
                sent += 1
            if not loop:
                break
    finally:
        server.stop()
    return sent
