"""Deployment trade-offs from mission logs: analysis by any study axis, and its answers (§7).

The logs of a trade-off study (``pursuit-replay tradeoff``) carry, in their configuration, the
study's axes (the keys of :data:`pursuit_replay.schema.STUDY_CONFIG_FIELDS`: ``axes`` names them,
e.g. ``n_sites``, ``link_quality``, ``burst_length``, ``r_phi_multipliers``, ``r_q``). This module
groups missions by controller, noise level Rφ/mean(|G|)² and any of those axes — from the
per-mission results of :func:`pursuit_replay.analysis.mission_rms` and their configurations
only, like every analyzer here — with the paper's statistic (§6.2.2: RMS over time of p̃ˆ − p̃,
averaged over sites, normalised by the identification RMS) and 95 % Student-t intervals over
instances, and answers the questions §7 asks of a deployment:

* **value of communication** — over sensor noise × link quality, where the best coupled
  controller under packet loss (Naïve, All-or-none, Mixed-loss) beats Loners (no
  communication), with the crossover noise level per link quality (a map with the line);
* **vehicles needed** — the smallest ``n_sites`` whose error reaches a target, per controller
  and sensor noise (mean at or below the target, and the whole 95 % interval below it);
* **cheap many vs good few** — fleets of equal cost (``fleet_cost``) against each other.

Figures (:meth:`StudyAnalysis.write_figures`) follow :mod:`pursuit_replay.figures`: matplotlib's
object API on the Agg canvas, the same controller colours, labelled axes with units.

Statistics. ``ci95 = t_{0.975, n−1} s / √n`` over the n missions (instances) of a row, s the
sample standard deviation of the per-mission site-mean error. A difference of two rows (a
benefit of communication, one fleet against another) is paired: the two rows' missions are
matched by held-out instance (and by the values of the axes pooled over), which they share, and
the half width is ``t_{0.975, n−1} s_d / √n`` over the n differences — tighter than the unpaired
√(ci_a² + ci_b²) when the instance explains much of the error, as it does here. Rows whose
missions do not match one to one (a mission left out on one side) fall back to the unpaired
form. The "best" lossy controller of a cell is the one with the
lowest mean, a selection that favours communication slightly when the lossy controllers are
within noise of each other.

References
----------
B. Reed and F. Hover, "Oceanographic pursuit: Networked control of multiple vehicles tracking
dynamic ocean features", Methods in Oceanography 10 (2014) 21–43, §6.2.2, §7.
"""

from __future__ import annotations

import io
import math
import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import orjson

from .analysis import CONTROLLER_ORDER, MissionRms, collect_logs, mission_rms
from .errors import LogError, PursuitError

__all__ = [
    "KNOWN_AXES",
    "LOSSY_COUPLED",
    "CommunicationCell",
    "VehiclesNeeded",
    "EqualCost",
    "StudyAnalysis",
    "is_study_log",
    "analyze_study",
    "group_missions",
    "communication_map",
    "vehicles_curves",
    "equal_cost_curves",
    "axis_curves",
]

#: Study axes this package writes (any other key named in a log's ``axes`` is grouped too).
KNOWN_AXES: tuple[str, ...] = ("n_sites", "link_quality", "burst_length", "r_phi_multipliers",
                               "r_q")
#: Coupled controllers that communicate over the lossy channel (§6.1).
LOSSY_COUPLED: tuple[str, ...] = ("naive", "all-or-none", "mixed-loss")
_NO_COMMUNICATION = "loners"
_AXIS_TITLES = {
    "n_sites": "N vehicles",
    "link_quality": "link quality q",
    "burst_length": "loss-burst length [steps]",
    "r_phi_multipliers": "fleet (sensor noise multipliers)",
    "r_q": "navigation noise R_q [L²]",
}


# --------------------------------------------------------------------------------------------
# Reading and grouping
# --------------------------------------------------------------------------------------------


def is_study_log(path: str | os.PathLike) -> bool:
    """True when a log's configuration names study axes (reads the metadata only)."""
    from .analysis import read_log_arrays

    try:
        log = read_log_arrays(path, (), messages=False, require=False)
    except (LogError, OSError):
        return False
    return bool(log.config.get("axes"))


def _score(path: str) -> MissionRms:
    try:
        return mission_rms(path)
    except LogError as exc:
        detail = str(exc)
        if detail.startswith(f"{path}: "):
            detail = detail[len(path) + 2:]
        return MissionRms(path, {}, None, 0, 0, "unreadable", detail)


def _hashable(v: Any) -> Any:
    if isinstance(v, list):
        return tuple(_hashable(x) for x in v)
    if isinstance(v, float):
        return float(f"{v:.10g}")
    return v


def _axis_value(cfg: Mapping[str, Any], name: str) -> Any:
    v = cfg.get(name)
    if name == "r_phi_multipliers" and v is None and "n_sites" in cfg:
        v = [1.0] * int(cfg["n_sites"])
    return _hashable(v)


def _label(v: Any, name: str) -> str:
    if v is None:
        return "—"
    if name == "r_phi_multipliers" and isinstance(v, float):
        return f"all ×{v:.4g}"
    if name == "r_phi_multipliers" and isinstance(v, tuple):
        runs: list[list[Any]] = []
        for x in v:
            if runs and runs[-1][1] == x:
                runs[-1][0] += 1
            else:
                runs.append([1, x])
        return " + ".join(f"{k}×{x:.6g}" for k, x in runs)
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def _json_value(v: Any) -> Any:
    if isinstance(v, tuple):
        return [_json_value(x) for x in v]
    return v


def _controller_key(name: str) -> tuple[int, str]:
    base = name.split(" (")[0]
    return (CONTROLLER_ORDER.index(base) if base in CONTROLLER_ORDER else len(CONTROLLER_ORDER), name)


def _t975(n: int) -> float:
    from scipy.special import stdtrit

    return float(stdtrit(max(n - 1, 1), 0.975))


