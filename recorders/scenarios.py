"""From a recipe to mission scenarios: ensemble → references → projection → identification (§6).

:func:`build_scenarios` turns a validated :class:`~recorders.recipes.Recipe` into a
:class:`ScenarioSet`: it builds (or loads) the ensemble, computes the reference frontal points
p̄_j(t), ḡn_j(t), G_j(t) over the *identification* members only (§3.1), projects those members
(Algorithm 1), leaves out the outlier realizations (P5), identifies the coupled innovations model
and the local second-order models (§4.2), and computes the two numbers every log carries for
Fig. 10: ``identification_rms`` — the RMS over time of p̃ on the identification members,
averaged over sites and members (the normaliser of the estimation error) — and mean(|G|) (the
scale of the noise axis, Rφ/mean(|G|)²).

:meth:`ScenarioSet.scenario` then gives, for one *held-out* instance k, the
:class:`recorders.mission.Scenario` the mission loop consumes: the ground-truth FPs from the
same omniscient projector applied to φ_k (§6.2.2) and the measurement function φ_k(t, q):

* field datasets — bilinear interpolation of φ_k at step t on the regular model grid at the
  vehicles' actual positions (nonlinear, as at sea). A position outside the grid is clamped to
  the grid's edge and counted in ``measure.n_clamped``;
* the chained mass — its field rendition, the linear ramp φ = Φ + G_j ((q − p̄_j)·ḡn_j − p̃_k,j)
  across site j's line (§5.1), i.e. exactly Φ + G_j (q̃_j − p̃_k,j), with p̄_j = (x_j, 0),
  ḡn_j = (0, 1) and the true gradients G_j; its FPs come from the ideal projector.

The expensive part (projection and identification, and each held-out instance's truth FPs) is
cached on disk as ``.npz`` files (``allow_pickle=False``) in ``$PURSUIT_REPLAY_CACHE`` (default
``~/.cache/pursuit_replay``) under ``scenarios/``, keyed by a SHA-256 of the recipe's relevant
parameters, so a sweep's workers and later runs reuse it. For field datasets each held-out
member's field is cached too, as a raw ``.npy`` that missions read through a memory map; a set
built when all of that is cached does not load the ensemble at all until something asks for
:attr:`ScenarioSet.source` (a sweep's parent and workers then start in milliseconds instead of
the seconds an ensemble takes to load or generate).

References
----------
B. Reed and F. Hover, "Oceanographic pursuit: Networked control of multiple vehicles tracking
dynamic ocean features", Methods in Oceanography 10 (2014) 21–43, §3.1, §4.2, §5, §6.2.2.
"""

from __future__ import annotations

import dataclasses
import hashlib
import inspect
import json
import os
import sys
import tempfile
import zipfile
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from pursuit_replay.errors import EnsembleError, RecipeError

from .recipes import Recipe

if TYPE_CHECKING:  # pragma: no cover
    from .identification import StochasticModel
    from .mission import Scenario

__all__ = [
    "CACHE_VERSION",
    "FIELD_SNAPSHOT_MAX_POINTS",
    "ScenarioSet",
    "BilinearField",
    "ChainedMassField",
    "build_scenarios",
    "cache_dir",
    "scenario_key",
    "source_key",
    "identification_rms",
]

#: Bump when what the cache holds, or how it is computed here, changes.
CACHE_VERSION = 1
#: /field snapshots are decimated to at most this many grid points (≈ 64 × 128).
FIELD_SNAPSHOT_MAX_POINTS = 64 * 128


# ------------------------------------------------------------------------------------------
# Measurement functions
# ------------------------------------------------------------------------------------------


class BilinearField:
    """φ_k(t, q): bilinear interpolation of one member's field on its regular grid.

    Parameters
    ----------
    x, y
        Grid coordinates, strictly monotonic (either direction).
    phi
        Array ``(T, ny, nx)``, kept in its own floating type and not copied when it already is
        a contiguous float32 or float64 array (a held-out member of an in-memory ensemble is
        a view of it): the interpolation itself is computed in float64 (float32 values are
        promoted exactly), so the numbers are those of ``phi.astype(float64)``.

    Notes
    -----
    With i, j such that x_i ≤ q_x ≤ x_{i+1}, y_j ≤ q_y ≤ y_{j+1}, s = (q_x − x_i)/(x_{i+1} − x_i)
    and r = (q_y − y_j)/(y_{j+1} − y_j),
    φ(q) = (1−r)[(1−s) φ_{j,i} + s φ_{j,i+1}] + r[(1−s) φ_{j+1,i} + s φ_{j+1,i+1}],
    the same as ``scipy.interpolate.RegularGridInterpolator(method="linear")``. Positions
    outside the grid are clamped to its edge; ``n_clamped`` counts them (vehicle-steps).
    """

    def __init__(self, x: np.ndarray, y: np.ndarray, phi: np.ndarray) -> None:
        x = np.asarray(x, float)
        y = np.asarray(y, float)
        phi = np.asarray(phi)
        if phi.dtype != np.float32 and phi.dtype != np.float64:
            phi = phi.astype(float)
        if phi.ndim != 3 or phi.shape[1:] != (y.size, x.size):
            raise EnsembleError(
                f"field of shape {phi.shape} does not match the grid (ny={y.size}, nx={x.size})"
            )
        if x.size < 2 or y.size < 2:
            raise EnsembleError("bilinear interpolation needs at least 2 grid points along x and y")
        if x[0] > x[-1]:
            x, phi = x[::-1], phi[:, :, ::-1]
        if y[0] > y[-1]:
            y, phi = y[::-1], phi[:, ::-1, :]
        if np.any(np.diff(x) <= 0) or np.any(np.diff(y) <= 0):
            raise EnsembleError("grid coordinates x and y must be strictly monotonic")
        self.x = x
        self.y = y
        self.phi = np.ascontiguousarray(phi)
        self.n_clamped = 0

    def __call__(self, t: int, positions: np.ndarray) -> np.ndarray:
        q = np.asarray(positions, float)
        qx = q[..., 0]
        qy = q[..., 1]
        x, y = self.x, self.y
        cx = np.clip(qx, x[0], x[-1])
        cy = np.clip(qy, y[0], y[-1])
        self.n_clamped += int(np.count_nonzero((cx != qx) | (cy != qy)))
        i = np.clip(np.searchsorted(x, cx, side="right") - 1, 0, x.size - 2)
        j = np.clip(np.searchsorted(y, cy, side="right") - 1, 0, y.size - 2)
        s = (cx - x[i]) / (x[i + 1] - x[i])
        r = (cy - y[j]) / (y[j + 1] - y[j])
        f = self.phi[int(t)]
        return (1.0 - r) * ((1.0 - s) * f[j, i] + s * f[j, i + 1]) + r * (
            (1.0 - s) * f[j + 1, i] + s * f[j + 1, i + 1]
        )


