"""``pursuit-replay view``: open a mission log or a Rerun recording in a viewer.

* A display ($DISPLAY or $WAYLAND_DISPLAY): the native Rerun viewer.
* No display (or ``--web``): the Rerun web viewer served on loopback ports, its URL printed.
* ``--foxglove``: the log replayed live over Foxglove's WebSocket protocol (foxglove-sdk) on a
  loopback port, at ``--speed`` × real time; connect Foxglove to the printed ``ws://`` URL.

A mission log (``.mcap``) is first exported to a temporary ``.rrd`` (removed on exit). The
viewer runs in a process group of its own; Ctrl-C (or SIGTERM) stops it and every process it
started, and releases the ports.
"""

from __future__ import annotations

import argparse
import sys

__all__ = ["HELP", "add_arguments", "run", "viewer_kind", "rerun_binary"]

HELP = ("open a mission log or .rrd in the Rerun viewer (native with a display, else the web "
        "viewer on a local port), or serve it live to Foxglove with --foxglove")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("path", metavar="LOG|RRD", help="a mission log (.mcap) or a Rerun recording (.rrd)")
    parser.add_argument("--web", action="store_true", help="serve the web viewer even where a display exists")
    parser.add_argument("--foxglove", action="store_true",
                        help="serve the log live over Foxglove's WebSocket protocol instead")
    parser.add_argument("--speed", type=float, default=1.0,
                        help="--foxglove: replay speed, a multiple of real time (default 1)")
    parser.add_argument("--loop", action="store_true", help="--foxglove: replay again and again")
    parser.add_argument("--port", type=int, default=0,
                        help="the web viewer's port (default: a free one) or, with --foxglove, the "
                        "server's (default 8765)")


def viewer_kind(env: dict[str, str], *, web: bool = False) -> str:
    """``"native"`` where a display exists (and ``web`` is not asked), else ``"web"``."""
    if not web and (env.get("DISPLAY") or env.get("WAYLAND_DISPLAY")):
        return "native"
    return "web"


def rerun_binary() -> str:
    """The viewer executable of the installed rerun-sdk (not its Python wrapper)."""
    import shutil
    from pathlib import Path

    from pursuit_replay.errors import PursuitError

    try:
        import rerun_cli

        exe = Path(rerun_cli.__file__).with_name("rerun")
        if exe.is_file():
            return str(exe)
    except ImportError:
        pass
    found = shutil.which("rerun")
    if found is None:
        raise PursuitError("the Rerun viewer is not installed (pip install rerun-sdk)")
    return found


def _free_port() -> int:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _stop_group(proc, *, grace_s: float = 3.0) -> None:
    """TERM the process group of ``proc``, then KILL what is left after ``grace_s``."""
    import os
    import signal
    import subprocess

    for sig, wait in ((signal.SIGTERM, grace_s), (signal.SIGKILL, 5.0)):
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            break
        try:
            proc.wait(timeout=wait)
        except subprocess.TimeoutExpired:
            continue
        # the leader is gone; others of its group may linger a moment
        try:
            os.killpg(proc.pid, 0)
        except ProcessLookupError:
            break


def run(args: argparse.Namespace) -> int:
    import os
    import signal
    import subprocess
    import tempfile
    import time
    from pathlib import Path

    from pursuit_replay.errors import PursuitError

    path = Path(args.path)
    if not path.is_file():
        raise PursuitError(f"{path}: no such file")
    if not (0 <= args.port <= 65535):
        raise PursuitError(f"--port must be 0..65535, got {args.port}")

    def _term(signum, frame):  # SIGTERM stops cleanly too
        raise KeyboardInterrupt

    old = signal.signal(signal.SIGTERM, _term)
    try:
        if args.foxglove:
            if path.suffix == ".rrd":
                raise PursuitError(f"{path}: --foxglove serves a mission log (.mcap), not a .rrd")
            from pursuit_replay.foxglove_export import serve_foxglove

            def ready(url: str) -> None:
                print(f"Foxglove: open a connection → Foxglove WebSocket → {url}", flush=True)

            try:
                sent = serve_foxglove(path, port=args.port or 8765, speed=args.speed, loop=args.loop,
                                      on_ready=ready)
            except KeyboardInterrupt:
                print("stopped", file=sys.stderr)
                return 0
            print(f"replay finished: {sent} messages", file=sys.stderr)
            return 0

        with tempfile.TemporaryDirectory(prefix="pursuit-view-") as tmp:
            rrd = path
            if path.suffix != ".rrd":
                from pursuit_replay.rerun_export import export_rrd

                rrd = Path(tmp) / (path.stem + ".rrd")
                export_rrd(path, rrd)
            exe = rerun_binary()
            kind = viewer_kind(dict(os.environ), web=args.web)
            if kind == "native":
                cmd = [exe, str(rrd)]
            else:
                web_port = args.port or _free_port()
                grpc_port = _free_port()
                while grpc_port == web_port:
                    grpc_port = _free_port()
                cmd = [exe, "--serve-web", "--bind", "127.0.0.1", "--web-viewer-port", str(web_port),
                       "--port", str(grpc_port), str(rrd)]
            env = dict(os.environ, RERUN_ANALYTICS="0")
            log_file = open(Path(tmp) / "viewer.log", "w+b")  # noqa: SIM115 - closed below
            proc = subprocess.Popen(cmd, start_new_session=True, env=env, stdin=subprocess.DEVNULL,
                                    stdout=log_file if kind == "web" else None,
                                    stderr=log_file if kind == "web" else None)
            proc.log_file = log_file  # type: ignore[attr-defined]
            try:
                if kind == "web":
                    from urllib.parse import quote

                    _wait_listening(web_port, proc)
                    proxy = f"rerun+http://127.0.0.1:{grpc_port}/proxy"
                    print(f"Rerun web viewer: http://127.0.0.1:{web_port}/?url={quote(proxy, safe='')}"
                          "  (Ctrl-C to stop)", flush=True)
                else:
                    print(f"Rerun viewer opened on {rrd.name} (close it, or Ctrl-C, to stop)", flush=True)
                while proc.poll() is None:
                    time.sleep(0.2)
                if proc.returncode not in (0, None) and kind == "web":
                    err = _tail(proc)
                    raise PursuitError(f"the Rerun viewer exited with status {proc.returncode}"
                                       + (f": {err[-1]}" if err else ""))
                return 0
            except KeyboardInterrupt:
                print("stopped", file=sys.stderr)
                return 0
            finally:
                _stop_group(proc)
                log_file.close()
    finally:
        signal.signal(signal.SIGTERM, old)


def _tail(proc) -> list[str]:
    f = getattr(proc, "log_file", None)
    if f is None:
        return []
    f.seek(0)
    return [ln for ln in f.read().decode(errors="replace").splitlines() if ln.strip()]


def _wait_listening(port: int, proc, *, timeout_s: float = 60.0) -> None:
    import socket
    import time

    from pursuit_replay.errors import PursuitError

    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if proc.poll() is not None:
            err = _tail(proc)
            raise PursuitError(f"the Rerun web viewer did not start (status {proc.returncode})"
                               + (f": {err[-1]}" if err else ""))
        with socket.socket() as s:
            s.settimeout(0.5)
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.2)
    raise PursuitError(f"the Rerun web viewer did not listen on 127.0.0.1:{port} within {timeout_s:.0f} s")
