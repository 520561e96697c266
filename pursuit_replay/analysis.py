"""Estimation-error analysis of mission logs: the numbers behind the paper's Fig. 10 (§6.2.2).

Reed & Hover (2014) §6.2.2 compare controllers by "the RMS (over time) estimation error
(p̃ˆ − p̃), averaged across sites and across simulation instances, [...] normalized by the same
statistic on the perturbations used for system identification", plotted against
Rφ / mean(|G|)². This module computes exactly that **from MCAP logs alone** (DESIGN.md): per
mission and site it reads ``/frontal_points/estimate`` (p̃ˆ) and ``/frontal_points/truth`` (p̃)
and the mission configuration (``identification_rms``, ``r_phi_scaled``, ...), and nothing else.

Both readers go through the one scan core and the contract's checks
(:mod:`pursuit_replay.scan`, :mod:`pursuit_replay.schema`) and give the same numbers:

* ``reader="fast"`` (the default) decodes only the two topics it needs (every chunk is still
  read, its CRC checked and its definitions taken): skipping the other topics' JSON is what
  makes analysis several times faster than a bare mcap read-and-decode of the same logs
  (``benchmarks/bench_read.py`` measures both);
* ``reader="replay"`` goes through :func:`pursuit_replay.replay.open_log`, which decodes and
  checks every topic.

Truth and estimate are matched by each message's integer ``step``, never by position or log
time.

Logs that are truncated (cut short: no MCAP footer), failed (``mission_status`` says so),
incomplete (no ``mission_status``: the process died), unreadable (not MCAP, bad CRC, unknown
schema version, missing topic, a value outside the contract) or duplicated are **reported and
left out with a one-line reason** (the same text ``pursuit-replay info`` prints), never averaged
in (:class:`LeftOut`); one malformed log never stops the table of the good ones.

Results. :func:`analyze_logs` returns an :class:`Analysis`: an ``xarray.Dataset`` with dims
``(dataset, controller, r_phi, instance, site)`` (``r_phi`` is the configuration's
``r_phi_scaled`` = Rφ/mean(|G|)²), a summary ``xarray.Dataset`` over
``(dataset, controller, r_phi)``, the crossovers (:func:`find_crossovers`) and the left-out logs;
``to_rows()``, ``to_markdown()``, ``to_csv()`` and ``to_json()`` render the table.

References
----------
B. Reed and F. Hover, "Oceanographic pursuit: Networked control of multiple vehicles tracking
dynamic ocean features", Methods in Oceanography 10 (2014) 21–43, §6.2.2 and Figs. 10–11.
"""

from __future__ import annotations

import io
import json
import math
import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import orjson
import xarray as xr

from . import schema
from .errors import LogError
from .scan import DEFAULT_LIMITS, LogArrays, ScanLimits, read_log

__all__ = [
    "Reader",
    "LeftOutReason",
    "LogArrays",
    "MissionRms",
    "LeftOut",
    "Crossover",
    "Analysis",
    "CONTROLLER_ORDER",
    "collect_logs",
    "read_log_arrays",
    "read_estimates",
    "mission_rms",
    "analyze_logs",
    "summarize",
    "find_crossovers",
]

Reader = Literal["fast", "replay"]
#: Why a log is left out, in one word (the one-line reason itself is ``LeftOut.reason``).
LeftOutReason = Literal["truncated", "failed", "incomplete", "unreadable", "duplicate", "non-finite"]

TRUTH = "/frontal_points/truth"
ESTIMATE = "/frontal_points/estimate"

#: Order in which controllers appear in tables and figures (others follow alphabetically).
CONTROLLER_ORDER: tuple[str, ...] = (
    "non-reacting",
    "loners",
    "naive",
    "all-or-none",
    "mixed-loss",
    "lower-bound",
    "exact",
)

#: Pairs whose crossover the paper discusses (§6.2.2): listed first in reports.
MAIN_PAIRS: tuple[tuple[str, str], ...] = (("all-or-none", "loners"), ("naive", "loners"))

# --------------------------------------------------------------------------------------------
# Reading
# --------------------------------------------------------------------------------------------


def collect_logs(paths: str | os.PathLike | Iterable[str | os.PathLike]) -> list[Path]:
    """Expand files and directories (searched recursively for ``*.mcap``) into a sorted list.

    Raises
    ------
    LogError
        A path that does not exist, or nothing to analyze at all.
    """
    if isinstance(paths, (str, os.PathLike)):
        paths = [paths]
    out: list[Path] = []
    for p in paths:
        p = Path(p)
        if p.is_dir():
            # anything but a directory is kept: the reader names what is wrong with it
            found = sorted(q for q in p.rglob("*.mcap") if not q.is_dir())
            if not found:
                raise LogError(f"{p}: no *.mcap logs in this directory (searched recursively)")
            out.extend(found)
        elif p.exists() or p.is_symlink():
            out.append(p)
        else:
            raise LogError(f"{p}: no such file or directory")
    seen: set[Path] = set()
    unique = []
    for p in out:
        key = p.resolve()
        if key not in seen:
            seen.add(key)
            unique.append(p)
    if not unique:
        raise LogError("no logs given")
    return unique


