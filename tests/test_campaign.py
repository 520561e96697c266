"""Tests of recorders.campaign: resume by content, distinct file names, one writer per folder,
logs renamed into place and never written through a symlink, bounded work, clean failures.

Every input is built here: recipe files, planted symlinks, a held lock, two concurrent
processes, and ``ulimit -f``-limited subprocesses.
"""

from __future__ import annotations

import dataclasses
import fcntl
import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from pursuit_replay.errors import PursuitError, RecipeError
from pursuit_replay.replay import open_log
from recorders import recipes as R
from recorders.campaign import (
    LOCK_NAME,
    Campaign,
    FolderLockedError,
    check_mission_count,
    lock_folder,
    read_log_status,
)

ROOT = Path(__file__).resolve().parent.parent

SMALL = """
name = "chained-mass"
seed = 7
n_sites = 8
controllers = ["naive"]
[dataset]
source = "chained-mass"
members = 26
steps = 176
seed = 0
[split]
identification = 25
simulation = 1
[channel]
alpha = [0.7, 0.8, 0.6, 0.9, 0.7, 0.8, 0.6, 0.9]
beta = [0.6, 0.9, 0.7, 0.6, 0.8, 0.9, 0.7, 0.8]
lossy = "IL"
[noise]
r_phi = [0.5]
r_q = 0.01
q_q = 0.01
"""


@pytest.fixture(autouse=True)
def _own_cache(tmp_path_factory, monkeypatch):
    monkeypatch.setenv("PURSUIT_REPLAY_CACHE", str(tmp_path_factory.getbasetemp() / "cache"))


def _recipe(tmp_path: Path, text: str = SMALL, name: str = "small.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def _cli(*argv: str, limit_kb: int | None = None, timeout: float = 300) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(ROOT), OPENBLAS_NUM_THREADS="1")
    cmd = [sys.executable, "-m", "pursuit_replay.cli", *argv]
    if limit_kb is not None:
        cmd = ["bash", "-c", f'ulimit -f {limit_kb}; exec "$@"', "bash", *cmd]
    return subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout,
                          stdin=subprocess.DEVNULL)


# --------------------------------------------------------------------------------------------
# Resume by content


EDITS = {
    # field of the log's configuration -> how the recipe text changes
    "r_q": ("r_q = 0.01", "r_q = 1.0"),
    "q_q": ("q_q = 0.01", "q_q = 0.02"),
    "alpha": ("alpha = [0.7, 0.8,", "alpha = [0.7, 0.8001,"),
    "beta": ("beta = [0.6, 0.9,", "beta = [0.6, 0.9001,"),
    "seeds": ("seed = 7", "seed = 8"),
    # the dataset (a member more) changes the recipe content hash (and the model)
    "recipe_sha256": ("members = 26", "members = 27"),
}


def test_resume_keeps_only_logs_of_the_same_content_and_says_how_many_are_stale(tmp_path, capsys):
    from pursuit_replay.cli import main

    out = tmp_path / "logs"
    src = _recipe(tmp_path)
    assert main(["record", str(src), "--out", str(out)]) == 0
    (log,) = out.rglob("*.mcap")
    first = log.read_bytes()
    # unchanged: kept untouched
    plan = Campaign(R.load_recipe(src)).plan(out)
    assert (plan.kept, plan.stale, plan.todo) == (1, 0, ())
    for field, (old, new) in EDITS.items():
        edited = _recipe(tmp_path, SMALL.replace(old, new, 1), f"edit-{field}.toml")
        plan = Campaign(R.load_recipe(edited)).plan(out)
        assert (plan.kept, plan.stale, len(plan.todo)) == (0, 1, 1), field
        assert list(plan.reasons.values()) == [field]
    # r_phi by 5e-5: another file (names are exact), the old one untouched
    near = R.apply_overrides(R.load_recipe(src), r_phi=[0.50005])
    assert Campaign(near).tasks[0].filename != Campaign(R.load_recipe(src)).tasks[0].filename
    # the recorder rerecords a stale log and says so
    capsys.readouterr()
    edited = tmp_path / "edit-r_q.toml"
    assert main(["record", str(edited), "--out", str(out), "--resume"]) == 0
    assert "1 stale" in capsys.readouterr().err
    assert log.read_bytes() != first and open_log(log).config["r_q"] == 1.0
    # the model hash: same recipe, another design (a changed identification or design code)
    recipe = R.load_recipe(edited)

    class OtherDesign(Campaign):
        def attachment(self, task):
            blob, _ = super().attachment(task)
            return blob, "0" * 64

    plan = OtherDesign(recipe).plan(out)
    assert (plan.stale, plan.reasons) == (1, {Campaign(recipe).tasks[0].filename: "model_sha256"})
    # a sweep into the same folder reports the stale count too
    from recorders.sweep import run_sweep

    res = run_sweep(src, out_dir=out, workers=1, progress=False, analyze=False)
    assert (res.n_kept, res.n_stale, res.n_recorded) == (0, 1, 1)
    assert "1 stale" in res.summary()
    assert log.read_bytes() == first  # back to the original content, byte for byte


