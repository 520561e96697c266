"""Tests of pursuit_replay.rerun_export and `pursuit-replay export` to ``.rrd``.

The ``.rrd`` is read back with rerun's own reader (``rerun.chunk.RrdReader``) and compared with
the log as the contract's reader (``pursuit_replay.replay.open_log``) decodes it, or with the
closed form the test log was built from. Positions are checked **where the viewer draws them**:
every ``Transform3D`` of the entity and of all its ancestors is applied (Rerun applies a transform
to its entity and every descendant), then mapped back through the world frame's own transforms.
Rerun stores positions as float32.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import rerun as rr
from rerun.chunk import RrdReader

from pursuit_replay import schema
from pursuit_replay.cli import main
from pursuit_replay.errors import LogError, PursuitError
from pursuit_replay.replay import open_log
from pursuit_replay.rerun_export import WORLD, export_rrd
from recorders.recorder import MissionRecorder

FIXTURES = Path(__file__).resolve().parent.parent / "fixtures"
GOLDEN = FIXTURES / "golden.mcap"
RERUN = shutil.which("rerun") or str(Path(sys.executable).with_name("rerun"))
HAVE_RERUN_CLI = Path(RERUN).is_file()

CONTOUR = f"{WORLD}/front/true"
WORLD_ENTITIES = (CONTOUR, f"{WORLD}/fp/true", f"{WORLD}/vehicles", f"{WORLD}/fp/estimate",
                  f"{WORLD}/reference", f"{WORLD}/c2", f"{WORLD}/trails")


# ---- reading an .rrd back ------------------------------------------------------------------------
def batches(rrd: Path, entity: str, *, static: bool = False):
    chunks = RrdReader(rrd).stream().filter(content=entity, is_static=static).to_chunks()
    out = [c.to_record_batch() for c in chunks]
    return [b for b in out if b.schema.metadata[b"rerun:entity_path"].decode() == entity]


def column(rrd: Path, entity: str, name: str, *, static: bool = False) -> tuple[np.ndarray, list]:
    """(step index, per-row values) of one component column, rows sorted by step."""
    steps, values = [], []
    found = batches(rrd, entity, static=static)
    assert found, f"no {'static ' if static else ''}data for {entity} in {rrd}"
    for b in found:
        if name not in b.schema.names:
            continue
        vals = b.column(name).to_pylist()
        st = b.column("step").to_pylist() if "step" in b.schema.names else [None] * len(vals)
        steps += st
        values += vals
    order = np.argsort(np.asarray([s if s is not None else -1 for s in steps]), kind="stable")
    return np.asarray(steps, dtype=object)[order], [values[i] for i in order]


def transforms(rrd: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Every entity's static Transform3D as (3×3 linear part, translation); no temporal ones."""
    out: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for chunk in RrdReader(rrd).stream().to_chunks():
        b = chunk.to_record_batch()
        names = [n for n in b.schema.names if n.startswith("Transform3D:")]
        if not names:
            continue
        entity = b.schema.metadata[b"rerun:entity_path"].decode()
        assert "step" not in b.schema.names, f"{entity}: a transform that changes over time"
        known = {"Transform3D:translation", "Transform3D:scale", "Transform3D:mat3x3"}
        cols = {n: b.column(n).to_pylist()[-1] for n in names}
        extra = {n: v for n, v in cols.items() if n not in known and v is not None}
        assert not extra or all(n.endswith(("relation", "child_frame", "parent_frame")) for n in extra), extra
        t = np.asarray((cols.get("Transform3D:translation") or [[0, 0, 0]])[0], float)
        s = np.asarray((cols.get("Transform3D:scale") or [[1, 1, 1]])[0], float)
        m = cols.get("Transform3D:mat3x3")
        lin = (np.asarray(m[0], float).reshape(3, 3).T if m else np.eye(3)) @ np.diag(s)
        out[entity] = (lin, t)
    return out


def chain(tf: dict, entity: str) -> tuple[np.ndarray, np.ndarray]:
    """The affine map from ``entity``'s data to the root: its own transform, then its parents'."""
    lin, off = np.eye(3), np.zeros(3)
    parts = entity.strip("/").split("/")
    for k in range(len(parts), 0, -1):  # innermost first
        a = "/" + "/".join(parts[:k])
        if a in tf:
            L, t = tf[a]
            lin, off = L @ lin, L @ off + t
    return lin, off


