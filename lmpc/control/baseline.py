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
  and the NMP behaviour, which is what makes it a useful foil.  The same class (without the rate limit,
  with bounded integrators, the VGT loop off) is the nominal controller that records the generated
  transient data (:mod:`lmpc.data.generate.transient`).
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
        """Return the controller's settings as JSON-ready data."""
        return {"controller": "MapFeedforward"}

    def reset(self, measurement: Mapping[str, Any], references: Mapping[str, Any] | None = None, **_: Any) -> None:
        """Do nothing: the map feed-forward has no state."""
        return None

    def step(self, measurement: Mapping[str, Any], references: Mapping[str, Any]) -> ControlStep:
        """Return the map actuator positions ``[u_egr, u_vgt]`` [%] at the references' ``n_e`` and ``w_inj``."""
        t0 = time.perf_counter()
        ue, uv = self.maps.actuators(_scalar(references["n_e"], "n_e"), max(_scalar(references["w_inj"], "w_inj"), 1.0))
        u = np.array([float(ue), float(uv)])
        return ControlStep(u=u, status="none", timings={"total": time.perf_counter() - t0},
                           info={"u_ff": u.copy(), "u_fb": np.zeros(2)})


class PIAirpath:
    r"""Actuator maps plus decoupled PI loops with anti-windup (module docstring).

    The one PI airpath controller of the package: the closed-loop comparison (:meth:`step`, the
    :class:`~lmpc.control.airpath.AirpathMPC` interface) and the nominal controller of the generated
    transient data (:func:`lmpc.data.generate.generate_transient`, which calls :meth:`control` with the map
    targets and feed-forward; there without a rate limit, with ``i_max`` and the VGT loop off).

    Per sample, with :math:`e = [\chi^{ref} - \chi_{egr},\ -(p^{ref}_{im} - p_{im})]` (the sign makes a
    positive error raise the command), :math:`u^{raw} = u_{ff} + K_p e + I` and :math:`u = \mathrm{clip}(
    u^{raw}, \underline u_k, \overline u_k)` (the bounds, narrowed by the rate limit around the last
    command); the integral terms :math:`I \leftarrow \mathrm{clip}(I + K_i e\,\Delta t, \pm i_{max})`
    advance unless :math:`u^{raw}` is at or beyond a bound in the direction of their increment
    (conditional integration).

    Parameters
    ----------
    maps : CalibrationMaps, optional
        The actuator maps of the feed-forward (default :func:`lmpc.engine.calibration.default_maps`).
    kp_egr, ki_egr : float
        EGR gains [% per unit chi, % per unit chi and second].
    kp_vgt, ki_vgt : float
        VGT gains [% per kPa, % per kPa and second].
    dt : float
        Sample time [s].
    u_lower, u_upper : (2,) array_like
        Actuator bounds [%] (as :class:`lmpc.control.airpath.AirpathMPC`).
    rate_limit : (2,) array_like or None
        Largest change of the command per sample [%]; ``None``: none.
    i_max : float or None
        Bound on each integral term [%]; ``None``: unbounded.
    """

    def __init__(self, maps: Any = None, *, kp_egr: float = 100.0, ki_egr: float = 400.0, kp_vgt: float = 0.3,
                 ki_vgt: float = 1.0, dt: float = 0.02, u_lower=(0.0, 20.0), u_upper=(80.0, 100.0),
                 rate_limit=(10.0, 10.0), i_max: float | None = None) -> None:
        self.ff = MapFeedforward(maps)
        self.kp = np.array([kp_egr, kp_vgt], dtype=float)
        self.ki = np.array([ki_egr, ki_vgt], dtype=float)
        for name, v in (("kp", self.kp), ("ki", self.ki)):
            if not (np.all(np.isfinite(v)) and np.all(v >= 0)):
                raise ConfigurationError(f"PIAirpath: the {name} gains must be finite and >= 0, got {v.tolist()}")
        self.dt = float(dt)
        if not (np.isfinite(self.dt) and self.dt > 0):
            raise ConfigurationError(f"PIAirpath: dt must be > 0 [s], got {dt!r}")
        self.lo, self.hi = np.asarray(u_lower, float).reshape(2), np.asarray(u_upper, float).reshape(2)
        if not np.all(self.lo < self.hi):
            raise ConfigurationError(f"PIAirpath: u_lower {self.lo.tolist()} must be below u_upper {self.hi.tolist()}")
        self.rate = None if rate_limit is None else np.asarray(rate_limit, float).reshape(2)
        if self.rate is not None and not np.all(self.rate > 0):
            raise ConfigurationError(f"PIAirpath: rate_limit must be > 0 [% per sample] or None, got {rate_limit!r}")
        self.i_max = None if i_max is None else float(i_max)
        if self.i_max is not None and not (self.i_max > 0):
            raise ConfigurationError(f"PIAirpath: i_max must be > 0 [%] or None, got {i_max!r}")
        self.integ = np.zeros(2)        # the integral terms I [%]
        self.u_prev: np.ndarray | None = None

    def config(self) -> dict[str, Any]:
        """Return the controller's settings (gains, sample time, limits) as JSON-ready data."""
        return {"controller": "PIAirpath", "kp": self.kp.tolist(), "ki": self.ki.tolist(), "dt": self.dt,
                "rate_limit": None if self.rate is None else self.rate.tolist(), "i_max": self.i_max}

    def reset(self, measurement: Mapping[str, Any] | None = None, references: Mapping[str, Any] | None = None, *,
              u0: Any = None) -> None:
        """Clear the integrators; ``u0`` (``[u_egr, u_vgt]`` [%]) is the last applied command for the rate limit."""
        self.integ = np.zeros(2)
        self.u_prev = None if u0 is None else np.asarray(u0, float).reshape(2)

    def control(self, u_ff: Any, e_chi: float, e_p_kpa: float) -> np.ndarray:
        """Return the command ``[u_egr, u_vgt]`` [%] of one sample and advance the integrators (class docstring).

        ``u_ff`` is the feed-forward ``[u_egr, u_vgt]`` [%], ``e_chi = chi_ref - chi_egr`` and
        ``e_p_kpa = p_im_ref - p_im`` [kPa] the tracking errors.
        """
        e = np.array([e_chi, -e_p_kpa], dtype=float)
        u_raw = np.asarray(u_ff, dtype=float) + self.kp * e + self.integ
        lo, hi = self.lo, self.hi
        if self.rate is not None and self.u_prev is not None:
            lo, hi = np.maximum(lo, self.u_prev - self.rate), np.minimum(hi, self.u_prev + self.rate)
        u = np.minimum(np.maximum(u_raw, lo), hi)
        d_i = self.ki * e * self.dt
        hold = ((u_raw >= hi) & (d_i > 0)) | ((u_raw <= lo) & (d_i < 0))
        new = self.integ + d_i
        if self.i_max is not None:
            new = np.clip(new, -self.i_max, self.i_max)
        self.integ = np.where(hold, self.integ, new)
        self.u_prev = u.copy()
        return u

    def step(self, measurement: Mapping[str, Any], references: Mapping[str, Any]) -> ControlStep:
        """Return the map feed-forward plus PI feedback on chi_egr and p_im, clipped to the bounds and rate limits."""
        t0 = time.perf_counter()
        uff = self.ff.step(measurement, references).u
        u = self.control(uff, _scalar(references["chi_ref"], "chi_ref") - float(measurement["chi_egr"]),
                         _scalar(references["p_im_ref"], "p_im_ref") - float(measurement["p_im_kpa"]))
        return ControlStep(u=u, status="none", timings={"total": time.perf_counter() - t0},
                           info={"u_ff": uff, "u_fb": u - uff, "saturated": (u <= self.lo) | (u >= self.hi)})