def test_no_two_tasks_share_a_file():
    recipe = R.apply_overrides(R.load_recipe("demo"), instances=1, controllers=["loners"],
                               r_phi=[0.82, 0.82004, 0.0316228, 1.0])
    names = [t.filename for t in R.expand(recipe)]
    assert len(set(names)) == len(names) == 4
    assert any("rphi-0.82004/" in n for n in names) and any("rphi-0.82/" in n for n in names)
    assert any("rphi-0.0316228/" in n for n in names) and any("rphi-1/" in n for n in names)
    grid = R.log_grid(0.01, 100, 9, [0.82])
    labels = {R.noise_label(v) for v in grid}
    assert len(labels) == len(grid) and all(float(x) in grid for x in labels)


def test_read_log_status_never_raises(tmp_path):
    p = tmp_path / "x.mcap"
    p.write_bytes(b"\x89MCAP0\r\n garbage")
    st = read_log_status(p)
    assert not st.complete and st.status in ("unreadable", "incomplete")
    assert read_log_status(tmp_path / "absent.mcap").status == "unreadable"


# --------------------------------------------------------------------------------------------
# One writer per folder


def test_a_held_lock_refuses_record_and_sweep_before_any_log(tmp_path):
    out = tmp_path / "logs"
    out.mkdir()
    src = _recipe(tmp_path)
    with open(out / LOCK_NAME, "a+") as f:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        f.write("sweep, pid 4242\n")
        f.flush()
        for cmd in (["record", str(src)], ["sweep", str(src), "--workers", "1", "--no-progress"]):
            proc = _cli(*cmd, "--out", str(out))
            assert proc.returncode == 2, proc.stderr
            lines = proc.stderr.strip().splitlines()
            assert "another pursuit-replay run (sweep, pid 4242) is writing" in lines[-1]
            assert "Traceback" not in proc.stderr
    assert not list(out.rglob("*.mcap"))
    # the holder is gone (its flock died with it): the text left in the file is no obstacle
    with lock_folder(out, command="test"):
        assert "test, pid" in (out / LOCK_NAME).read_text()
        with pytest.raises(FolderLockedError):
            with lock_folder(out):
                pass


def test_two_concurrent_records_into_one_folder_never_corrupt_a_log(tmp_path):
    out = tmp_path / "logs"
    src = _recipe(tmp_path, SMALL.replace('controllers = ["naive"]',
                                          'controllers = ["naive", "loners", "all-or-none"]')
                  .replace("members = 26", "members = 28").replace("simulation = 1",
                                                                   "simulation = 3"))
    assert _cli("record", str(src), "--out", str(tmp_path / "warm")).returncode == 0  # cache
    env = dict(os.environ, PYTHONPATH=str(ROOT), OPENBLAS_NUM_THREADS="1")
    cmd = [sys.executable, "-m", "pursuit_replay.cli", "record", str(src), "--out", str(out)]
    procs = [subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True, stdin=subprocess.DEVNULL) for _ in range(2)]
    results = [(p.wait(timeout=300), p.stderr.read()) for p in procs]
    for p in procs:
        p.stdout.close()
        p.stderr.close()
    codes = sorted(rc for rc, _ in results)
    assert codes in ([0, 0], [0, 2]), results
    if codes == [0, 2]:
        err = next(e for rc, e in results if rc == 2)
        assert "another pursuit-replay run" in err.strip().splitlines()[-1]
    logs = sorted(out.rglob("*.mcap"))
    assert len(logs) == 9
    for p in logs:
        st = read_log_status(p)
        assert st.complete, (p, st)
    assert not list(out.rglob("*.partial"))


# --------------------------------------------------------------------------------------------
# Symlinks, --out that is a file, renamed into place


def test_a_planted_symlink_is_replaced_never_followed(tmp_path):
    from pursuit_replay.cli import main

    out = tmp_path / "logs"
    src = _recipe(tmp_path)
    assert main(["record", str(src), "--out", str(out)]) == 0
    (log,) = out.rglob("*.mcap")
    victim = tmp_path / "victim.txt"
    victim.write_text("precious")
    log.unlink()
    log.symlink_to(victim)
    assert main(["record", str(src), "--out", str(out)]) == 0
    assert victim.read_text() == "precious"
    assert not log.is_symlink() and read_log_status(log).complete
    # a symlinked folder inside --out: refused, nothing written where it points
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (out / "chained-mass").rename(tmp_path / "moved")
    (out / "chained-mass").symlink_to(elsewhere, target_is_directory=True)
    proc = _cli("record", str(src), "--out", str(out))
    assert proc.returncode == 1, proc.stderr
    assert "is a symlink; refusing to write a log through it" in proc.stderr
    assert not any(elsewhere.rglob("*"))


