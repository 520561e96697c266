"""Benchmark of the log contract: recording and replay throughput beside bare-mcap baselines.

Recording must not dominate a mission, and reading a log into xarray should run
at ≥ 80 % of the speed of a bare ``mcap`` sequential read-and-decode of the same file. This
script measures, in one run and on the same mission-shaped stream (N = 8 sites, T = 176 steps,
the 8 per-step topics, 9 with ``--field``, several missions):

* ``record``: :class:`recorders.recorder.MissionRecorder` (orjson, zstd, a flush per step) on
  :class:`recorders.mcap_writer.Writer`;
* ``record_mcap_writer``: the same recorder on ``mcap.writer.Writer`` (the recorder before the
  fast writer; the files must be byte-identical, ``record_files_identical_on_both_writers``);
* ``bare_write``: ``json.dumps`` of the same messages + ``Writer.add_message`` with mcap's
  defaults (1 MiB zstd chunks, no flushing) — the issue's baseline (~75k msg/s here);
* ``add_message_floor`` / ``fast_add_message_floor``: ``add_message`` of pre-encoded bytes alone
  on mcap's writer / on ours, mcap's defaults;
* ``mcap_flush_per_step_floor`` / ``fast_flush_per_step_floor``: the same in the recorder's
  pattern (64 KiB chunks, data CRCs, a flush — one zstd chunk — per step): the writer's share
  of ``record``;
* ``encode_floor``: ``orjson.dumps`` of every message and nothing else — the contract's
  irreducible cost (JSON text of every float);
* ``zstd_floor``: zstd level 3 (mcap's) of each step's chunk alone — the price of a compressed
  chunk per step, which byte identity with mcap's writer fixes;
* ``read``: :func:`pursuit_replay.replay.open_log` plus every topic built as an xarray Dataset;
* ``bare_read``: mcap ``NonSeekingReader.iter_messages(log_time_order=False)`` + ``json.loads``,
  and ``bare_read_seeking``: ``make_reader`` (summary-driven, log-time order) + ``json.loads``
  — the issue's baseline (~95k msg/s here); the read ratio is taken against the faster of the two.

Write figures are given in messages per second, µs per step and ms per mission. Each figure is
the best single mission over ``repeats`` rounds in which the measurements take turns mission by
mission, so that load from other processes on a shared machine hits them alike; every write goes
to a new file (overwriting a just-written log stalls ``open`` on ext4, see
:func:`_best_interleaved`). Run
``python benchmarks/bench_log.py [--json] [--missions M] [--repeats R] [--field]``.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from pursuit_replay import schema

__all__ = ["mission_stream", "bench_log", "sigkill_loss", "format_bench", "main"]


def mission_stream(
    rng: np.random.Generator,
    *,
    n_sites: int = 8,
    n_steps: int = 176,
    with_field: tuple[int, int] | None = None,
) -> list[dict[str, dict[str, np.ndarray]]]:
    """One mission's per-step messages (every required topic, and ``/field`` on a (ny, nx) grid
    if ``with_field``), random but realistically shaped."""
    steps = []
    for _ in range(n_steps):
        msgs: dict[str, dict[str, np.ndarray]] = {}
        for topic in schema.REQUIRED_TOPICS:
            msgs[topic] = {
                f.name: (rng.random(n_sites) < 0.75)
                if f.kind == "boolean"
                else rng.normal(size=n_sites)
                for f in schema.TOPICS[topic].fields
            }
        if with_field is not None:
            ny, nx = with_field
            msgs["/field"] = {
                "x": np.arange(nx, dtype=float),
                "y": np.arange(ny, dtype=float),
                "phi": rng.normal(size=(ny, nx)),
            }
        steps.append(msgs)
    return steps


def _config(n_sites: int, n_steps: int, mission: int) -> dict[str, Any]:
    return {
        "dataset": "bench",
        "instance": mission,
        "controller": "lower-bound",
        "channel": "IL",
        "n_sites": n_sites,
        "n_steps": n_steps,
        "dt_s": 0.5,
        "r_phi": 0.01,
        "r_phi_scaled": 0.01,
        "identification_rms": 1.0,
        "seeds": {"mission": mission},
    }


def _best_interleaved(
    fns: dict[str, Callable[[int, Path], None]], repeats: int, missions: int, tmpdir: Path
) -> dict[str, float]:
    """Best time (s) of one mission of each function, ``fn(m, path)`` for every mission ``m`` in
    ``repeats`` rounds, the functions taking turns mission by mission, so that load from other
    processes on a shared machine hits them alike (and a best of many short runs sees through
    it). ``path`` is a new file each time (the previous one is removed before the clock starts):
    truncating a just-written file of a few hundred kB stalls ``open`` for ~3 ms (median) on
    this machine's ext4, a cost of overwriting, not of recording."""
    best = dict.fromkeys(fns, float("inf"))
    clock = time.perf_counter
    for _ in range(repeats):
        for m in range(missions):
            for name, fn in fns.items():
                path = tmpdir / f"{name}-{m}.mcap"
                path.unlink(missing_ok=True)
                t0 = clock()
                fn(m, path)
                best[name] = min(best[name], clock() - t0)
    return best


