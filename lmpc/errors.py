"""Exception hierarchy of lmpc.

Every error raised on bad input derives from :class:`LmpcError` and, where it fits, from the matching
builtin, so ``except ValueError`` keeps working for callers that do not know lmpc.  Messages name the
argument, field or file, the expected and the actual value.
"""

from __future__ import annotations


class LmpcError(Exception):
    """Base class of all lmpc errors."""


class ConfigurationError(LmpcError, ValueError):
    """An argument, option or configuration value is invalid."""


class DimensionError(LmpcError, ValueError):
    """An array has the wrong shape."""


class DataError(LmpcError, ValueError):
    """A data file or data table is malformed (missing column, NaN, out of range, ...)."""


class ModelLoadError(LmpcError, OSError):
    """A model artifact is missing, corrupt or does not match its manifest."""


class SolverNotFound(LmpcError, ImportError):
    """A solver backend is not installed; the message names the pip extra that installs it."""


class SolverError(LmpcError, RuntimeError):
    """A solver failed in a way that cannot be reported as a status (used with fallback='raise')."""
