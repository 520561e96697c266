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
version 2; mission time from 0 for a version-1 log). The ``/scene`` messages are encoded in bulk
by :mod:`pursuit_replay.foxglove_wire` (the bytes foxglove-sdk's encoder gives, tested) on a
channel with Foxglove's own ``foxglove.SceneUpdate`` schema; the other messages are foxglove-sdk
objects. The file's chunks are lz4-compressed. :func:`export_foxglove` writes the file and a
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
from . import foxglove_wire as W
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


def _scene_updates(scene: Scene, *, trail: int = 20) -> list[bytes]:
    """The ``foxglove.SceneUpdate`` of each step, encoded (:mod:`pursuit_replay.foxglove_wire`):
    every point of the mission's lines and spheres encoded in one numpy pass per kind, each
    line a slice of it."""
    n, T = scene.n_sites, scene.n_steps
    stamps = _stamp_ns(scene)
    x0, x1, y0, y1 = scene.sector
    side = max(x1 - x0, y1 - y0)
    r_vehicle, r_fp, r_ref = 0.018 * side, 0.013 * side, 0.008 * side
    thin, thick = 0.002 * side, 0.004 * side
    L = scene.c2_half_length()

    def color(rgb: Any, a: float = 1.0) -> bytes:
        return W.color(rgb[0] / 255, rgb[1] / 255, rgb[2] / 255, a)

    def with_z(xy: np.ndarray, z: float) -> np.ndarray:
        xy = np.asarray(xy, float).reshape(-1, 2)
        return np.column_stack([xy, np.full(len(xy), z)])

    def grouped(key: int, xy: np.ndarray, z: float, sizes: np.ndarray) -> list[bytes]:
        """The encoded finite points of consecutive groups of ``sizes`` points."""
        flat, off, kept = W.encode_points(key, with_z(xy, z))
        cut = off[np.searchsorted(kept, np.concatenate([[0], np.cumsum(sizes)]))].tolist()
        return [flat[a:b] for a, b in zip(cut[:-1], cut[1:])]

    fate_colors = [color(c[:3]) for c in FATE_COLORS]
    site_colors = [color(c, 0.85) for c in SITE_PALETTE[np.arange(n) % len(SITE_PALETTE)]]
    white, gold, grey = color((255, 255, 255)), color((240, 180, 0)), color((70, 70, 70))
    front_c, black = color((20, 20, 90)), color((0, 0, 0))
    c2_c, ref_c = color((110, 110, 110), 0.7), color((90, 90, 90), 0.8)

    def by_step(fields: list[bytes], kept: np.ndarray) -> list[bytes]:
        """Each step's per-site fields joined (rows t·N … t·N + N − 1, the finite ones)."""
        cut = np.searchsorted(kept, np.arange(T + 1) * n).tolist()
        return [b"".join(fields[cut[t]:cut[t + 1]]) for t in range(T)]

    def sphere_steps(xy: np.ndarray, z: float, size: float, colors: list[bytes],
                     index: np.ndarray | None = None) -> list[bytes]:
        flat, off, kept = W.encode_points(W.POSITION_KEY, with_z(xy, z))
        idx = np.zeros(kept.size, np.int64) if index is None else np.asarray(index).reshape(-1)[kept]
        return by_step(W.sphere_fields(flat, off, W.vector3(size, size, size), colors, idx), kept)

    # every point of the mission, encoded once
    seg = np.stack([scene.p_bar - L * scene.g_n, scene.p_bar + L * scene.g_n], 2)  # (T, N, 2, 2)
    c2_pts = grouped(W.POINTS_KEY, seg, 0.02, np.full(T, 2 * n))
    ref_line = grouped(W.POINTS_KEY, scene.p_bar, 0.03, np.full(T, n))
    ref_sph = sphere_steps(scene.p_bar, 0.03, r_ref, [grey])
    true_sph = sphere_steps(scene.p_true, 0.05, r_fp, [white])
    est_sph = sphere_steps(scene.p_est, 0.06, r_fp * 0.8, [gold])
    fate = scene.lost_sensor.astype(np.int64) + 2 * scene.lost_command.astype(np.int64)
    veh_sph = sphere_steps(scene.q, 0.08, r_vehicle, fate_colors, fate)
    flat, off, kept = W.encode_points(W.POSITION_KEY, with_z(scene.q + r_vehicle, 0.1))
    labels = by_step(W.text_fields(flat, off, [str(j) for j in range(n)], kept % n,
                                   billboard=True, font_size=14.0, scale_invariant=True,
                                   color_body=black), kept)
    fld = scene.field
    field_at = {} if fld is None else {int(r): k for k, r in enumerate(fld.rows)}
    front_lines: list[list[bytes]] = []
    if fld is not None:
        lines = [ln for frame in fld.contours for ln in frame]
        sizes = np.array([len(ln) for ln in lines], np.int64)
        pts = grouped(W.POINTS_KEY, np.concatenate(lines) if lines else np.empty((0, 2)), 0.01, sizes)
        k = 0
        for frame in fld.contours:
            front_lines.append(pts[k:k + len(frame)])
            k += len(frame)
    vrows = np.flatnonzero(scene.has_vehicles)
    k = np.searchsorted(vrows, np.arange(T))  # a step's place among the steps with vehicles
    lo, hi = np.maximum(0, k - trail + 1), k + 1  # its trail: these steps with vehicles
    trails = []  # per site, per step: the encoded finite points of its trail
    for j in range(n):
        flat, off, kept = W.encode_points(W.POINTS_KEY, with_z(scene.q[vrows, j], 0.04))
        a, b = off[np.searchsorted(kept, lo)].tolist(), off[np.searchsorted(kept, hi)].tolist()
        trails.append([flat[i:e] for i, e in zip(a, b)])

    out = []
    for t in range(T):
        ts = W.timestamp(int(stamps[t]))
        ents = []
        if t in field_at:
            ents.append(W.entity(ts, FRAME, "front", lines=[
                W.line(p, thickness=thick, color_body=front_c) for p in front_lines[field_at[t]]]))
        ents.append(W.entity(ts, FRAME, "c2", lines=[
            W.line(c2_pts[t], kind=W.LINE_LIST, thickness=thin, color_body=c2_c)]))
        ents.append(W.entity(ts, FRAME, "reference", sphere_fields=ref_sph[t],
                             lines=[W.line(ref_line[t], thickness=thin, color_body=ref_c)]))
        if scene.has_truth[t]:
            ents.append(W.entity(ts, FRAME, "fp_true", sphere_fields=true_sph[t]))
        if scene.has_estimate[t]:
            ents.append(W.entity(ts, FRAME, "fp_estimate", sphere_fields=est_sph[t]))
        if scene.has_vehicles[t]:
            ents.append(W.entity(ts, FRAME, "vehicles", sphere_fields=veh_sph[t], text_fields=labels[t]))
            ents.append(W.entity(ts, FRAME, "trails", lines=[
                W.line(trails[j][t], thickness=thin, color_body=site_colors[j]) for j in range(n)]))
        out.append(W.scene_update(ents))
    return out


def _messages(scene: Scene, *, trail: int = 20) -> Iterator[tuple[str, Any, int]]:
    """``(topic, message, log_time_ns)`` of the whole mission, in time order: ``/scene`` as
    encoded ``foxglove.SceneUpdate`` bytes, the rest as foxglove-sdk messages or JSON bytes."""
    import foxglove.messages as fm

    n = scene.n_sites
    stamps = _stamp_ns(scene)
    updates = _scene_updates(scene, trail=trail)

    def color(rgb: Any, a: float = 1.0) -> Any:
        return fm.Color(r=rgb[0] / 255, g=rgb[1] / 255, b=rgb[2] / 255, a=a)

    def pose(x: float, y: float, z: float = 0.0) -> Any:
        return fm.Pose(position=fm.Vector3(x=float(x), y=float(y), z=float(z)),
                       orientation=fm.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0))

    fate_colors = [color(c[:3]) for c in FATE_COLORS]
    white = color((255, 255, 255))
    geo = _geo_origin(scene.config)
    fld = scene.field
    field_at = {} if fld is None else {int(r): k for k, r in enumerate(fld.rows)}
    if fld is not None:
        dx, dy = fld.cell
        grid_fields = [fm.PackedElementField(name="phi", offset=0, type=fm.PackedElementFieldNumericType.Float32)]
        phi32 = fld.phi.astype(np.float32)
    for t in range(scene.n_steps):
        ns = int(stamps[t])
        ts = fm.Timestamp(ns // 1_000_000_000, ns % 1_000_000_000)
        yield "/scene", updates[t], ns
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
    from foxglove.channels import GridChannel, LocationFixChannel, LogChannel

    import foxglove.messages as fm

    ch: dict[str, Any] = {  # /scene: encoded here, with Foxglove's own SceneUpdate schema
        "/scene": foxglove.Channel("/scene", schema=fm.SceneUpdate.get_schema(),
                                   message_encoding="protobuf", context=context),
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
        "transforms": {},
        "topics": {"/scene": {"visible": True},
                   **({"/field": {"visible": True, "colorField": "phi", "colorMode": "colormap",
                                  "colorMap": "turbo"}} if scene.field is not None else {})},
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
    from foxglove.mcap import MCAPCompression, MCAPWriteOptions

    # lz4 chunks: a fifth larger than zstd's, written about four times faster (measured)
    writer = foxglove.open_mcap(buf, context=ctx,
                                writer_options=MCAPWriteOptions(compression=MCAPCompression.Lz4))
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
