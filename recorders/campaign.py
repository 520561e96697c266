"""Campaigns: recipe → scenarios → tasks → logs, the orchestration behind ``record`` and ``sweep``.

The paper's study (§6.2.2, Fig. 10) is a grid of closed-loop missions (§4.3–4.4, §6.1), one MCAP
log each. This module owns everything between a validated recipe and those logs, so that the
commands only parse arguments and show progress, and a script or a notebook can do the same in
a few lines:

* :class:`Campaign` — one recipe's task list (:func:`recorders.recipes.expand`), its
  :class:`~recorders.scenarios.ScenarioSet` (built once, from the on-disk cache), a typed cache
  of controller designs and of their encoded ``model.npz`` attachments (one per controller and
  noise level, shared by every instance), one :class:`~recorders.mission.MissionSpec` per task
  (the Rφ scaling is done here, once), and :meth:`Campaign.run_tasks`, the one call that flies a
  chunk of tasks (a sweep worker calls it): the tasks of each design advance together in the
  batched engine (:mod:`recorders.batch`), each log byte for byte the log of a mission flown
  alone;
* :func:`record_mission` — fly one mission and write its log to a temporary name in the target
  folder, renamed into place when the log is closed; never through a symlink; a write failure
  (disk full, a file-size limit) removes the partial file;
* **resume by content** (:meth:`Campaign.plan`) — a log is kept only if it is complete and its
  recorded configuration equals the task's in every field that changes a mission: dataset,
  instance, controller, channel, mission seed, α, β, Rφ/mean(|G|)², R_q, Q_q, the recipe's
  content hash (``recipe_sha256``), the hash of the models and the design (``model_sha256``, the
  SHA-256 of the ``model.npz`` attachment), package and schema version, and the campaign's
  static configuration keys (``Campaign(recipe, config=...)``, e.g. a trade-off study's point).
  Other logs are *stale* and are recorded again;
* :func:`lock_folder` — one advisory lock per output folder (``.pursuit-replay.lock``), for
  every command that writes logs there; released on any exit (the kernel drops an ``flock``
  when its process dies, so a dead process never leaves a stale lock);
* :func:`check_mission_count` — a recipe that expands to more than ``max_missions`` missions
  needs an explicit yes.

The only reading of a log's configuration and status done here is :func:`read_log_status`.

References
----------
Reed, B. & Hover, F. (2014). Oceanographic pursuit: Networked control of multiple vehicles
tracking dynamic ocean features. *Methods in Oceanography* 10, 21–43, §4.3–4.4, §6.1–6.2.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import os
import sys
import time
import traceback
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from pursuit_replay.errors import PursuitError, RecipeError, is_environment_error

from .mission import MissionResult, MissionSpec, Scenario, mission_attachments, mission_config
from .mission import run_mission as _run_mission

if TYPE_CHECKING:  # pragma: no cover
    from .controllers import ControllerDesign
    from .recipes import MissionTask, Recipe
    from .scenarios import ScenarioSet

__all__ = [
    "MissionSpec",
    "TaskOutcome",
    "OutcomeStatus",
    "LogStatus",
    "ResumePlan",
    "Campaign",
    "record_mission",
    "read_log_status",
    "recipe_sha256",
    "lock_folder",
    "check_out_dir",
    "check_mission_count",
    "LOCK_NAME",
    "PARTIAL_SUFFIX",
    "DEFAULT_MAX_MISSIONS",
    "STEPS_PER_CHUNK",
    "FolderLockedError",
]

OutcomeStatus = Literal["complete", "failed", "lost"]

#: the lock file every log-writing command holds in its output folder
LOCK_NAME = ".pursuit-replay.lock"
#: a log being written is ``.<name>.<pid>.partial`` beside its final name
PARTIAL_SUFFIX = ".partial"
#: recipes expanding to more missions than this need an explicit yes (``--yes``)
DEFAULT_MAX_MISSIONS = 20_000
#: steps per MCAP chunk in a campaign's logs: two halve the chunks, the compression frames and
#: the writes (recording ~11 % and analysis ~20 % faster, logs ~14 % smaller, measured on the
#: chained mass) at the price of the crash guarantee: a kill loses at most the last 2 steps
STEPS_PER_CHUNK = 2

class FolderLockedError(PursuitError):
    """Another process holds the output folder's lock."""


