"""lmpc.engine: the open diesel-engine plant (Wahlstrom-Eriksson mean-value model, spec plant.md).

Public API (imported lazily, so ``import lmpc.engine`` loads neither CasADi nor SciPy):

* :class:`EngineParams` (``params``): the 69 published parameters plus flags;
* :func:`engine_rhs`, :func:`build_rhs_function`, :func:`build_rk4_function`, names and units
  (``model``): the equations written once for NumPy and CasADi;
* :class:`EnginePlant`, :func:`simulate` (``plant``): fixed-step RK4 plant with transport delays; its
  result is the package's one :class:`lmpc.result.SimulationResult` (also ``lmpc.engine.SimulationResult``);
* :func:`simulate_reference` (``reference``): stiff variable-step scipy reference;
* :func:`steady_state`, :func:`steady_states`, :func:`dc_gain`, :func:`dc_gain_matrix`,
  :class:`SteadyState` (``steady``);
* :func:`validate`, :class:`Check` (``validation``): the spec section 5 targets.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "EngineParams": "params", "DEFAULT_PARAMS": "params", "PARAMETER_FIELDS": "params",
    "engine_rhs": "model", "evaluate": "model", "build_rhs_function": "model",
    "build_rk4_function": "model", "casadi_ops": "model", "NUMPY_OPS": "model",
    "STATE_NAMES": "model", "STATE_UNITS": "model", "INPUT_NAMES": "model", "INPUT_UNITS": "model",
    "INPUT_LIMITS": "model", "OUTPUT_NAMES": "model", "OUTPUT_UNITS": "model", "state_limits": "model",
    "EnginePlant": "plant", "simulate": "plant", "SimulationResult": "plant", "initial_state": "plant",
    "saturate_inputs": "plant", "batch_outputs": "plant",
    "simulate_reference": "reference",
    "SteadyState": "steady", "steady_state": "steady", "steady_states": "steady", "dc_gain": "steady",
    "dc_gain_matrix": "steady",
    "validate": "validation", "Check": "validation", "format_table": "validation",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    mod = _EXPORTS.get(name)
    if mod is None:
        raise AttributeError(f"module 'lmpc.engine' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{mod}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
