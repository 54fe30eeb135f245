r"""Generated dynamometer data from the open plant (stand-in for the paper's OEM dyno data; **ASSUMED**).

Two data sets in the schema of ``docs/data-format.md`` (:mod:`lmpc.data.schema`), as in paper §II-A,
plus the RNN identification traces of paper §II-B:

* :mod:`~lmpc.data.generate.steady` -- the steady-state mapping set (:func:`generate_steady`);
* :mod:`~lmpc.data.generate.transient` -- the transient set recorded with the nominal controller
  (:func:`generate_transient`, :func:`transient_schedule`, :func:`nominal_step`; its PI loops are
  :class:`lmpc.control.baseline.PIAirpath`);
* :mod:`~lmpc.data.generate.dyno` -- both sets merged with the paper's rule and their manifest
  (:func:`generate_dyno`, :class:`DynoConfig`, :class:`DynoDataSet`);
* :mod:`~lmpc.data.generate.rnn` -- the RNN identification traces from the high-fidelity plant
  (:func:`generate_rnn_traces`, :class:`RNNDataConfig`, the map-driven, actuator-excited and closed-loop
  simulations, :func:`save_traces` / :func:`load_traces`);
* :mod:`~lmpc.data.generate.common` -- what they share: the ASSUMED labels, the random streams
  (``numpy.random.default_rng([seed, STREAMS[name]])``: the same seed gives identical frames), the
  measurement noise model :class:`NoiseModel`, the calibration access and :func:`frame_hash`.

This package's namespace is the public API (``lmpc.data.generate.generate_dyno`` etc.).
"""

from __future__ import annotations

from .common import ASSUMPTIONS, STREAMS, NoiseModel, default_calibration, frame_hash
from .dyno import DynoConfig, DynoDataSet, generate_dyno
from .rnn import (
    RNN_DATA_MODES,
    ActuatorExcitationConfig,
    ExcitationConfig,
    ExcitedMapSupervisor,
    RNNDataConfig,
    actuator_excitation_schedule,
    excitation_schedule,
    generate_rnn_traces,
    load_traces,
    save_traces,
    simulate_closed_loop,
    simulate_map_driven,
)
from .steady import SteadyConfig, generate_steady
from .transient import (
    TransientConfig,
    generate_transient,
    nominal_controller,
    nominal_step,
    transient_schedule,
)

__all__ = [
    "ASSUMPTIONS", "NoiseModel", "SteadyConfig", "TransientConfig", "DynoConfig", "DynoDataSet",
    "nominal_controller", "nominal_step", "transient_schedule", "generate_steady", "generate_transient", "generate_dyno",
    "RNNDataConfig", "ExcitationConfig", "RNN_DATA_MODES", "excitation_schedule", "ExcitedMapSupervisor",
    "ActuatorExcitationConfig", "actuator_excitation_schedule",
    "simulate_map_driven", "simulate_closed_loop", "generate_rnn_traces", "save_traces", "load_traces",
    "default_calibration", "STREAMS", "frame_hash",
]
