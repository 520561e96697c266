"""Sweeps: many independent missions, locally in a process pool or on Dask distributed.

The paper's study (§6.2.2, Fig. 10) is a grid of independent closed-loop missions: every
controller (§6.1) at every scalar-noise level R_φ/mean(|G|)² on every held-out instance of every
dataset, about 7,000 missions. Each mission is one MCAP log (DESIGN.md, "The log contract"), so a
sweep is embarrassingly parallel, and the log directory *is* the sweep's state:

* **resume** — a task whose log is already ``complete`` is kept untouched; a task whose log is
  missing, truncated, ``failed`` or ``incomplete`` is (re)run. Interrupting a sweep and running
  the same command again finishes it (DESIGN.md, "Scale");
* **locality** — tasks are batched into chunks of one ``(dataset, controller)`` each, at most
  :data:`MAX_CHUNK` missions of consecutive noise levels (a whole level's instances, or several
  levels' when a level has fewer: 4 × 25 for the field datasets), so a worker designs each of a
  chunk's controllers once and flies the whole chunk as one batch (:meth:`Campaign.run_tasks`);
* **determinism** — every random stream of a mission is seeded from its task (the recipe's
  seeds), never from the worker, and every worker runs its BLAS on one thread (the thread count
  changes the controller designs at round-off, ~1e-15): 1 worker, N workers and a Dask cluster
  of worker processes (Dask's nannies also start them with one BLAS thread) write
  byte-identical logs. Missions run in the calling process (``pursuit-replay record``, a Dask
  cluster of threads) match them bit for bit only under ``OPENBLAS_NUM_THREADS=1``;
* **engines** — locally a :class:`concurrent.futures.ProcessPoolExecutor` whose processes are
  forked from a ``forkserver`` that has imported the mission modules once
  (:func:`worker_context`), so a pool is ready in milliseconds rather than an interpreter start
  and ~2 s of imports per process; with ``scheduler=ADDRESS`` an existing Dask distributed
  scheduler (``distributed.Client(ADDRESS)``), never a home-made cluster. Each worker process
  loads the cached :class:`~recorders.scenarios.ScenarioSet` once (the calling process builds
  it first, filling the on-disk cache);
* **crash safety** — a log is closed when its mission ends, so completed logs survive a worker
  crash; chunks lost with a dead worker are retried once on a fresh pool (skipping the tasks
  whose logs did complete), and whatever is still missing is reported, to be resumed later.
  Ctrl-C stops the pool at once (its processes start with SIGINT ignored, so they print no
  tracebacks); the missions in flight leave truncated logs that the next run redoes;
* **one sweep per folder** — an advisory lock (``.sweep.lock``) refuses a second sweep writing
  into the same output folder.

As with any ``spawn``-based pool, a script calling :func:`run_sweep` with more than one worker
must guard its entry point with ``if __name__ == "__main__":``.

At the end the analyzer (:mod:`pursuit_replay.analysis`) runs over the output directory and the
result carries its table.

References
----------
Reed, B. & Hover, F. (2014). Oceanographic pursuit: Networked control of multiple vehicles
tracking dynamic ocean features. *Methods in Oceanography* 10, 21–43, §6.2.2 and Fig. 10.
"""

from __future__ import annotations

import contextlib
import functools
import os
import shutil
import signal
import sys
import tempfile
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pursuit_replay.errors import PursuitError, RecipeError, UnavailableError

from .campaign import (
    LOCK_NAME,
    PARTIAL_SUFFIX,
    Campaign,
    OutcomeStatus,
    ResumePlan,
    TaskOutcome,
    check_mission_count,
    check_out_dir,
    lock_folder,
)
from .campaign import _failure_text, _one_line, _safe_target

if TYPE_CHECKING:  # pragma: no cover
    from pursuit_replay.analysis import Analysis

__all__ = [
    "OutcomeStatus",
    "TaskOutcome",
    "Chunk",
    "WorkerSetup",
    "SweepResult",
    "default_workers",
    "check_scheduler_address",
    "plan_chunks",
    "LOCK_NAME",
    "run_chunks",
    "worker_context",
    "run_sweep",
    "analyze_folder",
]

#: seconds to wait for a Dask scheduler to answer before reporting it out of reach
SCHEDULER_CONNECT_TIMEOUT_S = 5

#: the address forms a Dask scheduler answers on
_SCHEDULER_SCHEMES = ("tcp", "tls", "inproc", "ucx", "ws", "wss")


