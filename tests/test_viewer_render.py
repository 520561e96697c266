"""The export, opened in the real Rerun web viewer (headless Chromium, software WebGL2).

Uses the shared viewer check ``render_rrd.sh`` (``../shared/viewer`` beside the clone, as in CI;
``$VIEWER_CHECK_SCRIPT`` overrides): it serves the ``.rrd`` with ``rerun --serve-web``, opens the
viewer, waits for the recording, screenshots start, middle and end, and exits non-zero when the
page, a view or the viewer reports an error (1) or the view stays empty or blank (2). Skipped,
with the reason shown, only where node is not installed. Slow (a browser start and a WebGL
software renderer), but it runs in CI.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from pursuit_replay.rerun_export import export_rrd
from test_rerun_export import write_front_log

ROOT = Path(__file__).resolve().parent.parent


def render_script() -> Path | None:
    given = os.environ.get("VIEWER_CHECK_SCRIPT")
    candidates = [Path(given)] if given else []
    candidates += [ROOT.parent / "shared" / "viewer" / "render_rrd.sh",
                   ROOT.parent.parent / "shared" / "viewer" / "render_rrd.sh"]
    return next((c for c in candidates if c.is_file()), None)


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("node") is None, reason="node is not installed: no headless browser to render with")
def test_export_renders_in_the_real_viewer(tmp_path):
    script = render_script()
    assert script is not None, ("the viewer check render_rrd.sh was not found beside the clone "
                                "(../shared/viewer) nor at $VIEWER_CHECK_SCRIPT")
    log = write_front_log(tmp_path / "front.mcap", steps=12, start_time="2014-06-01T00:00:00Z",
                          time_unit_s=3600.0)
    rrd = tmp_path / "front.rrd"
    export_rrd(log, rrd)
    out = tmp_path / "render"
    env = dict(os.environ, RERUN=str(Path(sys.executable).with_name("rerun")), RERUN_ANALYTICS="0")
    if not Path(env["RERUN"]).is_file():
        env.pop("RERUN")
    proc = subprocess.run(["bash", str(script), str(rrd), str(out), "--timeout", "240"],
                          capture_output=True, text=True, timeout=900, env=env)
    report = proc.stdout + proc.stderr
    assert proc.returncode == 0, f"viewer check failed (exit {proc.returncode}):\n{report[-4000:]}"
    summary = json.loads((out / "summary.json").read_text())
    shots = summary["screenshots"]
    assert len(shots) >= 4 and all(Path(s["file"]).stat().st_size > 10_000 for s in shots)
    assert all(s["colors"] > 50 for s in shots), "a screenshot is nearly uniform"
    timelines = {t["name"] for t in summary["recording"]["timelines"]}
    assert {"mission_time", "step", "utc"} <= timelines
    views = summary["views"]
    (map_view,) = [v for v in views if v["class"] == "2D" or v.get("origin") == "/map"]
    assert map_view["visible"] and not [r for r in map_view["reports"] if "error" in str(r).lower()]
    assert not [v for v in views if any("error" in str(r).lower() for r in v["reports"])]
