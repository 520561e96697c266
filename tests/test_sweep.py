"""Tests of recorders.sweep: chunk planning, the local pool and Dask engines, resume, determinism,
crash recovery, and the demo command end to end.

The engine tests use a stand-in chunk function defined here (importable by name, so pool
processes and Dask workers can run it): each task writes bytes drawn from its own seeded
generator, so the expected bytes are known independently of the engine. The mission tests run
the real pipeline on a tiny recipe.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import time
from pathlib import Path

import numpy as np
import pytest

from recorders.sweep import Chunk, TaskOutcome, WorkerSetup, plan_chunks, run_chunks

# --------------------------------------------------------------------------------------------
# Stand-in workload for the engine tests


def _standin_setup(tag: str) -> dict:
    return {"tag": tag, "pid": os.getpid()}


def _standin_bytes(seed: int) -> bytes:
    return np.random.default_rng(seed).standard_normal(64).tobytes()


def _standin_chunk(state: dict, tasks, out_dir: Path) -> list[TaskOutcome]:
    out = []
    for t in tasks:
        time.sleep(t.get("sleep", 0.0))
        die = t.get("die_in_pool")
        if die and mp.parent_process() is not None:
            # "once": the first such task to run in a pool process kills it, later ones pass;
            # "always": it kills every pool process that runs it
            marker = Path(out_dir) / "died-once"
            if die == "always" or not marker.exists():
                marker.write_text(state["tag"])
                os._exit(3)  # a hard crash of the pool process, mid-chunk
        if t.get("raise"):
            out.append(TaskOutcome(t["name"], "failed", "ValueError: asked to fail",
                                   worker=f"pid:{os.getpid()}"))
            continue
        p = Path(out_dir) / t["name"]
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(_standin_bytes(t["seed"]))
        out.append(TaskOutcome(t["name"], "complete", worker=f"pid:{os.getpid()}"))
    return out


def _tasks(n: int, keys: int = 3, **flags) -> list[dict]:
    tasks = [{"name": f"k{i % keys}/t{i:03d}.bin", "seed": 1000 + i, "key": i % keys} for i in range(n)]
    for i, f in flags.items():
        tasks[int(i[1:])].update(f)
    return tasks


def _chunks(tasks, workers=2, max_chunk=25):
    return plan_chunks(tasks, key=lambda t: (t["key"],), name=lambda t: t["name"],
                       workers=workers, max_chunk=max_chunk)


_SETUP = WorkerSetup(_standin_setup, ("standin",), "standin")


# --------------------------------------------------------------------------------------------
# Planning


def test_plan_chunks_groups_by_key_and_balances():
    tasks = _tasks(100, keys=3)
    chunks = _chunks(tasks, workers=2, max_chunk=25)
    # every task exactly once, each chunk of one key, original order kept inside a key
    names = [n for c in chunks for n in c.names]
    assert sorted(names) == sorted(t["name"] for t in tasks)
    for c in chunks:
        assert {t["key"] for t in c.tasks} == {c.key[0]}
        seeds = [t["seed"] for t in c.tasks]
        assert seeds == sorted(seeds)
    # limit = min(25, ceil(100 / (4·2))) = 13; keys hold 34, 33, 33 tasks -> 3 pieces each
    # (12, 12, 10; 11, 11, 11; 11, 11, 11), largest first; then the last 2·2 = 4 (11, 11, 11,
    # 10) are halved into 6, 5, 6, 5, 6, 5, 5, 5
    sizes = [len(c.tasks) for c in chunks]
    assert sizes == [12, 12, 11, 11, 11, 6, 6, 6, 5, 5, 5, 5, 5]


def test_a_sweep_chunk_is_one_controller_over_consecutive_noise_levels():
    """A chunk holds one controller of one dataset, ≤ MAX_CHUNK missions, its noise levels
    consecutive in the recipe's order: on the field datasets (25 instances a level) a chunk
    spans several levels, so its batch is 3–4 times a level's; on the chained mass (100 a
    level) each chunk is one level."""
    from recorders import recipes
    from recorders.sweep import MAX_CHUNK, _task_key, _task_name

    for name, min_levels in (("double-gyre", 3), ("chained-mass", 1)):
        recipe = recipes.load_recipe(name)
        order = list(recipe.noise.r_phi_scaled)
        tasks = recipes.expand(recipe)
        chunks = plan_chunks(tasks, key=_task_key, name=_task_name, workers=2)
        assert sorted(n for c in chunks for n in c.names) == sorted(map(_task_name, tasks))
        head = chunks[: len(chunks) - 8]  # before the tail (2 workers' 4 chunks, halved)
        assert head
        for c in chunks:
            assert len(c.tasks) <= MAX_CHUNK
            assert {(t.dataset, t.controller) for t in c.tasks} == {c.key}
            idx = [order.index(t.r_phi_scaled) for t in c.tasks]
            assert idx == sorted(idx) and set(idx) == set(range(idx[0], idx[-1] + 1))
        assert min(len({t.r_phi_scaled for t in c.tasks}) for c in head) >= min_levels
        if name == "chained-mass":
            assert all(len(c.tasks) == 100 and len({t.r_phi_scaled for t in c.tasks}) == 1
                       for c in head)


def test_plan_chunks_one_chunk_per_key_when_small():
    # limit = min(25, ceil(6 / 4)) = 2: each key's two tasks stay together
    chunks = _chunks(_tasks(6, keys=3), workers=1)
    assert sorted(c.key for c in chunks) == [(0,), (1,), (2,)]
    assert [len(c.tasks) for c in chunks] == [2, 2, 2]
    # 12 tasks of one key on 2 workers: limit = ceil(12 / 8) = 2 -> 6 chunks of 2, the last
    # four halved
    assert [len(c.tasks) for c in _chunks(_tasks(12, keys=1), workers=2)] == [2, 2] + [1] * 8
    with pytest.raises(ValueError, match="max_chunk"):
        _chunks(_tasks(3), max_chunk=0)


# --------------------------------------------------------------------------------------------
# Engines on the stand-in


def _expected(tasks) -> dict[str, bytes]:
    return {t["name"]: _standin_bytes(t["seed"]) for t in tasks if not t.get("raise")}


def _written(out: Path) -> dict[str, bytes]:
    return {str(p.relative_to(out)): p.read_bytes() for p in sorted(out.rglob("*.bin"))}


def test_local_engine_one_and_two_workers_write_the_same_files(tmp_path):
    tasks = _tasks(40, t7={"raise": True})
    chunks = _chunks(tasks)
    results = {}
    for w in (1, 2, "here"):
        out = tmp_path / f"w{w}"
        outcomes = run_chunks(chunks, setup=_SETUP, chunk_function=_standin_chunk, out_dir=out,
                              workers=1 if w == "here" else w, in_process=w == "here",
                              progress=False)
        pids = {o.worker for o in outcomes}
        assert (f"pid:{os.getpid()}" in pids) == (w == "here")
        assert sorted(o.name for o in outcomes) == sorted(t["name"] for t in tasks)
        failed = [o for o in outcomes if o.status != "complete"]
        assert [(o.name, o.status) for o in failed] == [("k1/t007.bin", "failed")]
        results[w] = _written(out)
    assert results[1] == results[2] == results["here"] == _expected(tasks)


def test_local_engine_survives_a_worker_crash(tmp_path):
    # every task may kill the pool process it runs in, but only the first one to do so does:
    # exactly one crash (only pool processes run tasks, so it happens for sure). The chunks the dead process held are retried on a fresh pool, minus the logs
    # that completed before the crash, which are not redone.
    tasks = [dict(t, sleep=0.005, die_in_pool="once") for t in _tasks(60)]
    chunks = _chunks(tasks, max_chunk=5)
    out = tmp_path / "crash"
    before_retry: dict[str, bytes] = {}
    retried: list[str] = []

    def still_missing(c: Chunk):
        before_retry.update(_written(out))
        left = [(t, n) for t, n in zip(c.tasks, c.names) if not (out / n).exists()]
        retried.extend(n for _, n in left)
        return Chunk(c.key, tuple(t for t, _ in left), tuple(n for _, n in left)) if left else None

    outcomes = run_chunks(chunks, setup=_SETUP, chunk_function=_standin_chunk, out_dir=out,
                          workers=2, progress=False, still_missing=still_missing)
    assert (out / "died-once").exists(), "the pool process never ran a task"
    assert retried, "the crash lost no task"
    assert sorted(o.name for o in outcomes) == sorted(t["name"] for t in tasks)
    assert {o.status for o in outcomes} == {"complete"}
    assert _written(out) == _expected(tasks)
    assert not set(retried) & set(before_retry)


def test_local_engine_reports_lost_chunks_after_retries(tmp_path):
    # poison tasks kill every pool process that runs them: after one retry the chunks still
    # held by the dying pool are reported lost (never silently dropped), the others complete
    # (first pool) or are reported lost too (no pool left), and nothing is missing
    tasks = [dict(t, sleep=0.005) for t in _tasks(40, keys=1)]
    for i in (0, 10, 20, 30):
        tasks[i]["die_in_pool"] = "always"
    chunks = _chunks(tasks, max_chunk=2)
    out = tmp_path / "lost"
    outcomes = run_chunks(chunks, setup=_SETUP, chunk_function=_standin_chunk, out_dir=out,
                          workers=2, progress=False, retries=1)
    status = {o.name: o.status for o in outcomes}
    assert sorted(status) == sorted(t["name"] for t in tasks)
    assert set(status.values()) <= {"complete", "lost"}
    lost = [n for n, s in status.items() if s == "lost"]
    poison = {tasks[i]["name"] for i in (0, 10, 20, 30)}
    assert poison <= set(lost)  # no process survives them
    written = _written(out)
    expected = _expected(tasks)
    assert all(n in written for n, s in status.items() if s == "complete")
    # (a "lost" task may have finished in a process killed later in its chunk: without a
    # still_missing check the engine cannot know, and says lost)
    assert all(written[n] == expected[n] for n in written)
    assert not poison & set(written)


def test_run_chunks_rejects_bad_worker_count(tmp_path):
    from pursuit_replay.errors import RecipeError

    with pytest.raises(RecipeError, match="workers"):
        run_chunks(_chunks(_tasks(3)), setup=_SETUP, chunk_function=_standin_chunk,
                   out_dir=tmp_path, workers=0, progress=False)


@pytest.fixture(scope="module")
def dask_address():
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=1, threads_per_worker=2, processes=False,
                                  dashboard_address=":0") as cluster:
        yield cluster.scheduler_address


def test_dask_engine_returns_logs_to_the_client(tmp_path, dask_address):
    tasks = _tasks(20, t3={"raise": True})
    outcomes = run_chunks(_chunks(tasks), setup=_SETUP, chunk_function=_standin_chunk,
                          out_dir=tmp_path, scheduler=dask_address, progress=False)
    assert sorted(o.name for o in outcomes) == sorted(t["name"] for t in tasks)
    assert [o.name for o in outcomes if o.status == "failed"] == ["k0/t003.bin"]
    assert _written(tmp_path) == _expected(tasks)


def test_dask_engine_unreachable_scheduler_is_a_clear_error(tmp_path):
    pytest.importorskip("distributed")
    from pursuit_replay.errors import UnavailableError

    with pytest.raises(UnavailableError, match="Dask scheduler at tcp://127.0.0.1:9 within 5 s"):
        run_chunks(_chunks(_tasks(2)), setup=_SETUP, chunk_function=_standin_chunk,
                   out_dir=tmp_path, scheduler="tcp://127.0.0.1:9", progress=False)


# --------------------------------------------------------------------------------------------
# The real pipeline: recipe -> scenario set -> missions -> MCAP logs

TINY_RECIPE = """
name = "chained-mass"
seed = 7
n_sites = 8
controllers = ["loners", "all-or-none", "mixed-loss"]
record_field = false
[dataset]
source = "chained-mass"
members = 27
steps = 176
seed = 0
[split]
identification = 25
simulation = 2
[noise]
r_phi = [0.1, 1.0]
"""
N_TINY = 2 * 3 * 2  # r_phi × controllers × instances


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """A tiny recipe (12 missions), its own scenario cache, and one reference run (1 worker).

    All-or-none and Mixed-loss are in it because their designs (iterated modified Riccati
    equations) are the computations whose last bits depend on the BLAS configuration.
    """
    from recorders.sweep import run_sweep

    root = tmp_path_factory.mktemp("sweep")
    recipe = root / "tiny.toml"
    recipe.write_text(TINY_RECIPE)
    with pytest.MonkeyPatch.context() as mp_:
        mp_.setenv("PURSUIT_REPLAY_CACHE", str(root / "cache"))  # inherited by spawned workers
        ref = root / "reference"
        result = run_sweep(recipe, out_dir=ref, workers=1, progress=False, analyze=False)
        assert (result.n_tasks, result.n_recorded, result.failures) == (N_TINY, N_TINY, ())
        yield {"recipe": recipe, "reference": ref, "root": root}


def _logs(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*.mcap"))}


def _stats(folder: Path) -> dict[str, tuple[int, int]]:
    return {str(p.relative_to(folder)): (p.stat().st_mtime_ns, p.stat().st_size)
            for p in sorted(folder.rglob("*.mcap"))}


def _damage(folder: Path) -> tuple[str, str, str]:
    """Truncate one log, flip bytes in the middle of another, delete a third; their names."""
    names = sorted(_logs(folder))
    cut, flip, gone = names[1], names[4], names[6]
    p = folder / cut
    p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])  # a crash mid-mission
    p = folder / flip
    data = bytearray(p.read_bytes())
    mid = len(data) // 2
    data[mid:mid + 8] = bytes(b ^ 0xFF for b in data[mid:mid + 8])  # same size, bad CRC
    p.write_bytes(bytes(data))
    (folder / gone).unlink()
    return cut, flip, gone


def test_reference_run_has_every_mission(tiny):
    from pursuit_replay.replay import open_log
    from recorders import recipes

    tasks = recipes.expand(recipes.load_recipe(tiny["recipe"]))
    logs = _logs(tiny["reference"])
    assert sorted(logs) == sorted(t.filename for t in tasks)
    for t in tasks[:2]:
        log = open_log(tiny["reference"] / t.filename)
        assert log.status == "complete" and not log.truncated
        assert (log.config["controller"], log.config["instance"]) == (t.controller, t.instance)
        assert log.config["seeds"]["mission"] == t.seed  # the seed comes from the task


def test_resume_reruns_exactly_the_damaged_logs(tiny, tmp_path):
    import shutil

    from recorders.sweep import run_sweep

    out = tmp_path / "logs"
    shutil.copytree(tiny["reference"], out)  # copy2: mtimes kept
    damaged = _damage(out)
    before = _stats(out)
    time.sleep(0.01)  # mtime granularity
    result = run_sweep(tiny["recipe"], out_dir=out, workers=2, progress=False, analyze=False)
    assert (result.n_kept, result.n_recorded, result.failures) == (N_TINY - 3, 3, ())
    after = _stats(out)
    assert sorted(after) == sorted(_logs(tiny["reference"]))
    untouched = [n for n in after if n not in damaged]
    assert len(untouched) == N_TINY - 3
    assert all(after[n] == before[n] for n in untouched)  # not rewritten: same mtime and size
    assert all(after[n] != before.get(n) for n in damaged)
    # and the three redone logs are byte for byte the reference run's (determinism)
    assert _logs(out) == _logs(tiny["reference"])
    # a second resume has nothing to do
    again = run_sweep(tiny["recipe"], out_dir=out, workers=2, progress=False, analyze=False)
    assert (again.n_kept, again.n_recorded) == (N_TINY, 0)
    assert _stats(out) == after


def test_resume_plan_agrees_with_a_full_replay_of_each_log(tiny, tmp_path):
    # two independent completeness checks (metadata + data-section CRC in the plan; a full
    # replay with open_log here) must give the same verdicts
    import shutil

    from pursuit_replay.errors import LogError
    from pursuit_replay.replay import open_log
    from recorders import recipes
    from recorders.campaign import Campaign
    from recorders.recorder import MissionRecorder

    out = tmp_path / "logs"
    shutil.copytree(tiny["reference"], out)
    damaged = _damage(out)
    recipe = recipes.load_recipe(tiny["recipe"])
    tasks = recipes.expand(recipe)
    # a fourth: a mission that failed (same configuration, closed log, status "failed")
    failed = tasks[-1].filename
    config = open_log(out / failed).config
    with pytest.raises(RuntimeError, match="boom"):
        with MissionRecorder(out / failed, config):
            raise RuntimeError("boom")
    assert open_log(out / failed).status == "failed"

    def replayed_not_done(task):
        try:
            log = open_log(out / task.filename)
        except (LogError, OSError):
            return True
        return log.status != "complete" or log.truncated

    with pytest.MonkeyPatch.context() as mp_:
        mp_.setenv("PURSUIT_REPLAY_CACHE", str(tiny["root"] / "cache"))
        campaign = Campaign(recipe)
        plan = campaign.plan(out)
        assert sorted(t.filename for t in plan.todo) == sorted([*damaged, failed])
        assert list(plan.todo) == [t for t in tasks if replayed_not_done(t)]
        assert (plan.kept, plan.stale) == (len(tasks) - 4, 0)
        # another seed: every complete log is stale, and the plan says so
        reseeded = recipes.apply_overrides(recipe, seed=8)
        plan8 = Campaign(reseeded).plan(out)
        assert list(plan8.todo) == recipes.expand(reseeded)
        assert plan8.stale == len(tasks) - 4 and plan8.kept == 0


def test_two_pool_processes_write_the_same_bytes_as_one(tiny, tmp_path):
    # the reference was recorded by one pool process; here two share the chunks
    from recorders import recipes
    from recorders.sweep import (
        WorkerSetup, _recipe_key, _sweep_chunk, _sweep_setup, _task_key, _task_name,
    )

    recipe = recipes.load_recipe(tiny["recipe"])
    tasks = recipes.expand(recipe)
    chunks = plan_chunks(tasks, key=_task_key, name=_task_name, workers=2, max_chunk=1)
    assert {c.key for c in chunks} == {(t.dataset, t.controller) for t in tasks}
    with pytest.MonkeyPatch.context() as mp_:
        mp_.setenv("PURSUIT_REPLAY_CACHE", str(tiny["root"] / "cache"))
        outcomes = run_chunks(
            chunks, setup=WorkerSetup(_sweep_setup, (recipe,), _recipe_key(recipe)),
            chunk_function=_sweep_chunk, out_dir=tmp_path, workers=2, progress=False,
        )
    assert {o.status for o in outcomes} == {"complete"}
    assert f"pid:{os.getpid()}" not in {o.worker for o in outcomes}
    assert _logs(tmp_path) == _logs(tiny["reference"])


def test_dask_sweep_writes_the_same_logs(tiny, tmp_path):
    # a real (local) cluster of worker processes: Dask's nannies start them with one BLAS
    # thread, like the sweep's own pool, so the logs are the reference's byte for byte
    distributed = pytest.importorskip("distributed")
    from recorders.sweep import run_sweep

    with pytest.MonkeyPatch.context() as mp_:
        mp_.setenv("PURSUIT_REPLAY_CACHE", str(tiny["root"] / "cache"))  # before workers start
        with distributed.LocalCluster(n_workers=1, threads_per_worker=2, processes=True,
                                      dashboard_address=":0") as cluster:
            address = cluster.scheduler_address
            result = run_sweep(tiny["recipe"], out_dir=tmp_path, scheduler=address,
                               progress=False)
    assert (result.n_recorded, result.failures, result.scheduler) == (N_TINY, (), address)
    assert _logs(tmp_path) == _logs(tiny["reference"])
    assert "| chained-mass | loners |" in result.table
    rows = result.analysis.to_rows()
    assert sum(r["n_missions"] for r in rows) == N_TINY


def test_sweep_command_prints_the_table_and_rejects_bad_input(tiny, tmp_path, capsys):
    import shutil

    from pursuit_replay.cli import main

    out = tmp_path / "logs"
    shutil.copytree(tiny["reference"], out)
    with pytest.MonkeyPatch.context() as mp_:
        mp_.setenv("PURSUIT_REPLAY_CACHE", str(tiny["root"] / "cache"))
        code = main(["sweep", str(tiny["recipe"]), "--out", str(out), "--workers", "1",
                     "--no-progress", "--controllers", "mixed-loss", "--r-phi", "1.0",
                     "--plots", str(tmp_path / "plots")])
    cap = capsys.readouterr()
    assert code == 0
    assert (tmp_path / "plots" / "fig10.png").is_file() and (tmp_path / "plots" / "fig11.png").is_file()
    # the overrides select 2 of the 12 missions, both already complete; the table covers the
    # folder (all 12 logs)
    assert "2 missions, 2 complete logs kept, 0 recorded" in cap.err
    assert "| dataset | controller |" in cap.out and "| chained-mass | loners |" in cap.out
    # several recipes share one folder; the default folder names them (not their dataset)
    from recorders import recipes
    from recorders.commands.sweep import default_out

    sources = ["demo", str(tiny["recipe"])]
    assert default_out(sources, [recipes.load_recipe(x) for x in sources]) == str(
        Path("out") / "sweep-demo+tiny")
    assert main(["sweep", str(tiny["recipe"]), "--workers", "0"]) == 2
    assert "--workers must be a positive integer" in capsys.readouterr().err
    assert main(["sweep", "no-such-recipe", "--out", str(out)]) == 2
    assert "no-such-recipe" in capsys.readouterr().err
    assert main(["sweep", str(tiny["recipe"]), "--controllers", "lonres"]) == 2
    assert "lonres" in capsys.readouterr().err


def test_a_folder_takes_one_sweep_at_a_time(tiny, tmp_path):
    import fcntl

    from pursuit_replay.errors import PursuitError
    from recorders.sweep import LOCK_NAME, run_sweep

    with open(tmp_path / LOCK_NAME, "a+") as f:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)  # "another sweep" holds the folder
        f.write("pid 12345\n")
        f.flush()
        with pytest.raises(PursuitError, match="another pursuit-replay run \\(pid 12345\\) is writing"):
            run_sweep(tiny["recipe"], out_dir=tmp_path, workers=1, progress=False)
    assert not list(tmp_path.rglob("*.mcap"))


# --------------------------------------------------------------------------------------------
# The demo, end to end


def test_demo_end_to_end(tmp_path, capsys):
    from pursuit_replay.cli import main
    from recorders import recipes

    out = tmp_path / "demo"
    with pytest.MonkeyPatch.context() as mp_:
        mp_.setenv("PURSUIT_REPLAY_CACHE", str(tmp_path / "cache"))
        assert main(["demo", "--out", str(out), "--no-progress"]) == 0
    cap = capsys.readouterr()
    n = len(recipes.expand(recipes.load_recipe("demo")))
    assert len(list((out / "logs").rglob("*.mcap"))) == n
    assert (out / "figures" / "fig10.png").stat().st_size > 10_000
    assert (out / "figures" / "fig11.png").stat().st_size > 10_000
    rrds = list(out.glob("*.rrd"))
    assert len(rrds) == 1 and rrds[0].stat().st_size > 10_000
    # the table, then where everything went
    assert "| dataset | controller | channel | r_phi_scaled | normalized_rms_error" in cap.out
    assert f"Everything is in {out.resolve()}" in cap.out
    for f in ("fig10.png", "fig11.png", rrds[0].name):
        assert f in cap.out
    assert f"{n} missions, 0 complete logs kept, {n} recorded" in cap.err