#: per row (:func:`_row_key`): each mission's site-mean error by its pairing key (the pooled
#: axes' values and the instance), for paired differences between rows
Samples = dict[tuple[Any, ...], dict[tuple[Any, ...], float]]


def _row_key(row: Mapping[str, Any], by: Sequence[str]) -> tuple[Any, ...]:
    return (row["dataset"], row["controller"], row["channel"],
            float(f"{row['r_phi_scaled']:.10g}"), *(_hashable(row.get(a)) for a in by))


def _difference_half_width(a: Mapping[tuple[Any, ...], float] | None,
                           b: Mapping[tuple[Any, ...], float] | None,
                           ci_a: float | None, ci_b: float | None) -> float | None:
    """95 % half width of mean(a) − mean(b): paired when both rows hold the same missions'
    keys (n ≥ 2), else the unpaired √(ci_a² + ci_b²) (None when either is unknown)."""
    if a is not None and b is not None and len(a) > 1 and a.keys() == b.keys():
        d = np.array([a[k] - b[k] for k in sorted(a)])
        return _t975(d.size) * float(np.std(d, ddof=1)) / math.sqrt(d.size)
    if ci_a is None or ci_b is None:
        return None
    return math.sqrt(ci_a**2 + ci_b**2)


def group_missions(
    results: Sequence[MissionRms], *, by: Sequence[str]
) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """Rows of mean normalised error per (dataset, controller, Rφ/mean(|G|)², *by axes).

    Returns the rows and the left-out missions (failed, truncated, … and duplicates: a second
    mission with the same dataset, controller, channel, noise level, every axis value found
    and instance). Axes not in ``by`` are pooled; each row says which (``pooled``).
    """
    rows, left, _ = _group(results, by=by)
    return rows, left


def _group(
    results: Sequence[MissionRms], *, by: Sequence[str]
) -> tuple[list[dict[str, Any]], list[dict[str, Any]], Samples]:
    good = [r for r in results if r.reason is None]
    left = [{"kind": "left_out", "path": r.path, "reason": r.reason, "detail": r.detail}
            for r in results if r.reason is not None]
    all_axes = _axes_found(good)
    channels: dict[str, set[str]] = {}
    for r in good:
        channels.setdefault(str(r.config["controller"]), set()).add(str(r.config["channel"]))
    seen: dict[tuple[Any, ...], str] = {}
    groups: dict[tuple[Any, ...], list[tuple[MissionRms, float]]] = {}
    pairs: dict[tuple[Any, ...], dict[tuple[Any, ...], float]] = {}
    for r in sorted(good, key=lambda m: m.path):
        cfg = r.config
        ctrl = str(cfg["controller"])
        label = ctrl if len(channels[ctrl]) == 1 else f"{ctrl} ({cfg['channel']})"
        rk = float(f"{float(cfg['r_phi_scaled']):.10g}")
        full = (str(cfg["dataset"]), ctrl, str(cfg["channel"]), rk,
                *(_axis_value(cfg, a) for a in all_axes), int(cfg["instance"]))
        if full in seen:
            left.append({"kind": "left_out", "path": r.path, "reason": "duplicate",
                         "detail": f"same dataset, controller, noise level, axes and instance as "
                                   f"{seen[full]}"})
            continue
        seen[full] = r.path
        key = (str(cfg["dataset"]), label, str(cfg["channel"]), rk,
               *(_axis_value(cfg, a) for a in by))
        err = float(np.mean(r.normalized_rms_error))  # type: ignore[arg-type]
        groups.setdefault(key, []).append((r, err))
        pair = (*(_axis_value(cfg, a) for a in all_axes if a not in by), int(cfg["instance"]))
        pairs.setdefault(key, {})[pair] = err
    rows: list[dict[str, Any]] = []
    samples: Samples = {}
    pooled = [a for a in all_axes if a not in by]
    for key, items in groups.items():
        e = np.asarray([x for _, x in items])
        n = int(e.size)
        std = float(np.std(e, ddof=1)) if n > 1 else math.nan
        ci = _t975(n) * std / math.sqrt(n) if n > 1 else math.nan
        cfg0 = items[0][0].config
        costs = {_hashable(m.config.get("fleet_cost")) for m, _ in items}
        fleets = {(m.config.get("n_sites"), str(m.config.get("fleet", ""))) for m, _ in items}
        row: dict[str, Any] = {
            "kind": "summary",
            "dataset": key[0],
            "controller": key[1],
            "channel": key[2],
            "r_phi_scaled": float(cfg0["r_phi_scaled"]),
        }
        for a, v in zip(by, key[4:]):
            row[a] = _json_value(v)
        row["normalized_rms_error"] = float(e.mean())
        row["std"] = None if math.isnan(std) else std
        row["ci95"] = None if math.isnan(ci) else ci
        row["n_missions"] = n
        row["fleet"] = (next(iter(fleets))[1] or None) if len(fleets) == 1 else None
        row["fleet_cost"] = next(iter(costs)) if len(costs) == 1 else None
        row["pooled"] = pooled
        row["length_units"] = str(cfg0.get("length_units", "L"))
        rows.append(row)
        samples[_row_key(row, by)] = pairs[key]
    rows.sort(key=lambda w: (w["dataset"], *(_sort_value(w.get(a)) for a in by),
                             _controller_key(w["controller"]), w["r_phi_scaled"]))
    return rows, left, samples


def _sort_value(v: Any) -> tuple[int, Any]:
    if v is None:
        return (0, 0)
    if isinstance(v, list):
        return (1, (len(v), tuple(v)))
    if isinstance(v, (int, float)):
        return (2, v)
    return (3, str(v))


def _axes_found(results: Iterable[MissionRms]) -> list[str]:
    found: list[str] = []
    for r in results:
        for a in r.config.get("axes") or ():
            if a not in found:
                found.append(str(a))
    return [a for a in KNOWN_AXES if a in found] + [a for a in found if a not in KNOWN_AXES]