def test_out_that_is_a_file_is_refused_before_any_work(tmp_path):
    target = tmp_path / "file.txt"
    target.write_text("x")
    for cmd in (["record", "chained-mass"], ["sweep", "chained-mass", "--no-progress"]):
        t0 = time.perf_counter()
        proc = _cli(*cmd, "--out", str(target))
        assert proc.returncode == 2, proc.stderr
        assert proc.stderr.strip().splitlines() == [
            f"pursuit-replay {cmd[0]}: error: --out {target}: is a file, not a folder; give a "
            "folder for the logs"]
        assert time.perf_counter() - t0 < 30  # no ensemble, no identification
    assert target.read_text() == "x"


def test_a_write_failure_removes_the_partial_log_and_exits_1(tmp_path):
    out = tmp_path / "logs"
    src = _recipe(tmp_path)
    assert _cli("record", str(src), "--out", str(tmp_path / "warm")).returncode == 0  # cache
    proc = _cli("record", str(src), "--out", str(out), limit_kb=64)
    assert proc.returncode == 1, proc.stderr
    last = proc.stderr.strip().splitlines()[-1]
    assert last.startswith("pursuit-replay record: error: File too large"), last
    assert "Traceback" not in proc.stderr
    assert not [p for p in out.rglob("*") if p.is_file() and p.name != LOCK_NAME]


def test_ensemble_under_a_file_size_limit_is_one_line_and_leaves_nothing(tmp_path):
    proc = _cli("ensemble", "chained-mass", "--members", "5", "-o", str(tmp_path / "x.nc"),
                limit_kb=50)
    assert proc.returncode == 1, proc.stderr  # not -11 (the HDF5 library's segfault)
    assert proc.stderr.strip().splitlines() == [
        f"pursuit-replay ensemble: error: File too large: {tmp_path / 'x.nc'}"]
    assert list(tmp_path.iterdir()) == []


# --------------------------------------------------------------------------------------------
# Bounded work, bad recipes


def test_a_recipe_of_too_many_missions_needs_yes(tmp_path):
    big = _recipe(tmp_path, SMALL.replace("r_phi = [0.5]",
                                          "r_phi = { min = 0.01, max = 100, n = 1000000 }"))
    t0 = time.perf_counter()
    proc = _cli("record", str(big), "--out", str(tmp_path / "o"))
    assert proc.returncode == 2
    (line,) = proc.stderr.strip().splitlines()
    # a million grid points, rounded to 6 significant digits: 998,571 distinct levels
    assert "expands to 998,571 missions (more than 20,000); pass --yes" in line
    assert time.perf_counter() - t0 < 60
    assert not list((tmp_path / "o").rglob("*.mcap"))
    with pytest.raises(RecipeError, match="expands to 11 missions \\(more than 10\\)"):
        check_mission_count(11, max_missions=10, interactive=False)
    check_mission_count(11, max_missions=10, yes=True)
    check_mission_count(10, max_missions=10, interactive=False)


@pytest.mark.parametrize("bad, message", [
    ("r_phi = { min = 0.01, max = inf, n = 5 }", "must be finite"),
    ("r_phi = [0.5, nan]", "must be > 0"),
    ("r_q = inf", "must be a finite number"),
])
def test_non_finite_noise_is_refused(tmp_path, bad, message):
    key = bad.split(" = ")[0]
    text = "\n".join(bad if line.startswith(key + " =") else line for line in SMALL.splitlines())
    with pytest.raises(RecipeError, match=message):
        R.load_recipe(_recipe(tmp_path, text))


def test_a_recipe_name_with_a_nul_byte_is_one_line(tmp_path):
    src = _recipe(tmp_path, SMALL.replace('name = "chained-mass"', 'name = "cm\\u0000x"'))
    proc = _cli("record", str(src), "--out", str(tmp_path / "o"))
    assert proc.returncode == 2
    (line,) = proc.stderr.strip().splitlines()
    assert "no control characters" in line


def test_scheduler_is_validated_and_an_unreachable_one_is_reported_quickly(tmp_path):
    src = _recipe(tmp_path)
    proc = _cli("sweep", str(src), "--scheduler", "not a url", "--out", str(tmp_path / "o"),
                "--no-progress")
    assert proc.returncode == 2
    (line,) = proc.stderr.strip().splitlines()
    assert "--scheduler 'not a url'" in line
    t0 = time.perf_counter()
    proc = _cli("sweep", str(src), "--scheduler", "tcp://127.0.0.1:9", "--out",
                str(tmp_path / "o"), "--no-progress")
    elapsed = time.perf_counter() - t0
    assert proc.returncode == 1, proc.stderr
    line = proc.stderr.strip().splitlines()[-1]
    assert "cannot reach the Dask scheduler at tcp://127.0.0.1:9" in line
    assert elapsed < 45  # interpreter + imports + a 5 s connect timeout


def test_campaign_api_rejects_what_is_not_a_recipe():
    with pytest.raises(RecipeError, match="takes a Recipe"):
        Campaign("demo")  # type: ignore[arg-type]
    recipe = R.load_recipe("demo")
    assert dataclasses.is_dataclass(recipe)
    with pytest.raises(PursuitError, match="not a relative log path"):
        from recorders.campaign import _safe_target

        _safe_target(Path("/tmp"), "../x.mcap")
