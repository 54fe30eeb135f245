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


#: exceptions that are bugs in the caller's or lmpc's code and must never be hidden as a solver failure
PROGRAMMING_ERRORS: tuple[type[BaseException], ...] = (
    TypeError, KeyError, AttributeError, NameError, IndexError, AssertionError, NotImplementedError,
    ImportError, MemoryError, RecursionError)


def is_solver_failure(exc: BaseException) -> bool:
    """The one rule for exceptions raised inside a solver call in the closed loop.

    True (record a failure, apply the controller's fallback) for anything a solver or its numerics may
    raise: :class:`SolverError`, ``ArithmeticError`` (``FloatingPointError``, ``ZeroDivisionError``,
    ``OverflowError``), ``numpy.linalg.LinAlgError``, ``ValueError`` and ``RuntimeError`` (CasADi/IPOPT),
    and the solvers' own exception classes (e.g. ``osqp.OSQPException``, a plain ``Exception``).

    False (propagate) for programming errors (:data:`PROGRAMMING_ERRORS`: ``TypeError``, ``KeyError``,
    ``AttributeError``...), for lmpc's configuration and shape errors (any :class:`LmpcError` other than
    :class:`SolverError`: a bad option is not a numerical accident), and for anything that is not an
    ``Exception`` (``KeyboardInterrupt``, ``SystemExit``).
    """
    if not isinstance(exc, Exception):
        return False
    if isinstance(exc, SolverError):
        return True
    if isinstance(exc, LmpcError) or isinstance(exc, PROGRAMMING_ERRORS):
        return False
    return True