# --------------------------------------------------------------------------------------------
# The deployment answers
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CommunicationCell:
    """Value of communication at one (noise level, link quality) of one group.

    ``benefit`` = Loners' error − the best lossy coupled controller's (> 0: communicating
    pays); ``half_width`` its 95 % half width, paired by instance (module docstring);
    ``clear`` when |benefit| > half_width.
    """

    dataset: str
    group: tuple[tuple[str, Any], ...]
    link_quality: float
    r_phi_scaled: float
    best: str
    best_error: float
    loners_error: float
    benefit: float
    half_width: float | None

    @property
    def clear(self) -> bool | None:
        return None if self.half_width is None else abs(self.benefit) > self.half_width

    def to_dict(self) -> dict[str, Any]:
        d = {"kind": "communication", "dataset": self.dataset,
             **{a: _json_value(v) for a, v in self.group}, "link_quality": self.link_quality,
             "r_phi_scaled": self.r_phi_scaled, "best": self.best, "best_error": self.best_error,
             "loners_error": self.loners_error, "benefit": self.benefit,
             "half_width": self.half_width, "clear": self.clear}
        return d


@dataclass(frozen=True)
class VehiclesNeeded:
    """The smallest N reaching ``target`` for one controller, noise level and group.

    ``n_mean``: smallest N whose mean error ≤ target (None: none in the grid); ``n_sure``:
    smallest N whose whole 95 % interval is below it.
    """

    dataset: str
    controller: str
    r_phi_scaled: float
    group: tuple[tuple[str, Any], ...]
    target: float
    n_mean: int | None
    n_sure: int | None
    n_grid: tuple[int, ...]
    errors: tuple[float, ...]

    def to_dict(self) -> dict[str, Any]:
        return {"kind": "vehicles_needed", "dataset": self.dataset, "controller": self.controller,
                "r_phi_scaled": self.r_phi_scaled, **{a: _json_value(v) for a, v in self.group},
                "target": self.target, "n_sites_mean": self.n_mean, "n_sites_sure": self.n_sure,
                "n_sites_grid": list(self.n_grid), "errors": list(self.errors)}


@dataclass(frozen=True)
class EqualCost:
    """Fleets of one cost compared, for one controller, noise level and group.

    ``fleets``: (label, error, ci95, n) per fleet; ``half_widths``: (a, b, h) with h the 95 %
    half width of error(a) − error(b), paired by instance (module docstring) — read it with
    :meth:`difference_half_width`.
    """

    dataset: str
    controller: str
    r_phi_scaled: float
    group: tuple[tuple[str, Any], ...]
    cost: float
    fleets: tuple[tuple[str, float, float | None, int], ...]  # (label, error, ci95, n)
    half_widths: tuple[tuple[str, str, float | None], ...] = ()

    @property
    def best(self) -> str:
        return min(self.fleets, key=lambda f: f[1])[0]

    def difference_half_width(self, a: str, b: str) -> float | None:
        """The 95 % half width of error(a) − error(b) (paired where the missions match)."""
        for x, y, h in self.half_widths:
            if {x, y} == {a, b}:
                return h
        ci = {f[0]: f[2] for f in self.fleets}
        return _difference_half_width(None, None, ci[a], ci[b])

    def to_dict(self) -> dict[str, Any]:
        return {"kind": "equal_cost", "dataset": self.dataset, "controller": self.controller,
                "r_phi_scaled": self.r_phi_scaled, **{a: _json_value(v) for a, v in self.group},
                "fleet_cost": self.cost, "best": self.best,
                "fleets": [{"fleet": f, "normalized_rms_error": e, "ci95": c, "n_missions": n}
                           for f, e, c, n in self.fleets]}


def _crossings(r: np.ndarray, d: np.ndarray) -> list[tuple[float, bool]]:
    """Sign changes of d over log r: (r*, rising) with rising True when d goes − → +."""
    out = []
    x = np.log10(r)
    for k in range(d.size - 1):
        if d[k] == 0 or d[k + 1] == 0 or np.sign(d[k]) == np.sign(d[k + 1]):
            continue
        w = d[k] / (d[k] - d[k + 1])
        out.append((float(10 ** (x[k] + w * (x[k + 1] - x[k]))), bool(d[k + 1] > 0)))
    return out


def _fleet_name(row: Mapping[str, Any]) -> str:
    n = row.get("n_sites")
    fleet = row.get("fleet") or (_label(_hashable(row["r_phi_multipliers"]), "r_phi_multipliers")
                                 if row.get("r_phi_multipliers") is not None else "")
    return fleet if fleet else f"N = {n}"


