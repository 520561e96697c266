"""`pursuit-replay export` when the write fails: one line naming the problem, exit 1 for the
environment (disk full, file-size limit) or 2 for a bad argument, the partial output removed, no
traceback. Each case runs the command in a subprocess, with ``ulimit -f`` set through
``resource.setrlimit(RLIMIT_FSIZE)`` where the case needs it.
"""

from __future__ import annotations

import os
import resource
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
GOLDEN = ROOT / "fixtures" / "golden.mcap"


def export(*args: str, fsize: int | None = None) -> subprocess.CompletedProcess:
    def limit() -> None:
        if fsize is not None:
            resource.setrlimit(resource.RLIMIT_FSIZE, (fsize, fsize))

    env = dict(os.environ, PYTHONPATH=str(ROOT), PYTHONDONTWRITEBYTECODE="1")
    return subprocess.run([sys.executable, "-m", "pursuit_replay.cli", "export", str(GOLDEN), *args],
                          capture_output=True, text=True, timeout=300, env=env, preexec_fn=limit)


def one_line(proc: subprocess.CompletedProcess) -> str:
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert "Traceback" not in proc.stderr, proc.stderr
    assert len(lines) == 1, proc.stderr
    return lines[0]


@pytest.mark.parametrize("name", ["m.rrd", "m.foxglove.mcap"])
def test_file_size_limit_exit_1_and_nothing_left(tmp_path, name):
    out = tmp_path / name
    proc = export("-o", str(out), fsize=16 * 1024)  # ulimit -f 16 (KiB): smaller than the export
    line = one_line(proc)
    assert proc.returncode == 1 and "File too large" in line and str(out) in line
    assert list(tmp_path.iterdir()) == []  # neither the output nor a temporary file


@pytest.mark.skipif(not Path("/dev/full").exists(), reason="no /dev/full on this system")
@pytest.mark.parametrize("fmt", ["rerun", "foxglove"])
def test_disk_full_exit_1(fmt):
    proc = export("-o", "/dev/full", "--format", fmt)
    line = one_line(proc)
    assert proc.returncode == 1 and "No space left on device" in line and "/dev/full" in line


def test_directory_or_missing_folder_exit_2(tmp_path):
    proc = export("-o", str(tmp_path))
    assert proc.returncode == 2 and "is a directory" in one_line(proc)
    proc = export("-o", str(tmp_path / "no" / "such" / "m.rrd"))
    assert proc.returncode == 2 and "does not exist" in one_line(proc)
    assert list(tmp_path.iterdir()) == []


def test_an_existing_output_survives_a_failed_export(tmp_path):
    out = tmp_path / "m.rrd"
    out.write_bytes(b"the previous export")
    proc = export("-o", str(out), fsize=16 * 1024)
    assert proc.returncode == 1
    assert out.read_bytes() == b"the previous export"  # replaced only by a complete file
    assert [p.name for p in tmp_path.iterdir()] == ["m.rrd"]