def check_scheduler_address(address: str) -> str:
    """A Dask scheduler address, ``tcp://host:port`` (or ``host:port``), checked for form.

    Raises
    ------
    RecipeError
        Not of that form (one line naming it).
    """
    import re

    text = str(address).strip()
    m = re.fullmatch(r"(?:(?P<scheme>[a-z]+)://)?(?P<host>\[[0-9a-fA-F:.]+\]|[A-Za-z0-9_.-]+)"
                     r"(?::(?P<port>[0-9]{1,5}))?", text)
    ok = m is not None and (m["scheme"] in (None, *_SCHEDULER_SCHEMES))
    if ok and m["scheme"] != "inproc":
        ok = m["port"] is not None and 0 < int(m["port"]) < 65536
    if not ok:
        raise RecipeError(
            f"--scheduler {address!r}: not a Dask scheduler address; give tcp://HOST:PORT "
            "(as printed by `dask scheduler`)"
        )
    return text


#: upper bound on missions per chunk, and so on a chunk's batch (the batch step's fixed cost is
#: shared by all of its missions; beyond ~100 the gain is small and a chunk takes longer to
#: finish). A chunk holds one controller of one dataset: a whole noise level's instances (the
#: paper's 100), or several levels' (4 × 25), each level's design made once per chunk.
MAX_CHUNK = 100


@dataclass(frozen=True)
class Chunk:
    """A batch of tasks sharing one key (by default :func:`_task_key`: dataset, controller)."""

    key: tuple[Any, ...]
    tasks: tuple[Any, ...]
    names: tuple[str, ...]


@dataclass(frozen=True)
class WorkerSetup:
    """How a worker prepares its state once: ``state = function(*args)``.

    ``function`` must be importable by name (a module-level function) so the ``spawn`` start
    method and Dask can ship it by reference. ``key`` identifies the state in a worker's cache,
    so a long-lived Dask worker serving several sweeps keeps one state per sweep.
    """

    function: Callable[..., Any]
    args: tuple[Any, ...] = ()
    key: str = ""


@dataclass(frozen=True)
class SweepResult:
    """The outcome of :func:`run_sweep`.

    Attributes
    ----------
    out_dir : Path
        Directory holding one MCAP log per mission.
    recipe : str
        Name of the recipe swept.
    n_tasks : int
        Missions the (overridden) recipe expands to.
    n_kept : int
        Missions whose complete logs were found and left untouched.
    n_stale : int
        Missions whose complete log had another configuration (a recipe edit): recorded again.
    n_recorded : int
        Missions recorded (to a complete log) by this call.
    failures : tuple of TaskOutcome
        Missions that failed or were lost; rerun the sweep to retry them.
    workers : int
        Local worker processes used (0 on a Dask cluster).
    scheduler : str or None
        Dask scheduler address, if any.
    elapsed_s : float
        Wall-clock time of the recording phase.
    mission_cpu_s : float
        CPU seconds of the missions recorded, summed over workers: with ``elapsed_s`` and
        ``workers`` it tells how busy the workers were (a loaded machine shows here).
    analysis : pursuit_replay.analysis.Analysis or None
        The analyzer's result over ``out_dir`` (``None`` when ``analyze=False``, or when no
        log is usable because the missions failed); its
        ``errors`` and ``summary`` are ``xarray.Dataset`` s.
    table : str
        The analyzer's table (markdown), empty when not analyzed.
    """

    out_dir: Path
    recipe: str
    n_tasks: int
    n_kept: int
    n_recorded: int
    failures: tuple[TaskOutcome, ...]
    workers: int
    scheduler: str | None
    elapsed_s: float
    mission_cpu_s: float = 0.0
    n_stale: int = 0
    analysis: Analysis | None = field(default=None, repr=False)
    table: str = field(default="", repr=False)

    @property
    def n_failed(self) -> int:
        return len(self.failures)

    @property
    def missions_per_s(self) -> float:
        return self.n_recorded / self.elapsed_s if self.elapsed_s > 0 else float("nan")

    def to_xarray(self) -> Any:
        """The analyzer's summary table, dims ``(dataset, controller, r_phi)``."""
        if self.analysis is None:
            raise PursuitError("this sweep was run with analyze=False: no table to return")
        return self.analysis.summary

    def summary(self) -> str:
        """One paragraph: what ran, what was kept, what failed, where the logs are."""
        where = f"Dask scheduler {self.scheduler}" if self.scheduler else f"{self.workers} worker(s)"
        text = (
            f"sweep {self.recipe}: {self.n_tasks} missions, {self.n_kept} complete logs kept, "
            f"{self.n_recorded} recorded in {self.elapsed_s:.1f} s on {where}"
        )
        if self.n_stale:
            text += f" ({self.n_stale} stale logs of another configuration rerecorded)"
        if self.n_recorded:
            text += f" ({self.missions_per_s:.1f} missions/s)"
        text += f"; logs in {self.out_dir}"
        if self.failures:
            text += f"\n{len(self.failures)} mission(s) not complete (rerun the sweep to retry):"
            for o in self.failures[:10]:
                text += f"\n  {o.name}: {o.status}" + (f": {o.error}" if o.error else "")
            if len(self.failures) > 10:
                text += f"\n  ... and {len(self.failures) - 10} more"
        return text