@dataclass(frozen=True)
class StudyAnalysis:
    """Rows by axis, the deployment answers and the left-out logs of a study's logs."""

    rows: tuple[dict[str, Any], ...]
    axes: tuple[str, ...]
    by: tuple[str, ...]
    left_out: tuple[dict[str, Any], ...]
    n_logs: int
    target: float | None
    communication: tuple[CommunicationCell, ...]
    vehicles: tuple[VehiclesNeeded, ...]
    equal_cost: tuple[EqualCost, ...]

    # ---- tables ------------------------------------------------------------------------

    def to_rows(self) -> list[dict[str, Any]]:
        return [dict(r) for r in self.rows]

    def to_json(self) -> str:
        """A JSON list: ``summary`` rows (axis values under the axis names), then
        ``communication``, ``crossover``, ``vehicles_needed``, ``equal_cost`` and ``left_out``."""
        items: list[Any] = self.to_rows()
        items += [c.to_dict() for c in self.communication]
        items += self.crossovers()
        items += [v.to_dict() for v in self.vehicles]
        items += [e.to_dict() for e in self.equal_cost]
        items += list(self.left_out)
        return orjson.dumps(items, option=orjson.OPT_INDENT_2 | orjson.OPT_SERIALIZE_NUMPY).decode()

    def _columns(self) -> list[str]:
        return (["dataset", "controller", "channel", "r_phi_scaled", *self.by,
                 "normalized_rms_error", "std", "ci95", "n_missions", "fleet", "fleet_cost"])

    def to_csv(self) -> str:
        import csv

        buf = io.StringIO()
        cols = self._columns()
        w = csv.DictWriter(buf, fieldnames=cols, extrasaction="ignore", lineterminator="\n")
        w.writeheader()
        for row in self.rows:
            out = {}
            for k in cols:
                v = row.get(k)
                if k == "r_phi_multipliers" and v is not None:
                    v = _label(_hashable(v), k)
                out[k] = "" if v is None else v
            w.writerow(out)
        return buf.getvalue()

    def to_markdown(self) -> str:
        heads = ["dataset", "controller", "channel", "Rφ/mean(|G|)²",
                 *[_AXIS_TITLES.get(a, a) for a in self.by], "normalised error", "± 95 %", "n"]
        lines = ["| " + " | ".join(heads) + " |",
                 "|" + "|".join("---" if i < 3 else "---:" for i in range(len(heads))) + "|"]
        for row in self.rows:
            cells = [row["dataset"], row["controller"], row["channel"], f"{row['r_phi_scaled']:.4g}"]
            cells += [_label(_hashable(row.get(a)), a) for a in self.by]
            cells += [f"{row['normalized_rms_error']:.4f}",
                      "—" if row["ci95"] is None else f"{row['ci95']:.4f}", str(row["n_missions"])]
            lines.append("| " + " | ".join(cells) + " |")
        pooled = self.rows[0]["pooled"] if self.rows else []
        if pooled:
            lines.append("")
            lines.append(f"Pooled over the axes not grouped by: {', '.join(pooled)}.")
        return "\n".join(lines)

    def to_text(self) -> str:
        """The table, then the deployment answers in words, then the left-out logs."""
        parts = [self.to_markdown(), "", self.answers_text(), "", self.left_out_text()]
        return "\n".join(parts)

    def left_out_text(self) -> str:
        used = self.n_logs - len(self.left_out)
        if not self.left_out:
            return f"Logs: {used} of {self.n_logs} used, none left out."
        out = [f"Logs: {used} of {self.n_logs} used; left out (never averaged in):"]
        out += [f"- {lo['path']}: {lo['reason']} — {lo['detail']}" for lo in self.left_out[:20]]
        if len(self.left_out) > 20:
            out.append(f"- … and {len(self.left_out) - 20} more")
        return "\n".join(out)

    # ---- answers -----------------------------------------------------------------------

    def crossovers(self) -> list[dict[str, Any]]:
        """Per group and link quality: the noise levels where communication starts (or stops)
        paying, by log-linear interpolation of the benefit between grid points."""
        out = []
        for (ds, group, q), cells in self._comm_lines().items():
            r = np.asarray([c.r_phi_scaled for c in cells])
            d = np.asarray([c.benefit for c in cells])
            for rs, rising in _crossings(r, d):
                out.append({"kind": "crossover", "dataset": ds,
                            **{a: _json_value(v) for a, v in group}, "link_quality": q,
                            "r_phi_scaled": rs,
                            "communication_pays": "above" if rising else "below"})
        return out

    def _comm_lines(self) -> dict[tuple[str, tuple[tuple[str, Any], ...], float], list[CommunicationCell]]:
        lines: dict[tuple[str, tuple[tuple[str, Any], ...], float], list[CommunicationCell]] = {}
        for c in self.communication:
            lines.setdefault((c.dataset, c.group, c.link_quality), []).append(c)
        for v in lines.values():
            v.sort(key=lambda c: c.r_phi_scaled)
        return lines

    def answers_text(self) -> str:
        out: list[str] = []
        out.append("Value of communication (best lossy coupled controller vs Loners, no "
                   "communication):")
        if not self.communication:
            out.append("- not answered: it needs a link_quality axis and both Loners and a lossy "
                       "coupled controller (naive, all-or-none, mixed-loss) in the logs")
        for (ds, group, q), cells in self._comm_lines().items():
            r = np.asarray([c.r_phi_scaled for c in cells])
            d = np.asarray([c.benefit for c in cells])
            where = _group_text(group)
            head = f"- {ds}{where}, link quality {q:.4g}: "
            pays = [c for c in cells if c.benefit > 0]
            if len(pays) == len(cells):
                sure = sum(bool(c.clear) for c in cells)
                out.append(head + f"communicating pays at every noise level of the grid "
                           f"({sure} of {len(cells)} beyond the 95 % intervals)")
            elif not pays:
                out.append(head + "Loners are better at every noise level of the grid: "
                           "communication does not pay")
            else:
                xs = _crossings(r, d)
                desc = "; ".join(
                    f"{'above' if rising else 'below'} Rφ/mean(|G|)² ≈ {rs:.3g}" for rs, rising in xs)
                best = max(pays, key=lambda c: c.benefit)
                out.append(head + f"communication pays {desc or 'at some levels'} (largest gain "
                           f"{best.benefit:.3f} ± {best.half_width or float('nan'):.3f} by "
                           f"{best.best} at {best.r_phi_scaled:.3g})")
        out.append("")
        out.append("Vehicles needed" + (f" (target normalised error {self.target:.4g}):"
                                        if self.target is not None else ":"))
        if self.target is None:
            out.append("- not answered: give --target E (the normalised error to reach)")
        elif not self.vehicles:
            out.append("- not answered: it needs an n_sites axis in the logs")
        for v in self.vehicles:
            where = _group_text(v.group)
            if v.n_mean is None:
                txt = f"no N up to {max(v.n_grid)} reaches it (best {min(v.errors):.3f})"
            else:
                txt = f"N = {v.n_mean} on average" + (
                    f", N = {v.n_sure} with its whole 95 % interval below" if v.n_sure is not None
                    else ", though no N in the grid has its whole 95 % interval below")
            out.append(f"- {v.dataset}{where}, {v.controller}, Rφ/mean(|G|)² = "
                       f"{v.r_phi_scaled:.3g}: {txt}")
        out.append("")
        out.append("Cheap many vs good few (fleets of equal cost):")
        if not self.equal_cost:
            out.append("- not answered: it needs fleet costs ([tradeoff.cost]) and at least two "
                       "fleets of the same cost in the logs")
        lines: dict[tuple[Any, ...], list[EqualCost]] = {}
        for e in self.equal_cost:
            lines.setdefault((e.dataset, e.group, e.cost, e.controller), []).append(e)
        for (ds, group, cost, ctrl), items in lines.items():
            wins: dict[str, list[tuple[float, bool]]] = {}
            for e in sorted(items, key=lambda e: e.r_phi_scaled):
                fl = sorted(e.fleets, key=lambda f: f[1])
                (b, eb, _, _), (o, eo, _, _) = fl[0], fl[1]
                half = e.difference_half_width(b, o)
                sure = half is not None and eo - eb > half
                wins.setdefault(b, []).append((e.r_phi_scaled, sure))
            parts = []
            for fleet, at in sorted(wins.items(), key=lambda kv: kv[1][0][0]):
                rs = ", ".join(f"{r:.3g}" for r, _ in at)
                n_sure = sum(s for _, s in at)
                parts.append(f"{fleet} is better at Rφ/mean(|G|)² = {rs} ({n_sure} of {len(at)} "
                             f"beyond the 95 % intervals)")
            out.append(f"- {ds}{_group_text(group)}, cost {cost:g}, {ctrl}: " + "; ".join(parts))
        return "\n".join(out)

    # ---- figures -----------------------------------------------------------------------

    def write_figures(self, out_dir: str | os.PathLike, *, dpi: int = 120) -> list[Path]:
        """Write every figure the data supports into ``out_dir``; their paths."""
        out = Path(out_dir)
        written: list[Path] = []
        if self.communication:
            written.append(communication_map(self, out / "tradeoff-communication.png", dpi=dpi))
        if "n_sites" in self.by:
            written.append(vehicles_curves(self, out / "tradeoff-vehicles.png", dpi=dpi))
        if self.equal_cost:
            written.append(equal_cost_curves(self, out / "tradeoff-equal-cost.png", dpi=dpi))
        for a in self.by:
            if a != "r_phi_multipliers":
                written.append(axis_curves(self, a, out / f"tradeoff-axis-{a}.png", dpi=dpi))
        return written


