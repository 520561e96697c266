"""Tests of pursuit_replay.foxglove_export and `pursuit-replay export -o X.foxglove.mcap`.

The file is read back with ``mcap``'s reader, and every message is decoded with the protobuf
schema stored in the file (its ``FileDescriptorSet``) by a small independent protobuf wire-format
decoder written here (protobuf's Python runtime is not a dependency): what a Foxglove panel would
decode. Positions must equal the log's (protobuf doubles: exactly).
"""

from __future__ import annotations

import json
import math
import struct
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from pursuit_replay import schema
from pursuit_replay.cli import main
from pursuit_replay.foxglove_export import EARTH_RADIUS_KM, export_foxglove, layout_path
from pursuit_replay.replay import open_log
from test_rerun_export import DX, DY, X0, Y0, write_front_log

FIXTURES = Path(__file__).resolve().parent.parent / "fixtures"
GOLDEN = FIXTURES / "golden.mcap"
START = "2014-06-01T00:00:00Z"
GEO = {"lat": 24.9, "lon": 121.9, "lat0": 25.7}


# ---- a protobuf decoder driven by the FileDescriptorSet in the file -----------------------------
def _varint(b: bytes, i: int) -> tuple[int, int]:
    shift = result = 0
    while True:
        c = b[i]
        i += 1
        result |= (c & 0x7F) << shift
        if c < 0x80:
            return result, i
        shift += 7


def _fields(b: bytes):
    """(field number, wire type, value) of one message's bytes."""
    i = 0
    while i < len(b):
        key, i = _varint(b, i)
        num, wt = key >> 3, key & 7
        if wt == 0:
            v, i = _varint(b, i)
        elif wt == 1:
            v, i = b[i:i + 8], i + 8
        elif wt == 2:
            n, i = _varint(b, i)
            v, i = b[i:i + n], i + n
        elif wt == 5:
            v, i = b[i:i + 4], i + 4
        else:
            raise AssertionError(f"wire type {wt}")
        yield num, wt, v


def descriptors(fds: bytes) -> dict[str, dict[int, tuple[str, int, int, str]]]:
    """Message full name -> {field number: (name, type, label, type name)}."""
    out: dict[str, dict[int, tuple[str, int, int, str]]] = {}

    def message(b: bytes, prefix: str) -> None:
        name, fields, nested = "", {}, []
        for num, _, v in _fields(b):
            if num == 1:
                name = v.decode()
            elif num == 2:
                f = {n: val for n, _, val in _fields(v)}
                fields[f[3]] = (f[1].decode(), f[5], f.get(4, 1), f.get(6, b"").decode().lstrip("."))
            elif num == 3:
                nested.append(v)
        full = f"{prefix}.{name}" if prefix else name
        out[full] = fields
        for v in nested:
            message(v, full)

    for num, _, file in _fields(fds):
        assert num == 1
        package = ""
        msgs = []
        for n, _, v in _fields(file):
            if n == 2:
                package = v.decode()
            elif n == 4:
                msgs.append(v)
        for v in msgs:
            message(v, package)
    return out


_SCALAR = {1: ("<d", 8), 2: ("<f", 4), 6: ("<Q", 8), 7: ("<I", 4), 15: ("<i", 4), 16: ("<q", 8)}


def decode(desc: dict, name: str, b: bytes) -> dict:
    fields = desc[name]
    out: dict = {}
    for num, wt, v in _fields(b):
        if num not in fields:
            continue
        fname, ftype, label, tname = fields[num]
        if ftype == 11:
            val = [decode(desc, tname, v)]
        elif ftype in (9,):
            val = [v.decode()]
        elif ftype == 12:
            val = [bytes(v)]
        elif ftype in _SCALAR:
            fmt, size = _SCALAR[ftype]
            raw = v if wt != 2 else v  # packed: many values
            val = [struct.unpack_from(fmt, raw, k)[0] for k in range(0, len(raw), size)]
        else:  # varint kinds: ints, bool, enum (possibly packed)
            if wt == 2:
                val, k = [], 0
                while k < len(v):
                    x, k = _varint(v, k)
                    val.append(x)
            else:
                val = [v]
            if ftype == 8:
                val = [bool(x) for x in val]
        if label == 3:
            out.setdefault(fname, []).extend(val)
        else:
            out[fname] = val[-1]
    return out


