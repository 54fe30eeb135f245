r"""The Wahlstrom-Eriksson mean-value diesel engine model, written once (plant spec section 3).

State, input and the continuous model:

.. math::

    x = [p_{im},\ p_{em},\ X_{Oim},\ X_{Oem},\ \omega_t,\ \tilde u_{egr1},\ \tilde u_{egr2},\ \tilde u_{vgt}],
    \qquad u = [u_\delta,\ u_{egr},\ u_{vgt},\ n_e]

    \dot x = f(x, u; p),\qquad y = h(x, u; p)

Units: Pa, -, -, -, rad/s, %, %, % for the states; mg/stroke (mg per cylinder and cycle), %, %, rpm for the
inputs (fuel in mg/stroke throughout lmpc, see :mod:`lmpc.signals`).
``u_egr`` and ``u_vgt`` are the commands *after* the transport delays (the plant applies the delays,
see :mod:`lmpc.engine.plant`); they drive the actuator lags

.. math::

    \dot{\tilde u}_{egr,i} = (u_{egr} - \tilde u_{egr,i})/\tau_{egr,i},\quad
    \dot{\tilde u}_{vgt} = (u_{vgt} - \tilde u_{vgt})/\tau_{vgt},\quad
    \tilde u_{egr} = K_{egr}\tilde u_{egr1} - (K_{egr}-1)\tilde u_{egr2}.

Without actuator dynamics (``params.actuator_dynamics=False``) the effective positions are the commands,
``ũ = u``; the actuator states still follow their lags but do not act on the gas states.

The equations of spec sections 3.1-3.8, with every guard of 3.9, are written once in
:func:`engine_rhs` against a small math backend ``ops``: :data:`NUMPY_OPS` evaluates them on arrays (a
batch of points broadcasts along leading axes, the last axis indexes states/inputs), and
:func:`casadi_ops` on CasADi ``SX``/``MX`` symbols, from which :func:`build_rhs_function` and
:func:`build_rk4_function` make CasADi functions with exact Jacobians (AD).

The cylinder-temperature algebraic loop (section 3.4.4) is solved by ``params.n_fixed_point`` unrolled
fixed-point iterations from the fixed start ``x_r = x_r_Init``, ``T_1 = T_1_Init`` (default 8 iterations,
converged to ~1e-12 relative), so the model is a pure function of ``(x, u)``.  The "thesis" variant
(``params.thesis_cylinder_temperature=True``) performs exactly one iteration from that start, as the
mpc_thesis MATLAB re-implementation does (section 5.2).

Two guards are written so that their *derivatives* stay finite where the hard guard is active (values are
unchanged): ``(Pi_c - 1)^c_pi`` is evaluated as ``0`` for ``Pi_c <= 1`` and the square roots of clipped
arguments use ``sqrt(max(arg, 1e-300))`` (value ``1e-150`` instead of ``0``).
"""

from __future__ import annotations

import math
from types import SimpleNamespace
from typing import Any

import numpy as np

from .params import DEFAULT_PARAMS, EngineParams, parameter_vector_length, unflatten

STATE_NAMES: tuple[str, ...] = ("p_im", "p_em", "X_Oim", "X_Oem", "omega_t", "u_egr1", "u_egr2", "u_vgt")
STATE_UNITS: tuple[str, ...] = ("Pa", "Pa", "-", "-", "rad/s", "%", "%", "%")
INPUT_NAMES: tuple[str, ...] = ("u_delta", "u_egr", "u_vgt", "n_e")
INPUT_UNITS: tuple[str, ...] = ("mg/stroke", "%", "%", "rpm")
#: input saturation of spec section 3.1, in INPUT_NAMES order
INPUT_LIMITS: tuple[tuple[float, float], ...] = ((1.0, 250.0), (0.0, 100.0), (20.0, 100.0), (500.0, 2000.0))