_SHORT = {"n_sites": "N", "link_quality": "link quality", "burst_length": "burst length",
          "r_phi_multipliers": "fleet", "r_q": "R_q"}


def _group_text(group: Sequence[tuple[str, Any]]) -> str:
    if not group:
        return ""
    return " (" + ", ".join(f"{_SHORT.get(a, a)} {_label(_hashable(v), a)}" for a, v in group) + ")"


def _communication(rows: Sequence[Mapping[str, Any]], by: Sequence[str],
                   samples: Samples | None = None) -> list[CommunicationCell]:
    if "link_quality" not in by:
        return []
    others = [a for a in by if a != "link_quality"]
    cells: dict[tuple[Any, ...], dict[str, Mapping[str, Any]]] = {}
    for row in rows:
        base = row["controller"].split(" (")[0]
        if base != _NO_COMMUNICATION and base not in LOSSY_COUPLED:
            continue
        key = (row["dataset"], tuple((a, _hashable(row.get(a))) for a in others),
               _hashable(row["link_quality"]), float(f"{row['r_phi_scaled']:.10g}"))
        cells.setdefault(key, {})[row["controller"]] = row
    out = []
    for (ds, group, q, r), by_ctrl in sorted(cells.items(), key=lambda kv: (kv[0][0], str(kv[0][1]), kv[0][2], kv[0][3])):
        lon = by_ctrl.get(_NO_COMMUNICATION)
        lossy = [w for c, w in by_ctrl.items() if c.split(" (")[0] in LOSSY_COUPLED]
        if lon is None or not lossy or q is None:
            continue
        best = min(lossy, key=lambda w: w["normalized_rms_error"])
        sm = samples or {}
        half = _difference_half_width(sm.get(_row_key(lon, by)), sm.get(_row_key(best, by)),
                                      lon["ci95"], best["ci95"])
        out.append(CommunicationCell(ds, group, float(q), r, best["controller"],
                                     best["normalized_rms_error"], lon["normalized_rms_error"],
                                     lon["normalized_rms_error"] - best["normalized_rms_error"], half))
    return out


def _group_value(name: str, v: Any) -> Any:
    """A value that identifies a group across N: a homogeneous fleet's multipliers as one number."""
    v = _hashable(v)
    if name == "r_phi_multipliers" and isinstance(v, tuple) and v and len(set(v)) == 1:
        return v[0]
    return v


def _vehicles(rows: Sequence[Mapping[str, Any]], by: Sequence[str],
              target: float | None) -> list[VehiclesNeeded]:
    if target is None or "n_sites" not in by:
        return []
    others = [a for a in by if a != "n_sites"]
    lines: dict[tuple[Any, ...], list[Mapping[str, Any]]] = {}
    for row in rows:
        key = (row["dataset"], row["controller"], float(f"{row['r_phi_scaled']:.10g}"),
               tuple((a, _group_value(a, row.get(a))) for a in others))
        lines.setdefault(key, []).append(row)
    out = []
    for (ds, ctrl, r, group), items in sorted(lines.items(), key=lambda kv: (kv[0][0], _controller_key(kv[0][1]), str(kv[0][3]), kv[0][2])):
        items = sorted(items, key=lambda w: int(w["n_sites"]))
        ns = tuple(int(w["n_sites"]) for w in items)
        if len(set(ns)) != len(ns):
            continue
        errs = tuple(float(w["normalized_rms_error"]) for w in items)
        n_mean = next((n for n, e in zip(ns, errs) if e <= target), None)
        n_sure = next((int(w["n_sites"]) for w in items if w["ci95"] is not None
                       and w["normalized_rms_error"] + w["ci95"] <= target), None)
        out.append(VehiclesNeeded(ds, ctrl, r, group, float(target), n_mean, n_sure, ns, errs))
    return out