def default_workers() -> int:
    """Worker processes by default: the CPUs this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


# --------------------------------------------------------------------------------------------
# Planning


def plan_chunks(
    tasks: Sequence[Any],
    *,
    key: Callable[[Any], tuple[Any, ...]],
    name: Callable[[Any], str],
    workers: int = 1,
    max_chunk: int = MAX_CHUNK,
) -> list[Chunk]:
    """Batch tasks by design key, then split each batch so the workers stay balanced.

    Tasks sharing ``key(task)`` (a sweep's: dataset and controller) go to one chunk, in their
    original order (noise level by noise level), so a chunk's few designs serve them all and
    its missions fly as one batch. A batch longer than
    ``min(max_chunk, ceil(n / (4 workers)))`` is split into near-equal pieces: at least about
    four chunks per worker keep the tail of the sweep short and the progress bar moving.
    Chunks are ordered largest first (longest-processing-time-first scheduling), and the last
    ``2 workers`` of them are halved so that the workers finish close together.

    Parameters
    ----------
    tasks : sequence
        The missions to run.
    key, name : callable
        ``key(task)`` the design key, ``name(task)`` the log's file name.
    workers : int
        Workers the chunks will be spread over.
    max_chunk : int
        Upper bound on missions per chunk.
    """
    if max_chunk < 1:
        raise ValueError(f"max_chunk must be >= 1, got {max_chunk}")
    groups: dict[tuple[Any, ...], list[Any]] = {}
    for t in tasks:
        groups.setdefault(key(t), []).append(t)
    n = len(tasks)
    limit = max(1, min(max_chunk, -(-n // (4 * max(1, workers)))))
    chunks: list[Chunk] = []
    for k, group in groups.items():
        pieces = -(-len(group) // limit)
        size = -(-len(group) // pieces)
        for i in range(0, len(group), size):
            part = tuple(group[i : i + size])
            chunks.append(Chunk(k, part, tuple(name(t) for t in part)))
    chunks.sort(key=lambda c: -len(c.tasks))  # stable: equal sizes keep recipe order
    # a guided tail: the last 2·workers chunks are halved, so the workers finish within about
    # half a chunk of each other (the price: a few more designs, one per extra process and key)
    w = max(1, workers)
    if w > 1 and len(chunks) > 2 * w:
        head, tail = chunks[: -2 * w], chunks[-2 * w:]
        halves: list[Chunk] = []
        for c in tail:
            if len(c.tasks) < 2:
                halves.append(c)
                continue
            m = (len(c.tasks) + 1) // 2
            halves += [Chunk(c.key, c.tasks[:m], c.names[:m]), Chunk(c.key, c.tasks[m:], c.names[m:])]
        chunks = head + sorted(halves, key=lambda c: -len(c.tasks))
    return chunks


# --------------------------------------------------------------------------------------------
# Worker side: one state per process (or per Dask worker), built once


_STATE: dict[str, Any] = {}
_STATE_LOCK = threading.Lock()
#: states a process keeps (a long-lived Dask worker serving several sweeps keeps the newest)
_STATE_CAPACITY = 2


def _worker_state(setup: WorkerSetup) -> Any:
    """The state of ``setup`` in this process, built on first use (thread-safe)."""
    with _STATE_LOCK:
        if setup.key in _STATE:
            _STATE[setup.key] = _STATE.pop(setup.key)  # most recently used last
            return _STATE[setup.key]
        state = setup.function(*setup.args)
        _STATE[setup.key] = state
        while len(_STATE) > _STATE_CAPACITY:
            _STATE.pop(next(iter(_STATE)))
        return state


def _pool_initializer(setup: WorkerSetup) -> None:
    """ProcessPoolExecutor initializer: ignore Ctrl-C (the parent stops the pool), then build
    the worker's state before the first chunk."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _worker_state(setup)


#: modules a sweep worker needs, imported once by the forkserver (forked workers inherit them)
PRELOAD: tuple[str, ...] = (
    "numpy", "scipy.linalg", "scipy.signal", "xarray", "orjson", "mcap.writer", "mcap.reader",
    "control", "pursuit_replay.replay", "pursuit_replay.analysis", "recorders.sweep",
    "recorders.recipes", "recorders.scenarios", "recorders.ensembles", "recorders.identification",
    "recorders.projector", "recorders.vehicles", "recorders.channels", "recorders.estimators",
    "recorders.controllers", "recorders.mission", "recorders.recorder", "recorders.campaign",
    "recorders.batch", "recorders.batch_recorder",
)

#: every sweep worker runs its BLAS on one thread: missions are far too small to gain from more,
#: and the number of BLAS threads changes the controller designs' last bits
WORKER_ENV: dict[str, str] = {
    "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
    "VECLIB_MAXIMUM_THREADS": "1", "NUMEXPR_NUM_THREADS": "1",
}

_CONTEXT_LOCK = threading.Lock()


@contextlib.contextmanager
def _worker_env() -> Iterator[None]:
    """Set :data:`WORKER_ENV` while worker processes (or the forkserver) start."""
    saved = {k: os.environ.get(k) for k in WORKER_ENV}
    os.environ.update(WORKER_ENV)
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def worker_context() -> Any:
    """The multiprocessing context of local sweep workers, started if need be.

    Where the platform has it, a ``forkserver`` that imports :data:`PRELOAD` once under
    :data:`WORKER_ENV`: pool processes are then forked from it ready to work (no interpreter
    start, no imports: ~2 s per process otherwise) and all run single-threaded BLAS, so a
    mission's log does not depend on which worker — or which machine's core count — ran it.
    The server is started here, in the background, so its imports overlap the caller's own
    preparation; it lives as long as this process and serves every later sweep. Elsewhere
    (Windows) it is ``spawn``, with :data:`WORKER_ENV` set while the children start.
    """
    import multiprocessing as mp

    if "forkserver" not in mp.get_all_start_methods():  # pragma: no cover - not POSIX
        return mp.get_context("spawn")
    from multiprocessing import forkserver

    ctx = mp.get_context("forkserver")
    with _CONTEXT_LOCK:
        server = forkserver._forkserver  # the process-wide server of the forkserver context
        if getattr(server, "_forkserver_pid", None) is None:
            ctx.set_forkserver_preload(list(PRELOAD))
            with _worker_env():
                forkserver.ensure_running()
    return ctx


def _pool_chunk(
    setup: WorkerSetup,
    chunk_function: Callable[[Any, Sequence[Any], Path], list[TaskOutcome]],
    chunk: Chunk,
    out_dir: str,
) -> list[TaskOutcome]:
    return chunk_function(_worker_state(setup), chunk.tasks, Path(out_dir))


def _dask_chunk(
    setup: WorkerSetup,
    chunk_function: Callable[[Any, Sequence[Any], Path], list[TaskOutcome]],
    chunk: Chunk,
) -> tuple[list[TaskOutcome], dict[str, bytes]]:
    """Run a chunk on a Dask worker into a private directory and return the logs' bytes.

    Dask workers need not share a file system with the client, so the worker writes its logs
    to a temporary directory and returns them; the client stores them (atomically) in the
    sweep's output directory.
    """
    state = _worker_state(setup)
    tmp = tempfile.mkdtemp(prefix="pursuit-sweep-")
    try:
        outcomes = chunk_function(state, chunk.tasks, Path(tmp))
        blobs: dict[str, bytes] = {}
        for o in outcomes:
            p = Path(tmp) / o.name
            if p.is_file():
                blobs[o.name] = p.read_bytes()
        return outcomes, blobs
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _write_atomic(out: Path, name: str, data: bytes) -> None:
    """Store a log returned by a Dask worker: a temporary file beside it, renamed into place;
    never through a symlink; a failed write leaves no partial file."""
    path = _safe_target(out, name)
    tmp = path.with_name(f".{path.name}.{os.getpid()}-{threading.get_ident()}{PARTIAL_SUFFIX}")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0), 0o644)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
    os.replace(tmp, path)


