"""The public Python API: the README's ten-line study (a recipe built in code, 50 missions
recorded, analyzed, one figure) runs as written, and its numbers agree between the campaign's
own mission results and the analyzer reading the logs back."""

from __future__ import annotations

import runpy
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest

import recorders

EXAMPLE = '''
import matplotlib.pyplot as plt
from pursuit_replay import analyze
from recorders import Campaign, parse_recipe

recipe = parse_recipe({"dataset": {"source": "chained-mass", "members": 50},
                       "split": {"identification": 25, "simulation": 25},
                       "controllers": ["loners", "naive"], "noise": {"r_phi": [0.82]}})
campaign = Campaign(recipe)
outcomes = campaign.run_tasks(campaign.tasks, "logs")      # 2 controllers × 25 instances
table = analyze("logs").summary.sel(dataset="chained-mass", r_phi=0.82)
plt.bar(table.controller, table.normalized_rms_error, yerr=table.ci95)
plt.ylabel("RMS error / RMS p̃ (Fig. 10)"); plt.savefig("fig10.png")
'''


def test_every_public_name_resolves():
    for name in recorders.__all__:
        assert getattr(recorders, name) is not None, name
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        recorders.nope  # noqa: B018


def test_the_ten_line_study_runs_as_written(tmp_path, monkeypatch):
    monkeypatch.setenv("PURSUIT_REPLAY_CACHE", str(tmp_path / "cache"))
    monkeypatch.setenv("MPLBACKEND", "Agg")
    monkeypatch.chdir(tmp_path)
    script = tmp_path / "study.py"
    script.write_text(EXAMPLE)
    assert len([line for line in EXAMPLE.strip().splitlines() if line.strip()]) <= 12
    ns = runpy.run_path(str(script))
    assert ns["recipe"].origin == "<recipe>"  # built in code, no TOML file
    outcomes = ns["outcomes"]
    assert len(outcomes) == 50 and {o.status for o in outcomes} == {"complete"}
    assert len(list(Path("logs").rglob("*.mcap"))) == 50
    assert Path("fig10.png").stat().st_size > 10_000
    # the campaign's results (from the missions in memory) and the analyzer's (from the logs)
    by_controller = defaultdict(list)
    for o in outcomes:
        by_controller[o.name.split("/")[1]].append(o.normalised_rms)
    table = ns["table"]
    for c, values in by_controller.items():
        got = float(table["normalized_rms_error"].sel(controller=c))
        assert got == pytest.approx(np.mean(values), rel=1e-12), c
        assert int(table["n_missions"].sel(controller=c)) == 25
