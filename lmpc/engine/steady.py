r"""Steady states of the engine model (plant spec section 5.3) and DC gains (section 5.6).

A steady state for constant inputs :math:`u = [u_\delta, u_{egr}, u_{vgt}, n_e]` solves

.. math::

    f_{1..5}(z, \tilde u = u) = 0,\qquad z = [p_{im}, p_{em}, X_{Oim}, X_{Oem}, \omega_t],

with the actuator states at the (saturated) commands, :math:`\tilde u_{egr1} = \tilde u_{egr2} = u_{egr}`,
:math:`\tilde u_{vgt} = u_{vgt}`.  Method (spec 5.3): RK4 simulation at 5 ms from the package's start
(spec 2.1) until the scaled derivative is small or ``t_settle`` (30 s) has passed, then a damped
Newton polish with the exact Jacobian (CasADi AD).  A warm start (``x0``, e.g. the neighbour on a grid)
skips the simulation when Newton converges from it.  Residuals are scaled by
``S = [1e5 Pa, 1e5 Pa, 0.1, 0.1, 1e4 rad/s]`` (units of 1/s); convergence means ``max|f/S| < tol``.
The stable equilibrium reached by the simulation is returned; uniqueness is not checked.

The DC gain :math:`\mathrm d y/\mathrm d u = h_u - h_z f_z^{-1} f_u` (implicit function theorem) is
exact, computed by CasADi AD at the steady state.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..errors import ConfigurationError, SolverError
from .kernels import CHUNKS, Buffered, initial_state, kernels, saturate_inputs
from .model import (
    INPUT_NAMES,
    NU,
    NX,
    NY,
    OUTPUT_INDEX,
    OUTPUT_NAMES,
    casadi_ops,
    engine_rhs,
    symbolic_params,
)
from .params import DEFAULT_PARAMS, EngineParams

#: scale of the 5 gas/turbo states (and of their derivatives, per second)
STATE_SCALE = np.array([1e5, 1e5, 0.1, 0.1, 1e4])


@dataclass
class SteadyState:
    """A steady state of the engine model.

    Attributes
    ----------
    n_e, u_delta, u_egr, u_vgt : the (saturated) inputs [rpm, mg/cycle, %, %]
    x : (8,) state, actuator states at the commands
    outputs : dict of all outputs (:data:`lmpc.engine.model.OUTPUT_NAMES`)
    residual : max scaled residual ``max|f_i / S_i|`` [1/s]
    converged : whether ``residual < tol``
    iterations : Newton iterations; ``settle_s`` simulated settling time [s]
    """

    n_e: float
    u_delta: float
    u_egr: float
    u_vgt: float
    x: np.ndarray
    outputs: dict[str, float]
    residual: float
    converged: bool
    iterations: int = 0
    settle_s: float = 0.0
    info: dict[str, Any] = field(default_factory=dict)

    def __getitem__(self, name: str) -> float:
        return self.outputs[name]

    @property
    def u(self) -> np.ndarray:
        """Inputs in :data:`INPUT_NAMES` order."""
        return np.array([self.u_delta, self.u_egr, self.u_vgt, self.n_e])


class _Solver:
    """Buffered compiled kernels for steady-state work (one per flag set and thread)."""

    def __init__(self, params: EngineParams) -> None:
        k = kernels(params)
        self.P = params.vector()
        self.z = np.zeros(5)
        self.u = np.zeros(NU)
        self.f = np.zeros(5)
        self.J = np.zeros((5, 5))
        self.res = Buffered(k.f["ss_res"], [self.z, self.u, self.P], [self.f, self.J])
        self.x = np.zeros(NX)
        self.xdot = np.zeros(NX)
        self.y = np.zeros(NY)
        self.out = Buffered(k.f["rhs_out"], [self.x, self.u, self.P], [self.xdot, self.y])
        K = CHUNKS[0]
        self.K = K
        self.h = np.array([0.005])
        self.U = np.zeros((K, NU))
        self.X = np.zeros((K, NX))
        self.sim = Buffered(k.f[f"rk4_acc{K}"], [self.x, self.U, self.h, self.P], [self.X])

    def set_params(self, params: EngineParams) -> None:
        self.P[:] = params.vector()

    def residual(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        self.z[:] = z
        self.res.call()
        return self.f / STATE_SCALE, self.J.T  # buffer is column-major


_TLS = threading.local()


def _solver(params: EngineParams) -> _Solver:
    cache = getattr(_TLS, "cache", None)
    if cache is None:
        cache = _TLS.cache = {}
    s = cache.get(params.flags)
    if s is None:
        s = cache[params.flags] = _Solver(params)
    s.set_params(params)
    return s


def _newton(s: _Solver, z: np.ndarray, tol: float, max_iter: int) -> tuple[np.ndarray, float, int]:
    Sinv = 1.0 / STATE_SCALE
    F, J = s.residual(z)
    r = float(np.max(np.abs(F))) if np.all(np.isfinite(F)) else math.inf
    it = 0
    while it < max_iter and r >= tol:
        it += 1
        Js = (J * Sinv[:, None]) * STATE_SCALE[None, :]  # scaled Jacobian d(f/S)/d(z/S)
        try:
            dzs = np.linalg.solve(Js, -F)
        except np.linalg.LinAlgError:
            break
        if not np.all(np.isfinite(dzs)):
            break
        # limit the step to 30 % of each scaled magnitude, then backtrack
        zs = z * Sinv
        lim = np.maximum(0.3 * np.abs(zs), np.array([0.1, 0.1, 0.05, 0.05, 0.05]))
        fac = min(1.0, float(np.min(lim / np.maximum(np.abs(dzs), 1e-300))))
        alpha = fac
        best = None
        for _ in range(12):
            zn = z + alpha * dzs * STATE_SCALE
            zn[2:4] = np.clip(zn[2:4], 0.0, 1.0)
            Fn, Jn = s.residual(zn)
            rn = float(np.max(np.abs(Fn))) if np.all(np.isfinite(Fn)) else math.inf
            if rn < r or (alpha < 1e-3 and rn < 1.5 * r):
                best = (zn.copy(), Fn.copy(), Jn.copy(), rn)
                break
            alpha *= 0.5
        if best is None:
            s.residual(z)
            break
        z, F, J, r = best
    return z, r, it


def steady_state(n_e: float, u_delta: float, u_egr: float, u_vgt: float,
                 params: EngineParams | None = None, *, x0: Sequence[float] | np.ndarray | None = None,
                 t_settle: float = 30.0, tol: float = 1e-9, max_newton: int = 40,
                 raise_on_failure: bool = True) -> SteadyState:
    """Steady state for constant inputs (method of spec section 5.3, see the module doc).

    Parameters
    ----------
    n_e, u_delta, u_egr, u_vgt : inputs [rpm, mg/cycle, %, %] (saturated as in the model).
    params : EngineParams, optional
    x0 : (5,) or (8,) warm start; Newton is tried from it first, the settling simulation is the
        fallback.
    t_settle : maximal simulated settling time [s] before the Newton polish.
    tol : convergence threshold on the scaled residual [1/s].
    raise_on_failure : raise :class:`SolverError` when not converged (else return ``converged=False``).
    """
    params = params if params is not None else DEFAULT_PARAMS
    ud, ue, uv, ne = saturate_inputs(u_delta, u_egr, u_vgt, n_e)
    s = _solver(params)
    s.u[:] = (ud, ue, uv, ne)
    z = None
    it_total = 0
    settle = 0.0
    r = math.inf
    method = "newton"
    if x0 is not None:
        xw = np.asarray(x0, dtype=float)
        if xw.shape not in ((5,), (8,)) or not np.all(np.isfinite(xw)):
            raise ConfigurationError(f"x0: expected 5 or 8 finite values, got shape {xw.shape}")
        z, r, it_total = _newton(s, xw[:5].copy(), tol, max_newton)
    if r >= tol:
        method = "settle+newton"
        xs = initial_state(ud, ue, uv, ne, params)
        s.x[:] = xs
        s.U[:] = (ud, ue, uv, ne)
        n_chunks = max(1, int(math.ceil(t_settle / (s.K * s.h[0]))))
        for _ in range(n_chunks):
            s.sim.call()
            settle += s.K * s.h[0]
            s.x[:] = s.X[-1]
            if not np.all(np.isfinite(s.x)):
                break
            F, _ = s.residual(s.x[:5])
            if float(np.max(np.abs(F))) < 1e-4:
                break
        if np.all(np.isfinite(s.x)):
            z, r, it = _newton(s, s.x[:5].copy(), tol, max_newton)
            it_total += it
    converged = bool(r < tol)
    if not converged and raise_on_failure:
        raise SolverError(f"steady_state(n_e={ne}, u_delta={ud}, u_egr={ue}, u_vgt={uv}): not converged, "
                          f"scaled residual {r:.3g} >= tol {tol:.3g}")
    if z is None:
        z = np.full(5, np.nan)
    x = np.concatenate([z, [ue, ue, uv]])
    s.x[:] = x
    s.out.call()
    outputs = dict(zip(OUTPUT_NAMES, s.y.tolist()))
    return SteadyState(n_e=ne, u_delta=ud, u_egr=ue, u_vgt=uv, x=x, outputs=outputs, residual=r,
                       converged=converged, iterations=it_total, settle_s=settle,
                       info={"method": method})


def steady_states(points: Iterable[Sequence[float]], params: EngineParams | None = None, *,
                  warm_start: bool = True, **kw: Any) -> list[SteadyState]:
    """Steady states of many ``(n_e, u_delta, u_egr, u_vgt)`` points.

    With ``warm_start`` each point starts Newton from the previous solution (order the points along
    a grid for best effect); the settling simulation is the fallback.  Keywords go to
    :func:`steady_state`.
    """
    out: list[SteadyState] = []
    prev = None
    for pt in points:
        if len(pt) != 4:
            raise ConfigurationError(f"points: expected (n_e, u_delta, u_egr, u_vgt) tuples, got {pt!r}")
        n_e, u_delta, u_egr, u_vgt = pt
        ss = steady_state(n_e, u_delta, u_egr, u_vgt, params=params,
                          x0=prev.x if (warm_start and prev is not None and prev.converged) else None, **kw)
        out.append(ss)
        prev = ss
    return out


# ---------------------------------------------------------------------------------------------------
# DC gains
# ---------------------------------------------------------------------------------------------------
_DC: dict[tuple, Any] = {}


def _dc_function(params: EngineParams):
    fn = _DC.get(params.flags)
    if fn is None:
        import casadi as ca

        P, p = symbolic_params(params, "SX")
        z = ca.SX.sym("z", 5)
        u = ca.SX.sym("u", NU)
        x = ca.vertcat(z, u[1], u[1], u[2])
        xdot, out = engine_rhs(x, u, p, casadi_ops())
        f = xdot[:5]
        y = ca.vertcat(*[out[n] for n in OUTPUT_NAMES])
        fn = ca.Function("lmpc_dc", [z, u, P], [ca.jacobian(f, z), ca.jacobian(f, u),
                                                 ca.jacobian(y, z), ca.jacobian(y, u)])
        _DC[params.flags] = fn
    return fn


def dc_gain_matrix(ss: SteadyState, params: EngineParams | None = None) -> np.ndarray:
    """All DC gains ``dy/du`` at a steady state, shape ``(len(OUTPUT_NAMES), 4)``.

    Units: output unit per input unit (e.g. kg/s per % for ``W_c`` / ``u_vgt``).  Inputs on a
    saturation bound have zero gain (the model saturates them).
    """
    params = params if params is not None else DEFAULT_PARAMS
    fz, fu, hz, hu = (np.array(m) for m in _dc_function(params)(ss.x[:5], ss.u, params.vector()))
    return hu - hz @ np.linalg.solve(fz, fu)


def dc_gain(ss: SteadyState, output: str = "W_c", input: str = "u_vgt",
            params: EngineParams | None = None) -> float:
    """One DC gain ``d output / d input`` at the steady state ``ss`` (see :func:`dc_gain_matrix`)."""
    if output not in OUTPUT_INDEX:
        raise ConfigurationError(f"output: expected one of {OUTPUT_NAMES}, got {output!r}")
    if input not in INPUT_NAMES:
        raise ConfigurationError(f"input: expected one of {INPUT_NAMES}, got {input!r}")
    return float(dc_gain_matrix(ss, params)[OUTPUT_INDEX[output], INPUT_NAMES.index(input)])
