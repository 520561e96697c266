"""Reading speed: the one log reader against a bare mcap read + JSON decode, in the same run.

Figures (messages per second, every message of every log counted, all topics):

``analyze_msgs_per_s``
    :func:`pursuit_replay.analysis.analyze_logs` (the paper's Fig. 10 statistics, §6.2.2) over
    the logs, one process. Baseline ``bare_mcap_msgs_per_s``: mcap's
    ``make_reader(f).iter_messages()`` and ``json.loads`` of every message, nothing kept.
    Goal: at least 4× the baseline.
``replay_msgs_per_s``
    :func:`pursuit_replay.replay.open_log` and every topic built as an :class:`xarray.Dataset`.
    Same baseline; goal: at least 1×.
``mcap_stream_msgs_per_s``
    mcap's public ``StreamReader`` walking the same files (no JSON): the figure quoted in
    :mod:`pursuit_replay.scan` for why the scan core parses records itself.
``analysis_ms_per_log`` and ``analysis_general_ms_per_log``
    :func:`pursuit_replay.analysis.mission_rms` of one log (what the §6.2 study's analysis does
    per mission), with the reader's fast paths (the fast walk, the per-site number checks on
    the bytes, no prefetch framing walk of a small file) and through its general paths only
    (the reader before them), interleaved in the same run; baselines: the bare mcap read +
    ``json.loads`` of the same log (``bare_mcap_ms_per_log``) and reading its bytes
    (``read_bytes_ms_per_log``). Goal: the fast paths at least 2× the general ones.

The logs are 176-step, 8-vehicle synthetic missions (:mod:`recorders.synthetic`) written by the
project's recorder (one chunk per step, nine topics, a ``/field`` snapshot every 5 steps), i.e.
the layout of a sweep's logs. Each timing is the best of ``repeat`` runs.

Run as a script (``python benchmarks/bench_read.py [--quick]``) or call :func:`run`.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Literal

if __package__ in (None, ""):  # run as a script from anywhere: the checkout first on the path
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

__all__ = ["run", "bare_mcap_read", "bench_analysis", "bench_per_log", "reader_paths", "make_logs"]

N_STEPS = 176
N_SITES = 8


def bare_mcap_read(
    paths: Iterable[str | os.PathLike[str]], *, decoder: Literal["json", "orjson"] = "json"
) -> int:
    """The baseline: every message of every log through mcap's reader, its JSON decoded.

    ``mcap.reader.make_reader(f).iter_messages()`` then ``json.loads(message.data)`` (or
    ``orjson.loads``) on each, nothing kept. Returns the number of messages.
    """
    import orjson
    from mcap.reader import make_reader

    loads = json.loads if decoder == "json" else orjson.loads
    n = 0
    for p in paths:
        with open(p, "rb") as f:
            for _s, _c, m in make_reader(f).iter_messages():
                loads(m.data)
                n += 1
    return n


def mcap_stream_read(paths: Iterable[str | os.PathLike[str]]) -> int:
    """mcap's public ``StreamReader`` over every record of every log (no JSON); messages seen."""
    from mcap.records import Message
    from mcap.stream_reader import StreamReader

    n = 0
    for p in paths:
        with open(p, "rb") as f:
            for rec in StreamReader(f, validate_crcs=True).records:
                n += type(rec) is Message
    return n


def _best(fn: Callable[[], Any], repeat: int) -> tuple[float, Any]:
    best, out = float("inf"), None
    for _ in range(max(1, repeat)):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def bench_analysis(
    paths: str | os.PathLike[str] | Iterable[str | os.PathLike[str]],
    *,
    workers: int = 1,
    reader: Literal["fast", "replay"] = "fast",
    repeat: int = 1,
) -> dict[str, Any]:
    """Time :func:`~pursuit_replay.analysis.analyze_logs` and :func:`bare_mcap_read` on the same
    logs (best of ``repeat``); the bare read is one process, compare it with ``workers=1``.

    Returns the keys ``n_logs``, ``n_messages``, ``workers``, ``reader``, ``analyze_s``,
    ``bare_mcap_s``, ``bare_mcap_orjson_s``, ``analyze_msgs_per_s``, ``bare_mcap_msgs_per_s``,
    ``bare_mcap_orjson_msgs_per_s`` and ``ratio``.
    """
    from pursuit_replay.analysis import analyze_logs, collect_logs

    files = [str(p) for p in collect_logs(paths)]
    t_an, an = _best(lambda: analyze_logs(files, workers=workers, reader=reader), repeat)
    t_bare, n = _best(lambda: bare_mcap_read(files), repeat)
    t_or, _ = _best(lambda: bare_mcap_read(files, decoder="orjson"), repeat)
    if an.n_messages != n:
        raise RuntimeError(f"the analyzer counted {an.n_messages} messages, mcap {n}")
    return {
        "n_logs": len(files), "n_messages": int(n), "workers": workers, "reader": reader,
        "analyze_s": t_an, "bare_mcap_s": t_bare, "bare_mcap_orjson_s": t_or,
        "analyze_msgs_per_s": n / t_an, "bare_mcap_msgs_per_s": n / t_bare,
        "bare_mcap_orjson_msgs_per_s": n / t_or, "ratio": t_bare / t_an,
    }


@contextmanager
def reader_paths(*, fast: bool) -> Iterator[None]:
    """The reader's fast paths on (as shipped) or off: the general walk and checks only, the
    prefetch framing walk of every file and the garbage collector running during the scan, as
    the reader was before them."""
    from pursuit_replay import scan, schema

    saved = scan._FAST_WALK, schema._FAST_SITES, scan._PREFETCH_FILE_RATIO
    scan._FAST_WALK = schema._FAST_SITES = fast
    if not fast:
        scan._PREFETCH_FILE_RATIO = 1 << 60  # never too small to be walked for prefetching
    try:
        yield
    finally:
        scan._FAST_WALK, schema._FAST_SITES, scan._PREFETCH_FILE_RATIO = saved