def to_world(tf: dict, entity: str, pts: np.ndarray) -> np.ndarray:
    """Where the viewer draws ``entity``'s 2-D points, in the world frame's coordinates."""
    lin, off = chain(tf, entity)
    wl, wo = chain(tf, WORLD)
    p = np.c_[np.asarray(pts, float).reshape(-1, 2), np.zeros(len(np.asarray(pts).reshape(-1, 2)))]
    drawn = p @ lin.T + off
    return (np.linalg.solve(wl, (drawn - wo).T).T)[:, :2]


# ---- a log with a known front, on a grid far from the origin ----------------------------------
X0, DX, NX = 120.0, 7.5, 40          # x from 120 km, cells of 7.5 km (a translation and a scale)
Y0, DY, NY = 640.0, 5.0, 30
Y_FRONT, AMP, K, OMEGA = 715.0, 22.0, 2 * np.pi / 180.0, 0.21


def front_y(x: np.ndarray, t: int) -> np.ndarray:
    """The true front φ = 0 of the test field at step t: y = Y_FRONT + AMP sin(K x − Ω t)."""
    return Y_FRONT + AMP * np.sin(K * x - OMEGA * t)


def write_front_log(path: Path, *, steps: int = 12, n: int = 6, start_time: str | None = None,
                    time_unit_s: float | None = None) -> Path:
    """φ(x, y, t) = (y − front_y(x, t)) / 10, ḡn = (0, 1): p̃_j = front_y(x_j) − Y_FRONT exactly,
    true FPs on the front, vehicles a little off it, every third packet lost."""
    rng = np.random.default_rng(7)
    gx, gy = X0 + DX * np.arange(NX), Y0 + DY * np.arange(NY)
    sx = np.linspace(gx[3], gx[-4], n)
    cfg = {"dataset": "test-front", "instance": 3, "controller": "naive", "channel": "IL",
           "n_sites": n, "n_steps": steps, "dt_s": 3.0, "r_phi": 0.01, "r_phi_scaled": 0.02,
           "identification_rms": 10.0, "length_units": "km", "scalar_units": "1"}
    if start_time is not None:
        cfg["start_time"] = start_time
    if time_unit_s is not None:
        cfg["time_unit_s"] = time_unit_s
    zeros, ones = np.zeros(n), np.ones(n)
    with MissionRecorder(path, cfg, field_topic=True) as rec:
        for t in range(steps):
            p = front_y(sx, t) - Y_FRONT
            qt = p + rng.normal(0, 2.0, n)
            est = p + rng.normal(0, 1.0, n)
            lost = (np.arange(n) + t) % 3 == 0
            rec.write_step(t, {
                "/frontal_points/truth": {"p_tilde": p, "x": sx, "y": Y_FRONT + p},
                "/frontal_points/reference": {"p_bar_x": sx, "p_bar_y": np.full(n, Y_FRONT),
                                              "g_n_x": zeros, "g_n_y": ones, "G": np.full(n, 0.1),
                                              "level": zeros},
                "/frontal_points/estimate": {"p_tilde_hat": est, "p_tilde_std": np.full(n, 1.0)},
                "/vehicles/state": {"x": sx, "y": Y_FRONT + qt, "q_tilde": qt},
                "/vehicles/measurement": {"z_phi": (qt - p) / 10, "z_q": qt},
                "/network/sensor": {"delivered": ~lost},
                "/network/command": {"delivered": ~np.roll(lost, 1)},
                "/controller/command": {"u_commanded": est - qt, "u_applied": est - qt},
                "/field": {"x": gx, "y": gy, "phi": (gy[:, None] - front_y(gx, t)[None, :]) / 10.0},
            })
    return path


@pytest.fixture(scope="module")
def front(tmp_path_factory):
    d = tmp_path_factory.mktemp("front")
    log = write_front_log(d / "front.mcap", start_time="2014-06-01T00:00:00Z", time_unit_s=3600.0)
    out = d / "front.rrd"
    return log, out, export_rrd(log, out)