def read_back(path: Path) -> dict[str, list[tuple[int, dict]]]:
    """topic -> [(log_time, decoded message)] in file order."""
    out: dict[str, list[tuple[int, dict]]] = {}
    desc: dict = {}
    with open(path, "rb") as f:
        for sch, ch, msg in make_reader(f).iter_messages():
            if sch.encoding == "protobuf":
                if sch.name not in desc:
                    desc[sch.name] = descriptors(sch.data)
                value = decode(desc[sch.name], sch.name, msg.data)
            else:
                assert sch.encoding == "jsonschema" and ch.message_encoding == "json"
                value = json.loads(msg.data)
            out.setdefault(ch.topic, []).append((msg.log_time, value))
    return out


def entity(update: dict, eid: str) -> dict:
    (e,) = [e for e in update.get("entities", []) if e["id"] == eid]
    assert e["frame_id"] == "world"
    return e


def sphere_xy(e: dict) -> np.ndarray:
    return np.array([[s["pose"]["position"].get("x", 0.0), s["pose"]["position"].get("y", 0.0)]
                     for s in e["spheres"]])


@pytest.fixture(scope="module")
def front(tmp_path_factory):
    d = tmp_path_factory.mktemp("fox")
    log = write_front_log(d / "front.mcap", start_time=START, time_unit_s=3600.0)
    out = d / "front.foxglove.mcap"
    return log, out, export_foxglove(log, out), read_back(out)


def test_scene_positions_equal_the_logs(front):
    log, _, result, msgs = front
    lg = open_log(log)
    vs, tr = lg["/vehicles/state"], lg["/frontal_points/truth"]
    ref, est = lg["/frontal_points/reference"], lg["/frontal_points/estimate"]
    scene = msgs["/scene"]
    assert len(scene) == result.steps == vs.sizes["time"]
    for t, (_, upd) in enumerate(scene):
        np.testing.assert_array_equal(sphere_xy(entity(upd, "vehicles")),
                                      np.stack([vs["x"].values[t], vs["y"].values[t]], -1))
        np.testing.assert_array_equal(sphere_xy(entity(upd, "fp_true")),
                                      np.stack([tr["x"].values[t], tr["y"].values[t]], -1))
        p_bar = np.stack([ref["p_bar_x"].values[t], ref["p_bar_y"].values[t]], -1)
        np.testing.assert_array_equal(sphere_xy(entity(upd, "reference")), p_bar)
        g_n = np.stack([ref["g_n_x"].values[t], ref["g_n_y"].values[t]], -1)
        np.testing.assert_allclose(sphere_xy(entity(upd, "fp_estimate")),
                                   p_bar + g_n * est["p_tilde_hat"].values[t][:, None], rtol=0, atol=1e-9)
        labels = [x["text"] for x in entity(upd, "vehicles")["texts"]]
        assert labels == [str(j) for j in range(lg.n_sites)]
        # C2 segments: pairs through p̄ along ḡn
        (c2,) = entity(upd, "c2")["lines"]
        pts = np.array([[p.get("x", 0.0), p.get("y", 0.0)] for p in c2["points"]]).reshape(-1, 2, 2)
        np.testing.assert_allclose(pts.mean(1), p_bar, atol=1e-9)
        # trails end at the current position
        trails = entity(upd, "trails")["lines"]
        for j, line in enumerate(trails):
            last = line["points"][-1]
            assert (last.get("x", 0.0), last.get("y", 0.0)) == (vs["x"].values[t, j], vs["y"].values[t, j])


def test_vehicles_coloured_by_packet_fate_and_loss_events(front):
    log, _, _, msgs = front
    lg = open_log(log)
    lost_s = ~lg["/network/sensor"]["delivered"].values
    lost_c = ~lg["/network/command"]["delivered"].values
    fate = lost_s.astype(int) + 2 * lost_c.astype(int)
    seen: dict[int, set] = {}
    for t, (_, upd) in enumerate(msgs["/scene"]):
        for j, s in enumerate(entity(upd, "vehicles")["spheres"]):
            c = s["color"]
            seen.setdefault(int(fate[t, j]), set()).add((c.get("r", 0), c.get("g", 0), c.get("b", 0)))
    assert all(len(v) == 1 for v in seen.values())  # one colour per fate
    assert len({next(iter(v)) for v in seen.values()}) == len(seen)  # distinct fates, distinct colours
    events = msgs["/events"]
    any_lost = (lost_s | lost_c).any(1)
    assert len(events) == int(any_lost.sum())
    for (ns, ev), t in zip(events, np.flatnonzero(any_lost)):
        assert ev["message"].startswith(f"step {t}:")
        assert ev["level"] == 3  # foxglove.Log.Level.WARNING


