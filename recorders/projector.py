"""The projector: an ensemble in, frontal points (FPs) in vehicle coordinates out.

Implements Reed & Hover (2014) §2.2 (frontal points, the C1/C2 constraints), §2.5 and Table 1
(constraints P1–P6), §3.1 (fully constrained perturbations p̃ along the reference gradient),
§3.2 (unconstrained translation, a 2-vector p̃ per FP) and §4.1 with Algorithm 1 and the two
refinements described after it (the crossing interpolated from the closest contour points on
either side of C2; the median over a contour family, widening the neighbourhood when nothing
crosses; outlier realizations excluded, P5).

Pipeline::

    phi_bar = reference_field(ensemble)                        # φ̄ = ensemble mean
    refs = reference_frontal_points(ensemble, 8)               # p̄, ḡn, G per step and site
    proj = project(ensemble, refs)                             # p̃ (member, time, site)
    report = constraint_report(ensemble, proj)                 # P1–P6 as an xarray.Dataset
    print(format_report(report))
    truth = project_instance(held_out_phi, refs)               # a mission's ground truth

Sign and frame conventions. ḡn = ∇φ̄/|∇φ̄| at p̄; p̃ > 0 means the instance FP lies on the side of
p̄ where φ̄ increases. Positions are in the ensemble's length unit, the field in its scalar unit.
Sites are numbered 0..N−1 along the reference contour, walking with higher φ̄ on the left.

Rays (the paper's drawn-rays interface, §4.1) are read by :func:`load_rays` from TOML or JSON.
One ``[[site]]`` table per FP, in site order; a ray is a segment ``[[x0, y0], [x1, y1]]`` drawn
across the reference front. A site has either one fixed ``segment`` or key-framed ``segments``
at ``steps`` (linearly interpolated between key steps, held outside them)::

    # rays.toml — two FPs
    [[site]]
    segment = [[0.25, 0.6], [0.25, 1.4]]          # fixed for the whole epoch

    [[site]]
    steps = [0, 100, 175]                          # key frames (model steps)
    segments = [[[0.60, 0.6], [0.60, 1.4]],
                [[0.65, 0.6], [0.65, 1.4]],
                [[0.70, 0.7], [0.70, 1.5]]]

The JSON form is the same object: ``{"site": [{"segment": ...}, {"steps": ..., "segments": ...}]}``.
Without ``steps``, ``segments`` must hold one segment per model step.

References
----------
.. [1] B. Reed and F. Hover, "Oceanographic pursuit: Networked control of multiple vehicles
   tracking dynamic ocean features", Methods in Oceanography 10 (2014) 21–43.
.. [2] N. C. Gallagher and G. L. Wise, "A theoretical analysis of the properties of median
   filters", IEEE Trans. ASSP 29 (1981) 1136–1141.
.. [3] W. E. Lorensen and H. E. Cline, "Marching cubes", SIGGRAPH 1987 (the marching-squares
   contouring contourpy implements).
"""

from __future__ import annotations

import bisect
import json
import math
import os
import tomllib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import xarray as xr

from pursuit_replay.errors import EnsembleError, ProjectionError

__all__ = [
    "Mode",
    "Orientation",
    "UNPLACED_CODES",
    "Feature",
    "References",
    "Rays",
    "Projection",
    "DEFAULT_U_MAX_CELLS",
    "DEFAULT_WINDOW_CELLS",
    "DEFAULT_MIN_GRADIENT_FRACTION",
    "DEFAULT_N_LEVELS",
    "DEFAULT_LEVEL_STEP_CELLS",
    "DEFAULT_OUTLIER_Z",
    "DEFAULT_EXCURSION_Z",
    "DEFAULT_SIGMA_FLOOR_CELLS",
    "DEFAULT_EPS",
    "DEFAULT_R_CELLS",
    "reference_field",
    "choose_level",
    "load_rays",
    "reference_frontal_points",
    "project",
    "project_instance",
    "constraint_report",
    "format_report",
    "slices_along_c2",
]

Mode = Literal["constrained", "translation"]
"""``"constrained"``: §3.1, scalar p̃ along C2. ``"translation"``: §3.2, 2-vector p̃."""

Orientation = Literal["reference", "any"]
"""Which crossings of C2 count: ``"reference"`` only those where the instance field increases
along C2 as the reference does (∂φ_i/∂n of the sign of ḡ, the default), ``"any"`` every one
(Algorithm 1 as printed: the crossing closest to p̄ whatever its orientation)."""

Feature = Literal["auto", "above", "below"]
"""Which side of the Φ-level set is the tracked feature (for the §3.2 centroid)."""

#: Default vehicle speed limit u_max, in grid cells per model step (h = the larger grid spacing).
DEFAULT_U_MAX_CELLS = 2.0
#: Default cut of the reference level set where |∇φ̄| < this × its 90th percentile along it.
DEFAULT_MIN_GRADIENT_FRACTION = 0.25
#: Default half-width of the Algorithm 1 search window around p̄, in grid cells.
DEFAULT_WINDOW_CELLS = 8
#: Default size n of the contour family (odd, so the median is one member's crossing).
DEFAULT_N_LEVELS = 5
#: Default spacing of the contour family in grid cells of displacement: δ = this · h · G.
DEFAULT_LEVEL_STEP_CELLS = 0.25
#: Default robust z-score of a step Δp̃ above which a realization is an outlier (P5, a jump).
DEFAULT_OUTLIER_Z = 10.0
#: Default robust z-score of p̃ itself above which a realization is an outlier (P5, an excursion).
DEFAULT_EXCURSION_Z = 20.0
#: Default floor of the robust spread used in the z-score, in grid cells.
DEFAULT_SIGMA_FLOOR_CELLS = 0.5
#: Default ε of P3b.
DEFAULT_EPS = 0.5
#: Default radius r of P3b, in grid cells.
DEFAULT_R_CELLS = 2.0

_MAD_TO_SIGMA = 1.482602218505602  # 1 / Φ⁻¹(3/4): MAD of a normal sample → its σ