@pytest.fixture(scope="module")
def golden_rrd(tmp_path_factory):
    out = tmp_path_factory.mktemp("rrd") / "golden.rrd"
    return out, export_rrd(GOLDEN, out)


@pytest.fixture(scope="module")
def golden_log():
    return open_log(GOLDEN)


def on_level_within_a_cell(pts: np.ndarray, x: np.ndarray, y: np.ndarray, phi: np.ndarray,
                           level: float) -> np.ndarray:
    """True where the grid cell holding the point (or a neighbour: one cell of slack) has
    corners on both sides of ``level`` — the point lies on the level set within a grid cell."""
    i = np.clip(np.searchsorted(x, pts[:, 0]) - 1, 0, x.size - 2)
    j = np.clip(np.searchsorted(y, pts[:, 1]) - 1, 0, y.size - 2)
    ok = np.zeros(len(pts), bool)
    inside = ((pts[:, 0] >= x[0] - (x[1] - x[0])) & (pts[:, 0] <= x[-1] + (x[1] - x[0]))
              & (pts[:, 1] >= y[0] - (y[1] - y[0])) & (pts[:, 1] <= y[-1] + (y[1] - y[0])))
    for di in (-1, 0, 1):
        for dj in (-1, 0, 1):
            ii, jj = np.clip(i + di, 0, x.size - 2), np.clip(j + dj, 0, y.size - 2)
            c = np.stack([phi[jj, ii], phi[jj, ii + 1], phi[jj + 1, ii], phi[jj + 1, ii + 1]])
            ok |= (np.nanmin(c, 0) <= level) & (np.nanmax(c, 0) >= level)
    return ok & inside


# ---- the map is drawn where the log says -------------------------------------------------------
def test_no_world_data_under_another_transform(front):
    _, out, _ = front
    tf = transforms(out)
    for entity in WORLD_ENTITIES:
        lin, off = chain(tf, entity)
        wl, wo = chain(tf, WORLD)
        np.testing.assert_allclose(lin, wl, err_msg=entity)
        np.testing.assert_allclose(off, wo, err_msg=entity)


def check_map(out: Path, log: Path, *, contour: str = CONTOUR, cells: float = 1.0) -> None:
    """For every step: the contour (after all ancestor transforms) on φ = Φ, the true FPs on the
    contour and the vehicles where the log has them, each within ``cells`` grid cells."""
    lg = open_log(log)
    fld = lg["/field"]
    x, y, phi = fld["x"].values, fld["y"].values, fld["phi"].values
    dx, dy = x[1] - x[0], y[1] - y[0]
    level = float(np.nanmean(lg["/frontal_points/reference"]["level"].values))
    tf = transforms(out)
    c_steps, strips = column(out, contour, "LineStrips2D:strips")
    f_steps = fld["step"].values.tolist()
    assert list(c_steps) == f_steps
    tru = lg["/frontal_points/truth"]
    t_steps = tru["step"].values.tolist()
    v_steps, vpos = column(out, f"{WORLD}/vehicles", "Points2D:positions")
    p_steps, tpos = column(out, f"{WORLD}/fp/true", "Points2D:positions")
    vs = lg["/vehicles/state"]
    assert list(v_steps) == vs["step"].values.tolist() and list(p_steps) == t_steps
    for k, step in enumerate(f_steps):
        pts = to_world(tf, contour, np.concatenate([np.asarray(s, float) for s in strips[k]]))
        assert on_level_within_a_cell(pts, x, y, phi[k], level).all(), f"step {step}: contour off the front"
        r = t_steps.index(step)
        fps = np.stack([tru["x"].values[r], tru["y"].values[r]], -1)
        drawn_fps = to_world(tf, f"{WORLD}/fp/true", np.asarray(tpos[r], float))
        np.testing.assert_allclose(drawn_fps, fps, atol=1e-3 * max(abs(fps).max(), 1))
        # every true FP lies on the drawn contour within a grid cell
        d = np.hypot((pts[None, :, 0] - fps[:, None, 0]) / dx, (pts[None, :, 1] - fps[:, None, 1]) / dy)
        finite = np.isfinite(fps).all(1)
        assert (d.min(axis=1)[finite] <= cells * np.sqrt(2)).all(), f"step {step}: a true FP off the contour"
    for r, step in enumerate(v_steps):
        want = np.stack([vs["x"].values[r], vs["y"].values[r]], -1)
        got = to_world(tf, f"{WORLD}/vehicles", np.asarray(vpos[r], float))
        np.testing.assert_allclose(got, want, atol=1e-3 * max(abs(want).max(), 1))


