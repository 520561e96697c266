"""Benchmark of the batched mission engine and recorder (:mod:`recorders.batch`, §6.2's study).

``run(quick=False)`` returns JSON-able figures, each beside a baseline measured in the same run:

* ``missions_per_s_unrecorded`` / ``missions_per_s_recorded``: 176-step, 8-vehicle chained-mass
  missions of the study's mix (the seven §6.1 controllers, each under its paper channel, at
  Rφ/mean(|G|)² = 0.82), batched as a sweep flies them (the batched arithmetic: the
  one-at-a-time numbers to round-off), beside ``baseline_*``: the same missions one at a time
  (:func:`recorders.mission.run_mission`, :class:`recorders.recorder.MissionRecorder`).
  ``*_own`` are the batched rates with every mission on its own covariance, ``*_exact`` with
  ``exact=True`` (the single engine's operations: its numbers and log bytes, bit for bit).
  Rates are per CPU second of this process
  (``time.process_time``: one core), so other processes on a shared machine distort them less
  than wall time would; per controller too. ``lossy_floor``: the flops of one batched lossy
  update (:meth:`recorders.batch._BatchFilter._own_step`) × T at the stacked-``matmul`` rate
  measured in the same run: the lossy missions' floor in this formulation;
* ``recording``: the recorded rate for each candidate — zstd level 1 with two steps a chunk
  (the campaigns' layout, :data:`recorders.campaign.STEPS_PER_CHUNK`), the same with one step a
  chunk, zstd level 3 (mcap's), lz4, no compression — and, on one mission's own messages, the
  writers side by side: mcap's ``Writer.add_message`` (mcap's own per-message cost, 64 KiB
  chunks, a flush per step, no compression), the project's writer on the same, foxglove-sdk's
  Rust writer (``foxglove.open_mcap``, pre-encoded JSON); and the libraries' own costs of the
  recording: ``orjson`` of the mission's numbers (one call per step, as the recorder stacks
  them), zstd level 3 / 1 and lz4 of its chunks, one ``os.write`` per chunk (the crash
  guarantee's cost). ``recorded_floor_ms`` = the unrecorded mission + orjson + zstd-1 + the
  writes: what a recording with no framing and no Python at all would cost.
  ``analysis``: one log's :func:`pursuit_replay.analysis.mission_rms` beside its floor
  (reading the file, zstd and the CRC of each chunk, one ``orjson.loads`` per decoded topic);
* ``study_s``: the whole §6.2 study (the three recipes, 10,000 missions) recorded through
  :meth:`recorders.campaign.Campaign.run_tasks` (the sweep's chunk function) on two workers and
  analyzed (wall clock, cached ensembles), in its parts (``setup_s``: the parent's scenario
  sets; ``record_s``; ``analysis_s``: :func:`pursuit_replay.analysis.analyze_logs` on two
  processes), with the peak RSS of the parent, of a worker, and their sum for the whole study
  (parent + two workers, the bound on its resident memory); skipped with
  ``quick``. The baseline is the one-at-a-time engine's projected wall time for the same
  missions (its measured CPU time per mission here × missions / 2 workers); ``floor_s``: the
  measured setup + every mission simulated at the Lower Bound's batched cost (lossless) or its
  flop floor (lossy), recorded and analyzed at the libraries' own costs, over 2 workers;
* ``scaling``: the sweep engine from one worker to two on this machine (the same 800 recorded
  missions): the wall-clock speedup, and the CPU time the missions take on two workers over
  one (``contention``); ``study.floor_at_measured_contention_s`` is the study's floor over
  ``2 / contention`` workers instead of 2 (skipped with ``quick``);
* ``peak_rss_MiB``: this process's peak resident memory (the batches of 64 above), beside
  ``batch_MiB_budget``, the memory :func:`recorders.batch.mission_bytes` allots such a batch.

Run ``python benchmarks/bench_batch.py [--quick] [--json]``.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import resource
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import orjson

__all__ = ["run", "main"]

sys.path.insert(0, str(Path(__file__).resolve().parent))

_MIX = ("non-reacting", "loners", "naive", "all-or-none", "mixed-loss", "lower-bound", "exact")
_R_PHI_SCALED = 0.82


def _setup() -> tuple[Any, dict[str, Any], dict[str, Any]]:
    from bench_mission import bench_scenario  # benchmarks/ is on the path (script or runner)
    from recorders.channels import PAPER_ALPHA, PAPER_BETA
    from recorders.controllers import PAPER_PAIRING, design_controller

    from recorders.mission import Scenario
    from recorders.scenarios import ChainedMassField

    sc = bench_scenario()
    # the study's measurement function (a ScenarioSet's): the same ramp Φ + G_j (q̃_j − p̃_j)
    sc = Scenario(**{**sc.__dict__, "measure": ChainedMassField(
        sc.level, sc.G, sc.p_bar, sc.g_n, sc.truth_p_tilde)})
    r_phi = _R_PHI_SCALED * sc.mean_abs_G**2
    designs, kws = {}, {}
    for name in _MIX:
        designs[name] = design_controller(
            name, model=sc.model, local_model=sc.local_model, exact=sc.exact, G=sc.G,
            r_phi=r_phi, alpha=PAPER_ALPHA, beta=PAPER_BETA,
        )
        kws[name] = dict(channel=PAPER_PAIRING[name][1], alpha=PAPER_ALPHA, beta=PAPER_BETA,
                         r_phi=r_phi)
    return sc, designs, kws


def _specs(sc: Any, kw: dict[str, Any], seeds: Any) -> list[Any]:
    from recorders.mission import MissionSpec

    return [MissionSpec.for_scenario(sc, seed=s, **kw) for s in seeds]


def _cpu(fn: Any) -> float:
    c0 = time.process_time()
    fn()
    return time.process_time() - c0


def _engine_figures(sc: Any, designs: dict[str, Any], kws: dict[str, Any], tmp: Path,
                    n_single: int, n_batch: int) -> dict[str, Any]:
    from recorders.batch import BatchMission, record_batch, run_batch
    from recorders.campaign import STEPS_PER_CHUNK
    from recorders.mission import mission_attachments, mission_config, run_mission
    from recorders.recorder import MissionRecorder, npz_bytes
    from recorders.threads import single_threaded_blas

    single = single_threaded_blas(run_mission)
    per: dict[str, dict[str, float]] = {}
    modes = {"batch": {}, "own": {"share_covariance": False}, "exact": {"exact": True}}
    tot = {"single": 0.0, "single_rec": 0.0}
    for k in modes:
        tot[k] = tot[k + "_rec"] = 0.0
    for name in _MIX:
        d, kw = designs[name], kws[name]
        seeds = list(range(n_single))
        sspecs = _specs(sc, kw, seeds)
        att = {"model.npz": npz_bytes("model.npz",
                                      mission_attachments(sc, d, sspecs[0])["model.npz"])}
        s_cpu = _cpu(lambda: [single(sc, d, sp) for sp in sspecs]) / n_single

        def single_rec() -> None:
            for s, sp in zip(seeds, sspecs):
                cfg = mission_config(sc, d, sp)
                with MissionRecorder(tmp / f"s-{name}-{s}.mcap", cfg, attachments=att,
                                     flush_every=STEPS_PER_CHUNK) as rec:
                    single(sc, d, sp, rec)

        sr_cpu = _cpu(single_rec) / n_single
        bseeds = list(range(n_batch))
        bspecs = _specs(sc, kw, bseeds)
        row = {"channel": kw["channel"]}
        for mode, kw_mode in modes.items():
            b_cpu = _cpu(lambda: run_batch([sc] * n_batch, d, bspecs, **kw_mode)) / n_batch
            ms = [BatchMission(sc, sp, tmp / f"b-{name}-{mode}-{s}.mcap")
                  for s, sp in zip(bseeds, bspecs)]
            br_cpu = _cpu(lambda: record_batch(ms, d, attachments=att,
                                               flush_every=STEPS_PER_CHUNK, **kw_mode)) / n_batch
            row[f"{mode}_ms_unrecorded"] = round(b_cpu * 1e3, 3)
            row[f"{mode}_ms_recorded"] = round(br_cpu * 1e3, 3)
            tot[mode] += b_cpu
            tot[mode + "_rec"] += br_cpu
        row["baseline_ms_unrecorded"] = round(s_cpu * 1e3, 3)
        row["baseline_ms_recorded"] = round(sr_cpu * 1e3, 3)
        per[name] = row
        tot["single"] += s_cpu
        tot["single_rec"] += sr_cpu
    k = len(_MIX)
    lossy = [c for c in _MIX if kws[c]["channel"] != "PC" and kws[c]["channel"] != "NC"]
    lossy_ms = float(np.mean([per[c]["batch_ms_unrecorded"] for c in lossy]))
    return {
        "lossy_floor": {"controllers": lossy, **_lossy_floor(sc, designs[lossy[0]], lossy_ms)},
        "missions_per_s_unrecorded": round(k / tot["batch"], 1),
        "missions_per_s_unrecorded_own": round(k / tot["own"], 1),
        "missions_per_s_unrecorded_exact": round(k / tot["exact"], 1),
        "baseline_missions_per_s_unrecorded": round(k / tot["single"], 1),
        "missions_per_s_recorded": round(k / tot["batch_rec"], 1),
        "missions_per_s_recorded_own": round(k / tot["own_rec"], 1),
        "missions_per_s_recorded_exact": round(k / tot["exact_rec"], 1),
        "baseline_missions_per_s_recorded": round(k / tot["single_rec"], 1),
        "speedup_unrecorded": round(tot["single"] / tot["batch"], 2),
        "speedup_recorded": round(tot["single_rec"] / tot["batch_rec"], 2),
        "per_controller": per,
        "goal": "≥ 300 recorded, ≥ 1000 unrecorded missions per CPU second",
    }


def _lossy_floor(sc: Any, design: Any, per_mission_ms: float) -> dict[str, Any]:
    """The flops of the batched lossy update per mission and step
    (:meth:`recorders.batch._BatchFilter._own_step`: the stacked products, the Cholesky check,
    the inverse), × T at the stacked-``matmul`` rate measured now: the floor of this
    formulation, beside the measured batched lossy mission."""
    s = design.system
    n, m, p = s.n_states, int(s.H.shape[0]), int(s.Cy.shape[0])
    # [P Hᵀ, P C_yᵀ], H P Hᵀ, H P A_Cᵀ, Cholesky, Σ⁻¹, Σ⁻¹ (M; Y)ᵀ, A_C x̂ + gain ε,
    # K H and (K R − 2S) Kᵀ, F P Fᵀ, K R
    flops = (2 * n * n * (m + p) + 2 * m * m * n + 2 * m * n * (n + p) + m**3 / 3 + 2 * m**3
             + 2 * m * m * (n + p) + 2 * m * (n + p) + 2 * 2 * n * m * n + 2 * 2 * n**3
             + 2 * n * m * m)
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(64, n, n)), rng.normal(size=(64, n, n))
    best = min(_cpu(lambda: [np.matmul(a, b) for _ in range(50)]) for _ in range(3))
    rate = 50 * 64 * 2 * n**3 / best
    floor_ms = flops * sc.n_steps / rate * 1e3
    return {"flops_per_mission_step": int(flops), "matmul_gflops": round(rate / 1e9, 2),
            "floor_ms_per_mission": round(floor_ms, 3),
            "measured_ms_per_mission": round(per_mission_ms, 3),
            "measured_over_floor": round(per_mission_ms / floor_ms, 2)}


def _one_mission_steps(path: Path) -> list[list[tuple[int, int, bytes]]]:
    """Each step's (channel, log_time, data) of a log, from mcap's own reader."""
    from mcap.reader import make_reader

    steps: dict[int, list[tuple[int, int, bytes]]] = {}
    with open(path, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages():
            steps.setdefault(message.sequence, []).append((channel.id, message.log_time,
                                                           message.data))
    return [steps[k] for k in sorted(steps)]


def _recording_figures(sc: Any, designs: dict[str, Any], kws: dict[str, Any], tmp: Path,
                       n_batch: int, repeat: int) -> dict[str, Any]:
    import lz4.frame
    import zstandard
    from mcap.writer import CompressionType, Writer as McapWriter

    from pursuit_replay import schema
    from recorders.batch import BatchMission, record_batch, run_batch
    from recorders.batch_recorder import _StepWriter
    from recorders.mission import mission_attachments
    from recorders.recorder import npz_bytes

    name = "lower-bound"
    d, kw = designs[name], kws[name]
    seeds = list(range(n_batch))
    specs = _specs(sc, kw, seeds)
    att = {"model.npz": npz_bytes("model.npz", mission_attachments(sc, d, specs[0])["model.npz"])}
    out: dict[str, Any] = {"controller": name, "missions": n_batch}
    unrec = min(_cpu(lambda: run_batch([sc] * n_batch, d, specs))
                for _ in range(repeat)) / n_batch
    out["unrecorded_ms"] = round(unrec * 1e3, 3)
    import recorders.recorder as recorder_module

    # the campaign's layout (two steps a chunk) first; one step a chunk and the other
    # compressions beside it
    candidates = {"zstd1": ("zstd", 2, 1), "zstd1_one_step_a_chunk": ("zstd", 1, 1),
                  "zstd3": ("zstd", 2, 3), "lz4": ("lz4", 2, 1), "none": ("none", 2, 1)}
    default_level = recorder_module.ZSTD_LEVEL
    for label, (comp, every, level) in candidates.items():
        best = np.inf
        recorder_module.ZSTD_LEVEL = level
        try:
            for r in range(repeat):
                ms = [BatchMission(sc, sp, tmp / f"{label}-{r}-{s}.mcap")
                      for s, sp in zip(seeds, specs)]
                best = min(best, _cpu(lambda: record_batch(
                    ms, d, attachments=att, compression=comp, flush_every=every)))
        finally:
            recorder_module.ZSTD_LEVEL = default_level
        ms = best / n_batch * 1e3
        out[label] = {"recorded_ms": round(ms, 3), "recording_ms": round(ms - unrec * 1e3, 3),
                      "missions_per_s_recorded": round(1e3 / ms, 1),
                      "steps_a_chunk": every,
                      "log_kB": round((tmp / f"{label}-0-0.mcap").stat().st_size / 1e3, 1)}
    # floors on one mission's own messages
    steps = _one_mission_steps(tmp / "zstd1-0-0.mcap")
    n_msgs = sum(len(s) for s in steps)
    topics = {i + 1: t for i, t in enumerate(schema.REQUIRED_TOPICS)}

    def _start(w: Any) -> None:
        w.start()
        for topic in topics.values():
            sid = w.register_schema(schema.schema_name(topic), "jsonschema",
                                    schema.schema_bytes(topic))
            w.register_channel(topic, "json", sid)

    def mcap_writer() -> None:
        w = McapWriter(io.BytesIO(), chunk_size=64 * 1024, compression=CompressionType.NONE)
        _start(w)
        for s, msgs in enumerate(steps):
            for cid, t_ns, data in msgs:
                w.add_message(cid, t_ns, data, t_ns, s)
            w.flush()
        w.finish()

    def own_writer() -> None:
        w = _StepWriter(io.BytesIO(), chunk_size=64 * 1024, compression=CompressionType.NONE)
        _start(w)
        for s, msgs in enumerate(steps):
            w.write_step(msgs[0][1], s, [(c, data) for c, _, data in msgs])
        w.finish()

    def foxglove_writer() -> None:
        import foxglove
        from foxglove.mcap import MCAPWriteOptions

        ctx = foxglove.Context()
        path = tmp / "foxglove.mcap"
        writer = foxglove.open_mcap(path, allow_overwrite=True, context=ctx,
                                    writer_options=MCAPWriteOptions(compression=None))
        chans = {cid: foxglove.Channel(
            topic, schema=foxglove.Schema(name=schema.schema_name(topic), encoding="jsonschema",
                                          data=schema.schema_bytes(topic)),
            message_encoding="json", context=ctx) for cid, topic in topics.items()}
        for msgs in steps:
            for cid, t_ns, data in msgs:
                chans[cid].log(data, log_time=t_ns)
            writer.flush()
        writer.close()

    chunks = [b"".join(data for _, _, data in msgs) for msgs in steps]
    pairs = [b"".join(chunks[i : i + 2]) for i in range(0, len(chunks), 2)]
    zc3 = zstandard.ZstdCompressor(level=3).compress
    zc1 = zstandard.ZstdCompressor(level=1).compress
    fd = os.open(tmp / "writes.bin", os.O_WRONLY | os.O_CREAT | os.O_TRUNC)
    framed = [zc1(c) for c in pairs]
    floats, bools = _mission_arrays(steps)
    opt = orjson.OPT_SERIALIZE_NUMPY
    floors = {
        "mcap_add_message": mcap_writer,
        "own_writer": own_writer,
        "foxglove_rust_writer": foxglove_writer,
        "orjson_numbers": lambda: [(orjson.dumps(f, option=opt), orjson.dumps(b, option=opt))
                                   for f, b in zip(floats, bools)],
        "zstd3_per_chunk": lambda: [zc3(c) for c in pairs],
        "zstd1_per_chunk": lambda: [zc1(c) for c in pairs],
        "zstd1_per_step": lambda: [zc1(c) for c in chunks],
        "lz4_per_chunk": lambda: [lz4.frame.compress(c) for c in pairs],
        "os_write_per_chunk": lambda: [os.write(fd, c) for c in framed],
    }
    res = {}
    for label, fn in floors.items():
        try:
            best = min(_cpu(fn) for _ in range(repeat))
        except Exception as exc:  # noqa: BLE001 - a candidate missing here is reported
            res[label] = f"skipped: {type(exc).__name__}: {exc}"
            continue
        res[label] = {"ms_per_mission": round(best * 1e3, 3),
                      "us_per_message": round(best / n_msgs * 1e6, 3)}
    os.close(fd)
    out["floors_one_mission"] = res
    out["messages_per_mission"] = n_msgs
    fl = {k: v["ms_per_mission"] for k, v in res.items() if isinstance(v, dict)}
    if {"orjson_numbers", "zstd1_per_chunk", "os_write_per_chunk"} <= set(fl):
        lib = fl["orjson_numbers"] + fl["zstd1_per_chunk"] + fl["os_write_per_chunk"]
        floor = unrec * 1e3 + lib
        out["recorded_floor_ms"] = {
            "value": round(floor, 3),
            "recording_part": round(lib, 3),
            "parts": "this controller's unrecorded mission (batched) + the libraries' own cost "
                     "of its recording: orjson of its numbers (one call per step), zstd-1 of "
                     "its chunks (two steps each), one os.write per chunk (the crash "
                     "guarantee); no framing, no Python",
            "missions_per_s": round(1e3 / floor, 1),
            "goal_ms": round(1e3 / 300, 3),
            "gap_ms": round(floor - 1e3 / 300, 3)}
    out["analysis"] = _analysis_floor(tmp / "zstd1-0-0.mcap", repeat)
    return out


def _mission_arrays(steps: list[list[tuple[int, int, bytes]]]) -> tuple[list, list]:
    """A mission's numbers per step as the recorder stacks them: its float fields ``(F, N)``
    and its boolean fields ``(2, N)`` (decoded from its log)."""
    floats, bools = [], []
    for msgs in steps:
        f, b = [], []
        for _, _, data in msgs:
            for key, v in orjson.loads(data).items():
                if key == "step" or not isinstance(v, list):
                    continue
                (b if v and isinstance(v[0], bool) else f).append(v)
        floats.append(np.array(f, dtype=float))
        bools.append(np.array(b, dtype=bool))
    return floats, bools


def _analysis_floor(path: Path, repeat: int) -> dict[str, Any]:
    """One log's analysis (:func:`pursuit_replay.analysis.mission_rms`) beside the libraries'
    own cost of it: reading the file, zstd-decompressing its chunks, the CRC of each, and one
    ``orjson.loads`` of the two topics it decodes (their messages found by mcap's reader)."""
    import zlib

    import zstandard
    from mcap.reader import make_reader

    from pursuit_replay.analysis import mission_rms

    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        want = {"/frontal_points/estimate", "/frontal_points/truth"}
        payloads: dict[str, list[bytes]] = {t: [] for t in want}
        for _, channel, message in reader.iter_messages(topics=sorted(want)):
            payloads[channel.topic].append(message.data)
    data = path.read_bytes()
    frames = []
    for ci in summary.chunk_indexes:
        start = ci.chunk_start_offset + 9 + 8 + 8 + 8 + 4 + 4 + len(ci.compression) + 8
        frames.append(data[start : start + ci.compressed_size])
    z = zstandard.ZstdDecompressor()
    joined = {t: b"[" + b",".join(p) + b"]" for t, p in payloads.items()}

    def floor() -> None:
        path.read_bytes()
        for fr in frames:
            zlib.crc32(z.decompress(fr))
        for j in joined.values():
            orjson.loads(j)

    lib = min(_cpu(floor) for _ in range(3 * repeat))
    got = min(_cpu(lambda: mission_rms(path)) for _ in range(3 * repeat))
    return {"ms_per_log": round(got * 1e3, 3), "floor_ms_per_log": round(lib * 1e3, 3),
            "over_floor": round(got / lib, 2), "chunks": len(frames),
            "floor_parts": "read the file + zstd-decompress and CRC each chunk + one "
                           "orjson.loads of each decoded topic's messages"}


def _chunk_with_rss(state: Any, tasks: Any, out_dir: Path) -> list[Any]:
    """The sweep's chunk function (:meth:`recorders.campaign.Campaign.run_tasks`), and the
    worker's peak RSS in each outcome's ``worker`` text (``pid:N maxrss_kib:M``)."""
    import dataclasses

    from recorders.sweep import _sweep_chunk

    outcomes = _sweep_chunk(state, tasks, out_dir)
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return [dataclasses.replace(o, worker=f"{o.worker} maxrss_kib:{rss}") for o in outcomes]


def _scaling(tmp: Path) -> dict[str, Any]:
    """How the sweep engine scales from one worker to two on this machine: the same 800
    chained-mass missions (Lower Bound and Naïve at four noise levels) recorded by
    :func:`recorders.sweep.run_chunks` on one worker, then on two (the pool's server warm, the
    parent's scenario set built first). ``speedup`` = wall(1) / wall(2), which also carries
    each pool's fixed cost (start, worker setup: about a second, a large share of these short
    runs); ``contention`` = the two workers' missions' CPU time over the one worker's (1: the
    cores share nothing; more when they share a cache, memory bandwidth or a physical core);
    ``effective_workers`` = 2 / contention, what two workers are worth to the missions."""
    from recorders import recipes, sweep

    recipe = recipes.apply_overrides(recipes.load_recipe("chained-mass"),
                                     controllers=["lower-bound", "naive"],
                                     r_phi=[0.01, 0.1, 1.0, 10.0])
    tasks = recipes.expand(recipe)
    key = sweep._recipe_key(recipe)
    needed = tuple(sorted({int(t.instance) for t in tasks}))
    sweep._worker_state(sweep.WorkerSetup(sweep._sweep_setup, (recipe, needed, False), key))
    setup = sweep.WorkerSetup(sweep._sweep_setup, (recipe,), key)
    # the pool's server started and its imports done before either run is timed
    sweep.run_chunks(sweep.plan_chunks(tasks[:1], key=sweep._task_key, name=sweep._task_name),
                     setup=setup, chunk_function=sweep._sweep_chunk, out_dir=tmp / "scaling-warm",
                     workers=1, progress=False)
    wall, cpu = {}, {}
    for workers in (1, 2):
        out = tmp / f"scaling-{workers}"
        out.mkdir(parents=True, exist_ok=True)
        chunks = sweep.plan_chunks(tasks, key=sweep._task_key, name=sweep._task_name,
                                   workers=workers)
        t0 = time.perf_counter()
        outcomes = sweep.run_chunks(chunks, setup=setup, chunk_function=sweep._sweep_chunk,
                                    out_dir=out, workers=workers, progress=False)
        wall[workers] = time.perf_counter() - t0
        cpu[workers] = sum(o.cpu_s for o in outcomes)
        if any(o.status != "complete" for o in outcomes):
            raise RuntimeError("a scaling mission failed")
    contention = cpu[2] / cpu[1]
    return {"missions": len(tasks), "wall_1_worker_s": round(wall[1], 2),
            "wall_2_workers_s": round(wall[2], 2), "speedup": round(wall[1] / wall[2], 2),
            "mission_cpu_1_worker_s": round(cpu[1], 2),
            "mission_cpu_2_workers_s": round(cpu[2], 2),
            "contention": round(contention, 3),
            "effective_workers": round(2.0 / contention, 2), "ideal": 2.0}


def _study(tmp: Path, workers: int = 2, *, names: tuple[str, ...] = (
        "chained-mass", "double-gyre", "kuroshio-front"), instances: int | None = None,
) -> dict[str, Any]:
    """The §6.2 study through batched chunks on ``workers`` pool processes, then analyzed."""
    from recorders import recipes, sweep

    t0 = time.perf_counter()
    c0 = time.process_time()
    setup_s = 0.0
    n_tasks = 0
    n_lossy = 0
    failures = 0
    cpu_s = 0.0
    rss_kib = 0
    out = tmp / "study"
    out.mkdir(parents=True, exist_ok=True)
    for name in names:
        recipe = recipes.apply_overrides(recipes.load_recipe(name), instances=instances)
        tasks = recipes.expand(recipe)
        n_tasks += len(tasks)
        n_lossy += sum(t.channel not in ("NC", "PC") for t in tasks)
        key = sweep._recipe_key(recipe)
        needed = tuple(sorted({int(t.instance) for t in tasks}))
        ts = time.perf_counter()
        sweep._worker_state(sweep.WorkerSetup(sweep._sweep_setup, (recipe, needed, False), key))
        setup_s += time.perf_counter() - ts
        chunks = sweep.plan_chunks(tasks, key=sweep._task_key, name=sweep._task_name,
                                   workers=workers)
        outcomes = sweep.run_chunks(
            chunks, setup=sweep.WorkerSetup(sweep._sweep_setup, (recipe,), key),
            chunk_function=_chunk_with_rss, out_dir=out, workers=workers, progress=False,
        )
        failures += sum(o.status != "complete" for o in outcomes)
        cpu_s += sum(o.cpu_s for o in outcomes)
        for o in outcomes:
            if "maxrss_kib:" in o.worker:
                rss_kib = max(rss_kib, int(o.worker.rsplit("maxrss_kib:", 1)[1]))
    t_rec = time.perf_counter() - t0
    sweep.analyze_folder(out, workers=workers)
    study_s = time.perf_counter() - t0
    child_kib = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    parent_kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return {"study_s": round(study_s, 1), "setup_s": round(setup_s, 1),
            "record_s": round(t_rec - setup_s, 1), "analysis_s": round(study_s - t_rec, 1),
            "missions": n_tasks, "lossy_missions": n_lossy,
            "failed": failures, "workers": workers,
            "mission_cpu_s": round(cpu_s, 1),
            "mission_cpu_s_per_worker": round(cpu_s / workers, 1),
            "parent_cpu_s": round(time.process_time() - c0, 1),
            "peak_rss_worker_MiB": round(rss_kib / 1024, 1),
            "peak_rss_parent_MiB": round(parent_kib / 1024, 1),
            "peak_rss_largest_child_MiB": round(child_kib / 1024, 1),
            "peak_rss_study_MiB": round((parent_kib + workers * max(rss_kib, child_kib))
                                        / 1024, 1),
            "goal": "≤ 60 s with cached ensembles"}


def run(*, quick: bool = False) -> dict[str, Any]:
    """The batch figures (see the module docstring); ``quick`` skips the study."""
    sc, designs, kws = _setup()
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        fig: dict[str, Any] = {}
        (tmp / "engine").mkdir()
        fig["engine"] = _engine_figures(sc, designs, kws, tmp / "engine",
                                        n_single=2 if quick else 4,
                                        n_batch=32 if quick else 64)
        (tmp / "rec").mkdir()
        fig["recording"] = _recording_figures(sc, designs, kws, tmp / "rec",
                                              n_batch=32 if quick else 64,
                                              repeat=1 if quick else 3)
        from recorders.batch import mission_bytes

        e = fig["engine"]
        fig["peak_rss_MiB"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)
        fig["batch_MiB_budget"] = round(64 * mission_bytes(
            sc.n_steps, sc.n_sites, designs["exact"].system.n_states, own_covariance=True)
            / 2**20, 1)
        fig["load_average"] = [round(x, 2) for x in os.getloadavg()]
        for k in ("missions_per_s_recorded", "baseline_missions_per_s_recorded",
                  "missions_per_s_unrecorded", "baseline_missions_per_s_unrecorded"):
            fig[k] = e[k]
        if quick:
            fig["study_s"] = None
            fig["study"] = "skipped (quick)"
        else:
            st = _study(tmp)
            fig["study"] = st
            fig["study_s"] = st["study_s"]
            fig["study"]["gap_to_goal_s"] = round(st["study_s"] - 60.0, 1)
            # the one-at-a-time engine on the same missions, from its CPU cost per recorded
            # mission measured above (the study's mix), over two workers
            per_s = 1.0 / e["baseline_missions_per_s_recorded"]
            fig["study"]["baseline_mission_cpu_s_per_worker"] = round(
                st["missions"] * per_s / 2, 1)
            # a floor: the study's missions simulated at the cheapest chained-mass cost (the
            # lossless Lower Bound, measured batched) or, the lossy ones, at their flop floor;
            # recorded and analyzed at the libraries' own costs; on two workers; plus the
            # measured setup
            r = fig["recording"]
            lib_ms = r["recorded_floor_ms"]["recording_part"] + r["analysis"]["floor_ms_per_log"]
            sim_ms = ((st["missions"] - st["lossy_missions"]) * r["unrecorded_ms"]
                      + st["lossy_missions"] * e["lossy_floor"]["floor_ms_per_mission"])
            fig["study"]["floor_s"] = round(
                st["setup_s"] + (st["missions"] * lib_ms + sim_ms) / 1e3 / 2, 1)
            fig["study"]["floor_parts"] = (
                "setup measured + Σ over missions of (simulation: the Lower Bound's batched cost "
                "for lossless missions, the flop floor for lossy ones; + orjson + zstd-1 + one "
                "write a chunk + one log's analysis floor) / 2 workers")
            # the same floor at the two-worker speedup this machine gives the sweep engine
            sc = fig["scaling"] = _scaling(tmp)
            fig["study"]["floor_at_measured_contention_s"] = round(
                st["setup_s"] + (st["missions"] * lib_ms + sim_ms) / 1e3
                / sc["effective_workers"], 1)
    fig["figures"] = _figures(fig)
    return fig


def _fig(key: str, label: str, value: Any, unit: str, baseline_label: str, baseline: Any, *,
         higher_is_better: bool = True, target: str = "", note: str = "") -> dict[str, Any]:
    ratio = None if value is None or not baseline else float(value) / float(baseline)
    return {"key": key, "label": label, "value": value, "unit": unit,
            "baseline_label": baseline_label, "baseline": baseline, "ratio": ratio,
            "higher_is_better": higher_is_better, "target": target, "note": note}


def _figures(fig: dict[str, Any]) -> list[dict[str, Any]]:
    """The headline figures, each beside its same-run baseline (the runner's table)."""
    e, r = fig["engine"], fig["recording"]
    lf = e["lossy_floor"]
    out = [
        _fig("missions_per_s_unrecorded", "unrecorded chained-mass missions per CPU s, batched",
             e["missions_per_s_unrecorded"], "1/s", "one at a time, now",
             e["baseline_missions_per_s_unrecorded"], target="≥ 1000",
             note=(f"lossy missions {lf['measured_ms_per_mission']} ms against their floor "
                   f"{lf['floor_ms_per_mission']} ms ({lf['flops_per_mission_step']} flops per "
                   f"step at {lf['matmul_gflops']} GFLOP/s measured now)")),
        _fig("missions_per_s_recorded", "recorded chained-mass missions per CPU s, batched",
             e["missions_per_s_recorded"], "1/s", "one at a time, now",
             e["baseline_missions_per_s_recorded"], target="≥ 300"),
    ]
    floor = r.get("recorded_floor_ms")
    if floor:
        out.append(_fig(
            "recorded_ms_lower_bound", f"recorded {r['controller']} mission, batched (zstd-1)",
            r["zstd1"]["recorded_ms"], "ms",
            "its floor: simulation + orjson + zstd-1 + one write a chunk",
            floor["value"], higher_is_better=False, target=f"≤ {floor['goal_ms']} ms",
            note=f"gap of the floor to the goal: {floor['gap_ms']} ms"))
    an = r.get("analysis")
    if an:
        out.append(_fig(
            "analysis_ms_per_log", "analysis of one recorded chained-mass log (mission_rms)",
            an["ms_per_log"], "ms", "its floor: read + zstd + CRC + orjson.loads",
            an["floor_ms_per_log"], higher_is_better=False))
    if fig.get("study_s") is not None:
        st = fig["study"]
        out.append(_fig(
            "study_s", "whole §6.2 study on 2 workers (cached ensembles)", st["study_s"], "s",
            "one at a time, projected", st.get("baseline_mission_cpu_s_per_worker"),
            higher_is_better=False, target="≤ 60 s",
            note=(f"setup {st['setup_s']} s, recording {st['record_s']} s, analysis "
                  f"{st['analysis_s']} s; floor {st.get('floor_s')} s on 2 ideal workers, "
                  f"{st.get('floor_at_measured_contention_s')} s at the two workers' measured "
                  f"worth ({fig.get('scaling', {}).get('effective_workers')} workers); peak "
                  f"RSS of the study "
                  f"≤ {st['peak_rss_study_MiB']} MiB")))
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python benchmarks/bench_batch.py",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="skip the whole study")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args(argv)
    fig = run(quick=args.quick)
    print(json.dumps(fig, indent=None if args.json else 2, ensure_ascii=False))
    return 0


if __name__ == "__main__":
    sys.exit(main())