#: output names in the order of the output vector ``y`` of the CasADi functions
OUTPUT_NAMES: tuple[str, ...] = (
    "p_im", "p_em", "X_Oim", "X_Oem", "omega_t", "n_t", "u_egr_act", "u_vgt_act",
    "W_c", "W_egr", "W_ei", "W_eo", "W_f", "W_t", "x_egr", "lambda_O", "lambda_air", "M_e",
    "T_em", "T_e", "T_c", "eta_c", "eta_tm", "BSR", "P_c", "Pt_eta_m", "x_r", "T_1", "eta_vol",
    "n_e", "u_delta", "u_egr", "u_vgt", "T_im", "p_im_kpa", "chi_egr",
)
OUTPUT_UNITS: dict[str, str] = {
    "p_im": "Pa", "p_em": "Pa", "X_Oim": "-", "X_Oem": "-", "omega_t": "rad/s", "n_t": "rpm",
    "u_egr_act": "%", "u_vgt_act": "%", "W_c": "kg/s", "W_egr": "kg/s", "W_ei": "kg/s", "W_eo": "kg/s",
    "W_f": "kg/s", "W_t": "kg/s", "x_egr": "-", "lambda_O": "-", "lambda_air": "-", "M_e": "N*m",
    "T_em": "K", "T_e": "K", "T_c": "K", "eta_c": "-", "eta_tm": "-", "BSR": "-", "P_c": "W",
    "Pt_eta_m": "W", "x_r": "-", "T_1": "K", "eta_vol": "-", "n_e": "rpm", "u_delta": "mg/stroke",
    "u_egr": "%", "u_vgt": "%", "T_im": "K", "p_im_kpa": "kPa", "chi_egr": "-",
}
OUTPUT_INDEX: dict[str, int] = {n: i for i, n in enumerate(OUTPUT_NAMES)}

NX, NU, NY = len(STATE_NAMES), len(INPUT_NAMES), len(OUTPUT_NAMES)

_TINY = 1e-300


# ---------------------------------------------------------------------------------------------------
# math backends
# ---------------------------------------------------------------------------------------------------
class NumpyOps:
    """NumPy math backend: element-wise, broadcasting; the last axis of ``x``/``u`` is the component."""

    name = "numpy"
    sqrt = staticmethod(np.sqrt)
    exp = staticmethod(np.exp)
    fmin = staticmethod(np.minimum)
    fmax = staticmethod(np.maximum)
    power = staticmethod(np.power)
    pi = math.pi

    @staticmethod
    def if_else(cond, a, b):
        """Return ``a`` where ``cond`` holds, else ``b`` (element-wise)."""
        return np.where(cond, a, b)

    @staticmethod
    def clip(v, lo, hi):
        """Return ``v`` clipped to ``[lo, hi]`` (element-wise)."""
        return np.minimum(np.maximum(v, lo), hi)

    @staticmethod
    def comp(v, i):
        """Return component ``i`` of ``v`` (its last axis)."""
        return v[..., i]

    @staticmethod
    def stack(items):
        """Stack ``items`` (broadcast to one shape) along a new last axis."""
        return np.stack(np.broadcast_arrays(*items), axis=-1)


class CasadiOps:
    """CasADi math backend (``SX`` or ``MX``); ``x``/``u`` are column vectors."""

    name = "casadi"
    pi = math.pi

    def __init__(self) -> None:
        import casadi as ca

        self.ca = ca
        self.sqrt = ca.sqrt
        self.exp = ca.exp
        self.fmin = ca.fmin
        self.fmax = ca.fmax
        self.power = ca.power

    def if_else(self, cond, a, b):
        """Return ``a`` where ``cond`` holds, else ``b`` (``casadi.if_else``)."""
        return self.ca.if_else(cond, a, b)

    def clip(self, v, lo, hi):
        """Return ``v`` clipped to ``[lo, hi]`` (``fmin``/``fmax``)."""
        return self.ca.fmin(self.ca.fmax(v, lo), hi)

    @staticmethod
    def comp(v, i):
        """Return entry ``i`` of the column vector ``v``."""
        return v[i]

    def stack(self, items):
        """Stack the scalar expressions ``items`` into a column vector."""
        return self.ca.vertcat(*items)


NUMPY_OPS = NumpyOps()
_CASADI_OPS: CasadiOps | None = None


def casadi_ops() -> CasadiOps:
    """Return the CasADi backend (imports casadi on first use)."""
    global _CASADI_OPS
    if _CASADI_OPS is None:
        _CASADI_OPS = CasadiOps()
    return _CASADI_OPS


def _polyval(c, v):
    out = c[0]
    for ck in c[1:]:
        out = out * v + ck
    return out


def _safe_sqrt(ops, v):
    """sqrt(max(v, 0)) with a finite derivative where the guard is active (value 1e-150 there)."""
    return ops.sqrt(ops.fmax(v, _TINY))


