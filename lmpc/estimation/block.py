r"""The estimator as a block of the closed loop: production sensors in, estimated measurement out.

Every airpath sample (20 ms) :class:`EstimatorBlock` reads the production sensors
(:class:`~lmpc.estimation.sensors.ProductionSensors`) on the true plant signals, runs the estimator's time
update with the command applied over the last sample, tests every channel's innovation
(:class:`InnovationMonitor`), runs the measurement update with the channels that passed, and builds the
controllers' measurement from the estimate: the plant outputs evaluated at the estimated state (the
compiled plant output function), with ``x`` = the estimated 8 states.  The EMPC's NOx and soot are then
the emission head on these estimated outputs -- soot is a virtual sensor, as on a real engine.

**Innovation test and channel drop.**  Channel ``i`` at sample ``k`` has the normalized innovation
:math:`r_i = \nu_i/\sqrt{S_{ii}}` (EKF prediction).  A sample with :math:`|r_i| >` ``gate`` (default 6)
or a non-finite reading is rejected (not used in the update) -- a spike.  ``n_drop`` (default 5)
rejections in a row, or a reading frozen (bit-identical) for ``n_stuck`` samples (default 10; a noisy
sensor never repeats), or a windowed mean of :math:`r_i^2` over ``window`` samples (default 25) above
``nis_limit`` (default 16), drop the channel: an event is recorded and the estimate goes on from the
other channels.  A dropped channel is re-admitted after ``n_readmit`` (default 50, 1 s) samples in a row
with :math:`|r_i| <` ``readmit_gate`` (default 3) and a changing reading.

**Timings** (the ``estimator`` layer, ms): ``sensors``, ``predict`` (time update), ``monitor``
(innovations and the test), ``update`` (measurement update; the MHE's QP), ``estimator`` = predict +
update wall time, ``estimator_cpu`` the same as thread CPU time (robust on a shared machine), ``total``.

**The NOx sensor** is not in the filter (0.2 s delay, 0.7 s lag); its reading is compared with the
emission head's NOx on the estimate passed through the same delay and lag (ASSUMED nominal values), and
the residual is logged (``nox_residual_ppm``) and tested like the other channels (drop on ``n_drop``
samples above the gate of its ASSUMED σ = 10 ppm + 10 %).
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from ..errors import ConfigurationError
from .sensors import ProductionSensors

__all__ = ["InnovationMonitor", "EstimatorBlock", "make_estimator", "ESTIMATORS", "EstimationStep"]

ESTIMATORS = ("none", "ekf", "mhe")


class InnovationMonitor:
    """Per-channel innovation test with sample rejection and channel drop (module docstring)."""

    def __init__(self, channels: Sequence[str], *, gate: float = 6.0, n_drop: int = 5, n_stuck: int = 10,
                 window: int = 25, nis_limit: float = 16.0, n_readmit: int = 50, readmit_gate: float = 3.0) -> None:
        for k, v in (("gate", gate), ("nis_limit", nis_limit), ("readmit_gate", readmit_gate)):
            if not (math.isfinite(v) and v > 0):
                raise ConfigurationError(f"InnovationMonitor.{k}: expected a number > 0, got {v!r}")
        for k, v in (("n_drop", n_drop), ("n_stuck", n_stuck), ("window", window), ("n_readmit", n_readmit)):
            if not (isinstance(v, int) and v >= 1):
                raise ConfigurationError(f"InnovationMonitor.{k}: expected an integer >= 1, got {v!r}")
        self.channels = tuple(channels)
        self.gate, self.n_drop, self.n_stuck, self.window = float(gate), n_drop, n_stuck, window
        self.nis_limit, self.n_readmit, self.readmit_gate = float(nis_limit), n_readmit, float(readmit_gate)
        self.reset()

    def reset(self) -> None:
        """Clear the monitor: every channel admitted again, counters and the NIS window emptied."""
        n = len(self.channels)
        self.dropped = np.zeros(n, bool)
        self._bad = np.zeros(n, int)
        self._same = np.zeros(n, int)
        self._good = np.zeros(n, int)
        self._last = np.full(n, np.nan)
        self._nis: deque = deque(maxlen=self.window)
        self.rejected_total = np.zeros(n, int)

    def test(self, y: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, list[str]]:
        """Readings ``y`` and normalized innovations ``r``; returns ``(mask, events)``."""
        y = np.asarray(y, float)
        r = np.asarray(r, float)
        events: list[str] = []
        finite = np.isfinite(y) & np.isfinite(r)
        same = finite & (y == self._last)
        self._same = np.where(same, self._same + 1, 0)
        self._last = np.where(np.isfinite(y), y, self._last)
        spike = ~finite | (np.abs(np.where(finite, r, 0.0)) > self.gate)
        self._bad = np.where(spike, self._bad + 1, 0)
        self._nis.append(np.where(finite, np.minimum(r * r, 100.0), 100.0))
        nis = np.mean(self._nis, axis=0) if len(self._nis) == self.window else np.zeros(len(r))
        ok = finite & (np.abs(np.where(finite, r, 0.0)) < self.readmit_gate) & ~same
        self._good = np.where(ok, self._good + 1, 0)
        for i, c in enumerate(self.channels):
            if not self.dropped[i]:
                why = ("non-finite readings" if not finite[i] else "innovation above the gate") \
                    if self._bad[i] >= self.n_drop else \
                    "reading frozen" if self._same[i] >= self.n_stuck else \
                    "windowed innovation test" if nis[i] > self.nis_limit else None
                if why:
                    self.dropped[i] = True
                    self._good[i] = 0
                    events.append(f"sensor {c}: dropped ({why})")
                elif spike[i] and self._bad[i] == 1:
                    events.append(f"sensor {c}: sample rejected ({'non-finite' if not finite[i] else f'|r|={abs(r[i]):.1f}'})")
            elif self._good[i] >= self.n_readmit:
                self.dropped[i] = False
                self._bad[i] = 0
                self._nis.clear()
                events.append(f"sensor {c}: re-admitted")
        self.rejected_total += spike
        mask = (~spike & ~self.dropped & ~(self._same >= self.n_stuck)).astype(float)
        return mask, events


class EstimationStep:
    """What one estimator step reports to the loop (the layer table's row)."""

    __slots__ = ("status", "iterations", "timings", "fallback", "info", "events")

    def __init__(self, status: str, iterations: int, timings: dict, fallback: str | None, info: dict,
                 events: list[str]) -> None:
        self.status, self.iterations, self.timings = status, iterations, timings
        self.fallback, self.info, self.events = fallback, info, events


def make_estimator(name: str, **options: Any):
    """Return the estimator named ``name`` (``options`` passed on), or None for ``"none"``.

    ``"ekf"`` -> :class:`~lmpc.estimation.ekf.ExtendedKalmanFilter`, ``"mhe"`` ->
    :class:`~lmpc.estimation.mhe.MovingHorizonEstimator`.
    """
    key = str(name).lower()
    if key == "none":
        return None
    if key == "ekf":
        from .ekf import ExtendedKalmanFilter

        return ExtendedKalmanFilter(**options)
    if key == "mhe":
        from .mhe import MovingHorizonEstimator

        return MovingHorizonEstimator(**options)
    raise ConfigurationError(f"estimator: expected one of {ESTIMATORS}, got {name!r}")


class EstimatorBlock:
    """Sensors + estimator + innovation monitor as one block of the loop (module docstring).

    Parameters
    ----------
    estimator : ExtendedKalmanFilter or MovingHorizonEstimator, or ``"ekf"``/``"mhe"``
    sensors : ProductionSensors, optional
        Default ``ProductionSensors(seed=seed)`` (NOx sensor included, no turbo speed).
    monitor : InnovationMonitor or mapping of its options, optional
    x0_error : sequence of 8 floats, optional
        Relative error of the initial estimate (``x0_hat = x0 * (1 + x0_error)``; default exact start).
    params : EngineParams, optional
        Parameters of the output function (default: the plant's defaults).
    """

    def __init__(self, estimator: Any = "ekf", sensors: ProductionSensors | None = None, *,
                 monitor: InnovationMonitor | Mapping[str, Any] | None = None, x0_error: Sequence[float] | None = None,
                 params: Any = None, seed: int = 0, emission_head: Any = None) -> None:
        self.estimator = make_estimator(estimator) if isinstance(estimator, str) else estimator
        if self.estimator is None:
            raise ConfigurationError("EstimatorBlock: an estimator ('ekf' or 'mhe') is needed")
        self.sensors = sensors if sensors is not None else ProductionSensors(seed=seed)
        chans = self.estimator.channels
        missing = [c for c in chans if c not in self.sensors.names]
        if missing:
            raise ConfigurationError(f"EstimatorBlock: the sensor set lacks the estimator's channels {missing}")
        self._idx = [self.sensors.names.index(c) for c in chans]
        self.has_nox = "nox_ppm" in self.sensors.names
        names = list(chans) + (["nox_ppm"] if self.has_nox else [])
        self.monitor = monitor if isinstance(monitor, InnovationMonitor) else InnovationMonitor(names, **dict(monitor or {}))
        if self.monitor.channels != tuple(names):
            raise ConfigurationError(f"EstimatorBlock: the monitor's channels {self.monitor.channels} differ from {names}")
        self.x0_error = None if x0_error is None else np.asarray(x0_error, float).reshape(8)
        from ..engine.params import DEFAULT_PARAMS
        from ..engine.plant import Buffered, kernels

        p = DEFAULT_PARAMS if params is None else params
        k = kernels(p)
        self._xa, self._ua, self._P = np.zeros(8), np.zeros(4), p.vector()
        self._xd, self._ya = np.zeros(8), np.zeros(len(_output_names()))
        self._out = Buffered(k.f["rhs_out"], [self._xa, self._ua, self._P], [self._xd, self._ya])
        self.head = emission_head
        self._nox_a = math.exp(-0.02 / 0.7)
        self.last_meas: dict[str, Any] | None = None
        self.readings: dict[str, float] = {}

    def config(self) -> dict[str, Any]:
        """Return the block's settings (estimator, sensors, monitor, initial-state error) as JSON-ready data."""
        est = self.estimator
        return {"estimator": est.config() if hasattr(est, "config") else type(est).__name__,
                "sensors": self.sensors.config(),
                "monitor": {k: getattr(self.monitor, k) for k in ("gate", "n_drop", "n_stuck", "window", "nis_limit",
                                                                   "n_readmit", "readmit_gate")},
                "x0_error": None if self.x0_error is None else self.x0_error.tolist()}

    # ------------------------------------------------------------------
    def outputs_at(self, x8: np.ndarray, u: Sequence[float]) -> dict[str, Any]:
        """Return the plant outputs at the state ``x8`` with the inputs ``u = [w_inj, u_egr, u_vgt, n_e]``."""
        self._xa[:] = x8
        self._ua[:] = u
        self._out.call()
        out: dict[str, Any] = dict(zip(_output_names(), self._ya.tolist()))
        out["u_egr_delayed"], out["u_vgt_delayed"] = out["u_egr"], out["u_vgt"]     # the plant's keys
        out["t"] = self._t
        out["x"] = np.array(x8, dtype=float)
        return out

    def reset(self, truth: Mapping[str, Any], x0: np.ndarray, u0: Sequence[float], d0: Sequence[float],
              t0: float = 0.0) -> dict[str, Any]:
        """Start: sensors at steady state on ``truth``, the estimate at ``x0`` (times ``1 + x0_error``)."""
        self.monitor.reset()
        r = self.sensors.reset(truth, t0)
        xh = np.array(x0, dtype=float)
        if self.x0_error is not None:
            xh = xh * (1.0 + self.x0_error)
        self.estimator.reset(xh, u0)
        self._t = float(t0)
        self._u_full = (float(d0[1]), float(u0[0]), float(u0[1]), float(d0[0]))
        self.last_meas = self.outputs_at(self.estimator.x8, self._u_full)
        self._nox_line: deque = deque()
        self._nox_filt = None
        self.readings = r
        if self.has_nox:
            self._nox_line = deque([r["nox_ppm"]] * (int(round(0.2 / self.sensors.dt)) + 1))
            self._nox_filt = r["nox_ppm"]
        return self.last_meas

    def step(self, truth: Mapping[str, Any], u: Sequence[float], d: Sequence[float], t: float,
             nox_virtual: float | None = None) -> EstimationStep:
        """Run one sample of the block: sensors, time update, innovation test, measurement update.

        The sensors read ``truth`` (plant outputs and, for the NOx sensor, ``nox_ppm``); the time update
        uses the command ``u`` and ``d = [N_e, w_inj]`` of the last sample.
        """
        t0 = time.perf_counter()
        self._t = float(t)
        r = self.sensors.step(truth)
        self.readings = r
        y_all = np.array([r[c] for c in self.sensors.names])
        y = y_all[self._idx]
        t1 = time.perf_counter()
        est = self.estimator
        c0 = time.thread_time()
        y_pred, _ = est.predict(u, d)
        c1 = time.thread_time()
        t_pred = time.perf_counter()
        rn = est.innovation(y)
        nox_res = np.nan
        if self.has_nox:
            nox_res, rn_nox = self._nox_residual(r["nox_ppm"], nox_virtual)
            rn = np.append(rn, rn_nox)
            y_mon = np.append(y, r["nox_ppm"])
        else:
            y_mon = y
        mask, events = self.monitor.test(y_mon, rn)
        t2b = time.perf_counter()
        c2 = time.thread_time()
        x8 = est.correct(y, mask[:len(y)])
        c3 = time.thread_time()
        t3 = time.perf_counter()
        self._u_full = (float(d[1]), float(u[0]), float(u[1]), float(d[0]))
        self.last_meas = self.outputs_at(x8, self._u_full)
        status = getattr(est, "last_status", "ok") if hasattr(est, "last_status") else "ok"
        iters = int(getattr(est, "last_iterations", 0))
        timings = {"sensors": t1 - t0, "predict": t_pred - t1, "monitor": t2b - t_pred, "update": t3 - t2b,
                   "estimator": (t_pred - t1) + (t3 - t2b), "estimator_cpu": (c1 - c0) + (c3 - c2),
                   "total": time.perf_counter() - t0}
        info = {"n_dropped": int(self.monitor.dropped.sum()), "n_masked": int(len(mask) - mask.sum()),
                "nox_residual_ppm": float(nox_res)}
        return EstimationStep(str(status), iters, timings, None, info, events)

    def _nox_residual(self, reading: float, nox_virtual: float | None) -> tuple[float, float]:
        if nox_virtual is None or self._nox_filt is None or not math.isfinite(nox_virtual):
            return float("nan"), 0.0
        line = self._nox_line
        line.append(float(nox_virtual))
        v = line.popleft()
        a = self._nox_a
        self._nox_filt = a * self._nox_filt + (1 - a) * v
        res = float(reading) - self._nox_filt
        sig = 10.0 + 0.1 * abs(self._nox_filt)
        return res, res / sig

    @property
    def x8(self) -> np.ndarray:
        """The estimator's current engine-state estimate (8 states, physical units)."""
        return self.estimator.x8

    def measurement(self) -> dict[str, Any]:
        """Return the controllers' measurement: plant outputs at the estimate, ``x`` = the estimate (a copy)."""
        m = dict(self.last_meas or {})
        if "x" in m:
            m["x"] = m["x"].copy()
        return m


def _output_names() -> tuple[str, ...]:
    from ..engine.model import OUTPUT_NAMES

    return OUTPUT_NAMES
