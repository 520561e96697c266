"""The workbench's speed figures, each beside a baseline measured in the same run (issues 2–6).

:func:`run_bench` gathers the component benchmarks and adds the sweep's own:

=====================  ============================================  ===============================
figure                 what                                          baseline (same run)
=====================  ============================================  ===============================
``missions_per_s``     a 176-step, 8-vehicle chained-mass mission,   a bare NumPy Kalman predict +
                       loop and recording (:mod:`.bench_mission`)    update of the same size, per
                                                                     step × 176 (missions/s)
``record_msgs_per_s``  :class:`~recorders.recorder.MissionRecorder`  ``json.dumps`` + mcap
                       (:mod:`.bench_log`)                           ``Writer.add_message``
``replay_msgs_per_s``  :func:`pursuit_replay.replay.open_log` into   mcap read + ``json.loads``
                       xarray, every topic (:mod:`.bench_log`)
``analyze_msgs_per_s`` :func:`pursuit_replay.analysis.analyze_logs`  ``bare_mcap_msgs_per_s``: mcap
                       over the logs of the sweep below              read + ``json.loads`` of the
                                                                     same logs
``export_s``           Rerun export of a 176-step mission with a     reading that log's topics
                       64 × 128 field per step                       alone (part of the export)
                       (``benchmarks/bench_export.py``)
``speedup_2_workers``  the same sweep with 2 workers and with 1      the speed-up of 2 independent
                       (wall clock, pool start-up included; the      CPU-bound processes measured
                       logs of both compared byte for byte)          meanwhile (2 on 2 free cores)
identification         order-16 stochastic identification (ms)       one QR of the same stacked
                       (:mod:`.bench_ident`)                         block-Hankel data (ms)
projection             reference FPs + Algorithm 1 (s)               one contourpy call × windows
                       (:mod:`.bench_projector`)
double gyre            the 25-member, 176-output ensemble (s),       one bare Poisson solve (in
                       without ``--quick`` only (~2 min)             the note)
=====================  ============================================  ===============================

A component whose module is missing or fails is reported as skipped with the reason; the others
still run. Timings on a busy machine are noisy: run the benchmark alone.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import platform
import shutil
import sys
import tempfile
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

__all__ = ["Figure", "BenchReport", "run_bench", "bench_sweep", "format_report"]


@dataclass(frozen=True)
class Figure:
    """One speed figure and its baseline from the same run.

    ``higher_is_better`` says how to read ``ratio = value / baseline``.
    """

    key: str
    label: str
    value: float | None
    unit: str
    baseline_key: str | None = None
    baseline_label: str | None = None
    baseline: float | None = None
    higher_is_better: bool = True
    target: str = ""
    note: str = ""
    #: more flat JSON keys this figure contributes (seconds, counts, ...)
    extra: tuple[tuple[str, Any], ...] = ()

    @property
    def ratio(self) -> float | None:
        if self.value is None or not self.baseline:
            return None
        return self.value / self.baseline


@dataclass(frozen=True)
class BenchReport:
    """Every figure, the skipped components and the raw component outputs."""

    figures: tuple[Figure, ...]
    skipped: tuple[tuple[str, str], ...]
    details: dict[str, Any] = field(repr=False)
    quick: bool
    elapsed_s: float

    def to_dict(self) -> dict[str, Any]:
        """Flat figure keys (``missions_per_s``, ``bare_mcap_msgs_per_s``, ...) plus
        ``figures`` (value, baseline, ratio, target per figure), ``skipped`` and ``details``."""
        out: dict[str, Any] = {}
        for f in self.figures:
            out[f.key] = f.value
            if f.baseline_key:
                out[f.baseline_key] = f.baseline
            out.update(dict(f.extra))
        out["figures"] = [
            {
                "key": f.key, "label": f.label, "value": f.value, "unit": f.unit,
                "baseline_key": f.baseline_key, "baseline_label": f.baseline_label,
                "baseline": f.baseline, "ratio": f.ratio, "target": f.target, "note": f.note,
            }
            for f in self.figures
        ]
        out["skipped"] = dict(self.skipped)
        out["quick"] = self.quick
        out["elapsed_s"] = self.elapsed_s
        out["machine"] = {
            "cpus": os.cpu_count(), "python": platform.python_version(),
            "platform": platform.platform(),
        }
        out["details"] = self.details
        return out

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, default=_json_default)


def _json_default(obj: Any) -> Any:
    try:
        import numpy as np

        if isinstance(obj, np.generic):
            return obj.item()
        if isinstance(obj, np.ndarray):
            return obj.tolist()
    except ImportError:  # pragma: no cover
        pass
    return str(obj)


def _fmt(x: float | None, unit: str) -> str:
    if x is None:
        return "—"
    if unit in ("×", "ratio"):
        return f"{x:.2f}{'×' if unit == '×' else ''}"
    if abs(x) >= 1000:
        return f"{x:,.0f} {unit}"
    if abs(x) >= 10:
        return f"{x:.1f} {unit}"
    return f"{x:.3g} {unit}"


def format_report(report: BenchReport) -> str:
    """The figures as a table: value, baseline, ratio, target."""
    rows = [("figure", "value", "baseline (same run)", "", "ratio", "target")]
    for f in report.figures:
        ratio = f.ratio
        rows.append((
            f.label,
            _fmt(f.value, f.unit),
            f.baseline_label or "",
            _fmt(f.baseline, f.unit) if f.baseline_label else "",
            f"{ratio:.2f}" if ratio is not None else "",
            f.target,
        ))
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = [
        f"pursuit-replay bench{' --quick' if report.quick else ''}: {len(report.figures)} figures "
        f"in {report.elapsed_s:.0f} s on {os.cpu_count()} CPUs"
    ]
    for i, r in enumerate(rows):
        lines.append("  ".join(c.ljust(w) if j in (0, 2, 5) else c.rjust(w)
                               for j, (c, w) in enumerate(zip(r, widths))).rstrip())
        if i == 0:
            lines.append("  ".join("-" * w for w in widths))
    notes = [f"- {f.label}: {f.note}" for f in report.figures if f.note]
    if notes:
        lines += ["", "notes:", *notes]
    if report.skipped:
        lines += ["", "skipped:"] + [f"- {name}: {why}" for name, why in report.skipped]
    return "\n".join(lines)


@contextlib.contextmanager
def _quiet() -> Any:
    """Swallow what a component benchmark prints on stdout (its own report)."""
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        yield buf


# --------------------------------------------------------------------------------------------
# The sweep's own benchmark


def _spin(n: int) -> float:
    """A fixed CPU-bound workload like a mission's (small matrix products and Python steps);
    returns its CPU seconds."""
    import numpy as np

    c0 = time.process_time()
    rng = np.random.default_rng(0)
    a = rng.standard_normal((24, 24)) / 10
    x = np.ones(24)
    for _ in range(n):
        x = a @ x + 1e-3
        x = x / (1.0 + float(x @ x))
    return time.process_time() - c0


def parallel_ceiling(workers: int = 2, *, n: int = 400_000, reps: int = 2) -> dict[str, float]:
    """What ``workers`` independent CPU-bound processes achieve on this machine right now.

    The same fixed workload (:func:`_spin`) runs in one worker process, then once in each of
    ``workers`` processes at the same time, alternately ``reps`` times (fastest of each kept).
    ``ceiling = workers · t₁ / t_w`` is the speed-up a perfectly parallel program could show
    here and now: ``workers`` on an idle machine with as many free cores, less when they are
    shared (other load, SMT siblings, a busy virtual machine host).
    """
    import concurrent.futures as cf

    from recorders.sweep import worker_context

    ctx = worker_context()
    t1 = tw = float("inf")
    with cf.ProcessPoolExecutor(workers, mp_context=ctx) as pool:
        list(pool.map(_spin, [1000] * workers))  # start the processes
        for _ in range(max(1, reps)):
            t0 = time.perf_counter()
            pool.submit(_spin, n).result()
            t1 = min(t1, time.perf_counter() - t0)
            t0 = time.perf_counter()
            list(pool.map(_spin, [n] * workers))
            tw = min(tw, time.perf_counter() - t0)
    return {"one_s": t1, "all_s": tw, "ceiling": workers * t1 / tw}


def bench_sweep(
    *,
    instances: int = 8,
    r_phi: tuple[float, ...] = (0.05, 0.82, 10.0),
    controllers: tuple[str, ...] | None = None,
    recipe: str = "chained-mass",
    workers: int = 2,
    repeat: int = 1,
    repeat_analysis: int = 2,
    ceiling_work: int = 400_000,
    keep_dir: str | os.PathLike[str] | None = None,
) -> dict[str, Any]:
    """The same sweep with 1 worker and with ``workers``, then the analysis of its logs.

    With ``repeat`` > 1 the two are run alternately that many times and the fastest of each
    is kept. Before any timing, a one-mission warm-up sweep starts the worker forkserver (which
    imports the mission modules once) and fills the scenario cache, as the first sweep of a
    session would; its wall time is reported as ``cold_start_s``. Both timed runs then create
    their own pool (fork, load the cached scenario set, design) — the speed-up is wall clock,
    pool start-up included. The two log folders are compared byte for byte (determinism). The
    analysis is then timed over the logs against a bare mcap read + ``json.loads``.
    """
    from pursuit_replay.analysis import bench_analysis
    from recorders import recipes as _recipes
    from recorders.sweep import run_sweep

    base = _recipes.apply_overrides(
        _recipes.load_recipe(recipe), instances=instances, r_phi=list(r_phi),
        controllers=list(controllers) if controllers else None,
    )
    n_tasks = len(_recipes.expand(base))
    with contextlib.ExitStack() as stack:
        if keep_dir is None:
            root = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="bench_sweep_")))
        else:
            root = Path(keep_dir)
            root.mkdir(parents=True, exist_ok=True)
        t0 = time.perf_counter()
        run_sweep(base, out_dir=root / "warm-up", workers=workers, progress=False,
                  analyze=False, instances=1, controllers=[base.controllers[0]],
                  r_phi=[base.noise.r_phi_scaled[0]])
        cold_s = time.perf_counter() - t0
        runs: dict[int, Any] = {}
        wall: dict[int, float] = {}
        ceilings: list[float] = []
        for rep in range(max(1, repeat)):  # interleaved, best of each: robust to other load
            ceilings.append(parallel_ceiling(workers, n=ceiling_work)["ceiling"])  # meanwhile
            for w in (1, workers):
                out = root / f"workers-{w}"
                if rep:
                    shutil.rmtree(out)
                t0 = time.perf_counter()
                run = run_sweep(base, out_dir=out, workers=w, progress=False, analyze=False)
                dt = time.perf_counter() - t0
                if run.failures:
                    raise RuntimeError(
                        f"bench sweep with {w} worker(s): {len(run.failures)} missions failed, "
                        f"first: {run.failures[0].name}: {run.failures[0].error}"
                    )
                if dt < wall.get(w, float("inf")):
                    wall[w], runs[w] = dt, run
        files = sorted(p.relative_to(root / "workers-1") for p in (root / "workers-1").rglob("*.mcap"))
        identical = len(files) == n_tasks and all(
            (root / "workers-1" / f).read_bytes() == (root / f"workers-{workers}" / f).read_bytes()
            for f in files
        )
        ab = bench_analysis(root / "workers-1", workers=1, repeat=repeat_analysis)
    return {
        "recipe": base.name,
        "missions": n_tasks,
        "instances": instances,
        "controllers": list(base.controllers),
        "r_phi_scaled": list(base.noise.r_phi_scaled),
        "cold_start_s": cold_s,
        "sweep_1_worker_s": wall[1],
        f"sweep_{workers}_workers_s": wall[workers],
        "speedup": wall[1] / wall[workers],
        # the best a perfectly parallel program reached here during the runs (see
        # parallel_ceiling): the speed-up is to be read against it
        "parallel_ceiling": float(sorted(ceilings)[len(ceilings) // 2]),
        "missions_per_s_1_worker": n_tasks / wall[1],
        f"missions_per_s_{workers}_workers": n_tasks / wall[workers],
        "logs_identical": identical,
        "cpu_ms_per_mission_1_worker": 1e3 * runs[1].mission_cpu_s / n_tasks,
        f"cpu_ms_per_mission_{workers}_workers": 1e3 * runs[workers].mission_cpu_s / n_tasks,
        # CPU the missions got / (wall × workers): 1 on an idle machine, lower when others run
        "busy_fraction_1_worker": runs[1].mission_cpu_s / wall[1],
        f"busy_fraction_{workers}_workers": runs[workers].mission_cpu_s / (wall[workers] * workers),
        "load_average_1min": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
        "n_logs": ab.n_logs,
        "n_messages": ab.n_messages,
        "analyze_s": ab.analyze_s,
        "bare_mcap_s": ab.bare_mcap_s,
        "bare_mcap_orjson_s": ab.bare_mcap_orjson_s,
        "analyze_msgs_per_s": ab.analyze_msgs_per_s,
        "bare_mcap_msgs_per_s": ab.bare_mcap_msgs_per_s,
        "bare_mcap_orjson_msgs_per_s": ab.n_messages / ab.bare_mcap_orjson_s,
    }


# --------------------------------------------------------------------------------------------
# Adapters to the component benchmarks


def _component_mission(quick: bool) -> tuple[list[Figure], dict[str, Any]]:
    from recorders import bench_mission

    argv = ["--json", "--repeat", "3" if quick else "7", "--missions", "5" if quick else "10"]
    with _quiet() as buf:
        bench_mission.main(argv)
    d = json.loads(buf.getvalue().strip().splitlines()[-1])
    steps = float(d["steps"])
    kf_missions_per_s = 1e6 / (float(d["bare_kf_us_per_step"]) * steps)
    figs = [
        Figure(
            "missions_per_s", "mission loop incl. recording", d["missions_per_s_with_recording"],
            "missions/s", "kf_baseline_missions_per_s",
            f"bare numpy KF ({d['state']} states) × {int(steps)} steps", kf_missions_per_s,
            target="≥ 50 missions/s per core",
            note=f"{d['mission_ms_with_recording']} ms per recorded mission, "
            f"{d['mission_ms_no_recording']} ms without recording; loop "
            f"{d['loop_us_per_step']} µs/step = {d['ratio_loop_to_bare_kf']}× the bare KF "
            f"({d['bare_kf_us_per_step']} µs; target ≤ ~3×); {d['controller']} under "
            f"{d['channel']}, {d['scenario']}",
        ),
    ]
    return figs, d


def _component_log(quick: bool) -> tuple[list[Figure], dict[str, Any]]:
    from recorders.bench_log import bench_log

    d = bench_log(missions=4 if quick else 10, repeats=2 if quick else 3)
    r = d["msgs_per_s"]
    figs = [
        Figure(
            "record_msgs_per_s", "recording (MissionRecorder)", r["record"], "msgs/s",
            "bare_mcap_write_msgs_per_s", "json.dumps + mcap add_message", r["bare_write"],
            note=f"{d['record_us_per_step']:.0f} µs per step of {d['topics']} topics; "
            f"add_message alone {r['add_message_floor']:,.0f} msgs/s",
        ),
        Figure(
            "replay_msgs_per_s", "replay into xarray (open_log)", r["read"], "msgs/s",
            "bare_mcap_read_msgs_per_s", "mcap read + json.loads",
            max(r["bare_read"], r["bare_read_seeking"]), target="≥ 0.8 × bare",
        ),
    ]
    return figs, d


def _component_sweep(quick: bool) -> tuple[list[Figure], dict[str, Any]]:
    d = bench_sweep(instances=4 if quick else 40, repeat=1 if quick else 2,
                    repeat_analysis=1 if quick else 3)
    figs = [
        Figure(
            "speedup_2_workers", f"sweep speed-up, 2 workers ({d['missions']} missions)",
            d["speedup"], "×", "parallel_ceiling_2_processes",
            "2 independent CPU-bound processes, now", d["parallel_ceiling"], target="≥ 1.8×",
            note=f"1 worker {d['sweep_1_worker_s']:.2f} s, 2 workers "
            f"{d['sweep_2_workers_s']:.2f} s (each starts its pool; the session's first sweep "
            f"also starts the worker forkserver: {d['cold_start_s']:.1f} s here); "
            f"{d['missions_per_s_2_workers']:.1f} missions/s on 2 workers; CPU per mission "
            f"{d['cpu_ms_per_mission_1_worker']:.1f} ms (1 worker) vs "
            f"{d['cpu_ms_per_mission_2_workers']:.1f} ms (2); workers busy "
            f"{100 * d['busy_fraction_1_worker']:.0f} % / {100 * d['busy_fraction_2_workers']:.0f} % "
            f"of their wall time (load average {d['load_average_1min']:.1f}); logs byte-identical: "
            f"{d['logs_identical']}",
            extra=(
                ("sweep_1_worker_s", d["sweep_1_worker_s"]),
                ("sweep_2_workers_s", d["sweep_2_workers_s"]),
                ("sweep_missions", d["missions"]),
                ("sweep_cold_start_s", d["cold_start_s"]),
                ("sweep_logs_identical", d["logs_identical"]),
            ),
        ),
        Figure(
            "analyze_msgs_per_s", f"analysis ({d['n_logs']} logs, {d['n_messages']:,} msgs)",
            d["analyze_msgs_per_s"], "msgs/s", "bare_mcap_msgs_per_s",
            "mcap read + json.loads, same logs", d["bare_mcap_msgs_per_s"],
            target="≥ 0.8 × bare",
            note=f"bare mcap read + orjson.loads: {d['bare_mcap_orjson_msgs_per_s']:,.0f} msgs/s",
        ),
    ]
    return figs, d


def _component_export(quick: bool) -> tuple[list[Figure], dict[str, Any]]:
    import importlib.util
    from pathlib import Path

    where = Path(__file__).resolve().parent.parent / "benchmarks" / "bench_export.py"
    spec = importlib.util.spec_from_file_location("bench_export", where)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    d = mod.bench_export(repeat=2 if quick else 5).to_dict()
    figs = [
        Figure(
            "export_s", f"Rerun export, {d['steps']} steps with a "
            f"{d['field_shape'][0]}×{d['field_shape'][1]} field per step", d["export_s"], "s",
            "export_read_s", "reading that log alone (part of it)", d["read_s"],
            higher_is_better=False, target="≤ 0.5 s",
            note=f"first export in the process (imports included) {d['first_s']:.2f} s; "
            f"log {d['log_bytes'] / 1e6:.1f} MB -> rrd {d['rrd_bytes'] / 1e6:.1f} MB",
        ),
    ]
    return figs, d


def _component_ident(quick: bool) -> tuple[list[Figure], dict[str, Any]]:
    from recorders.bench_ident import bench

    d = bench(quick=quick)
    figs = [
        Figure(
            "identification_ms",
            f"identification (order {d['order']}, {d['sites']} × {d['steps']} × {d['members']})",
            d["identification_ms"], "ms", "qr_ms",
            f"one QR of the stacked {d['hankel_cols']} × {d['hankel_rows']} Hankel data",
            d["qr_ms"], higher_is_better=False, target=f"≤ {d['target_ms']:.0f} ms",
            note=f"slowest pole: true {d['slowest_pole_true']}, identified "
            f"{d['slowest_pole_ours']}",
        ),
    ]
    return figs, d


def _component_projector(quick: bool) -> tuple[list[Figure], dict[str, Any]]:
    from recorders.bench_projector import bench_projection

    with _quiet():
        d = bench_projection(steps=44 if quick else 176)
    total = float(d["reference_s"]) + float(d["project_s"])
    floor = float(d["contour_call_us"]) * float(d["windows"]) * 1e-6
    figs = [
        Figure(
            "projection_s",
            f"projection: references + Algorithm 1 ({d['members']}×{d['steps']}×{d['sites']}, "
            f"grid {d['grid']})",
            total, "s", "contour_floor_s", "one contourpy call × windows", floor,
            higher_is_better=False, target="≤ 30 s at 25 × 176 × 8" if not quick else "",
            note=f"references {d['reference_s']:.2f} s, project {d['project_s']:.2f} s; "
            f"{d['source']} ensemble",
        ),
    ]
    return figs, d


def _component_double_gyre(quick: bool) -> tuple[list[Figure], dict[str, Any]]:
    from recorders.ensembles.bench import run_bench as ensemble_bench

    d = ensemble_bench(progress=False)
    ratio = d.get("in_run_step_over_poisson", d.get("step_over_poisson"))
    note = [
        f"{d.get('ms_per_step_per_member')} ms per model step per member"
        + (f" = {ratio}× one bare Poisson solve" if ratio is not None else ""),
        f"one Poisson solve {d.get('poisson_solve_per_member_ms')} ms per member (the baseline)",
        f"spin-up {'from the cache' if d.get('spinup_from_cache') else 'computed'}"
        f" ({d.get('spinup_wall_s')} s)",
        "the ensemble itself computed without its cache: a sweep loads the cached one",
    ]
    figs = [
        Figure(
            "double_gyre_s",
            f"double-gyre ensemble ({d.get('members')} members × {d.get('output_steps')} outputs,"
            f" {d.get('dtype')})", d["ensemble_total_s"], "s",
            higher_is_better=False, target=f"≤ {float(d.get('target_s', 120)):.0f} s",
            note="; ".join(note),
        ),
    ]
    return figs, d


_COMPONENTS: tuple[tuple[str, Callable[[bool], tuple[list[Figure], dict[str, Any]]], bool], ...] = (
    # name, adapter, run under --quick
    ("mission", _component_mission, True),
    ("log", _component_log, True),
    ("sweep", _component_sweep, True),
    ("export", _component_export, True),
    ("identification", _component_ident, True),
    ("projection", _component_projector, True),
    ("double-gyre", _component_double_gyre, False),
)


def run_bench(*, quick: bool = False, progress: bool = True) -> BenchReport:
    """Run every component benchmark; a missing or failing one is reported as skipped."""
    t_start = time.perf_counter()
    figures: list[Figure] = []
    skipped: list[tuple[str, str]] = []
    details: dict[str, Any] = {}
    for name, adapter, in_quick in _COMPONENTS:
        if quick and not in_quick:
            skipped.append((name, "not run with --quick (takes ~2 min)"))
            continue
        if progress:
            print(f"bench: {name} ...", file=sys.stderr, flush=True)
        t0 = time.perf_counter()
        try:
            figs, d = adapter(quick)
        except ModuleNotFoundError as exc:
            skipped.append((name, f"module {exc.name} not available"))
            continue
        except Exception as exc:  # noqa: BLE001 - one component never stops the others
            tb = traceback.extract_tb(exc.__traceback__)
            where = f" at {Path(tb[-1].filename).name}:{tb[-1].lineno}" if tb else ""
            skipped.append((name, f"{type(exc).__name__}: {exc}{where}"))
            continue
        figures.extend(figs)
        details[name] = {**d, "bench_s": time.perf_counter() - t0}
    return BenchReport(tuple(figures), tuple(skipped), details, quick,
                       time.perf_counter() - t_start)
