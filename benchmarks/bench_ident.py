"""Benchmark of stochastic subspace identification (paper §4.2).

Target: identification of 8 sites × 176 steps × 25 realizations at order 16 in ≤ 20 ms. The
figure is printed beside

* the cost of one QR of the same stacked block-Hankel matrix (the floor of the method: one QR
  and small dense algebra after it), and
* if ``nfoursid`` is importable, nfoursid (PO-MOESP, one series only) on the same data spliced
  into one series,

with the slowest pole (spectral radius) each method finds against the true chained mass's
e^(−bg/2) ≈ 0.995. Data: :func:`recorders.ensembles.chained_mass.chained_mass` (Table 2).

Run: ``python benchmarks/bench_ident.py [--json] [--quick]``. Timings on a busy machine are
noisy (the BLAS threads of a 2-core machine compete with other processes): run it alone.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

__all__ = ["bench", "main"]

_SITES, _STEPS, _MEMBERS, _ORDER = 8, 176, 25, 16


def _median_ms(fn: Callable[[], Any], repeat: int) -> tuple[float, float]:
    fn()  # warm-up
    ts = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(ts), 1e3 * min(ts)


def _single_thread_child(quick: bool, seed: int) -> dict[str, Any] | None:
    """The same timings in a child process with one BLAS thread (small matrices gain nothing
    from threads, and on a busy 2-core machine threaded BLAS calls spin against other work)."""
    import subprocess

    root = str(Path(__file__).resolve().parent.parent)  # the checkout: benchmarks/ beside it
    path = os.pathsep.join(p for p in (root, os.environ.get("PYTHONPATH", "")) if p)
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1",
               PYTHONPATH=path)
    cmd = [sys.executable, "-m", "benchmarks.bench_ident", "--json", "--inner", "--seed",
           str(seed)]
    if quick:
        cmd.append("--quick")
    try:
        res = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300, check=True)
        return dict(json.loads(res.stdout.strip().splitlines()[-1]))
    except (OSError, subprocess.SubprocessError, ValueError, IndexError):
        return None


def bench(
    *, quick: bool = False, seed: int = 0, future: int = 4, past: int = 4, inner: bool = False
) -> dict[str, Any]:
    """Time identification, its QR floor and (optionally) nfoursid on the chained mass.

    Returns
    -------
    dict
        ``identification_ms`` (median), ``identification_min_ms``, ``qr_ms`` (median of one QR
        of the stacked block-Hankel matrix), ``qr_min_ms``, ``hankel_rows``, ``hankel_cols``,
        ``slowest_pole_true``, ``slowest_pole_ours``, ``identification_1thread_ms`` and
        ``qr_1thread_ms`` (the same in a child process with one BLAS thread), and, with
        nfoursid, ``nfoursid_s`` and ``slowest_pole_nfoursid``; plus the machine context (load
        average, BLAS threads env).
    """
    from recorders.ensembles.chained_mass import chained_mass
    from recorders.identification import identify_stochastic

    cm = chained_mass(members=_MEMBERS, steps=_STEPS, seed=seed)
    y = np.ascontiguousarray(np.asarray(cm.p_tilde.transpose("member", "time", "site").values, float))
    rho_true = float(np.max(np.abs(np.linalg.eigvals(np.asarray(cm.A_d)))))
    repeat = 5 if quick else 30

    model = identify_stochastic(y, _ORDER, future=future, past=past)
    ident_ms, ident_min = _median_ms(lambda: identify_stochastic(y, _ORDER, future=future, past=past), repeat)

    k = future + past
    win = np.lib.stride_tricks.sliding_window_view(y, k, axis=1)
    HT = np.ascontiguousarray(win.transpose(0, 1, 3, 2)).reshape(-1, k * _SITES)
    qr_ms, qr_min = _median_ms(lambda: np.linalg.qr(HT, mode="r"), repeat)

    out: dict[str, Any] = {
        "identification_ms": round(ident_ms, 2),
        "identification_min_ms": round(ident_min, 2),
        "qr_ms": round(qr_ms, 2),
        "qr_min_ms": round(qr_min, 2),
        "ratio_to_qr": round(ident_ms / qr_ms, 2) if qr_ms > 0 else None,
        "target_ms": 20.0,
        "hankel_rows": int(k * _SITES),
        "hankel_cols": int(HT.shape[0]),
        "sites": _SITES,
        "steps": _STEPS,
        "members": _MEMBERS,
        "order": _ORDER,
        "future": future,
        "past": past,
        "slowest_pole_true": round(rho_true, 5),
        "slowest_pole_ours": round(model.spectral_radius, 5),
        "repeats": repeat,
        "load_average_1min": round(os.getloadavg()[0], 2) if hasattr(os, "getloadavg") else None,
        "blas_threads_env": os.environ.get("OPENBLAS_NUM_THREADS") or os.environ.get("OMP_NUM_THREADS") or "default",
        "data": "recorders.ensembles.chained_mass (Table 2), paper initial condition",
    }
    if inner:
        return out
    child = _single_thread_child(quick, seed)
    if child is not None:
        out["identification_1thread_ms"] = child["identification_ms"]
        out["qr_1thread_ms"] = child["qr_ms"]
    try:
        import pandas as pd
        from nfoursid.nfoursid import NFourSID
    except ImportError:
        out["nfoursid"] = "not installed"
        return out
    spliced = y.reshape(-1, _SITES)  # realizations end to end: what a one-series tool must do
    df = pd.DataFrame(spliced, columns=[f"y{j}" for j in range(_SITES)])
    t0 = time.perf_counter()
    nf = NFourSID(df, output_columns=list(df.columns), num_block_rows=future)
    nf.subspace_identification()
    ss, _ = nf.system_identification(rank=_ORDER)
    out["nfoursid_s"] = round(time.perf_counter() - t0, 3)
    out["slowest_pole_nfoursid"] = round(float(np.max(np.abs(np.linalg.eigvals(ss.a)))), 5)
    out["nfoursid"] = "nfoursid 1.x PO-MOESP on the 25 realizations spliced into one series"
    return out


def _format(d: dict[str, Any]) -> str:
    lines = [
        f"stochastic identification, {d['sites']} sites × {d['steps']} steps × {d['members']} "
        f"realizations, order {d['order']}, future/past {d['future']}/{d['past']}:",
        f"  identify_stochastic   {d['identification_ms']:8.2f} ms median "
        f"(min {d['identification_min_ms']:.2f}; target ≤ {d['target_ms']:.0f} ms)",
        f"  one QR of the stacked {d['hankel_cols']} × {d['hankel_rows']} Hankel data "
        f"{d['qr_ms']:.2f} ms median (min {d['qr_min_ms']:.2f}); identification = "
        f"{d['ratio_to_qr']}× that",
    ]
    if "identification_1thread_ms" in d:
        lines.append(
            f"  with one BLAS thread: identify_stochastic {d['identification_1thread_ms']:.2f} ms, "
            f"QR {d['qr_1thread_ms']:.2f} ms (median)"
        )
    if "nfoursid_s" in d:
        lines.append(f"  nfoursid, spliced     {d['nfoursid_s'] * 1e3:8.0f} ms")
    lines.append(
        f"  slowest pole: true {d['slowest_pole_true']:.4f}, ours {d['slowest_pole_ours']:.4f}"
        + (f", nfoursid {d['slowest_pole_nfoursid']:.4f}" if "slowest_pole_nfoursid" in d else "")
    )
    lines.append(f"  (load average {d['load_average_1min']}, BLAS threads {d['blas_threads_env']})")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python benchmarks/bench_ident.py", description=__doc__.split("\n")[0])
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--quick", action="store_true", help="fewer repeats")
    parser.add_argument("--seed", type=int, default=0, help="seed of the chained-mass ensemble")
    parser.add_argument("--inner", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    d = bench(quick=args.quick, seed=args.seed, inner=args.inner)
    print(json.dumps(d) if args.json else _format(d))
    return 0


def run(*, quick: bool = False) -> dict[str, Any]:
    """Identification time beside one QR of the same stacked block-Hankel data."""
    d = bench(quick=quick)
    return {"figures": [{
        "key": "identification_ms",
        "label": f"identification (order {d['order']}, {d['sites']} × {d['steps']} × "
                 f"{d['members']})",
        "value": d["identification_ms"], "unit": "ms",
        "baseline_label": f"one QR of the stacked {d['hankel_cols']} × {d['hankel_rows']} "
                          "Hankel data",
        "baseline": d["qr_ms"], "ratio": d["identification_ms"] / d["qr_ms"],
        "higher_is_better": False, "target": f"≤ {d['target_ms']:.0f} ms",
        "note": f"slowest pole: true {d['slowest_pole_true']}, identified "
                f"{d['slowest_pole_ours']}",
    }], **d}


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