# ---------------------------------------------------------------------------------------------------
# the model
# ---------------------------------------------------------------------------------------------------
def cylinder_temperature(W_f, W_ei, Pi_e, p, ops=NUMPY_OPS, n_iter: int | None = None,
                         thesis: bool | None = None):
    r"""Cylinder-out temperature loop of spec section 3.4.4.

    Iterates ``(x_r, T_1) -> (x_r', T_e, T_1')`` ``n_iter`` times from ``x_r = x_r_Init``,
    ``T_1 = T_1_Init`` (one time in the thesis variant).

    Returns
    -------
    T_e, x_r, T_1
        Cylinder-out temperature [K] of the last iteration and the updated residual gas fraction and
        inlet-valve-closing temperature [K].
    """
    if thesis is None:
        thesis = bool(p.thesis_cylinder_temperature)
    if n_iter is None:
        n_iter = 1 if thesis else int(p.n_fixed_point)
    ga = p.gamma_a
    rc_g1 = ops.power(p.r_c, ga - 1.0)
    x_r = p.x_r_Init + 0.0 * W_f
    T_1 = p.T_1_Init + 0.0 * W_f
    T_e = None
    for _ in range(n_iter):
        q_in = W_f * p.q_HV * (1.0 - x_r) / (W_f + W_ei)
        x_p = 1.0 + q_in * p.x_cv / (p.c_va * T_1 * rc_g1)
        x_v = 1.0 + q_in * (1.0 - p.x_cv) / (p.c_pa * (q_in * p.x_cv / p.c_va + T_1 * rc_g1))
        x_r_new = ops.clip(ops.power(Pi_e, 1.0 / ga) * ops.power(x_p, -1.0 / ga) / (p.r_c * x_v), 0.0, 1.0)
        T_e = ops.fmin(1500.0, p.eta_sc * ops.power(Pi_e, 1.0 - 1.0 / ga) * ops.power(p.r_c, 1.0 - ga)
                       * ops.power(x_p, 1.0 / ga - 1.0)
                       * (q_in * ((1.0 - p.x_cv) / p.c_pa + p.x_cv / p.c_va) + T_1 * rc_g1))
        T_1 = ops.fmax(273.0, x_r_new * T_e + (1.0 - x_r_new) * p.T_im)
        x_r = x_r_new
    return T_e, x_r, T_1