# --------------------------------------------------------------------------------------------
# Engines


class _Progress:
    """A tqdm bar on stderr (missions, with ETA), or nothing."""

    def __init__(self, total: int, *, enabled: bool, desc: str) -> None:
        self._bar = None
        if enabled and total > 0:
            from tqdm import tqdm

            self._bar = tqdm(
                total=total, desc=desc, unit="mission", file=sys.stderr, smoothing=0.1,
                dynamic_ncols=True,
            )
        self._lock = threading.Lock()
        self._bad = 0

    def update(self, outcomes: Sequence[TaskOutcome]) -> None:
        if self._bar is not None:
            with self._lock:
                bad = sum(o.status != "complete" for o in outcomes)
                if bad:
                    self._bad += bad
                    self._bar.set_postfix_str(f"{self._bad} not complete", refresh=False)
                self._bar.update(len(outcomes))

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()


@contextlib.contextmanager
def _sigint_ignored() -> Iterator[None]:
    """Ignore SIGINT while pool processes spawn: they inherit SIG_IGN and so never print a
    KeyboardInterrupt traceback; Ctrl-C reaches this process, which terminates them."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


def _terminate(pool: Any) -> None:
    """Terminate a ProcessPoolExecutor's processes at once (Python ≥ 3.14 has a method)."""
    method = getattr(pool, "terminate_workers", None)
    if callable(method):
        method()
        return
    for proc in list((getattr(pool, "_processes", None) or {}).values()):
        with contextlib.suppress(Exception):
            proc.terminate()


