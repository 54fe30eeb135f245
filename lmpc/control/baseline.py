r"""Baseline controllers: the look-up-table supervisor ("w/o EMPC") and simple airpath comparisons.

:class:`MapSupervisor` is the paper's baseline set-point source.  Every supervisor sample it returns

.. math::

    u = [p_{im}^{ref},\ \chi_{egr}^{ref},\ w_{inj}] = [p_{im,trg}(N_e, w_{trg}),\ \chi_{trg}(N_e, w_{trg}),\ w_{trg}],

the calibration maps (:func:`lmpc.engine.calibration.default_maps`) evaluated at the current speed and
fuel target, with the fuel passed through unchanged.  It is the interface the economic MPC implements:
``step(measurement, references) -> ControlStep`` with ``references = {"n_e", "w_inj_trg"}`` (plus
optional previews; the first preview sample is used) and ``u = [p_im_ref_kpa, chi_ref, w_inj_mg]``;
``info`` holds the map targets ``p_im_trg_kpa`` and ``chi_trg``.  When the references do not carry the
operating point (a caller that passes the EMPC's measurement only, e.g. the RNN surrogate runner of
:mod:`lmpc.studies.reproduce`), it is read from the measurement: ``N_e`` (or ``n_e``, ``speed_rpm``) and
``w_inj_trg`` (or ``w_trg``).  It is the one baseline supervisor of the loop, the real-time loop, the
scenario composition (:func:`lmpc.sim.compose.make_supervisor`) and the studies.

Airpath comparisons (same interface as :class:`lmpc.control.airpath.AirpathMPC`):

* :class:`MapFeedforward` - the actuator maps only, open loop:
  :math:`u = [u_{egr,ff}(N_e, w_{inj}),\ u_{vgt,ff}(N_e, w_{inj})]`;
* :class:`PIAirpath` - the actuator maps plus two decoupled PI loops, EGR valve on :math:`\chi_{egr}`
  and VGT on :math:`p_{im}` (closing the VGT raises the pressure, hence the negative gain),

  .. math::

      u_{egr} = u_{egr,ff} + K_{p,e} e_\chi + K_{i,e}\textstyle\int e_\chi,\qquad
      u_{vgt} = u_{vgt,ff} - K_{p,v} e_p - K_{i,v}\textstyle\int e_p,

  with conditional integration (the integrator stops while its actuator saturates in the direction of
  the error: anti-windup) and the same bounds and rate limits as the MPC.  It ignores the sign reversal
  and the NMP behaviour, which is what makes it a useful foil.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from typing import Any

import numpy as np

from ..errors import ConfigurationError
from .base import ControlStep

__all__ = ["MapSupervisor", "MapFeedforward", "PIAirpath"]


def _scalar(v: Any, name: str) -> float:
    a = np.asarray(v, dtype=float).reshape(-1)
    if a.size == 0 or not np.isfinite(a[0]):
        raise ConfigurationError(f"references[{name!r}] must be a finite number, got {v!r}")
    return float(a[0])


class MapSupervisor:
    """The look-up-table supervisor "w/o EMPC" (module docstring).

    Parameters
    ----------
    maps : CalibrationMaps, optional
        Default :func:`lmpc.engine.calibration.default_maps`.
    """

    name = "maps"

    def __init__(self, maps: Any = None) -> None:
        if maps is None:
            from ..engine.calibration import default_maps

            maps = default_maps()
        self.maps = maps

    def config(self) -> dict[str, Any]:
        """Return the controller's description for run manifests."""
        return {"controller": "MapSupervisor", "maps": repr(self.maps)}

    def reset(self, measurement: Mapping[str, Any] | None = None, references: Mapping[str, Any] | None = None) -> None:
        """Do nothing: the supervisor has no state."""
        return None

    @staticmethod
    def operating_point(measurement: Mapping[str, Any] | None,
                        references: Mapping[str, Any] | None) -> tuple[float, float]:
        """Return ``(n_e [rpm], w_inj_trg [mg/stroke])`` from the references, else from the measurement.

        Raises
        ------
        ConfigurationError
            Neither names the speed or the fuel target, or the value is not a finite number.
        """
        refs, meas = references or {}, measurement or {}
        out = []
        for ref_key, meas_keys in (("n_e", ("N_e", "n_e", "speed_rpm")), ("w_inj_trg", ("w_inj_trg", "w_trg"))):
            if ref_key in refs:
                out.append(_scalar(refs[ref_key], ref_key))
                continue
            key = next((k for k in meas_keys if k in meas), None)
            if key is None:
                raise ConfigurationError(f"MapSupervisor.step: references[{ref_key!r}] or one of measurement"
                                         f"{list(meas_keys)} is needed, got references {sorted(refs)} and "
                                         f"measurement {sorted(meas)}")
            v = np.asarray(meas[key], dtype=float).reshape(-1)
            if v.size == 0 or not np.isfinite(v[0]):
                raise ConfigurationError(f"measurement[{key!r}] must be a finite number, got {meas[key]!r}")
            out.append(float(v[0]))
        return out[0], out[1]

    def step(self, measurement: Mapping[str, Any] | None, references: Mapping[str, Any] | None = None) -> ControlStep:
        """Return the calibration maps' set-points at the current speed and fuel target (module docstring)."""
        t0 = time.perf_counter()
        n_e, w = self.operating_point(measurement, references)
        w = max(w, 0.0)
        p, chi = self.maps.setpoints(n_e, max(w, 1.0))
        p, chi = float(p), float(chi)
        return ControlStep(u=np.array([p, chi, w]), status="none", timings={"total": time.perf_counter() - t0},
                           info={"p_im_trg_kpa": p, "chi_trg": chi, "w_inj_trg": w})