def test_field_grid_and_true_front(front):
    log, _, _, msgs = front
    fld = open_log(log)["/field"]
    grids = msgs["/field"]
    assert len(grids) == fld.sizes["time"]
    for k, (_, g) in enumerate(grids):
        nx = fld.sizes["x"]
        assert g["column_count"] == nx and g["cell_stride"] == 4 and g["row_stride"] == 4 * nx
        assert g["fields"] == [{"name": "phi", "type": 7}]  # FLOAT32
        np.testing.assert_array_equal(np.frombuffer(g["data"], np.float32).reshape(fld["phi"].shape[1:]),
                                      fld["phi"].values[k].astype(np.float32))
        pos = g["pose"]["position"]
        assert (pos["x"], pos["y"]) == (X0 - DX / 2, Y0 - DY / 2)
        assert (g["cell_size"]["x"], g["cell_size"]["y"]) == (DX, DY)
    # the true front passes within a cell of every true FP
    tr = open_log(log)["/frontal_points/truth"]
    for t, (_, upd) in enumerate(msgs["/scene"]):
        pts = np.array([[p.get("x", 0.0), p.get("y", 0.0)] for ln in entity(upd, "front")["lines"]
                        for p in ln["points"]])
        fps = np.stack([tr["x"].values[t], tr["y"].values[t]], -1)
        d = np.hypot((pts[None, :, 0] - fps[:, None, 0]) / DX, (pts[None, :, 1] - fps[:, None, 1]) / DY)
        assert (d.min(1) <= math.sqrt(2)).all()


def test_log_times_start_at_the_start_time_and_series(front):
    log, _, _, msgs = front
    start = schema.parse_start_time(START)
    lg = open_log(log)
    times = [ns for ns, _ in msgs["/scene"]]
    assert times == [start + s * 3 * 3600 * 10**9 for s in lg["/vehicles/state"]["step"].values]
    series = msgs["/series"]
    tr = lg["/frontal_points/truth"]["p_tilde"].values
    hat = lg["/frontal_points/estimate"]["p_tilde_hat"].values
    for t, (_, s) in enumerate(series):
        assert s["step"] == t
        np.testing.assert_array_equal(s["p_tilde"], tr[t])
        np.testing.assert_allclose(s["error"], hat[t] - tr[t], rtol=0, atol=1e-12)


def test_location_fix_where_geo_referenced(tmp_path):
    log = write_front_log(tmp_path / "geo.mcap", start_time=START, time_unit_s=3600.0)
    # a geo-referenced copy: the same log with a geo_origin in its configuration
    from recorders.recorder import MissionRecorder  # noqa: F401  (the producer writes it)
    lg = open_log(log)
    cfg = dict(lg.config, geo_origin=GEO)
    geo_log = tmp_path / "geo2.mcap"
    _rewrite_with_config(log, geo_log, cfg)
    out = tmp_path / "geo.foxglove.mcap"
    result = export_foxglove(geo_log, out)
    assert result.geo
    msgs = read_back(out)
    vs = lg["/vehicles/state"]
    fixes = msgs["/geo/vehicle2"]
    assert len(fixes) == vs.sizes["time"]
    for t, (_, f) in enumerate(fixes):
        # 1° of latitude is R·π/180 km; 1° of longitude R·cos(lat0)·π/180 km (equirectangular)
        x, y = vs["x"].values[t, 2], vs["y"].values[t, 2]
        assert f["latitude"] == pytest.approx(GEO["lat"] + y / (EARTH_RADIUS_KM * math.pi / 180), rel=1e-12)
        assert f["longitude"] == pytest.approx(
            GEO["lon"] + x / (EARTH_RADIUS_KM * math.cos(math.radians(GEO["lat0"])) * math.pi / 180), rel=1e-12)
    assert "/geo/fp_true0" in msgs
    # no geo_origin, no LocationFix
    assert not [t for t in read_back_topics(tmp_path, log) if t.startswith("/geo/")]


def read_back_topics(tmp_path: Path, log: Path) -> set[str]:
    out = tmp_path / "plain.foxglove.mcap"
    export_foxglove(log, out)
    return set(read_back(out))