def _lost(chunk: Chunk, why: str) -> list[TaskOutcome]:
    return [TaskOutcome(n, "lost", why) for n in chunk.names]


def run_chunks(
    chunks: Sequence[Chunk],
    *,
    setup: WorkerSetup,
    chunk_function: Callable[[Any, Sequence[Any], Path], list[TaskOutcome]],
    out_dir: str | os.PathLike[str],
    workers: int | None = None,
    scheduler: str | None = None,
    progress: bool = True,
    desc: str = "sweep",
    still_missing: Callable[[Chunk], Chunk | None] | None = None,
    retries: int = 1,
    in_process: bool = False,
) -> list[TaskOutcome]:
    """Run chunks of tasks locally (process pool) or on Dask; return one outcome per task.

    ``chunk_function(state, tasks, out_dir)`` runs every task of a chunk, writing one log per
    task into ``out_dir`` and returning one :class:`TaskOutcome` per task; it must catch a
    task's exception and report it as ``failed``. ``state`` is ``setup.function(*setup.args)``,
    built once per worker process.

    Locally, a pool of ``workers`` processes (:func:`worker_context`: forked from a
    ``forkserver`` that has the mission modules imported, with one BLAS thread each) gets the
    chunks, two in flight per process; ``in_process=True`` runs them in the calling process
    instead (debugging). When a pool process dies, the chunks the pool held are retried on a
    fresh pool (``retries`` times), after ``still_missing(chunk)`` has removed the tasks whose
    logs were completed anyway; what remains is reported ``lost``.

    With ``scheduler`` (a Dask distributed address) chunks are submitted to that cluster; its
    workers return the logs' bytes and they are written into ``out_dir`` here.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    total = sum(len(c.tasks) for c in chunks)
    bar = _Progress(total, enabled=progress, desc=desc)
    try:
        if scheduler is not None:
            return _run_dask(chunks, setup, chunk_function, out, scheduler, bar)
        n = default_workers() if workers is None else int(workers)
        if n < 1:
            raise RecipeError(f"workers must be >= 1, got {workers}")
        if in_process:
            return _run_here(chunks, setup, chunk_function, out, bar)
        return _run_local(chunks, setup, chunk_function, out, n, bar, still_missing, retries)
    finally:
        bar.close()


def _run_local(
    chunks: Sequence[Chunk],
    setup: WorkerSetup,
    chunk_function: Callable[..., list[TaskOutcome]],
    out: Path,
    workers: int,
    bar: _Progress,
    still_missing: Callable[[Chunk], Chunk | None] | None,
    retries: int,
) -> list[TaskOutcome]:
    import concurrent.futures as cf
    from concurrent.futures.process import BrokenProcessPool

    pending: deque[Chunk] = deque(chunks)
    results: list[TaskOutcome] = []

    def record(outcomes: Sequence[TaskOutcome]) -> None:
        results.extend(outcomes)
        bar.update(outcomes)

    ctx = worker_context()
    attempt = 0
    n_pool = max(1, min(workers, len(chunks)))
    while True:
        pool = cf.ProcessPoolExecutor(
            max_workers=n_pool, mp_context=ctx, initializer=_pool_initializer, initargs=(setup,),
        )
        in_flight: dict[cf.Future[list[TaskOutcome]], Chunk] = {}
        lost: list[Chunk] = []
        broken = False
        try:
            while pending or in_flight:
                # two chunks per process in flight: one running, one queued behind it
                while pending and not broken and len(in_flight) < 2 * n_pool:
                    c = pending.popleft()
                    with _sigint_ignored(), _worker_env():  # for spawn: children start so
                        fut = pool.submit(_pool_chunk, setup, chunk_function, c, str(out))
                    in_flight[fut] = c
                if not in_flight:
                    break
                done, _ = cf.wait(in_flight, return_when=cf.FIRST_COMPLETED)
                for f in done:
                    c = in_flight.pop(f)
                    try:
                        record(f.result())
                    except BrokenProcessPool:
                        broken = True
                        lost.append(c)
                    except Exception as exc:  # noqa: BLE001 - the chunk function itself raised
                        record([TaskOutcome(n, "failed", _one_line(exc)) for n in c.names])
                if broken and not in_flight:
                    break
        except BaseException:
            # interrupted (Ctrl-C) or failing: stop the pool now; the missions it was flying
            # leave truncated logs, which the next run of the sweep redoes
            _terminate(pool)
            raise
        finally:
            pool.shutdown(wait=True, cancel_futures=True)
        if not broken:
            return results
        # a pool process died: retry what the pool held, skipping logs that completed anyway
        retry = [r for c in lost if (r := still_missing(c) if still_missing else c)]
        done_names = {n for c in lost for n in c.names} - {n for c in retry for n in c.names}
        record([TaskOutcome(n, "complete") for n in sorted(done_names)])
        if attempt >= retries:
            for c in [*retry, *pending]:
                record(_lost(c, "worker process died"))
            return results
        attempt += 1
        pending.extendleft(reversed(retry))


def _run_here(
    chunks: Sequence[Chunk],
    setup: WorkerSetup,
    chunk_function: Callable[..., list[TaskOutcome]],
    out: Path,
    bar: _Progress,
) -> list[TaskOutcome]:
    """Every chunk in the calling process (debugging; no pool, no isolation)."""
    state = _worker_state(setup)
    results: list[TaskOutcome] = []
    for c in chunks:
        outcomes = chunk_function(state, c.tasks, out)
        results.extend(outcomes)
        bar.update(outcomes)
    return results


def _run_dask(
    chunks: Sequence[Chunk],
    setup: WorkerSetup,
    chunk_function: Callable[..., list[TaskOutcome]],
    out: Path,
    scheduler: str,
    bar: _Progress,
) -> list[TaskOutcome]:
    try:
        import distributed
    except ImportError as exc:
        raise RecipeError(
            f"--scheduler {scheduler} needs Dask distributed: pip install 'pursuit_replay[dask]'"
        ) from exc
    try:
        client = distributed.Client(scheduler, set_as_default=False,
                                    timeout=f"{SCHEDULER_CONNECT_TIMEOUT_S}s")
    except (OSError, TimeoutError) as exc:
        why = _one_line(exc)
        raise UnavailableError(
            f"cannot reach the Dask scheduler at {scheduler} within "
            f"{SCHEDULER_CONNECT_TIMEOUT_S} s ({why}); start one with "
            "`dask scheduler` and `dask worker ADDRESS`, or drop --scheduler"
        ) from None
    results: list[TaskOutcome] = []
    try:
        futures = {
            client.submit(_dask_chunk, setup, chunk_function, c, pure=False): c for c in chunks
        }
        for fut in distributed.as_completed(list(futures), loop=client.loop):
            c = futures.pop(fut)
            try:
                outcomes, blobs = fut.result()
            except Exception as exc:  # noqa: BLE001 - KilledWorker, a raising chunk, ...
                outcomes, blobs = _lost(c, _one_line(exc)), {}
            for name, data in blobs.items():
                _write_atomic(out, name, data)
            results.extend(outcomes)
            bar.update(outcomes)
    finally:
        client.close()
    return results


# --------------------------------------------------------------------------------------------
# The mission sweep


def _recipe_key(recipe: Any) -> str:
    """A stable key of a recipe's worker state (its scenario set)."""
    import hashlib
    import json

    text = json.dumps(recipe.to_dict(), sort_keys=True, default=str)
    return "sweep-" + hashlib.sha256(text.encode()).hexdigest()[:16]