class MapFeedforward:
    """Open-loop actuator maps as an airpath controller (module docstring)."""

    def __init__(self, maps: Any = None) -> None:
        if maps is None:
            from ..engine.calibration import default_maps

            maps = default_maps()
        self.maps = maps

    def config(self) -> dict[str, Any]:
        return {"controller": "MapFeedforward"}

    def reset(self, measurement: Mapping[str, Any], references: Mapping[str, Any] | None = None, **_: Any) -> None:
        return None

    def step(self, measurement: Mapping[str, Any], references: Mapping[str, Any]) -> ControlStep:
        t0 = time.perf_counter()
        ue, uv = self.maps.actuators(_scalar(references["n_e"], "n_e"), max(_scalar(references["w_inj"], "w_inj"), 1.0))
        u = np.array([float(ue), float(uv)])
        return ControlStep(u=u, status="none", timings={"total": time.perf_counter() - t0},
                           info={"u_ff": u.copy(), "u_fb": np.zeros(2)})


class PIAirpath:
    """Actuator maps plus decoupled PI loops with anti-windup (module docstring).

    Parameters
    ----------
    kp_egr, ki_egr : EGR gains [% per unit chi, % per unit chi and second].
    kp_vgt, ki_vgt : VGT gains [% per kPa, % per kPa and second].
    dt : sample time [s].
    u_lower, u_upper, rate_limit : as :class:`lmpc.control.airpath.AirpathMPC`.
    """

    def __init__(self, maps: Any = None, *, kp_egr: float = 100.0, ki_egr: float = 400.0, kp_vgt: float = 0.3,
                 ki_vgt: float = 1.0, dt: float = 0.02, u_lower=(0.0, 20.0), u_upper=(80.0, 100.0),
                 rate_limit=(10.0, 10.0)) -> None:
        self.ff = MapFeedforward(maps)
        self.kp = np.array([kp_egr, kp_vgt], dtype=float)
        self.ki = np.array([ki_egr, ki_vgt], dtype=float)
        self.dt = float(dt)
        self.lo, self.hi = np.asarray(u_lower, float), np.asarray(u_upper, float)
        self.rate = np.asarray(rate_limit, float)
        self.integ = np.zeros(2)
        self.u_prev: np.ndarray | None = None

    def config(self) -> dict[str, Any]:
        return {"controller": "PIAirpath", "kp": self.kp.tolist(), "ki": self.ki.tolist(), "dt": self.dt}

    def reset(self, measurement: Mapping[str, Any], references: Mapping[str, Any] | None = None, *,
              u0: Any = None) -> None:
        self.integ[:] = 0.0
        self.u_prev = None if u0 is None else np.asarray(u0, float).reshape(2)

    def step(self, measurement: Mapping[str, Any], references: Mapping[str, Any]) -> ControlStep:
        t0 = time.perf_counter()
        uff = self.ff.step(measurement, references).u
        e = np.array([_scalar(references["chi_ref"], "chi_ref") - float(measurement["chi_egr"]),
                      -(_scalar(references["p_im_ref"], "p_im_ref") - float(measurement["p_im_kpa"]))])
        u_raw = uff + self.kp * e + self.ki * self.integ
        lo, hi = self.lo, self.hi
        if self.u_prev is not None:
            lo, hi = np.maximum(lo, self.u_prev - self.rate), np.minimum(hi, self.u_prev + self.rate)
        u = np.clip(u_raw, lo, hi)
        wind = ((u_raw > hi) & (e > 0)) | ((u_raw < lo) & (e < 0))
        self.integ += np.where(wind, 0.0, e * self.dt)
        self.u_prev = u.copy()
        return ControlStep(u=u, status="none", timings={"total": time.perf_counter() - t0},
                           info={"u_ff": uff, "u_fb": u - uff, "saturated": (u <= self.lo) | (u >= self.hi)})
