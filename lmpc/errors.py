"""Exception hierarchy of lmpc.

Every error raised on bad input derives from :class:`LmpcError` and, where it fits, from the matching
builtin, so ``except ValueError`` keeps working for callers that do not know lmpc.  Messages name the
argument, field or file, the expected and the actual value.
"""

from __future__ import annotations

import difflib
from typing import Any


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
    """Return whether ``exc`` is a solver failure: the one rule for exceptions raised in a closed-loop solver call.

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


# ------------------------------------------------------------------------------------------------
# schema validation errors (pydantic) as one ConfigurationError

def _known_keys(model: Any, loc: tuple) -> list[str]:
    """Return the keys allowed at ``loc`` (the parent of an offending key) in ``model``."""
    m: Any = model
    for part in loc:
        field = getattr(m, "model_fields", {}).get(part)
        if field is None:
            return []
        ann = field.annotation
        inner = [a for a in getattr(ann, "__args__", (ann,)) if isinstance(a, type) and hasattr(a, "model_fields")]
        if not inner:
            return []
        m = inner[0]
    return sorted(getattr(m, "model_fields", {}))


def format_validation_error(exc: Any, where: str, model: Any,
                            prefix: tuple[str, ...] = ()) -> ConfigurationError:
    """Return one :class:`ConfigurationError` naming the file, each bad key and what was expected.

    An unknown key close to a known one gets a "did you mean"; ``prefix`` is the table path of ``model``
    in the file.
    """
    parts = []
    for err in exc.errors():
        inner = tuple(str(x) for x in err["loc"] if not isinstance(x, int))
        loc = (*prefix, *inner)
        key = ".".join(loc)
        if err["type"] == "extra_forbidden":
            known = _known_keys(model, inner[:-1])
            close = difflib.get_close_matches(loc[-1], known, n=1, cutoff=0.6)
            hint = f"; did you mean {'.'.join((*loc[:-1], close[0]))!r}?" if close else ""
            kind = "table or key" if len(loc) == 1 else "key"
            if not known:
                hint = ""
            parts.append(f"unknown {kind} {key!r}{hint} (known: {', '.join(known)})")
        else:
            got = err.get("input")
            got_s = f"{type(got).__name__} {got!r}" if not isinstance(got, dict) else "a table"
            msg = err["msg"].replace("Input should be", "expected").replace("Value error, ", "")
            parts.append(f"key {key!r}: {msg}, got {got_s}")
    return ConfigurationError(f"{where}: " + "; ".join(parts))
