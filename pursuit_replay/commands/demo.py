"""``pursuit-replay demo``: the README's first command — a reduced §6.2.2 study, end to end.

Records the reduced chained-mass sweep of the built-in recipe ``demo`` (``recorders/recipes/
demo.toml``: every chained-mass controller at three noise levels Rφ/mean(|G|)² around Fig. 11's
0.82, a few held-out instances, the ``/field`` topic on), analyzes the logs exactly as
``pursuit-replay analyze`` would (the paper's Fig. 10 statistic: RMS over time of p̃ˆ − p̃,
averaged over sites and instances, normalised by the identification perturbations), prints the
table, writes the Fig. 10 and Fig. 11 style figures, exports one mission to a Rerun ``.rrd``
and says where everything went. Rerunning it resumes: complete logs are kept.

This is a command-line module, so it may import ``recorders`` — inside :func:`run` only.
"""

from __future__ import annotations

import argparse
import sys

__all__ = ["HELP", "add_arguments", "run", "DEFAULT_OUT", "RECIPE"]

HELP = (
    "record a reduced chained-mass sweep on built-in data, analyze it, print the table, write "
    "the Fig. 10/11 figures and one Rerun recording"
)

DEFAULT_OUT = "demo-out"
#: the built-in recipe the demo sweeps
RECIPE = "demo"
#: the noise level of the paper's Fig. 11 (and of the exported mission)
FIG11_R_PHI = 0.82


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", metavar="DIR", default=DEFAULT_OUT,
                        help=f"output folder (default: ./{DEFAULT_OUT})")
    parser.add_argument("--workers", metavar="N", type=int, default=None,
                        help="local worker processes (default: the CPUs available)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def _export_choice(analysis, r_phi: float) -> tuple[str, str, float, int]:
    """The mission to export: All-or-none (else the first controller) at the grid value nearest
    ``r_phi``, lowest instance — a mission of the Fig. 11 panel. (path, controller, r, inst)."""
    from pursuit_replay.figures import nearest_r_phi

    e = analysis.errors
    paths = e["path"]
    dataset = str(e["dataset"].values[0])
    controllers = [str(c) for c in e["controller"].values]
    at_d = paths.sel(dataset=dataset)
    have_r = (at_d != "").any(("controller", "instance")).values
    r_sel = nearest_r_phi(e["r_phi"].values[have_r], r_phi)
    order = ["all-or-none"] + [c for c in controllers if c != "all-or-none"]
    for c in order:
        if c not in controllers:
            continue
        row = at_d.sel(controller=c, r_phi=r_sel)
        for inst, p in zip(e["instance"].values, row.values):
            if str(p):
                return str(p), c, float(r_sel), int(inst)
    raise RuntimeError("no mission log to export")  # pragma: no cover - analysis had none


def run(args: argparse.Namespace) -> int:
    import time
    from pathlib import Path

    from pursuit_replay.errors import RecipeError
    from pursuit_replay.figures import write_figures
    from pursuit_replay.rerun_export import export_rrd
    from recorders.sweep import run_sweep

    if args.workers is not None and args.workers < 1:
        raise RecipeError(f"--workers must be a positive integer, got {args.workers}")
    t0 = time.perf_counter()
    out = Path(args.out)
    logs = out / "logs"
    progress = not args.no_progress
    result = run_sweep(RECIPE, out_dir=logs, workers=args.workers, progress=progress)
    print(result.summary(), file=sys.stderr)
    analysis = result.analysis
    if analysis is None:
        from pursuit_replay.errors import PursuitError

        first = result.failures[0]
        raise PursuitError(
            f"no mission of the demo completed ({len(result.failures)} failed; first: "
            f"{first.name}: {first.error})"
        )
    print(result.table)
    print()

    figures = write_figures(analysis, out / "figures", r_phi=FIG11_R_PHI)
    log_path, controller, r_sel, inst = _export_choice(analysis, FIG11_R_PHI)
    stem = Path(log_path).stem
    rrd = out / f"{analysis.errors['dataset'].values[0]}-{controller}-rphi-{r_sel:.4g}-{stem}.rrd"
    exported = export_rrd(log_path, rrd)

    def rel(p: str | Path) -> Path:
        return Path(p).resolve()

    print(f"Done in {time.perf_counter() - t0:.1f} s. Everything is in {rel(out)}:")
    print(f"  logs     {rel(logs)}/  ({result.n_tasks} MCAP logs, one per mission: "
          f"{result.n_recorded} recorded now, {result.n_kept} kept from an earlier run)")
    for f in figures:
        print(f"  figure   {rel(f)}")
    print(f"  rerun    {rel(exported.path)}  ({controller}, Rφ/mean(|G|)² = {r_sel:.3g}, "
          f"instance {inst}, {exported.steps} steps, {exported.field_frames} field frames)")
    print()
    print("Next:")
    for cmd, what in (
        (f"pursuit-replay view {rel(exported.path)}",
         "review the mission in the Rerun viewer (native with a display, else the web viewer)"),
        (f"pursuit-replay export {rel(log_path)} -o mission.foxglove.mcap",
         "the same mission for Foxglove (well-known schemas, with a layout file)"),
        (f"pursuit-replay info {rel(log_path)}", "what one log holds"),
        (f"pursuit-replay analyze {rel(logs)} --plots DIR", "the table again (--json, --csv)"),
        ("pursuit-replay sweep chained-mass double-gyre kuroshio-front",
         "the paper's whole §6.2.2 study (about 10,000 missions; resumable)"),
    ):
        print(f"  {cmd}\n      {what}")
    return 1 if result.failures else 0
