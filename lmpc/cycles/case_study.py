"""The paper's case-study trace (section IV-A: a fuel tip-in, a tip-out, a speed ramp).

Defined in speed and fuel; the numbers are lmpc's (:class:`CaseStudySpec`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import ConfigurationError
from .drive_cycle import PLANT_N_MAX, PLANT_N_MIN, DriveCycle
from .envelope import Envelope, EnvelopeNotAvailable, default_envelope, resolve_envelope, torque_for_fuel

__all__ = ["CaseStudySpec", "case_study"]


@dataclass(frozen=True)
class CaseStudySpec:
    """The paper's section IV-A trace (a fuel tip-in, a tip-out, then a speed ramp), **our numbers**.

    The paper gives no values.  Defaults: 1200 rpm at 100 mg/stroke (a steady state of plant spec
    section 5.3, ≈ 760 N·m); tip-in to 150 mg at 5 s (the §5.4 fuel step, λ_O dips to ≈ 1.42: the
    transient smoke puff); tip-out back to 100 mg at 15 s; at 25–35 s a speed ramp 1200 → 1500 rpm at
    100 mg; hold to 50 s.  Tip-in and tip-out are 0.2 s linear ramps (no discontinuity to resample).
    """

    n_base_rpm: float = 1200.0
    n_end_rpm: float = 1500.0
    fuel_base_mg: float = 100.0
    fuel_tip_mg: float = 150.0
    t_tip_in_s: float = 5.0
    t_tip_out_s: float = 15.0
    t_ramp_start_s: float = 25.0
    t_ramp_end_s: float = 35.0
    duration_s: float = 50.0
    edge_s: float = 0.2
    dt_s: float = 0.1

    def breakpoints(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Piecewise-linear breakpoints ``(t, n_e, fuel)``."""
        s = self
        times = [0.0, s.t_tip_in_s, s.t_tip_in_s + s.edge_s, s.t_tip_out_s, s.t_tip_out_s + s.edge_s,
                 s.t_ramp_start_s, s.t_ramp_end_s, s.duration_s]
        if any(b <= a for a, b in zip(times, times[1:])) or s.edge_s <= 0:
            raise ConfigurationError(f"case-study breakpoints must be strictly increasing, got {times}")
        n = [s.n_base_rpm] * 6 + [s.n_end_rpm, s.n_end_rpm]
        f = [s.fuel_base_mg, s.fuel_base_mg, s.fuel_tip_mg, s.fuel_tip_mg] + [s.fuel_base_mg] * 4
        return np.array(times), np.array(n), np.array(f)


def case_study(envelope: Envelope | None = None, spec: CaseStudySpec | None = None, *,
               use_default_envelope: bool = True) -> DriveCycle:
    """Return the paper's case-study trace (:class:`CaseStudySpec`), defined in speed and fuel directly.

    The torque demand is derived from the fuel by inverting ``envelope.fuel_for_torque``
    (:func:`torque_for_fuel`).  With ``envelope=None`` the default envelope is used when it exists
    (``use_default_envelope``); otherwise ``torque`` is ``None`` (the trace needs no envelope).
    """
    spec = spec or CaseStudySpec()
    for name in ("n_base_rpm", "n_end_rpm"):
        v = getattr(spec, name)
        if not PLANT_N_MIN <= v <= PLANT_N_MAX:
            raise ConfigurationError(f"CaseStudySpec.{name} = {v} is outside {PLANT_N_MIN}-{PLANT_N_MAX} rpm")
    for name in ("fuel_base_mg", "fuel_tip_mg"):
        v = getattr(spec, name)
        if not 0 <= v <= 250:
            raise ConfigurationError(f"CaseStudySpec.{name} = {v} is outside 0-250 mg/stroke")
    if not spec.dt_s > 0:
        raise ConfigurationError(f"CaseStudySpec.dt_s must be > 0, got {spec.dt_s}")
    tb, nb, fb = spec.breakpoints()
    K = int(round(spec.duration_s / spec.dt_s))
    t = np.arange(K + 1) * spec.dt_s
    n = np.interp(t, tb, nb)
    fuel = np.interp(t, tb, fb)
    env = envelope
    if env is None and use_default_envelope:
        try:
            env = default_envelope()
        except EnvelopeNotAvailable:
            env = None
    torque = None if env is None else torque_for_fuel(resolve_envelope(env), n, fuel)
    prov = {
        "source": "case-study trace of Zhang et al. ACC 2024 section IV-A (tip-in, tip-out, speed ramp); "
                  "numbers chosen by lmpc (see lmpc.cycles.CaseStudySpec)",
        "spec": {k: getattr(spec, k) for k in spec.__dataclass_fields__},
        "torque": "from fuel via the envelope" if torque is not None else "not available (no envelope)",
    }
    return DriveCycle(t, n, torque, np.zeros(t.size, bool), fuel, name="case-study", provenance=prov)
