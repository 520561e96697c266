"""Benchmark of sweeps (§6.2.2): the speed-up of 2 worker processes over 1, beside what two
independent CPU-bound processes reach on this machine at the same time.

Run ``python benchmarks/bench_sweep.py [--quick]`` or ``pursuit-replay bench --only sweep``.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

__all__ = ["run", "bench_sweep", "parallel_ceiling"]


def _spin(n: int) -> float:
    """A fixed CPU-bound workload like a mission's (small matrix products and Python steps);
    returns its CPU seconds."""
    import numpy as np

    c0 = time.process_time()
    rng = np.random.default_rng(0)
    a = rng.standard_normal((24, 24)) / 10
    x = np.ones(24)
    for _ in range(n):
        x = a @ x + 1e-3
        x = x / (1.0 + float(x @ x))
    return time.process_time() - c0


def parallel_ceiling(workers: int = 2, *, n: int = 400_000, reps: int = 2) -> dict[str, float]:
    """What ``workers`` independent CPU-bound processes achieve on this machine right now.

    The same fixed workload (:func:`_spin`) runs in one worker process, then once in each of
    ``workers`` processes at the same time, alternately ``reps`` times (fastest of each kept).
    ``ceiling = workers · t₁ / t_w`` is the speed-up a perfectly parallel program could show
    here and now: ``workers`` on an idle machine with as many free cores, less when they are
    shared (other load, SMT siblings, a busy virtual machine host).
    """
    import concurrent.futures as cf

    from recorders.sweep import worker_context

    ctx = worker_context()
    t1 = tw = float("inf")
    with cf.ProcessPoolExecutor(workers, mp_context=ctx) as pool:
        list(pool.map(_spin, [1000] * workers))  # start the processes
        for _ in range(max(1, reps)):
            t0 = time.perf_counter()
            pool.submit(_spin, n).result()
            t1 = min(t1, time.perf_counter() - t0)
            t0 = time.perf_counter()
            list(pool.map(_spin, [n] * workers))
            tw = min(tw, time.perf_counter() - t0)
    return {"one_s": t1, "all_s": tw, "ceiling": workers * t1 / tw}


def bench_sweep(
    *,
    instances: int = 8,
    r_phi: tuple[float, ...] = (0.05, 0.82, 10.0),
    controllers: tuple[str, ...] | None = None,
    recipe: str = "chained-mass",
    workers: int = 2,
    repeat: int = 1,
    ceiling_work: int = 400_000,
    keep_dir: str | os.PathLike[str] | None = None,
) -> dict[str, Any]:
    """The same sweep with 1 worker and with ``workers``.

    With ``repeat`` > 1 the two are run alternately that many times and the fastest of each
    is kept. Before any timing, a one-mission warm-up sweep starts the worker forkserver (which
    imports the mission modules once) and fills the scenario cache, as the first sweep of a
    session would; its wall time is reported as ``cold_start_s``. Both timed runs then create
    their own pool (fork, load the cached scenario set, design) — the speed-up is wall clock,
    pool start-up included. The two log folders are compared byte for byte (determinism).
    """
    from recorders import recipes as _recipes
    from recorders.sweep import run_sweep

    base = _recipes.apply_overrides(
        _recipes.load_recipe(recipe), instances=instances, r_phi=list(r_phi),
        controllers=list(controllers) if controllers else None,
    )
    n_tasks = len(_recipes.expand(base))
    with contextlib.ExitStack() as stack:
        if keep_dir is None:
            root = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="bench_sweep_")))
        else:
            root = Path(keep_dir)
            root.mkdir(parents=True, exist_ok=True)
        t0 = time.perf_counter()
        run_sweep(base, out_dir=root / "warm-up", workers=workers, progress=False,
                  analyze=False, instances=1, controllers=[base.controllers[0]],
                  r_phi=[base.noise.r_phi_scaled[0]])
        cold_s = time.perf_counter() - t0
        runs: dict[int, Any] = {}
        wall: dict[int, float] = {}
        ceilings: list[float] = []
        for rep in range(max(1, repeat)):  # interleaved, best of each: robust to other load
            ceilings.append(parallel_ceiling(workers, n=ceiling_work)["ceiling"])  # meanwhile
            for w in (1, workers):
                out = root / f"workers-{w}"
                if rep:
                    shutil.rmtree(out)
                t0 = time.perf_counter()
                run = run_sweep(base, out_dir=out, workers=w, progress=False, analyze=False)
                dt = time.perf_counter() - t0
                if run.failures:
                    raise RuntimeError(
                        f"bench sweep with {w} worker(s): {len(run.failures)} missions failed, "
                        f"first: {run.failures[0].name}: {run.failures[0].error}"
                    )
                if dt < wall.get(w, float("inf")):
                    wall[w], runs[w] = dt, run
        files = sorted(p.relative_to(root / "workers-1") for p in (root / "workers-1").rglob("*.mcap"))
        identical = len(files) == n_tasks and all(
            (root / "workers-1" / f).read_bytes() == (root / f"workers-{workers}" / f).read_bytes()
            for f in files
        )
    return {
        "recipe": base.name,
        "missions": n_tasks,
        "instances": instances,
        "controllers": list(base.controllers),
        "r_phi_scaled": list(base.noise.r_phi_scaled),
        "cold_start_s": cold_s,
        "sweep_1_worker_s": wall[1],
        f"sweep_{workers}_workers_s": wall[workers],
        "speedup": wall[1] / wall[workers],
        # the best a perfectly parallel program reached here during the runs (see
        # parallel_ceiling): the speed-up is to be read against it
        "parallel_ceiling": float(sorted(ceilings)[len(ceilings) // 2]),
        "missions_per_s_1_worker": n_tasks / wall[1],
        f"missions_per_s_{workers}_workers": n_tasks / wall[workers],
        "logs_identical": identical,
        "cpu_ms_per_mission_1_worker": 1e3 * runs[1].mission_cpu_s / n_tasks,
        f"cpu_ms_per_mission_{workers}_workers": 1e3 * runs[workers].mission_cpu_s / n_tasks,
        # CPU the missions got / (wall × workers): 1 on an idle machine, lower when others run
        "busy_fraction_1_worker": runs[1].mission_cpu_s / wall[1],
        f"busy_fraction_{workers}_workers": runs[workers].mission_cpu_s / (wall[workers] * workers),
        "load_average_1min": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
    }


def run(*, quick: bool = False) -> dict[str, Any]:
    """The sweep's speed-up figure with its same-run ceiling."""
    d = bench_sweep(instances=4 if quick else 40, repeat=1 if quick else 2)
    note = (
        f"1 worker {d['sweep_1_worker_s']:.2f} s, 2 workers {d['sweep_2_workers_s']:.2f} s (each "
        f"starts its pool; the first sweep also starts the worker forkserver: "
        f"{d['cold_start_s']:.1f} s here); {d['missions_per_s_2_workers']:.1f} missions/s on 2 "
        f"workers; workers busy {100 * d['busy_fraction_1_worker']:.0f} % / "
        f"{100 * d['busy_fraction_2_workers']:.0f} % of their wall time; logs byte-identical: "
        f"{d['logs_identical']}"
    )
    speedup = d["speedup"]
    return {
        "figures": [{
            "key": "speedup_2_workers", "label": f"sweep speed-up, 2 workers ({d['missions']} "
            "missions)", "value": speedup, "unit": "×",
            "baseline_label": "2 independent CPU-bound processes, now",
            "baseline": d["parallel_ceiling"], "ratio": speedup / d["parallel_ceiling"],
            "higher_is_better": True, "target": "≥ 1.8×", "note": note,
        }],
        **d,
    }


if __name__ == "__main__":  # pragma: no cover
    print(json.dumps(run(quick="--quick" in sys.argv[1:]), indent=2, default=str))
