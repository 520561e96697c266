"""Forecast ensembles in one form: ``phi(member, time, y, x)`` (paper §2.3, §5).

The sources:

* ``chained-mass`` — the LTI chained mass of §5.1 (Table 2), with its exact discrete-time
  system and the ideal projector's output (:func:`chained_mass` → :class:`ChainedMass`);
* ``double-gyre`` — the wind-driven double gyre of §5.2, computed by a barotropic vorticity
  solver written here (:func:`double_gyre`);
* ``kuroshio-front`` — a SYNTHETIC Kuroshio-like temperature front standing in for §5.3's
  non-public Taiwan ensemble (:func:`kuroshio_front`);
* any ocean model's NetCDF/Zarr ensemble following CF conventions (:func:`load_ensemble`).

:func:`build` dispatches the built-ins by name; :func:`validate_ensemble` checks the form.
"""

from __future__ import annotations

from typing import Any, Final, Literal

import numpy as np
import xarray as xr

from pursuit_replay.errors import EnsembleError

from .base import DIMS, make_ensemble, region_of, validate_ensemble
from .chained_mass import ChainedMass, ChainedMassParameters, chained_mass, van_loan
from .double_gyre import GyreParameters, double_gyre
from .kuroshio import KuroshioParameters, kuroshio_front
from .loader import load_ensemble

__all__ = [
    "DIMS",
    "ENSEMBLES",
    "EnsembleName",
    "ChainedMass",
    "ChainedMassParameters",
    "GyreParameters",
    "KuroshioParameters",
    "build",
    "chained_mass",
    "double_gyre",
    "given_projection",
    "kuroshio_front",
    "load_ensemble",
    "make_ensemble",
    "region_of",
    "validate_ensemble",
    "van_loan",
]

EnsembleName = Literal["chained-mass", "double-gyre", "kuroshio-front"]

#: The built-in sources: name -> (default members, default steps, one-line description).
ENSEMBLES: Final[dict[str, tuple[int, int, str]]] = {
    "chained-mass": (25, 176, "LTI chained mass of eight masses, Table 2 (paper §5.1)"),
    "double-gyre": (25, 176, "wind-driven double gyre just past its first instability (§5.2)"),
    "kuroshio-front": (50, 68, "SYNTHETIC Kuroshio-like front at 50 m, stand-in for §5.3"),
}

_BUILDERS: Final[dict[str, Any]] = {
    "chained-mass": chained_mass,
    "double-gyre": double_gyre,
    "kuroshio-front": kuroshio_front,
}


def build(
    name: str,
    *,
    members: int | None = None,
    steps: int | None = None,
    seed: int | np.random.Generator = 0,
    **options: Any,
) -> xr.Dataset | ChainedMass:
    """Build a built-in ensemble by name.

    Parameters
    ----------
    name : {"chained-mass", "double-gyre", "kuroshio-front"}
    members, steps : int, optional
        Defaults per source (see :data:`ENSEMBLES`).
    seed : int or numpy.random.Generator
    **options
        Keyword options of the source's builder (e.g. ``perturbation=`` for the double gyre);
        an unknown option is an error.

    Returns
    -------
    xarray.Dataset or ChainedMass
        The chained mass returns a :class:`ChainedMass` (use ``.field()`` for its Dataset).
    """
    key = str(name).strip().lower().replace("_", "-")
    if key not in _BUILDERS:
        raise EnsembleError(
            f"unknown ensemble {name!r}; built-in sources are {', '.join(ENSEMBLES)} "
            "(a NetCDF/Zarr file is read with load_ensemble(path))"
        )
    default_m, default_t, _ = ENSEMBLES[key]
    fn = _BUILDERS[key]
    import inspect

    allowed = {
        p.name for p in inspect.signature(fn).parameters.values() if p.kind == p.KEYWORD_ONLY
    }
    unknown = sorted(set(options) - allowed)
    if unknown:
        raise EnsembleError(
            f"{key}: unknown option(s) {', '.join(unknown)}; accepted: {', '.join(sorted(allowed))}"
        )
    return fn(
        default_m if members is None else int(members),
        default_t if steps is None else int(steps),
        seed,
        **options,
    )


def given_projection(source: Any) -> Any:
    """The projection a source supplies itself, or ``None`` when it needs the projector.

    Every dataset yields its frontal points this way: the chained mass (§5.1) has an ideal
    projector and gives its :class:`~recorders.projector.Projection` through
    :meth:`ChainedMass.given_projection`; a field ensemble (an ``xarray.Dataset``, §5.2–5.3)
    supplies none, and :func:`recorders.projector.project` computes it (Algorithm 1).
    """
    if isinstance(source, ChainedMass):
        return source.given_projection()
    return None
