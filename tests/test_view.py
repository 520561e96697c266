"""Tests of `pursuit-replay view`: the web viewer and the Foxglove server start on loopback,
answer, and Ctrl-C (SIGINT) stops them cleanly — exit 0, the port released, no process left.

Each test runs the command in a subprocess of its own (a new session, as a terminal would), with
no display in its environment, and finds what it started by the unique port in command lines.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

from pursuit_replay.commands.view import viewer_kind

ROOT = Path(__file__).resolve().parent.parent
GOLDEN = ROOT / "fixtures" / "golden.mcap"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def listening(port: int) -> bool:
    with socket.socket() as s:
        s.settimeout(0.5)
        return s.connect_ex(("127.0.0.1", port)) == 0


def processes_mentioning(text: str) -> list[int]:
    out = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if text in cmd and int(d.name) != os.getpid():
            out.append(int(d.name))
    return out


def processes_appearing(text: str, timeout_s: float = 10.0) -> list[int]:
    """processes_mentioning(text), polled until one appears or timeout_s passes. Popen returns
    as the child execs; on a busy machine (CI with two test workers, load 4) the first look at
    /proc right after it found no command line with the port yet."""
    t_end = time.monotonic() + timeout_s
    while not (found := processes_mentioning(text)) and time.monotonic() < t_end:
        time.sleep(0.05)
    return found


def start(*args: str) -> subprocess.Popen:
    """The command as a terminal starts it: a session of its own, Ctrl-C at its default.

    A test run started as a background job inherits SIGINT ignored (a shell without job control
    ignores it in asynchronous commands), and an ignored signal stays ignored across exec, so
    the command would never see Ctrl-C. A caught signal is reset to its default by exec: SIGINT
    is caught here for the moment of the start."""
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    ignored = signal.getsignal(signal.SIGINT) == signal.SIG_IGN
    if ignored:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        return subprocess.Popen([sys.executable, "-m", "pursuit_replay.cli", "view", *args],
                                env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                text=True, start_new_session=True)
    finally:
        if ignored:
            signal.signal(signal.SIGINT, signal.SIG_IGN)


def wait_for_line(proc: subprocess.Popen, prefix: str, timeout_s: float = 120.0) -> str:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        line = proc.stdout.readline()
        if line.startswith(prefix):
            return line
        if not line and proc.poll() is not None:
            raise AssertionError(f"view exited {proc.returncode}: {proc.stderr.read()}")
    raise AssertionError(f"no line starting {prefix!r} within {timeout_s} s")


#: how long a stop may take (a few seconds, idle or loaded)
STOP_TIMEOUT_S = 30.0


def interrupt_and_check(proc: subprocess.Popen, port: int) -> None:
    os.killpg(proc.pid, signal.SIGINT)  # Ctrl-C reaches the terminal's foreground group
    t0 = time.monotonic()
    try:
        rc = proc.wait(timeout=STOP_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        try:
            _, err = proc.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            err = "(its output could not be read)"
        tail = " | ".join(err.strip().splitlines()[-6:])
        raise AssertionError(f"view did not stop within {STOP_TIMEOUT_S:.0f} s of SIGINT; the "
                             f"end of its stderr: {tail}") from None
    took = time.monotonic() - t0
    err = proc.stderr.read()
    assert rc == 0, f"{err} (stopped {took:.1f} s after SIGINT)"
    assert "Traceback" not in err
    deadline = time.monotonic() + 10
    def left() -> list[int]:  # view itself (--port P) and the web viewer it started
        return processes_mentioning(f"--port {port}") + processes_mentioning(f"--web-viewer-port {port}")

    while time.monotonic() < deadline and (listening(port) or left()):
        time.sleep(0.2)
    assert not listening(port), f"port {port} still open after the stop"
    assert left() == [], "a process of the viewer survived"


def test_viewer_kind_follows_the_display():
    assert viewer_kind({"DISPLAY": ":0"}) == "native"
    assert viewer_kind({"WAYLAND_DISPLAY": "wayland-0"}) == "native"
    assert viewer_kind({}) == "web"
    assert viewer_kind({"DISPLAY": ":0"}, web=True) == "web"


@pytest.mark.slow
def test_web_viewer_serves_on_loopback_and_stops_on_ctrl_c():
    port = free_port()
    proc = start(str(GOLDEN), "--port", str(port))
    try:
        assert processes_appearing(f"--port {port}")
        line = wait_for_line(proc, "Rerun web viewer: ")
        url = line.split(": ", 1)[1].split()[0]
        assert url.startswith(f"http://127.0.0.1:{port}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A")
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=10) as r:
            assert r.status == 200
        (server,) = [p for p in processes_mentioning(f"--web-viewer-port {port}")]
        cmd = Path(f"/proc/{server}/cmdline").read_bytes().split(b"\0")
        assert b"--bind" in cmd and cmd[cmd.index(b"--bind") + 1] == b"127.0.0.1"
    finally:
        interrupt_and_check(proc, port)


@pytest.mark.slow
def test_foxglove_server_stops_on_ctrl_c():
    port = free_port()
    proc = start(str(GOLDEN), "--foxglove", "--port", str(port), "--speed", "0.01", "--loop")
    try:
        line = wait_for_line(proc, "Foxglove: ")
        assert line.strip().endswith(f"ws://127.0.0.1:{port}")
        assert listening(port)
        # a WebSocket upgrade with Foxglove's subprotocol is accepted
        with socket.create_connection(("127.0.0.1", port), timeout=5) as s:
            s.sendall(("GET / HTTP/1.1\r\nHost: 127.0.0.1\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                       "Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n"
                       "Sec-WebSocket-Protocol: foxglove.sdk.v1\r\n\r\n").encode())
            reply = s.recv(4096).decode(errors="replace")
        assert reply.startswith("HTTP/1.1 101"), reply
    finally:
        interrupt_and_check(proc, port)


def test_bad_arguments(tmp_path):
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    env["PYTHONPATH"] = str(ROOT)
    for args, msg in (([str(tmp_path / "nope.mcap")], "no such file"),
                      ([str(GOLDEN), "--port", "70000"], "--port"),
                      ([str(GOLDEN), "--foxglove", "--speed", "0"], "--speed")):
        p = subprocess.run([sys.executable, "-m", "pursuit_replay.cli", "view", *args], env=env,
                           capture_output=True, text=True, timeout=120)
        assert p.returncode == 2 and msg in p.stderr and "Traceback" not in p.stderr, p.stderr
