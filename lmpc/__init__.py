"""lmpc: QP-centric linearized model predictive control of diesel-engine emissions.

An open reproduction of Zhang, Li, Kolmanovsky, Tsutsumi and Nakada, "Model Predictive Control of Diesel
Engine Emissions Based on Neural Network Modeling" (ACC 2024) on the published Wahlstrom-Eriksson
mean-value engine model, with successive-linearization QP controllers and IPOPT as the reference.

``import lmpc`` is light: torch, casadi and the solver packages are imported only where they are used.
The nouns a user needs are attributes of the package, each imported on first use::

    import lmpc
    ocp = lmpc.OCP(model, N=20, dt=0.05)                       # the problem, once
    mpc = lmpc.LinearizedMPC(ocp, variant="rti", solver="osqp")  # any QP backend; lmpc.NMPC(ocp) for IPOPT
    run = lmpc.simulate(mpc, plant, x0, steps=100, references={"c_ref": 0.4})
    lmpc.plot.closed_loop({"rti": run})

Engine case study: ``lmpc.load_cycle``, ``lmpc.load_scenario``, ``lmpc.default_rnn`` / ``lmpc.load_rnn`` /
``lmpc.load_fnn``, ``lmpc.EconomicMPC``, ``lmpc.AirpathMPC``, ``lmpc.run_closed_loop``; results:
``lmpc.ControlStep``, ``lmpc.SolveStatus``, ``lmpc.SimulationResult`` (signals with units; names and units
from :mod:`lmpc.signals`); figures: :mod:`lmpc.plot`.
"""

from __future__ import annotations

from .errors import (
    ConfigurationError,
    DataError,
    DimensionError,
    LmpcError,
    ModelLoadError,
    SolverError,
    SolverNotFound,
)
from .signals import SignalSpec


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("diesel-lmpc")
    except PackageNotFoundError:  # imported from a source tree that was never installed
        return "0+unknown"


__version__ = _version()

#: public name -> module that defines it (imported on first attribute access, PEP 562)
_LAZY = {
    "OCP": "lmpc.ocp", "Affine": "lmpc.ocp", "Param": "lmpc.ocp",
    "DiscreteModel": "lmpc.models", "LinearModel": "lmpc.models", "CasadiModel": "lmpc.models",
    "LinearizedMPC": "lmpc.mpc", "simulate": "lmpc.mpc", "ClosedLoop": "lmpc.mpc",
    "NMPC": "lmpc.nmpc",
    "SolveStatus": "lmpc.status", "ControlStep": "lmpc.status",
    "EconomicMPC": "lmpc.control.empc", "AirpathMPC": "lmpc.control.airpath",
    "run_closed_loop": "lmpc.sim.loop", "SimulationResult": "lmpc.result",
    "load_cycle": "lmpc.cycles",
    "load_scenario": "lmpc.sim.scenarios", "Scenario": "lmpc.sim.scenarios",
    "load_rnn": "lmpc.nn.artifact", "load_fnn": "lmpc.nn.artifact", "load_model": "lmpc.nn.artifact",
    "default_rnn": "lmpc.sim.compose",
}
_LAZY_MODULES = ("plot", "examples")


def __getattr__(name: str):
    import importlib

    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
    elif name in _LAZY_MODULES:
        value = importlib.import_module(f"lmpc.{name}")
    else:
        raise AttributeError(f"module 'lmpc' has no attribute {name!r}")
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY) | set(_LAZY_MODULES))

__all__ = [
    *sorted(_LAZY),
    "ConfigurationError",
    "DataError",
    "DimensionError",
    "LmpcError",
    "ModelLoadError",
    "SignalSpec",
    "SolverError",
    "SolverNotFound",
    "__version__",
]
