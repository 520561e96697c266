"""Tests of pursuit_replay.figures (paper Figs. 10 and 11) and `analyze --plots`.

The figures are checked for what can be checked without eyes: the PNG is written, is a PNG of
the size asked for (figsize × dpi, read from its IHDR chunk), and is not trivially small; the
noise level of Fig. 11 is the grid value nearest 0.82 on a *log* scale; bad requests raise.
(One rendering of each was inspected by eye when the module was written.)
"""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest

from pursuit_replay import figures
from pursuit_replay.analysis import analyze_logs
from pursuit_replay.cli import main
from pursuit_replay.errors import PursuitError

from recorders import recorder

N, T = 3, 30
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def png_size(path: Path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == PNG_MAGIC
    assert data[12:16] == b"IHDR"
    return struct.unpack(">II", data[16:24])


def write(path: Path, dataset: str, controller: str, r: float, instance: int, amp: float) -> None:
    cfg = dict(dataset=dataset, instance=instance, controller=controller, channel="IL", n_sites=N,
               n_steps=T, dt_s=1.0, r_phi=r, r_phi_scaled=r, identification_rms=1.0, length_units="km")
    with recorder.MissionRecorder(path, cfg) as rec:
        for t in range(T):
            p = np.sin(0.2 * t + np.arange(N) + instance)
            rec.write_step(t, {
                "/frontal_points/truth": {"p_tilde": p, "x": np.arange(N, dtype=float), "y": p},
                "/frontal_points/estimate": {"p_tilde_hat": p + amp * np.cos(0.5 * t + np.arange(N)),
                                             "p_tilde_std": np.full(N, amp)},
            })


@pytest.fixture(scope="module")
def sweep(tmp_path_factory):
    d = tmp_path_factory.mktemp("sweep")
    amps = {"loners": 0.3, "all-or-none": 0.25, "lower-bound": 0.1, "exact": 0.08}
    for ds in ("chained-mass", "double-gyre"):
        for ctrl, a in amps.items():
            if ctrl == "exact" and ds != "chained-mass":
                continue
            for r in (0.1, 0.5, 1.3):
                for i in range(2):
                    write(d / f"{ds}_{ctrl}_{r}_{i}.mcap", ds, ctrl, r, i, a * (1 + r))
    return d, analyze_logs(d)


def test_fig10_png(sweep, tmp_path):
    _, res = sweep
    out = figures.fig10(res, tmp_path / "f10.png", dpi=100)
    w, h = png_size(out)
    # 1 + 2 panels of 3.6 in, 3.6 in tall, at 100 dpi
    assert (w, h) == (round(3.6 * 3 * 100), round(3.6 * 100))
    assert out.stat().st_size > 20_000


def test_fig11_png_and_choices(sweep, tmp_path):
    _, res = sweep
    out = figures.fig11(res, tmp_path / "f11.png", dpi=80)
    w, h = png_size(out)
    assert (w, h) == (9 * 80, round(2.9 * 2 * 80))
    assert out.stat().st_size > 20_000
    with pytest.raises(PursuitError, match="site 7"):
        figures.fig11(res, tmp_path / "x.png", site=7)
    with pytest.raises(PursuitError, match="instance 5"):
        figures.fig11(res, tmp_path / "x.png", instance=5)


def test_nearest_r_phi_is_on_a_log_scale():
    # 0.82 is nearer 0.5 linearly (0.32 vs 0.48) but nearer 1.3 in log (0.461 vs 0.495)
    assert figures.nearest_r_phi(np.array([0.5, 1.3]), 0.82) == 1.3
    assert figures.nearest_r_phi(np.array([0.1, 0.82, 10.0]), 0.82) == 0.82
    with pytest.raises(PursuitError):
        figures.nearest_r_phi(np.array([np.nan]), 0.82)


def test_fig10_without_baseline_still_draws(tmp_path):
    d = tmp_path / "logs"
    d.mkdir()
    for r in (0.1, 1.0):
        write(d / f"l{r}.mcap", "synthetic", "loners", r, 0, 0.2)
    out = figures.fig10(analyze_logs(d), tmp_path / "f.png", dpi=60)
    assert png_size(out) == (round(3.6 * 2 * 60), round(3.6 * 60))


def test_cli_plots(sweep, tmp_path, capsys):
    d, _ = sweep
    assert main(["analyze", str(d), "--plots", str(tmp_path / "plots"), "--r-phi", "0.5"]) == 0
    err = capsys.readouterr().err
    for name in ("fig10.png", "fig11.png"):
        p = tmp_path / "plots" / name
        assert p.stat().st_size > 20_000 and name in err


def _covered(fig) -> int:
    """Points of the figure's curves (vertices and 25 points along each segment, in display
    coordinates) that fall inside a legend's box."""
    fig.canvas.draw()
    rend = fig.canvas.get_renderer()
    boxes = [lg.get_window_extent(rend) for lg in fig.legends]
    boxes += [ax.get_legend().get_window_extent(rend) for ax in fig.axes if ax.get_legend()]
    assert boxes, "the figure has no legend"
    hits = 0
    for ax in fig.axes:
        for line in ax.get_lines():
            x, y = (np.asarray(v, float) for v in line.get_data())
            ok = np.isfinite(x) & np.isfinite(y)
            if ok.sum() == 0 or line.get_label().startswith("_") and line.get_linestyle() in (":",):
                continue  # the dotted zero line is a reference, not data
            xy = line.get_transform().transform(np.column_stack([x[ok], y[ok]]))
            s = np.linspace(0, 1, 25)[:, None, None]
            pts = (xy[:-1][None] * (1 - s) + xy[1:][None] * s).reshape(-1, 2) if len(xy) > 1 else xy
            for b in boxes:
                hits += int(((pts[:, 0] >= b.x0) & (pts[:, 0] <= b.x1)
                             & (pts[:, 1] >= b.y0) & (pts[:, 1] <= b.y1)).sum())
    # nor an axis label or tick label
    for ax in fig.axes:
        texts = [ax.xaxis.label, ax.yaxis.label, ax.title, *ax.get_xticklabels(), *ax.get_yticklabels()]
        for t in texts:
            if t.get_text() and t.get_visible():
                e = t.get_window_extent(rend)
                hits += sum(bool(e.overlaps(b)) for b in boxes)
    return hits


def test_fig10_legends_cover_no_curve_and_name_every_controller(sweep):
    _, res = sweep
    fig = figures.fig10_figure(res)
    assert _covered(fig) == 0
    (key,) = fig.legends
    assert sorted(t.get_text() for t in key.get_texts()) == ["all-or-none", "exact", "loners"]
    left = fig.axes[0].get_legend()
    assert sorted(t.get_text() for t in left.get_texts()) == ["chained-mass", "chained-mass (exact)",
                                                              "double-gyre"]


def test_fig10_axis_labels_stay_inside_the_figure_and_clear_of_the_title(sweep):
    """A y label taller than its panel runs out of it, over the figure's title."""
    _, res = sweep
    fig = figures.fig10_figure(res)
    fig.canvas.draw()
    rend = fig.canvas.get_renderer()
    whole = fig.bbox
    title = fig._suptitle.get_window_extent(rend)
    for ax in fig.axes:
        for label in (ax.xaxis.label, ax.yaxis.label):
            if not label.get_text():
                continue
            e = label.get_window_extent(rend)
            assert whole.x0 <= e.x0 and e.x1 <= whole.x1 and whole.y0 <= e.y0 and e.y1 <= whole.y1
            assert not e.overlaps(title), label.get_text()


def test_the_overlap_check_sees_a_legend_over_curves(sweep):
    """The check itself: a legend put inside a panel, over its curves, is caught."""
    _, res = sweep
    fig = figures.fig10_figure(res)
    ax = fig.axes[1]
    ax.legend(loc="center", fontsize=30)
    assert _covered(fig) > 0


def test_fig10_shows_a_curve_hidden_under_another(tmp_path):
    """Two controllers with the same errors (Non-reacting and Loners on the chained mass): the
    second is drawn hollow and dashed around the first, and the panel's title names the pair."""
    d = tmp_path / "same"
    d.mkdir()
    for ctrl, a in {"loners": 0.3, "non-reacting": 0.3, "lower-bound": 0.1}.items():
        for r in (0.1, 0.5, 1.3):
            for i in range(2):
                write(d / f"cm_{ctrl}_{r}_{i}.mcap", "chained-mass", ctrl, r, i, a * (1 + r))
    fig = figures.fig10_figure(analyze_logs(d))
    panel = fig.axes[1]
    lines = {ln.get_label(): ln for ln in panel.get_lines() if not ln.get_label().startswith("_")}
    assert set(lines) == {"loners", "non-reacting"}
    a, b = lines["loners"], lines["non-reacting"]
    np.testing.assert_array_equal(a.get_ydata(), b.get_ydata())  # the same numbers...
    hollow = [ln for ln in (a, b) if ln.get_mfc() == "none"]
    assert len(hollow) == 1
    second = hollow[0]
    first = a if second is b else b
    assert second.get_mfc() == "none" and second.get_linestyle() == "--"  # ...both visible
    assert second.get_markersize() > first.get_markersize()
    assert first.get_mfc() != "none" and first.get_linestyle() == "-"
    assert f"{second.get_label()} = {first.get_label()}" in panel.get_title()
    assert _covered(fig) == 0


def test_fig10_distinct_curves_keep_the_plain_style(sweep):
    _, res = sweep
    fig = figures.fig10_figure(res)
    for ax in fig.axes[1:]:
        assert "the same errors" not in ax.get_title()
        for ln in ax.get_lines():
            if not ln.get_label().startswith("_"):
                assert ln.get_linestyle() == "-" and ln.get_mfc() != "none", ln.get_label()