@dataclass(frozen=True)
class TaskOutcome:
    """What happened to one mission of a campaign.

    ``status`` is ``complete`` (log closed with status complete), ``failed`` (the mission raised;
    its log, if any, says why) or ``lost`` (the worker running it died before reporting).
    ``name`` is the log's file name relative to the output directory; ``worker`` names the
    process that ran it (diagnostics only: logs never depend on it).
    """

    name: str
    status: OutcomeStatus
    error: str | None = None
    seconds: float = 0.0
    #: who ran it: ``"pid:<process id>"`` (``""`` when unknown, e.g. lost)
    worker: str = ""
    #: CPU seconds the mission took in its process (wall ``seconds`` minus time not scheduled)
    cpu_s: float = 0.0
    #: RMS of p̃̂ − p̃ over time, averaged across sites, over the identification RMS (Fig. 10)
    normalised_rms: float | None = None


# --------------------------------------------------------------------------------------------
# Reading a log's configuration and status (the one place resume reads logs)


@dataclass(frozen=True)
class LogStatus:
    """A log's configuration and status, as resume needs them.

    ``error`` is set when the file could not be read as a log at all (then ``config`` is
    empty and ``status`` is ``"unreadable"``).
    """

    config: dict[str, Any]
    status: str
    truncated: bool
    steps_recorded: int | None = None
    error: str | None = None

    @property
    def complete(self) -> bool:
        return self.error is None and self.status == "complete" and not self.truncated


def read_log_status(path: str | os.PathLike[str]) -> LogStatus:
    """The configuration and status of one log, through the consumer side's one scan core.

    :func:`pursuit_replay.scan.log_status` decodes no message, checks every CRC and the
    contract's values; any file that is not a good log (a reading or contract error, an OS
    error) is an ``unreadable`` status, never an exception.
    """
    from pursuit_replay.errors import LogError
    from pursuit_replay.scan import log_status

    try:
        st = log_status(path)
    except (LogError, OSError) as exc:
        return LogStatus({}, "unreadable", False, None, f"{type(exc).__name__}: {exc}")
    return LogStatus(dict(st.config), str(st.status), bool(st.truncated), st.steps_recorded)


# --------------------------------------------------------------------------------------------
# Content hashes


#: recipe fields that choose *which* missions run, or describe the recipe, not how a mission
#: runs: left out of :func:`recipe_sha256` (the tasks' own values are compared one by one), so
#: adding a controller, a noise level or an instance keeps the logs already recorded
_SELECTION_FIELDS = ("origin", "description", "controllers", "seed")


def recipe_sha256(recipe: Recipe) -> str:
    """SHA-256 (hex) of a recipe's content that shapes its missions.

    Everything in :meth:`Recipe.to_dict` except where the recipe came from, its description,
    its controller list, its noise levels, its held-out instances and its base seed (each
    mission's controller, noise level, instance and seed are compared on their own).
    """
    d = recipe.to_dict()
    for k in _SELECTION_FIELDS:
        d.pop(k, None)
    # an absent heterogeneous fleet leaves the hash of every ordinary recipe as it was
    d["noise"] = {k: v for k, v in d["noise"].items()
                  if k != "r_phi_scaled" and not (k == "r_phi_multipliers" and v is None)}
    d["split"] = {k: v for k, v in d["split"].items() if k != "simulation"}
    blob = json.dumps(d, sort_keys=True, default=str, allow_nan=True).encode()
    return hashlib.sha256(blob).hexdigest()


# --------------------------------------------------------------------------------------------
# Paths: never through a symlink, never outside the output folder


def check_out_dir(out: str | os.PathLike[str]) -> Path:
    """The output folder, created if need be; refuses a path that is a file (or a dangling
    symlink) before any work is done."""
    p = Path(out)
    if p.exists() and not p.is_dir():
        raise RecipeError(f"--out {p}: is a file, not a folder; give a folder for the logs")
    if p.is_symlink() and not p.exists():
        raise RecipeError(f"--out {p}: is a dangling symlink; give a folder for the logs")
    p.mkdir(parents=True, exist_ok=True)
    return p