def _mcap_recorder_class() -> type:
    """MissionRecorder on ``mcap.writer.Writer`` (the recorder before the fast writer), with the
    ``add_messages`` loop that :meth:`recorders.mcap_writer.Writer.add_messages` equals."""
    from mcap.writer import Writer

    from recorders.recorder import MissionRecorder

    class McapWriterWithBatch(Writer):
        def __init__(self, *args, zstd_level: int | None = None, **kwargs):  # noqa: ANN002, ANN003
            super().__init__(*args, **kwargs)  # mcap picks its own zstd level (3)

        def add_messages(self, log_time, publish_time, sequence, messages):  # noqa: ANN001
            for channel_id, data in messages:
                self.add_message(channel_id, log_time, data, publish_time, sequence)

    class McapMissionRecorder(MissionRecorder):
        _writer_class = McapWriterWithBatch

    return McapMissionRecorder


def bench_log(
    *,
    missions: int = 10,
    n_sites: int = 8,
    n_steps: int = 176,
    repeats: int = 3,
    seed: int = 0,
    sigkill_trials: int = 0,
    field: bool = False,
) -> dict[str, Any]:
    """Run the benchmark; returns figures in messages per second, per step and per mission.

    Parameters
    ----------
    missions : int
        Distinct missions (each one file of ``n_steps × 8`` messages, 9 with ``field``).
    n_sites, n_steps : int
        Mission shape (the paper's double gyre: 8 sites, 176 steps).
    repeats : int
        Rounds over the missions; each figure is the best single mission of
        ``missions × repeats`` runs.
    seed : int
        Seed of the generator of the message values (and of the kill times).
    sigkill_trials : int
        If positive, also measure :func:`sigkill_loss` for the recorder's default (a flush per
        step) and, for comparison, for chunking alone (64 KiB and 4 KiB chunks, no flush).
    field : bool
        Also record a ``/field`` snapshot (a 10 × 16 grid) every step.

    Returns
    -------
    dict
        ``msgs_per_s`` of every measurement; ``us_per_step`` and ``ms_per_mission`` of the write
        measurements; the ratios; file sizes; the SIGKILL figures.
    """
    import struct

    import orjson
    import zstandard
    from mcap.reader import NonSeekingReader, make_reader
    from mcap.writer import CompressionType
    from mcap.writer import Writer as McapWriter

    from pursuit_replay.replay import open_log

    from recorders.mcap_writer import Writer as FastWriter
    from recorders.recorder import DEFAULT_CHUNK_SIZE, MissionRecorder

    McapMissionRecorder = _mcap_recorder_class()
    rng = np.random.default_rng(seed)
    grid = (10, 16) if field else None
    streams = [mission_stream(rng, n_sites=n_sites, n_steps=n_steps, with_field=grid)
               for _ in range(missions)]
    topics = schema.REQUIRED_TOPICS + (schema.OPTIONAL_TOPICS if field else ())
    n_topics = len(topics)
    n_msgs = missions * n_steps * n_topics
    dt_s = 0.5
    opt = orjson.OPT_SERIALIZE_NUMPY

    with tempfile.TemporaryDirectory(prefix="bench_log_") as tmp:
        tmpdir = Path(tmp)
        rec_paths = [tmpdir / f"rec{m}.mcap" for m in range(missions)]

        def recorder(cls: type) -> Callable[[int, Path], None]:
            def run(m: int, path: Path) -> None:
                with cls(path, _config(n_sites, n_steps, m), field_topic=field) as rec:
                    for t, msgs in enumerate(streams[m]):
                        rec.write_step(t, msgs)
            return run

        def bare_write(m: int, path: Path) -> None:
            with open(path, "wb") as f:
                w = McapWriter(f, compression=CompressionType.ZSTD)
                w.start()
                ids = {}
                for topic in topics:
                    sid = w.register_schema(
                        schema.schema_name(topic), "jsonschema", schema.schema_bytes(topic)
                    )
                    ids[topic] = w.register_channel(topic, "json", sid)
                for t, msgs in enumerate(streams[m]):
                    t_ns = schema.step_to_ns(t, dt_s)
                    for topic, fields in msgs.items():
                        doc = {"step": t, **{k: v.tolist() for k, v in fields.items()}}
                        w.add_message(ids[topic], t_ns, json.dumps(doc).encode(), t_ns)
                w.finish()

        encoded = [
            [[orjson.dumps({"step": t, **fields}, option=opt) for fields in msgs.values()]
             for t, msgs in enumerate(stream)]
            for stream in streams
        ]

        # each step's chunk as the writers build it (the message records; MCAP record layout)
        compressor = zstandard.ZstdCompressor(level=3)  # mcap's zstandard.compress(data)
        step_chunks = [
            [b"".join(struct.pack("<BQHIQQ", 5, 22 + len(data), cid, t, t_ns, t_ns) + data
                      for cid, data in enumerate(datas, start=1))
             for t, datas in enumerate(encoded[m])
             for t_ns in (schema.step_to_ns(t, dt_s),)]
            for m in range(missions)
        ]

        def zstd_floor(m: int, path: Path) -> None:
            compress = compressor.compress
            for chunk in step_chunks[m]:
                compress(chunk)

        def encode_floor(m: int, path: Path) -> None:
            dumps = orjson.dumps
            for t, msgs in enumerate(streams[m]):
                for fields in msgs.values():
                    dumps({"step": t, **fields}, option=opt)

        def add_message_floor(cls: type, per_step: bool) -> Callable[[int, Path], None]:
            """Pre-encoded messages through ``cls.add_message``: mcap's defaults (1 MiB chunks,
            no flush) or, ``per_step``, the recorder's pattern (64 KiB chunks, data CRCs, a
            flush per step)."""
            options = (dict(chunk_size=DEFAULT_CHUNK_SIZE, enable_data_crcs=True)
                       if per_step else {})

            def run(m: int, path: Path) -> None:
                with open(path, "wb") as f:
                    w = cls(f, compression=CompressionType.ZSTD, **options)
                    w.start()
                    ids = [w.register_channel(t, "json", 0) for t in topics]
                    add = w.add_message
                    for t, datas in enumerate(encoded[m]):
                        t_ns = schema.step_to_ns(t, dt_s)
                        for cid, data in zip(ids, datas):
                            add(cid, t_ns, data, t_ns, t)
                        if per_step:
                            w.flush()
                    w.finish()
            return run

        def read(m: int, path: Path) -> None:
            with warnings.catch_warnings():
                warnings.simplefilter("error")
                log = open_log(rec_paths[m])
                for topic in log.topics:
                    log[topic]

        def bare_read(m: int, path: Path) -> None:
            with open(rec_paths[m], "rb") as f:
                for _, _, msg in NonSeekingReader(f).iter_messages(log_time_order=False):
                    json.loads(msg.data)

        def bare_read_seeking(m: int, path: Path) -> None:
            with open(rec_paths[m], "rb") as f:
                for _, _, msg in make_reader(f).iter_messages():
                    json.loads(msg.data)

        writes = {
            "record": recorder(MissionRecorder),
            "record_mcap_writer": recorder(McapMissionRecorder),
            "bare_write": bare_write,
            "add_message_floor": add_message_floor(McapWriter, False),
            "fast_add_message_floor": add_message_floor(FastWriter, False),
            "mcap_flush_per_step_floor": add_message_floor(McapWriter, True),
            "fast_flush_per_step_floor": add_message_floor(FastWriter, True),
            "encode_floor": encode_floor,
            "zstd_floor": zstd_floor,
        }
        reads = {"read": read, "bare_read": bare_read, "bare_read_seeking": bare_read_seeking}
        # the logs the reads open, the files compared, and a warm-up of imports and caches
        for m in range(missions):
            writes["record"](m, rec_paths[m])
            writes["record_mcap_writer"](m, tmpdir / f"recmcap{m}.mcap")
            writes["bare_write"](m, tmpdir / f"bare{m}.mcap")
        for name, fn in {**writes, **reads}.items():
            fn(0, tmpdir / f"warm-{name}.mcap")
        sizes = {
            "record_bytes_per_mission": int(np.mean([p.stat().st_size for p in rec_paths])),
            "bare_bytes_per_mission": int(
                np.mean([(tmpdir / f"bare{m}.mcap").stat().st_size for m in range(missions)])
            ),
        }
        identical = all(
            rec_paths[m].read_bytes() == (tmpdir / f"recmcap{m}.mcap").read_bytes()
            for m in range(missions)
        )
        times = _best_interleaved({**writes, **reads}, repeats, missions, tmpdir)  # s/mission

    kills = []
    if sigkill_trials > 0:
        for chunk_size, flush_every in ((DEFAULT_CHUNK_SIZE, 1), (64 * 1024, 10**9),
                                        (4 * 1024, 10**9)):
            kills.append(sigkill_loss(trials=sigkill_trials, chunk_size=chunk_size,
                                      flush_every=flush_every, rng=rng))

    per_mission = n_steps * n_topics
    rates = {k: per_mission / v for k, v in times.items()}
    us_per_step = {k: 1e6 * times[k] / n_steps for k in writes}
    bare_read_best = max(rates["bare_read"], rates["bare_read_seeking"])
    return {
        "messages": n_msgs,
        "missions": missions,
        "n_sites": n_sites,
        "n_steps": n_steps,
        "topics": n_topics,
        "msgs_per_s": rates,
        "us_per_step": us_per_step,
        "ms_per_mission": {k: v * n_steps / 1e3 for k, v in us_per_step.items()},
        "record_us_per_step": us_per_step["record"],
        "record_vs_bare_write": rates["record"] / rates["bare_write"],
        "record_speedup_over_mcap_writer": rates["record"] / rates["record_mcap_writer"],
        "record_over_encode_floor": times["record"] / times["encode_floor"],
        "record_files_identical_on_both_writers": identical,
        "read_vs_bare_read": rates["read"] / bare_read_best,
        "reference_msgs_per_s": {"bare_write": 75_000, "bare_read": 95_000},
        **sizes,
        "sigkill": kills,
    }


