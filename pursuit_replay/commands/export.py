"""``pursuit-replay export``: one mission log to a Rerun recording (``.rrd``) or a Foxglove MCAP.

The format follows the output's suffix (``.rrd``: Rerun; ``.mcap``, e.g. ``MISSION.foxglove.mcap``:
Foxglove's well-known schemas, with a layout ``MISSION.foxglove.layout.json`` beside it) or
``--format``. Both draw the map (field, true and reference fronts, reference, true and estimated
FPs, C2 lines, vehicles with trails and lost packets) and the per-site time series of p̃, p̃ˆ and
the error; see :mod:`pursuit_replay.rerun_export` and :mod:`pursuit_replay.foxglove_export`. No
viewer is started (``pursuit-replay view`` does that).

A failed write prints one line naming the problem and exits 1 when the environment is at fault
(disk full, file-size limit, permission) or 2 for a bad argument (a directory as output); the
partial output is removed either way.
"""

from __future__ import annotations

import argparse
import sys

__all__ = ["HELP", "add_arguments", "run", "output_format"]

HELP = ("export a mission log to a Rerun .rrd or a Foxglove .mcap (by suffix or --format; "
        "headless: open it with `pursuit-replay view`, `rerun FILE.rrd` or Foxglove)")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("log", metavar="LOG", help="the mission log (.mcap)")
    parser.add_argument("-o", "--output", metavar="OUT", default=None,
                        help="the file to write: MISSION.rrd (Rerun) or MISSION.foxglove.mcap "
                        "(Foxglove); default: LOG with the suffix .rrd")
    parser.add_argument("--format", choices=("rerun", "foxglove"), default=None,
                        help="the output format (default: from the output's suffix)")
    parser.add_argument("--trail", metavar="K", type=int, default=20,
                        help="recent positions drawn in each vehicle's trail (default 20)")
    parser.add_argument("--y-down", action="store_true",
                        help="Rerun only: keep Rerun's y-down 2D convention instead of flipping "
                        "the map north-up")


def output_format(path: str, given: str | None) -> str:
    """``"rerun"`` or ``"foxglove"`` for an output path (``given`` wins)."""
    from pursuit_replay.errors import PursuitError

    if given is not None:
        return given
    if path.endswith(".rrd"):
        return "rerun"
    if path.endswith(".mcap"):
        return "foxglove"
    raise PursuitError(f"{path}: cannot tell the format from the suffix; name it .rrd (Rerun) or "
                       ".foxglove.mcap (Foxglove), or pass --format rerun|foxglove")


def run(args: argparse.Namespace) -> int:
    import errno
    from pathlib import Path

    from pursuit_replay.errors import PursuitError
    from pursuit_replay.rerun_export import ENVIRONMENT_ERRNOS

    if args.trail < 1:
        raise PursuitError(f"--trail must be a positive integer, got {args.trail}")
    log = Path(args.log)
    out = Path(args.output) if args.output else log.with_suffix(".rrd")
    if out.is_dir():
        raise PursuitError(f"{out}: is a directory; give the file to write, e.g. "
                           f"{out / (log.stem + '.rrd')}")
    # a device or FIFO (no suffix to go by) takes the default format
    fmt = output_format(str(out), args.format or (
        "rerun" if out.exists() and not out.is_file() and not str(out).endswith((".rrd", ".mcap"))
        else None))
    try:
        same = out.resolve() == log.resolve()
    except OSError:
        same = False
    if same:
        raise PursuitError(f"{out}: the output would overwrite the log; choose another -o path")
    try:
        if fmt == "rerun":
            from pursuit_replay.rerun_export import export_rrd

            result = export_rrd(log, out, trail=args.trail, y_up=not args.y_down)
            extra = ""
        else:
            from pursuit_replay.foxglove_export import export_foxglove

            result = export_foxglove(log, out, trail=args.trail)
            extra = (f", layout {result.layout}" if result.layout.is_file() else "") + (
                ", geo-referenced" if result.geo else "")
    except OSError as exc:
        code = 1 if exc.errno in ENVIRONMENT_ERRNOS else 2
        what = exc.strerror or (errno.errorcode.get(exc.errno or 0) if exc.errno else None) or str(exc)
        print(f"pursuit-replay export: error: cannot write {out}: {what}"
              + (" (nothing was left behind)" if out.exists() is False else ""), file=sys.stderr)
        return code
    note = "" if result.status == "complete" else f" (log {result.status})"
    print(f"wrote {result.path}: {result.steps} steps, {result.n_sites} sites, "
          f"{result.field_frames} field frames{note}{extra}, {result.seconds:.2f} s", file=sys.stderr)
    return 0
