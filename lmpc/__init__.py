"""lmpc: QP-centric linearized model predictive control of diesel-engine emissions.

An open reproduction of Zhang, Li, Kolmanovsky, Tsutsumi and Nakada, "Model Predictive Control of Diesel
Engine Emissions Based on Neural Network Modeling" (ACC 2024) on the published Wahlstrom-Eriksson
mean-value engine model, with successive-linearization QP controllers and IPOPT as the reference.

``import lmpc`` is light: torch, casadi and the solver packages are imported only where they are used.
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

__all__ = [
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