_KILL_CHILD = """
import sys, time
import numpy as np
from benchmarks.bench_log import mission_stream, _config
from recorders.recorder import MissionRecorder
path, chunk_size, flush_every = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
stream = mission_stream(np.random.default_rng(0), with_field=(10, 16))
with MissionRecorder(path, _config(8, len(stream), 0), field_topic=True,
                     chunk_size=chunk_size, flush_every=flush_every) as rec:
    for t, msgs in enumerate(stream):
        print("start", t, flush=True)
        rec.write_step(t, msgs)
        print("done", t, flush=True)
        time.sleep(0.001)
"""


def sigkill_loss(
    *, trials: int, chunk_size: int, flush_every: int, rng: np.random.Generator
) -> dict[str, Any]:
    """Messages lost when a recording process is killed with SIGKILL mid-mission.

    A child records a 176-step mission of 9 topics (1,584 messages) with ``chunk_size`` and
    ``flush_every``; it is killed as it enters a step drawn uniformly from 20..170, plus a
    random 0–0.3 ms. Lost = messages handed to the recorder (steps 0..t where it printed
    ``start t``) minus messages :func:`~pursuit_replay.replay.open_log` recovers.
    """
    import os
    import signal
    import subprocess

    from pursuit_replay.replay import open_log

    lost = []
    with tempfile.TemporaryDirectory(prefix="bench_kill_") as tmp:
        env = dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path))
        for trial in range(trials):
            path = Path(tmp) / f"kill{trial}.mcap"
            kill_at = int(rng.integers(20, 171))
            delay = float(rng.uniform(0, 3e-4))  # write_step takes ~150 µs
            child = subprocess.Popen(
                [sys.executable, "-c", _KILL_CHILD, str(path), str(chunk_size), str(flush_every)],
                stdout=subprocess.PIPE, text=True, env=env,
            )
            assert child.stdout is not None
            starts = []
            for line in child.stdout:
                kind, t = line.split()
                if kind == "start":
                    starts.append(int(t))
                    if int(t) >= kill_at:
                        break
            time.sleep(delay)
            child.send_signal(signal.SIGKILL)
            rest, _ = child.communicate(timeout=60)
            starts += [int(ln.split()[1]) for ln in rest.splitlines() if ln.startswith("start")]
            handed = 9 * (max(starts) + 1)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                try:
                    recovered = sum(open_log(path).message_counts.values())
                except Exception:  # cut before the mission metadata: nothing recovered
                    recovered = 0
            lost.append(max(handed - recovered, 0))
    total = 9 * 176
    return {
        "chunk_size": chunk_size,
        "flush_every": flush_every,
        "trials": trials,
        "max_lost_messages": int(max(lost)) if lost else 0,
        "mean_lost_messages": float(np.mean(lost)) if lost else 0.0,
        "max_lost_fraction_of_mission": (max(lost) / total) if lost else 0.0,
    }


