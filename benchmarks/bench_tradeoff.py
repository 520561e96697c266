"""Benchmark of a deployment trade-off study's parts (§7): what a heterogeneous fleet costs.

``run(quick=...)`` returns JSON-able figures, each beside its baseline measured in the same run,
interleaved so machine load affects both alike:

* ``mission_heterogeneous_ms`` — one unrecorded 176-step chained-mass mission (8 vehicles) of
  Lower Bound with a per-vehicle R_φ = diag(r_φ m_j) (four good sensors, four cheap ones);
  baseline ``mission_homogeneous_ms``, the same mission with one scalar R_φ;
* ``design_heterogeneous_ms`` — designing Lower Bound with the per-vehicle R_φ; baseline
  ``design_homogeneous_ms`` with the scalar;
* ``study_expand_ms`` — validating the built-in ``tradeoff-chained-mass`` study (10 points,
  4,800 missions: every point a full recipe validation) and listing its missions; baseline
  ``recipe_load_ms``, loading the plain ``chained-mass`` recipe once.

Run it as ``python benchmarks/bench_tradeoff.py [--quick]``.
"""

from __future__ import annotations

import json
import sys
import time
from typing import Any

import numpy as np

__all__ = ["run"]


def _best(fn: Any, repeat: int) -> float:
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best * 1e3


def run(*, quick: bool = False) -> dict[str, Any]:
    """The figures, each with its baseline (milliseconds, best of several runs)."""
    from benchmarks.bench_mission import bench_scenario
    from recorders.controllers import design_controller
    from recorders.mission import MissionSpec, run_mission
    from recorders.recipes import load_recipe
    from recorders.tradeoff import load_study

    sc = bench_scenario()
    r_phi = 0.5 * sc.mean_abs_G**2
    m = np.array([0.1] * 4 + [4.0] * 4)
    kw = dict(model=sc.model, local_model=sc.local_model, G=sc.G)
    repeat = 3 if quick else 7

    def design(vec: bool) -> Any:
        return design_controller("lower-bound", r_phi=r_phi * m if vec else r_phi, **kw)

    d_hom, d_het = design(False), design(True)

    def mission(vec: bool) -> Any:
        spec = MissionSpec.for_scenario(sc, channel="PC", alpha=(1.0,) * 8, beta=(1.0,) * 8,
                                        r_phi=r_phi, seed=3, r_phi_multipliers=m if vec else None)
        return run_mission(sc, d_het if vec else d_hom, spec)

    out: dict[str, Any] = {}
    pairs = (("mission_heterogeneous_ms", lambda: mission(True)),
             ("mission_homogeneous_ms", lambda: mission(False)),
             ("design_heterogeneous_ms", lambda: design(True)),
             ("design_homogeneous_ms", lambda: design(False)),
             ("study_expand_ms", lambda: load_study("tradeoff-chained-mass").tasks()),
             ("recipe_load_ms", lambda: load_recipe("chained-mass")))
    times = {k: [] for k, _ in pairs}
    for _ in range(repeat):  # interleaved
        for k, fn in pairs:
            times[k].append(_best(fn, 1))
    for k, v in times.items():
        out[k] = round(min(v), 3)
    out["mission_ratio"] = round(out["mission_heterogeneous_ms"] / out["mission_homogeneous_ms"], 3)
    out["design_ratio"] = round(out["design_heterogeneous_ms"] / out["design_homogeneous_ms"], 3)
    out["study_missions"] = len(load_study("tradeoff-chained-mass").tasks())
    return out


if __name__ == "__main__":
    print(json.dumps(run(quick="--quick" in sys.argv[1:]), indent=2))
