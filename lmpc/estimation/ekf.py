r"""Extended Kalman filter on the controllers' discrete airpath model.

With the estimation model of :mod:`lmpc.estimation.model` (scaled state :math:`\xi`, delay states
:math:`h` known), one step at :math:`t_k` with the command :math:`u_{k-1}` applied over the last sample and
the measured disturbance :math:`d_{k-1} = [N_e, w_{inj}]` is

.. math::

    \xi^-_k = F(\xi_{k-1}, h_{k-1}, u_{k-1}, d_{k-1}),\qquad
    P^-_k = A P_{k-1} A^\top + Q,\qquad A = \partial F / \partial \xi\ \text{(AD)},

    \nu_k = y_k - c(\xi^-_k),\qquad S_k = C P^-_k C^\top + R_k,\qquad K_k = P^-_k C^\top S_k^{-1},

    \xi_k = \xi^-_k + K_k \nu_k,\qquad P_k = (I - K_k C) P^-_k (I - K_k C)^\top + K_k R_k K_k^\top,

split in :meth:`ExtendedKalmanFilter.predict` (returns the predicted readings and
:math:`\mathrm{diag}(C P^- C^\top)` for the innovation test) and :meth:`ExtendedKalmanFilter.correct`
(with a channel mask: a masked channel -- a rejected sample or a dropped sensor -- has no effect).
Both halves are one compiled CasADi call each.  :math:`R_k = \mathrm{diag}(r_{abs} + r_{rel}|y^-|)^2`.
After the update the state is projected onto its physical box (pressures >= 50 kPa, oxygen fractions in
[0, 0.2315], actuator positions in [0, 100] %).

Default covariances (ASSUMED tuning, per 20 ms sample, physical units): process noise σ of 300 Pa on the
pressures, 0.003 on the oxygen fractions, 30 rad/s on the turbo speed, 0.3 % on the actuator states and
a random walk of 5 % of their nominal size per sample on the disturbance states; measurement σ from the
production sensors' noise plus an allowance for the unmodelled sensor lags.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from ..errors import ConfigurationError, DimensionError
from .model import EstimationModel, build_estimation_model

__all__ = ["ExtendedKalmanFilter", "DEFAULT_Q_STD", "DEFAULT_R_STD", "state_box"]

#: process-noise σ per sample of the 8 engine states (physical units; ASSUMED tuning)
DEFAULT_Q_STD = (300.0, 300.0, 0.003, 0.003, 30.0, 0.3, 0.3, 0.3)
#: measurement σ per channel: (absolute, relative to the reading) -- sensor noise + lag allowance (ASSUMED)
DEFAULT_R_STD: dict[str, tuple[float, float]] = {
    "p_im_kpa": (0.8, 0.0), "p_em_kpa": (1.5, 0.0), "maf_kgph": (3.0, 0.015), "egr_pos_pct": (0.5, 0.0),
    "vgt_pos_pct": (0.5, 0.0), "n_t_krpm": (0.4, 0.0)}
#: initial σ of the engine states (physical)
DEFAULT_P0_STD = (3e3, 5e3, 0.02, 0.02, 300.0, 2.0, 2.0, 2.0)


def state_box() -> tuple[np.ndarray, np.ndarray]:
    """Physical bounds the estimate is projected onto (8 engine states)."""
    lo = np.array([5e4, 5e4, 0.0, 0.0, 100.0, 0.0, 0.0, 0.0])
    hi = np.array([6e5, 8e5, 0.2315, 0.2315, 2.0e4, 100.0, 100.0, 100.0])
    return lo, hi


class ExtendedKalmanFilter:
    """The EKF of the module docstring.

    Parameters
    ----------
    model : EstimationModel, optional
        Default :func:`build_estimation_model` with ``params``, ``dt``, ``channels``, ``disturbances``.
    q_std : sequence of 8 floats, optional
        Process-noise σ of the engine states per sample (default :data:`DEFAULT_Q_STD`).
    q_dist : float
        Random-walk σ per sample of the disturbance states, as a fraction of their nominal size (0.05).
    r_std : mapping channel -> (abs, rel), optional
        Measurement σ (default :data:`DEFAULT_R_STD`).
    p0_std : sequence of 8 floats, optional
        Initial σ of the engine states (the disturbances start at 0 with σ = their nominal size).
    jacobian_every : int
        Evaluate the model Jacobian ``A`` every this many samples (default 1: every sample, the exact EKF);
        in between the covariance is propagated with the last ``A`` and the mean with the nonlinear model
        (the frozen-Jacobian strategy of the airpath MPC; cheaper steps).
    """

    name = "ekf"

    def __init__(self, model: EstimationModel | None = None, *, params: Any = None, dt: float = 0.02,
                 channels: Sequence[str] | None = None, disturbances: Sequence[str] = (),
                 q_std: Sequence[float] | None = None, q_dist: float = 0.05,
                 r_std: Mapping[str, tuple[float, float]] | None = None,
                 p0_std: Sequence[float] | None = None, jacobian_every: int = 1) -> None:
        self.model = model if model is not None else build_estimation_model(
            params, dt=dt, channels=channels, disturbances=disturbances)
        m = self.model
        nom = m.nominal
        q8 = np.asarray(DEFAULT_Q_STD if q_std is None else q_std, dtype=float)
        if q8.shape != (8,) or not np.all(np.isfinite(q8)) or np.any(q8 < 0):
            raise ConfigurationError(f"q_std: expected 8 finite values >= 0, got {q_std!r}")
        if not (np.isfinite(q_dist) and q_dist >= 0):
            raise ConfigurationError(f"q_dist: expected a number >= 0, got {q_dist!r}")
        qs = np.concatenate([q8 / nom[:8], np.full(m.ne - 8, float(q_dist))])
        self.q = qs ** 2
        rs: dict[str, tuple[float, ...]] = dict(DEFAULT_R_STD)
        for k, v in dict(r_std or {}).items():
            if k not in m.channels:
                raise ConfigurationError(f"r_std: unknown channel {k!r}; channels {list(m.channels)}")
            pair = tuple(float(a) for a in v)
            if len(pair) != 2 or min(pair) < 0 or pair[0] + pair[1] <= 0:
                raise ConfigurationError(f"r_std[{k!r}]: expected (abs >= 0, rel >= 0) not both 0, got {pair}")
            rs[k] = pair
        self.r_abs = np.array([rs[c][0] for c in m.channels])
        self.r_rel = np.array([rs[c][1] for c in m.channels])
        p0 = np.asarray(DEFAULT_P0_STD if p0_std is None else p0_std, dtype=float)
        if p0.shape != (8,) or not np.all(np.isfinite(p0)) or np.any(p0 <= 0):
            raise ConfigurationError(f"p0_std: expected 8 finite values > 0, got {p0_std!r}")
        self.p0 = np.concatenate([p0 / nom[:8], np.ones(m.ne - 8)]) ** 2
        if not (isinstance(jacobian_every, int) and jacobian_every >= 1):
            raise ConfigurationError(f"jacobian_every: expected an integer >= 1, got {jacobian_every!r}")
        self.jacobian_every = jacobian_every
        self._pred = m.buffered("ekf_predict")
        self._pred_frozen = m.buffered("ekf_predict_frozen") if jacobian_every > 1 else None
        self._upd = m.buffered("ekf_update")
        self._lo, self._hi = state_box()
        self._lo_s, self._hi_s = self._lo / nom[:8], self._hi / nom[:8]
        self.xi = np.zeros(m.ne)
        self.h = np.zeros(m.nh)
        self.P = np.diag(self.p0)
        self._ready = False
        self.k = 0
        self.last_timing: dict[str, float] = {}

    # ------------------------------------------------------------------
    @property
    def channels(self) -> tuple[str, ...]:
        """Names of the measured channels, in reading order."""
        return self.model.channels

    @property
    def x8(self) -> np.ndarray:
        """The estimated engine states (physical units)."""
        return self.xi[:8] * self.model.nominal[:8]

    @property
    def delta(self) -> np.ndarray:
        """The estimated disturbance states (physical units per second)."""
        return self.xi[8:] * self.model.nominal[8:]

    @property
    def std(self) -> np.ndarray:
        """Posterior σ of the estimated states (physical units)."""
        return np.sqrt(np.maximum(np.diag(self.P), 0.0)) * self.model.nominal

    def config(self) -> dict[str, Any]:
        """Return the filter's settings (model, Jacobian refresh, noise levels in physical units) as JSON-ready data."""
        return {"estimator": self.name, **self.model.config(), "jacobian_every": self.jacobian_every,
                "q_std": (np.sqrt(self.q) * self.model.nominal).tolist(),
                "r_abs": self.r_abs.tolist(), "r_rel": self.r_rel.tolist()}

    def reset(self, x0: np.ndarray, u0: Sequence[float], P0: np.ndarray | None = None) -> None:
        """Start at the engine state ``x0`` (8, physical) with the commands ``u0`` held in the past."""
        x0 = np.asarray(x0, dtype=float).reshape(-1)
        if x0.shape != (8,) or not np.all(np.isfinite(x0)):
            raise DimensionError(f"EKF.reset: x0 must be 8 finite engine states, got {x0.tolist()}")
        m = self.model
        self.xi = np.concatenate([x0 / m.nominal[:8], np.zeros(m.ne - 8)])
        self.h = m.history(*np.asarray(u0, dtype=float).reshape(2))
        self.P = np.diag(self.p0) if P0 is None else np.array(P0, dtype=float)
        self._y_pred = np.zeros(m.ny)
        self._C = np.zeros((m.ne, m.ny))
        self._s = np.zeros(m.ny)
        self.A = np.eye(m.ne)
        self._A_cm = self.A.copy()
        self.xi_pred, self.P_pred = self.xi.copy(), self.P.copy()
        self._ready = True
        self.k = 0

    def predict(self, u: Sequence[float], d: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
        r"""Time update with the command ``u`` (2) applied and ``d = [N_e, w_inj]`` over the last sample.

        Returns ``(y_pred, s)``: the predicted readings and the diagonal of :math:`C P^- C^\top`.
        """
        if not self._ready:
            raise ConfigurationError("EKF.predict called before reset()")
        t0 = time.perf_counter()
        frozen = self._pred_frozen is not None and self.k % self.jacobian_every != 0
        b = self._pred_frozen if frozen and self._pred_frozen is not None else self._pred
        ins = b.ins
        if frozen:
            ins[6][:] = self._A_cm
        ins[0][:] = self.xi
        ins[1][:] = self.h
        ins[2][:] = self.P
        ins[3][:] = u
        ins[4][:] = d
        ins[5][:] = self.q
        b.call()
        xp, hp, Pp, yp, C, s = b.outs[:6]
        self.xi_pred, self.h = xp.copy(), hp.copy()
        if not frozen:
            self._A_cm = b.outs[6].copy()
            self.A = self._A_cm.T.copy()           # CasADi column-major -> row-major
        self.P_pred = Pp.copy()
        self._y_pred, self._C, self._s = yp.copy(), C.copy(), s.copy()
        self._d = np.asarray(d, dtype=float)
        self.last_timing = {"predict": time.perf_counter() - t0}
        return self._y_pred, self._s

    def r(self, y_pred: np.ndarray | None = None) -> np.ndarray:
        """Measurement variances at the predicted readings."""
        yp = self._y_pred if y_pred is None else y_pred
        return (self.r_abs + self.r_rel * np.abs(yp)) ** 2

    def correct(self, y: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
        """Measurement update with the readings ``y`` (channel order) and ``mask`` (1 = use); returns :attr:`x8`."""
        t0 = time.perf_counter()
        b = self._upd
        ins = b.ins
        ins[2][:] = y
        mk = ins[5]
        mk[:] = 1.0 if mask is None else mask
        bad = ~np.isfinite(ins[2])
        if bad.any():                          # a missing reading is masked by itself
            mk[bad] = 0.0
            ins[2][bad] = 0.0
        ins[0][:] = self.xi_pred
        ins[1][:] = self.P_pred
        ins[3][:] = self._y_pred
        ins[4][:] = self._C
        r = ins[6]
        np.abs(self._y_pred, out=r)
        r *= self.r_rel
        r += self.r_abs
        r *= r
        b.call()
        xi, P = b.outs
        if np.isfinite(xi).all():
            self.xi = xi.copy()
            self.P = P.copy()
        else:                                  # keep the prediction
            self.xi, self.P = self.xi_pred.copy(), self.P_pred.copy()
        x8 = self.xi[:8]
        np.clip(x8, self._lo_s, self._hi_s, out=x8)
        self.k += 1
        self.last_timing["correct"] = time.perf_counter() - t0
        return self.x8

    def step(self, y: np.ndarray, u: Sequence[float], d: Sequence[float], mask: np.ndarray | None = None) -> np.ndarray:
        """:meth:`predict` then :meth:`correct`; returns the estimated engine states."""
        self.predict(u, d)
        return self.correct(y, mask)

    def innovation(self, y: np.ndarray) -> np.ndarray:
        r"""Return the normalized innovations :math:`\nu_i / \sqrt{S_{ii}}` of the readings ``y`` at the last prediction."""
        return (np.asarray(y, float) - self._y_pred) / np.sqrt(self._s + self.r())

    @property
    def y_pred(self) -> np.ndarray:
        """The readings predicted by the last time update (channel order, physical units)."""
        return self._y_pred

    @property
    def x8_pred(self) -> np.ndarray:
        """The engine states predicted by the last time update (physical units)."""
        return self.xi_pred[:8] * self.model.nominal[:8]

    @property
    def history(self) -> np.ndarray:
        """The delay states (commands applied in the past samples)."""
        return self.h.copy()