# --------------------------------------------------------------------------------------------
# Grid, interpolation, gradients
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class _Grid:
    """A rectilinear grid with ascending coordinates ``x`` (nx,) and ``y`` (ny,)."""

    x: np.ndarray
    y: np.ndarray

    @property
    def nx(self) -> int:
        return int(self.x.size)

    @property
    def ny(self) -> int:
        return int(self.y.size)

    @property
    def h(self) -> float:
        """The larger of the median grid spacings: the length scale of the data."""
        return float(max(np.median(np.diff(self.x)), np.median(np.diff(self.y))))

    @property
    def box(self) -> tuple[float, float, float, float]:
        return (float(self.x[0]), float(self.x[-1]), float(self.y[0]), float(self.y[-1]))

    def cell(self, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Lower-left node indices and fractional offsets of points ``(..., 2)``."""
        px = pts[..., 0]
        py = pts[..., 1]
        ix = np.clip(np.searchsorted(self.x, px, side="right") - 1, 0, self.nx - 2)
        iy = np.clip(np.searchsorted(self.y, py, side="right") - 1, 0, self.ny - 2)
        fx = (px - self.x[ix]) / (self.x[ix + 1] - self.x[ix])
        fy = (py - self.y[iy]) / (self.y[iy + 1] - self.y[iy])
        return ix, iy, fx, fy

    def interp(self, f: np.ndarray, pts: np.ndarray) -> np.ndarray:
        """Bilinear interpolation of ``f (..., ny, nx)`` at ``pts (P, 2)`` → ``(..., P)``.

        Points outside the grid give NaN.
        """
        pts = np.asarray(pts, dtype=float)
        ix, iy, fx, fy = self.cell(pts)
        out = (
            f[..., iy, ix] * (1 - fx) * (1 - fy)
            + f[..., iy, ix + 1] * fx * (1 - fy)
            + f[..., iy + 1, ix] * (1 - fx) * fy
            + f[..., iy + 1, ix + 1] * fx * fy
        )
        tol = 1e-9
        bad = (fx < -tol) | (fx > 1 + tol) | (fy < -tol) | (fy > 1 + tol) | ~np.isfinite(fx + fy)
        if np.any(bad):
            out = np.where(bad, np.nan, out)
        return out

    def gradient(self, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Centred-difference gradient (one-sided at the edges) of ``f (..., ny, nx)``."""
        gy, gx = np.gradient(f, self.y, self.x, axis=(-2, -1))
        return gx, gy

    def __post_init__(self) -> None:
        object.__setattr__(self, "_xl", self.x.tolist())
        object.__setattr__(self, "_yl", self.y.tolist())
        X, Y = np.meshgrid(self.x, self.y)
        object.__setattr__(self, "X", X)
        object.__setattr__(self, "Y", Y)

    def window(self, p: np.ndarray, half: int) -> tuple[slice, slice]:
        """Index slices (rows, cols) of the ``(2·half+1)²``-node window around point ``p``."""
        xl: list[float] = self._xl  # type: ignore[attr-defined]
        yl: list[float] = self._yl  # type: ignore[attr-defined]
        ix = min(bisect.bisect_left(xl, float(p[0])), self.nx - 1)
        iy = min(bisect.bisect_left(yl, float(p[1])), self.ny - 1)
        return (
            slice(max(iy - half, 0), min(iy + half + 1, self.ny)),
            slice(max(ix - half, 0), min(ix + half + 1, self.nx)),
        )

    def box_slices(self, box: Sequence[float], pad: int = 1) -> tuple[slice, slice]:
        """Index slices covering the box ``[xmin, xmax, ymin, ymax]`` plus ``pad`` nodes."""
        x0 = max(int(np.searchsorted(self.x, box[0], side="right")) - 1 - pad, 0)
        x1 = min(int(np.searchsorted(self.x, box[1], side="left")) + 1 + pad, self.nx)
        y0 = max(int(np.searchsorted(self.y, box[2], side="right")) - 1 - pad, 0)
        y1 = min(int(np.searchsorted(self.y, box[3], side="left")) + 1 + pad, self.ny)
        return slice(y0, y1), slice(x0, x1)


def _strictly_increasing(v: np.ndarray) -> bool:
    return v.size >= 2 and bool(np.all(np.diff(v) > 0))


def _as_phi(ensemble: xr.Dataset | xr.DataArray, what: str = "ensemble") -> xr.DataArray:
    """The ``phi(member, time, y, x)`` array of an ensemble, with ascending x and y."""
    if isinstance(ensemble, xr.Dataset):
        if "phi" not in ensemble.data_vars:
            raise EnsembleError(
                f"{what} has no data variable 'phi' (found {sorted(map(str, ensemble.data_vars))});"
                " an ensemble is a Dataset with phi(member, time, y, x)"
            )
        phi = ensemble["phi"]
        attrs = {**ensemble.attrs, **phi.attrs}
    elif isinstance(ensemble, xr.DataArray):
        phi = ensemble
        attrs = dict(phi.attrs)
    else:
        raise EnsembleError(
            f"{what} must be an xarray Dataset or DataArray, got {type(ensemble).__name__}"
        )
    need = ("member", "time", "y", "x")
    if set(phi.dims) != set(need):
        raise EnsembleError(f"{what} phi has dims {phi.dims}; need exactly {need}")
    phi = phi.transpose(*need)
    for c in ("x", "y"):
        if c not in phi.coords:
            raise EnsembleError(f"{what} phi has no coordinate {c!r}")
    phi = _sort_xy(phi, what)
    phi.attrs = attrs
    return phi


def _sort_xy(da: xr.DataArray, what: str) -> xr.DataArray:
    for c in ("x", "y"):
        v = np.asarray(da[c].values, dtype=float)
        if v.size >= 2 and np.all(np.diff(v) < 0):
            da = da.isel({c: slice(None, None, -1)})
            v = v[::-1]
        if not _strictly_increasing(v):
            raise EnsembleError(
                f"{what} coordinate {c!r} must be strictly monotonic with at least 2 points"
            )
    return da


def _grid_of(da: xr.DataArray) -> _Grid:
    return _Grid(np.asarray(da["x"].values, dtype=float), np.asarray(da["y"].values, dtype=float))


def _member_index(phi: xr.DataArray, members: Sequence[int] | np.ndarray | None) -> np.ndarray:
    """Positional indices of the requested member labels (all when ``None``)."""
    labels = (
        np.asarray(phi["member"].values)
        if "member" in phi.coords
        else np.arange(phi.sizes["member"])
    )
    if members is None:
        return np.arange(labels.size)
    members = np.atleast_1d(np.asarray(members))
    if members.size == 0:
        raise EnsembleError("members is empty; give at least one member label")
    idx = []
    for m in members:
        hit = np.flatnonzero(labels == m)
        if hit.size == 0:
            raise EnsembleError(
                f"member {m.item() if hasattr(m, 'item') else m} is not in the ensemble"
                f" (members {labels.min()}..{labels.max()}); pass member labels, not positions"
            )
        idx.append(int(hit[0]))
    return np.asarray(idx, dtype=int)


def _member_labels(phi: xr.DataArray) -> np.ndarray:
    return (
        np.asarray(phi["member"].values)
        if "member" in phi.coords
        else np.arange(phi.sizes["member"])
    )


def _parse_region(
    region: Any, grid: _Grid, what: str = "region"
) -> tuple[float, float, float, float]:
    """A region of interest (C1) ``[xmin, xmax, ymin, ymax]`` from a sequence or JSON string."""
    if region is None:
        return grid.box
    if isinstance(region, (str, bytes)):
        try:
            region = json.loads(region)
        except json.JSONDecodeError as exc:
            raise ProjectionError(
                f"{what} {region!r} is not JSON [xmin, xmax, ymin, ymax]: {exc}"
            ) from None
    try:
        box = tuple(float(v) for v in region)
    except (TypeError, ValueError):
        raise ProjectionError(f"{what} {region!r} must be [xmin, xmax, ymin, ymax]") from None
    if (
        len(box) != 4
        or not all(math.isfinite(v) for v in box)
        or box[0] >= box[1]
        or box[2] >= box[3]
    ):
        raise ProjectionError(
            f"{what} {region!r} must be four finite numbers [xmin, xmax, ymin, ymax] with min < max"
        )
    gb = grid.box
    clipped = (max(box[0], gb[0]), min(box[1], gb[1]), max(box[2], gb[2]), min(box[3], gb[3]))
    if clipped[0] >= clipped[1] or clipped[2] >= clipped[3]:
        raise ProjectionError(f"{what} {list(box)} does not overlap the grid {list(gb)}")
    return clipped


def _check_options(kwargs: Mapping[str, Any], func: str) -> None:
    if kwargs:
        raise TypeError(f"{func}() got unknown keyword(s) {sorted(kwargs)}")


# --------------------------------------------------------------------------------------------
# Reference field and level
# --------------------------------------------------------------------------------------------


def reference_field(
    ensemble: xr.Dataset | xr.DataArray, *, members: Sequence[int] | None = None
) -> xr.DataArray:
    """The reference field φ̄(time, y, x): the ensemble mean over the identification members.

    Parameters
    ----------
    ensemble : xarray.Dataset
        ``phi(member, time, y, x)`` as described in INTERFACES.md.
    members : sequence of int, optional
        Member labels (values of the ``member`` coordinate) to average; all by default.

    Returns
    -------
    xarray.DataArray
        φ̄ = (1/M) Σ_i φ_i with dims ``(time, y, x)``, x and y ascending. A cell that is NaN in any
        member (land) is NaN in φ̄.

    References
    ----------
    Reed & Hover (2014) §3.1 and §4.1: "we specify the reference field φ̄ as the ensemble mean".
    """
    phi = _as_phi(ensemble)
    idx = _member_index(phi, members)
    mean = phi.isel(member=idx).mean("member", skipna=False)
    mean.name = "phi_bar"
    mean.attrs = {
        k: v
        for k, v in phi.attrs.items()
        if k in ("scalar_name", "scalar_units", "length_units", "level", "region")
    }
    return mean


def _as_field3(field: xr.DataArray | xr.Dataset | np.ndarray, what: str) -> xr.DataArray:
    if isinstance(field, xr.Dataset):
        if "phi" in field.data_vars and set(field["phi"].dims) == {"member", "time", "y", "x"}:
            return reference_field(field)
        if "phi" in field.data_vars:
            field = field["phi"]
        else:
            raise ProjectionError(f"{what} has no data variable 'phi'")
    if not isinstance(field, xr.DataArray):
        raise ProjectionError(
            f"{what} must be an xarray DataArray (time, y, x), got {type(field).__name__}"
        )
    if set(field.dims) == {"y", "x"}:
        field = field.expand_dims("time")
    if set(field.dims) != {"time", "y", "x"}:
        raise ProjectionError(f"{what} has dims {field.dims}; need (time, y, x)")
    return _sort_xy(field.transpose("time", "y", "x"), what)


def choose_level(
    field: xr.DataArray | xr.Dataset,
    *,
    region: Sequence[float] | str | None = None,
    n_bins: int = 65,
    quantiles: tuple[float, float] = (0.05, 0.95),
) -> float:
    """The level Φ at which the mean gradient magnitude along the level set is largest.

    Rule. For each level L, the mean of |∇φ̄| along the level set {φ̄ = L} (inside the region,
    over all steps) follows from the coarea formula,

    .. math::

        \\bar g(L) = \\frac{\\oint_{\\bar\\phi=L} |\\nabla\\bar\\phi|\\,dl}
                          {\\oint_{\\bar\\phi=L} dl}
                   = \\lim_{\\Delta\\to 0}
                     \\frac{\\int_{L<\\bar\\phi<L+\\Delta} |\\nabla\\bar\\phi|^2\\,dA}
                          {\\int_{L<\\bar\\phi<L+\\Delta} |\\nabla\\bar\\phi|\\,dA},

    evaluated with ``n_bins`` equal bins of φ̄ between the given quantiles of φ̄ in the region
    (grid-node sums weighted by cell area). The returned Φ is the centre of the best bin, refined
    by a parabola through it and its neighbours (clamped to the bin).

    Parameters
    ----------
    field : xarray.DataArray or Dataset
        φ̄ (time, y, x) or (y, x), or an ensemble (then φ̄ is its mean).
    region : [xmin, xmax, ymin, ymax] or JSON string, optional
        Region of interest; default the field's ``region`` attribute, else the whole grid.
    n_bins : int
        Number of level bins.
    quantiles : (float, float)
        Range of candidate levels as quantiles of φ̄ in the region.

    Returns
    -------
    float
        The level Φ.

    References
    ----------
    H. Federer, "Curvature measures", Trans. AMS 93 (1959) — the coarea formula.
    Reed & Hover (2014) §2.2, Example 1 ("choose a level Φ").
    """
    fb = _as_field3(field, "field")
    grid = _grid_of(fb)
    if region is None:
        region = fb.attrs.get("region")
    box = _parse_region(region, grid)
    if n_bins < 3:
        raise ProjectionError(f"n_bins={n_bins} must be at least 3")
    q0, q1 = quantiles
    if not 0 <= q0 < q1 <= 1:
        raise ProjectionError(f"quantiles={quantiles} must satisfy 0 <= q0 < q1 <= 1")
    f = np.asarray(fb.values, dtype=float)
    gx, gy = grid.gradient(f)
    g = np.hypot(gx, gy)
    inx = (grid.x >= box[0]) & (grid.x <= box[1])
    iny = (grid.y >= box[2]) & (grid.y <= box[3])
    # node areas of the rectilinear grid (half cells at the edges)
    ax = np.gradient(grid.x)
    ay = np.gradient(grid.y)
    area = np.broadcast_to(np.outer(ay, ax)[iny][:, inx], f[:, iny][:, :, inx].shape)
    fv = f[:, iny][:, :, inx].ravel()
    gv = g[:, iny][:, :, inx].ravel()
    av = np.asarray(area).ravel()
    ok = np.isfinite(fv) & np.isfinite(gv)
    fv, gv, av = fv[ok], gv[ok], av[ok]
    if fv.size == 0:
        raise ProjectionError(f"the field has no finite values inside region {list(box)}")
    lo, hi = np.quantile(fv, [q0, q1])
    if not hi > lo:
        raise ProjectionError(
            f"the field is constant inside region {list(box)}; no level to choose"
        )
    edges = np.linspace(lo, hi, n_bins + 1)
    b = np.digitize(fv, edges) - 1
    keep = (b >= 0) & (b < n_bins)
    num = np.bincount(b[keep], weights=(gv**2 * av)[keep], minlength=n_bins)
    den = np.bincount(b[keep], weights=(gv * av)[keep], minlength=n_bins)
    with np.errstate(invalid="ignore", divide="ignore"):
        score = np.where(den > 0, num / den, -np.inf)
    k = int(np.argmax(score))
    width = edges[1] - edges[0]
    centre = 0.5 * (edges[k] + edges[k + 1])
    if 0 < k < n_bins - 1 and np.all(np.isfinite(score[k - 1 : k + 2])):
        y0, y1, y2 = score[k - 1 : k + 2]
        curv = y0 - 2 * y1 + y2
        if curv < 0:
            centre += float(np.clip(0.5 * (y0 - y2) / curv, -0.5, 0.5)) * width
    return float(centre)


# --------------------------------------------------------------------------------------------
# Rays
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Rays:
    """User-drawn rays, one list of segments per FP (the paper's drawn-rays interface, §4.1).

    Attributes
    ----------
    steps : tuple of (ndarray or None)
        Per site, the key steps ``(K,)`` of its segments, or ``None`` for a fixed ray (K = 1) or
        one segment per model step (K = T).
    segments : tuple of ndarray
        Per site, ``(K, 2, 2)`` segments ``[[x0, y0], [x1, y1]]``.
    source : str
        Where the rays came from (a file name, or ``"array"``).
    """

    steps: tuple[np.ndarray | None, ...]
    segments: tuple[np.ndarray, ...]
    source: str = "array"

    @property
    def n_sites(self) -> int:
        return len(self.segments)

    @classmethod
    def from_array(cls, arr: np.ndarray, *, source: str = "array") -> Rays:
        """Rays from ``(N, 2, 2)`` (fixed) or ``(T, N, 2, 2)`` (one segment per step)."""
        a = np.asarray(arr, dtype=float)
        if a.ndim == 3 and a.shape[1:] == (2, 2):
            return cls(
                tuple(None for _ in range(a.shape[0])),
                tuple(a[j][None] for j in range(a.shape[0])),
                source,
            )
        if a.ndim == 4 and a.shape[2:] == (2, 2):
            return cls(
                tuple(None for _ in range(a.shape[1])),
                tuple(a[:, j] for j in range(a.shape[1])),
                source,
            )
        raise ProjectionError(f"rays array has shape {a.shape}; need (N, 2, 2) or (T, N, 2, 2)")

    def at(self, step: int, n_steps: int) -> np.ndarray:
        """The ``(N, 2, 2)`` segments at model step ``step`` of an epoch of ``n_steps``."""
        out = np.empty((self.n_sites, 2, 2))
        for j, (st, seg) in enumerate(zip(self.steps, self.segments)):
            if st is None:
                if seg.shape[0] == 1:
                    out[j] = seg[0]
                elif seg.shape[0] == n_steps:
                    out[j] = seg[step]
                else:
                    raise ProjectionError(
                        f"rays ({self.source}) site {j} has {seg.shape[0]} segments but the"
                        f" epoch has {n_steps} steps; give one segment, one per step, or 'steps'"
                    )
            else:
                flat = seg.reshape(seg.shape[0], 4)
                out[j] = np.array([np.interp(step, st, flat[:, c]) for c in range(4)]).reshape(2, 2)
        return out


def _segments_array(value: Any, where: str) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ProjectionError(f"{where} is not numeric") from None
    if a.ndim == 2:
        a = a[None]
    if a.ndim != 3 or a.shape[1:] != (2, 2) or not np.all(np.isfinite(a)):
        raise ProjectionError(
            f"{where} must be [[x0, y0], [x1, y1]] segments of finite numbers, got shape {a.shape}"
        )
    if np.any(np.all(a[:, 0] == a[:, 1], axis=-1)):
        raise ProjectionError(f"{where} has a segment of zero length")
    return a


def load_rays(path: str | os.PathLike[str]) -> Rays:
    """Read rays from a TOML (``.toml``) or JSON (any other suffix) file.

    The format is the one in the module docstring: a top-level array ``site`` of tables, each with
    either ``segment`` (one ray) or ``segments`` (a list) and optional key ``steps``.

    Raises
    ------
    ProjectionError
        Naming the file and the site whose entry is malformed.
    """
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as exc:
        raise ProjectionError(f"cannot read rays file {p}: {exc.strerror}") from None
    try:
        doc = tomllib.loads(raw.decode()) if p.suffix.lower() == ".toml" else json.loads(raw)
    except (tomllib.TOMLDecodeError, json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ProjectionError(f"rays file {p} does not parse: {exc}") from None
    if (
        not isinstance(doc, dict)
        or set(doc) != {"site"}
        or not isinstance(doc["site"], list)
        or not doc["site"]
    ):
        raise ProjectionError(
            f"rays file {p} must hold exactly one non-empty array 'site' of tables"
        )
    steps: list[np.ndarray | None] = []
    segs: list[np.ndarray] = []
    for j, entry in enumerate(doc["site"]):
        where = f"rays file {p} site {j}"
        if not isinstance(entry, dict):
            raise ProjectionError(f"{where} is not a table")
        unknown = set(entry) - {"segment", "segments", "steps"}
        if unknown:
            raise ProjectionError(
                f"{where} has unknown key(s) {sorted(unknown)}; use segment, segments, steps"
            )
        if ("segment" in entry) == ("segments" in entry):
            raise ProjectionError(f"{where} needs exactly one of 'segment' or 'segments'")
        if "segment" in entry:
            if "steps" in entry:
                raise ProjectionError(f"{where}: 'steps' goes with 'segments', not 'segment'")
            a = _segments_array(entry["segment"], where)
            if a.shape[0] != 1:
                raise ProjectionError(
                    f"{where}: 'segment' must be one segment [[x0, y0], [x1, y1]]"
                )
            steps.append(None)
            segs.append(a)
            continue
        a = _segments_array(entry["segments"], where)
        if "steps" in entry:
            st = np.asarray(entry["steps"], dtype=float)
            if (
                st.ndim != 1
                or st.size != a.shape[0]
                or not _strictly_increasing(st)
                and st.size > 1
            ):
                raise ProjectionError(
                    f"{where}: 'steps' must be increasing, one per segment ({a.shape[0]})"
                )
            steps.append(st)
        else:
            steps.append(None)
        segs.append(a)
    return Rays(tuple(steps), tuple(segs), str(p))


def _as_rays(rays: Rays | str | os.PathLike[str] | np.ndarray) -> Rays:
    if isinstance(rays, Rays):
        return rays
    if isinstance(rays, (str, os.PathLike)):
        return load_rays(rays)
    return Rays.from_array(np.asarray(rays))


# --------------------------------------------------------------------------------------------
# References
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class References:
    """Reference frontal points p̄, unit gradients ḡn and gradient magnitudes G (§3.1, §4.1).

    Attributes
    ----------
    p_bar : ndarray (T, N, 2)
        Reference FPs (x, y) per step and site.
    g_n : ndarray (T, N, 2)
        ḡn = ∇φ̄/|∇φ̄| at p̄ (bilinear interpolation of the centred-difference gradient).
        The C2 line of site j is {p̄_j + s ḡn_j : s ∈ ℝ}.
    G : ndarray (T, N)
        |∇φ̄(p̄)|.
    level : float
        Φ (Φ_j = Φ for all sites, as in the paper's §4.1).
    time : ndarray (T,), optional
        Time coordinate of the steps.
    region : (xmin, xmax, ymin, ymax), optional
        The region of interest C1 the FPs were placed in.
    method : str
        ``"arc-length"``, ``"rays"`` or ``"given"`` (built by hand).
    ku, u_max : float
        P2 limit |p̄(t+1) − p̄(t)| ≤ ku·u_max (NaN when not applied).
    requested_step : ndarray (T, N)
        |p̄_placed(t) − p̄(t−1)| before clipping (NaN at t = 0).
    clipped : ndarray (T, N) bool
        Where the step into t was clipped to ku·u_max (a P2 violation of the placement).
    level_residual : ndarray (T, N)
        φ̄(p̄) − Φ; nonzero after clipping (the clipped p̄ is off the level set).
    centroid : ndarray (T, 2), optional
        Centroid of the feature side of the Φ-level set of φ̄ inside the region (§3.2).
    feature : str
        ``"above"`` or ``"below"``: the side of Φ that is the feature.
    length_units : str
    """

    p_bar: np.ndarray
    g_n: np.ndarray
    G: np.ndarray
    level: float
    time: np.ndarray | None = None
    region: tuple[float, float, float, float] | None = None
    method: str = "given"
    ku: float = math.nan
    u_max: float = math.nan
    requested_step: np.ndarray | None = None
    clipped: np.ndarray | None = None
    level_residual: np.ndarray | None = None
    centroid: np.ndarray | None = None
    feature: str = "above"
    length_units: str = ""

    def __post_init__(self) -> None:
        p = np.asarray(self.p_bar, dtype=float)
        g = np.asarray(self.g_n, dtype=float)
        G = np.asarray(self.G, dtype=float)
        if p.ndim != 3 or p.shape[2] != 2:
            raise ProjectionError(f"References.p_bar has shape {p.shape}; need (T, N, 2)")
        if g.shape != p.shape:
            raise ProjectionError(f"References.g_n has shape {g.shape}; need {p.shape}")
        if G.shape != p.shape[:2]:
            raise ProjectionError(f"References.G has shape {G.shape}; need {p.shape[:2]}")
        norm = np.linalg.norm(g, axis=-1)
        if not np.allclose(norm, 1.0, atol=1e-9):
            t, j = np.unravel_index(int(np.argmax(np.abs(norm - 1))), norm.shape)
            raise ProjectionError(
                f"References.g_n is not a unit vector at step {t} site {j}"
                f" (|g_n| = {norm[t, j]:.6g})"
            )
        object.__setattr__(self, "p_bar", p)
        object.__setattr__(self, "g_n", g)
        object.__setattr__(self, "G", G)
        T, N = G.shape
        if self.requested_step is None:
            rs = np.full((T, N), np.nan)
            rs[1:] = np.linalg.norm(np.diff(p, axis=0), axis=-1)
            object.__setattr__(self, "requested_step", rs)
        if self.clipped is None:
            object.__setattr__(self, "clipped", np.zeros((T, N), dtype=bool))
        if self.level_residual is None:
            object.__setattr__(self, "level_residual", np.zeros((T, N)))
        if self.time is None:
            object.__setattr__(self, "time", np.arange(T, dtype=float))

    @property
    def n_steps(self) -> int:
        return int(self.p_bar.shape[0])

    @property
    def n_sites(self) -> int:
        return int(self.p_bar.shape[1])

    def c2_points(self, s: np.ndarray) -> np.ndarray:
        """Points p̄ + s ḡn on the C2 lines, ``(T, N, S, 2)`` for offsets ``s (S,)``."""
        s = np.asarray(s, dtype=float)
        return self.p_bar[:, :, None, :] + s[None, None, :, None] * self.g_n[:, :, None, :]

    def p2_violations(self) -> list[tuple[int, int, float]]:
        """The clipped steps ``(step, site, requested distance)`` — P2 violations of placement."""
        t, j = np.nonzero(self.clipped)
        return [(int(a), int(b), float(self.requested_step[a, b])) for a, b in zip(t, j)]

    def to_xarray(self) -> xr.Dataset:
        """Dataset with dims (time, site): p_bar_x, p_bar_y, g_n_x, g_n_y, G, and P2 bookkeeping."""
        coords = {"time": np.asarray(self.time), "site": np.arange(self.n_sites)}
        dims = ("time", "site")
        ds = xr.Dataset(
            {
                "p_bar_x": (dims, self.p_bar[..., 0]),
                "p_bar_y": (dims, self.p_bar[..., 1]),
                "g_n_x": (dims, self.g_n[..., 0]),
                "g_n_y": (dims, self.g_n[..., 1]),
                "G": (dims, self.G),
                "requested_step": (dims, self.requested_step),
                "clipped": (dims, self.clipped),
                "level_residual": (dims, self.level_residual),
            },
            coords=coords,
            attrs={
                "level": float(self.level),
                "method": self.method,
                "ku": float(self.ku),
                "u_max": float(self.u_max),
                "feature": self.feature,
                "length_units": self.length_units,
                "region": json.dumps(list(self.region)) if self.region is not None else "",
            },
        )
        if self.centroid is not None:
            ds["centroid_x"] = ("time", self.centroid[:, 0])
            ds["centroid_y"] = ("time", self.centroid[:, 1])
        return ds


def _polyline_length(p: np.ndarray) -> float:
    return float(np.sum(np.linalg.norm(np.diff(p, axis=0), axis=-1))) if len(p) > 1 else 0.0


def _box_exit(a: np.ndarray, b: np.ndarray, box: Sequence[float]) -> np.ndarray:
    """Where the segment from inside point ``a`` towards outside point ``b`` leaves the box."""
    d = b - a
    t = 1.0
    for k, (lo, hi) in enumerate(((box[0], box[1]), (box[2], box[3]))):
        if d[k] > 0:
            t = min(t, (hi - a[k]) / d[k])
        elif d[k] < 0:
            t = min(t, (lo - a[k]) / d[k])
    return a + max(t, 0.0) * d


def _split_runs(
    line: np.ndarray, keep: np.ndarray, cut: Callable[[int, int], np.ndarray], closed: bool
) -> list[tuple[np.ndarray, bool]]:
    """Pieces ``(points, closed)`` of a polyline where ``keep`` holds, ended exactly at the cuts.

    ``cut(i, k)`` gives the point between a kept vertex ``i`` and a dropped neighbour ``k``.
    """
    if keep.all():
        return [(line, closed)]
    if not keep.any():
        return []
    if closed:  # rotate so the polyline starts at a dropped vertex; the runs then never wrap
        k0 = int(np.flatnonzero(~keep)[0])
        order = np.concatenate([np.arange(k0, len(line) - 1), np.arange(0, k0 + 1)])
    else:
        order = np.arange(len(line))
    kp = keep[order]
    pieces: list[tuple[np.ndarray, bool]] = []
    n = len(order)
    i = 0
    while i < n:
        if not kp[i]:
            i += 1
            continue
        j = i
        while j + 1 < n and kp[j + 1]:
            j += 1
        pts = [line[order[i : j + 1]]]
        if i > 0:
            pts.insert(0, cut(int(order[i]), int(order[i - 1]))[None])
        if j + 1 < n:
            pts.append(cut(int(order[j]), int(order[j + 1]))[None])
        pieces.append((np.concatenate(pts), False))
        i = j + 1
    return pieces


def _clip_to_box(line: np.ndarray, box: Sequence[float]) -> list[tuple[np.ndarray, bool]]:
    """Pieces ``(points, closed)`` of a contour polyline inside the box, cut at its edges."""
    closed = len(line) > 2 and bool(np.allclose(line[0], line[-1]))
    inside = (
        (line[:, 0] >= box[0])
        & (line[:, 0] <= box[1])
        & (line[:, 1] >= box[2])
        & (line[:, 1] <= box[3])
    )
    return _split_runs(line, inside, lambda i, k: _box_exit(line[i], line[k], box), closed)


def _cut_weak(
    piece: np.ndarray, closed: bool, g: np.ndarray, thr: float
) -> list[tuple[np.ndarray, bool]]:
    """Sub-pieces where the gradient magnitude ``g`` (per vertex) is at least ``thr``.

    The cut points interpolate g linearly between the two vertices around the crossing.
    """

    def cut(i: int, k: int) -> np.ndarray:
        gi, gk = g[i], g[k]
        u = (gi - thr) / (gi - gk) if np.isfinite(gk) and gi != gk else 0.0
        return piece[i] + float(np.clip(u, 0.0, 1.0)) * (piece[k] - piece[i])

    return _split_runs(piece, np.nan_to_num(g, nan=-np.inf) >= thr, cut, closed)


def _contour_generator(x: np.ndarray, y: np.ndarray, z: np.ndarray, *, lines: bool = True) -> Any:
    """A contourpy ContourGenerator (serial algorithm) for ``z (ny, nx)`` on 2-D ``x``, ``y``.

    The serial generator is built directly (the ``contour_generator`` factory spends ~50 µs per
    call on argument checks and masked-array handling, more than the contouring of a small
    window); NaN cells are masked. Falls back to the factory if the class signature differs.
    """
    import contourpy

    z = np.ascontiguousarray(z, dtype=np.float64)
    mask = None
    if not np.isfinite(z).all():
        mask = ~np.isfinite(z)
        z = np.where(mask, 0.0, z)
    line_type = contourpy.LineType.ChunkCombinedNan
    fill_type = contourpy.FillType.ChunkCombinedOffset
    try:
        return contourpy.SerialContourGenerator(
            np.ascontiguousarray(x),
            np.ascontiguousarray(y),
            z,
            mask,
            corner_mask=True,
            line_type=line_type,
            fill_type=fill_type,
            quad_as_tri=False,
            z_interp=contourpy.ZInterp.Linear,
            x_chunk_size=0,
            y_chunk_size=0,
        )
    except TypeError:  # pragma: no cover - other contourpy versions
        zz = np.ma.masked_array(z, mask) if mask is not None else z
        return contourpy.contour_generator(
            x, y, zz, name="serial", line_type=line_type, fill_type=fill_type
        )


def _contour_lines(
    x: np.ndarray, y: np.ndarray, z: np.ndarray, levels: Sequence[float]
) -> list[np.ndarray]:
    """One contourpy call: per level an ``(P, 2)`` array of its lines separated by NaN rows.

    ``x`` and ``y`` are 2-D node coordinates of the same shape as ``z``.
    """
    cg = _contour_generator(x, y, z)
    empty = np.empty((0, 2))
    return [
        res[0][0] if res[0] and res[0][0] is not None else empty
        for res in cg.multi_lines(list(levels))
    ]


def _split_nan(pts: np.ndarray) -> list[np.ndarray]:
    """The separate lines of a NaN-separated point array."""
    if len(pts) == 0:
        return []
    brk = np.flatnonzero(np.isnan(pts[:, 0]))
    bounds = np.concatenate([[-1], brk, [len(pts)]])
    return [pts[a + 1 : b] for a, b in zip(bounds[:-1], bounds[1:]) if b - a > 1]


def _level_pieces(
    grid: _Grid, f: np.ndarray, level: float, box: Sequence[float]
) -> list[tuple[np.ndarray, bool]]:
    """The Φ-contour of ``f`` inside the box, as pieces ``(points, closed)``."""
    sy, sx = grid.box_slices(box)
    pts = _contour_lines(grid.X[sy, sx], grid.Y[sy, sx], f[sy, sx], [level])[0]
    pieces: list[tuple[np.ndarray, bool]] = []
    for line in _split_nan(pts):
        if len(line) >= 2:
            pieces.extend(_clip_to_box(line, box))
    return [pc for pc in pieces if len(pc[0]) >= 2 and _polyline_length(pc[0]) > 0]


def _front_piece(
    grid: _Grid,
    f: np.ndarray,
    gx: np.ndarray,
    gy: np.ndarray,
    level: float,
    box: Sequence[float],
    min_gradient_fraction: float,
) -> tuple[np.ndarray, bool] | None:
    """The reference front at one step: the strongest piece of the Φ-level set in the box.

    The level set is cut where |∇φ̄| falls below ``min_gradient_fraction`` × the 90th
    percentile (by length) of |∇φ̄| along the whole level set in the box — a saddle of φ̄ where
    branches of the level set meet has ∇φ̄ = 0 and is always cut — and the piece with the
    largest ∫|∇φ̄| dl is kept (P1, P3: strong gradients).
    """
    pieces = _level_pieces(grid, f, level, box)
    if not pieces:
        return None
    gmag = [np.hypot(grid.interp(gx, pc), grid.interp(gy, pc)) for pc, _ in pieces]
    if min_gradient_fraction > 0:
        seg_g = np.concatenate([0.5 * (g[1:] + g[:-1]) for g in gmag])
        seg_l = np.concatenate([np.linalg.norm(np.diff(pc, axis=0), axis=-1) for pc, _ in pieces])
        ok = np.isfinite(seg_g)
        if ok.any() and seg_l[ok].sum() > 0:
            order = np.argsort(seg_g[ok])
            cum = np.cumsum(seg_l[ok][order])
            g90 = float(seg_g[ok][order][np.searchsorted(cum, 0.9 * cum[-1])])
            cut: list[tuple[np.ndarray, bool]] = []
            for (pc, closed), g in zip(pieces, gmag):
                cut.extend(_cut_weak(pc, closed, g, min_gradient_fraction * g90))
            pieces = [pc for pc in cut if len(pc[0]) >= 2 and _polyline_length(pc[0]) > 0]
            if not pieces:
                return None
            gmag = [np.hypot(grid.interp(gx, pc), grid.interp(gy, pc)) for pc, _ in pieces]

    def strength(k: int) -> float:
        pc = pieces[k][0]
        g = np.nan_to_num(gmag[k], nan=0.0)
        return float(np.sum(0.5 * (g[1:] + g[:-1]) * np.linalg.norm(np.diff(pc, axis=0), axis=-1)))

    return pieces[max(range(len(pieces)), key=strength)]


def _orient(piece: np.ndarray, grid: _Grid, gx: np.ndarray, gy: np.ndarray) -> np.ndarray:
    """Orient a contour piece so that walking along it, higher φ̄ lies on the left."""
    mid = 0.5 * (piece[1:] + piece[:-1])
    tau = np.diff(piece, axis=0)
    g = np.stack([grid.interp(gx, mid), grid.interp(gy, mid)], axis=-1)
    cross = tau[:, 0] * g[:, 1] - tau[:, 1] * g[:, 0]
    return piece if np.nansum(cross) >= 0 else piece[::-1]


def _along(piece: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Points at arc lengths ``s`` along a polyline."""
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(piece, axis=0), axis=-1))])
    return np.stack([np.interp(s, cum, piece[:, 0]), np.interp(s, cum, piece[:, 1])], axis=-1)


def _closest_arclength(piece: np.ndarray, p: np.ndarray) -> float:
    """Arc length of the point of a polyline closest to ``p``."""
    a = piece[:-1]
    d = np.diff(piece, axis=0)
    ll = np.einsum("ij,ij->i", d, d)
    u = np.clip(np.einsum("ij,ij->i", p - a, d) / np.where(ll > 0, ll, 1.0), 0, 1)
    q = a + u[:, None] * d
    k = int(np.argmin(np.linalg.norm(q - p, axis=-1)))
    seg = np.sqrt(ll)
    return float(np.sum(seg[:k]) + u[k] * seg[k])


def _equal_arclength(
    piece: np.ndarray, closed: bool, n: int, prev0: np.ndarray | None
) -> np.ndarray:
    """N points by equal arc length: (k+½)L/N on an open piece, s₀ + kL/N on a closed one."""
    L = _polyline_length(piece)
    if not closed:
        return _along(piece, (np.arange(n) + 0.5) * L / n)
    if prev0 is None:  # first step: start at the northernmost vertex (then the easternmost)
        k = int(np.lexsort((piece[:-1, 0], piece[:-1, 1]))[-1])
        cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(piece, axis=0), axis=-1))])
        s0 = cum[k]
    else:
        s0 = _closest_arclength(piece, prev0)
    return _along(piece, np.mod(s0 + np.arange(n) * L / n, L))


def _ray_crossing(
    grid: _Grid, f: np.ndarray, seg: np.ndarray, level: float, prefer: np.ndarray
) -> np.ndarray | None:
    """The crossing of the Φ-level of the bilinear φ̄ with a segment closest to ``prefer``."""
    from scipy.optimize import brentq

    a, b = seg
    length = float(np.linalg.norm(b - a))
    n = max(int(math.ceil(4 * length / grid.h)), 8) + 1
    u = np.linspace(0.0, 1.0, n)
    pts = a + u[:, None] * (b - a)
    v = grid.interp(f, pts) - level
    sign_change = np.flatnonzero(np.isfinite(v[:-1]) & np.isfinite(v[1:]) & (v[:-1] * v[1:] <= 0))
    if sign_change.size == 0:
        return None

    def fun(s: float) -> float:
        return float(grid.interp(f, (a + s * (b - a))[None])[0]) - level

    roots = []
    for k in sign_change:
        if v[k] == 0:
            roots.append(u[k])
        elif v[k + 1] == 0:
            roots.append(u[k + 1])
        else:
            roots.append(brentq(fun, u[k], u[k + 1], xtol=1e-14))
    cand = a + np.asarray(roots)[:, None] * (b - a)
    return cand[int(np.argmin(np.linalg.norm(cand - prefer, axis=-1)))]


def _feature_side(grid: _Grid, f: np.ndarray, level: float, box: Sequence[float]) -> str:
    sy, sx = grid.box_slices(box, pad=0)
    sub = f[sy, sx]
    above = int(np.sum(sub >= level))
    below = int(np.sum(sub < level))
    return "above" if above <= below else "below"


def _feature_centroid(
    grid: _Grid, f: np.ndarray, level: float, box: Sequence[float], side: str
) -> np.ndarray:
    """Centroid of {φ ≥ Φ} (``above``) or {φ ≤ Φ} (``below``) inside the box (polygon moments).

    The region is the filled contour of the box's sub-grid (contourpy, outer rings
    anticlockwise, holes clockwise), so its boundary has the marching-squares accuracy O(h²).
    """
    sy, sx = grid.box_slices(box, pad=0)
    sub = f[sy, sx]
    if sub.shape[0] < 2 or sub.shape[1] < 2:
        return np.full(2, np.nan)
    fin = sub[np.isfinite(sub)]
    if fin.size == 0:
        return np.full(2, np.nan)
    lo, hi = (level, float(fin.max()) + 1.0) if side == "above" else (float(fin.min()) - 1.0, level)
    if not hi > lo:
        return np.full(2, np.nan)
    cg = _contour_generator(grid.X[sy, sx], grid.Y[sy, sx], sub)
    pts_list, off_list = cg.filled(lo, hi)
    if not pts_list or pts_list[0] is None:
        return np.full(2, np.nan)
    pts, off = pts_list[0], off_list[0]
    A = cx = cy = 0.0
    for a, b in zip(off[:-1], off[1:]):
        r = pts[a:b]
        x0, y0 = r[:, 0], r[:, 1]
        x1, y1 = np.roll(x0, -1), np.roll(y0, -1)
        cr = x0 * y1 - x1 * y0
        A += 0.5 * cr.sum()
        cx += ((x0 + x1) * cr).sum() / 6.0
        cy += ((y0 + y1) * cr).sum() / 6.0
    if A == 0:
        return np.full(2, np.nan)
    return np.array([cx / A, cy / A])


def reference_frontal_points(
    ensemble: xr.Dataset | xr.DataArray,
    n_sites: int | None,
    *,
    members: Sequence[int] | None = None,
    level: float | None = None,
    region: Sequence[float] | str | None = None,
    rays: Rays | str | os.PathLike[str] | np.ndarray | None = None,
    ku: float = 0.5,
    u_max: float | None = None,
    feature: Feature = "auto",
    min_gradient_fraction: float = DEFAULT_MIN_GRADIENT_FRACTION,
    **kwargs: Any,
) -> References:
    """Reference FPs p̄ on the Φ-level set of φ̄, their unit gradients ḡn and magnitudes G.

    Placement, at each step t:

    * **equal arc length** (default): contour φ̄(t) at Φ with contourpy and cut the lines
      exactly at the region box C1 and where the front is weak, |∇φ̄| < ``min_gradient_fraction``
      × the 90th percentile of |∇φ̄| along the level set in the box (a saddle of φ̄, where
      branches of the level set meet, has ∇φ̄ = 0 and is always cut); keep the strongest piece,
      the one with the largest ∫|∇φ̄| dl; orient it so that higher φ̄ is on the left and place
      the N sites at arc lengths (k + ½)·L/N, k = 0..N−1 (an open piece) or s₀ + k·L/N (a
      closed one; s₀ at the northernmost vertex at t = 0, then at the point closest to the
      previous p̄₀, so sites keep their identity). This automates the paper's hand-picked C1
      boxes "containing desirable parts of the Φ-level set" with strong gradients (P1, P3);
    * **rays**: p̄_j(t) is the crossing of site j's ray with the Φ-level of the bilinear
      interpolant of φ̄(t) (root by Brent's method; of several crossings the one closest to
      p̄_j(t−1), or to the ray's midpoint at t = 0).

    P2 (§4.1): a step longer than K_u·u_max is clipped to that length along its direction,
    p̄(t) = p̄(t−1) + K_u u_max (p − p̄(t−1))/|p − p̄(t−1)|, and recorded in ``clipped`` and
    ``requested_step`` (see :meth:`References.p2_violations`); a clipped p̄ may be off the level
    set, which ``level_residual`` = φ̄(p̄) − Φ shows. Then ḡn = ∇φ̄/|∇φ̄| and G = |∇φ̄| at p̄,
    from the centred-difference gradient of φ̄ interpolated bilinearly.

    Parameters
    ----------
    ensemble : xarray.Dataset
        ``phi(member, time, y, x)``.
    n_sites : int or None
        N. With rays, ``None`` takes the number of rays (otherwise it must match).
    members : sequence of int, optional
        Member labels averaged into φ̄ (the identification subset); default all.
    level : float, optional
        Φ. Default: the ensemble attribute ``level``, else :func:`choose_level`.
    region : [xmin, xmax, ymin, ymax] or JSON string, optional
        C1. Default: the ensemble attribute ``region``, else the whole grid.
    rays : Rays, path, or array (N, 2, 2) / (T, N, 2, 2), optional
        User rays instead of equal arc length (see :func:`load_rays`).
    ku : float
        K_u in (0, 1].
    u_max : float, optional
        Vehicle speed limit per model step; default ``DEFAULT_U_MAX_CELLS`` grid cells (h =
        the larger grid spacing). ``math.inf`` disables clipping.
    feature : {"auto", "above", "below"}
        Feature side of Φ for the §3.2 centroid; ``auto`` = the side with the smaller area in
        the region at the first step.
    min_gradient_fraction : float
        Where to cut the level set (see above); 0 keeps it whole. Not used with rays.

    Returns
    -------
    References

    Raises
    ------
    ProjectionError
        No Φ-contour in the region at some step, a ray that does not cross Φ, or an undefined
        gradient at p̄ — each naming the step and site.

    References
    ----------
    Reed & Hover (2014) §3.1 constraints (i) and (iii); §4.1 (C1 boxes, rays, the K_u·u_max
    limit).
    """
    _check_options(kwargs, "reference_frontal_points")
    phi = _as_phi(ensemble)
    grid = _grid_of(phi)
    fbar_da = reference_field(phi, members=members)
    fbar = np.asarray(fbar_da.values, dtype=float)
    T = fbar.shape[0]
    if region is None:
        region = phi.attrs.get("region")
    box = _parse_region(region, grid)
    if level is None:
        level = phi.attrs.get("level")
        level = float(level) if level is not None else choose_level(fbar_da, region=box)
    level = float(level)
    if not 0 < ku <= 1:
        raise ProjectionError(f"ku={ku} must lie in (0, 1]")
    if u_max is None:
        u_max = DEFAULT_U_MAX_CELLS * grid.h
    if not u_max > 0:
        raise ProjectionError(f"u_max={u_max} must be positive")
    limit = ku * u_max
    if not 0 <= min_gradient_fraction < 1:
        raise ProjectionError(f"min_gradient_fraction={min_gradient_fraction} must lie in [0, 1)")
    if feature not in ("auto", "above", "below"):
        raise ProjectionError(f"feature={feature!r} must be 'auto', 'above' or 'below'")
    ray_set = _as_rays(rays) if rays is not None else None
    if ray_set is not None:
        if n_sites is None:
            n_sites = ray_set.n_sites
        elif n_sites != ray_set.n_sites:
            raise ProjectionError(
                f"n_sites={n_sites} but the rays ({ray_set.source}) define {ray_set.n_sites} sites"
            )
    if n_sites is None or int(n_sites) < 1:
        raise ProjectionError(f"n_sites={n_sites} must be a positive integer")
    N = int(n_sites)
    side = feature if feature != "auto" else _feature_side(grid, fbar[0], level, box)

    p_bar = np.empty((T, N, 2))
    g_n = np.empty((T, N, 2))
    G = np.empty((T, N))
    requested = np.full((T, N), np.nan)
    clipped = np.zeros((T, N), dtype=bool)
    resid = np.empty((T, N))
    centroid = np.empty((T, 2))
    for t in range(T):
        f = fbar[t]
        gx, gy = grid.gradient(f)
        if ray_set is not None:
            segs = ray_set.at(t, T)
            raw = np.empty((N, 2))
            for j in range(N):
                prefer = p_bar[t - 1, j] if t > 0 else segs[j].mean(axis=0)
                c = _ray_crossing(grid, f, segs[j], level, prefer)
                if c is None:
                    vals = grid.interp(f, segs[j])
                    raise ProjectionError(
                        f"ray of site {j} at step {t} ({segs[j].tolist()}) does not cross the level"
                        f" Φ={level:g} of φ̄ (φ̄ at its ends: {vals.tolist()});"
                        " redraw the ray across the front"
                    )
                raw[j] = c
        else:
            found = _front_piece(grid, f, gx, gy, level, box, min_gradient_fraction)
            if found is None:
                raise ProjectionError(
                    f"φ̄ has no Φ={level:g} contour inside region {list(box)} at step {t};"
                    " choose another level or region"
                )
            piece, closed = found
            piece = _orient(piece, grid, gx, gy)
            raw = _equal_arclength(piece, closed, N, p_bar[t - 1, 0] if t > 0 else None)
        if t > 0:
            step = raw - p_bar[t - 1]
            dist = np.linalg.norm(step, axis=-1)
            requested[t] = dist
            over = dist > limit * (1 + 1e-12)
            clipped[t] = over
            scale = np.where(over, limit / np.where(dist > 0, dist, 1.0), 1.0)
            raw = p_bar[t - 1] + step * scale[:, None]
        p_bar[t] = raw
        g = np.stack([grid.interp(gx, raw), grid.interp(gy, raw)], axis=-1)
        mag = np.linalg.norm(g, axis=-1)
        bad = ~(np.isfinite(mag) & (mag > 0))
        if bad.any():
            j = int(np.flatnonzero(bad)[0])
            raise ProjectionError(
                f"reference gradient ∇φ̄ is undefined or zero at site {j} step {t}"
                f" (p̄ = {raw[j].tolist()}); move the region or rays away from masked or flat cells"
            )
        G[t] = mag
        g_n[t] = g / mag[:, None]
        resid[t] = grid.interp(f, raw) - level
        centroid[t] = _feature_centroid(grid, f, level, box, side)
    return References(
        p_bar=p_bar,
        g_n=g_n,
        G=G,
        level=level,
        time=np.asarray(phi["time"].values) if "time" in phi.coords else np.arange(T, dtype=float),
        region=box,
        method="rays" if ray_set is not None else "arc-length",
        ku=float(ku),
        u_max=float(u_max),
        requested_step=requested,
        clipped=clipped,
        level_residual=resid,
        centroid=centroid,
        feature=side,
        length_units=str(phi.attrs.get("length_units", "")),
    )


# --------------------------------------------------------------------------------------------
# Algorithm 1
# --------------------------------------------------------------------------------------------


#: Why an FP could not be placed (``Projection.unplaced``): placed, no crossing of C2 at any
#: window, or only crossings whose orientation is against the reference gradient's.
UNPLACED_CODES: dict[int, str] = {
    0: "placed",
    1: "no crossing of C2",
    2: "only crossings against the reference gradient's orientation",
}


def _closest_crossings(
    lines: list[np.ndarray],
    p0: np.ndarray,
    d: np.ndarray,
    orient: Callable[[np.ndarray], np.ndarray] | None = None,
) -> tuple[np.ndarray, int, int]:
    """Per contour level, the position s on the line p0 + s d of its crossing closest to p0.

    ``lines`` holds, per level, the NaN-separated vertices of its contour polylines. The signed
    distance of every vertex to the line is computed; at every sign change along a polyline the
    two bracketing vertices are the closest contour points on either side of the line for that
    crossing, and the crossing is where the chord between them meets the line (Reed & Hover
    2014, §4.1). NaN where a level does not cross.

    ``orient``, if given, maps crossing positions s to True where the instance field has the
    reference gradient's orientation there (∂φ/∂s of the same sign as ∂φ̄/∂s at p̄); other
    crossings are discarded. Also returned: the number of levels whose closest crossing was
    discarded so (the unoriented rule would have taken it), and the number of crossings
    discarded in all.
    """
    n_lev = len(lines)
    out = np.full(n_lev, np.nan)
    sizes = [len(a) for a in lines]
    if sum(sizes) < 2:
        return out, 0, 0
    sep = np.full((1, 2), np.nan)
    pts = np.concatenate([np.concatenate([a, sep]) for a in lines])  # NaN rows split levels too
    lev = np.repeat(np.arange(n_lev), np.asarray(sizes) + 1)
    rx = pts[:, 0] - p0[0]
    ry = pts[:, 1] - p0[1]
    dist = ry * d[0] - rx * d[1]  # signed distance to the line (normal = (−d_y, d_x))
    along = rx * d[0] + ry * d[1]
    a = dist[:-1]
    b = dist[1:]
    with np.errstate(invalid="ignore"):
        ok = (a * b <= 0) & ((a != 0) | (b != 0))  # NaN pairs (line breaks) compare False
    k = np.flatnonzero(ok)
    if k.size == 0:
        return out, 0, 0
    a, b = a[k], b[k]
    den = a - b
    frac = np.divide(a, den, out=np.zeros_like(a), where=den != 0)
    sv = along[k] + frac * (along[k + 1] - along[k])
    lk = lev[k]
    n_wrong_first = n_wrong = 0
    if orient is not None:
        good = np.asarray(orient(sv), dtype=bool)
        n_wrong = int((~good).sum())
        if n_wrong:
            order = np.lexsort((np.abs(sv), lk))
            lo = lk[order]
            first = np.concatenate([[True], lo[1:] != lo[:-1]])
            n_wrong_first = int((~good[order][first]).sum())
            sv, lk = sv[good], lk[good]
            if sv.size == 0:
                return out, n_wrong_first, n_wrong
    order = np.lexsort((np.abs(sv), lk))
    lk = lk[order]
    first = np.concatenate([[True], lk[1:] != lk[:-1]])
    out[lk[first]] = sv[order][first]
    return out, n_wrong_first, n_wrong


def _median(v: np.ndarray) -> float:
    w = sorted(float(a) for a in v)
    n = len(w)
    return w[n // 2] if n % 2 else 0.5 * (w[n // 2 - 1] + w[n // 2])


def _orientation_test(
    grid: _Grid, f: np.ndarray, p0: np.ndarray, d: np.ndarray, sign: float
) -> Callable[[np.ndarray], np.ndarray]:
    """``s ↦ sign · (φ(p0 + (s + η) d) − φ(p0 + (s − η) d)) > 0`` on the bilinear interpolant.

    η = h/2 (h the larger grid spacing): a centred difference of the field along C2 across the
    crossing, resolving fronts down to about a cell apart.
    """
    eta = 0.5 * grid.h

    def test(sv: np.ndarray) -> np.ndarray:
        sv = np.asarray(sv, float)
        hi = grid.interp(f, p0[None, :] + (sv + eta)[:, None] * d[None, :])
        lo = grid.interp(f, p0[None, :] + (sv - eta)[:, None] * d[None, :])
        # at the grid's edge one side is NaN: fall back to a one-sided difference
        mid = grid.interp(f, p0[None, :] + sv[:, None] * d[None, :])
        diff = np.where(np.isfinite(hi) & np.isfinite(lo), hi - lo,
                        np.where(np.isfinite(hi), hi - mid, mid - lo))
        return np.nan_to_num(sign * diff, nan=0.0) > 0

    return test


def _project_point(
    grid: _Grid,
    f: np.ndarray,
    p0: np.ndarray,
    d: np.ndarray,
    levels: np.ndarray,
    window: int,
    max_window: int,
    sign: float = 0.0,
) -> tuple[float, int, int, int, int]:
    """Algorithm 1 at one site: ``(s, levels that crossed, widenings, skipped, unplaced)``.

    ``sign`` ≠ 0 keeps only crossings where ``sign · ∂φ/∂s > 0`` (the reference gradient's
    orientation); ``skipped`` counts the levels whose closest crossing had the other orientation
    (in the window finally used) and ``unplaced`` is a :data:`UNPLACED_CODES` key; s is NaN when
    nothing (of the right orientation) crosses.
    """
    if not (
        np.all(np.isfinite(p0))
        and grid.x[0] <= p0[0] <= grid.x[-1]
        and grid.y[0] <= p0[1] <= grid.y[-1]
    ):
        return math.nan, 0, 0, 0, 1
    orient = _orientation_test(grid, f, p0, d, sign) if sign else None
    half = window
    widen = 0
    wrong_seen = False
    while True:
        sy, sx = grid.window(p0, half)
        sub = f[sy, sx]
        skipped = 0
        if sub.shape[0] >= 2 and sub.shape[1] >= 2:
            s, skipped, n_wrong = _closest_crossings(
                _contour_lines(grid.X[sy, sx], grid.Y[sy, sx], sub, levels), p0, d, orient
            )
            wrong_seen = wrong_seen or n_wrong > 0
            found = s[np.isfinite(s)]
            if found.size:
                return _median(found), int(found.size), widen, skipped, 0
        covers = sy.start == 0 and sx.start == 0 and sy.stop == grid.ny and sx.stop == grid.nx
        if covers or half >= max_window:
            return math.nan, 0, widen, skipped, 2 if wrong_seen else 1
        half *= 2
        widen += 1


def _family_offsets(n_levels: int) -> np.ndarray:
    if n_levels < 1:
        raise ProjectionError(f"n_levels={n_levels} must be at least 1")
    return np.arange(n_levels) - 0.5 * (n_levels - 1)


@dataclass(frozen=True, eq=False)
class Projection:
    """FP perturbations of an ensemble (or one instance), Algorithm 1 with refinements.

    Attributes
    ----------
    references : References
    p_tilde : ndarray
        ``(M, T, N)`` scalar p̃ along C2 (mode ``constrained``), or ``(M, T, N, 2)`` 2-vector p̃
        (mode ``translation``). NaN where no crossing was found anywhere.
    positions : ndarray (M, T, N, 2)
        Instance FPs p_i,j: p̄ + ḡn p̃ (constrained) or p̄ + p̃ (translation).
    members : ndarray (M,)
        Member labels.
    excluded : ndarray (M,) bool
        Outlier realizations (P5), to leave out of identification.
    mode : {"constrained", "translation"}
    z_score : ndarray (M, 2)
        Largest robust z-score of each member's p̃ (column 0, excursion) and step Δp̃ (column 1,
        jump) against the ensemble.
    reasons : tuple of str
        Per member, why it was excluded ("" when kept).
    n_crossing : ndarray (M, T, N) int
        How many of the contour-family levels crossed (0 = FP not placed).
    widened : ndarray (M, T, N) int
        How many times the search window was doubled.
    skipped : ndarray (M, T, N) int
        Contour-family levels whose closest crossing was skipped for having the orientation
        opposite to the reference gradient's (another front, e.g. the far flank of a meander).
    unplaced : ndarray (M, T, N) int8
        Why an FP was not placed (:data:`UNPLACED_CODES`; 0 = placed).
    settings : dict
        The options used (window, n_levels, level_step, outlier_z, sigma_floor, jump_max).
    """

    references: References
    p_tilde: np.ndarray
    positions: np.ndarray
    members: np.ndarray
    excluded: np.ndarray
    mode: str = "constrained"
    z_score: np.ndarray | None = None
    reasons: tuple[str, ...] = ()
    n_crossing: np.ndarray | None = None
    widened: np.ndarray | None = None
    skipped: np.ndarray | None = None
    unplaced: np.ndarray | None = None
    settings: Mapping[str, Any] = field(default_factory=dict)

    @property
    def excluded_fraction(self) -> float:
        """Fraction of realizations excluded as outliers (P5)."""
        return float(np.mean(self.excluded)) if self.excluded.size else 0.0

    @property
    def missing(self) -> np.ndarray:
        """``(M, T, N)`` True where the FP could not be placed."""
        p = self.p_tilde if self.p_tilde.ndim == 3 else self.p_tilde[..., 0]
        return ~np.isfinite(p)

    def outputs(self) -> np.ndarray:
        """p̃ as ``(M, T, p)`` outputs: p = N (constrained) or 2N ordered x₀, y₀, x₁, y₁, ..."""
        if self.p_tilde.ndim == 3:
            return self.p_tilde
        M, T, N, _ = self.p_tilde.shape
        return self.p_tilde.reshape(M, T, 2 * N)

    def for_identification(self) -> xr.DataArray:
        """p̃ of the kept (non-excluded) members as a DataArray (member, time, site) for §4.2."""
        keep = ~self.excluded
        y = self.outputs()[keep]
        return xr.DataArray(
            y,
            dims=("member", "time", "site"),
            coords={
                "member": self.members[keep],
                "time": self.references.time,
                "site": np.arange(y.shape[2]),
            },
            name="p_tilde",
            attrs={
                "mode": self.mode,
                "level": self.references.level,
                "length_units": self.references.length_units,
            },
        )

    def _z(self, col: int) -> np.ndarray:
        if self.z_score is None:
            return np.full(self.members.size, np.nan)
        return np.asarray(self.z_score)[:, col]

    def to_xarray(self) -> xr.Dataset:
        """Dataset (member, time, site[, component]) with p̃, positions and the P5 bookkeeping."""
        coords: dict[str, Any] = {
            "member": self.members,
            "time": self.references.time,
            "site": np.arange(self.references.n_sites),
            "component": ["x", "y"],
        }
        pt_dims = (
            ("member", "time", "site")
            if self.p_tilde.ndim == 3
            else ("member", "time", "site", "component")
        )
        ds = xr.Dataset(
            {
                "p_tilde": (pt_dims, self.p_tilde),
                "position": (("member", "time", "site", "component"), self.positions),
                "excluded": ("member", self.excluded),
                "z_excursion": ("member", self._z(0)),
                "z_jump": ("member", self._z(1)),
                "reason": (
                    "member",
                    np.asarray(
                        self.reasons if self.reasons else [""] * self.members.size, dtype=str
                    ),
                ),
            },
            coords=coords,
            attrs={
                "mode": self.mode,
                "level": float(self.references.level),
                "excluded_fraction": self.excluded_fraction,
                "length_units": self.references.length_units,
                **{
                    k: (json.dumps(v) if v is None or isinstance(v, (list, tuple, dict)) else v)
                    for k, v in self.settings.items()
                },
            },
        )
        if self.n_crossing is not None:
            ds["n_crossing"] = (("member", "time", "site"), self.n_crossing)
        if self.widened is not None:
            ds["widened"] = (("member", "time", "site"), self.widened)
        if self.skipped is not None:
            ds["skipped_against_orientation"] = (("member", "time", "site"), self.skipped)
        if self.unplaced is not None:
            ds["unplaced"] = (("member", "time", "site"), self.unplaced)
            ds["unplaced"].attrs["flag_meanings"] = json.dumps(UNPLACED_CODES)
        return ds


def _robust_z(v: np.ndarray, floor: float) -> np.ndarray:
    """|v − median| / max(1.4826·MAD, floor) across axis 0 (members); NaN-aware."""
    med = np.nanmedian(v, axis=0)
    mad = np.nanmedian(np.abs(v - med), axis=0) * _MAD_TO_SIGMA
    sigma = np.maximum(np.nan_to_num(mad, nan=0.0), floor)
    return np.abs(v - med) / sigma


def _where(score: np.ndarray, i: int) -> str:
    """``step t, site j`` of member i's largest score (``score`` (M, T, N[, 2]))."""
    a = np.nan_to_num(np.asarray(score[i], float), nan=-np.inf)
    if a.ndim == 3:
        a = a.max(axis=-1)
    t, j = np.unravel_index(int(np.argmax(a)), a.shape)
    return f"step {int(t)}, site {int(j)}"


def _detect_outliers(
    p_tilde: np.ndarray,
    *,
    z_max: float,
    excursion_z: float,
    floor: float,
    jump_max: float | None,
    unplaced: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, tuple[str, ...]]:
    """P5 outlier realizations, each reason naming the rule that excluded it and where.

    A member is excluded when (a) some FP could not be placed — rule ``not placed``, saying
    whether nothing crossed C2 or only crossings against the reference gradient's orientation
    did (``unplaced``, :data:`UNPLACED_CODES`); (b) with M ≥ 3, the robust z-score of its step
    Δp̃(t) = p̃(t+1) − p̃(t) against the other members at the same step and site exceeds
    ``z_max`` anywhere (rule ``jump``), or that of p̃ itself exceeds ``excursion_z`` (rule
    ``excursion``) (median and 1.4826·MAD across members, the spread floored at ``floor``;
    vector p̃ is scored per component); (c) ``jump_max`` is given and |Δp̃| exceeds it
    anywhere (rule ``jump_max``). Each reason gives the step and site of the worst case.
    """
    M = p_tilde.shape[0]
    axes = tuple(range(1, p_tilde.ndim))
    missing_pts = ~np.isfinite(p_tilde)
    if missing_pts.ndim == 4:
        missing_pts = missing_pts.any(axis=-1)
    missing = np.any(missing_pts, axis=(1, 2))
    z = np.zeros(M)
    zj = np.zeros(M)
    zp = zs = None
    steps = np.diff(p_tilde, axis=1)
    if M >= 3:
        with np.errstate(invalid="ignore"), _quiet_nan_warnings():
            zp = _robust_z(p_tilde, floor)
            z = np.nanmax(
                np.where(np.isfinite(zp), zp, -np.inf).reshape(M, -1), axis=1, initial=0.0
            )
            if steps.shape[1] > 0:
                zs = _robust_z(steps, floor)
                zj = np.nanmax(
                    np.where(np.isfinite(zs), zs, -np.inf).reshape(M, -1), axis=1, initial=0.0
                )
    jump = np.zeros(M, dtype=bool)
    mag = None
    if jump_max is not None and steps.shape[1] > 0:
        mag = np.abs(steps) if steps.ndim == 3 else np.linalg.norm(steps, axis=-1)
        jump = np.any(np.nan_to_num(mag, nan=0.0) > jump_max, axis=tuple(range(1, mag.ndim)))
    reasons = []
    for i in range(M):
        r = []
        if missing[i]:
            t, j = np.argwhere(missing_pts[i])[0]
            code = int(unplaced[i, t, j]) if unplaced is not None else 1
            why = UNPLACED_CODES.get(code if code else 1, UNPLACED_CODES[1])
            n_miss = int(missing_pts[i].sum())
            r.append(f"not placed: {why} (first at step {int(t)}, site {int(j)}; "
                     f"{n_miss} FP{'s' if n_miss != 1 else ''})")
        if z[i] > excursion_z and zp is not None:
            r.append(f"excursion: p̃ z={z[i]:.3g}>{excursion_z:g} ({_where(zp, i)})")
        if zj[i] > z_max and zs is not None:
            r.append(f"jump: Δp̃ z={zj[i]:.3g}>{z_max:g} ({_where(zs, i)})")
        if jump[i] and mag is not None:
            r.append(f"jump_max: |Δp̃|>{jump_max:g} ({_where(mag, i)})")
        reasons.append("; ".join(r))
    excluded = np.array([bool(r) for r in reasons])
    return excluded, np.stack([z, zj], axis=-1), tuple(reasons)


class _quiet_nan_warnings:
    def __enter__(self) -> None:
        import warnings

        self._cm = warnings.catch_warnings()
        self._cm.__enter__()
        warnings.simplefilter("ignore", RuntimeWarning)

    def __exit__(self, *exc: object) -> None:
        self._cm.__exit__(*exc)


def _run_projection(
    blocks: Callable[[int], np.ndarray],
    n_members: int,
    grid: _Grid,
    refs: References,
    *,
    mode: str,
    window: int,
    n_levels: int,
    level_step: float | None,
    progress: bool,
    orientation: str = "reference",
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    T, N = refs.G.shape
    offsets = _family_offsets(n_levels)
    if level_step is None:
        delta = DEFAULT_LEVEL_STEP_CELLS * grid.h * refs.G  # (T, N)
    else:
        if not level_step > 0:
            raise ProjectionError(f"level_step={level_step} must be positive")
        delta = np.full((T, N), float(level_step))
    max_window = max(grid.nx, grid.ny)
    shape = (n_members, T, N) if mode == "constrained" else (n_members, T, N, 2)
    p_tilde = np.full(shape, np.nan)
    positions = np.full((n_members, T, N, 2), np.nan)
    n_cross = np.zeros((n_members, T, N), dtype=np.int64)
    widened = np.zeros((n_members, T, N), dtype=np.int64)
    skipped = np.zeros((n_members, T, N), dtype=np.int64)
    unplaced = np.zeros((n_members, T, N), dtype=np.int8)
    # the orientation each crossing must have: ∂φ/∂s of the sign of ∂φ̄/∂s = ḡn·d at p̄ (+1 in
    # constrained mode, where d = ḡn); 0 (no rule) where C2 runs nearly along the front
    sign = np.ones((T, N)) if orientation == "reference" else np.zeros((T, N))
    if mode == "translation":
        if refs.centroid is None or not np.all(np.isfinite(refs.centroid)):
            raise ProjectionError(
                "translation mode needs References.centroid at every step (build the references"
                " with reference_frontal_points, with the feature inside the region)"
            )
        arm = refs.p_bar - refs.centroid[:, None, :]  # p̄_j − c̄
        arm_len = np.linalg.norm(arm, axis=-1)
        if np.any(arm_len <= 0):
            t, j = np.argwhere(arm_len <= 0)[0]
            raise ProjectionError(
                f"reference FP of site {j} at step {t} coincides with the feature centroid"
            )
        direction = arm / arm_len[..., None]
        box = refs.region
        if orientation == "reference":
            dot = np.sum(direction * refs.g_n, axis=-1)
            sign = np.where(np.abs(dot) > 0.2, np.sign(dot), 0.0)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=n_members * T, desc="projecting", unit="step", leave=False)
    try:
        for i in range(n_members):
            block = np.asarray(blocks(i), dtype=float)
            if block.shape[0] != T:
                raise ProjectionError(
                    f"member {i} has {block.shape[0]} steps but the references have {T}"
                )
            for t in range(T):
                f = block[t]
                levels_t = refs.level + delta[t][:, None] * offsets[None, :]
                if mode == "constrained":
                    for j in range(N):
                        s, nc, w, sk, un = _project_point(
                            grid,
                            f,
                            refs.p_bar[t, j],
                            refs.g_n[t, j],
                            levels_t[j],
                            window,
                            max_window,
                            sign[t, j],
                        )
                        p_tilde[i, t, j] = s
                        n_cross[i, t, j] = nc
                        widened[i, t, j] = w
                        skipped[i, t, j] = sk
                        unplaced[i, t, j] = un
                    positions[i, t] = refs.p_bar[t] + p_tilde[i, t][:, None] * refs.g_n[t]
                else:
                    c = _feature_centroid(
                        grid, f, refs.level, box if box is not None else grid.box, refs.feature
                    )
                    for j in range(N):
                        p0 = c + arm[t, j]
                        s, nc, w, sk, un = _project_point(
                            grid, f, p0, direction[t, j], levels_t[j], window, max_window,
                            sign[t, j],
                        )
                        n_cross[i, t, j] = nc
                        widened[i, t, j] = w
                        skipped[i, t, j] = sk
                        unplaced[i, t, j] = un
                        pos = p0 + s * direction[t, j]
                        positions[i, t, j] = pos
                        p_tilde[i, t, j] = pos - refs.p_bar[t, j]
                if bar is not None:
                    bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    return p_tilde, positions, n_cross, widened, skipped, unplaced


def _projection_settings(
    grid: _Grid,
    window: int,
    n_levels: int,
    level_step: float | None,
    outlier_z: float,
    excursion_z: float,
    sigma_floor: float | None,
    jump_max: float | None,
    orientation: str = "reference",
) -> dict[str, Any]:
    if orientation not in ("reference", "any"):
        raise ProjectionError(f"orientation={orientation!r} must be 'reference' or 'any'")
    if int(window) != window or window < 1:
        raise ProjectionError(f"window={window} must be a positive integer number of grid cells")
    if not outlier_z > 0 or not excursion_z > 0:
        raise ProjectionError(
            f"outlier_z={outlier_z} and excursion_z={excursion_z} must be positive"
        )
    floor = DEFAULT_SIGMA_FLOOR_CELLS * grid.h if sigma_floor is None else float(sigma_floor)
    if floor < 0:
        raise ProjectionError(f"sigma_floor={sigma_floor} must be non-negative")
    if jump_max is not None and not jump_max > 0:
        raise ProjectionError(f"jump_max={jump_max} must be positive")
    return {
        "window": int(window),
        "n_levels": int(n_levels),
        "level_step": level_step,
        "outlier_z": float(outlier_z),
        "excursion_z": float(excursion_z),
        "sigma_floor": float(floor),
        "jump_max": jump_max,
        "orientation": orientation,
    }


def project(
    ensemble: xr.Dataset | xr.DataArray,
    references: References,
    *,
    members: Sequence[int] | None = None,
    mode: Mode = "constrained",
    window: int = DEFAULT_WINDOW_CELLS,
    n_levels: int = DEFAULT_N_LEVELS,
    level_step: float | None = None,
    outlier_z: float = DEFAULT_OUTLIER_Z,
    excursion_z: float = DEFAULT_EXCURSION_Z,
    sigma_floor: float | None = None,
    jump_max: float | None = None,
    orientation: Orientation = "reference",
    progress: bool = False,
    **kwargs: Any,
) -> Projection:
    """Project every realization onto the C2 lines: Algorithm 1 with the §4.1 refinements.

    For member i, step t and site j (constrained mode, §3.1):

    1. Contour φ_i(t) with contourpy on the ``(2w+1)²``-node window around p̄_j(t) (w =
       ``window`` cells) at the contour family Φ_k = Φ + (k − (n−1)/2)·δ, k = 0..n−1, where
       δ = ``level_step`` or, by default, ``DEFAULT_LEVEL_STEP_CELLS``·h·G_j(t) (levels that
       shift a front of gradient G by a quarter cell each).
    2. For each level, every crossing of its polylines with C2 = {p̄_j + s ḡn_j}: at each sign
       change of the vertices' signed distance to C2, the chord between the two closest
       vertices on either side meets C2 at s. Keep the crossing closest to p̄_j.
    3. p̃_i,j(t) = median over the levels that crossed. With n odd and one monotone crossing,
       this is exactly the Φ-level crossing; spurious crossings seen by a minority of the family
       (an eddy whose peak stays below Φ, grid noise) do not move it.
    4. If no level crosses, double the window and repeat, up to the whole grid; if still
       nothing, p̃ = NaN (the member is then excluded, P5).

    Translation mode (§3.2): p_i,j = p̄_j + p̃_i,j with a 2-vector p̃. FPs sit along fixed
    directions from the feature centroid: c_i = centroid of the feature side of the Φ-level of
    φ_i inside the region, and p_i,j is the crossing of the Φ-contour family with the line
    through c_i + (p̄_j − c̄) along (p̄_j − c̄)/|p̄_j − c̄| (steps 1–4 with that line for C2).
    A feature translated rigidly by d gives p̃ = d at every site. Along a straight front the
    along-front component is unobservable from one site (the paper's remark that this model
    needs coupling); use it for compact features.

    Outliers (P5). A realization is excluded when one of its FPs cannot be placed, when it
    jumps — the robust z-score of a step Δp̃_i,j(t) against the ensemble's steps at the same
    (t, j) exceeds ``outlier_z`` — or when it strays — the robust z-score of p̃_i,j(t) exceeds
    ``excursion_z`` — or, if given, when |Δp̃| > ``jump_max``. Robust z = |v − median| /
    max(1.4826·MAD, ``sigma_floor``) across members. Jumps are what a vehicle cannot follow (the
    front broke down, the FP switched to another contour); the excursion threshold is higher
    because the spread of p̃ across an ensemble is often heavy-tailed (a member with a large
    meander is legitimate). Excluded members keep their p̃ in the result;
    :meth:`Projection.for_identification` leaves them out.

    Parameters
    ----------
    ensemble : xarray.Dataset
        ``phi(member, time, y, x)``.
    references : References
        From :func:`reference_frontal_points` (or built by hand; translation mode needs
        ``centroid``).
    members : sequence of int, optional
        Member labels to project; default all.
    mode : {"constrained", "translation"}
    window : int
        Half-width w of the search window, grid cells.
    n_levels : int
        Size n of the contour family (1 = plain Algorithm 1).
    level_step : float, optional
        Family spacing δ in field units (default from G, see above).
    outlier_z : float
        Robust z threshold of the steps Δp̃ (jumps). Default 10: with M = 25 members the
        1.4826·MAD spread has relative standard error ≈ 1.17/√M ≈ 0.23, so even a spread
        underestimated by two standard errors keeps a Gaussian member below threshold with
        probability ≈ 1 − 35 000 × P(|Z| > 5.4) > 0.99 over 176 steps × 8 sites × 25 members.
    excursion_z : float
        Robust z threshold of p̃ itself (default 20, see above).
    sigma_floor : float, optional
        Floor of the robust spread; default ``DEFAULT_SIGMA_FLOOR_CELLS``·h, the resolution of
        a contour crossing, so members that agree to within the grid do not make z explode.
    jump_max : float, optional
        Also exclude a member whose |Δp̃| exceeds this length in one step.
    progress : bool
        Show a tqdm bar on stderr.

    Returns
    -------
    Projection

    References
    ----------
    Reed & Hover (2014) Algorithm 1 and §4.1; Gallagher & Wise (1981) for the median filter.
    """
    _check_options(kwargs, "project")
    if mode not in ("constrained", "translation"):
        raise ProjectionError(f"mode={mode!r} must be 'constrained' or 'translation'")
    phi = _as_phi(ensemble)
    grid = _grid_of(phi)
    idx = _member_index(phi, members)
    labels = _member_labels(phi)[idx]
    if phi.sizes["time"] != references.n_steps:
        raise ProjectionError(
            f"ensemble has {phi.sizes['time']} steps but the references have {references.n_steps}"
        )
    settings = _projection_settings(
        grid, window, n_levels, level_step, outlier_z, excursion_z, sigma_floor, jump_max,
        orientation,
    )

    def block(i: int) -> np.ndarray:
        return np.asarray(phi.isel(member=int(idx[i])).values)

    p_tilde, positions, n_cross, widened, skipped, unplaced = _run_projection(
        block,
        idx.size,
        grid,
        references,
        mode=mode,
        window=int(window),
        n_levels=n_levels,
        level_step=level_step,
        progress=progress,
        orientation=orientation,
    )
    excluded, z, reasons = _detect_outliers(
        p_tilde,
        z_max=settings["outlier_z"],
        excursion_z=settings["excursion_z"],
        floor=settings["sigma_floor"],
        jump_max=jump_max,
        unplaced=unplaced,
    )
    return Projection(
        references=references,
        p_tilde=p_tilde,
        positions=positions,
        members=np.asarray(labels),
        excluded=excluded,
        mode=mode,
        z_score=z,
        reasons=reasons,
        n_crossing=n_cross,
        widened=widened,
        skipped=skipped,
        unplaced=unplaced,
        settings=settings,
    )


def project_instance(
    field: xr.DataArray | xr.Dataset,
    references: References,
    *,
    instance: int = 0,
    mode: Mode = "constrained",
    window: int = DEFAULT_WINDOW_CELLS,
    n_levels: int = DEFAULT_N_LEVELS,
    level_step: float | None = None,
    jump_max: float | None = None,
    orientation: Orientation = "reference",
    **kwargs: Any,
) -> Projection:
    """Ground-truth FPs of one held-out instance φ_o by the same omniscient projector (§2.3).

    Parameters
    ----------
    field : xarray.DataArray
        φ_o with dims ``(time, y, x)`` (a Dataset with such a ``phi``, or a one-member ensemble,
        is accepted too).
    references : References
        The references designed on the identification members.
    instance : int
        Member label recorded in the result.
    mode, window, n_levels, level_step, jump_max
        As in :func:`project`. No ensemble z-score exists for one instance: it is "excluded"
        only when an FP cannot be placed or ``jump_max`` is exceeded.

    Returns
    -------
    Projection
        With M = 1: ``p_tilde[0]`` is the (T, N) truth p̃_o, ``positions[0]`` the (T, N, 2) p_o.
    """
    _check_options(kwargs, "project_instance")
    if mode not in ("constrained", "translation"):
        raise ProjectionError(f"mode={mode!r} must be 'constrained' or 'translation'")
    if isinstance(field, xr.Dataset) and "phi" in field.data_vars and "member" in field["phi"].dims:
        if field.sizes["member"] != 1:
            raise ProjectionError(
                f"project_instance got an ensemble of {field.sizes['member']} members;"
                " pass one instance"
            )
        field = field["phi"].isel(member=0)
    if isinstance(field, xr.DataArray) and "member" in field.dims:
        if field.sizes["member"] != 1:
            raise ProjectionError(
                f"project_instance got {field.sizes['member']} members; pass one instance"
            )
        field = field.isel(member=0)
    fa = _as_field3(field, "instance field")
    grid = _grid_of(fa)
    if fa.sizes["time"] != references.n_steps:
        raise ProjectionError(
            f"instance field has {fa.sizes['time']} steps but the references have"
            f" {references.n_steps}"
        )
    settings = _projection_settings(
        grid, window, n_levels, level_step, DEFAULT_OUTLIER_Z, DEFAULT_EXCURSION_Z, None, jump_max,
        orientation,
    )
    values = np.asarray(fa.values)
    p_tilde, positions, n_cross, widened, skipped, unplaced = _run_projection(
        lambda i: values,
        1,
        grid,
        references,
        mode=mode,
        window=int(window),
        n_levels=n_levels,
        level_step=level_step,
        progress=False,
        orientation=orientation,
    )
    excluded, z, reasons = _detect_outliers(
        p_tilde, z_max=math.inf, excursion_z=math.inf, floor=0.0, jump_max=jump_max,
        unplaced=unplaced,
    )
    return Projection(
        references=references,
        p_tilde=p_tilde,
        positions=positions,
        members=np.array([instance]),
        excluded=excluded,
        mode=mode,
        z_score=np.full((1, 2), np.nan),
        reasons=reasons,
        n_crossing=n_cross,
        widened=widened,
        skipped=skipped,
        unplaced=unplaced,
        settings=settings,
    )


# --------------------------------------------------------------------------------------------
# Constraint report P1–P6
# --------------------------------------------------------------------------------------------


def constraint_report(
    ensemble: xr.Dataset | xr.DataArray,
    projection: Projection,
    *,
    kappa: float | None = None,
    eps: float = DEFAULT_EPS,
    r: float | None = None,
    u_max: float | None = None,
    n_delta: int = 9,
    **kwargs: Any,
) -> xr.Dataset:
    """The Table 1 constraints P1–P6 of a projection, as an xarray.Dataset.

    Statistics over instances use the kept (non-excluded) members — all members if every one
    was excluded (attribute ``statistics_over`` says which); P5 reports the excluded ones.

    * P1 ``p1_fraction`` (site): fraction of instance FPs with |∇φ_i(p_i)| ≥ κ (p in a
      gradient area); ``p1_contrast`` (site): median G over the RMS of |∇φ̄| in the region and
      all steps (> 1: the site is on a front, not in the background).
    * P2 ``p2_fraction`` (site): fraction of instance steps with |p_i(t+1) − p_i(t)| ≤ u_max;
      ``p2_speed_max`` (site); ``p2_reference_clipped`` (site): steps of p̄ clipped to K_u u_max.
    * P3a ``p3a_G_min`` (site), ``p3a_fraction`` (site): fraction of steps with G = |∇φ̄(p̄)| ≥ κ.
    * P3b ``p3b_fraction`` (site): fraction of instances (member, step) with
      max_{|Δ|≤r} ‖∇φ_i(p_i + Δ ḡn) − ḡ‖ ≤ εκ, Δ along C2 at ``n_delta`` points (as in the
      paper's §6.2.1), ḡ = G ḡn; ``p3b_deviation`` (member, time, site) is that max over κ.
    * P4 ``p4_p_bar_speed_mean/max`` (site) |p̄(t+1) − p̄(t)| per step, ``p4_g_n_turn_mean/max``
      (site) the angle between ḡn(t+1) and ḡn(t) [rad per step], ``p4_G_rel_change_max`` (site)
      |ΔG|/G per step, and ``p4_ratio`` (site) = mean |Δp̄| / mean |Δp̃| (≪ 1 when the reference
      moves slowly relative to the perturbations the vehicles must follow).
    * P5 ``p5_excluded`` (member), ``p5_z`` (member), ``p5_reason`` (member: the rule that
      excluded it and where), ``p5_excluded_fraction``, ``p5_missing_fraction`` (FPs that could
      not be placed), ``p5_skipped_fraction`` (site): fraction of the kept instance FPs at which
      a nearer crossing of C2 against the reference gradient's orientation was skipped (another
      front, e.g. a meander's far flank).
    * Amplitude ``amplitude_rms`` (site): RMS of p̃ over the kept members and steps, in length
      units and ``amplitude_rms_cells`` (site) in grid cells h (the size of the perturbations the
      vehicles follow, §5.2).
    * P6 ``p6_corr`` (site, site_b): correlation coefficients of p̃ pooled over the kept members
      and steps (np.corrcoef of the (M·T, N) samples); ``p6_corr_member`` (member, site, site_b)
      per realization over time, as in the paper's Figs. 3b, 5b, 8b. In translation mode the
      "sites" are the 2N outputs of :meth:`Projection.outputs`.

    Parameters
    ----------
    ensemble : xarray.Dataset
        The ensemble that was projected.
    projection : Projection
    kappa : float, optional
        κ; default half the median reference gradient, median_{t,j} G / 2: P3a then flags
        the steps and sites where the reference front is less than half as strong as typical.
    eps : float
        ε of P3b. The default 0.5 with the default κ tolerates instance-gradient errors up to a
        quarter of the typical front gradient — a measurement gain within [0.75, 1.25] of
        nominal at a typical site, well inside the [0, 2] sector of §6.2.1.
    r : float, optional
        r of P3b; default ``DEFAULT_R_CELLS`` grid cells.
    u_max : float, optional
        Default: the references' u_max, else ``DEFAULT_U_MAX_CELLS`` grid cells per step.
    n_delta : int
        Sample points of Δ ∈ [−r, r].

    Returns
    -------
    xarray.Dataset
        Variables as listed; attrs hold κ, ε, r, u_max and how each default was derived.

    References
    ----------
    Reed & Hover (2014) Table 1, §2.2, §2.5, §4.1, §6.2.1.
    """
    _check_options(kwargs, "constraint_report")
    phi = _as_phi(ensemble)
    grid = _grid_of(phi)
    refs = projection.references
    T, N = refs.G.shape
    if phi.sizes["time"] != T:
        raise ProjectionError(f"ensemble has {phi.sizes['time']} steps but the projection has {T}")
    idx = _member_index(phi, projection.members)
    keep = ~projection.excluded
    over = "kept members"
    if not keep.any():  # every member excluded: still describe them, and say so
        keep = np.ones_like(keep)
        over = "all members (every member was excluded)"
    derived: dict[str, str] = {}
    fbar = np.asarray(reference_field(phi, members=projection.members).values, dtype=float)
    gxb, gyb = grid.gradient(fbar)
    sy, sx = grid.box_slices(refs.region if refs.region is not None else grid.box, pad=0)
    with _quiet_nan_warnings():
        g_rms = float(np.sqrt(np.nanmean(np.hypot(gxb, gyb)[:, sy, sx] ** 2)))
    del fbar, gxb, gyb
    if kappa is None:
        kappa = 0.5 * float(np.median(refs.G))
        derived["kappa"] = "half the median reference gradient G"
    if r is None:
        r = DEFAULT_R_CELLS * grid.h
        derived["r"] = f"{DEFAULT_R_CELLS:g} grid cells"
    if u_max is None:
        if math.isfinite(refs.u_max):
            u_max = refs.u_max
            derived["u_max"] = "from the references"
        else:
            u_max = DEFAULT_U_MAX_CELLS * grid.h
            derived["u_max"] = f"{DEFAULT_U_MAX_CELLS:g} grid cells per step"
    if not kappa > 0 or not eps > 0 or not r >= 0 or not u_max > 0 or n_delta < 1:
        raise ProjectionError(
            "need kappa > 0, eps > 0, r >= 0, u_max > 0, n_delta >= 1"
            f" (got {kappa}, {eps}, {r}, {u_max}, {n_delta})"
        )

    M = projection.members.size
    pos = projection.positions  # (M, T, N, 2)
    g_ref = refs.G[..., None] * refs.g_n  # ḡ (T, N, 2)
    deltas = np.linspace(-r, r, n_delta) if n_delta > 1 else np.zeros(1)
    grad_mag = np.full((M, T, N), np.nan)
    dev = np.full((M, T, N), np.nan)
    for i in range(M):
        block = np.asarray(phi.isel(member=int(idx[i])).values, dtype=float)
        for t in range(T):
            if not np.any(np.isfinite(pos[i, t, :, 0])):
                continue
            gx, gy = grid.gradient(block[t])
            pts = (
                pos[i, t][:, None, :] + deltas[None, :, None] * refs.g_n[t][:, None, :]
            )  # (N, D, 2)
            flat = pts.reshape(-1, 2)
            safe = np.where(np.isfinite(flat), flat, grid.x[0])
            gvals = np.stack([grid.interp(gx, safe), grid.interp(gy, safe)], axis=-1).reshape(
                N, -1, 2
            )
            gvals[~np.isfinite(pts[..., 0])] = np.nan
            here = np.where(np.isfinite(pos[i, t]), pos[i, t], grid.x[0])
            g0 = np.stack([grid.interp(gx, here), grid.interp(gy, here)], axis=-1)
            g0[~np.isfinite(pos[i, t, :, 0])] = np.nan
            grad_mag[i, t] = np.linalg.norm(g0, axis=-1)
            d = np.linalg.norm(gvals - g_ref[t][:, None, :], axis=-1)  # (N, D)
            with _quiet_nan_warnings():
                dev[i, t] = np.nanmax(d, axis=1) / kappa
            dev[i, t][~np.isfinite(pos[i, t, :, 0])] = np.nan

    def frac(ok: np.ndarray, valid: np.ndarray, axes: tuple[int, ...]) -> np.ndarray:
        n = valid.sum(axis=axes)
        return np.where(n > 0, (ok & valid).sum(axis=axes) / np.maximum(n, 1), np.nan)

    kept_valid = np.isfinite(grad_mag) & keep[:, None, None]
    p1 = frac(grad_mag >= kappa, kept_valid, (0, 1))
    speed = np.linalg.norm(np.diff(pos, axis=1), axis=-1)  # (M, T-1, N)
    sp_valid = np.isfinite(speed) & keep[:, None, None]
    p2 = frac(speed <= u_max, sp_valid, (0, 1))
    with _quiet_nan_warnings():
        p2max = (
            np.nanmax(np.where(sp_valid, speed, np.nan), axis=(0, 1))
            if speed.size
            else np.full(N, np.nan)
        )
    p3a = np.mean(refs.G >= kappa, axis=0)
    dev_valid = np.isfinite(dev) & keep[:, None, None]
    p3b = frac(dev <= eps, dev_valid, (0, 1))

    dp = np.linalg.norm(np.diff(refs.p_bar, axis=0), axis=-1)  # (T-1, N)
    cosang = np.clip(np.sum(refs.g_n[1:] * refs.g_n[:-1], axis=-1), -1, 1)
    turn = np.arccos(cosang)
    dG = np.abs(np.diff(refs.G, axis=0)) / refs.G[:-1]
    y = projection.outputs()
    dpt = np.diff(projection.p_tilde, axis=1)
    dpt_mag = np.abs(dpt) if dpt.ndim == 3 else np.linalg.norm(dpt, axis=-1)
    with _quiet_nan_warnings():
        pert_speed = (
            np.nanmean(np.where(keep[:, None, None], dpt_mag, np.nan), axis=(0, 1))
            if dpt.size
            else np.full(N, np.nan)
        )
    empty = np.full(N, np.nan)
    p4 = {
        "p4_p_bar_speed_mean": dp.mean(axis=0) if T > 1 else empty,
        "p4_p_bar_speed_max": dp.max(axis=0) if T > 1 else empty,
        "p4_g_n_turn_mean": turn.mean(axis=0) if T > 1 else empty,
        "p4_g_n_turn_max": turn.max(axis=0) if T > 1 else empty,
        "p4_G_rel_change_max": dG.max(axis=0) if T > 1 else empty,
    }
    with np.errstate(invalid="ignore", divide="ignore"):
        p4["p4_ratio"] = p4["p4_p_bar_speed_mean"] / pert_speed

    P = y.shape[2]
    corr = np.full((P, P), np.nan)
    samples = y[keep].reshape(-1, P)
    samples = samples[np.all(np.isfinite(samples), axis=1)]
    if samples.shape[0] > 1:
        with np.errstate(invalid="ignore", divide="ignore"):
            corr = np.atleast_2d(np.corrcoef(samples, rowvar=False))
    corr_m = np.full((M, P, P), np.nan)
    for i in range(M):
        yi = y[i][np.all(np.isfinite(y[i]), axis=1)]
        if yi.shape[0] > 1:
            with np.errstate(invalid="ignore", divide="ignore"):
                corr_m[i] = np.atleast_2d(np.corrcoef(yi, rowvar=False))

    site_out = np.arange(P)
    pk = projection.p_tilde[keep]
    pk2 = pk**2 if pk.ndim == 3 else np.sum(pk**2, axis=-1)
    with _quiet_nan_warnings():
        amp = np.sqrt(np.nanmean(pk2, axis=(0, 1))) if pk2.size else np.full(N, np.nan)
        skipped = (
            np.nanmean(np.where(np.isfinite(pk2), projection.skipped[keep] > 0, np.nan),
                       axis=(0, 1))
            if projection.skipped is not None and pk2.size
            else np.full(N, np.nan)
        )
    ds = xr.Dataset(
        {
            "p1_fraction": ("site", p1),
            "p1_contrast": (
                "site",
                np.median(refs.G, axis=0) / g_rms if g_rms > 0 else np.full(N, np.inf),
            ),
            "p2_fraction": ("site", p2),
            "p2_speed_max": ("site", p2max),
            "p2_reference_clipped": ("site", refs.clipped.sum(axis=0).astype(np.int64)),
            "p2_reference_step_max": (
                "site",
                (
                    np.nanmax(
                        np.where(np.isfinite(refs.requested_step), refs.requested_step, -np.inf),
                        axis=0,
                    )
                    if T > 1
                    else empty
                ),
            ),
            "p3a_G_min": ("site", refs.G.min(axis=0)),
            "p3a_fraction": ("site", p3a),
            "p3b_fraction": ("site", p3b),
            "p3b_deviation": (("member", "time", "site"), dev),
            **{k: ("site", v) for k, v in p4.items()},
            "p5_excluded": ("member", projection.excluded),
            "p5_z_excursion": ("member", projection._z(0)),
            "p5_z_jump": ("member", projection._z(1)),
            "p5_reason": (
                "member",
                np.asarray(projection.reasons if projection.reasons else [""] * M, dtype=str),
            ),
            "p5_excluded_fraction": ((), projection.excluded_fraction),
            "p5_missing_fraction": ((), float(np.mean(projection.missing))),
            "p5_skipped_fraction": ("site", skipped),
            "amplitude_rms": ("site", amp),
            "amplitude_rms_cells": ("site", amp / grid.h),
            "p6_corr": (("output", "output_b"), corr),
            "p6_corr_member": (("member", "output", "output_b"), corr_m),
        },
        coords={
            "site": np.arange(N),
            "member": projection.members,
            "time": refs.time,
            "output": site_out,
            "output_b": site_out,
        },
        attrs={
            "kappa": float(kappa),
            "gradient_rms": g_rms,
            "eps": float(eps),
            "r": float(r),
            "u_max": float(u_max),
            "ku": float(refs.ku),
            "level": float(refs.level),
            "mode": projection.mode,
            "n_members": int(M),
            "n_kept": int((~projection.excluded).sum()),
            "statistics_over": over,
            "length_units": refs.length_units,
            "grid_h": float(grid.h),
            "derived": json.dumps(derived),
        },
    )
    return ds


def _fmt(v: float, kind: str) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "—"
    if kind == "pct":
        return f"{100 * v:.0f}%"
    if kind == "num" and v != 0 and (abs(v) < 1e-3 or abs(v) >= 1e5):
        return f"{v:.2e}"
    if kind == "int":
        return f"{int(v)}"
    return f"{v:.3g}"


def format_report(report: xr.Dataset) -> str:
    """The P1–P6 report as a printable table (one column per site, plus "all")."""
    a = report.attrs
    N = report.sizes["site"]
    rows: list[tuple[str, np.ndarray, str, str]] = [
        ("P1  |∇φ_i(p_i)| ≥ κ", report["p1_fraction"].values, "pct", "mean"),
        ("P1  front contrast G/rms|∇φ̄|", report["p1_contrast"].values, "num", "min"),
        ("P2  instance speed ≤ u_max", report["p2_fraction"].values, "pct", "mean"),
        ("P2  max instance speed", report["p2_speed_max"].values, "num", "max"),
        ("P2  p̄ steps clipped", report["p2_reference_clipped"].values, "int", "sum"),
        ("P2  max requested p̄ step", report["p2_reference_step_max"].values, "num", "max"),
        ("P3a min G = |∇φ̄(p̄)|", report["p3a_G_min"].values, "num", "min"),
        ("P3a G ≥ κ", report["p3a_fraction"].values, "pct", "mean"),
        ("P3b ‖∇φ_i − ḡ‖ ≤ εκ", report["p3b_fraction"].values, "pct", "mean"),
        ("P4  mean |Δp̄| per step", report["p4_p_bar_speed_mean"].values, "num", "mean"),
        ("P4  max ḡn turn [rad/step]", report["p4_g_n_turn_max"].values, "num", "max"),
        ("P4  max |ΔG|/G per step", report["p4_G_rel_change_max"].values, "num", "max"),
        ("P4  |Δp̄| / |Δp̃|", report["p4_ratio"].values, "num", "mean"),
    ]
    if "amplitude_rms" in report:
        rows.append(("RMS p̃", report["amplitude_rms"].values, "num", "mean"))
        rows.append(("RMS p̃ [grid cells]", report["amplitude_rms_cells"].values, "num", "mean"))
    if "p5_skipped_fraction" in report:
        rows.append(("P5  crossing against ḡ skipped", report["p5_skipped_fraction"].values,
                     "pct", "mean"))
    corr = report["p6_corr"].values
    if a.get("mode") == "constrained" and corr.shape[0] == N and N > 1:
        nb = np.array([corr[j, j + 1] for j in range(N - 1)] + [np.nan])
        first = corr[0]
        rows.append(("P6  corr(site, site+1)", nb, "num", "mean"))
        rows.append(("P6  corr(site 0, site)", first, "num", "mean"))
    width = 31
    col = 10
    head = f"{'constraint':<{width}}" + "".join(f"{j:>{col}}" for j in range(N)) + f"{'all':>{col}}"
    lines = [
        "Projector constraints (Reed & Hover 2014, Table 1)"
        f"   mode={a.get('mode')}  Φ={a.get('level'):.6g}",
        f"κ={a.get('kappa'):.4g}  ε={a.get('eps'):.3g}  r={a.get('r'):.4g}"
        f"  u_max={a.get('u_max'):.4g}  K_u={a.get('ku'):.3g}  [{a.get('length_units', '')}]",
        f"members kept {a.get('n_kept')} of {a.get('n_members')};"
        f" instance statistics over {a.get('statistics_over', 'kept members')}",
        head,
        "-" * len(head),
    ]
    for name, vals, kind, agg in rows:
        vals = np.asarray(vals, dtype=float)
        fin = vals[np.isfinite(vals)]
        if fin.size == 0:
            tot = math.nan
        elif agg == "mean":
            tot = float(fin.mean())
        elif agg == "max":
            tot = float(fin.max())
        elif agg == "min":
            tot = float(fin.min())
        else:
            tot = float(fin.sum())
        lines.append(
            f"{name:<{width}}"
            + "".join(f" {_fmt(float(v), kind):>{col - 1}}" for v in vals)
            + f" {_fmt(tot, kind):>{col - 1}}"
        )
    excl = report["p5_excluded"].values
    lines.append("-" * len(head))
    lines.append(
        f"P5  excluded realizations: {int(excl.sum())} of {excl.size}"
        f" ({100 * float(report['p5_excluded_fraction']):.1f}%);"
        f" FPs not placed: {100 * float(report['p5_missing_fraction']):.2f}%"
    )
    for m, reason in zip(report["member"].values[excl], report["p5_reason"].values[excl]):
        lines.append(f"      member {m}: {reason}")
    if a.get("derived") and a["derived"] != "{}":
        lines.append(
            "defaults: " + "; ".join(f"{k} = {v}" for k, v in json.loads(a["derived"]).items())
        )
    return "\n".join(lines)


# --------------------------------------------------------------------------------------------
# Slices along C2 (Figs. 7 and 9)
# --------------------------------------------------------------------------------------------


def slices_along_c2(
    ensemble: xr.Dataset | xr.DataArray,
    references: References,
    step: int,
    *,
    members: Sequence[int] | None = None,
    half_width: float | None = None,
    n_points: int = 81,
    **kwargs: Any,
) -> xr.DataArray:
    """φ_i along each C2 line at one step: φ_i(p̄_j + s ḡn_j), s ∈ [−half_width, half_width].

    Parameters
    ----------
    ensemble : xarray.Dataset
    references : References
    step : int
        Index of the time step.
    members : sequence of int, optional
        Member labels; default all.
    half_width : float, optional
        Default 10 grid cells.
    n_points : int
        Samples along each line.

    Returns
    -------
    xarray.DataArray
        Dims (member, site, s), bilinear samples; coords s [length units], attrs Φ, step and the
        reference gradient G per site (``G`` coordinate), so ``Φ + G s`` is the reference slope
        of Fig. 9.

    References
    ----------
    Reed & Hover (2014) Figs. 7 and 9.
    """
    _check_options(kwargs, "slices_along_c2")
    phi = _as_phi(ensemble)
    grid = _grid_of(phi)
    T = references.n_steps
    if not 0 <= step < T or phi.sizes["time"] != T:
        raise ProjectionError(
            f"step {step} is outside the epoch of {T} steps (ensemble has {phi.sizes['time']})"
        )
    if half_width is None:
        half_width = 10.0 * grid.h
    if not half_width > 0 or n_points < 2:
        raise ProjectionError(
            f"need half_width > 0 and n_points >= 2 (got {half_width}, {n_points})"
        )
    idx = _member_index(phi, members)
    s = np.linspace(-half_width, half_width, n_points)
    pts = references.p_bar[step][:, None, :] + s[None, :, None] * references.g_n[step][:, None, :]
    f = np.asarray(phi.isel(member=idx, time=step).values, dtype=float)  # (M, ny, nx)
    vals = grid.interp(f, pts.reshape(-1, 2)).reshape(idx.size, references.n_sites, n_points)
    return xr.DataArray(
        vals,
        dims=("member", "site", "s"),
        coords={
            "member": _member_labels(phi)[idx],
            "site": np.arange(references.n_sites),
            "s": s,
            "G": ("site", references.G[step]),
        },
        name="phi_along_c2",
        attrs={
            "level": float(references.level),
            "step": int(step),
            "length_units": references.length_units,
        },
    )
