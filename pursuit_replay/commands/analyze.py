"""``pursuit-replay analyze``: the paper's Fig. 10 table (§6.2.2) from mission logs alone.

Prints the normalised RMS estimation error per dataset, controller and Rφ/mean(|G|)² (markdown
by default, ``--csv`` or ``--json``), the crossovers (e.g. the Rφ above which All-or-none beats
Loners) and the logs left out (truncated, failed, incomplete, unreadable, duplicated), and
optionally writes the Fig. 10 and Fig. 11 style PNGs (``--plots DIR``).

Logs of a deployment trade-off study (``pursuit-replay tradeoff``; their configuration names
its axes) are grouped by every axis found, or by ``--by NAME[,NAME]`` (the others pooled), and
the deployment questions are answered in words (``--target E`` for the vehicles needed) and,
with ``--plots``, in figures (:mod:`pursuit_replay.tradeoff`).

Output streams. The table (or CSV/JSON) goes to stdout. With ``--csv`` the crossovers and the
left-out logs go to stderr as text (CSV holds the table only); with ``--json`` they are part of
the JSON list (``"kind": "crossover"`` / ``"left_out"`` rows after the ``"summary"`` rows, each
left-out row with its one-line ``reason``) and a one-line note of the left-out count goes to
stderr. Every left-out log is named with the same one-line reason ``pursuit-replay info`` gives
for it; one malformed log never stops the table of the good ones. Topics outside the schema are
ignored, named once on stderr.
"""

from __future__ import annotations

import argparse
import sys

__all__ = ["HELP", "add_arguments", "run"]

HELP = (
    "tabulate the normalised RMS estimation error of mission logs (paper Fig. 10), name the "
    "crossovers and the logs left out, optionally write the Fig. 10/11 PNGs"
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("logs", nargs="+", metavar="LOGS_OR_DIR",
                        help="mission logs (.mcap) and/or directories searched recursively")
    fmt = parser.add_mutually_exclusive_group()
    fmt.add_argument("--json", action="store_true",
                     help="print a JSON list of rows (summary, then crossover and left_out rows)")
    fmt.add_argument("--csv", action="store_true", help="print the summary table as CSV")
    parser.add_argument("--plots", metavar="DIR", default=None,
                        help="write fig10.png and fig11.png (paper style) into DIR")
    parser.add_argument("--r-phi", metavar="X", dest="r_phi", type=float, default=0.82,
                        help="noise level Rφ/mean(|G|)² of the Fig. 11 time series "
                        "(the nearest grid value is used; default 0.82, the paper's)")
    parser.add_argument("--site", metavar="J", type=int, default=0,
                        help="site shown in Fig. 11 (default 0)")
    parser.add_argument("--workers", metavar="N", type=int, default=1,
                        help="processes reading logs in parallel (default 1)")
    parser.add_argument("--reader", choices=("fast", "replay"), default="fast",
                        help="decode only the two topics the table needs (default) or every "
                        "topic through pursuit_replay.replay.open_log; both use the one log "
                        "reader and give identical numbers")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    # deployment trade-off studies (pursuit_replay.tradeoff)
    parser.add_argument("--by", metavar="NAME[,NAME]", default=None,
                        help="trade-off study logs: group by these axes (default: every axis "
                        "found in the configurations; n_sites, link_quality, burst_length, "
                        "r_phi_multipliers, r_q)")
    parser.add_argument("--target", metavar="E", type=float, default=None,
                        help="trade-off study logs: the normalised error a deployment must "
                        "reach (answers 'how many vehicles')")


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from pursuit_replay.analysis import analyze_logs
    from pursuit_replay.errors import PursuitError

    if args.workers < 1:
        raise PursuitError(f"--workers must be a positive integer, got {args.workers}")
    if _is_study(args):
        return _run_study(args)
    analysis = analyze_logs(args.logs, workers=args.workers, reader=args.reader,
                            progress=not args.no_progress and sys.stderr.isatty())
    if analysis.ignored_topics:
        names = ", ".join(f"{t} (in {n} log{'s' if n > 1 else ''})"
                          for t, n in analysis.ignored_topics.items())
        print(f"pursuit-replay analyze: warning: ignoring topic(s) not in the schema: {names}",
              file=sys.stderr)
    if args.json:
        print(analysis.to_json())
        if analysis.left_out:
            print(f"pursuit-replay analyze: {len(analysis.left_out)} of {analysis.n_logs} logs left "
                  "out (see the \"left_out\" rows)", file=sys.stderr)
    elif args.csv:
        sys.stdout.write(analysis.to_csv())
        print(analysis.crossover_text(), file=sys.stderr)
        print(analysis.left_out_text(), file=sys.stderr)
    else:
        print(analysis.to_markdown())
    if args.plots:
        from pursuit_replay.figures import write_figures

        written = write_figures(analysis, Path(args.plots), r_phi=args.r_phi, site=args.site,
                                reader=args.reader)
        for p in written:
            print(f"wrote {p}", file=sys.stderr)
    return 0


# --- deployment trade-off studies: logs whose configuration names study axes -----------------


def _is_study(args: argparse.Namespace) -> bool:
    from pursuit_replay.analysis import collect_logs
    from pursuit_replay.tradeoff import is_study_log

    if args.by is not None or args.target is not None:
        return True
    files = collect_logs(args.logs)
    return is_study_log(files[0])


def _run_study(args: argparse.Namespace) -> int:
    from pathlib import Path

    from pursuit_replay.errors import PursuitError
    from pursuit_replay.tradeoff import analyze_study

    by = None
    if args.by is not None:
        by = [b.strip() for b in args.by.split(",") if b.strip()]
        if not by:
            raise PursuitError(f"--by: give axis names, got {args.by!r}")
    if args.target is not None and not args.target > 0:
        raise PursuitError(f"--target must be a normalised error > 0, got {args.target}")
    study = analyze_study(args.logs, by=by, target=args.target, workers=args.workers,
                          progress=not args.no_progress and sys.stderr.isatty())
    if args.json:
        print(study.to_json())
    elif args.csv:
        sys.stdout.write(study.to_csv())
        print(study.answers_text(), file=sys.stderr)
        print(study.left_out_text(), file=sys.stderr)
    else:
        print(study.to_text())
    if args.plots:
        for p in study.write_figures(Path(args.plots)):
            print(f"wrote {p}", file=sys.stderr)
    return 0
