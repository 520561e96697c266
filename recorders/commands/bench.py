"""``pursuit-replay bench``: the workbench's speed figures beside their baselines.

The benchmarks live in the top-level ``benchmarks/`` folder of a source checkout (beside
``recorders/``), not in the installed packages; this command finds that folder, runs every
``benchmarks/bench_<area>.py`` (or ``--only`` some) and prints each figure beside the baseline
measured in the same run. An installed copy without a checkout says so in one line.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

__all__ = ["HELP", "add_arguments", "run", "find_benchmarks"]

HELP = "speed figures (missions/s, messages/s, sweep speed-up, ...) beside baselines"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true",
                        help="print one JSON object (every area's figures and details)")
    parser.add_argument("--quick", action="store_true", help="smaller sizes (a few minutes)")
    parser.add_argument("--only", metavar="a,b", default=None,
                        help="run only these areas (bench_<area>.py in benchmarks/)")


def find_benchmarks(root: str | Path | None = None) -> Any:
    """The checkout's ``benchmarks`` package, imported from ``root/benchmarks`` (default: the
    folder above ``recorders``).

    Raises
    ------
    PursuitError
        No ``benchmarks/`` there (an installed copy without its source checkout).
    """
    import importlib
    import sys

    from pursuit_replay.errors import PursuitError

    base = Path(root) if root is not None else Path(__file__).resolve().parents[2]
    folder = base / "benchmarks"
    if not (folder / "__init__.py").is_file():
        raise PursuitError(
            f"no benchmarks/ folder at {folder}: the benchmarks live in a source checkout of "
            "pursuit_replay (run pursuit-replay bench from one)"
        )
    if str(base) not in sys.path:
        sys.path.insert(0, str(base))
    mod = importlib.import_module("benchmarks")
    if Path(mod.__file__).resolve().parent != folder.resolve():
        raise PursuitError(f"another 'benchmarks' package is imported ({mod.__file__}), not "
                           f"{folder}")
    return mod


def run(args: argparse.Namespace) -> int:
    from pursuit_replay.errors import PursuitError

    bench = find_benchmarks()
    only = [a.strip() for a in args.only.split(",") if a.strip()] if args.only else None
    try:
        report = bench.run_all(quick=args.quick, only=only)
    except ValueError as exc:
        raise PursuitError(f"--only: {exc}") from None
    print(bench.to_json(report) if args.json else bench.format_report(report))
    return 1 if report["failed"] else 0