def _sweep_setup(
    recipe: Any, instances: tuple[int, ...] = (), progress: bool = False
) -> Campaign:
    """Worker setup: the recipe's :class:`~recorders.campaign.Campaign`, its ScenarioSet built
    (or loaded from the on-disk cache) once.

    The calling process builds it first with the instances to be flown, which fills the disk
    cache (projection, identification, every instance's truth FPs); pool and Dask workers then
    pass no instances and load each instance's truth from the cache on first use.
    """
    campaign = Campaign(recipe, progress=progress)
    campaign.scenario_set(instances=instances)
    return campaign


def _sweep_chunk(
    state: Campaign, tasks: Sequence[Any], out_dir: Path, *, batch_size: int | None = None
) -> list[TaskOutcome]:
    """Record every mission of a chunk (one controller), batched: :meth:`Campaign.run_tasks`
    (``functools.partial(_sweep_chunk, batch_size=B)`` pickles by reference, for pool and Dask
    workers)."""
    return state.run_tasks(tasks, out_dir, batch_size=batch_size)


def _task_key(task: Any) -> tuple[Any, ...]:
    """A chunk's key: one controller of one dataset (its noise levels in the recipe's order)."""
    return (task.dataset, task.controller)


def _task_name(task: Any) -> str:
    return str(task.filename)