def test_map_drawn_where_the_log_says(front):
    log, out, result = front
    assert result.field_frames == 12
    check_map(out, log)


def test_map_of_the_golden_log(golden_rrd):
    out, _ = golden_rrd
    check_map(out, GOLDEN)


def test_contour_against_the_closed_form(front):
    log, out, _ = front
    tf = transforms(out)
    steps, strips = column(out, CONTOUR, "LineStrips2D:strips")
    for k, step in enumerate(steps):
        pts = to_world(tf, CONTOUR, np.concatenate([np.asarray(s, float) for s in strips[k]]))
        # linear interpolation across a cell of a sine: error ≤ AMP (K·DX)²/8 + float32 rounding
        np.testing.assert_allclose(pts[:, 1], front_y(pts[:, 0], int(step)), atol=AMP * (K * DX) ** 2 / 8 + 1e-3)


def test_field_image_in_world_coordinates(golden_rrd, golden_log):
    out, result = golden_rrd
    fld = golden_log["/field"]
    phi = fld["phi"].values
    assert result.field_frames == phi.shape[0]
    steps, bufs = column(out, f"{WORLD}/field", "DepthImage:buffer")
    assert list(steps) == fld["step"].values.tolist()
    got = np.asarray(bufs[3], np.uint8).view(np.float32).reshape(phi.shape[1:])
    lo = np.nanmin(phi).astype(np.float32)
    np.testing.assert_array_equal(got, np.where(np.isfinite(phi[3]), phi[3], lo).astype(np.float32))
    tf = transforms(out)
    x, y = fld["x"].values, fld["y"].values
    centres = np.stack([np.arange(x.size) + 0.5, np.zeros(x.size) + 0.5], -1)
    np.testing.assert_allclose(to_world(tf, f"{WORLD}/field", centres)[:, 0], x, atol=1e-5)
    centres = np.stack([np.zeros(y.size) + 0.5, np.arange(y.size) + 0.5], -1)
    np.testing.assert_allclose(to_world(tf, f"{WORLD}/field", centres)[:, 1], y, atol=1e-5)
    assert not [e for e in transforms(out) if e.startswith(f"{WORLD}/field/")]


# ---- the other layers ------------------------------------------------------------------------
def test_vehicle_positions_equal_the_logs(golden_rrd, golden_log):
    out, result = golden_rrd
    st = golden_log["/vehicles/state"]
    steps, pos = column(out, f"{WORLD}/vehicles", "Points2D:positions")
    assert list(steps) == st["step"].values.tolist()
    want = np.stack([st["x"].values, st["y"].values], axis=-1).astype(np.float32)
    np.testing.assert_array_equal(np.asarray(pos, dtype=np.float32), want)
    assert result.steps == st.sizes["time"] and result.n_sites == golden_log.n_sites


def test_packet_fates_colour_the_vehicles_and_fill_the_events(golden_rrd, golden_log):
    out, _ = golden_rrd
    lost_s = ~golden_log["/network/sensor"]["delivered"].values
    lost_c = ~golden_log["/network/command"]["delivered"].values
    _, labels = column(out, f"{WORLD}/vehicles", "Points2D:labels")
    n = golden_log.n_sites
    assert all(row == [str(j) for j in range(n)] for row in labels)  # short, site numbers
    _, colors = column(out, f"{WORLD}/vehicles", "Points2D:colors")
    colors = np.asarray(colors)
    fate = lost_s.astype(int) + 2 * lost_c.astype(int)
    for f in range(4):  # one colour per fate, four distinct colours
        assert len(np.unique(colors[fate == f])) <= 1
    assert len({int(colors[fate == f][0]) for f in range(4) if (fate == f).any()}) == len(np.unique(fate))
    ev_steps, texts = column(out, "/events", "TextLog:text")
    any_lost = lost_s.any(1) | lost_c.any(1)
    steps = golden_log["/vehicles/state"]["step"].values
    assert list(ev_steps) == steps[any_lost].tolist()
    for row, t in zip(texts, np.flatnonzero(any_lost)):
        (text,) = row
        sensor = [int(j) for j in np.flatnonzero(lost_s[t])]
        command = [int(j) for j in np.flatnonzero(lost_c[t])]
        if sensor:
            assert f"sensor packet lost from vehicle(s) {', '.join(map(str, sensor))}" in text
        if command:
            assert f"command packet lost to vehicle(s) {', '.join(map(str, command))}" in text