class ChainedMassField:
    """φ_k(t, q) of the chained mass's field rendition: Φ + G_j ((q_j − p̄_j)·ḡn_j − p̃_k,j(t)).

    ``positions`` must hold one row per site, in site order (the vehicles' positions).
    """

    def __init__(
        self, level: float, G: np.ndarray, p_bar: np.ndarray, g_n: np.ndarray,
        p_tilde: np.ndarray,
    ) -> None:
        self.level = float(level)
        self.G = np.asarray(G, float)          # (T, N)
        self.p_bar = np.asarray(p_bar, float)  # (T, N, 2)
        self.g_n = np.asarray(g_n, float)      # (T, N, 2)
        self.p_tilde = np.asarray(p_tilde, float)  # (T, N)
        self.n_clamped = 0

    def __call__(self, t: int, positions: np.ndarray) -> np.ndarray:
        t = int(t)
        q = np.asarray(positions, float)
        q_tilde = ((q - self.p_bar[t]) * self.g_n[t]).sum(axis=-1)
        return self.level + self.G[t] * (q_tilde - self.p_tilde[t])


def _stride(ny: int, nx: int, max_points: int = FIELD_SNAPSHOT_MAX_POINTS) -> int:
    s = 1
    while -(-ny // s) * -(-nx // s) > max_points:
        s += 1
    return s


class _Snapshot:
    """field_snapshot(t) -> (x, y, phi2d) of a member, decimated to ≤ ~64×128 points."""

    def __init__(self, x: np.ndarray, y: np.ndarray, phi: np.ndarray) -> None:
        s = _stride(len(y), len(x))
        self.x = np.asarray(x, float)[::s]
        self.y = np.asarray(y, float)[::s]
        self.phi = np.asarray(phi, float)[:, ::s, ::s]

    def __call__(self, t: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self.x, self.y, self.phi[int(t)]


# ------------------------------------------------------------------------------------------
# Statistics
# ------------------------------------------------------------------------------------------


def identification_rms(p_tilde: np.ndarray) -> float:
    """RMS over time of p̃, averaged over sites and members: mean_{i,j} √(mean_t p̃_ij(t)²).

    This is the normaliser of Fig. 10 ("normalized by the same statistic on the perturbations
    used for system identification", §6.2.2). ``p_tilde`` is ``(member, time, site)``.
    """
    a = np.asarray(p_tilde, float)
    if a.ndim != 3:
        raise ValueError(f"p_tilde must be (member, time, site), got shape {a.shape}")
    return float(np.mean(np.sqrt(np.nanmean(a**2, axis=1))))


# ------------------------------------------------------------------------------------------
# Cache
# ------------------------------------------------------------------------------------------


def cache_dir() -> Path:
    """``$PURSUIT_REPLAY_CACHE/scenarios`` (default ``~/.cache/pursuit_replay/scenarios``)."""
    root = os.environ.get("PURSUIT_REPLAY_CACHE")
    base = Path(root).expanduser() if root else Path.home() / ".cache" / "pursuit_replay"
    return base / "scenarios"


def _file_identity(path: str) -> dict[str, Any]:
    p = Path(path)
    if p.is_dir():  # a Zarr store: its metadata files and sizes
        entries = sorted(
            (str(f.relative_to(p)), f.stat().st_size, f.stat().st_mtime_ns)
            for f in p.rglob("*") if f.is_file()
        )
        digest = hashlib.sha256(json.dumps(entries).encode()).hexdigest()
        return {"path": str(p), "tree": digest}
    st = p.stat()
    return {"path": str(p), "size": st.st_size, "mtime_ns": st.st_mtime_ns}


def _ensemble_digest(ens: Any) -> str:
    """SHA-256 of an in-memory ensemble's φ, coordinates and attributes."""
    from .ensembles.chained_mass import ChainedMass

    h = hashlib.sha256()
    if isinstance(ens, ChainedMass):
        h.update(np.ascontiguousarray(np.asarray(ens.p_tilde, float)).tobytes())
        h.update(np.ascontiguousarray(np.asarray(ens.A_d, float)).tobytes())
        return h.hexdigest()
    for name in ("member", "time", "y", "x"):
        if name in ens.coords:
            h.update(np.ascontiguousarray(np.asarray(ens[name].values, float)).tobytes())
    h.update(np.ascontiguousarray(np.asarray(ens["phi"].values, float)).tobytes())
    h.update(json.dumps({str(k): str(v) for k, v in ens.attrs.items()}, sort_keys=True).encode())
    return h.hexdigest()


_CODE_MODULES = ("recorders.ensembles", "recorders.projector", "recorders.identification",
                 "recorders.scenarios")


def _code_digest() -> str:
    """SHA-256 of the source of the modules the cached results come from.

    Editing the ensembles, the projector or the identification invalidates the cache; the
    modules are located, not imported.
    """
    import importlib.util

    h = hashlib.sha256()
    for name in _CODE_MODULES:
        try:
            spec = importlib.util.find_spec(name)
        except (ImportError, ValueError):
            spec = None
        if spec is None or spec.origin is None:
            h.update(f"{name}: missing".encode())
            continue
        origin = Path(spec.origin)
        files = sorted(origin.parent.rglob("*.py")) if origin.name == "__init__.py" else [origin]
        for f in files:
            h.update(f.name.encode())
            h.update(f.read_bytes())
    return h.hexdigest()


def scenario_key(recipe: Recipe, *, ensemble: Any = None) -> str:
    """SHA-256 (hex, 24 chars) of what the projection and identification depend on.

    The dataset (source, members, steps, seed, variable, depth, options, and a file's size and
    modification time, or the content of an ``ensemble`` given in memory), N, the
    identification members, the projector and identification options, a rays file's content,
    :data:`CACHE_VERSION` and the source code of the ensembles, the projector, the
    identification and this module. Not the controllers, channels, noise levels or seeds.
    """
    d = recipe.to_dict()
    parts: dict[str, Any] = {
        "cache_version": CACHE_VERSION,
        "code": _code_digest(),
        "dataset": d["dataset"],
        "n_sites": recipe.n_sites,
        "identification_members": list(recipe.split.identification),
        "projector": d["projector"],
        "identification": d["identification"],
    }
    if ensemble is not None:
        parts["ensemble_sha256"] = _ensemble_digest(ensemble)
    elif not recipe.dataset.builtin:
        parts["file"] = _file_identity(recipe.dataset.source)
    if recipe.projector.rays:
        parts["rays_sha256"] = hashlib.sha256(Path(recipe.projector.rays).read_bytes()).hexdigest()
    blob = json.dumps(parts, sort_keys=True, default=str).encode()
    return hashlib.sha256(blob).hexdigest()[:24]


def _save_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """Write atomically (temp file + rename), so concurrent workers never read half a file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez(f, **arrays)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _load_npz(path: Path) -> dict[str, np.ndarray] | None:
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):
        return None  # missing or unreadable: recompute


# ------------------------------------------------------------------------------------------
# The scenario set
# ------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ScenarioSet:
    """Everything shared by a recipe's missions, and :meth:`scenario` for each instance.

    Attributes
    ----------
    recipe
        The recipe it was built from.
    p_bar, g_n, G, level
        Reference FPs p̄ ``(T, N, 2)``, unit gradients ḡn ``(T, N, 2)``, magnitudes G ``(T, N)``
        and the level Φ, from the identification members only.
    model, local_model
        The coupled innovations model and the block-diagonal local second-order models (§4.2).
    exact
        Chained mass only: ``(A_d, C_d, Q_d)`` of the true system (no measurement noise on p̃,
        no cross-covariance).
    identification_members, excluded_members
        Members whose p̃ identified the models, and the outliers left out (P5).
    identification_rms
        RMS over time of p̃ on ``identification_members``, averaged over sites and members.
    mean_abs_G
        mean(|G|) over sites and steps: ``r_phi = r_phi_scaled * mean_abs_G**2``.
    key
        The cache key (:func:`scenario_key`).
    source_key
        The key of the members' field cache (:func:`source_key`: the dataset alone).
    source
        The recipe's source, loaded on first use when the set was built from the cache.
    origin_attrs, grid_x, grid_y
        The source's attributes a mission's time and geo origin come from, and the model
        grid (field datasets; None for the chained mass): kept with the cache, so the source
        need not be loaded for them.
    """

    recipe: Recipe
    dt_s: float
    p_bar: np.ndarray
    g_n: np.ndarray
    G: np.ndarray
    level: float
    model: StochasticModel
    local_model: StochasticModel
    exact: tuple[np.ndarray, ...] | None
    identification_members: tuple[int, ...]
    excluded_members: tuple[int, ...]
    identification_rms: float
    mean_abs_G: float
    length_units: str
    scalar_name: str
    scalar_units: str
    key: str
    use_cache: bool = True
    #: :func:`source_key`: the key of the members' field cache
    source_key: str = ""
    _source: Any = field(default=None, repr=False, compare=False)
    #: the projection the source supplies itself (None: computed by the projector)
    given_projection: Any = field(default=None, repr=False, compare=False)
    #: loads the source on first use (a field dataset's set built from the cache, see
    #: :func:`build_scenarios`); None when ``_source`` is given
    _source_loader: Callable[[], Any] | None = field(default=None, repr=False, compare=False)
    #: the source's attributes a mission's time and geo origin come from (``time_origin``,
    #: ``time_units``, ``lat_origin``, ``lon_origin``, ``lat0``; those it has)
    origin_attrs: dict[str, Any] = field(default_factory=dict, repr=False, compare=False)
    #: the model grid's coordinates (field datasets; None for the chained mass)
    grid_x: np.ndarray | None = field(default=None, repr=False, compare=False)
    grid_y: np.ndarray | None = field(default=None, repr=False, compare=False)
    _truth: dict[int, tuple[np.ndarray, np.ndarray]] = field(
        default_factory=dict, repr=False, compare=False
    )
    _memo: dict[str, Any] = field(default_factory=dict, repr=False, compare=False)

    @property
    def source(self) -> Any:
        """The recipe's source (an ensemble ``xarray.Dataset``, or a ChainedMass). A field
        dataset's set built from the cache loads it here, on first use: missions on cached
        instances never need it (their truth FPs and fields are cached per instance)."""
        if self._source is not None:
            return self._source
        src = self._memo.get("source")
        if src is None and self._source_loader is not None:
            src = self._memo["source"] = self._source_loader()
        return src

    @property
    def dataset(self) -> str:
        return self.recipe.name

    @property
    def n_steps(self) -> int:
        return int(self.G.shape[0])

    @property
    def n_sites(self) -> int:
        return int(self.G.shape[1])

    @property
    def instances(self) -> tuple[int, ...]:
        return self.recipe.split.simulation

    def r_phi(self, r_phi_scaled: float) -> float:
        """Rφ in Φ² from the paper's axis value Rφ/mean(|G|)²."""
        return float(r_phi_scaled) * self.mean_abs_G**2

    def _check_instance(self, instance: int) -> int:
        k = int(instance)
        if k in self.identification_members or k in self.recipe.split.identification:
            raise RecipeError(
                f"{self.recipe.origin}: instance {k} was used for identification; missions run "
                f"only on held-out instances {list(self.instances)}"
            )
        if k not in self.instances:
            raise RecipeError(
                f"{self.recipe.origin}: instance {k} is not one of the recipe's simulation "
                f"instances {list(self.instances)}"
            )
        return k

    def truth(self, instance: int) -> tuple[np.ndarray, np.ndarray]:
        """Ground truth of a held-out instance: p̃_k ``(T, N)`` and positions ``(T, N, 2)``."""
        k = self._check_instance(instance)
        if k not in self._truth:
            self._truth[k] = _truth(self, k)
        return self._truth[k]

    def scenario(self, instance: int) -> Scenario:
        """The :class:`recorders.mission.Scenario` of one held-out instance."""
        from .mission import Scenario

        k = self._check_instance(instance)
        p_tilde, _ = self.truth(k)
        measure, snapshot = _instance_field(self, k, p_tilde)
        return Scenario(
            dataset=self.dataset,
            instance=k,
            dt_s=self.dt_s,
            p_bar=self.p_bar,
            g_n=self.g_n,
            G=self.G,
            level=self.level,
            truth_p_tilde=p_tilde,
            measure=measure,
            model=self.model,
            local_model=self.local_model,
            exact=self.exact,
            identification_rms=self.identification_rms,
            length_units=self.length_units,
            scalar_name=self.scalar_name,
            scalar_units=self.scalar_units,
            field_snapshot=snapshot if self.recipe.record_field else None,
            identification_members=self.identification_members,
            excluded_members=self.excluded_members,
        )

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Plain arrays (for the log's ``model.npz``): models, references and statistics."""
        out: dict[str, np.ndarray] = {}
        out.update(self.model.to_arrays(prefix="model_"))
        out.update(self.local_model.to_arrays(prefix="local_"))
        if self.exact is not None:
            for name, a in zip(("A", "C", "Q"), self.exact):
                out[f"exact_{name}"] = np.asarray(a)
        out["identification_members"] = np.asarray(self.identification_members, np.int64)
        out["excluded_members"] = np.asarray(self.excluded_members, np.int64)
        out["identification_rms"] = np.asarray(self.identification_rms)
        out["mean_abs_G"] = np.asarray(self.mean_abs_G)
        return out


# ------------------------------------------------------------------------------------------
# Building
# ------------------------------------------------------------------------------------------


def _say(progress: bool, text: str) -> None:
    if progress:
        print(f"pursuit-replay: {text}", file=sys.stderr, flush=True)


def _load_source(recipe: Recipe, ensemble: Any = None) -> tuple[Any, Any]:
    """The recipe's source (an xarray.Dataset ensemble or a ChainedMass) and the projection it
    supplies itself (:func:`recorders.ensembles.given_projection`; None: it needs the
    projector)."""
    from . import ensembles

    spec = recipe.dataset
    options = {k: _thaw(v) for k, v in spec.options}
    if options and ensemble is None:
        _check_options(recipe, options)
    if ensemble is not None:
        src = ensemble
    elif spec.builtin:
        kwargs: dict[str, Any] = dict(members=spec.members, steps=spec.steps, seed=spec.seed)
        kwargs.update(options)
        src = ensembles.build(spec.source, **kwargs)
    else:
        kwargs = dict(options)
        if spec.variable is not None:
            kwargs["variable"] = spec.variable
        if spec.depth is not None:
            kwargs[_depth_keyword(ensembles.load_ensemble)] = spec.depth
        src = ensembles.load_ensemble(spec.source, **kwargs)
    given = ensembles.given_projection(src)
    if given is not None:
        n_members = int(given.p_tilde.shape[0])
    else:
        src = ensembles.validate_ensemble(src)
        n_members = int(src.sizes["member"])
    _check_split(recipe, n_members)
    return src, given


def _check_split(recipe: Recipe, n_members: int) -> None:
    split = recipe.split
    need = max(max(split.identification), max(split.simulation)) + 1
    if need > n_members:
        raise RecipeError(
            f"{recipe.origin}: [split] uses member position {need - 1} but the ensemble "
            f"{recipe.dataset.source!r} has only {n_members} members; use fewer instances"
        )


#: the source attributes a mission's time and geo origin are read from
#: (:func:`recorders.recipes.mission_time_origin`, :func:`~recorders.recipes.mission_geo_origin`)
_ORIGIN_ATTRS = ("time_origin", "time_units", "lat_origin", "lon_origin", "lat0")


def _source_meta(src: Any, given: Any) -> dict[str, Any]:
    """What a scenario set needs of its source besides the cached arrays: whether it gives
    its own projection, its member count, units and names, origin attributes and grid."""
    attrs = getattr(src, "attrs", None) or {}
    origin: dict[str, Any] = {}
    for k in _ORIGIN_ATTRS:
        if k in attrs:
            v = attrs[k]
            v = v.item() if isinstance(v, np.generic) else v
            if isinstance(v, (str, int, float)) and not isinstance(v, bool):
                origin[k] = v
    if given is not None:
        return {"given": True, "n_members": int(given.p_tilde.shape[0]),
                "length_units": str(_attr(src, "length_units", "m")),
                "scalar_name": str(_attr(src, "scalar_name", "phi")),
                "scalar_units": str(_attr(src, "scalar_units", "1")),
                "origin_attrs": origin, "grid_x": None, "grid_y": None}
    return {"given": False, "n_members": int(src.sizes["member"]),
            "length_units": str(src.attrs.get("length_units", src["x"].attrs.get("units", "L"))),
            "scalar_name": str(src.attrs.get("scalar_name", "phi")),
            "scalar_units": str(src.attrs.get("scalar_units", "1")),
            "origin_attrs": origin,
            "grid_x": np.asarray(src["x"].values, float),
            "grid_y": np.asarray(src["y"].values, float)}


def _meta_arrays(meta: Mapping[str, Any]) -> dict[str, np.ndarray]:
    """:func:`_source_meta` as plain arrays for the core cache (one JSON text, the grid)."""
    text = {k: v for k, v in meta.items() if k not in ("grid_x", "grid_y")}
    out = {"source_meta": np.asarray(json.dumps(text, sort_keys=True))}
    if meta["grid_x"] is not None:
        out["grid_x"], out["grid_y"] = meta["grid_x"], meta["grid_y"]
    return out


def _cached_meta(cached: Mapping[str, np.ndarray]) -> dict[str, Any] | None:
    """:func:`_source_meta` back from the core cache, or None (not there, or not whole)."""
    try:
        meta = json.loads(str(cached["source_meta"]))
        keys = ("given", "n_members", "length_units", "scalar_name", "scalar_units",
                "origin_attrs")
        if not isinstance(meta, dict) or any(k not in meta for k in keys):
            return None
        meta["grid_x"] = np.asarray(cached["grid_x"], float) if "grid_x" in cached else None
        meta["grid_y"] = np.asarray(cached["grid_y"], float) if "grid_y" in cached else None
        if not meta["given"] and (meta["grid_x"] is None or meta["grid_y"] is None):
            return None
        return meta
    except (KeyError, ValueError, TypeError):
        return None


def _check_options(recipe: Recipe, options: dict[str, Any]) -> None:
    """``[dataset] options`` must be keywords the builder accepts (never silently ignored)."""
    import difflib

    from . import ensembles

    spec = recipe.dataset
    fn: Callable[..., Any] = {
        "chained-mass": ensembles.chained_mass, "double-gyre": ensembles.double_gyre,
        "kuroshio-front": ensembles.kuroshio_front,
    }.get(spec.source, ensembles.load_ensemble)
    params = inspect.signature(fn).parameters
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values()):
        return
    taken = {"path", "members", "steps", "seed", "variable", "depth"}
    allowed = [n for n, p in params.items()
               if n not in taken and p.kind is not inspect.Parameter.VAR_POSITIONAL]
    for key in options:
        if key not in allowed:
            close = difflib.get_close_matches(key, allowed, n=1)
            hint = f" (did you mean '{close[0]}'?)" if close else ""
            raise RecipeError(
                f"{recipe.origin}: unknown key '{key}' in [dataset.options]{hint}; "
                f"{fn.__name__} accepts {', '.join(allowed) or 'no options'}"
            )


def _depth_keyword(fn: Callable[..., Any]) -> str:
    try:
        params = inspect.signature(fn).parameters
    except (TypeError, ValueError):  # pragma: no cover
        return "depth"
    for name in ("depth", "level", "z"):
        if name in params:
            return name
    return "depth"


def _thaw(v: Any) -> Any:
    if isinstance(v, tuple):
        if all(isinstance(i, tuple) and len(i) == 2 and isinstance(i[0], str) for i in v) and v:
            return {k: _thaw(x) for k, x in v}
        return [_thaw(i) for i in v]
    return v


def _attr(obj: Any, name: str, default: Any) -> Any:
    attrs = getattr(obj, "attrs", None)
    if isinstance(attrs, dict) and name in attrs:
        return attrs[name]
    return getattr(obj, name, default)


def _given_core(recipe: Recipe, src: Any, given: Any) -> dict[str, Any]:
    """References and identification data of a source that supplies its projection (the
    chained mass's ideal projector, §5.1): nothing left out."""
    p = np.asarray(given.p_tilde, float)  # (member, time, site)
    refs = given.references
    return dict(
        p_bar=np.asarray(refs.p_bar, float),
        g_n=np.asarray(refs.g_n, float),
        G=np.asarray(refs.G, float),
        level=float(refs.level),
        dt_s=float(_attr(src, "dt", 1.0)),
        ident_p_tilde=p[np.asarray(recipe.split.identification)],
        ident_members=np.asarray(recipe.split.identification, np.int64),
        excluded=np.zeros(0, np.int64),
    )


def _projector_kwargs(recipe: Recipe) -> dict[str, Any]:
    o = recipe.projector
    kw: dict[str, Any] = {"ku": o.ku}
    if o.level is not None:
        kw["level"] = o.level
    if o.region is not None:
        kw["region"] = o.region
    if o.u_max is not None:
        kw["u_max"] = o.u_max
    if o.rays is not None:
        kw["rays"] = o.rays
    return kw


def _project_kwargs(recipe: Recipe, *, outliers: bool) -> dict[str, Any]:
    """Algorithm 1 options of the recipe for ``project`` (``outliers``) or ``project_instance``."""
    o = recipe.projector
    kw: dict[str, Any] = {}
    if o.window is not None:
        kw["window"] = o.window
    if o.n_levels is not None:
        kw["n_levels"] = o.n_levels
    if outliers and o.outlier_z is not None:
        kw["outlier_z"] = o.outlier_z
    if outliers and o.excursion_z is not None:
        kw["excursion_z"] = o.excursion_z
    return kw


def _field_core(recipe: Recipe, ens: Any, progress: bool) -> dict[str, Any]:
    """References over the identification members, their projection, outliers left out."""
    from . import projector

    positions = np.asarray(recipe.split.identification, np.int64)
    labels = _labels(ens)
    members = labels[positions]  # the projector takes member labels
    _say(progress, f"reference frontal points over {members.size} identification members")
    refs = projector.reference_frontal_points(
        ens, recipe.n_sites, members=members, **_projector_kwargs(recipe)
    )
    _say(progress, f"projecting {members.size} identification members (Algorithm 1)")
    proj = projector.project(ens, refs, members=members, **_project_kwargs(recipe, outliers=True))
    excluded = np.asarray(proj.excluded, bool)
    position_of = {lab: int(i) for i, lab in enumerate(labels.tolist())}
    proj_positions = np.asarray([position_of[m] for m in np.asarray(proj.members).tolist()],
                                np.int64)
    used = proj_positions[~excluded]
    if used.size < 2:
        reasons = [f"member {int(m)}: {r}" for m, r in zip(np.asarray(proj.members).tolist(),
                                                           getattr(proj, "reasons", ()) or ())
                   if r][:3]
        raise RecipeError(
            f"{recipe.origin}: the projector excluded {int(excluded.sum())} of {members.size} "
            f"identification members as outliers (P5), leaving {used.size}"
            + (f" ({'; '.join(reasons)})" if reasons else "")
            + "; identification needs at least 2. Check the level and region in [projector], or "
            "loosen its outlier_z / excursion_z"
        )
    return dict(
        p_bar=np.asarray(refs.p_bar, float),
        g_n=np.asarray(refs.g_n, float),
        G=np.asarray(refs.G, float),
        level=float(refs.level),
        dt_s=float(ens.attrs.get("dt", _dt_from_time(ens))),
        ident_p_tilde=np.asarray(proj.p_tilde, float)[~excluded],
        ident_members=used,
        excluded=proj_positions[excluded],
        references=refs,
    )


def _labels(ens: Any) -> np.ndarray:
    """Member labels along the member axis (positions when there is no coordinate)."""
    if "member" in ens.coords:
        return np.asarray(ens["member"].values)
    return np.arange(int(ens.sizes["member"]))


def _dt_from_time(ens: Any) -> float:
    t = np.asarray(ens["time"].values, float)
    return float(t[1] - t[0]) if t.size > 1 else 1.0


def _identify(recipe: Recipe, data: np.ndarray) -> tuple[Any, Any]:
    from . import identification as ident

    o = recipe.identification
    kw: dict[str, Any] = dict(future=o.future, past=o.past, weighting=o.weighting)
    model = ident.identify_stochastic(
        data, o.order, prefilter=o.prefilter, **kw
    )
    local = ident.identify_local(data, prefilter=o.prefilter, **kw)
    return model, local


def build_scenarios(
    recipe: Recipe,
    *,
    instances: Sequence[int] | None = None,
    progress: bool = True,
    use_cache: bool = True,
    ensemble: Any = None,
) -> ScenarioSet:
    """Build the ensemble, references, projection and models of a recipe (§6).

    Parameters
    ----------
    recipe
        A validated recipe (:func:`recorders.recipes.load_recipe`).
    instances
        Held-out instances whose truth FPs to compute now (default: all of the recipe's
        simulation instances). Others are computed on first use by :meth:`ScenarioSet.truth`.
    progress
        Say what is being done, and show a progress bar over the instances, on stderr.
    use_cache
        Read and write the on-disk cache (:func:`cache_dir`). False recomputes everything.
    ensemble
        An ensemble already in memory (an ``xarray.Dataset`` in the ensemble form, or a
        ChainedMass) to use instead of building or loading the recipe's ``[dataset]``, e.g. in
        a notebook or a test; its content is part of the cache key. Splits are positions on its
        ``member`` axis.

    Returns
    -------
    ScenarioSet

    Raises
    ------
    RecipeError
        An instance that is not held out, or a split the ensemble cannot satisfy.
    EnsembleError, ProjectionError, IdentificationError
        From the ensembles, the projector or the identification.
    """
    from .identification import StochasticModel

    todo = tuple(recipe.split.simulation if instances is None else (int(k) for k in instances))
    bad = [k for k in todo if k not in recipe.split.simulation]
    if bad:
        raise RecipeError(
            f"{recipe.origin}: instances {bad} are not simulation instances of the recipe "
            f"(held-out members: {list(recipe.split.simulation)})"
        )
    key = scenario_key(recipe, ensemble=ensemble)
    skey = source_key(recipe, ensemble=ensemble)
    core_path = cache_dir() / f"{recipe.name}-{key}.npz"

    cached = _load_npz(core_path) if use_cache else None
    if cached is not None and str(cached.get("key", "")) != key:
        cached = None
    meta = _cached_meta(cached) if cached is not None and ensemble is None else None
    lazy = (meta is not None and not meta["given"]
            and all(_truth_path(recipe, key, k).is_file() and _field_path(recipe, skey, k).is_file()
                    for k in todo))
    if lazy:  # everything a mission needs is cached: the source loads only if asked for
        options = {k: _thaw(v) for k, v in recipe.dataset.options}
        if options:
            _check_options(recipe, options)
        _check_split(recipe, int(meta["n_members"]))
        src, given = None, None
    else:
        if ensemble is None:
            _say(progress, f"building the {recipe.dataset.source} ensemble")
        src, given = _load_source(recipe, ensemble)
        meta = _source_meta(src, given)
    if cached is not None:
        _say(progress, f"projection and identification from the cache {core_path}")
        model = StochasticModel.from_arrays(cached, prefix="model_")
        local = StochasticModel.from_arrays(cached, prefix="local_")
        core = {k: cached[k] for k in cached}
    else:
        if given is not None:
            core = _given_core(recipe, src, given)
        else:
            core = _field_core(recipe, src, progress)
        _say(progress, f"identifying the order-{recipe.identification.order} coupled model and "
                       f"the local models")
        model, local = _identify(recipe, core["ident_p_tilde"])
        core["identification_rms"] = identification_rms(core["ident_p_tilde"])
        core["mean_abs_G"] = float(np.mean(np.abs(core["G"])))
        if use_cache:
            arrays = {
                k: np.asarray(core[k])
                for k in ("p_bar", "g_n", "G", "level", "dt_s", "ident_p_tilde", "ident_members",
                          "excluded", "identification_rms", "mean_abs_G")
            }
            arrays.update(model.to_arrays(prefix="model_"))
            arrays.update(local.to_arrays(prefix="local_"))
            arrays["key"] = np.asarray(key)
            arrays.update(_meta_arrays(meta))
            _save_npz(core_path, arrays)

    from .ensembles.chained_mass import ChainedMass

    exact = None
    if isinstance(src, ChainedMass):  # the true system, for the "exact" controller
        exact = (np.asarray(src.A_d, float), np.asarray(src.C_d, float),
                 np.asarray(src.Q_d, float))

    sset = ScenarioSet(
        recipe=recipe,
        dt_s=float(core["dt_s"]),
        p_bar=np.asarray(core["p_bar"], float),
        g_n=np.asarray(core["g_n"], float),
        G=np.asarray(core["G"], float),
        level=float(core["level"]),
        model=model,
        local_model=local,
        exact=exact,
        identification_members=tuple(int(k) for k in np.asarray(core["ident_members"])),
        excluded_members=tuple(int(k) for k in np.asarray(core["excluded"])),
        identification_rms=float(core["identification_rms"]),
        mean_abs_G=float(core["mean_abs_G"]),
        length_units=meta["length_units"],
        scalar_name=meta["scalar_name"],
        scalar_units=meta["scalar_units"],
        key=key,
        use_cache=use_cache,
        source_key=skey,
        _source=src,
        given_projection=given,
        _source_loader=(lambda: _load_source(recipe)[0]) if lazy else None,
        origin_attrs=dict(meta["origin_attrs"]),
        grid_x=meta["grid_x"],
        grid_y=meta["grid_y"],
    )
    if core.get("references") is not None:
        sset._memo["references"] = core["references"]
    if given is not None:
        for k in todo:
            sset.truth(k)
    elif todo:
        iterator: Any = todo
        if progress:
            from tqdm.auto import tqdm

            iterator = tqdm(todo, desc="truth FPs (omniscient projector)", unit="instance",
                            file=sys.stderr)
        for k in iterator:
            sset.truth(k)
            if use_cache:
                _member_field(sset, k)  # each held-out member's field, cached for the workers
    return sset


def _truth(sset: ScenarioSet, k: int) -> tuple[np.ndarray, np.ndarray]:
    """p̃_k and the FP positions of held-out instance k (cached on disk for field datasets)."""
    if sset.given_projection is not None:
        p = np.asarray(sset.given_projection.p_tilde[k], float)
        pos = sset.p_bar + sset.g_n * p[:, :, None]
        return p, pos
    path = _truth_path(sset.recipe, sset.key, k)
    if sset.use_cache:
        cached = _load_npz(path)
        if cached is not None and str(cached.get("key", "")) == sset.key:
            return np.asarray(cached["p_tilde"], float), np.asarray(cached["positions"], float)
    from . import projector

    src = sset.source

    refs = sset._memo.get("references")
    if refs is None:  # loaded from the cache: the same references, rebuilt from their arrays
        refs = sset._memo["references"] = projector.References(
            p_bar=sset.p_bar, g_n=sset.g_n, G=sset.G, level=sset.level
        )
    label = _labels(src)[k].item()
    res = projector.project_instance(src["phi"].isel(member=k), refs, instance=label,
                                     **_project_kwargs(sset.recipe, outliers=False))
    p_tilde, positions = _unpack_projection(res)
    if sset.use_cache:
        _save_npz(path, {"p_tilde": p_tilde, "positions": positions, "key": np.asarray(sset.key)})
    return p_tilde, positions


def _truth_path(recipe: Recipe, key: str, k: int) -> Path:
    return cache_dir() / f"{recipe.name}-{key}-truth-{k:04d}.npz"


def source_key(recipe: Recipe, *, ensemble: Any = None) -> str:
    """SHA-256 (hex, 24 chars) of what a member's field depends on: the dataset alone (as in
    :func:`scenario_key`, without N, the splits, the projector or the identification), so the
    studies of one dataset share its members' field cache."""
    parts: dict[str, Any] = {"cache_version": CACHE_VERSION, "code": _code_digest(),
                             "dataset": recipe.to_dict()["dataset"]}
    if ensemble is not None:
        parts["ensemble_sha256"] = _ensemble_digest(ensemble)
    elif not recipe.dataset.builtin:
        parts["file"] = _file_identity(recipe.dataset.source)
    blob = json.dumps(parts, sort_keys=True, default=str).encode()
    return hashlib.sha256(blob).hexdigest()[:24]


def _field_path(recipe: Recipe, key: str, k: int) -> Path:
    """Where member k's field is cached (``key``: :func:`source_key`)."""
    return cache_dir() / f"{recipe.dataset.kind}-{key}-field-{k:04d}.npy"


def _member_field(sset: ScenarioSet, k: int) -> np.ndarray:
    """φ_k ``(T, ny, nx)`` of a field dataset's held-out member, in the ensemble's own
    floating type. With the cache, it is a read-only memory map of a raw ``.npy`` file
    (``allow_pickle=False``; written once, atomically), so every worker process shares one
    copy through the page cache and never loads the ensemble for it."""
    shape = (sset.n_steps, int(sset.grid_y.size), int(sset.grid_x.size))  # type: ignore[union-attr]
    path = _field_path(sset.recipe, sset.source_key, k)
    if sset.use_cache and path.is_file():
        try:
            phi = np.load(path, mmap_mode="r", allow_pickle=False)
            if phi.shape == shape and phi.dtype in (np.float32, np.float64):
                return phi
        except (OSError, ValueError):
            pass  # unreadable: written again below
    phi = sset.source["phi"].isel(member=k).transpose("time", "y", "x").values
    if sset.use_cache:  # best effort: a cache that cannot be written costs time, not a mission
        tmp = None
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
            with os.fdopen(fd, "wb") as f:
                np.save(f, np.ascontiguousarray(phi), allow_pickle=False)
            os.replace(tmp, path)
        except OSError:
            if tmp is not None:
                Path(tmp).unlink(missing_ok=True)
    return phi


def _unpack_projection(res: Any) -> tuple[np.ndarray, np.ndarray]:
    p = np.asarray(res.p_tilde, float)
    pos = np.asarray(res.positions, float)
    if p.ndim == 3:  # a one-member Projection
        p, pos = p[0], pos[0]
    return p, pos


def _instance_field(
    sset: ScenarioSet, k: int, p_tilde: np.ndarray
) -> tuple[Callable[[int, np.ndarray], np.ndarray], Callable[[int], Any] | None]:
    if sset.given_projection is not None:
        src = sset.source
        measure = ChainedMassField(sset.level, sset.G, sset.p_bar, sset.g_n, p_tilde)
        snapshot = None
        if sset.recipe.record_field:
            # the ensembles' own field rendition (the ramp across each site's line), of this
            # member only
            one = dataclasses.replace(src, p_tilde=src.p_tilde.isel(member=[k]))
            fld = one.field()
            snapshot = _Snapshot(fld["x"].values, fld["y"].values,
                                 np.asarray(fld["phi"].isel(member=0).values, float))
        return measure, snapshot
    # the member's field as the ensemble holds it (a view or a memory map, float32 for the
    # built-in ensembles: BilinearField interpolates in float64 all the same, and the snapshot
    # converts its copy)
    phi = _member_field(sset, k)
    x, y = sset.grid_x, sset.grid_y
    measure = BilinearField(x, y, phi)
    snapshot = _Snapshot(x, y, phi) if sset.recipe.record_field else None
    return measure, snapshot