def _rewrite_with_config(src: Path, dst: Path, cfg: dict) -> None:
    """Copy a log replacing its mission metadata (plain mcap writer)."""
    from mcap.writer import CompressionType, Writer

    with open(src, "rb") as f, open(dst, "wb") as g:
        reader = make_reader(f)
        w = Writer(g, compression=CompressionType.ZSTD)
        w.start()
        w.add_metadata(schema.MISSION_METADATA, {k: json.dumps(v) for k, v in cfg.items()})
        ids: dict[int, int] = {}
        summary = reader.get_summary()
        for cid, ch in summary.channels.items():
            sch = summary.schemas[ch.schema_id]
            sid = w.register_schema(sch.name, sch.encoding, sch.data)
            ids[cid] = w.register_channel(ch.topic, ch.message_encoding, sid)
        for _, ch, msg in reader.iter_messages():
            w.add_message(ids[ch.id], msg.log_time, msg.data, msg.publish_time, msg.sequence)
        for m in reader.iter_metadata():
            if m.name == schema.STATUS_METADATA:
                w.add_metadata(m.name, m.metadata)
        w.finish()


def test_layout_file_and_cli(tmp_path, capsys):
    out = tmp_path / "g.foxglove.mcap"
    assert main(["export", str(GOLDEN), "-o", str(out)]) == 0
    assert "wrote" in capsys.readouterr().err
    layout = json.loads(layout_path(out).read_text())
    assert layout_path(out).name == "g.foxglove.layout.json"
    panels = layout["configById"]
    assert any(k.startswith("3D!") for k in panels) and any(k.startswith("Plot!") for k in panels)
    three_d = next(v for k, v in panels.items() if k.startswith("3D!"))
    assert set(three_d["topics"]) <= set(read_back(out))
    # --format foxglove with another suffix; the Rerun format still by default
    assert main(["export", str(GOLDEN), "-o", str(tmp_path / "g.bin"), "--format", "foxglove"]) == 0
    assert main(["export", str(GOLDEN), "-o", str(tmp_path / "g.bin2")]) == 2
    assert "cannot tell the format" in capsys.readouterr().err


# ---- the layout, structurally: Foxglove's layout format ----------------------------------------
#: panel types of an app layout's ``configById`` ids ("Type!id") and foxglove-sdk's typed config
#: class of each (foxglove.layouts: ThreeDeePanel, PlotPanel, LogPanel, MapPanel)
def _sdk_keys(cls, **kw) -> set[str]:
    return set(cls(**kw)._to_dict())


def _layout_problems(layout: dict, file: Path, n_sites: int) -> list[str]:
    import foxglove.layouts as fl

    panel_config = {"3D": fl.ThreeDeeConfig, "Plot": fl.PlotConfig, "RosOut": fl.LogConfig,
                    "map": fl.MapConfig}
    problems = []
    if set(layout) != {"configById", "globalVariables", "userNodes", "playbackConfig", "layout"}:
        problems.append(f"top-level keys {sorted(layout)}")
    speed = layout.get("playbackConfig", {}).get("speed")
    if not (isinstance(speed, (int, float)) and speed > 0):
        problems.append(f"playback speed {speed!r}")
    leaves: list[str] = []

    def walk(node) -> None:  # the mosaic tree: a panel id, or a split of two nodes
        if isinstance(node, str):
            leaves.append(node)
            return
        if set(node) != {"first", "second", "direction", "splitPercentage"}:
            problems.append(f"split node keys {sorted(node)}")
        if node.get("direction") not in ("row", "column"):
            problems.append(f"split direction {node.get('direction')!r}")
        if not 0 < node.get("splitPercentage", -1) < 100:
            problems.append(f"split percentage {node.get('splitPercentage')!r}")
        walk(node["first"])
        walk(node["second"])

    walk(layout["layout"])
    by_id = layout["configById"]
    if sorted(leaves) != sorted(by_id) or len(set(leaves)) != len(leaves):
        problems.append(f"panels in the layout {sorted(leaves)} != configured {sorted(by_id)}")
    # the topics and schemas of the file itself, from its own records
    with open(file, "rb") as f:
        summary = make_reader(f).get_summary()
    schema_of = {ch.topic: summary.schemas[ch.schema_id] for ch in summary.channels.values()}

    def topic(name: str, want: str) -> None:
        if name not in schema_of:
            problems.append(f"topic {name} is not in {file.name}")
        elif schema_of[name].name != want:
            problems.append(f"topic {name} has schema {schema_of[name].name}, not {want}")

    for pid, cfg in by_id.items():
        kind, _, suffix = pid.partition("!")
        if kind not in panel_config or not suffix:
            problems.append(f"panel id {pid!r}: not Type!id with a known type")
            continue
        unknown = set(cfg) - _sdk_keys(panel_config[kind])
        if unknown:
            problems.append(f"{pid}: keys {sorted(unknown)} are not in foxglove-sdk's {panel_config[kind].__name__}")
        if kind == "3D":
            for key, cls in (("cameraState", fl.ThreeDeeCameraState), ("scene", fl.BaseRendererSceneSettings)):
                extra = set(cfg.get(key, {})) - _sdk_keys(cls)
                if extra:
                    problems.append(f"{pid}.{key}: keys {sorted(extra)}")
            settings = {"foxglove.SceneUpdate": fl.BaseRendererSceneUpdateTopicSettings,
                        "foxglove.Grid": fl.BaseRendererGridTopicSettings}
            for name, tcfg in cfg.get("topics", {}).items():
                want = "foxglove.SceneUpdate" if name == "/scene" else "foxglove.Grid"
                topic(name, want)
                extra = set(tcfg) - _sdk_keys(settings[want])
                if extra:
                    problems.append(f"{pid}.topics[{name}]: keys {sorted(extra)}")
        elif kind == "Plot":
            series = json.loads(schema_of["/series"].data) if "/series" in schema_of else {}
            for path in cfg["paths"]:
                extra = set(path) - _sdk_keys(fl.PlotSeries, value="/x.y")
                if extra:
                    problems.append(f"{pid} path keys {sorted(extra)}")
                name, _, rest = path["value"].partition(".")
                fld, _, index = rest.partition("[")
                topic(name, "pursuit_replay.SiteSeries")
                if fld not in series.get("properties", {}):
                    problems.append(f"{pid}: {path['value']}: no field {fld!r} in /series")
                if not (index.endswith("]") and 0 <= int(index[:-1]) < n_sites):
                    problems.append(f"{pid}: {path['value']}: index outside the {n_sites} sites")
        elif kind == "RosOut":
            topic(cfg["topicToRender"], "foxglove.Log")
        elif kind == "map":
            topic(cfg["followTopic"], "foxglove.LocationFix")
    return problems