def test_estimated_fps_trails_and_c2(golden_rrd, golden_log):
    out, _ = golden_rrd
    ref, est = golden_log["/frontal_points/reference"], golden_log["/frontal_points/estimate"]
    p_bar = np.stack([ref["p_bar_x"].values, ref["p_bar_y"].values], -1)
    g_n = np.stack([ref["g_n_x"].values, ref["g_n_y"].values], -1)
    want = (p_bar + g_n * est["p_tilde_hat"].values[..., None]).astype(np.float32)
    _, got = column(out, f"{WORLD}/fp/estimate", "Points2D:positions")
    np.testing.assert_allclose(np.asarray(got, np.float32), want, rtol=0, atol=2e-7 * np.abs(want).max())
    st = golden_log["/vehicles/state"]
    q = np.stack([st["x"].values, st["y"].values], -1).astype(np.float32)
    _, trails = column(out, f"{WORLD}/trails", "LineStrips2D:strips")
    t = 30
    for j in range(golden_log.n_sites):
        strip = np.asarray(trails[t][j], np.float32)
        np.testing.assert_array_equal(strip, q[t - len(strip) + 1: t + 1, j])
    _, segs = column(out, f"{WORLD}/c2", "LineStrips2D:strips")
    seg = np.asarray(segs[5], np.float64)  # (N, 2, 2)
    np.testing.assert_allclose(seg.mean(axis=1), p_bar[5], atol=1e-5)
    d = seg[:, 1] - seg[:, 0]
    np.testing.assert_allclose(d / np.linalg.norm(d, axis=1, keepdims=True), g_n[5], atol=1e-5)


def test_time_series_distinct_names_and_colours(golden_rrd, golden_log):
    out, _ = golden_rrd
    truth = golden_log["/frontal_points/truth"]["p_tilde"].values
    hat = golden_log["/frontal_points/estimate"]["p_tilde_hat"].values
    std = golden_log["/frontal_points/estimate"]["p_tilde_std"].values
    n = golden_log.n_sites
    for j in (0, n - 1):
        for kind, want in (("truth", truth[:, j]), ("estimate", hat[:, j]),
                           ("upper", hat[:, j] + 2 * std[:, j]), ("lower", hat[:, j] - 2 * std[:, j])):
            _, a = column(out, f"/series/site{j}/{kind}", "Scalars:scalars")
            np.testing.assert_allclose(np.ravel(a), want, rtol=0, atol=1e-12)
        _, e = column(out, f"/series/error/site{j}", "Scalars:scalars")
        np.testing.assert_allclose(np.ravel(e), hat[:, j] - truth[:, j], rtol=0, atol=1e-15)
    style = {}
    for ent in [f"/series/site0/{k}" for k in ("truth", "estimate", "upper")] + \
               [f"/series/error/site{j}" for j in range(n)]:
        _, c = column(out, ent, "SeriesLines:colors", static=True)
        _, nm = column(out, ent, "SeriesLines:names", static=True)
        style[ent] = (c[-1][0], nm[-1][0])
    site0 = [style[f"/series/site0/{k}"] for k in ("truth", "estimate", "upper")]
    assert len({c for c, _ in site0}) == 3 and len({nm for _, nm in site0}) == 3
    errors = [style[f"/series/error/site{j}"] for j in range(n)]
    assert len({c for c, _ in errors}) == n and len({nm for _, nm in errors}) == n


