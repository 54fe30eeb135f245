r"""A second, non-engine example: an exothermic CSTR controlled from one :class:`~lmpc.ocp.OCP`.

The reactor (the irreversible first-order reaction :math:`A \to B` in a cooled, perfectly mixed tank; the
benchmark of Seborg et al., *Process Dynamics and Control*, Example 2.5, with the parameters of its
MATLAB/Simulink case study) has the states :math:`x = (C_A\ \mathrm{[mol/L]},\ T\ \mathrm{[K]})`, the input
:math:`u = T_c` [K] (coolant temperature) and the measured disturbance :math:`d = T_f` [K] (feed
temperature):

.. math::

    \dot C_A = \frac{q}{V}(C_{Af} - C_A) - k_0 e^{-E/(RT)} C_A, \qquad
    \dot T = \frac{q}{V}(T_f - T) + \frac{-\Delta H}{\rho C_p} k_0 e^{-E/(RT)} C_A
             + \frac{UA}{V \rho C_p}(T_c - T),

with :math:`q = 100` L/min, :math:`V = 100` L, :math:`\rho = 1000` g/L, :math:`C_p = 0.239` J/(g K),
:math:`-\Delta H = 5\cdot 10^4` J/mol, :math:`E/R = 8750` K, :math:`k_0 = 7.2\cdot 10^{10}` 1/min,
:math:`UA = 5\cdot 10^4` J/(min K), :math:`C_{Af} = 1` mol/L.  Time is in minutes; the model is discretized
by ``substeps`` RK4 steps per sample ``dt``.  At :math:`T_c = 300` K, :math:`T_f = 350` K the steady state
:math:`C_A = 0.5`, :math:`T = 350` K is open-loop unstable, and lowering :math:`C_A` needs a hotter,
more sensitive reactor: a strongly nonlinear problem for a linearized MPC.

The OCP tracks a concentration reference ``c_ref`` (a :class:`~lmpc.ocp.Param`) with a rate penalty on
the coolant, keeps the coolant in ``[250, 350]`` K and its moves within ``±10`` K per sample, and keeps the
reactor below ``t_max`` = 370 K (a soft bound with an exact 1-norm penalty: a runaway guard).  The weights
are chosen for a well-conditioned QP in the normalised units of the signal nominal values (a quadratic slack
penalty in K² made OSQP stall: the Hessian's diagonal then spans 0 to 2.5e5).

The plant used in the closed loop can differ from the model (``k0_scale``): an ASSUMED 10 % error in the
pre-exponential factor, a stand-in for plant-model mismatch: the positional form then settles with an
offset, the velocity (rate-based) form does not.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..models import CasadiModel
from ..ocp import OCP, Affine, Param
from ..signals import SignalSpec

__all__ = ["CSTR_PARAMETERS", "cstr_model", "cstr_ocp", "steady_state", "reference_schedule"]

CSTR_PARAMETERS: dict[str, float] = {
    "q": 100.0, "V": 100.0, "rho": 1000.0, "Cp": 0.239, "mdelH": 5e4, "EoverR": 8750.0, "k0": 7.2e10,
    "UA": 5e4, "CAf": 1.0,
}


def _rhs(x, u, d, p: dict[str, float], ops: Any):
    """Continuous-time right-hand side for NumPy (``ops = np``) or CasADi (``ops = casadi``) values."""
    ca_, T = x[0], x[1]
    tc, tf = u[0], d[0]
    k = p["k0"] * ops.exp(-p["EoverR"] / T)
    r = k * ca_
    dca = p["q"] / p["V"] * (p["CAf"] - ca_) - r
    dT = (p["q"] / p["V"] * (tf - T) + p["mdelH"] / (p["rho"] * p["Cp"]) * r
          + p["UA"] / (p["V"] * p["rho"] * p["Cp"]) * (tc - T))
    return dca, dT


def cstr_model(*, dt: float = 0.05, substeps: int = 4, k0_scale: float = 1.0) -> CasadiModel:
    """Return the discrete-time CSTR (RK4, ``substeps`` per ``dt`` minutes) as a :class:`~lmpc.models.CasadiModel`."""
    import casadi as ca

    p = dict(CSTR_PARAMETERS)
    p["k0"] *= float(k0_scale)
    x, u, d = ca.SX.sym("x", 2), ca.SX.sym("u", 1), ca.SX.sym("d", 1)

    def f(xx):
        dca, dT = _rhs(xx, u, d, p, ca)
        return ca.vertcat(dca, dT)

    h = dt / substeps
    xk = x
    for _ in range(substeps):
        k1 = f(xk)
        k2 = f(xk + h / 2 * k1)
        k3 = f(xk + h / 2 * k2)
        k4 = f(xk + h * k3)
        xk = xk + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return CasadiModel(x, u, xk, d, name="cstr",
                       state_specs=(SignalSpec("c_a", "mol/L", 0.5), SignalSpec("T", "K", 350.0)),
                       input_specs=(SignalSpec("T_c", "K", 300.0),),
                       disturbance_specs=(SignalSpec("T_f", "K", 350.0),))


def steady_state(c_a: float, t_f: float = 350.0) -> tuple[np.ndarray, float]:
    """Return the steady state ``(x = [c_a, T], T_c)`` with concentration ``c_a`` (closed form of the balances)."""
    p = CSTR_PARAMETERS
    if not (0.0 < c_a < p["CAf"]):
        raise ValueError(f"c_a must be in (0, {p['CAf']}) mol/L, got {c_a!r}")
    k = p["q"] / p["V"] * (p["CAf"] - c_a) / c_a
    T = p["EoverR"] / np.log(p["k0"] / k)
    r = k * c_a
    tc = T - (p["q"] / p["V"] * (t_f - T) + p["mdelH"] / (p["rho"] * p["Cp"]) * r) / (
        p["UA"] / (p["V"] * p["rho"] * p["Cp"]))
    return np.array([c_a, T]), float(tc)


def cstr_ocp(model: Any = None, *, N: int = 20, dt: float = 0.05, q_c: float = 100.0, r_tc: float = 0.01,
             t_max: float = 370.0, soft_weight: float = 10.0,
             form: str = "positional") -> OCP:
    """Return the tracking OCP of the module docstring (parameter ``c_ref`` [mol/L]; runtime ``d`` = ``T_f``)."""
    model = model if model is not None else cstr_model(dt=dt)
    ocp = OCP(model, N=N, dt=dt, form=form, name="cstr")
    ocp.add_tracking("x", q_c, reference=Param("c_ref"), index=0, name="concentration")
    ocp.set_rate_penalty(r_tc)
    ocp.set_input_bounds(250.0, 350.0)
    ocp.set_rate_bounds(-10.0, 10.0)
    ocp.add_soft_bound(Affine(x=[[0.0, 1.0]]), upper=t_max, linear=soft_weight, name="runaway")
    return ocp


def reference_schedule(k: int, dt: float = 0.05) -> dict[str, float]:
    """Return the concentration reference of the example at sample ``k``: 0.5 mol/L, 0.35 from 0.5 min, 0.45 from 3 min."""
    t = k * dt
    return {"c_ref": 0.5 if t < 0.5 else (0.35 if t < 3.0 else 0.45)}