def run_sweep(
    recipe: Any,
    *,
    out_dir: str | os.PathLike[str],
    workers: int | None = None,
    scheduler: str | None = None,
    progress: bool = True,
    instances: int | None = None,
    controllers: Sequence[str] | None = None,
    r_phi: Sequence[float] | None = None,
    seed: int | None = None,
    analyze: bool = True,
    max_chunk: int = MAX_CHUNK,
    max_missions: int | None = None,
    yes: bool = False,
    batch_size: int | None = None,
) -> SweepResult:
    """Record every mission of a recipe that has no complete log yet, then analyze the logs.

    The recipe (a :class:`~recorders.recipes.Recipe`, a built-in name or a TOML path) is
    overridden (``instances``, ``controllers``, ``r_phi`` as R_φ/mean(|G|)², ``seed``) and
    expanded into missions, one per (noise level, controller, held-out instance). Missions with
    a complete log in ``out_dir`` are kept; the others (no log, truncated, ``failed``,
    ``incomplete``) are recorded, batched per (dataset, controller), at most :data:`MAX_CHUNK`
    missions of consecutive noise levels a chunk, so each worker designs a chunk's controllers
    once and flies the chunk as one batch. Each task's seeds come from the task itself
    (:func:`recorders.recipes.mission_seed`), so the logs do not depend on the workers.

    Parameters
    ----------
    recipe : Recipe, str or path
        What to sweep.
    out_dir : path
        Where the logs go (``out_dir / task.filename``); also the sweep's resume state.
    workers : int, optional
        Local worker processes; default: the CPUs available. Ignored with ``scheduler``.
    scheduler : str, optional
        Address of a running Dask distributed scheduler (``tcp://host:8786``). Its workers need
        ``pursuit_replay`` installed; they return the logs, which are written here.
    progress : bool
        Show a tqdm progress bar with an ETA on stderr.
    instances, controllers, r_phi, seed
        Overrides, as :func:`recorders.recipes.apply_overrides`.
    analyze : bool
        Run :mod:`pursuit_replay.analysis` over ``out_dir`` at the end.
    max_chunk : int
        Upper bound on missions per chunk.
    max_missions : int, optional
        Refuse a recipe expanding to more missions than this unless ``yes``
        (:func:`recorders.campaign.check_mission_count`); ``None``: no limit.
    yes : bool
        Run however many missions the recipe expands to.
    batch_size : int, optional
        Missions a worker flies together (:func:`recorders.batch.record_batch`); ``None``
        picks it from a memory budget. The logs do not depend on it.

    Returns
    -------
    SweepResult

    Raises
    ------
    RecipeError
        Bad recipe, overrides or worker count, or an unreachable scheduler.
    """
    from recorders import recipes as _recipes

    if not isinstance(recipe, _recipes.Recipe):
        recipe = _recipes.load_recipe(recipe)
    recipe = _recipes.apply_overrides(
        recipe, instances=instances, controllers=controllers, r_phi=r_phi, seed=seed
    )
    if workers is not None and (isinstance(workers, bool) or int(workers) < 1):
        raise RecipeError(f"workers must be a positive integer, got {workers!r}")
    if batch_size is not None and (isinstance(batch_size, bool) or not isinstance(batch_size, int)
                                   or batch_size < 1):
        raise RecipeError(f"batch size must be a positive integer, got {batch_size!r}")
    if scheduler is not None:
        scheduler = check_scheduler_address(scheduler)
    n_workers = 0 if scheduler is not None else (default_workers() if workers is None else int(workers))
    out = check_out_dir(out_dir).resolve()
    check_mission_count(_recipes.mission_count(recipe), max_missions=max_missions, yes=yes,
                        interactive=False if not progress else None, what=recipe.origin)
    if scheduler is None:
        worker_context()  # the forkserver imports in the background while we prepare

    with lock_folder(out, command="sweep"):
        return _sweep_locked(recipe, out, n_workers=n_workers, scheduler=scheduler,
                             progress=progress, analyze=analyze, max_chunk=max_chunk,
                             batch_size=batch_size)


