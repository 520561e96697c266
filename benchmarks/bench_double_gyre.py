"""Benchmark of the double-gyre ensemble (paper §5.2): ``python benchmarks/bench_double_gyre.py``.

Times the default ensemble (25 members × 176 output steps on the 64 × 128 grid) with the spin-up
taken from the cache (its own cost is reported separately: computed now if it was not cached),
and sets the time per model step per member beside the cost of one bare Poisson solve (type-1
DST forward, scale, inverse) for the same block of members at the same precision. The target is
≤ 2 minutes for the ensemble on a 2-core machine, most of it inside the Poisson solves.

``--json`` prints one JSON object instead of the table.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from typing import Any

import numpy as np

from recorders.ensembles.double_gyre import GyreParameters, PoissonSolver, _Block, double_gyre, spin_up

__all__ = ["run_bench", "main"]


def _best(fn: Any, *, repeat: int = 7, number: int = 50) -> float:
    fn()
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        for _ in range(number):
            fn()
        best = min(best, (time.perf_counter() - t0) / number)
    return best


def run_bench(
    *,
    members: int = 25,
    steps: int = 176,
    block: int = 5,
    workers: int | None = None,
    dtype: str = "float32",
    progress: bool = True,
) -> dict[str, Any]:
    """Run the benchmark and return its figures (seconds and milliseconds)."""
    params = GyreParameters()
    ny, nx = params.interior_shape
    solver = PoissonSolver(nx, ny, params.dx, dtype=dtype)  # type: ignore[arg-type]
    zb = np.random.default_rng(0).standard_normal((block, ny, nx)).astype(dtype)
    poisson_before = _best(lambda: solver.solve(zb))
    t0 = time.perf_counter()
    spin = spin_up(params, cache=True, progress=progress)
    spin_wall = time.perf_counter() - t0
    # one isolated AB3 step of a block at the spun-up state (tendency = 1 Poisson solve)
    blk = _Block(params, block, np.dtype(dtype))
    zs = np.ascontiguousarray(np.repeat(spin.zeta[None], block, axis=0), blk.dtype).reshape(-1)
    blk.advance(zs, 3, 1e-5, 0)
    step_block = _best(lambda: blk.advance(zs, 1, 1e-5, 3), number=20)
    t0 = time.perf_counter()
    ds = double_gyre(members=members, steps=steps, seed=0, block=block, workers=workers,
                     dtype=dtype, cache="spin-up", progress=progress)  # type: ignore[arg-type]
    total = time.perf_counter() - t0
    compute = float(ds.attrs["compute_seconds"])
    substeps = float(ds.attrs["mean_substeps_per_output"])
    model_steps = substeps * (steps - 1)
    per_step_member_ms = 1e3 * compute / (model_steps * members)
    poisson_block_ms = 1e3 * min(poisson_before, _best(lambda: solver.solve(zb)))
    poisson_member_ms = poisson_block_ms / block
    step_member_ms = 1e3 * step_block / block
    n_poisson = int(ds.attrs["poisson_solves"])
    spread = np.asarray(ds.phi.astype("float64").std("member").mean(("y", "x")).values)
    marks = [k for k in (0, 25, 50, 75, 100, 125, 150, steps - 1) if k < steps]
    return {
        "grid": f"{params.n} x {2 * params.n} cells ({nx} x {ny} interior points)",
        "members": members,
        "output_steps": steps,
        "block": block,
        "workers": workers if workers is not None else f"auto ({min(os.cpu_count() or 1, -(-members // block))})",
        "dtype": dtype,
        "spinup_from_cache": bool(spin.from_cache),
        "spinup_compute_s": round(float(spin.seconds), 3),
        "spinup_wall_s": round(spin_wall, 3),
        "ensemble_total_s": round(total, 3),
        "ensemble_compute_s": round(compute, 3),
        "substeps_per_output": round(substeps, 2),
        "model_steps": int(round(model_steps)),
        "ms_per_step_per_member": round(per_step_member_ms, 4),
        "isolated_ms_per_step_per_member": round(step_member_ms, 4),
        "isolated_step_over_poisson": round(step_member_ms / poisson_member_ms, 3),
        "poisson_solve_block_ms": round(poisson_block_ms, 4),
        "poisson_solve_per_member_ms": round(poisson_member_ms, 4),
        "in_run_step_over_poisson": round(per_step_member_ms / poisson_member_ms, 3),
        "poisson_share_of_compute": round(n_poisson * poisson_block_ms / 1e3 / compute, 3),
        "poisson_solves": n_poisson,
        "target_s": 120.0,
        "within_target": bool(total <= 120.0),
        "spread_at_output": {int(k): float(f"{spread[k]:.4g}") for k in marks},
        "machine": f"{platform.machine()}, {os.cpu_count()} CPUs, load {os.getloadavg()[0]:.2f}",
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python benchmarks/bench_double_gyre.py", description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--members", type=int, default=25)
    ap.add_argument("--steps", type=int, default=176)
    ap.add_argument("--block", type=int, default=5)
    ap.add_argument("--workers", type=int, default=None, help="threads (default: one per CPU)")
    ap.add_argument("--dtype", choices=("float32", "float64"), default="float32")
    args = ap.parse_args(argv)
    res = run_bench(members=args.members, steps=args.steps, block=args.block, workers=args.workers,
                    dtype=args.dtype, progress=not args.json)
    if args.json:
        print(json.dumps(res))
        return 0
    print("double-gyre ensemble benchmark")
    for k, v in res.items():
        print(f"  {k:28s} {v}")
    return 0


def run(*, quick: bool = False) -> dict[str, Any]:
    """The double-gyre ensemble's build time beside one bare Poisson solve (in the note).

    ``quick`` builds 5 members instead of 25 (the paper's size takes about two minutes).
    """
    d = run_bench(members=5 if quick else 25, progress=False)
    ratio = d.get("in_run_step_over_poisson", d.get("step_over_poisson"))
    note = "; ".join([
        f"{d.get('ms_per_step_per_member')} ms per model step per member"
        + (f" = {ratio}× one bare Poisson solve" if ratio is not None else ""),
        f"one Poisson solve {d.get('poisson_solve_per_member_ms')} ms per member (the baseline)",
        f"spin-up {'from the cache' if d.get('spinup_from_cache') else 'computed'}"
        f" ({d.get('spinup_wall_s')} s)",
    ])
    return {"figures": [{
        "key": "double_gyre_s",
        "label": f"double-gyre ensemble ({d.get('members')} members × {d.get('output_steps')} "
                 f"outputs, {d.get('dtype')})",
        "value": d["ensemble_total_s"], "unit": "s", "baseline_label": None, "baseline": None,
        "ratio": None, "higher_is_better": False,
        "target": f"≤ {float(d.get('target_s', 120)):.0f} s", "note": note,
    }], **d}


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
