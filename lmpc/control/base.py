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
from typing import Any, Protocol, runtime_checkable

# the result type and the fallback policies live on the ground floor (lmpc.status); re-exported here
from ..status import FALLBACKS, ControlStep, check_fallback

__all__ = ["FALLBACKS", "ControlStep", "Controller", "check_fallback"]


@runtime_checkable
class Controller(Protocol):
    """The controller protocol (see the module docstring)."""

    def reset(self, measurement: Mapping[str, Any], references: Mapping[str, Any]) -> None:
        """Start (again) from ``measurement`` with ``references``: forget plans and warm starts."""
        ...

    def step(self, measurement: Mapping[str, Any], references: Mapping[str, Any]) -> ControlStep:
        """Return the control move for one sample of ``measurement`` and ``references``."""
        ...
