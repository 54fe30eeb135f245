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

__version__ = "0.1.0"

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
