"""The workbench's speed figures, each beside a baseline measured in the same run.

Every ``benchmarks/bench_<area>.py`` exposes ``run(*, quick: bool = False) -> dict``: a JSON-able
dict whose ``"figures"`` is a list of :func:`figure` dicts (a value, its unit, and the baseline
measured beside it), plus whatever details the area keeps. :func:`run_all` discovers every such
module in this folder and runs it; ``pursuit-replay bench`` and ``python -m benchmarks`` print
the table (or the JSON). A failing area is reported with its reason; the others still run.
Timings on a busy machine are noisy: run the benchmarks alone.

The folder lives in a source checkout, outside the packages: nothing in ``pursuit_replay`` or
``recorders`` imports it, and it holds no copy of library code.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import platform
import sys
import time
import traceback
from collections.abc import Sequence
from pathlib import Path
from typing import Any

__all__ = ["figure", "discover", "run_all", "format_report", "main"]

HERE = Path(__file__).resolve().parent


def figure(
    key: str,
    label: str,
    value: float | None,
    unit: str,
    baseline_label: str | None = None,
    baseline: float | None = None,
    *,
    higher_is_better: bool = True,
    target: str = "",
    note: str = "",
) -> dict[str, Any]:
    """One speed figure and the baseline measured in the same run, as a plain dict.

    ``ratio = value / baseline`` (``None`` without a baseline); ``higher_is_better`` says how
    to read it.
    """
    ratio = None if value is None or not baseline else float(value) / float(baseline)
    return {"key": key, "label": label, "value": value, "unit": unit,
            "baseline_label": baseline_label, "baseline": baseline, "ratio": ratio,
            "higher_is_better": higher_is_better, "target": target, "note": note}


def discover() -> list[str]:
    """The areas in this folder: ``bench_<area>.py`` -> ``<area>``, sorted."""
    return sorted(p.stem[len("bench_"):] for p in HERE.glob("bench_*.py"))


def _module(area: str) -> Any:
    return importlib.import_module(f"{__name__}.bench_{area}")


def run_all(
    *, quick: bool = False, only: Sequence[str] | None = None, progress: bool = True
) -> dict[str, Any]:
    """Run every area (or ``only`` those); ``{"areas": {area: result}, "failed": {area: why},
    "quick", "elapsed_s", "machine"}``. An unknown area in ``only`` is an error."""
    areas = discover()
    if only:
        unknown = sorted(set(only) - set(areas))
        if unknown:
            raise ValueError(f"no benchmark {', '.join(unknown)}; there are {', '.join(areas)}")
        areas = [a for a in areas if a in only]
    t_start = time.perf_counter()
    results: dict[str, Any] = {}
    failed: dict[str, str] = {}
    for area in areas:
        if progress:
            print(f"bench: {area} ...", file=sys.stderr, flush=True)
        t0 = time.perf_counter()
        try:
            result = _module(area).run(quick=quick)
        except Exception as exc:  # noqa: BLE001 - one area never stops the others
            tb = traceback.extract_tb(exc.__traceback__)
            where = f" at {Path(tb[-1].filename).name}:{tb[-1].lineno}" if tb else ""
            failed[area] = f"{type(exc).__name__}: {exc}{where}"
            continue
        results[area] = {**result, "bench_s": time.perf_counter() - t0}
    return {
        "areas": results, "failed": failed, "quick": quick,
        "elapsed_s": time.perf_counter() - t_start,
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(),
                    "platform": platform.platform()},
    }


def _fmt(x: float | None, unit: str) -> str:
    if x is None:
        return "—"
    if unit in ("×", "ratio"):
        return f"{x:.2f}{'×' if unit == '×' else ''}"
    if abs(x) >= 1000:
        return f"{x:,.0f} {unit}"
    if abs(x) >= 10:
        return f"{x:.1f} {unit}"
    return f"{x:.3g} {unit}"


def format_report(report: dict[str, Any]) -> str:
    """The figures of :func:`run_all` as a table: value, baseline, ratio, target; then notes."""
    rows = [("figure", "value", "baseline (same run)", "", "ratio", "target")]
    notes = []
    for area, result in report["areas"].items():
        for f in result.get("figures", ()):
            ratio = f.get("ratio")
            rows.append((
                f"{area}: {f['label']}", _fmt(f["value"], f["unit"]), f.get("baseline_label") or "",
                _fmt(f.get("baseline"), f["unit"]) if f.get("baseline_label") else "",
                f"{ratio:.2f}" if ratio is not None else "", f.get("target", ""),
            ))
            if f.get("note"):
                notes.append(f"- {area}: {f['label']}: {f['note']}")
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = [f"pursuit-replay bench{' --quick' if report['quick'] else ''}: {len(rows) - 1} "
             f"figures in {report['elapsed_s']:.0f} s on {report['machine']['cpus']} CPUs"]
    for i, r in enumerate(rows):
        lines.append("  ".join(c.ljust(w) if j in (0, 2, 5) else c.rjust(w)
                               for j, (c, w) in enumerate(zip(r, widths))).rstrip())
        if i == 0:
            lines.append("  ".join("-" * w for w in widths))
    if notes:
        lines += ["", "notes:", *notes]
    if report["failed"]:
        lines += ["", "failed:"] + [f"- {a}: {why}" for a, why in report["failed"].items()]
    return "\n".join(lines)


def _json_default(obj: Any) -> Any:
    import numpy as np

    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    return str(obj)


def to_json(report: dict[str, Any]) -> str:
    return json.dumps(report, indent=2, default=_json_default)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--quick", action="store_true", help="smaller sizes")
    parser.add_argument("--only", metavar="a,b", default=None,
                        help=f"run only these areas ({', '.join(discover())})")
    args = parser.parse_args(argv)
    only = [a.strip() for a in args.only.split(",") if a.strip()] if args.only else None
    report = run_all(quick=args.quick, only=only)
    print(to_json(report) if args.json else format_report(report))
    return 1 if report["failed"] else 0