def test_blueprint_frames_the_sector_and_real_time(front):
    log, out, _ = front
    reader = RrdReader(out)
    assert reader.blueprints(), "the .rrd carries no default blueprint"
    assert rr.get_global_data_recording() is None  # the exporter never touched the global stream
    from pursuit_replay.scene import read_scene
    sc = read_scene(log)
    x0, x1, y0, y1 = sc.sector
    # every reference, true and estimated FP and every vehicle of the whole mission is inside,
    # with a margin of at least 10 % of the larger side on every side
    pts = np.concatenate([a.reshape(-1, 2) for a in (sc.p_bar, sc.p_true, sc.p_est, sc.q)])
    pts = pts[np.isfinite(pts).all(axis=1)]
    m = 0.1 * max(np.ptp(pts[:, 0]), np.ptp(pts[:, 1]))
    assert pts[:, 0].min() - x0 >= m and x1 - pts[:, 0].max() >= m
    assert pts[:, 1].min() - y0 >= m and y1 - pts[:, 1].max() >= m
    # the front's sector, not the basin: across the front it is narrower than the field's grid
    assert y1 - y0 < 0.9 * np.ptp(sc.field.y)
    # real time since the start: 3 h steps, utc from the start time
    steps, _ = column(out, f"{WORLD}/vehicles", "Points2D:positions")
    b = batches(out, f"{WORLD}/vehicles")[0]
    mt = np.asarray(b.column("mission_time").cast("int64").to_pylist())
    np.testing.assert_array_equal(mt, np.asarray(b.column("step").to_pylist()) * 3 * 3600 * 10**9)
    utc = np.asarray(b.column("utc").cast("int64").to_pylist())
    start = schema.parse_start_time("2014-06-01T00:00:00Z")
    np.testing.assert_array_equal(utc, start + mt)


# ---- robustness --------------------------------------------------------------------------------
@pytest.mark.skipif(not HAVE_RERUN_CLI, reason="the rerun CLI of the rerun-sdk wheel is not installed")
def test_rrd_verify_accepts_the_exports(golden_rrd, front):
    for out in (golden_rrd[0], front[1]):
        proc = subprocess.run([RERUN, "rrd", "verify", str(out)], capture_output=True, text=True, timeout=120)
        assert proc.returncode == 0, proc.stderr


def test_truncated_log_exports_what_it_holds(tmp_path):
    out = tmp_path / "cut.rrd"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        steps_there = open_log(FIXTURES / "truncated.mcap")["/vehicles/state"].sizes["time"]
    result = export_rrd(FIXTURES / "truncated.mcap", out)
    assert result.truncated and result.status == "truncated"
    _, pos = column(out, f"{WORLD}/vehicles", "Points2D:positions")
    assert len(pos) == steps_there
    _, levels = column(out, "/events", "TextLog:level")
    _, texts = column(out, "/events", "TextLog:text")
    errors = [t for (lv,), (t,) in zip(levels, texts) if lv == "ERROR"]
    assert len(errors) == 1 and "truncated" in errors[0]


def test_unreadable_log_bad_arguments_and_cli(tmp_path, capsys):
    with pytest.raises(LogError, match="CRC"):
        export_rrd(FIXTURES / "corrupt.mcap", tmp_path / "c.rrd")
    assert not (tmp_path / "c.rrd").exists()
    with pytest.raises(TypeError):
        export_rrd(GOLDEN, tmp_path / "g.rrd", 5)  # type: ignore[misc]
    with pytest.raises(TypeError):
        export_rrd(GOLDEN, tmp_path / "g.rrd", tral=5)  # type: ignore[call-arg]
    with pytest.raises(PursuitError, match="is a directory"):
        export_rrd(GOLDEN, tmp_path)
    assert main(["export", str(GOLDEN), "-o", str(tmp_path / "g.rrd")]) == 0
    assert (tmp_path / "g.rrd").stat().st_size > 10_000
    assert "wrote" in capsys.readouterr().err
    assert main(["export", str(FIXTURES / "not_mcap.mcap"), "-o", str(tmp_path / "n.rrd")]) == 2
    assert "not an MCAP file" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["g.rrd"]  # no temporary files left