def engine_rhs(x, u, p: Any = DEFAULT_PARAMS, ops: Any = NUMPY_OPS) -> tuple[Any, dict[str, Any]]:
    r"""Right-hand side and outputs of the engine model (spec section 3).

    Parameters
    ----------
    x : array_like (..., 8) or CasADi (8, 1)
        State ``[p_im, p_em, X_Oim, X_Oem, omega_t, u_egr1, u_egr2, u_vgt]``.
    u : array_like (..., 4) or CasADi (4, 1)
        Input ``[u_delta, u_egr, u_vgt, n_e]``, actuator commands already delayed; saturated here
        (section 3.1).
    p : EngineParams or namespace
        Parameters (numeric, or symbolic with the same attribute names, see :func:`symbolic_params`).
    ops : math backend
        :data:`NUMPY_OPS` (default) or :func:`casadi_ops`.

    Returns
    -------
    xdot : same kind as ``x``
        Time derivative of the state.
    outputs : dict
        The signals of :data:`OUTPUT_NAMES` (SI units unless stated in :data:`OUTPUT_UNITS`).
    """
    c = ops.comp
    p_im, p_em, X_Oim, X_Oem, w_t = c(x, 0), c(x, 1), c(x, 2), c(x, 3), c(x, 4)
    ue1, ue2, uv = c(x, 5), c(x, 6), c(x, 7)

    # 3.1 input saturation
    u_delta = ops.clip(c(u, 0), *INPUT_LIMITS[0])
    u_egr = ops.clip(c(u, 1), *INPUT_LIMITS[1])
    u_vgt = ops.clip(c(u, 2), *INPUT_LIMITS[2])
    n_e = ops.clip(c(u, 3), *INPUT_LIMITS[3])

    # 3.5 / 3.6 actuators
    if p.actuator_dynamics:
        ut_egr = p.K_egr * ue1 - (p.K_egr - 1.0) * ue2
        ut_vgt = uv
    else:
        ut_egr = u_egr + 0.0 * ue1
        ut_vgt = u_vgt + 0.0 * uv
    due1 = (u_egr - ue1) / p.tau_egr1
    due2 = (u_egr - ue2) / p.tau_egr2
    duv = (u_vgt - uv) / p.tau_vgt

    # 3.4.1 cylinder flows
    cv = p.c_volVec
    eta_vol = cv[0] * ops.sqrt(p_im) + cv[1] * ops.sqrt(n_e) + cv[2]
    W_ei = eta_vol * p_im * n_e * p.V_d / (120.0 * p.R_a * p.T_im)
    W_f = 1e-6 / 120.0 * u_delta * n_e * p.n_cyl
    W_eo = W_f + W_ei

    # 3.4.2 oxygen
    lambda_air = W_ei / (W_f * p.AFs)
    lambda_O = lambda_air * X_Oim / p.X_Oc
    X_Oe = ops.fmax(0.0, (W_ei * X_Oim - W_f * p.AFs * p.X_Oc) / (W_f + W_ei))

    # 3.4.3 torque
    W_ig = (p.eta_igch * ops.fmin(lambda_O, 1.0) * (1.0 - ops.power(p.r_c, 1.0 - p.gamma_c))
            * u_delta * 1e-6 * p.n_cyl * p.q_HV)
    W_p = p.V_d * (p_em - p_im)
    n_er = n_e / 1000.0
    W_fric = p.V_d * 1e5 * _polyval(p.c_fricVec, n_er)
    M_e = (W_ig - W_p - W_fric) / (4.0 * math.pi)

    # 3.4.4 cylinder-out temperature, 3.4.5 pipe heat loss
    Pi_e = p_em / p_im
    T_e, x_r, T_1 = cylinder_temperature(W_f, W_ei, Pi_e, p, ops)
    T_em = p.T_w + (T_e - p.T_w) * ops.exp(-p.h_tot * math.pi * p.d_pipe * p.l_pipe * p.n_pipe
                                           / (W_eo * p.c_pe))

    # 3.5 EGR valve
    ce = p.c_egr
    u_bar = ops.fmin(ut_egr, -ce[1] / (2.0 * ce[0]))
    f_egr = ops.fmax(0.0, ce[0] * u_bar * u_bar + ce[1] * u_bar + ce[2])
    Pi_egr = ops.clip(p_im / p_em, p.PI_egropt, 1.0)
    Psi_egr = 1.0 - ((1.0 - Pi_egr) / (1.0 - p.PI_egropt) - 1.0) ** 2
    sq_em = ops.sqrt(T_em * p.R_e)
    W_egr = p.A_egrmax * f_egr * p_em * Psi_egr / sq_em

    # 3.6 turbine
    Pi_t = ops.fmin(p.p_amb / p_em, 0.9999)
    f_vgt = ops.fmax(0.0, p.c_f2 + p.c_f1 * _safe_sqrt(ops, 1.0 - ((ut_vgt - p.c_vgt2) / p.c_vgt1) ** 2))
    W_t = p.A_vgtmax * p_em * f_vgt * ops.sqrt(1.0 - ops.power(Pi_t, p.K_t)) / sq_em
    pit_e = 1.0 - ops.power(Pi_t, 1.0 - 1.0 / p.gamma_e)
    BSR = ops.clip(p.R_t * w_t / ops.sqrt(2.0 * p.c_pe * T_em * pit_e), 0.0, 2.0 * p.BSR_opt)
    cm1, cm2, cm3 = p.c_mVec
    w_bar = ops.fmax(w_t, cm2)
    c_m = ops.if_else(w_bar >= p.w_tlin,
                      cm1 * ops.power(ops.fmax(w_bar - cm2, p.w_tlin - cm2), cm3),
                      p.c_mlin * (w_bar - cm2) / (p.w_tlin - cm2))
    eta_tm = ops.clip(p.eta_tmmax - c_m * (BSR - p.BSR_opt) ** 2, 0.2, 1.0)
    Pt_eta_m = W_t * p.c_pe * eta_tm * T_em * pit_e

    # 3.7 compressor
    Pi_c = ops.fmax(p_im / p.p_amb, 1.0)
    pic_a = ops.power(Pi_c, 1.0 - 1.0 / p.gamma_a) - 1.0
    Psi_c = 2.0 * p.c_pa * p.T_amb * pic_a / (p.R_c ** 2 * w_t ** 2)
    c_psi1 = ops.fmax(0.0, _polyval(p.c_wpsiVec, w_t))
    c_phi1 = ops.fmax(0.1, _polyval(p.c_wphiVec, w_t))
    Phi_c = ops.fmax(0.0, p.c_phi2 + _safe_sqrt(ops, (1.0 - c_psi1 * (Psi_c - p.c_psi2) ** 2) / c_phi1))
    W_c = ops.fmax(1e-4, p.p_amb * math.pi * p.R_c ** 3 * w_t * Phi_c / (p.R_a * p.T_amb))
    dpi = Pi_c - 1.0
    pi_c = ops.if_else(dpi > 0.0, ops.power(ops.fmax(dpi, _TINY), p.c_pi), 0.0 * dpi)
    chi1 = W_c - p.w_copt
    chi2 = pi_c - p.pi_copt
    Q = p.Q_c
    quad = Q[0][0] * chi1 * chi1 + (Q[0][1] + Q[1][0]) * chi1 * chi2 + Q[1][1] * chi2 * chi2
    eta_c = ops.fmax(0.2, p.eta_cmax - quad)
    T_c = p.T_amb + p.T_amb * pic_a / eta_c
    P_c = W_c * p.c_pa * (T_c - p.T_amb)

    # 3.2 intake manifold, 3.3 exhaust manifold, 3.8 turbo shaft
    k_im = p.R_a * p.T_im / p.V_im
    dp_im = k_im * (W_c + W_egr - W_ei)
    dX_Oim = k_im / p_im * ((X_Oem - X_Oim) * W_egr + (p.X_Oc - X_Oim) * W_c)
    k_em = p.R_e * T_em / p.V_em
    dp_em = k_em * (W_eo - W_t - W_egr)
    dX_Oem = k_em / p_em * (X_Oe - X_Oem) * W_eo
    dw_t = (Pt_eta_m - P_c) / (p.J_t * w_t)

    x_egr = ops.fmin(0.9, W_egr / (W_c + W_egr))
    xdot = ops.stack([dp_im, dp_em, dX_Oim, dX_Oem, dw_t, due1, due2, duv])
    zero = 0.0 * p_im
    out = {
        "p_im": p_im, "p_em": p_em, "X_Oim": X_Oim, "X_Oem": X_Oem, "omega_t": w_t,
        "n_t": w_t * (30.0 / math.pi), "u_egr_act": ut_egr, "u_vgt_act": ut_vgt,
        "W_c": W_c, "W_egr": W_egr, "W_ei": W_ei, "W_eo": W_eo, "W_f": W_f, "W_t": W_t,
        "x_egr": x_egr, "lambda_O": lambda_O, "lambda_air": lambda_air, "M_e": M_e,
        "T_em": T_em, "T_e": T_e, "T_c": T_c, "eta_c": eta_c, "eta_tm": eta_tm, "BSR": BSR,
        "P_c": P_c, "Pt_eta_m": Pt_eta_m, "x_r": x_r, "T_1": T_1, "eta_vol": eta_vol,
        "n_e": n_e, "u_delta": u_delta, "u_egr": u_egr, "u_vgt": u_vgt, "T_im": p.T_im + zero,
        "p_im_kpa": p_im * 1e-3, "chi_egr": x_egr,
    }
    return xdot, out