def _equal_cost(rows: Sequence[Mapping[str, Any]], by: Sequence[str],
                samples: Samples | None = None) -> list[EqualCost]:
    fleet_axes = {"n_sites", "r_phi_multipliers"}
    if not fleet_axes & set(by):
        return []
    others = [a for a in by if a not in fleet_axes]
    groups: dict[tuple[Any, ...], dict[str, Mapping[str, Any]]] = {}
    for row in rows:
        if row.get("fleet_cost") is None:
            continue
        key = (row["dataset"], row["controller"], float(f"{row['r_phi_scaled']:.10g}"),
               tuple((a, _group_value(a, row.get(a))) for a in others),
               float(f"{row['fleet_cost']:.10g}"))
        name = _fleet_name(row)
        if "n_sites" in by and "×" not in name:
            name = f"{row['n_sites']} × {name}"
        groups.setdefault(key, {})[name] = row
    out = []
    for (ds, ctrl, r, group, cost), fleets in sorted(groups.items(), key=lambda kv: (kv[0][0], str(kv[0][3]), kv[0][4], _controller_key(kv[0][1]), kv[0][2])):
        if len(fleets) < 2:
            continue
        sm = samples or {}
        names = sorted(fleets)
        halves = tuple(
            (a, b, _difference_half_width(sm.get(_row_key(fleets[a], by)),
                                          sm.get(_row_key(fleets[b], by)),
                                          fleets[a]["ci95"], fleets[b]["ci95"]))
            for i, a in enumerate(names) for b in names[i + 1:])
        out.append(EqualCost(ds, ctrl, r, group, cost, tuple(
            (name, float(w["normalized_rms_error"]), w["ci95"], int(w["n_missions"]))
            for name, w in sorted(fleets.items())), halves))
    return out