def read_log_arrays(
    path: str | os.PathLike,
    topics: Sequence[str] = (TRUTH, ESTIMATE),
    *,
    messages: bool = True,
    partial: bool = False,
    require: bool = True,
    limits: ScanLimits = DEFAULT_LIMITS,
) -> LogArrays:
    """Read the configuration, status and the given topics of one log, decoding nothing else.

    The contract reader :func:`pursuit_replay.scan.read_log` with this module's defaults: by
    default a truncated log comes back with no arrays (``partial=True`` decodes every complete
    chunk before the cut) and every topic asked for must be in the log (``require``).

    Raises
    ------
    LogError
        See :func:`pursuit_replay.scan.read_log`.
    """
    return read_log(path, topics, messages=messages, partial=partial, require=require,
                    limits=limits, warn=False)


def _read_with_replay(path: str | os.PathLike, topics: Sequence[str]) -> LogArrays:
    """The same as :func:`read_log_arrays`, through :func:`pursuit_replay.replay.open_log`."""
    import warnings

    from .replay import open_log

    with warnings.catch_warnings():  # a cut log, a foreign topic: reported by the caller
        warnings.simplefilter("ignore")
        log = open_log(path)
    arrays: dict[str, dict[str, np.ndarray]] = {}
    complete = log.status == "complete" and not log.truncated
    if complete:
        for t in topics:
            if t not in log.topics:
                raise LogError(f"{path}: topic {t} is missing; the log has {', '.join(log.topics)}")
            ds = log[t]
            arr: dict[str, np.ndarray] = {"step": np.asarray(ds["step"].values, dtype=np.int64)}
            arr["log_time_ns"] = np.round(np.asarray(ds["time"].values, dtype=float) * 1e9).astype(np.int64)
            for name in schema.TOPICS[t].field_names:
                arr[name] = np.asarray(ds[name].values)
            arrays[t] = arr
    return LogArrays(str(path), dict(log.config), log.status, log.error, bool(log.truncated),
                     log.steps_recorded, tuple(log.topics), log.message_total, arrays,
                     log.schema_version, log.ignored_topics)


def read_estimates(path: str | os.PathLike, *, reader: Reader = "fast") -> xr.Dataset:
    """p̃ (``p_tilde``) and p̃ˆ (``p_tilde_hat``, ``p_tilde_std``) of one log over ``(time, site)``.

    ``time`` is in the dataset's time unit (``step * dt_s``), with a ``step`` coordinate; the
    configuration is in ``attrs["config"]`` (JSON). Used for the paper's Fig. 11.
    """
    log = _read(path, (TRUTH, ESTIMATE), reader)
    if log.truncated or log.status != "complete":
        raise LogError(f"{path}: the log is {_reason_of(log)[0]}; it has no usable time series")
    step, truth, est = _aligned(log)
    dt_s = float(log.config["dt_s"])
    return xr.Dataset(
        {
            "p_tilde": (("time", "site"), truth, {"long_name": "p̃", "units": str(log.config.get("length_units", ""))}),
            "p_tilde_hat": (("time", "site"), est["p_tilde_hat"], {"long_name": "p̃ˆ"}),
            "p_tilde_std": (("time", "site"), est["p_tilde_std"], {"long_name": "std of p̃ˆ"}),
        },
        coords={"time": ("time", step * dt_s, {"units": "s"}), "step": ("time", step),
                "site": np.arange(truth.shape[1])},
        attrs={"config": json.dumps(log.config, sort_keys=True), "path": str(path)},
    )


def _read(path: str | os.PathLike, topics: Sequence[str], reader: Reader) -> LogArrays:
    if reader == "fast":
        return read_log_arrays(path, topics)
    if reader == "replay":
        return _read_with_replay(path, topics)
    raise ValueError(f"reader must be 'fast' or 'replay', not {reader!r}")


