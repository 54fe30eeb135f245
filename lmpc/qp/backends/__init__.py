"""QP solver backends behind one interface (:class:`QPSolver`) and a registry by name.

Names
-----
``osqp``
    OSQP, one persistent workspace with value updates and primal-dual warm start.
``clarabel``
    Clarabel's native interior-point API; value updates with presolve off (``update_mode``).
``qpsolvers:<name>``
    Any solver installed behind qpsolvers (``qpsolvers:daqp``, ``qpsolvers:piqp``, ``qpsolvers:proxqp``,
    ``qpsolvers:highs``, ``qpsolvers:quadprog``...).
``cvxpy`` / ``cvxpy:<SOLVER>``
    A DPP-parameterized cvxpy problem compiled once (solver option, default CLARABEL).

Examples
--------
>>> from lmpc.qp.backends import make_solver, available_solvers
>>> solver = make_solver("osqp", tol="mid", max_iter=500)     # doctest: +SKIP
>>> solver.setup(qp); sol = solver.solve()                     # doctest: +SKIP

Importing this module imports no solver package; each backend imports its solver when it is built.
"""

from __future__ import annotations

import importlib
import importlib.util
from collections.abc import Callable
from typing import Any

from ...errors import ConfigurationError
from .base import INFINITY_BOUND, QPSolver, RowSplit

__all__ = [
    "INFINITY_BOUND",
    "QPSolver",
    "RowSplit",
    "available_solvers",
    "make_solver",
    "register_solver",
    "registered_solvers",
]

# name -> (module, class, package that must be importable)
_BUILTIN: dict[str, tuple[str, str, str]] = {
    "osqp": ("lmpc.qp.backends.osqp_backend", "OSQPSolver", "osqp"),
    "clarabel": ("lmpc.qp.backends.clarabel_backend", "ClarabelSolver", "clarabel"),
    "cvxpy": ("lmpc.qp.backends.cvxpy_backend", "CvxpySolver", "cvxpy"),
}
_USER: dict[str, Callable[..., QPSolver]] = {}


def register_solver(name: str, factory: Callable[..., QPSolver], *, overwrite: bool = False) -> None:
    """Register a user backend: ``make_solver(name, **options)`` then calls ``factory(**options)``.

    Raises
    ------
    ConfigurationError
        If ``name`` is taken (a built-in name, a ``qpsolvers:``/``cvxpy:`` name, or an earlier
        registration without ``overwrite=True``), or ``factory`` is not callable.
    """
    if not isinstance(name, str) or not name:
        raise ConfigurationError(f"solver name must be a non-empty string, got {name!r}")
    if not callable(factory):
        raise ConfigurationError(f"factory for solver {name!r} must be callable, got {type(factory).__name__}")
    if name in _BUILTIN or name.startswith(("qpsolvers:", "cvxpy:")):
        raise ConfigurationError(f"solver name {name!r} is reserved for a built-in backend")
    if name in _USER and not overwrite:
        raise ConfigurationError(f"solver {name!r} is already registered; pass overwrite=True to replace it")
    _USER[name] = factory


def _qpsolvers_names() -> list[str]:
    if importlib.util.find_spec("qpsolvers") is None:
        return []
    import qpsolvers

    return sorted(qpsolvers.available_solvers)


def available_solvers() -> list[str]:
    """Names of the backends whose solver package is installed (imports qpsolvers to list its solvers)."""
    names = [n for n, (_, _, pkg) in _BUILTIN.items() if importlib.util.find_spec(pkg) is not None]
    names += [f"qpsolvers:{s}" for s in _qpsolvers_names()]
    names += sorted(_USER)
    return names


def registered_solvers() -> list[str]:
    """Every name ``make_solver`` knows, installed or not (``qpsolvers:<name>`` stands for the family)."""
    return sorted(_BUILTIN) + ["cvxpy:<SOLVER>", "qpsolvers:<name>"] + sorted(_USER)


def make_solver(name: str, **options: Any) -> QPSolver:
    """Build the backend registered as ``name`` with ``options``.

    Common options: ``tol`` (``"low"``, ``"mid"``, ``"high"`` or a float), ``max_iter``,
    ``time_limit`` (seconds, where supported), ``warm_start`` (bool), ``verbose``; backend options are
    listed in each backend's ``options``.

    Raises
    ------
    ConfigurationError
        Unknown name (the message lists the known names) or unknown option.
    SolverNotFound
        The solver package is not installed (the message names the pip extra).
    """
    if not isinstance(name, str):
        raise ConfigurationError(f"solver name must be a string, got {name!r}")
    if name in _USER:
        return _USER[name](**options)
    if name in _BUILTIN:
        module, cls, _ = _BUILTIN[name]
        return getattr(importlib.import_module(module), cls)(**options)
    if name.startswith("qpsolvers:") and len(name) > len("qpsolvers:"):
        from .qpsolvers_backend import QpsolversSolver

        return QpsolversSolver(solver=name.split(":", 1)[1], **options)
    if name.startswith("cvxpy:") and len(name) > len("cvxpy:"):
        if "solver" in options:
            raise ConfigurationError(f"solver {name!r} already names the cvxpy solver; do not pass solver=")
        from .cvxpy_backend import CvxpySolver

        return CvxpySolver(solver=name.split(":", 1)[1], **options)
    raise ConfigurationError(f"unknown QP solver {name!r}; known solvers: {registered_solvers()} "
                             f"(installed: {available_solvers()})")