def test_layout_is_a_foxglove_layout_of_the_files_topics(tmp_path):
    """The shipped layout, checked against Foxglove's layout format: the app's layout file
    structure (configById, mosaic tree of "Type!id" panels), every panel's settings known to
    foxglove-sdk's typed layout classes, every topic and message path in the exported file with
    the schema the panel reads. With and without geo-referencing (the Map panel)."""
    log = write_front_log(tmp_path / "l.mcap", start_time=START, time_unit_s=3600.0)
    cfg = dict(open_log(log).config, geo_origin=GEO)
    geo_log = tmp_path / "geo.mcap"
    _rewrite_with_config(log, geo_log, cfg)
    for src, panels in ((log, {"3D", "Plot", "RosOut"}), (geo_log, {"3D", "Plot", "RosOut", "map"})):
        out = tmp_path / f"{src.stem}.foxglove.mcap"
        export_foxglove(src, out)
        layout = json.loads(layout_path(out).read_text())
        assert _layout_problems(layout, out, cfg["n_sites"]) == []
        assert {k.partition("!")[0] for k in layout["configById"]} == panels


def test_layout_check_finds_problems(tmp_path):
    """The check itself catches a wrong panel type, an unknown setting, a missing topic and a
    site index outside the mission."""
    log = write_front_log(tmp_path / "l.mcap")
    out = tmp_path / "l.foxglove.mcap"
    export_foxglove(log, out)
    good = json.loads(layout_path(out).read_text())
    bad = json.loads(json.dumps(good))
    three_d = next(k for k in bad["configById"] if k.startswith("3D!"))
    bad["configById"][three_d]["imageMode"] = {}
    bad["configById"][three_d]["topics"]["/nowhere"] = {"visible": True}
    plot = next(k for k in bad["configById"] if k.startswith("Plot!"))
    bad["configById"][plot]["paths"][0]["value"] = "/series.error[99]"
    bad["configById"]["Bogus!x"] = bad["configById"].pop(plot)
    bad["layout"] = json.loads(json.dumps(bad["layout"]).replace(f'"{plot}"', '"Bogus!x"'))
    found = "\n".join(_layout_problems(bad, out, 6))
    for what in ("imageMode", "/nowhere", "Bogus!x"):
        assert what in found, found
    bad2 = json.loads(json.dumps(good))
    bad2["configById"][plot]["paths"][0]["value"] = "/series.error[99]"
    assert "index outside" in "\n".join(_layout_problems(bad2, out, 6))