def _safe_target(out: Path, relative: str) -> Path:
    """``out / relative`` with its folders created; refuses a symlink or a non-folder on the
    way (a planted link must never redirect a log outside ``out``)."""
    parts = Path(relative).parts
    if not parts or Path(relative).is_absolute() or ".." in parts:
        raise PursuitError(f"{relative!r}: not a relative log path")
    here = out
    for name in parts[:-1]:
        here = here / name
        if here.is_symlink():
            raise PursuitError(f"{here}: is a symlink; refusing to write a log through it")
        if here.exists() and not here.is_dir():
            raise PursuitError(f"{here}: is a file where a folder of logs belongs")
        here.mkdir(exist_ok=True)
    return here / parts[-1]


def _partial_name(path: Path) -> Path:
    return path.with_name(f".{path.name}.{os.getpid()}{PARTIAL_SUFFIX}")


# --------------------------------------------------------------------------------------------
# One mission


def record_mission(
    scenario: Scenario,
    design: ControllerDesign,
    spec: MissionSpec,
    out: str | os.PathLike[str],
    *,
    attachment: bytes | None = None,
    record_field: bool = False,
    extra_config: dict[str, Any] | None = None,
) -> MissionResult:
    """Fly one mission and record it to the log file ``out``.

    The log is written to ``.<name>.<pid>.partial`` beside ``out`` (created exclusively, never
    through a symlink) and renamed to ``out`` once closed, so ``out`` is either absent, an
    older log, or a finished one. A mission that raises leaves a closed log with status
    ``failed`` and the error text at ``out``, and the exception propagates; a write failure
    (disk full, a file-size limit) removes the partial file instead.

    Parameters
    ----------
    scenario, design, spec
        As :func:`recorders.mission.run_mission`.
    out : path
        The ``.mcap`` file to write; its folder must exist.
    attachment : bytes, optional
        The encoded ``model.npz`` (:func:`recorders.recorder.npz_bytes`), when the caller shares
        one encoding between missions of a design; by default it is built here.
    record_field : bool
        Also write ``/field`` when the scenario has a snapshot.
    extra_config : dict, optional
        Keys added to the mission configuration (a campaign adds its content hashes).
    """
    from pursuit_replay import schema

    from .recorder import MissionRecorder, npz_bytes

    target = Path(out)
    if attachment is None:
        arrays = mission_attachments(scenario, design, spec)[schema.MODEL_ATTACHMENT]
        attachment = npz_bytes(schema.MODEL_ATTACHMENT, arrays)
    config = mission_config(scenario, design, spec)
    if extra_config:
        config.update(extra_config)
    want_field = bool(record_field and scenario.field_snapshot is not None)
    tmp = _partial_name(target)
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0), 0o644)
    os.close(fd)
    try:
        with MissionRecorder(tmp, config, attachments={schema.MODEL_ATTACHMENT: attachment},
                             field_topic=want_field, flush_every=STEPS_PER_CHUNK) as rec:
            result = _run_mission(scenario, design, spec, rec, record_field=want_field)
    except BaseException as exc:
        if is_environment_error(exc) or isinstance(exc, KeyboardInterrupt) or not tmp.is_file():
            with contextlib.suppress(OSError):
                tmp.unlink()
        else:  # a closed log that says why the mission failed
            os.replace(tmp, target)
        raise
    os.replace(tmp, target)
    return result


# --------------------------------------------------------------------------------------------
# Resume


@dataclass(frozen=True)
class ResumePlan:
    """Which tasks of a campaign need recording in an output folder.

    ``todo`` are the tasks to record, in order: ``missing`` have no log, ``unfinished`` have a
    log that is unreadable, truncated, failed or incomplete, ``stale`` have a complete log of
    another configuration (``reasons`` says which field differs, per log name). ``kept`` is the
    number of complete, matching logs left untouched.
    """

    todo: tuple[Any, ...]
    kept: int
    missing: int
    unfinished: int
    stale: int
    reasons: dict[str, str] = field(default_factory=dict, repr=False)

    def summary(self) -> str:
        parts = [f"{self.kept} complete logs kept"]
        if self.stale:
            parts.append(f"{self.stale} stale (configuration changed) to rerecord")
        if self.unfinished:
            parts.append(f"{self.unfinished} unfinished to rerecord")
        return ", ".join(parts)


def _same_number(a: Any, b: Any) -> bool:
    return (isinstance(a, (int, float)) and not isinstance(a, bool)
            and isinstance(b, (int, float)) and float(a) == float(b))


def _same_vector(a: Any, b: Sequence[float]) -> bool:
    return (isinstance(a, list) and len(a) == len(b)
            and all(_same_number(x, y) for x, y in zip(a, b)))