def analyze_study(
    paths: str | os.PathLike | Iterable[str | os.PathLike],
    *,
    by: Sequence[str] | None = None,
    target: float | None = None,
    workers: int = 1,
    progress: bool = False,
) -> StudyAnalysis:
    """Group a study's missions by its axes and answer the deployment questions.

    Parameters
    ----------
    paths : path-like or iterable of path-like
        Logs and/or folders (searched recursively).
    by : sequence of str, optional
        Axes to group by (default: every axis found in the configurations); the others are
        pooled. Unknown names are an error naming the axes found.
    target : float, optional
        Normalised error a deployment must reach ("vehicles needed").
    workers : int
        Processes reading logs.

    Raises
    ------
    LogError
        No usable log; a ``by`` axis that no log has.
    """
    if not isinstance(workers, int) or workers < 1:
        raise PursuitError(f"workers must be a positive integer, got {workers!r}")
    if target is not None and not (math.isfinite(target) and target > 0):
        raise PursuitError(f"target must be a normalised error > 0, got {target!r}")
    files = [str(p) for p in collect_logs(paths)]
    if workers == 1 or len(files) < 2:
        iterator: Iterable[MissionRms] = map(_score, files)
        if progress:
            from tqdm import tqdm

            iterator = tqdm(iterator, total=len(files), desc="analyze", unit="log")
        results = list(iterator)
    else:
        from concurrent.futures import ProcessPoolExecutor

        chunk = max(1, min(64, len(files) // (4 * workers)))
        with ProcessPoolExecutor(max_workers=min(workers, len(files))) as pool:
            results = list(pool.map(_score, files, chunksize=chunk))
    good = [r for r in results if r.reason is None]
    if not good:
        why = "; ".join(f"{r.path}: {r.reason}" for r in results[:5])
        raise LogError(f"none of the {len(results)} logs is usable ({why})")
    found = _axes_found(good)
    if by is None:
        by = found
    else:
        by = list(dict.fromkeys(by))
        missing = [a for a in by if a not in found]
        if missing:
            raise LogError(
                f"--by {','.join(missing)}: no log names {'it' if len(missing) == 1 else 'them'} "
                f"as a study axis; axes found: {', '.join(found) or 'none (not a study)'}")
    rows, left, samples = _group(results, by=by)
    return StudyAnalysis(
        rows=tuple(rows), axes=tuple(found), by=tuple(by), left_out=tuple(left),
        n_logs=len(results), target=target,
        communication=tuple(_communication(rows, by, samples)),
        vehicles=tuple(_vehicles(rows, by, target)),
        equal_cost=tuple(_equal_cost(rows, by, samples)),
    )


# --------------------------------------------------------------------------------------------
# Figures (the style of pursuit_replay.figures: object API on the Agg canvas)
# --------------------------------------------------------------------------------------------

_XLABEL_UNITS = r"$R_\phi\,/\,\mathrm{mean}(|G|)^2$"
_ERR_LABEL = r"normalised RMS error of $\hat{\tilde p}$ [1]"


def _units(analysis: StudyAnalysis) -> str:
    return str(analysis.rows[0].get("length_units", "L")) if analysis.rows else "L"


def _xlabel(analysis: StudyAnalysis) -> str:
    u = _units(analysis)
    return f"{_XLABEL_UNITS} [{u}²]  (sensor noise)" if u not in ("", "1") else \
        f"{_XLABEL_UNITS} [1]  (sensor noise)"


def _log_edges(v: np.ndarray) -> np.ndarray:
    x = np.log10(v)
    if x.size == 1:
        return 10 ** np.array([x[0] - 0.5, x[0] + 0.5])
    mid = 0.5 * (x[1:] + x[:-1])
    return 10 ** np.concatenate([[x[0] - (mid[0] - x[0])], mid, [x[-1] + (x[-1] - mid[-1])]])


def _lin_edges(v: np.ndarray) -> np.ndarray:
    if v.size == 1:
        return np.array([v[0] - 0.5, v[0] + 0.5])
    mid = 0.5 * (v[1:] + v[:-1])
    return np.concatenate([[v[0] - (mid[0] - v[0])], mid, [v[-1] + (v[-1] - mid[-1])]])


def communication_map(analysis: StudyAnalysis, path: str | os.PathLike, *, dpi: int = 120) -> Path:
    """Heat map of the value of communication over (sensor noise × link quality).

    Colour: Loners' error − the best lossy coupled controller's (blue: communicating pays);
    black line: where it is zero (contourpy on (log10 Rφ, q), bilinear); crosses: the
    crossover noise level of each link quality; dots: cells beyond the 95 % intervals.
    """
    from .figures import _new_figure, _save

    panels: dict[tuple[str, Any], list[CommunicationCell]] = {}
    for c in analysis.communication:
        panels.setdefault((c.dataset, c.group), []).append(c)
    n = len(panels)
    ncol = min(n, 2)
    nrow = -(-n // ncol)
    fig = _new_figure(5.4 * ncol, 3.9 * nrow)
    axes = fig.subplots(nrow, ncol, squeeze=False).ravel()
    mode = next((r.get("link_mode") for r in analysis.rows if r.get("link_mode")), None)
    for ax, ((ds, group), cells) in zip(axes, panels.items()):
        rs = np.unique([c.r_phi_scaled for c in cells])
        qs = np.unique([c.link_quality for c in cells])
        B = np.full((qs.size, rs.size), np.nan)
        clear = np.zeros_like(B, dtype=bool)
        for c in cells:
            i, j = int(np.searchsorted(qs, c.link_quality)), int(np.searchsorted(rs, c.r_phi_scaled))
            B[i, j] = c.benefit
            clear[i, j] = bool(c.clear)
        lim = float(np.nanmax(np.abs(B))) if np.isfinite(B).any() else 1.0
        mesh = ax.pcolormesh(_log_edges(rs), _lin_edges(qs), B, cmap="RdBu", vmin=-lim, vmax=lim,
                             shading="flat")
        if qs.size > 1 and rs.size > 1 and np.isfinite(B).all() and (B.min() < 0 < B.max()):
            # the zero line, bilinear in (log10 Rφ, q) like the crossings on each row
            import contourpy

            gen = contourpy.contour_generator(np.log10(rs), qs, B)
            for line in gen.lines(0.0):
                ax.plot(10 ** line[:, 0], line[:, 1], color="k", lw=1.6)
        for i, q in enumerate(qs):
            ok = np.isfinite(B[i])
            for rstar, _ in _crossings(rs[ok], B[i, ok]):
                ax.plot([rstar], [q], marker="x", color="k", ms=7, mew=1.8)
        ii, jj = np.nonzero(clear)
        ax.plot(rs[jj], qs[ii], ".", color="0.15", ms=3)
        ax.set_xscale("log")
        ax.set_xlim(_log_edges(rs)[0], _log_edges(rs)[-1])
        ax.set_yticks(qs)
        ax.set_xlabel(_xlabel(analysis))
        ylab = "link quality q [1]\n" + ("(α_j = β_j = q)" if mode == "uniform"
                                         else "(0: recipe's α, β; 1: lossless)")
        ax.set_ylabel(ylab)
        ax.set_title(f"{ds}{_group_text(group)}", fontsize=9)
        cb = fig.colorbar(mesh, ax=ax)
        cb.set_label("Loners − best lossy coupled\nnormalised RMS error [1]", fontsize=8)
    for ax in axes[n:]:
        ax.set_visible(False)
    fig.suptitle("Value of communication: > 0 (blue) where the best controller under packet loss "
                 "(naive, all-or-none, mixed-loss)\nbeats Loners (no communication); black line and "
                 "crosses: the crossover; dots: beyond the 95 % intervals", fontsize=9)
    return _save(fig, path, dpi)


def vehicles_curves(analysis: StudyAnalysis, path: str | os.PathLike, *, dpi: int = 120) -> Path:
    """Error against N vehicles, one line per controller, one panel per noise level and group;
    the target (``--target``) dashed."""
    from .figures import _color, _new_figure, _save

    others = [a for a in analysis.by if a != "n_sites"]
    panels: dict[tuple[Any, ...], list[Mapping[str, Any]]] = {}
    for row in analysis.rows:
        key = (row["dataset"], tuple((a, _group_value(a, row.get(a))) for a in others),
               float(f"{row['r_phi_scaled']:.10g}"))
        panels.setdefault(key, []).append(row)
    rows_of = sorted({(k[0], k[1]) for k in panels}, key=str)
    rvals = sorted({k[2] for k in panels})
    fig = _new_figure(3.4 * len(rvals) + 1.2, 2.9 * len(rows_of) + 0.6)
    axes = fig.subplots(len(rows_of), len(rvals), squeeze=False)
    ctrls = sorted({r["controller"] for r in analysis.rows}, key=_controller_key)
    for i, (ds, group) in enumerate(rows_of):
        for j, rv in enumerate(rvals):
            ax = axes[i, j]
            items = panels.get((ds, group, rv), [])
            for k, c in enumerate(ctrls):
                pts = sorted((int(w["n_sites"]), w["normalized_rms_error"], w["ci95"] or 0.0)
                             for w in items if w["controller"] == c)
                if not pts:
                    continue
                x, y, e = (np.asarray(v) for v in zip(*pts))
                ax.errorbar(x, y, yerr=e, fmt="-o", ms=3.5, lw=1.3, capsize=2,
                            color=_color(c.split(" (")[0], k), label=c)
            if analysis.target is not None:
                ax.axhline(analysis.target, color="k", ls="--", lw=0.9, label="target")
            ax.set_title(f"{ds}{_group_text(group)}\n{_XLABEL_UNITS} = {rv:.3g}", fontsize=8)
            ax.set_xlabel("N vehicles (frontal points)")
            if j == 0:
                ax.set_ylabel(_ERR_LABEL)
            ax.grid(True, alpha=0.25)
    axes[0, -1].legend(fontsize=7, frameon=False, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.suptitle("Vehicles needed: error against the number of vehicles along the same front "
                 "(95 % intervals)", fontsize=9)
    return _save(fig, path, dpi)


def equal_cost_curves(analysis: StudyAnalysis, path: str | os.PathLike, *, dpi: int = 120) -> Path:
    """Fleets of equal cost: each fleet's error minus the first fleet's, per controller, against
    the sensor noise (error bars: √(ci_a² + ci_b²))."""
    from .figures import _color, _new_figure, _save

    panels: dict[tuple[Any, ...], list[EqualCost]] = {}
    for e in analysis.equal_cost:
        panels.setdefault((e.dataset, e.group, e.cost), []).append(e)
    n = len(panels)
    ncol = min(n, 3)
    nrow = -(-n // ncol)
    fig = _new_figure(4.4 * ncol + 1.4, 3.4 * nrow)
    axes = fig.subplots(nrow, ncol, squeeze=False).ravel()
    for ax, ((ds, group, cost), items) in zip(axes, panels.items()):
        ref = items[0].fleets[0][0]
        ctrls = sorted({e.controller for e in items}, key=_controller_key)
        styles = ("-o", "--s", ":^", "-.v")
        names = sorted({f for e in items for f, *_ in e.fleets} - {ref})
        for k, c in enumerate(ctrls):
            mine = sorted((e for e in items if e.controller == c), key=lambda e: e.r_phi_scaled)
            for si, name in enumerate(names):
                xs, ys, es = [], [], []
                for e in mine:
                    f = {fl[0]: fl for fl in e.fleets}
                    if name in f and ref in f:
                        xs.append(e.r_phi_scaled)
                        ys.append(f[name][1] - f[ref][1])
                        h = e.difference_half_width(name, ref)
                        es.append(0.0 if h is None else h)
                if xs:
                    ax.errorbar(xs, ys, yerr=es, fmt=styles[si % len(styles)], ms=3.5, lw=1.2,
                                capsize=2, color=_color(c.split(" (")[0], k),
                                label=f"{c}" + (f": {name}" if len(names) > 1 else ""))
        ax.axhline(0.0, color="k", lw=0.8, ls=":")
        ax.set_xscale("log")
        ax.set_xlabel(_xlabel(analysis))
        ax.set_ylabel(f"error of {' / '.join(names)}\n− error of {ref} [1]", fontsize=8)
        ax.set_title(f"{ds}{_group_text(group)}, fleet cost {cost:g}\n< 0: {' / '.join(names)} "
                     f"is better", fontsize=8)
        ax.grid(True, which="both", alpha=0.25)
        ax.legend(fontsize=6.5, frameon=False, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    for ax in axes[n:]:
        ax.set_visible(False)
    fig.suptitle("Cheap many vs good few: fleets of equal cost compared (95 % intervals)",
                 fontsize=9)
    return _save(fig, path, dpi)


def axis_curves(analysis: StudyAnalysis, axis: str, path: str | os.PathLike, *,
                dpi: int = 120) -> Path:
    """Error against one axis, one line per controller; one column per noise level and one
    row per combination of the other axes (at most six rows: the first six)."""
    from .figures import _color, _new_figure, _save

    if axis not in analysis.by:
        raise PursuitError(f"axis {axis!r} is not one of the grouped axes {list(analysis.by)}")
    others = [a for a in analysis.by if a != axis]
    panels: dict[tuple[Any, ...], list[Mapping[str, Any]]] = {}
    for row in analysis.rows:
        key = (row["dataset"], tuple((a, _group_value(a, row.get(a))) for a in others),
               float(f"{row['r_phi_scaled']:.10g}"))
        panels.setdefault(key, []).append(row)
    rows_of = sorted({(k[0], k[1]) for k in panels}, key=str)[:6]
    rvals = sorted({k[2] for k in panels})
    fig = _new_figure(3.1 * len(rvals) + 1.2, 2.7 * len(rows_of) + 0.6)
    axes = fig.subplots(len(rows_of), len(rvals), squeeze=False)
    ctrls = sorted({r["controller"] for r in analysis.rows}, key=_controller_key)
    title = _AXIS_TITLES.get(axis, axis)
    if axis == "r_q":
        title = f"navigation noise R_q [{_units(analysis)}²]"
    for i, (ds, group) in enumerate(rows_of):
        for j, rv in enumerate(rvals):
            ax = axes[i, j]
            for k, c in enumerate(ctrls):
                pts = sorted((float(w[axis]), w["normalized_rms_error"], w["ci95"] or 0.0)
                             for w in panels.get((ds, group, rv), []) if w["controller"] == c
                             and w.get(axis) is not None)
                if not pts:
                    continue
                x, y, e = (np.asarray(v) for v in zip(*pts))
                ax.errorbar(x, y, yerr=e, fmt="-o", ms=3, lw=1.2, capsize=2,
                            color=_color(c.split(" (")[0], k), label=c)
            if axis == "r_q":
                ax.set_xscale("log")
            ax.set_xlabel(title, fontsize=8)
            if j == 0:
                ax.set_ylabel(_ERR_LABEL, fontsize=8)
            ax.set_title(f"{ds}{_group_text(group)}\n{_XLABEL_UNITS} = {rv:.3g}", fontsize=7.5)
            ax.grid(True, alpha=0.25)
    axes[0, -1].legend(fontsize=7, frameon=False, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.suptitle(f"Estimation error against {title.split(' [')[0]} (95 % intervals)", fontsize=9)
    return _save(fig, path, dpi)
