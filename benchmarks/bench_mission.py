"""Benchmark of the closed-loop mission loop (§4.3–4.4, §6.1) on the chained mass (§5.1).

A 176-step, 8-vehicle chained-mass mission (state 16 + 8) flown with and without recording to
MCAP, beside a bare NumPy Kalman predict-and-update of the same size (24 states, 16
measurements) × 176 steps, measured in the same process, interleaved round by round so machine
load affects both alike. The chained mass and its models are the library's own
(:func:`recorders.ensembles.chained_mass`, :func:`recorders.identification.identify_stochastic`).

Run ``python benchmarks/bench_mission.py [--quick]`` or ``pursuit-replay bench --only mission``.
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["run", "bare_kalman_step_us", "bench_scenario"]

STEPS = 176
N_SITES = 8


def bench_scenario(seed: int = 0) -> Any:
    """A chained-mass Scenario of a held-out member, with models identified on 25 members."""
    from recorders.ensembles.chained_mass import chained_mass
    from recorders.identification import identify_local, identify_stochastic
    from recorders.mission import chained_mass_scenario

    cm = chained_mass(members=30, steps=STEPS, seed=seed)
    data = np.asarray(cm.p_tilde)[:25]
    model = identify_stochastic(data, 2 * N_SITES)
    local = identify_local(data)
    rms = float(np.sqrt(np.mean(data**2)))
    return chained_mass_scenario(cm, instance=27, model=model, local_model=local,
                                 identification_rms=rms)


def bare_kalman_step_us(n: int = 24, m: int = 16, *, number: int = 2000, repeat: int = 5,
                        seed: int = 0) -> float:
    """Microseconds per bare NumPy Kalman predict + update (dense, n states, m outputs)."""
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(n, n))
    a *= 0.95 / np.max(np.abs(np.linalg.eigvals(a)))
    h = rng.normal(size=(m, n))
    q, r = np.eye(n), np.eye(m)
    z = rng.normal(size=m)
    x, p = np.zeros(n), np.eye(n)
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        for _ in range(number):
            x = a @ x
            p = a @ p @ a.T + q
            s = h @ p @ h.T + r
            k = np.linalg.solve(s, h @ p).T
            x = x + k @ (z - h @ x)
            p = p - k @ s @ k.T
        best = min(best, (time.perf_counter() - t0) / number)
    return best * 1e6


def run(*, quick: bool = False, controller: str = "lower-bound") -> dict[str, Any]:
    """Missions per second with and without recording, and the bare-KF baseline."""
    from recorders.campaign import record_mission
    from recorders.channels import PAPER_ALPHA, PAPER_BETA
    from recorders.controllers import PAPER_PAIRING, design_controller
    from recorders.mission import MissionSpec, run_mission

    repeat, missions = (3, 5) if quick else (7, 10)
    sc = bench_scenario()
    r_phi = 0.82 * sc.mean_abs_G**2
    channel = PAPER_PAIRING[controller][1]
    t0 = time.perf_counter()
    design = design_controller(controller, model=sc.model, local_model=sc.local_model,
                               exact=sc.exact, G=sc.G, r_phi=r_phi, alpha=PAPER_ALPHA,
                               beta=PAPER_BETA)
    design_ms = (time.perf_counter() - t0) * 1e3

    def spec(i: int) -> MissionSpec:
        return MissionSpec.for_scenario(sc, channel=channel, alpha=PAPER_ALPHA,
                                        beta=PAPER_BETA, r_phi=r_phi, seed=i)

    run_mission(sc, design, spec(0))  # warm-up
    plain, recorded, bare = [], [], []
    with tempfile.TemporaryDirectory() as tmp:
        for rnd in range(repeat):
            bare.append(bare_kalman_step_us(number=500, repeat=1))
            t0 = time.perf_counter()
            for i in range(missions):
                run_mission(sc, design, spec(i))
            plain.append((time.perf_counter() - t0) / missions * 1e3)
            t0 = time.perf_counter()
            for i in range(missions):
                record_mission(sc, design, spec(i), Path(tmp) / f"m{rnd}_{i}.mcap")
            recorded.append((time.perf_counter() - t0) / missions * 1e3)
    plain_ms, rec_ms, kf_us = min(plain), min(recorded), min(bare)
    loop_us = plain_ms * 1e3 / STEPS
    kf_missions_per_s = 1e6 / (kf_us * STEPS)
    return {
        "figures": [{
            "key": "missions_per_s", "label": "mission loop incl. recording",
            "value": 1e3 / rec_ms, "unit": "missions/s",
            "baseline_label": f"bare numpy KF (24 states) × {STEPS} steps",
            "baseline": kf_missions_per_s, "ratio": (1e3 / rec_ms) / kf_missions_per_s,
            "higher_is_better": True, "target": "≥ 50 missions/s per core",
            "note": f"{rec_ms:.1f} ms per recorded mission, {plain_ms:.1f} ms without recording; "
                    f"loop {loop_us:.0f} µs/step = {loop_us / kf_us:.2f}× the bare KF "
                    f"({kf_us:.1f} µs); {controller} under {channel}",
        }],
        "mission_ms_no_recording": plain_ms,
        "mission_ms_with_recording": rec_ms,
        "missions_per_s_no_recording": 1e3 / plain_ms,
        "missions_per_s_with_recording": 1e3 / rec_ms,
        "loop_us_per_step": loop_us,
        "bare_kf_us_per_step": kf_us,
        "ratio_loop_to_bare_kf": loop_us / kf_us,
        "design_ms": design_ms,
        "controller": controller,
        "channel": channel,
        "steps": STEPS,
    }


if __name__ == "__main__":  # pragma: no cover
    print(json.dumps(run(quick="--quick" in sys.argv[1:]), indent=2))