def state_limits(p: EngineParams = DEFAULT_PARAMS) -> tuple[np.ndarray, np.ndarray]:
    """Integrator limits of spec section 2.1 (actuator states unbounded), as ``(lower, upper)``."""
    inf = np.inf
    lo = np.array([0.5 * p.p_amb, 0.5 * p.p_amb, 0.0, 0.0, 100.0 * math.pi / 30.0, -inf, -inf, -inf])
    hi = np.array([10.0 * p.p_amb, 20.0 * p.p_amb, 1.0, 1.0, 200000.0 * math.pi / 30.0, inf, inf, inf])
    return lo, hi


def evaluate(x, u, params: EngineParams = DEFAULT_PARAMS) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """NumPy evaluation of :func:`engine_rhs` on a point or a batch (leading axes broadcast)."""
    x = np.asarray(x, dtype=float)
    u = np.asarray(u, dtype=float)
    return engine_rhs(x, u, params, NUMPY_OPS)


# ---------------------------------------------------------------------------------------------------
# CasADi builders
# ---------------------------------------------------------------------------------------------------
def symbolic_params(params: EngineParams = DEFAULT_PARAMS, sym_type: str = "SX"):
    """Return a parameter vector symbol ``P`` and a namespace with the fields of ``params`` in terms of it.

    The structural flags are copied from ``params``.  The numeric value of ``P`` is
    ``params.vector()``.
    """
    import casadi as ca

    S = getattr(ca, sym_type)
    P = S.sym("P", parameter_vector_length())
    return P, SimpleNamespace(**unflatten([P[i] for i in range(P.shape[0])], params))