def _aligned(log: LogArrays) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    """Truth and estimate matched on ``step`` (sorted); raise if their steps differ."""
    tr, es = log.arrays[TRUTH], log.arrays[ESTIMATE]
    st, se = tr["step"], es["step"]
    if st.size == 0:
        raise LogError(f"{log.path}: topic {TRUTH} has no messages")
    if st.size == se.size and np.array_equal(st, se) and (st.size < 2 or np.all(st[1:] > st[:-1])):
        # the same steps, strictly increasing (as the contract reader returns them): the sorts
        # below would change nothing
        est = {k: v for k, v in es.items() if k not in ("step", "log_time_ns")}
        return st, np.asarray(tr["p_tilde"], float), est
    if np.unique(st).size != st.size or np.unique(se).size != se.size:
        raise LogError(f"{log.path}: a step appears twice in {TRUTH} or {ESTIMATE}; one message per step")
    if not np.array_equal(np.sort(st), np.sort(se)):
        only = sorted(set(st.tolist()) ^ set(se.tolist()))
        raise LogError(
            f"{log.path}: {TRUTH} and {ESTIMATE} cover different steps (e.g. step {only[0]} is in "
            "one only); every step must carry both"
        )
    it, ie = np.argsort(st, kind="stable"), np.argsort(se, kind="stable")
    est = {k: v[ie] for k, v in es.items() if k not in ("step", "log_time_ns")}
    return st[it], np.asarray(tr["p_tilde"], float)[it], est


# --------------------------------------------------------------------------------------------
# One mission
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class MissionRms:
    """The RMS estimation error of one mission, per site, or why the mission is left out.

    ``rms_error[j] = sqrt(mean_t (p̃ˆ_j(t) − p̃_j(t))²)`` in the dataset's length unit, over every
    recorded step t; ``normalized_rms_error = rms_error / identification_rms``. ``reason`` is
    None for a usable mission, else the :data:`LeftOutReason` (then ``rms_error`` is None).
    """

    path: str
    config: dict[str, Any] = field(repr=False)
    rms_error: np.ndarray | None
    n_steps: int
    message_count: int
    reason: LeftOutReason | None = None
    detail: str = ""
    ignored_topics: tuple[str, ...] = ()

    @property
    def normalized_rms_error(self) -> np.ndarray | None:
        if self.rms_error is None:
            return None
        return self.rms_error / float(self.config["identification_rms"])


def _reason_of(log: LogArrays) -> tuple[LeftOutReason, str]:
    if log.truncated:
        return "truncated", "the file is cut short (no MCAP footer); rerun the mission"
    if log.status == "failed":
        return "failed", f"mission failed: {log.error or 'no error text'}"
    return "incomplete", "no mission_status record: the recorder never closed the log; rerun the mission"


def mission_rms(path: str | os.PathLike, *, reader: Reader = "fast") -> MissionRms:
    """RMS over time of (p̃ˆ − p̃) per site for one mission log.

    .. math::  e_j = \\Big(\\frac1T \\sum_{t=1}^{T} (\\hat{\\tilde p}_j(t) - \\tilde p_j(t))^2\\Big)^{1/2}

    Parameters
    ----------
    path : path-like
    reader : {"fast", "replay"}, keyword-only
        The filtered reader of this module, or :func:`pursuit_replay.replay.open_log`.

    Returns
    -------
    MissionRms
        With ``reason`` set (and no errors) when the log is truncated, failed or incomplete.

    Raises
    ------
    LogError
        The log cannot be read (see :func:`read_log_arrays`).
    """
    log = _read(path, (TRUTH, ESTIMATE), reader)
    ignored = log.ignored_topics
    if log.truncated or log.status != "complete":
        reason, detail = _reason_of(log)
        return MissionRms(str(path), log.config, None, 0, log.message_count, reason, detail, ignored)
    step, truth, est = _aligned(log)
    e = est["p_tilde_hat"] - truth
    rms = np.sqrt(np.mean(e * e, axis=0))
    if not np.all(np.isfinite(rms)):
        bad = [int(j) for j in np.flatnonzero(~np.isfinite(rms))]
        return MissionRms(str(path), log.config, None, int(step.size), log.message_count,
                          "non-finite", f"non-finite estimation error at sites {bad} (a null "
                          "p̃ or p̃ˆ)", ignored)
    return MissionRms(str(path), log.config, rms, int(step.size), log.message_count,
                      ignored_topics=ignored)


def _score(args: tuple[str, Reader]) -> MissionRms:
    path, reader = args
    try:
        return mission_rms(path, reader=reader)
    except LogError as exc:  # the same one-line reason ``info`` prints for this log
        detail = str(exc)
        if detail.startswith(f"{path}: "):
            detail = detail[len(path) + 2:]
        return MissionRms(path, {}, None, 0, 0, "unreadable", detail)