# --------------------------------------------------------------------------------------------
# The campaign


class Campaign:
    """One recipe's missions: tasks, scenarios, designs, specs, logs.

    Parameters
    ----------
    recipe : Recipe
        A validated recipe (:func:`recorders.recipes.load_recipe`, ``parse_recipe``, or
        :func:`recorders.recipes.apply_overrides` of one).
    use_cache : bool
        Read and write the on-disk scenario cache.
    progress : bool
        Say what is being built on stderr.
    ensemble : optional
        An ensemble in memory to use instead of the recipe's ``[dataset]``
        (see :func:`recorders.scenarios.build_scenarios`).
    scenarios : ScenarioSet, optional
        An already built scenario set of this recipe.
    config : mapping, optional
        Static keys added to every log's configuration (JSON-able values; a study's point, for
        instance), and compared like the others when resuming: a log whose value differs is
        stale. They may not replace the content hashes.

    Examples
    --------
    >>> c = Campaign(load_recipe("demo"))                      # doctest: +SKIP
    >>> outcomes = c.run_tasks(c.tasks, "logs")                # doctest: +SKIP
    """

    def __init__(
        self,
        recipe: Recipe,
        *,
        use_cache: bool = True,
        progress: bool = False,
        ensemble: Any = None,
        scenarios: ScenarioSet | None = None,
        config: Mapping[str, Any] | None = None,
    ) -> None:
        from . import recipes as _recipes

        if not isinstance(recipe, _recipes.Recipe):
            raise RecipeError(f"Campaign takes a Recipe, got {type(recipe).__name__}; load one "
                              "with recorders.load_recipe")
        static = dict(config or {})
        clash = sorted(set(static) & {"recipe_sha256", "model_sha256"})
        if clash:
            raise RecipeError(f"Campaign config may not set {', '.join(clash)}")
        try:  # as the log will hold them (and as resume reads them back)
            self.static_config: dict[str, Any] = json.loads(json.dumps(static, allow_nan=False))
        except (TypeError, ValueError) as exc:
            raise RecipeError(f"Campaign config must be JSON-able: {exc}") from None
        self.recipe = recipe
        self._tasks: tuple[MissionTask, ...] | None = None
        self.recipe_sha256 = recipe_sha256(recipe)
        self._use_cache = bool(use_cache)
        self._progress = bool(progress)
        self._ensemble = ensemble
        self._sset: ScenarioSet | None = scenarios
        self._scenarios: dict[int, Scenario] = {}
        self._designs: dict[tuple[str, float], ControllerDesign] = {}
        self._attachments: dict[tuple[str, float], tuple[bytes, str]] = {}
        self._origin: dict[str, Any] | None = None

    @property
    def tasks(self) -> tuple[MissionTask, ...]:
        """Every mission of the recipe (:func:`recorders.recipes.expand`), made on first use."""
        if self._tasks is None:
            from . import recipes as _recipes

            self._tasks = tuple(_recipes.expand(self.recipe))
        return self._tasks

    # -- building ------------------------------------------------------------------------------
    def scenario_set(self, instances: Sequence[int] | None = None) -> ScenarioSet:
        """The recipe's scenario set, built on first use (truth of ``instances`` computed now)."""
        if self._sset is None:
            from .scenarios import build_scenarios

            self._sset = build_scenarios(
                self.recipe, instances=() if instances is None else tuple(instances),
                progress=self._progress, use_cache=self._use_cache, ensemble=self._ensemble,
            )
        elif instances:
            for k in instances:
                self._sset.truth(k)
        return self._sset

    def scenario(self, instance: int) -> Scenario:
        """The :class:`~recorders.mission.Scenario` of a held-out instance (made once)."""
        sc = self._scenarios.get(int(instance))
        if sc is None:
            sc = self._scenarios[int(instance)] = self.scenario_set().scenario(int(instance))
        return sc

    def spec(self, task: MissionTask) -> MissionSpec:
        """The task's :class:`~recorders.mission.MissionSpec`: Rφ = Rφ/mean(|G|)² · mean(|G|)²."""
        r = self.recipe
        return MissionSpec(
            channel=task.channel,  # type: ignore[arg-type]
            alpha=r.channel.alpha,
            beta=r.channel.beta,
            r_phi=self.scenario_set().r_phi(task.r_phi_scaled),
            r_phi_scaled=float(task.r_phi_scaled),
            r_q=r.noise.r_q,
            q_q=r.noise.q_q,
            seed=task.seed,
            burst_length=r.channel.burst_length,
            r_phi_multipliers=r.noise.r_phi_multipliers,
        )

    def design(self, controller: str, r_phi_scaled: float) -> ControllerDesign:
        """The controller's design at this noise level (made once per campaign)."""
        key = (str(controller), float(r_phi_scaled))
        d = self._designs.get(key)
        if d is None:
            from .controllers import design_controller
            from .vehicles import integrator_vehicle

            r = self.recipe
            sset = self.scenario_set()
            r_phi: Any = sset.r_phi(r_phi_scaled)
            if r.noise.r_phi_multipliers is not None:  # R_φ = diag(r_φ · m_j)
                import numpy as np

                r_phi = r_phi * np.asarray(r.noise.r_phi_multipliers, float)
            d = self._designs[key] = design_controller(
                controller,  # type: ignore[arg-type]
                model=sset.model,
                local_model=sset.local_model,
                exact=sset.exact,
                G=sset.G,
                r_phi=r_phi,
                r_q=r.noise.r_q,
                q_q=r.noise.q_q,
                alpha=list(r.channel.alpha),
                beta=list(r.channel.beta),
                vehicles=integrator_vehicle(q_q=r.noise.q_q, r_q=r.noise.r_q,
                                            umax=r.vehicle_u_max),
            )
        return d

    def attachment(self, task: MissionTask) -> tuple[bytes, str]:
        """The task's encoded ``model.npz`` and its SHA-256 (one per design, shared)."""
        key = (task.controller, float(task.r_phi_scaled))
        cached = self._attachments.get(key)
        if cached is None:
            from pursuit_replay import schema

            from .recorder import npz_bytes

            arrays = mission_attachments(self.scenario(task.instance), self.design(*key),
                                         self.spec(task))[schema.MODEL_ATTACHMENT]
            blob = npz_bytes(schema.MODEL_ATTACHMENT, arrays)
            cached = self._attachments[key] = (blob, hashlib.sha256(blob).hexdigest())
        return cached

    def extra_config(self, task: MissionTask) -> dict[str, Any]:
        """The campaign's content keys of a task's configuration record, and the mission's
        real time origin and geo-reference (the same for every task of the recipe)."""
        return {"recipe_sha256": self.recipe_sha256, "model_sha256": self.attachment(task)[1],
                **self._origin_config(task), **self.static_config}

    def _origin_config(self, task: MissionTask) -> dict[str, Any]:
        """``start_time``/``time_unit_s`` (log times) and ``geo_origin``: from the recipe, else
        from the ensemble file (:func:`recorders.recipes.mission_time_origin`)."""
        if self._origin is None:
            from .recipes import mission_geo_origin, mission_time_origin

            sset = self.scenario_set()
            attrs = sset.origin_attrs
            ys = sset.grid_y
            origin = dict(mission_time_origin(self.recipe, attrs))
            origin.update(mission_geo_origin(
                self.recipe, attrs, length_units=sset.length_units,
                extent_y=None if ys is None else float(ys[-1] - ys[0])))
            self._origin = origin
        return self._origin

    @property
    def n_clamped(self) -> int:
        """Vehicle positions measured at the model grid's edge, over the missions flown."""
        return sum(int(getattr(sc.measure, "n_clamped", 0)) for sc in self._scenarios.values())

    # -- flying ------------------------------------------------------------------------------
    def record(self, task: MissionTask, out_dir: str | os.PathLike[str]) -> tuple[Path, MissionResult]:
        """Fly one task and record it to ``out_dir / task.filename``; the path and the result."""
        path = _safe_target(check_out_dir(out_dir), task.filename)
        blob, _ = self.attachment(task)
        result = record_mission(
            self.scenario(task.instance), self.design(task.controller, task.r_phi_scaled),
            self.spec(task), path, attachment=blob, record_field=self.recipe.record_field,
            extra_config=self.extra_config(task),
        )
        return path, result

    def run_tasks(
        self,
        tasks: Sequence[MissionTask],
        out_dir: str | os.PathLike[str],
        *,
        batch_size: int | None = None,
    ) -> list[TaskOutcome]:
        """Record every task (a sweep chunk: one controller at one or more noise levels,
        typically); one outcome per task.

        The tasks are ordered by design (controller and noise level, each designed once) and
        flown by the batched engine (:func:`recorders.batch.record_batch`: ``batch_size``
        missions advance together, several designs in one batch sharing its mission loop and
        recorder; ``None`` picks it from a memory budget,
        :func:`recorders.batch.batch_size_for`) with its batched arithmetic: every log holds
        what :meth:`record` writes (configuration, attachment, status, messages), its numbers
        to round-off, and is the same bytes whatever the batch size and worker count. Each log is written to its temporary
        name and renamed into place, as :func:`record_mission` does. A batch that raises is flown again mission by mission, so
        a mission that raises is reported ``failed`` (its log says why) and never stops the
        others; a failure of the environment (disk full, a file-size limit) stops the chunk,
        removes its partial files and propagates.
        """
        out = check_out_dir(out_dir)
        tasks = list(tasks)
        outcomes: list[TaskOutcome | None] = [None] * len(tasks)
        groups: dict[tuple[str, float], list[int]] = {}
        for i, task in enumerate(tasks):
            groups.setdefault((task.controller, float(task.r_phi_scaled)), []).append(i)
        designs: dict[tuple[str, float], Any] = {}
        for key, members in groups.items():
            try:
                designs[key] = (self.design(*key), self.attachment(tasks[members[0]])[0])
            except Exception as exc:  # noqa: BLE001 - no design: its tasks fail alike, alone
                if is_environment_error(exc):
                    raise
                for i in members:
                    outcomes[i] = self._run_one(tasks[i], out)
        # one batch for the chunk, its missions in runs of one design (one recipe's designs
        # share its vehicles, as record_batch requires)
        order = [i for key, members in groups.items() if key in designs for i in members]
        if order:
            for i, o in zip(order, self._run_batched([tasks[i] for i in order], out,
                                                     batch_size, designs)):
                outcomes[i] = o
        return outcomes  # type: ignore[return-value]

    def _run_batched(
        self, tasks: list[MissionTask], out: Path, batch_size: int | None,
        designs: dict[tuple[str, float], tuple[Any, bytes]],
    ) -> list[TaskOutcome]:
        """Fly tasks with :func:`recorders.batch.record_batch` (see :meth:`run_tasks`;
        ``designs``: each task's design and model attachment by (controller, noise level)); a
        task that cannot even be set up (its scenario, its spec) is flown alone by
        :meth:`_run_one`, which reports it."""
        from pursuit_replay import schema

        from .batch import BatchMission, record_batch

        who = f"pid:{os.getpid()}"
        t0, c0 = time.perf_counter(), time.process_time()
        outcomes: dict[int, TaskOutcome] = {}
        ready: list[tuple[int, MissionTask, Path, Path]] = []
        missions: list[BatchMission] = []
        flown: list[tuple[Any, dict[str, bytes]]] = []  # each mission's design and attachment
        try:
            for i, task in enumerate(tasks):
                design, blob = designs[(task.controller, float(task.r_phi_scaled))]
                try:
                    target = _safe_target(out, task.filename)
                    scenario = self.scenario(task.instance)
                    spec = self.spec(task)
                    config = mission_config(scenario, design, spec)
                    config.update(self.extra_config(task))
                except Exception as exc:  # noqa: BLE001 - reported per task
                    if is_environment_error(exc):
                        raise
                    outcomes[i] = self._failed(task, exc, who)
                    continue
                tmp = _partial_name(target)
                fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL
                             | getattr(os, "O_NOFOLLOW", 0), 0o644)
                os.close(fd)
                ready.append((i, task, target, tmp))
                missions.append(BatchMission(scenario, spec, tmp, config))
                flown.append((design, {schema.MODEL_ATTACHMENT: blob}))
            results = record_batch(
                missions, [d for d, _ in flown], attachments=[a for _, a in flown],
                record_field=self.recipe.record_field, batch_size=batch_size,
                flush_every=STEPS_PER_CHUNK, keep_results=True, error_text=_failure_text,
            ) if missions else []
        except BaseException as exc:
            for *_, tmp in ready:
                with contextlib.suppress(OSError):
                    tmp.unlink()
            if isinstance(exc, Exception) and not is_environment_error(exc):
                # the batch could not start (a check before any mission flew): one by one
                return [outcomes[i] if i in outcomes else self._run_one(t, out)
                        for i, t in enumerate(tasks)]
            raise
        n = max(1, len(ready))
        wall, cpu = (time.perf_counter() - t0) / n, (time.process_time() - c0) / n
        ident = self.scenario_set().identification_rms
        for (i, task, target, tmp), res in zip(ready, results):
            if res.status == "complete":
                os.replace(tmp, target)
                rms = res.result.estimation_rms / ident if res.result is not None else None
                outcomes[i] = TaskOutcome(task.filename, "complete", None, wall, who, cpu, rms)
            else:
                if tmp.is_file():  # a closed log that says why the mission failed
                    os.replace(tmp, target)
                outcomes[i] = TaskOutcome(task.filename, "failed", res.error, wall, who, cpu)
        return [outcomes[i] for i in range(len(tasks))]

    def _run_one(self, task: MissionTask, out: Path) -> TaskOutcome:
        """One task through :meth:`record` (:func:`record_mission`), reported as an outcome."""
        who = f"pid:{os.getpid()}"
        t0, c0 = time.perf_counter(), time.process_time()
        try:
            _, result = self.record(task, out)
        except Exception as exc:  # noqa: BLE001 - reported per task; its log says why
            if is_environment_error(exc):
                raise
            return self._failed(task, exc, who, t0, c0)
        return TaskOutcome(task.filename, "complete", None, time.perf_counter() - t0, who,
                           time.process_time() - c0,
                           result.estimation_rms / self.scenario_set().identification_rms)

    @staticmethod
    def _failed(task: MissionTask, exc: BaseException, who: str, t0: float | None = None,
                c0: float | None = None) -> TaskOutcome:
        wall = 0.0 if t0 is None else time.perf_counter() - t0
        cpu = 0.0 if c0 is None else time.process_time() - c0
        return TaskOutcome(task.filename, "failed", _failure_text(exc), wall, who, cpu)

    # -- resume ------------------------------------------------------------------------------
    def _static_mismatch(self, task: MissionTask, cfg: dict[str, Any]) -> str | None:
        """The first configuration field that differs from the task's, without designing."""
        from pursuit_replay import __version__, schema

        from .channels import probability_vector

        r = self.recipe
        n = r.n_sites
        seeds = cfg.get("seeds")
        checks: tuple[tuple[str, bool], ...] = (
            ("schema_version", cfg.get("schema_version") == schema.SCHEMA_VERSION),
            ("package_version", cfg.get("package_version") == __version__),
            ("dataset", cfg.get("dataset") == task.dataset),
            ("instance", cfg.get("instance") == task.instance
             and not isinstance(cfg.get("instance"), bool)),
            ("controller", cfg.get("controller") == task.controller),
            ("channel", cfg.get("channel") == task.channel),
            ("seeds", isinstance(seeds, dict) and seeds.get("mission") == task.seed),
            ("r_phi_scaled", _same_number(cfg.get("r_phi_scaled"), task.r_phi_scaled)),
            ("r_q", _same_number(cfg.get("r_q"), r.noise.r_q)),
            ("q_q", _same_number(cfg.get("q_q"), r.noise.q_q)),
            ("alpha", _same_vector(cfg.get("alpha"),
                                   [float(v) for v in probability_vector("alpha", r.channel.alpha, n)])),
            ("beta", _same_vector(cfg.get("beta"),
                                  [float(v) for v in probability_vector("beta", r.channel.beta, n)])),
            ("recipe_sha256", cfg.get("recipe_sha256") == self.recipe_sha256),
            *((k, k in cfg and cfg[k] == v) for k, v in self.static_config.items()),
        )
        for name, ok in checks:
            if not ok:
                return name
        return None

    def plan(
        self,
        out_dir: str | os.PathLike[str],
        tasks: Sequence[MissionTask] | None = None,
        *,
        progress: bool = False,
    ) -> ResumePlan:
        """Which ``tasks`` (default: all) need recording in ``out_dir``: resume by content.

        A log is kept only if it is complete and its configuration equals the task's in every
        field listed in the module docstring. Checking ``model_sha256`` needs the task's
        design, so the scenario set is built and each design made once when some log passes
        the other checks.
        """
        out = Path(out_dir)
        tasks = list(self.tasks if tasks is None else tasks)
        iterator: Any = tasks
        if progress and len(tasks) > 200:
            from tqdm import tqdm

            iterator = tqdm(tasks, desc="checking logs", unit="log", file=sys.stderr, leave=False)
        verdict: dict[int, str] = {}
        reasons: dict[str, str] = {}
        candidates: list[tuple[int, MissionTask, dict[str, Any]]] = []
        for i, t in enumerate(iterator):
            p = out / t.filename
            if p.is_symlink() or not p.is_file():
                verdict[i] = "missing"
                continue
            st = read_log_status(p)
            if not st.complete:
                verdict[i] = "unfinished"
                continue
            why = self._static_mismatch(t, st.config)
            if why is not None:
                verdict[i] = "stale"
                reasons[t.filename] = why
                continue
            candidates.append((i, t, st.config))
        for i, t, cfg in candidates:
            if cfg.get("model_sha256") != self.attachment(t)[1]:
                verdict[i] = "stale"
                reasons[t.filename] = "model_sha256"
            else:
                verdict[i] = "kept"
        todo = tuple(t for i, t in enumerate(tasks) if verdict[i] != "kept")
        count = {v: sum(1 for x in verdict.values() if x == v)
                 for v in ("kept", "missing", "unfinished", "stale")}
        return ResumePlan(todo, count["kept"], count["missing"], count["unfinished"],
                          count["stale"], reasons)


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0] if text else ''}".strip()


