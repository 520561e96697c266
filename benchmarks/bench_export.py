"""Benchmark of the exporters: a 176-step mission with a 64 × 128 field per step, exported to
Rerun (``.rrd``) and to Foxglove (``.foxglove.mcap``), each beside the time to read the same log
alone (:func:`pursuit_replay.scene.read_scene`, the part both exporters share), same run.

:func:`bench_export` times :func:`pursuit_replay.rerun_export.export_rrd` and
:func:`pursuit_replay.foxglove_export.export_foxglove` on a given log, or on
a mission-shaped log it writes itself with :func:`write_benchmark_log` — a minimal independent
producer of the log contract (plain ``mcap`` Writer, orjson, zstd; this package never imports
``recorders``): N = 8 sites on a meandering front, T = 176 steps, every required topic and a
64 × 128 float64 ``/field`` snapshot per step, i.e. the size of a double-gyre mission recorded
with ``record_field``.

The first export in a process also pays the imports of ``rerun`` and ``contourpy``; it is
reported apart (``first_s``) from the steady figures (best of ``repeat``).
Run ``python benchmarks/bench_export.py [--json] [--quick] [--log LOG] [--repeat R]``;
:func:`run` returns the figures as a JSON-able dict, each with its baseline.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pursuit_replay import schema

__all__ = ["ExportBench", "write_benchmark_log", "bench_export", "run", "main"]


@dataclass(frozen=True)
class ExportBench:
    """Seconds per export (``export_s``: Rerun, best of ``repeat``; ``mean_s``; ``first_s``: the
    first export in this process, imports included; ``foxglove_s``: Foxglove, best of
    ``repeat``), ``read_s`` reading the log alone (best of ``repeat``, same run), and the sizes."""

    export_s: float
    mean_s: float
    first_s: float
    foxglove_s: float
    read_s: float
    repeat: int
    steps: int
    n_sites: int
    field_shape: tuple[int, int]
    log_bytes: int
    rrd_bytes: int
    foxglove_bytes: int

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def write_benchmark_log(path: str | os.PathLike, *, steps: int = 176, n_sites: int = 8,
                        nx: int = 128, ny: int = 64, seed: int = 0) -> Path:
    """Write a mission-shaped log with a field per step (see the module docstring).

    The front is ``y = 1 + η(x, t)``, ``η = 0.15 sin(2π x − 0.1 t) + AR(1) noise`` in a
    [0, 2] × [0, 1] basin, φ = tanh((y − 1 − η)/0.2); sites on x_j ∈ [0.2, 1.8], ḡn = (0, 1).
    """
    import orjson
    from mcap.writer import CompressionType, Writer

    rng = np.random.default_rng(seed)
    path = Path(path)
    xs, ys = np.linspace(0.0, 2.0, nx), np.linspace(0.0, 2.0 * ny / nx, ny)
    sx = np.linspace(0.2, 1.8, n_sites)
    alpha = [0.7, 0.8, 0.6, 0.9, 0.7, 0.8, 0.6, 0.9] * (n_sites // 8 + 1)
    beta = [0.6, 0.9, 0.7, 0.6, 0.8, 0.9, 0.7, 0.8] * (n_sites // 8 + 1)
    config = {
        "schema_version": schema.SCHEMA_VERSION, "package_version": "bench", "dataset": "double-gyre",
        "instance": 0, "controller": "all-or-none", "channel": "IL", "n_sites": n_sites,
        "n_steps": steps, "dt_s": 1.0, "alpha": alpha[:n_sites], "beta": beta[:n_sites],
        "r_phi": 0.01, "r_phi_scaled": 0.82, "r_q": 0.01, "q_q": 0.01, "mean_abs_G": 5.0,
        "identification_rms": 0.1, "seeds": {"bench": seed}, "length_units": "L",
        "scalar_name": "phi", "scalar_units": "1",
    }
    y0 = ys.mean()
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=64 * 1024, compression=CompressionType.ZSTD)
        w.start(profile="", library="pursuit_replay.bench_export")
        w.add_metadata(schema.MISSION_METADATA, {k: json.dumps(v) for k, v in config.items()})
        ids = {}
        for topic in schema.TOPICS:
            sid = w.register_schema(schema.schema_name(topic), "jsonschema", schema.schema_bytes(topic))
            ids[topic] = w.register_channel(topic, "json", sid)
        e = np.zeros(n_sites)
        q = np.zeros(n_sites)
        est = np.zeros(n_sites)
        zeros, ones = np.zeros(n_sites), np.ones(n_sites)
        for t in range(steps):
            e = 0.9 * e + 0.02 * rng.standard_normal(n_sites)
            eta_x = 0.15 * np.sin(2 * np.pi * xs / 2 - 0.1 * t)
            p = 0.15 * np.sin(2 * np.pi * sx / 2 - 0.1 * t) + e
            est = est + 0.5 * (p + 0.01 * rng.standard_normal(n_sites) - est)
            ds = rng.random(n_sites) < np.asarray(beta[:n_sites])
            dc = rng.random(n_sites) < np.asarray(alpha[:n_sites])
            u = est - q
            q = q + np.where(dc, u, 0.0) + 0.005 * rng.standard_normal(n_sites)
            phi = np.tanh((ys[:, None] - y0 - eta_x[None, :]) / 0.2)
            msgs = {
                "/frontal_points/truth": {"p_tilde": p, "x": sx, "y": y0 + p},
                "/frontal_points/reference": {"p_bar_x": sx, "p_bar_y": np.full(n_sites, y0),
                                              "g_n_x": zeros, "g_n_y": ones, "G": np.full(n_sites, 5.0),
                                              "level": zeros},
                "/frontal_points/estimate": {"p_tilde_hat": est, "p_tilde_std": np.full(n_sites, 0.02)},
                "/vehicles/state": {"x": sx, "y": y0 + q, "q_tilde": q},
                "/vehicles/measurement": {"z_phi": 5.0 * (q - p), "z_q": q},
                "/network/sensor": {"delivered": ds},
                "/network/command": {"delivered": dc},
                "/controller/command": {"u_commanded": u, "u_applied": np.where(dc, u, 0.0)},
                "/field": {"x": xs, "y": ys, "phi": phi},
            }
            ns = schema.step_to_ns(t, 1.0)
            for topic, fields in msgs.items():
                data = orjson.dumps({"step": t, **fields}, option=orjson.OPT_SERIALIZE_NUMPY)
                w.add_message(ids[topic], ns, data, ns, t)
        w.add_metadata(schema.STATUS_METADATA, {"status": json.dumps("complete"), "error": "null",
                                                "steps_recorded": json.dumps(steps)})
        w.finish()
    return path


def bench_export(log: str | os.PathLike | None = None, *, repeat: int = 3,
                 workdir: str | os.PathLike | None = None) -> ExportBench:
    """Seconds per Rerun and Foxglove export of ``log`` (default: a fresh
    :func:`write_benchmark_log`), beside reading it alone."""
    from pursuit_replay.foxglove_export import export_foxglove
    from pursuit_replay.rerun_export import export_rrd
    from pursuit_replay.scene import read_scene

    if isinstance(repeat, bool) or not isinstance(repeat, int) or repeat < 1:
        raise ValueError(f"repeat must be a positive integer, not {repeat!r}")
    with tempfile.TemporaryDirectory(dir=workdir) as tmp:
        log_path = Path(log) if log is not None else write_benchmark_log(Path(tmp) / "bench.mcap")
        out, fox = Path(tmp) / "bench.rrd", Path(tmp) / "bench.foxglove.mcap"
        t0 = time.perf_counter()
        first = export_rrd(log_path, out)
        first_s = time.perf_counter() - t0
        export_foxglove(log_path, fox)  # warm its imports too
        rrd_t, fox_t, read_t = [], [], []
        for _ in range(repeat):  # interleaved, so load changes hit all three alike
            t0 = time.perf_counter()
            scene = read_scene(log_path)
            read_t.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            export_rrd(log_path, out)
            rrd_t.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            export_foxglove(log_path, fox)
            fox_t.append(time.perf_counter() - t0)
        shape = tuple(scene.field.phi.shape[1:]) if scene.field is not None else (0, 0)
        return ExportBench(min(rrd_t), float(np.mean(rrd_t)), first_s, min(fox_t), min(read_t), repeat,
                           first.steps, first.n_sites, shape, log_path.stat().st_size,
                           out.stat().st_size, fox.stat().st_size)


def run(*, quick: bool = False) -> dict[str, Any]:
    """The export figures, each with its baseline (reading the log alone, same run)."""
    b = bench_export(repeat=2 if quick else 5)
    d = b.to_dict()
    return {
        "rerun_export_s": {"value": b.export_s, "unit": "s", "target": "≤ 0.5 s",
                           "baseline": {"name": "read_log_s", "value": b.read_s,
                                        "what": "reading the same log alone (read_scene), same run"}},
        "foxglove_export_s": {"value": b.foxglove_s, "unit": "s", "target": "≤ 0.5 s",
                              "baseline": {"name": "read_log_s", "value": b.read_s,
                                           "what": "reading the same log alone (read_scene), same run"}},
        "details": d,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python benchmarks/bench_export.py",
                                     description="seconds per Rerun / Foxglove export of a mission log")
    parser.add_argument("--log", default=None, help="a mission log (default: a synthetic one)")
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--quick", action="store_true", help="fewer repeats (run(quick=True))")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    if args.json and args.log is None:
        print(json.dumps(run(quick=args.quick)))
        return 0
    b = bench_export(args.log, repeat=2 if args.quick else args.repeat)
    if args.json:
        print(json.dumps(b.to_dict()))
    else:
        print(f"Rerun export {b.export_s:.3f} s, Foxglove export {b.foxglove_s:.3f} s (best of "
              f"{b.repeat}); reading the log alone {b.read_s:.3f} s; first export with imports "
              f"{b.first_s:.3f} s — {b.steps} steps, {b.n_sites} sites, field "
              f"{b.field_shape[0]}×{b.field_shape[1]}, log {b.log_bytes / 1e6:.1f} MB → rrd "
              f"{b.rrd_bytes / 1e6:.1f} MB, foxglove {b.foxglove_bytes / 1e6:.1f} MB")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
