"""Exceptions of the pursuit_replay workbench.

One base class, :class:`PursuitError`, and one subclass per concern. Each message names the
offending thing (the file, the topic, the matrix, the field, the member and time step) so the
command line can print it as one line and exit non-zero. The subclasses also derive from
``ValueError`` (bad input) so callers that only know the standard hierarchy still catch them.
"""

from __future__ import annotations

import errno

__all__ = [
    "PursuitError",
    "LogError",
    "EnsembleError",
    "ProjectionError",
    "IdentificationError",
    "DesignError",
    "RecipeError",
    "UnavailableError",
    "is_environment_error",
]


class PursuitError(Exception):
    """Base class of every error this project raises on purpose."""


class LogError(PursuitError, ValueError):
    """A mission log cannot be read: not MCAP, bad CRC, unknown schema version, missing topic."""


class EnsembleError(PursuitError, ValueError):
    """An ensemble is not of the form the workbench needs (dims, coords, NaN, members)."""


class ProjectionError(PursuitError, ValueError):
    """Reference frontal points or the projector cannot be built from the given field."""


class IdentificationError(PursuitError, ValueError):
    """Stochastic identification got unusable data or produced an unusable model."""


class DesignError(PursuitError, ValueError):
    """An estimator or controller cannot be designed (no stabilising Riccati solution, ...)."""


class RecipeError(PursuitError, ValueError):
    """A mission recipe or command-line override is invalid (unknown key, bad value, bad length)."""



class UnavailableError(PursuitError):
    """The environment cannot do what was asked: a service out of reach, a folder in use.
    The command line exits 1 for it (2 is for bad input)."""


#: errno values that say the machine cannot take the output (disk full, a file-size limit, a
#: read-only file system): exit status 1, where bad input is 2
_ENVIRONMENT_ERRNOS = frozenset(
    e for e in (getattr(errno, n, None) for n in ("ENOSPC", "EFBIG", "EDQUOT", "EIO", "EROFS"))
    if e is not None
)


def is_environment_error(exc: BaseException) -> bool:
    """True for an OS error of the environment rather than of the input (see above)."""
    if isinstance(exc, UnavailableError):
        return True
    return isinstance(exc, OSError) and exc.errno in _ENVIRONMENT_ERRNOS
