"""``pursuit-replay info LOG``: what a mission log holds (DESIGN.md, the log contract).

Topics and message counts, the time range (in UTC, ISO 8601, where the log has a ``start_time``:
schema version 2; from the start otherwise), a summary of the configuration, the status (and the
error of a failed mission), whether the file was truncated, and the per-vehicle delivered
fractions of the sensor and command packets beside the configured β_j and α_j (paper §6.1).
"""

from __future__ import annotations

import argparse
import math
from typing import Any

from .. import schema

__all__ = ["HELP", "add_arguments", "run", "log_summary", "format_summary", "utc_text",
           "duration_text"]

HELP = "Show what a mission log holds: topics, counts, time range, configuration, status."

#: the configuration keys summarised first: the contract's required keys (the schema version is
#: printed with the file), then the noise and seeds
_SUMMARY_KEYS = tuple(k for k in schema.REQUIRED_CONFIG if k != "schema_version") + (
    "r_q",
    "q_q",
    "seeds",
    "package_version",
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("log", metavar="LOG", help="an MCAP mission log")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")


def utc_text(ns: int) -> str:
    """ISO 8601 UTC text of ``ns`` nanoseconds since the Unix epoch (``…Z``; the fraction of a
    second only where there is one, to the nanosecond)."""
    from datetime import datetime, timezone

    sec, frac = divmod(int(ns), 1_000_000_000)
    text = datetime.fromtimestamp(sec, timezone.utc).strftime("%Y-%m-%dT%H:%M:%S")
    if frac:
        text += "." + f"{frac:09d}".rstrip("0")
    return text + "Z"


def duration_text(seconds: float) -> str:
    """``seconds`` as ``S s`` and, from two minutes on, in days, hours and minutes beside it."""
    out = f"{seconds:g} s"
    if seconds >= 120:
        m = int(round(seconds / 60))
        d, rest = divmod(m, 24 * 60)
        h, mins = divmod(rest, 60)
        parts = [f"{d} d" * bool(d), f"{h} h" * bool(h), f"{mins} min" * bool(mins)]
        out += " (" + " ".join(p for p in parts if p) + ")"
    return out


def log_summary(log: Any) -> dict[str, Any]:
    """The summary of a :class:`~pursuit_replay.replay.MissionLog` as plain JSON-able data."""
    from pursuit_replay.replay import channel_statistics

    stats = channel_statistics(log)
    lo, hi = log.time_range_ns

    def clean(values: Any) -> Any:
        return [None if isinstance(v, float) and math.isnan(v) else v for v in values]

    channels = {
        name: clean(stats[name].values.tolist())
        for name in stats.data_vars
        if stats[name].dims == ("site",)
    }
    channels.update({name: int(stats[name]) for name in ("sensor_steps", "command_steps")})
    return {
        "path": str(log.path),
        "status": log.status,
        "error": log.error,
        "steps_recorded": log.steps_recorded,
        "truncated": log.truncated,
        "schema_version": log.schema_version,
        "topics": dict(log.message_counts),
        "messages": sum(log.message_counts.values()),
        "time_range_ns": [lo, hi],
        "time_range_s": [lo / 1e9, hi / 1e9],
        "duration_s": (hi - lo) / 1e9,
        # log times are start_time + mission time where the configuration has a start time
        "time_range_utc": ([utc_text(lo), utc_text(hi)]
                           if log.config.get("start_time") is not None else None),
        "config": log.config,
        "channel_statistics": channels,
    }


def _fmt(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.6g}"
    if isinstance(value, dict):
        return ", ".join(f"{k}={_fmt(v)}" for k, v in value.items())
    if isinstance(value, list):
        return "[" + ", ".join(_fmt(v) for v in value) + "]"
    return str(value)


def format_summary(summary: dict[str, Any]) -> str:
    """The summary as text for a terminal."""
    cfg = summary["config"]
    status = summary["status"]
    if summary["steps_recorded"] is not None:
        status += f" ({summary['steps_recorded']} steps recorded)"
    lines = [
        f"log          {summary['path']}",
        f"status       {status}",
    ]
    if summary["error"]:
        lines.append(f"error        {summary['error']}")
    lines.append(
        "truncated    "
        + ("yes — cut before its footer; complete messages before the cut are shown"
           if summary["truncated"] else "no")
    )
    lines.append(f"schema       version {summary['schema_version']}")
    lo, hi = summary["time_range_s"]
    if summary.get("time_range_utc"):
        a, b = summary["time_range_utc"]
        lines.append(f"time range   {a} – {b} UTC, {duration_text(hi - lo)} "
                     f"({summary['messages']} messages)")
    else:
        lines.append(f"time range   {lo:g} s – {hi:g} s ({summary['messages']} messages)")
    lines.append("configuration")
    for key in _SUMMARY_KEYS:
        if key in cfg:
            lines.append(f"  {key:20s} {_fmt(cfg[key])}")
    others = sorted(k for k in cfg if k not in _SUMMARY_KEYS and k not in ("alpha", "beta"))
    if others:
        lines.append(f"  (also: {', '.join(others)})")
    lines.append("topics")
    width = max((len(t) for t in summary["topics"]), default=0)
    for topic, count in summary["topics"].items():
        lines.append(f"  {topic:{width}s} {count:6d} messages")
    ch = summary["channel_statistics"]
    lines.append(
        f"channel      delivered fraction per vehicle (sensor: {ch['sensor_steps']} steps, "
        f"command: {ch['command_steps']} steps)"
    )
    channel = str(summary.get("config", {}).get("channel", ""))
    if channel in ("PC", "NC"):
        # α, β are the recipe's; a lossless (PC) or absent (NC) channel does not draw on them
        lines.append(f"  (channel {channel}: no packet is lost; α, β below are the recipe's, unused)")
    lines.append(f"  {'site':>4s}  {'sensor':>6s} {'β':>5s}   {'command':>7s} {'α':>5s}")

    def num(values: list | None, j: int, w: int) -> str:
        if values is None or values[j] is None:
            return f"{'–':>{w}s}"
        return f"{values[j]:{w}.2f}"

    for j in range(len(ch["sensor_delivered_fraction"])):
        lines.append(
            f"  {j:4d}  {num(ch['sensor_delivered_fraction'], j, 6)} "
            f"{num(ch.get('beta'), j, 5)}   {num(ch['command_delivered_fraction'], j, 7)} "
            f"{num(ch.get('alpha'), j, 5)}"
        )
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    import sys
    import warnings

    import orjson

    from pursuit_replay.replay import TruncatedLogWarning, open_log

    from pursuit_replay.errors import LogError

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            log = open_log(args.log)
        except LogError as exc:
            # only a channel of another encoding may be an export; look at the file again
            # after this handler has let go of the failed read
            if "has message encoding" not in str(exc):
                raise
            error = exc
        else:
            error = None
        if error is not None:
            what = _export_kind(args.log)
            if what is None:
                raise error
            raise LogError(f"{args.log}: {what}, not a mission log: open it in Foxglove (with "
                           "its .layout.json); `info` reads the mission log it came from")
    for w in caught:  # one line each, no Python warning boilerplate
        kind = "truncated" if issubclass(w.category, TruncatedLogWarning) else "warning"
        print(f"pursuit-replay info: {kind}: {w.message}", file=sys.stderr)
    summary = log_summary(log)
    if args.json:
        sys.stdout.write(
            orjson.dumps(summary, option=orjson.OPT_INDENT_2 | orjson.OPT_SERIALIZE_NUMPY).decode()
            + "\n"
        )
    else:
        print(format_summary(summary))
    return 0


def _export_kind(path: str) -> str | None:
    """``"a Foxglove export (…)"`` when the MCAP file at ``path`` carries Foxglove's protobuf
    schemas and none of the mission contract's topics; None otherwise (or unreadable)."""
    from pursuit_replay.errors import PursuitError
    from pursuit_replay.scan import scan_mcap

    try:
        sc = scan_mcap(path, topics=())
    except (PursuitError, OSError, MemoryError):  # only a hint: the read's own error stands
        return None
    foxglove = sorted({sc.schemas[c.schema_id].name for c in sc.channels.values()
                       if c.message_encoding == "protobuf" and c.schema_id in sc.schemas
                       and sc.schemas[c.schema_id].name.startswith("foxglove.")})
    ours = any(c.topic in schema.REQUIRED_TOPICS for c in sc.channels.values())
    if not foxglove or ours:
        return None
    return f"a Foxglove export ({', '.join(foxglove)} on protobuf channels)"
