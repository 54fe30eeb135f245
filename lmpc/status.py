r"""Ground-floor result types shared by every solver and controller.

:class:`SolveStatus`, :class:`ControlStep` and the fallback policies.

These live on the bottom floor of the package (they import nothing from lmpc but :mod:`lmpc.errors`), so
the OCP, the QP layer, IPOPT and the controllers can all name them without importing each other.  They are
re-exported where they used to live (``lmpc.qp.problem.SolveStatus``, ``lmpc.control.base.ControlStep``).

Fallback policies (``fallback=`` on every MPC controller):

``"shift"``
    apply the next input of the previous plan (the plan shifted by one step; the last input is held
    when the plan runs out) -- an anytime answer;
``"hold"``
    hold the last applied input;
``"raise"``
    raise :class:`lmpc.errors.SolverError` (for debugging and tests).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .errors import ConfigurationError

__all__ = ["ControlStep", "FALLBACKS", "NESTED_TIMINGS", "SolveStatus", "check_fallback"]

#: ``ControlStep.timings`` keys that lie within the other phases (not to be added up with them)
NESTED_TIMINGS = frozenset({"model"})

FALLBACKS = ("shift", "hold", "raise")


class SolveStatus(str, enum.Enum):  # noqa: UP042 - the same type as before the move (pickles, logs)
    """One status vocabulary for every backend (and for IPOPT); ``str(status)`` is its value."""

    OPTIMAL = "optimal"
    INACCURATE = "inaccurate"          # converged to a relaxed tolerance only
    INFEASIBLE = "infeasible"          # primal or dual infeasible
    MAX_ITERATIONS = "max_iterations"
    TIME_LIMIT = "time_limit"
    NUMERICAL_ERROR = "numerical_error"
    NOT_SOLVED = "not_solved"          # no solve attempted yet

    def __str__(self) -> str:
        return self.value

    @property
    def ok(self) -> bool:
        """True only for a solution that may be applied as is."""
        return self is SolveStatus.OPTIMAL


def check_fallback(fallback: str) -> str:
    """``fallback`` if it is one of :data:`FALLBACKS`, else :class:`~lmpc.errors.ConfigurationError`."""
    if fallback not in FALLBACKS:
        raise ConfigurationError(f"fallback must be one of {FALLBACKS}, got {fallback!r}")
    return fallback


@dataclass
class ControlStep:
    """The result of one controller step.

    Attributes
    ----------
    u : ndarray
        The input to apply (always finite).
    status : str
        The solver status of this step (a :class:`SolveStatus`, which is a ``str``, or ``"none"`` for a
        controller that solves nothing).
    fallback : str or None
        The fallback that was applied (``"shift"`` or ``"hold"``), ``None`` when the solution was used.
    iterations : int
        Solver iterations (summed over QPs when a step solves several).
    timings : dict
        Seconds spent per phase: at least ``total``; QP controllers add ``linearize``, ``update``,
        ``solve``, and ``model``: the compiled model evaluations within the step (part of the other phases;
        :attr:`lmpc.models.BufferedFunction.seconds`).
    plan : dict
        Predicted trajectories of this step (names -> arrays), for plots and warm starts.
    info : dict
        Anything else worth logging (e.g. the adjusted set-points).
    """

    u: np.ndarray
    status: str = "none"
    fallback: str | None = None
    iterations: int = 0
    timings: dict[str, float] = field(default_factory=dict)
    plan: dict[str, np.ndarray] = field(default_factory=dict)
    info: dict[str, Any] = field(default_factory=dict)
