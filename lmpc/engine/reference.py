r"""Stiff variable-step reference simulation (scipy ``solve_ivp``) of the same NumPy model.

Commands are zero-order held samples ``u(t_i)`` on ``[t_i, t_{i+1})``; the actuator commands reach the
actuators after the exact transport delays ``tau_degr`` and ``tau_dvgt`` (no rounding to a step):

.. math::

    \dot x = f\big(x,\ [u_\delta(t),\ u_{egr}(t-\tau_{degr}),\ u_{vgt}(t-\tau_{dvgt}),\ n_e(t)]\big).

Integration restarts at every discontinuity of the delayed inputs (command changes and their delayed
copies), so the stiff solver never steps across a jump.  Before ``t_0`` the first commands are assumed
held.  Used for validation of the RK4 plant; slow (pure NumPy right-hand side).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ..errors import ConfigurationError, DimensionError
from ..result import SimulationResult
from .model import INPUT_LIMITS, INPUT_NAMES, NUMPY_OPS, NX, STATE_NAMES, engine_rhs
from .params import DEFAULT_PARAMS, EngineParams
from .plant import batch_outputs, initial_state


def simulate_reference(t: Sequence[float] | np.ndarray, u_delta, u_egr, u_vgt, n_e, *,
                       params: EngineParams | None = None, x0: np.ndarray | None = None,
                       steady_start: bool = True, t_out: np.ndarray | None = None,
                       method: str = "LSODA", rtol: float = 1e-8, atol: Sequence[float] | np.ndarray | None = None,
                       max_step: float = 0.005) -> SimulationResult:
    """Simulate with ``scipy.integrate.solve_ivp`` (LSODA by default, or BDF/Radau).

    Parameters are as for :func:`lmpc.engine.plant.simulate`; ``t_out`` are the output times
    (default: ``t``).  ``atol`` defaults to ``1e-8 * [1e5, 1e5, 0.1, 0.1, 1e4, 100, 100, 100]``.
    """
    from scipy.integrate import solve_ivp

    params = params if params is not None else DEFAULT_PARAMS
    t = np.asarray(t, dtype=float)
    if t.ndim != 1 or t.size < 2 or np.any(np.diff(t) <= 0):
        raise ConfigurationError("t: expected a strictly increasing 1-D time grid with >= 2 samples")
    M = t.size
    cols = []
    for name, v, (lo, hi) in zip(INPUT_NAMES, (u_delta, u_egr, u_vgt, n_e), INPUT_LIMITS):
        a = np.broadcast_to(np.asarray(v, float), (M,)).copy() if np.ndim(v) == 0 else np.asarray(v, float)
        if a.shape != (M,):
            raise DimensionError(f"{name}: expected a scalar or shape ({M},), got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ConfigurationError(f"{name}: expected finite values")
        cols.append(np.clip(a, lo, hi))
    U = np.stack(cols, axis=1)
    delays = np.array([0.0, params.tau_degr, params.tau_dvgt, 0.0]) if params.actuator_dynamics \
        else np.zeros(4)

    def u_at(tt: float) -> np.ndarray:
        out = np.empty(4)
        for j in range(4):
            i = int(np.searchsorted(t, tt - delays[j] + 1e-12, side="right")) - 1
            out[j] = U[max(i, 0), j]
        return out

    if x0 is None:
        if steady_start:
            from .steady import steady_state

            x0 = steady_state(U[0, 3], U[0, 0], U[0, 1], U[0, 2], params=params).x
        else:
            x0 = initial_state(U[0, 0], U[0, 1], U[0, 2], U[0, 3], params=params)
    x0 = np.asarray(x0, float)
    if x0.shape != (NX,):
        raise DimensionError(f"x0: expected shape (8,), got {x0.shape}")
    t_out = t.copy() if t_out is None else np.asarray(t_out, float)
    if atol is None:
        atol = 1e-8 * np.array([1e5, 1e5, 0.1, 0.1, 1e4, 100.0, 100.0, 100.0])
    # breakpoints: command changes and their delayed copies inside (t0, tf)
    change = np.nonzero(np.any(np.diff(U, axis=0) != 0, axis=1))[0] + 1
    bps = {t[0], t[-1]}
    for i in change:
        for d in set(delays.tolist()):
            tb = t[i] + d
            if t[0] < tb < t[-1]:
                bps.add(float(tb))
    bp = np.array(sorted(bps))
    xs = np.empty((t_out.size, NX))
    x = x0.copy()
    nfev = 0
    for a, b in zip(bp[:-1], bp[1:]):
        u_seg = u_at(0.5 * (a + b))
        fun = lambda _t, xx, _u=u_seg: engine_rhs(xx, _u, params, NUMPY_OPS)[0]  # noqa: E731
        mask = (t_out >= a) & ((t_out < b) | ((b == bp[-1]) & (t_out <= b)))
        sol = solve_ivp(fun, (a, b), x, method=method, rtol=rtol, atol=atol, max_step=max_step,
                        t_eval=t_out[mask] if mask.any() else None)
        if not sol.success:
            from ..errors import SolverError

            raise SolverError(f"solve_ivp({method}) failed on [{a}, {b}]: {sol.message}")
        nfev += sol.nfev
        if mask.any():
            xs[mask] = sol.y.T
        x = sol.y[:, -1] if not mask.any() or sol.t[-1] == b else \
            solve_ivp(fun, (sol.t[-1], b), sol.y[:, -1], method=method, rtol=rtol, atol=atol,
                      max_step=max_step).y[:, -1]
    acting = np.array([u_at(tt) for tt in t_out])
    y = batch_outputs(xs, acting, params)
    return SimulationResult(t=t_out, signals=y, x=xs, u=acting, config={
        "integrator": f"solve_ivp:{method}", "rtol": rtol, "max_step_s": max_step, "nfev": nfev,
        "state_names": list(STATE_NAMES), "input_names": list(INPUT_NAMES)})