def _sweep_locked(
    recipe: Any, out: Path, *, n_workers: int, scheduler: str | None, progress: bool,
    analyze: bool, max_chunk: int, batch_size: int | None = None,
) -> SweepResult:
    from recorders import recipes as _recipes

    key = _recipe_key(recipe)
    # the calling process's campaign: it checks the logs (resume by content) and builds the
    # scenario cache once, so pool workers only load it
    state: Campaign = _worker_state(WorkerSetup(_sweep_setup, (recipe, (), progress), key))
    tasks = list(state.tasks)
    plan: ResumePlan = state.plan(out, progress=progress)
    todo = list(plan.todo)
    n_kept = plan.kept
    t0 = time.perf_counter()
    outcomes: list[TaskOutcome] = []
    if todo:
        needed = tuple(sorted({int(t.instance) for t in todo}))
        state.scenario_set(instances=needed)
        chunks = plan_chunks(
            todo, key=_task_key, name=_task_name, workers=max(1, n_workers), max_chunk=max_chunk
        )
        by_name = {t.filename: t for t in todo}

        def still_missing(c: Chunk) -> Chunk | None:
            left = state.plan(out, [by_name[n] for n in c.names]).todo
            return Chunk(c.key, tuple(left), tuple(t.filename for t in left)) if left else None

        outcomes = run_chunks(
            chunks,
            setup=WorkerSetup(_sweep_setup, (recipe,), key),
            chunk_function=(_sweep_chunk if batch_size is None
                            else functools.partial(_sweep_chunk, batch_size=batch_size)),
            out_dir=out,
            workers=n_workers or None,
            scheduler=scheduler,
            progress=progress,
            desc=f"sweep {recipe.name}",
            still_missing=still_missing,
        )
    elapsed = time.perf_counter() - t0
    failures = tuple(sorted((o for o in outcomes if o.status != "complete"), key=lambda o: o.name))
    n_recorded = sum(o.status == "complete" for o in outcomes)

    analysis = None
    table = ""
    if analyze:
        from pursuit_replay.errors import LogError

        try:
            analysis, table = analyze_folder(out, workers=n_workers or 1, progress=progress)
        except LogError:
            if not failures:
                raise  # (when every mission failed before it had a log, ``failures`` says why)
    return SweepResult(
        out_dir=out, recipe=recipe.name, n_tasks=len(tasks), n_kept=n_kept,
        n_recorded=n_recorded, failures=failures, workers=n_workers, scheduler=scheduler,
        elapsed_s=elapsed, mission_cpu_s=sum(o.cpu_s for o in outcomes), analysis=analysis,
        table=table, n_stale=plan.stale,
    )


def analyze_folder(
    out: str | os.PathLike[str], *, workers: int = 1, progress: bool = False
) -> tuple[Analysis, str]:
    """Run the analyzer (:func:`pursuit_replay.analysis.analyze_logs`) over a log folder; its
    result and its markdown table."""
    from pursuit_replay.analysis import analyze_logs

    result = analyze_logs(Path(out), workers=max(1, workers), progress=progress)
    return result, result.to_markdown()
