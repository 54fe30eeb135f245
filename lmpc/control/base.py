r"""What every controller of lmpc returns, and the fallback policies.

A controller is an object with

- ``reset(measurement, references)`` — start a run from a measured operating point;
- ``step(measurement, references) -> ControlStep`` — one sample: measure, solve, return the input.

Inside the loop a solver failure is data, not an exception: the step records the status and applies
the controller's declared fallback policy, and the returned input is always finite.

Fallback policies (``fallback=`` on every MPC controller):

``"shift"``
    apply the next input of the previous plan (the plan shifted by one step; the last input is held
    when the plan runs out) — an anytime answer;
``"hold"``
    hold the last applied input;
``"raise"``
    raise :class:`lmpc.errors.SolverError` (for debugging and tests).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from ..errors import ConfigurationError

FALLBACKS = ("shift", "hold", "raise")


def check_fallback(fallback: str) -> str:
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
        The solver status of this step (a :class:`lmpc.qp.problem.SolveStatus` value, or ``"none"`` for a
        controller that solves nothing).
    fallback : str or None
        The fallback that was applied (``"shift"`` or ``"hold"``), ``None`` when the solution was used.
    iterations : int
        Solver iterations (summed over QPs when a step solves several).
    timings : dict
        Seconds spent per phase: at least ``total``; QP controllers add ``linearize``, ``update``,
        ``solve``.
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


@runtime_checkable
class Controller(Protocol):
    """The controller protocol (see the module docstring)."""

    def reset(self, measurement: Mapping[str, Any], references: Mapping[str, Any]) -> None: ...

    def step(self, measurement: Mapping[str, Any], references: Mapping[str, Any]) -> ControlStep: ...