def _failure_text(exc: BaseException) -> str:
    """A failed task's error as one line plus the innermost frame, for the report."""
    tb = traceback.extract_tb(exc.__traceback__)
    where = f" (at {Path(tb[-1].filename).name}:{tb[-1].lineno})" if tb else ""
    return _one_line(exc) + where


# --------------------------------------------------------------------------------------------
# Guards: one writer per folder, bounded work


@contextlib.contextmanager
def lock_folder(out: str | os.PathLike[str], *, command: str = "pursuit-replay") -> Iterator[None]:
    """Hold the exclusive lock of an output folder while logs are written into it.

    An advisory ``flock`` on ``out/.pursuit-replay.lock`` (never followed through a symlink),
    released when the block ends or the process dies, so a lock left by a dead process is never
    in the way. Leftover ``.partial`` files of dead runs are removed once the lock is held.
    Where ``fcntl`` does not exist (Windows) there is no lock.

    Raises
    ------
    FolderLockedError
        Another live process holds the lock; the message names it.
    """
    folder = check_out_dir(out)
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not POSIX
        yield
        return
    path = folder / LOCK_NAME
    flags = os.O_RDWR | os.O_CREAT | getattr(os, "O_NOFOLLOW", 0)
    try:
        fd = os.open(path, flags, 0o644)
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            raise PursuitError(f"{path}: is a symlink; refusing to use it as the lock") from None
        raise
    with os.fdopen(fd, "r+") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            f.seek(0)
            holder = f.read().strip() or "another process"
            raise FolderLockedError(
                f"{folder}: another pursuit-replay run ({holder}) is writing to this folder; "
                "wait for it to end, or use another --out folder"
            ) from None
        f.seek(0)
        f.truncate()
        f.write(f"{command}, pid {os.getpid()}\n")
        f.flush()
        for stale in folder.rglob(f".*{PARTIAL_SUFFIX}"):
            if stale.is_file() and not stale.is_symlink():
                with contextlib.suppress(OSError):
                    stale.unlink()
        try:
            yield
        finally:
            f.seek(0)
            f.truncate()
            fcntl.flock(f, fcntl.LOCK_UN)


def check_mission_count(
    n: int, *, max_missions: int | None = DEFAULT_MAX_MISSIONS, yes: bool = False,
    interactive: bool | None = None, what: str = "the recipe",
) -> None:
    """Refuse (or ask for) a campaign of more than ``max_missions`` missions.

    With ``yes`` or ``max_missions=None`` anything goes. Otherwise an interactive terminal is
    asked to confirm; a non-interactive run is refused with the count and the way out.
    """
    if yes or max_missions is None or n <= max_missions:
        return
    if interactive is None:
        interactive = sys.stdin.isatty() and sys.stderr.isatty()
    text = (f"{what} expands to {n:,} missions (more than {max_missions:,}); "
            "pass --yes to run them all, or use fewer noise levels, controllers or --instances")
    if not interactive:
        raise RecipeError(text)
    print(f"pursuit-replay: {what} expands to {n:,} missions. Run them all? [y/N] ",
          end="", file=sys.stderr, flush=True)
    answer = sys.stdin.readline().strip().lower()
    if answer not in ("y", "yes"):
        raise RecipeError(text)