# --------------------------------------------------------------------------------------------
# Many missions
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class LeftOut:
    """A log that was not averaged in, and why.

    ``reason`` is one line: for an unreadable log, exactly the error ``pursuit-replay info``
    prints for it (after the path); ``category`` sorts the reasons in one word.
    """

    path: str
    category: LeftOutReason
    reason: str
    dataset: str | None = None
    controller: str | None = None
    r_phi_scaled: float | None = None
    instance: int | None = None

    def to_dict(self) -> dict[str, Any]:
        return {"kind": "left_out", "path": self.path, "category": self.category,
                "reason": self.reason, "dataset": self.dataset, "controller": self.controller,
                "r_phi_scaled": self.r_phi_scaled, "instance": self.instance}


@dataclass(frozen=True)
class Crossover:
    """Where two controllers' error curves cross on the Rφ/mean(|G|)² axis.

    Above ``r_phi_scaled`` (up to the next crossing, if any) ``better_above`` has the lower
    normalised error; below it, ``better_below``. Found by linear interpolation of the
    difference curve in log10(Rφ/mean(|G|)²) between the bracketing grid points ``r_lo`` and
    ``r_hi``; ``normalized_rms_error`` is the (common) interpolated error at the crossing.
    ``clear`` is True when on each side of the crossing (within the run of grid points where
    the difference keeps its sign) some point has |difference| above the combined 95 % half
    width √(ci_a² + ci_b²); False when one side has none (the crossing may be noise, e.g.
    Naïve's jumps, §6.2.2); None when the intervals are unknown (one instance).
    """

    dataset: str
    better_above: str
    better_below: str
    r_phi_scaled: float
    normalized_rms_error: float
    r_lo: float
    r_hi: float
    n_missions: int
    clear: bool | None = None

    @property
    def main(self) -> bool:
        pair = {self.better_above, self.better_below}
        return any(pair == set(p) for p in MAIN_PAIRS)

    def describe(self) -> str:
        return (
            f"{self.dataset}: {self.better_above} beats {self.better_below} above "
            f"Rφ/mean(|G|)² ≈ {self.r_phi_scaled:.3g} (crossing between grid points "
            f"{self.r_lo:.3g} and {self.r_hi:.3g}; normalised error there ≈ "
            f"{self.normalized_rms_error:.3g})"
            + ("; the curves are apart beyond their 95 % intervals on both sides"
               if self.clear else "; the curves are not apart beyond their 95 % intervals on "
               "both sides: may be noise" if self.clear is False else "")
        )

    def to_dict(self) -> dict[str, Any]:
        return {"kind": "crossover", "dataset": self.dataset, "controller": self.better_above,
                "other": self.better_below, "r_phi_scaled": self.r_phi_scaled,
                "normalized_rms_error": self.normalized_rms_error, "r_lo": self.r_lo,
                "r_hi": self.r_hi, "n_missions": self.n_missions, "main": self.main,
                "clear": self.clear}


_ROW_KEYS = ("dataset", "controller", "channel", "r_phi_scaled", "r_phi", "normalized_rms_error",
             "std", "ci95", "rms_error", "n_missions")


