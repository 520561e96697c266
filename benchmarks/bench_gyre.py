"""Benchmark of the double-gyre ensemble of paper §5.2 (the default, Hopf regime).

Measures, in one run and beside its baseline:

* the ensemble: 50 members × 176 output steps (25 identification + 25 simulation, §6.2.2) on
  the 64 × 128 grid, from the cached tilted steady state, with the default SSP-RK3 stepping,
  against the target of 2 minutes on two cores; the time per tendency evaluation per member
  beside one bare Poisson solve (type-1 DST forward, scale, inverse) for a block of members at
  the same precision, measured in the same run — an evaluation costs one solve plus the Arakawa
  Jacobian, a RK3 step three evaluations;
* the integrators: a small ensemble (5 members × 21 outputs from the same start) with SSP-RK3
  and with the earlier AB3 stepping, in the same run;
* the continuation: the tilted steady state computed from scratch (relaxation, then Newton
  continuation in δ_I) and read back from the cache, beside one banded LU of its Jacobian
  (the unit of a Newton iteration).

``run(quick=True)`` builds 10 members × 40 steps instead (same code path). Run as a script:
``python benchmarks/bench_gyre.py [--quick] [--json]``. The machine is shared: the load
average before and after is part of the result.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from typing import Any

import numpy as np

__all__ = ["run", "main"]


def _best(fn: Any, *, repeat: int = 5, number: int = 20) -> float:
    fn()
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        for _ in range(number):
            fn()
        best = min(best, (time.perf_counter() - t0) / number)
    return best


def run(*, quick: bool = False) -> dict[str, Any]:
    """Run the benchmark; JSON-able figures (seconds, milliseconds), each with its baseline."""
    import importlib

    dg = importlib.import_module("recorders.ensembles.double_gyre")
    members, steps = (10, 40) if quick else (50, 176)
    block, dtype = 5, "float32"
    load_before = os.getloadavg()
    hopf = dg.REGIMES["hopf"]
    params = dg.GyreParameters(n=64, rossby=hopf["rossby"], reynolds=hopf["reynolds"])
    ny, nx = params.interior_shape
    solver = dg.PoissonSolver(nx, ny, params.dx, dtype=dtype)
    zb = np.random.default_rng(0).standard_normal((block, ny, nx)).astype(dtype)
    poisson_block = _best(lambda: solver.solve(zb))

    # the continuation: from scratch (into a private cache), then read back from the cache
    with tempfile.TemporaryDirectory() as tmp:
        old = os.environ.get("PURSUIT_REPLAY_CACHE")
        os.environ["PURSUIT_REPLAY_CACHE"] = tmp
        try:
            t0 = time.perf_counter()
            tilt = dg.tilted_steady_state(params, cache=True)
            cold = time.perf_counter() - t0
            t0 = time.perf_counter()
            dg.tilted_steady_state(params, cache=True)
            warm = time.perf_counter() - t0
        finally:
            if old is None:
                os.environ.pop("PURSUIT_REPLAY_CACHE", None)
            else:
                os.environ["PURSUIT_REPLAY_CACHE"] = old
    from recorders.threads import single_threaded_blas

    jac = dg.steady_jacobian(params, tilt.psi)
    lu_s = _best(single_threaded_blas(lambda: dg._lu(jac)), repeat=3, number=1)
    # make sure the user cache holds the tilted state, so the ensemble below times only itself
    dg.tilted_steady_state(params, cache=True)

    # the two integrators on the same small ensemble, same run
    small: dict[str, float] = {}
    evals: dict[str, float] = {}
    for integrator in ("rk3", "ab3"):
        t0 = time.perf_counter()
        s = dg.double_gyre(members=block, steps=21, seed=0, block=block, dtype=dtype,
                           cache="spin-up", progress=False, integrator=integrator, workers=1)
        small[integrator] = time.perf_counter() - t0
        evals[integrator] = float(s.attrs["poisson_solves"])
    # one tendency evaluation of a block at the tilted state, beside the bare Poisson solve
    blk = dg._Block(params, block, np.dtype(dtype))
    zt = np.ascontiguousarray(np.repeat(tilt.zeta[None], block, 0), dtype).reshape(-1)
    ft = np.zeros_like(zt)
    evaluation_block = _best(lambda: blk.tendency(zt, ft))

    t0 = time.perf_counter()
    ds = dg.double_gyre(members=members, steps=steps, seed=0, block=block, dtype=dtype,
                        cache="spin-up", progress=False)
    total = time.perf_counter() - t0
    compute = float(ds.attrs["compute_seconds"])
    substeps = float(ds.attrs["mean_substeps_per_output"])
    n_out = steps - 1 + int(ds.attrs["burn_in_outputs"])
    n_blocks = -(-members // block)
    evaluations = float(ds.attrs["poisson_solves"]) / n_blocks  # per member (block-wide solves)
    per_eval_member_ms = 1e3 * min(evaluation_block, _best(lambda: blk.tendency(zt, ft))) / block
    poisson_member_ms = 1e3 * min(poisson_block, _best(lambda: solver.solve(zb))) / block
    target = 120.0 * (members * n_out) / (50 * 185)  # the 2-minute target, scaled in quick mode
    return {
        "ensemble": f"{members} members x {steps} outputs (+{n_out - steps + 1} burn-in), "
                    f"64 x 128 cells, {dtype}, blocks of {block}",
        "ensemble_s": round(total, 2),
        "ensemble_target_s": round(target, 2),
        "ensemble_within_target": bool(total <= target),
        "integrator": str(ds.attrs["integrator"]),
        "substeps_per_output": round(substeps, 1),
        "tendency_evaluations_per_output": round(evaluations / n_out, 1),
        "ms_per_evaluation_per_member": round(per_eval_member_ms, 4),
        "baseline_poisson_solve_per_member_ms": round(poisson_member_ms, 4),
        "evaluation_over_poisson": round(per_eval_member_ms / poisson_member_ms, 2),
        "ensemble_compute_s": round(compute, 2),
        "small_ensemble_rk3_s": round(small["rk3"], 3),
        "baseline_small_ensemble_ab3_s": round(small["ab3"], 3),
        "small_ensemble_evaluations_rk3_over_ab3": round(evals["rk3"] / evals["ab3"], 3),
        "continuation_from_scratch_s": round(cold, 2),
        "continuation_cached_s": round(warm, 3),
        "baseline_jacobian_lu_s": round(lu_s, 3),
        "continuation_newton_iterations": int(tilt.iterations),
        "cpus": os.cpu_count(),
        "load_average_before": [round(v, 2) for v in load_before],
        "load_average_after": [round(v, 2) for v in os.getloadavg()],
        "machine": platform.machine(),
        "quick": bool(quick),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="bench_gyre.py", description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="10 members x 40 steps")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args(argv)
    res = run(quick=args.quick)
    if args.json:
        print(json.dumps(res))
    else:
        for k, v in res.items():
            print(f"{k:40s} {v}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    sys.exit(main())