def test_sector_holds_every_point_and_pads():
    from pursuit_replay.scene import sector_bounds

    rng = np.random.default_rng(3)
    front = np.stack([rng.uniform(100, 300, 4000), rng.uniform(900, 1000, 4000)], -1)
    far = np.array([[350.0, 850.0], [np.nan, 1e9]])  # one excursion; a NaN row is no point
    x0, x1, y0, y1 = sector_bounds(front, far)
    # every finite point inside, padded by 15 % of the larger side (x: 100 … 350 → 250)
    lo, hi = front.min(0), np.maximum(front.max(0), far[0])
    lo = np.minimum(lo, far[0])
    side = max(hi - lo)
    assert (x0, x1, y0, y1) == pytest.approx((lo[0] - 0.15 * side, hi[0] + 0.15 * side,
                                              lo[1] - 0.15 * side, hi[1] + 0.15 * side))
    assert sector_bounds(np.full((3, 2), np.nan)) == (-1.0, 1.0, -1.0, 1.0)


def test_front_contours_equal_contourpys_default_generator():
    """The direct serial generator gives contourpy.contour_generator's lines, NaN cells too."""
    import contourpy

    from pursuit_replay.scene import front_contours

    rng = np.random.default_rng(11)
    x, y = np.linspace(0, 2, 37), np.linspace(-1, 1, 23)
    phi = np.sin(3 * x)[None, None, :] + y[None, :, None] + 0.3 * rng.standard_normal((4, 23, 37))
    phi[1, 5:9, 10:14] = np.nan
    phi[2, :, 0] = np.nan
    got = front_contours(x, y, phi, 0.1)
    assert len(got) == 4 and all(len(lines) > 0 for lines in got)
    for k in range(4):
        z = np.ma.masked_invalid(phi[k])
        want = [ln for ln in contourpy.contour_generator(x, y, z, line_type="Separate").lines(0.1)
                if len(ln) > 1]
        assert len(got[k]) == len(want)
        for a, b in zip(got[k], want):
            np.testing.assert_array_equal(a, b)


def _cielab(rgb) -> np.ndarray:
    """sRGB (0–255) → CIELAB (D65), by the CIE / IEC 61966-2-1 formulas."""
    c = np.asarray(rgb, float)[..., :3] / 255
    c = np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
    m = np.array([[0.4124, 0.3576, 0.1805], [0.2126, 0.7152, 0.0722], [0.0193, 0.1192, 0.9505]])
    xyz = c @ m.T / np.array([0.95047, 1.0, 1.08883])
    d = 6 / 29
    f = np.where(xyz > d**3, np.cbrt(xyz), xyz / (3 * d**2) + 4 / 29)
    return np.stack([116 * f[..., 1] - 16, 500 * (f[..., 0] - f[..., 1]), 200 * (f[..., 1] - f[..., 2])], -1)


def test_site_colours_are_far_from_packet_fate_colours_and_each_other():
    """No trail / series colour may be mistaken for a vehicle's packet fate: CIE76 ΔE ≥ 25 from
    every fate colour (ΔE ≈ 2.3 is a just-noticeable difference) and from every other site."""
    from pursuit_replay.rerun_export import FATE_COLORS, SITE_PALETTE

    # the conversion itself, against published values: sRGB white is L* = 100, a* = b* = 0;
    # pure red (255, 0, 0) is L*a*b* ≈ (53.24, 80.09, 67.20)
    np.testing.assert_allclose(_cielab([255, 255, 255]), [100, 0, 0], atol=0.05)
    np.testing.assert_allclose(_cielab([255, 0, 0]), [53.24, 80.09, 67.20], atol=0.1)
    sites, fates = _cielab(SITE_PALETTE), _cielab(FATE_COLORS)
    assert len(SITE_PALETTE) >= 8  # the paper's 8 sites each have their own colour
    to_fate = np.linalg.norm(sites[:, None] - fates[None], axis=-1)
    assert to_fate.min() >= 25, to_fate.min(axis=1)
    pair = np.linalg.norm(sites[:, None] - sites[None], axis=-1)[np.triu_indices(len(sites), 1)]
    assert pair.min() >= 25
    # the fate colours are far apart from one another too
    fpair = np.linalg.norm(fates[:, None] - fates[None], axis=-1)[np.triu_indices(4, 1)]
    assert fpair.min() >= 25