@dataclass(frozen=True)
class Analysis:
    """Everything :func:`analyze_logs` found.

    Attributes
    ----------
    errors : xarray.Dataset
        dims ``(dataset, controller, r_phi, instance, site)``: ``rms_error`` [L],
        ``normalized_rms_error`` [1]; per mission (no site): ``identification_rms``, ``r_phi_abs``
        (Rφ itself), ``n_steps``, ``path`` (str, "" where no mission). NaN where no mission.
    summary : xarray.Dataset
        dims ``(dataset, controller, r_phi)``: ``normalized_rms_error`` (mean over sites, then
        instances), ``std`` (over instances of the site-mean, ddof 1), ``ci95`` (half width of
        the Student-t 95 % interval of the mean), ``rms_error``, ``n_missions``.
    crossovers : tuple of Crossover
    left_out : tuple of LeftOut
    n_logs : int
        Logs examined.
    n_messages : int
        Messages in all examined logs (all topics), for throughput figures.
    ignored_topics : dict
        Topics outside the schema found in the logs (ignored), with the number of logs each.
    """

    errors: xr.Dataset
    summary: xr.Dataset
    crossovers: tuple[Crossover, ...]
    left_out: tuple[LeftOut, ...]
    n_logs: int
    n_messages: int
    ignored_topics: dict[str, int] = field(default_factory=dict)

    def to_rows(self) -> list[dict[str, Any]]:
        """The summary table as rows (only cells with at least one mission)."""
        s = self.summary
        rows: list[dict[str, Any]] = []
        chan = s["channel"].values
        for i, ds in enumerate(s["dataset"].values):
            for j, ctrl in enumerate(s["controller"].values):
                for k, r in enumerate(s["r_phi"].values):
                    n = int(s["n_missions"].values[i, j, k])
                    if n == 0:
                        continue
                    rows.append({
                        "kind": "summary",
                        "dataset": str(ds),
                        "controller": str(ctrl),
                        "channel": str(chan[j]),
                        "r_phi_scaled": float(r),
                        "r_phi": _f(s["r_phi_abs"].values[i, j, k]),
                        "normalized_rms_error": _f(s["normalized_rms_error"].values[i, j, k]),
                        "std": _f(s["std"].values[i, j, k]),
                        "ci95": _f(s["ci95"].values[i, j, k]),
                        "rms_error": _f(s["rms_error"].values[i, j, k]),
                        "n_missions": n,
                    })
        return rows

    def to_xarray(self) -> xr.Dataset:
        """The table as a tidy :class:`xarray.Dataset` over ``(dataset, controller, r_phi)``.

        Variables: ``normalized_rms_error``, ``std``, ``ci95``, ``rms_error``, ``r_phi_abs``,
        ``n_missions`` (0 where no mission: those cells are NaN) and the per-mission
        ``mission_normalized_rms_error`` over ``(..., instance)`` (mean over sites). Attributes
        name the logs used and left out.
        """
        ds = self.summary.copy()
        ds["mission_normalized_rms_error"] = self.errors["normalized_rms_error"].mean(
            "site", skipna=True).assign_attrs(long_name="normalised RMS error per mission, mean over sites")
        ds.attrs.update({
            "description": "Reed & Hover (2014) §6.2.2 normalised RMS estimation error (Fig. 10)",
            "n_logs": self.n_logs,
            "n_left_out": len(self.left_out),
        })
        return ds

    def to_dataframe(self) -> Any:
        """The summary rows as a :class:`pandas.DataFrame` (one row per dataset, controller and
        Rφ with at least one mission).

        Raises
        ------
        ModuleNotFoundError
            pandas is not installed (``pip install pandas``); :meth:`to_xarray` and
            :meth:`to_rows` need no pandas.
        """
        try:
            import pandas as pd
        except ModuleNotFoundError:
            raise ModuleNotFoundError(
                "Analysis.to_dataframe needs pandas, which is not installed (pip install "
                "pandas); to_xarray() and to_rows() work without it", name="pandas") from None
        rows = self.to_rows()
        return pd.DataFrame([{k: r[k] for k in _ROW_KEYS} for r in rows], columns=list(_ROW_KEYS))

    def to_json(self) -> str:
        """A JSON list: the summary rows (``"kind": "summary"``), then the crossovers
        (``"kind": "crossover"``, ``controller`` = the one better above ``r_phi_scaled``, ``other``
        the one it overtakes), then the left-out logs (``"kind": "left_out"``)."""
        items = self.to_rows() + [c.to_dict() for c in self.crossovers] + [lo.to_dict() for lo in self.left_out]
        return orjson.dumps(items, option=orjson.OPT_INDENT_2).decode()

    def to_csv(self) -> str:
        """The summary rows as CSV (header line first)."""
        import csv

        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=list(_ROW_KEYS), extrasaction="ignore", lineterminator="\n")
        w.writeheader()
        for row in self.to_rows():
            w.writerow({k: ("" if row[k] is None else row[k]) for k in _ROW_KEYS})
        return buf.getvalue()

    def to_markdown(self) -> str:
        """The summary table in markdown, then the crossovers and the left-out logs."""
        keys = ("dataset", "controller", "channel", "r_phi_scaled", "normalized_rms_error",
                "std", "ci95", "n_missions")
        lines = ["| " + " | ".join(keys) + " |", "|" + "|".join("---" if k in keys[:3] else "---:" for k in keys) + "|"]
        for row in self.to_rows():
            cells = [row["dataset"], row["controller"], row["channel"], f"{row['r_phi_scaled']:.4g}",
                     _fmt(row["normalized_rms_error"]), _fmt(row["std"]), _fmt(row["ci95"]),
                     str(row["n_missions"])]
            lines.append("| " + " | ".join(cells) + " |")
        lines.append("")
        lines.append(self.crossover_text())
        lines.append("")
        lines.append(self.left_out_text())
        return "\n".join(lines)

    def crossover_text(self) -> str:
        if not self.crossovers:
            return "Crossovers: none (no two controllers' error curves cross on the Rφ grid)."
        out = ["Crossovers (Rφ/mean(|G|)² where one controller overtakes another):"]
        out += [f"- {c.describe()}" for c in self.crossovers]
        return "\n".join(out)

    def left_out_text(self) -> str:
        used = self.n_logs - len(self.left_out)
        if not self.left_out:
            return f"Logs: {used} of {self.n_logs} used, none left out."
        out = [f"Logs: {used} of {self.n_logs} used; left out (never averaged in):"]
        out += [f"- {lo.path}: {lo.category}: {lo.reason}" for lo in self.left_out]
        return "\n".join(out)


