"""lmpc.sim: the multi-rate closed loop and its results.

``run_closed_loop(cycle, airpath, supervisor=..., ...)`` runs plant (5 ms), airpath controller (20 ms) and
supervisor (0.1 s) over a :class:`~lmpc.cycles.DriveCycle` and returns a :class:`SimulationResult`.
Imports are lazy so that ``import lmpc.sim`` stays light.
"""

from __future__ import annotations

__all__ = ["run_closed_loop", "SimulationResult"]


def __getattr__(name: str):
    if name == "run_closed_loop":
        from .loop import run_closed_loop

        return run_closed_loop
    if name == "SimulationResult":
        from ..result import SimulationResult  # the one result type (floor 0), also lmpc.SimulationResult

        return SimulationResult
    raise AttributeError(f"module 'lmpc.sim' has no attribute {name!r}")