def _rhs_exprs(x, u, p):
    xdot, out = engine_rhs(x, u, p, casadi_ops())
    import casadi as ca

    y = ca.densify(ca.vertcat(*[out[n] for n in OUTPUT_NAMES]))
    return ca.densify(xdot), y


def build_rhs_function(params: EngineParams = DEFAULT_PARAMS, parametric: bool = False,
                       sym_type: str = "SX"):
    """CasADi ``Function('engine_rhs', [x, u(, P)], [xdot, y])``.

    ``y`` holds the outputs in :data:`OUTPUT_NAMES` order.  With ``parametric=True`` the parameters are a
    third input ``P`` (value ``params.vector()``) instead of numeric constants.  Use ``.jacobian()``,
    ``ca.jacobian`` on the expressions, or ``Function.factory`` for exact derivatives.
    """
    import casadi as ca

    S = getattr(ca, sym_type)
    x = S.sym("x", NX)
    u = S.sym("u", NU)
    if parametric:
        P, p = symbolic_params(params, sym_type)
        xdot, y = _rhs_exprs(x, u, p)
        return ca.Function("engine_rhs", [x, u, P], [xdot, y], ["x", "u", "P"], ["xdot", "y"])
    xdot, y = _rhs_exprs(x, u, params)
    return ca.Function("engine_rhs", [x, u], [xdot, y], ["x", "u"], ["xdot", "y"])


def rk4_expr(f, x, u, h, n_sub: int = 1, lo=None, hi=None):
    """RK4 with ``n_sub`` equal sub-steps of ``h / n_sub`` for ``xdot = f(x, u)`` (u held constant).

    ``lo``/``hi`` (optional) clip the state after every sub-step (the integrator limits).
    """
    import casadi as ca

    hs = h / n_sub
    for _ in range(n_sub):
        k1 = f(x, u)
        k2 = f(x + hs / 2 * k1, u)
        k3 = f(x + hs / 2 * k2, u)
        k4 = f(x + hs * k3, u)
        x = x + hs / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        if lo is not None:
            x = ca.fmin(ca.fmax(x, ca.DM(lo)), ca.DM(hi))
    return x


def build_rk4_function(params: EngineParams = DEFAULT_PARAMS, n_sub: int = 1, parametric: bool = False,
                       clip_states: bool = True, sym_type: str = "SX"):
    """Discrete model ``Function('engine_rk4', [x, u, h(, P)], [x_next])``.

    One call advances the state by ``h`` seconds (a symbolic input, e.g. 0.02 for the airpath MPC)
    with ``n_sub`` RK4 sub-steps and the input held constant.  The actuator commands in ``u`` are
    the delayed commands; the caller handles the transport delays.  With ``clip_states`` the
    integrator limits of spec section 2.1 are applied after every sub-step (as Simulink's limited
    integrators do).  Exact Jacobians follow from CasADi AD, e.g. ``F.jacobian()``.
    """
    import casadi as ca

    if not isinstance(n_sub, int) or n_sub < 1:
        from ..errors import ConfigurationError

        raise ConfigurationError(f"n_sub: expected a positive integer, got {n_sub!r}")
    S = getattr(ca, sym_type)
    x = S.sym("x", NX)
    u = S.sym("u", NU)
    h = S.sym("h")
    if parametric:
        P, p = symbolic_params(params, sym_type)
    else:
        P, p = None, params
    xs = S.sym("xs", NX)
    us = S.sym("us", NU)
    xd, _ = engine_rhs(xs, us, p, casadi_ops())
    f = ca.Function("f", [xs, us] + ([P] if parametric else []), [xd])
    fc = (lambda a, b: f(a, b, P)) if parametric else f
    lo, hi = state_limits(params) if clip_states else (None, None)
    if lo is not None and hi is not None:
        lo = np.where(np.isfinite(lo), lo, -1e300)
        hi = np.where(np.isfinite(hi), hi, 1e300)
    xn = rk4_expr(fc, x, u, h, n_sub, lo, hi)
    ins = [x, u, h] + ([P] if parametric else [])
    names = ["x", "u", "h"] + (["P"] if parametric else [])
    return ca.Function("engine_rk4", ins, [ca.densify(xn)], names, ["x_next"])