def _f(x: Any) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def _fmt(x: float | None) -> str:
    return "—" if x is None else f"{x:.4f}"


def _rkey(x: float) -> float:
    """Grid key of an Rφ value: 10 significant digits, so float noise does not split a grid point."""
    return float(f"{float(x):.10g}")


def _controller_sort(names: Iterable[str]) -> list[str]:
    def key(n: str) -> tuple[int, str]:
        base = n.split(" (")[0]
        return (CONTROLLER_ORDER.index(base) if base in CONTROLLER_ORDER else len(CONTROLLER_ORDER), n)

    return sorted(set(names), key=key)


def analyze_logs(
    paths: str | os.PathLike | Iterable[str | os.PathLike],
    *,
    workers: int = 1,
    reader: Reader = "fast",
    progress: bool = False,
) -> Analysis:
    """The paper's Fig. 10 statistics from a set of mission logs.

    Parameters
    ----------
    paths : path-like or iterable of path-like
        Log files and/or directories (searched recursively for ``*.mcap``).
    workers : int, keyword-only
        Processes reading logs in parallel (1 reads in this process).
    reader : {"fast", "replay"}, keyword-only
        See the module docstring; both give identical numbers.
    progress : bool, keyword-only
        Show a tqdm progress bar on stderr.

    Returns
    -------
    Analysis

    Raises
    ------
    LogError
        A path does not exist, or no log is usable (every one is left out).

    Notes
    -----
    For mission m (dataset d, controller c, noise r = Rφ/mean(|G|)², instance i) and site j,
    ``e_mj`` is the RMS over time of (p̃ˆ − p̃) (:func:`mission_rms`) and
    ``ε_mj = e_mj / σ_id`` with σ_id the log's ``identification_rms``: the RMS over time of p̃
    on the identification members, averaged over sites and members (§6.2.2). The table value
    is ``ε̄(d, c, r) = mean_i mean_j ε_mj``; ``std`` is the sample standard deviation over
    instances of ``mean_j ε_mj`` and ``ci95 = t_{0.975, n−1} · std / √n``.

    A controller recorded under more than one channel model is split into labels
    ``"controller (channel)"``. A second log of the same (dataset, controller, Rφ, instance)
    is left out as a duplicate.
    """
    if not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers must be a positive integer, not {workers!r}")
    if reader not in ("fast", "replay"):
        raise ValueError(f"reader must be 'fast' or 'replay', not {reader!r}")
    files = [str(p) for p in collect_logs(paths)]
    jobs = [(p, reader) for p in files]
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(files), desc="analyze", unit="log", file=None, dynamic_ncols=True)
    results: list[MissionRms] = []
    if workers == 1 or len(files) < 2:
        for job in jobs:
            results.append(_score(job))
            if bar is not None:
                bar.update()
    else:
        from concurrent.futures import ProcessPoolExecutor

        chunk = max(1, min(64, len(jobs) // (4 * workers)))
        with ProcessPoolExecutor(max_workers=min(workers, len(jobs))) as pool:
            for r in pool.map(_score, jobs, chunksize=chunk):
                results.append(r)
                if bar is not None:
                    bar.update()
    if bar is not None:
        bar.close()
    return _assemble(results)


def _assemble(results: Sequence[MissionRms]) -> Analysis:
    left: list[LeftOut] = []
    good: list[MissionRms] = []
    for r in results:
        if r.reason is None:
            good.append(r)
        else:
            left.append(_left_out(r, r.reason, r.detail))
    n_messages = int(sum(r.message_count for r in results))
    ignored: dict[str, int] = {}
    for r in results:
        for t in r.ignored_topics:
            ignored[t] = ignored.get(t, 0) + 1
    if not good:
        why = "; ".join(f"{lo.path}: {lo.reason}" for lo in left[:5])
        raise LogError(f"none of the {len(results)} logs is usable ({why}{' ...' if len(left) > 5 else ''})")

    channels: dict[str, set[str]] = {}
    for r in good:
        channels.setdefault(str(r.config["controller"]), set()).add(str(r.config["channel"]))

    def label(cfg: Mapping[str, Any]) -> str:
        c = str(cfg["controller"])
        return c if len(channels[c]) == 1 else f"{c} ({cfg['channel']})"

    cells: dict[tuple[str, str, float, int], MissionRms] = {}
    r_value: dict[float, float] = {}  # grid key -> the configuration's own value (first seen)
    for r in sorted(good, key=lambda r: r.path):
        rk = _rkey(r.config["r_phi_scaled"])
        r_value.setdefault(rk, float(r.config["r_phi_scaled"]))
        key = (str(r.config["dataset"]), label(r.config), rk, int(r.config["instance"]))
        if key in cells:
            left.append(_left_out(r, "duplicate", f"same dataset, controller, r_phi_scaled and instance as {cells[key].path}"))
            continue
        cells[key] = r

    datasets = sorted({k[0] for k in cells})
    controllers = _controller_sort(k[1] for k in cells)
    rphis = sorted({k[2] for k in cells})
    instances = sorted({k[3] for k in cells})
    n_site = max(int(r.rms_error.size) for r in cells.values())  # type: ignore[union-attr]
    shape = (len(datasets), len(controllers), len(rphis), len(instances))
    rms = np.full(shape + (n_site,), np.nan)
    ident = np.full(shape, np.nan)
    r_abs = np.full(shape, np.nan)
    nsteps = np.zeros(shape, dtype=np.int64)
    paths = np.full(shape, "", dtype=object)
    di = {d: i for i, d in enumerate(datasets)}
    ci = {c: i for i, c in enumerate(controllers)}
    ri = {r: i for i, r in enumerate(rphis)}
    ii = {n: i for i, n in enumerate(instances)}
    chan_of = {c: "" for c in controllers}
    for (d, c, r, n), m in cells.items():
        idx = (di[d], ci[c], ri[r], ii[n])
        rms[idx][: m.rms_error.size] = m.rms_error  # type: ignore[union-attr]
        ident[idx] = float(m.config["identification_rms"])
        r_abs[idx] = float(m.config["r_phi"])
        nsteps[idx] = m.n_steps
        paths[idx] = m.path
        chan_of[c] = str(m.config["channel"])
    dims4 = ("dataset", "controller", "r_phi", "instance")
    errors = xr.Dataset(
        {
            "rms_error": (dims4 + ("site",), rms, {"long_name": "RMS over time of (p̃ˆ − p̃)", "units": "L"}),
            "normalized_rms_error": (dims4 + ("site",), rms / ident[..., None],
                                     {"long_name": "RMS error / identification RMS", "units": "1"}),
            "identification_rms": (dims4, ident, {"long_name": "RMS of p̃ on the identification members"}),
            "r_phi_abs": (dims4, r_abs, {"long_name": "Rφ", "units": "Φ²"}),
            "n_steps": (dims4, nsteps),
            "path": (dims4, paths.astype(str)),
        },
        coords={
            "dataset": datasets,
            "controller": controllers,
            "channel": ("controller", [chan_of[c] for c in controllers]),
            "r_phi": ("r_phi", np.asarray([r_value[k] for k in rphis], float),
                      {"long_name": "Rφ / mean(|G|)²", "units": "L²"}),
            "instance": np.asarray(instances, dtype=np.int64),
            "site": np.arange(n_site),
        },
        attrs={"description": "Reed & Hover (2014) §6.2.2 estimation error per mission and site"},
    )
    summary = summarize(errors)
    crossovers = find_crossovers(summary)
    return Analysis(errors, summary, tuple(crossovers), tuple(left), len(results), n_messages,
                    dict(sorted(ignored.items())))


def _left_out(r: MissionRms, reason: LeftOutReason, detail: str) -> LeftOut:
    c = r.config

    def get(k: str, conv: Any) -> Any:
        try:
            return conv(c[k]) if k in c else None
        except (TypeError, ValueError):
            return None

    return LeftOut(r.path, reason, detail, get("dataset", str), get("controller", str),
                   get("r_phi_scaled", float), get("instance", int))


def summarize(errors: xr.Dataset) -> xr.Dataset:
    """Average ``errors`` (from :class:`Analysis`) over sites, then instances.

    Returns
    -------
    xarray.Dataset
        dims ``(dataset, controller, r_phi)``: ``normalized_rms_error``, ``std``, ``ci95``,
        ``rms_error``, ``r_phi_abs``, ``n_missions``.
    """
    from scipy.special import stdtrit  # Student-t quantile (lighter import than scipy.stats)

    per_mission = errors["normalized_rms_error"].mean("site", skipna=True)
    n = per_mission.notnull().sum("instance")
    mean = per_mission.mean("instance", skipna=True)
    std = per_mission.std("instance", ddof=1, skipna=True).where(n > 1)
    q = xr.apply_ufunc(lambda k: stdtrit(np.maximum(k - 1, 1), 0.975), n)
    ci = (q * std / np.sqrt(n)).where(n > 1)
    rms = errors["rms_error"].mean("site", skipna=True).mean("instance", skipna=True)
    r_abs = errors["r_phi_abs"].mean("instance", skipna=True)
    out = xr.Dataset(
        {
            "normalized_rms_error": mean.assign_attrs(long_name="normalised RMS estimation error"),
            "std": std.assign_attrs(long_name="std over instances of the site-mean error"),
            "ci95": ci.assign_attrs(long_name="half width of the 95% Student-t interval of the mean"),
            "rms_error": rms.assign_attrs(long_name="RMS estimation error", units="L"),
            "r_phi_abs": r_abs,
            "n_missions": n.astype(np.int64),
        }
    )
    return out


def find_crossovers(
    summary: xr.Dataset,
    *,
    pairs: Sequence[tuple[str, str]] | None = None,
) -> list[Crossover]:
    """Every crossing of two controllers' error curves, per dataset.

    Parameters
    ----------
    summary : xarray.Dataset
        From :func:`summarize` (``normalized_rms_error`` over ``dataset, controller, r_phi``).
    pairs : sequence of (str, str), keyword-only
        Controller pairs to examine; default every pair present.

    Returns
    -------
    list of Crossover
        The paper's main pairs (all-or-none vs loners, naive vs loners) first, then the rest,
        each group by dataset and Rφ.

    Notes
    -----
    With ``x = log10(Rφ/mean(|G|)²)`` on the grid points where both curves have data and
    ``d(x) = ε̄_a(x) − ε̄_b(x)``, a sign change between consecutive points ``x_k, x_{k+1}`` gives
    the crossing ``x* = x_k + (x_{k+1} − x_k) d_k / (d_k − d_{k+1})`` (linear interpolation of
    the difference curve on the log grid). A run of exact zeros between opposite signs gives
    the midpoint of the run. Grid points where ``d`` is exactly zero but the sign does not
    change are touches, not crossings.
    """
    out: list[Crossover] = []
    ctrls = [str(c) for c in summary["controller"].values]
    if pairs is None:
        pairs = [(a, b) for i, a in enumerate(ctrls) for b in ctrls[i + 1:]]
    r = np.asarray(summary["r_phi"].values, float)
    for ds in summary["dataset"].values:
        for a, b in pairs:
            if a not in ctrls or b not in ctrls:
                continue
            ea = summary["normalized_rms_error"].sel(dataset=ds, controller=a).values
            eb = summary["normalized_rms_error"].sel(dataset=ds, controller=b).values
            na = summary["n_missions"].sel(dataset=ds, controller=a).values
            nb = summary["n_missions"].sel(dataset=ds, controller=b).values
            ok = np.isfinite(ea) & np.isfinite(eb) & (r > 0)
            if ok.sum() < 2:
                continue
            if "ci95" in summary:
                ca = summary["ci95"].sel(dataset=ds, controller=a).values
                cb = summary["ci95"].sel(dataset=ds, controller=b).values
                half = np.sqrt(ca**2 + cb**2)[ok]
            else:
                half = np.full(int(ok.sum()), np.nan)
            x, d, e, n = np.log10(r[ok]), (ea - eb)[ok], ea[ok], np.minimum(na, nb)[ok]
            nz = np.flatnonzero(d != 0)
            for k0, k1 in zip(nz[:-1], nz[1:]):
                if np.sign(d[k0]) == np.sign(d[k1]):
                    continue
                if k1 == k0 + 1:
                    w = d[k0] / (d[k0] - d[k1])
                    xs = x[k0] + w * (x[k1] - x[k0])
                    es = e[k0] + w * (e[k1] - e[k0])
                else:
                    mid = (k0 + 1 + k1 - 1) / 2
                    xs = float(np.interp(mid, np.arange(x.size), x))
                    es = float(np.interp(mid, np.arange(x.size), e))
                above, below = (a, b) if d[k1] < 0 else (b, a)
                # the runs of d's sign on either side of the crossing
                sg = np.sign(d)
                lo_run = k0
                while lo_run > 0 and sg[lo_run - 1] in (0, sg[k0]):
                    lo_run -= 1
                hi_run = k1
                while hi_run < d.size - 1 and sg[hi_run + 1] in (0, sg[k1]):
                    hi_run += 1
                side_lo, side_hi = slice(lo_run, k0 + 1), slice(k1, hi_run + 1)
                if not (np.isfinite(half[side_lo]).any() and np.isfinite(half[side_hi]).any()):
                    clear = None
                else:
                    clear = bool(np.any(np.abs(d[side_lo]) > half[side_lo])
                                 and np.any(np.abs(d[side_hi]) > half[side_hi]))
                out.append(Crossover(str(ds), above, below, float(10 ** xs), float(es),
                                     float(10 ** x[k0]), float(10 ** x[k1]), int(min(n[k0], n[k1])),
                                     clear))
    out.sort(key=lambda c: (not c.main, c.dataset, c.r_phi_scaled))
    return out