def bench_per_log(files: Iterable[str | os.PathLike[str]], *, repeat: int = 5) -> dict[str, float]:
    """Milliseconds per log of :func:`~pursuit_replay.analysis.mission_rms` with the fast paths
    and without (:func:`reader_paths`), of the bare mcap read + ``json.loads`` and of reading
    the bytes: each the best of ``repeat`` passes over ``files``, the four interleaved pass by
    pass (so a load that comes and goes weighs on all of them alike)."""
    from pursuit_replay.analysis import mission_rms

    files = [str(p) for p in files]

    def analysis(fast: bool) -> Callable[[], None]:
        def go() -> None:
            with reader_paths(fast=fast):
                for p in files:
                    mission_rms(p)
        return go

    def read_bytes() -> None:
        for p in files:
            Path(p).read_bytes()

    cases = {"analysis_ms_per_log": analysis(True), "analysis_general_ms_per_log": analysis(False),
             "bare_mcap_ms_per_log": lambda: bare_mcap_read(files),
             "read_bytes_ms_per_log": read_bytes}
    best = dict.fromkeys(cases, float("inf"))
    for _ in range(max(1, repeat)):
        for key, fn in cases.items():
            t0 = time.perf_counter()
            fn()
            best[key] = min(best[key], (time.perf_counter() - t0) * 1e3 / len(files))
    return best


def make_logs(directory: Path, n_logs: int) -> list[Path]:
    """``n_logs`` synthetic 176-step missions recorded into ``directory`` (seeds 0..n−1)."""
    from recorders.synthetic import record_synthetic_mission

    directory.mkdir(parents=True, exist_ok=True)
    return [record_synthetic_mission(directory / f"mission-{k:03d}.mcap", n_sites=N_SITES,
                                     n_steps=N_STEPS, seed=k) for k in range(n_logs)]


def _replay(files: list[Path]) -> int:
    import warnings

    from pursuit_replay.replay import open_log

    n = 0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for p in files:
            log = open_log(p)
            for topic in log.topics:
                log[topic]
            n += sum(log.message_counts.values())
    return n


def run(*, quick: bool = False) -> dict[str, Any]:
    """Measure the figures of the module docstring; JSON-able, each beside its baseline."""
    from benchmarks import figure

    n_logs, repeat = (6, 2) if quick else (40, 3)
    with tempfile.TemporaryDirectory(prefix="bench_read_") as tmp:
        files = make_logs(Path(tmp), n_logs)
        an = bench_analysis(files, repeat=repeat)
        n = an["n_messages"]
        t_replay, n_replay = _best(lambda: _replay(files), repeat)
        t_stream, n_stream = _best(lambda: mcap_stream_read(files), repeat)
        per_log = bench_per_log(files[: 8 if quick else 20], repeat=3 if quick else 7)
    if n_replay != n or n_stream != n:
        raise RuntimeError(f"message counts differ: bare {n}, replay {n_replay}, stream {n_stream}")
    bare = an["bare_mcap_msgs_per_s"]
    replay = n / t_replay
    return {
        "n_logs": n_logs,
        "n_messages": n,
        "steps_per_log": N_STEPS,
        "analyze_msgs_per_s": an["analyze_msgs_per_s"],
        "bare_mcap_msgs_per_s": bare,
        "bare_mcap_orjson_msgs_per_s": an["bare_mcap_orjson_msgs_per_s"],
        "analyze_ratio": an["ratio"],
        "analyze_goal_ratio": 4.0,
        "replay_msgs_per_s": replay,
        "replay_ratio": replay / bare,
        "replay_goal_ratio": 1.0,
        "mcap_stream_msgs_per_s": n / t_stream,
        **per_log,
        "analysis_speedup": per_log["analysis_general_ms_per_log"] / per_log["analysis_ms_per_log"],
        "analysis_goal_speedup": 2.0,
        "load_average": list(os.getloadavg()),
        "figures": [
            figure("analysis_ms_per_log", "mission_rms of one 176-step log, fast paths",
                   per_log["analysis_ms_per_log"], "ms", "the reader's general paths only",
                   per_log["analysis_general_ms_per_log"], higher_is_better=False,
                   target="≤ ½ the general paths",
                   note=f"bare mcap read + json.loads {per_log['bare_mcap_ms_per_log']:.2f} ms, "
                        f"reading the bytes {per_log['read_bytes_ms_per_log']:.2f} ms per log"),
            figure("analysis_general_ms_per_log", "mission_rms of one log, general paths only",
                   per_log["analysis_general_ms_per_log"], "ms", "bare mcap read + json.loads",
                   per_log["bare_mcap_ms_per_log"], higher_is_better=False),
            figure("analyze_msgs_per_s", "analysis (Fig. 10 table), one process", an["analyze_msgs_per_s"],
                   "msgs/s", "mcap read + json.loads", bare, target="≥ 4× bare"),
            figure("replay_msgs_per_s", "replay into xarray (open_log, every topic)", replay, "msgs/s",
                   "mcap read + json.loads", bare, target="≥ 1× bare"),
            figure("mcap_stream_msgs_per_s", "mcap StreamReader, every record, no JSON",
                   n / t_stream, "msgs/s", "mcap read + json.loads", bare,
                   note="context for the scan core's own parser (pursuit_replay.scan)"),
        ],
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer logs and repeats")
    args = parser.parse_args(argv)
    out = run(quick=args.quick)
    print(json.dumps(out, indent=2, ensure_ascii=False))
    return 0


if __name__ == "__main__":
    sys.exit(main())