_WRITE_ROWS = (
    ("record", "record (MissionRecorder, fast writer)"),
    ("record_mcap_writer", "record on mcap's Writer (before)"),
    ("bare_write", "bare mcap JSON write (baseline)"),
    ("add_message_floor", "mcap add_message floor"),
    ("fast_add_message_floor", "fast writer add_message floor"),
    ("mcap_flush_per_step_floor", "mcap, 64 KiB + flush per step"),
    ("fast_flush_per_step_floor", "fast writer, 64 KiB + flush/step"),
    ("encode_floor", "orjson encode floor (contract)"),
    ("zstd_floor", "zstd level 3, a chunk per step"),
)


def format_bench(result: dict[str, Any]) -> str:
    """The benchmark as a small side-by-side table."""
    r = result["msgs_per_s"]
    ref = result["reference_msgs_per_s"]
    lines = [
        f"log benchmark: {result['missions']} missions × {result['n_steps']} steps × "
        f"{result['topics']} topics = {result['messages']} messages, N = {result['n_sites']}",
        "(floors: pre-encoded messages, add_message only; mcap defaults are 1 MiB chunks, "
        "no flush)",
        "",
        f"{'':36s}{'msgs/s':>10s}{'µs/step':>10s}{'ms/mission':>12s}",
    ]
    for key, label in _WRITE_ROWS:
        lines.append(
            f"{label:36s}{r[key]:>10,.0f}{result['us_per_step'][key]:>10.1f}"
            f"{result['ms_per_mission'][key]:>12.2f}"
            + (f"   (reference: ~{ref['bare_write']:,})" if key == "bare_write" else "")
        )
    lines += [
        f"{'  record speed-up over mcap Writer':36s}"
        f"{result['record_speedup_over_mcap_writer']:>10.2f}×",
        f"{'  record / orjson encode floor':36s}{result['record_over_encode_floor']:>10.2f}×",
        f"{'  ratio record / bare write':36s}{result['record_vs_bare_write']:>10.2f}",
        f"{'  files identical on both writers':36s}"
        f"{str(result['record_files_identical_on_both_writers']):>10s}",
        "",
        f"{'read into xarray (open_log)':36s}{r['read']:>10,.0f}",
        f"{'bare mcap read + json (baseline)':36s}{r['bare_read']:>10,.0f}"
        f"   (reference: ~{ref['bare_read']:,})",
        f"{'bare mcap seeking read + json':36s}{r['bare_read_seeking']:>10,.0f}",
        f"{'  ratio read / best bare read':36s}{result['read_vs_bare_read']:>10.2f}"
        "   (target ≥ 0.80)",
        "",
        f"file size per mission: recorder {result['record_bytes_per_mission']:,} B, "
        f"bare {result['bare_bytes_per_mission']:,} B",
    ]
    if result["sigkill"]:
        lines += ["", "SIGKILL mid-mission (176 steps × 9 topics = 1,584 messages):"]
        for k in result["sigkill"]:
            how = (f"flush every {k['flush_every']} step(s)" if k["flush_every"] < 10**9
                   else "no flush")
            lines.append(
                f"  chunk {k['chunk_size'] // 1024:3d} KiB, {how:22s} lost ≤ "
                f"{k['max_lost_messages']:4d} messages "
                f"({100 * k['max_lost_fraction_of_mission']:.2f} %)"
                f", mean {k['mean_lost_messages']:.1f}, {k['trials']} kills"
            )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python benchmarks/bench_log.py", description=__doc__.split("\n\n")[0]
    )
    parser.add_argument("--json", action="store_true", help="print the figures as JSON")
    parser.add_argument("--missions", type=int, default=10, help="missions per measurement")
    parser.add_argument("--repeats", type=int, default=3, help="best of this many runs")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--sigkill-trials", type=int, default=0,
                        help="also kill this many recording processes per configuration")
    parser.add_argument("--field", action="store_true",
                        help="also record a 10 x 16 /field snapshot every step (9 topics)")
    args = parser.parse_args(argv)
    result = bench_log(missions=args.missions, repeats=args.repeats, seed=args.seed,
                       sigkill_trials=args.sigkill_trials, field=args.field)
    print(json.dumps(result, indent=2) if args.json else format_bench(result))
    return 0


def run(*, quick: bool = False) -> dict[str, Any]:
    """Recording and replay throughput beside bare-mcap writes and reads of the same stream."""
    d = bench_log(missions=4 if quick else 10, repeats=2 if quick else 3)
    r = d["msgs_per_s"]
    figures = [
        {"key": "record_msgs_per_s", "label": "recording (MissionRecorder)", "value": r["record"],
         "unit": "msgs/s", "baseline_label": "json.dumps + mcap add_message",
         "baseline": r["bare_write"], "ratio": r["record"] / r["bare_write"],
         "higher_is_better": True, "target": "",
         "note": f"{d['record_us_per_step']:.0f} µs per step of {d['topics']} topics; "
                 f"add_message alone {r['add_message_floor']:,.0f} msgs/s"},
        {"key": "replay_msgs_per_s", "label": "replay into xarray (open_log)", "value": r["read"],
         "unit": "msgs/s", "baseline_label": "mcap read + json.loads",
         "baseline": max(r["bare_read"], r["bare_read_seeking"]),
         "ratio": r["read"] / max(r["bare_read"], r["bare_read_seeking"]),
         "higher_is_better": True, "target": "≥ 0.8 × bare", "note": ""},
    ]
    return {"figures": figures, **d}


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
