"""The ``pursuit-replay`` command line.

Each sub-command lives in its own small module (``pursuit_replay.commands.*`` for the consumer
side, ``recorders.commands.*`` for the producer side) exposing ``HELP``, ``add_arguments(parser)``
and ``run(args) -> int``. Those modules import their heavy dependencies inside ``run``, so
``--help`` is instant. This is the only module of ``pursuit_replay`` that may import
``recorders`` (DESIGN.md).

Bad input never shows a traceback: a :class:`~pursuit_replay.errors.PursuitError` or an OS error
prints one line naming the problem and exits 2. Warnings raised while a command runs (an
identification that falls back, a member left out) print as one line each,
``pursuit-replay COMMAND: warning: MESSAGE``, not in Python's two-line format with a source line.
Set ``PURSUIT_REPLAY_DEBUG=1`` to see tracebacks and Python's own warning format.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import os
import sys
import warnings
from collections.abc import Iterator, Sequence

from .errors import PursuitError, is_environment_error

__all__ = ["main", "build_parser", "one_line_warnings", "COMMANDS", "CommandImportError"]

#: name -> module implementing it
COMMANDS: dict[str, str] = {
    "demo": "pursuit_replay.commands.demo",
    "info": "pursuit_replay.commands.info",
    "ensemble": "recorders.commands.ensemble",
    "identify": "recorders.commands.identify",
    "record": "recorders.commands.record",
    "sweep": "recorders.commands.sweep",
    "tradeoff": "recorders.commands.tradeoff",
    "analyze": "pursuit_replay.commands.analyze",
    "export": "pursuit_replay.commands.export",
    "view": "pursuit_replay.commands.view",
    "bench": "recorders.commands.bench",
}


class CommandImportError(RuntimeError):
    """A command's module cannot be imported (a broken or partial installation)."""


class _Parser(argparse.ArgumentParser):
    """An ArgumentParser whose usage errors are one line and exit 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    from . import __version__

    parser = _Parser(
        prog="pursuit-replay",
        description="Record, replay, analyze and export networked ocean-pursuit missions "
        "(Reed & Hover 2014).",
    )
    parser.add_argument("--version", action="version", version=f"pursuit-replay {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name, modname in COMMANDS.items():
        try:
            mod = importlib.import_module(modname)
        except ImportError as exc:  # a broken installation: say which command, never drop it
            raise CommandImportError(
                f"the '{name}' command cannot be loaded: {modname}: {type(exc).__name__}: {exc}"
            ) from exc
        p = sub.add_parser(name, help=mod.HELP, description=mod.HELP)
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    try:
        parser = build_parser()
    except CommandImportError as exc:
        if os.environ.get("PURSUIT_REPLAY_DEBUG") == "1":
            raise
        print(f"pursuit-replay: error: {exc}", file=sys.stderr)
        return 1
    args = parser.parse_args(argv)
    if getattr(args, "_run", None) is None:
        parser.print_help()
        return 2
    debug = os.environ.get("PURSUIT_REPLAY_DEBUG") == "1"
    try:
        with contextlib.nullcontext() if debug else one_line_warnings(f"pursuit-replay {args.command}"):
            return int(args._run(args) or 0)
    except KeyboardInterrupt:
        print("pursuit-replay: interrupted", file=sys.stderr)
        return 130
    except (PursuitError, OSError) as exc:
        if debug:
            raise
        msg = str(exc) if isinstance(exc, PursuitError) else _os_message(exc)
        print(f"pursuit-replay {args.command}: error: {msg}", file=sys.stderr)
        return 1 if is_environment_error(exc) else 2


@contextlib.contextmanager
def one_line_warnings(prog: str) -> Iterator[None]:
    """Show every warning raised inside the block as ``PROG: warning: MESSAGE`` on stderr.

    Filters are untouched (a warning Python would hide stays hidden, ``-W error`` still raises);
    only the display changes: one line, no source line, no file name. The previous display
    function is restored on exit.
    """

    def show(message: Warning | str, category: type[Warning], filename: str, lineno: int,
             file: object = None, line: str | None = None) -> None:
        text = " ".join(str(message).split())
        print(f"{prog}: warning: {text}", file=sys.stderr)

    saved = warnings.showwarning
    warnings.showwarning = show  # type: ignore[assignment]
    try:
        yield
    finally:
        warnings.showwarning = saved


def _os_message(exc: OSError) -> str:
    where = f": {exc.filename}" if getattr(exc, "filename", None) else ""
    return f"{exc.strerror or exc}{where}"


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
