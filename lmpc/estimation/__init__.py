"""State estimation from the sensors an engine has: production sensors, an EKF and a QP-based MHE.

* :mod:`lmpc.estimation.sensors` -- the production sensor set (ASSUMED values, seeded noise/offset/lag/delay,
  injectable faults);
* :mod:`lmpc.estimation.model` -- the estimation model: the controllers' discrete airpath model with
  optional disturbance states and the sensors' measurement model (compiled, AD Jacobians);
* :mod:`lmpc.estimation.ekf` -- :class:`ExtendedKalmanFilter`;
* :mod:`lmpc.estimation.mhe` -- :class:`MovingHorizonEstimator` (an OCP solved as a QP by any backend, or
  by IPOPT);
* :mod:`lmpc.estimation.block` -- :class:`EstimatorBlock`, the estimator as a block of the closed loop
  (:func:`lmpc.sim.loop.run_closed_loop` ``estimator=``), with the innovation test and channel drop.
"""

from .block import ESTIMATORS, EstimationStep, EstimatorBlock, InnovationMonitor, make_estimator
from .ekf import ExtendedKalmanFilter
from .mhe import MovingHorizonEstimator
from .model import EstimationModel, build_estimation_model
from .sensors import PRODUCTION_SENSORS, ProductionSensor, ProductionSensors, SensorFault, production_sensors

__all__ = ["ESTIMATORS", "EstimationModel", "EstimationStep", "EstimatorBlock", "ExtendedKalmanFilter",
           "InnovationMonitor", "MovingHorizonEstimator", "PRODUCTION_SENSORS", "ProductionSensor",
           "ProductionSensors", "SensorFault", "build_estimation_model", "make_estimator", "production_sensors"]
