r"""Fixed-step simulation of the engine plant: RK4, transport delays, saturation.

:class:`EnginePlant` integrates :func:`lmpc.engine.model.engine_rhs` with the classical RK4 method at a
fixed step ``dt`` (5 ms default).  Commands are zero-order held over each step.  Per step ``i``
(``t_i = i dt``):

.. math::

    u^{sat}_i = \mathrm{sat}(u_i),\qquad
    \hat u_{egr,i} = u^{sat}_{egr,\,i-d_{egr}},\quad \hat u_{vgt,i} = u^{sat}_{vgt,\,i-d_{vgt}},\qquad
    x_{i+1} = \mathrm{clip}\big(\mathrm{RK4}(x_i, [u_{\delta,i}, \hat u_{egr,i}, \hat u_{vgt,i}, n_{e,i}], dt)\big)

with delay lines of ``d = round(tau / dt)`` steps (``tau_degr = 65 ms``, ``tau_dvgt = 40 ms``).  When
``dt`` does not divide a delay, the delay is rounded to the nearest whole number of steps (error at most
``dt/2``); the effective delays are :attr:`EnginePlant.delay_s`.  Without actuator dynamics there are no
delays.  The clip applies the integrator limits of spec section 2.1 after each step.

Speed: the RK4 step (one, or a chunk of steps with a per-step input array) is a CasADi function compiled
to C (gcc, cached in ``$LMPC_CACHE_DIR`` or ``~/.cache/lmpc``; CasADi's VM when there is no compiler)
and called through ``Function.buffer()`` on preallocated arrays: about 3 us per 5 ms step.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence

import numpy as np

from ..errors import ConfigurationError, DimensionError, SolverError
from ..result import SimulationResult

# the compiled kernels, the input saturation and the initial state live in lmpc.engine.kernels (the floor
# below the plant and the steady-state solver); re-exported here
from .kernels import (  # noqa: F401
    CHUNKS,
    COMPILE_ERRORS,
    Buffered,
    Kernels,
    cache_dir,
    compile_casadi,
    initial_state,
    kernels,
    saturate_inputs,
)
from .model import (
    INPUT_LIMITS,
    INPUT_NAMES,
    NU,
    NX,
    NY,
    OUTPUT_INDEX,
    OUTPUT_NAMES,
    STATE_NAMES,
    engine_rhs,
)
from .params import DEFAULT_PARAMS, EngineParams


class EnginePlant:
    r"""The Wahlstrom-Eriksson engine as a fixed-step plant (RK4 with transport delays).

    .. math::

        x_{i+1} = \mathrm{RK4}\big(x_i,\ [u_{\delta,i},\ u_{egr,i-d_{egr}},\ u_{vgt,i-d_{vgt}},\ n_{e,i}],
        \ dt\big),\qquad y_i = h(x_i, \cdot)

    Parameters
    ----------
    params : EngineParams, optional
        Model parameters and flags (default :class:`EngineParams`).
    dt : float
        Integration step [s] (default 5 ms).  Delays are rounded to whole steps (see module doc).
    codegen : bool, optional
        Compile the kernels with gcc (default: yes when a compiler exists and ``LMPC_CODEGEN != 0``).

    Examples
    --------
    >>> plant = EnginePlant()
    >>> plant.reset(u0=(110.0, 80.0, 75.0, 1500.0), steady=True)   # doctest: +SKIP
    >>> plant.step(110.0, 80.0, 65.0, 1500.0, n_steps=4)           # doctest: +SKIP
    >>> plant.outputs()["W_c"]                                     # doctest: +SKIP
    """

    def __init__(self, params: EngineParams | None = None, dt: float = 0.005,
                 codegen: bool | None = None) -> None:
        self.params = params if params is not None else DEFAULT_PARAMS
        if not isinstance(self.params, EngineParams):
            raise ConfigurationError(f"params: expected EngineParams, got {type(self.params).__name__}")
        dt = float(dt)
        if not (math.isfinite(dt) and 0.0 < dt <= 0.05):
            raise ConfigurationError(f"dt: expected a step in (0, 0.05] s, got {dt!r}")
        self.dt = dt
        p = self.params
        if p.actuator_dynamics:
            self.delay_steps = (int(round(p.tau_degr / dt)), int(round(p.tau_dvgt / dt)))
        else:
            self.delay_steps = (0, 0)
        self.delay_s = (self.delay_steps[0] * dt, self.delay_steps[1] * dt)
        self._k = kernels(p, codegen)
        self.compiled = self._k.compiled
        self._P = p.vector()
        self._x = np.zeros(NX)
        self._h = np.array([dt])
        self._u1 = np.zeros(NU)
        self._y = np.zeros(NY)
        self._xdot = np.zeros(NX)
        self._step1 = Buffered(self._k.f["rk4_1"], [self._x, self._u1, self._h, self._P], [self._x])
        self._chunks: list[tuple[int, np.ndarray, np.ndarray, Buffered]] = []
        for K in CHUNKS:
            U = np.zeros((K, NU))
            X = np.zeros((K, NX))
            self._chunks.append((K, U, X, Buffered(self._k.f[f"rk4_acc{K}"],
                                                   [self._x, U, self._h, self._P], [X])))
        self._out = Buffered(self._k.f["rhs_out"], [self._x, self._u1, self._P], [self._xdot, self._y])
        self._y_valid = False
        self.reset()

    # ------------------------------------------------------------------ state handling
    def reset(self, x0: Sequence[float] | np.ndarray | None = None, *,
              u0: Sequence[float] | None = None, steady: bool = False) -> np.ndarray:
        """Reset time to 0, the state and the delay lines.

        Parameters
        ----------
        x0 : array_like (8,), optional
            Initial state.  Default: the steady state for ``u0`` if ``steady``, otherwise the
            recommended start of spec section 2.1 (:func:`initial_state`).
        u0 : sequence of 4, optional
            Commands ``(u_delta, u_egr, u_vgt, n_e)`` assumed held for all past time: they fill the
            delay lines and are the held input until the first :meth:`step`.  Default
            ``(50, 0, 100, 1000)`` (only so that the plant is defined before the first step).
        steady : bool
            Start at the steady state of ``u0`` (:func:`lmpc.engine.steady.steady_state`).

        Returns
        -------
        numpy.ndarray
            The initial state (a copy).
        """
        if u0 is None:
            u0 = (50.0, 0.0, 100.0, 1000.0)
        if len(u0) != NU:
            raise DimensionError(f"u0: expected 4 values {INPUT_NAMES}, got {len(u0)}")
        us = saturate_inputs(*u0)
        if x0 is None:
            if steady:
                from .steady import steady_state

                x0 = steady_state(us[3], us[0], us[1], us[2], params=self.params).x
            else:
                x0 = initial_state(us[0], us[1], us[2], us[3], params=self.params)
        x0 = np.asarray(x0, dtype=float)
        if x0.shape != (NX,):
            raise DimensionError(f"x0: expected shape (8,) {STATE_NAMES}, got {x0.shape}")
        if not np.all(np.isfinite(x0)):
            raise ConfigurationError(f"x0: expected finite values, got {x0.tolist()}")
        self._x[:] = x0
        d_egr, d_vgt = self.delay_steps
        self._line_egr = [us[1]] * d_egr
        self._line_vgt = [us[2]] * d_vgt
        self._pos_egr = 0
        self._pos_vgt = 0
        self._last_cmd = us
        self._u1[:] = (us[0], us[1], us[2], us[3])
        self.n_steps_done = 0
        self._y_valid = False
        return self._x.copy()

    @property
    def t(self) -> float:
        """Simulated time [s] since the last reset."""
        return self.n_steps_done * self.dt

    @property
    def x(self) -> np.ndarray:
        """Current state (a copy), :data:`STATE_NAMES` order."""
        return self._x.copy()

    # ------------------------------------------------------------------ stepping
    def _delayed(self, u_egr: float, u_vgt: float) -> tuple[float, float]:
        if self._line_egr:
            i = self._pos_egr
            de = self._line_egr[i]
            self._line_egr[i] = u_egr
            self._pos_egr = i + 1 if i + 1 < len(self._line_egr) else 0
        else:
            de = u_egr
        if self._line_vgt:
            i = self._pos_vgt
            dv = self._line_vgt[i]
            self._line_vgt[i] = u_vgt
            self._pos_vgt = i + 1 if i + 1 < len(self._line_vgt) else 0
        else:
            dv = u_vgt
        return de, dv

    def step(self, u_delta: float, u_egr: float, u_vgt: float, n_e: float, n_steps: int = 1) -> np.ndarray:
        """Advance ``n_steps`` steps of ``dt`` with the commands held (zero-order hold).

        Commands are saturated (spec section 3.1) and pass the EGR/VGT delay lines.  Non-finite
        commands raise :class:`ConfigurationError`; a non-finite state raises :class:`SolverError`
        (the plant is left at its previous state).

        Returns
        -------
        numpy.ndarray
            The new state (the plant's own buffer; copy it to keep it).
        """
        ud, ue, uv, ne = saturate_inputs(u_delta, u_egr, u_vgt, n_e)
        n_steps = int(n_steps)
        if n_steps < 1:
            raise ConfigurationError(f"n_steps: expected >= 1, got {n_steps}")
        x_prev = self._x.copy()
        remaining = n_steps
        for K, U, X, fn in self._chunks:
            while remaining >= K:
                for j in range(K):
                    de, dv = self._delayed(ue, uv)
                    row = U[j]
                    row[0] = ud
                    row[1] = de
                    row[2] = dv
                    row[3] = ne
                fn.call()
                self._x[:] = X[K - 1]
                remaining -= K
        u1 = self._u1
        while remaining > 0:
            de, dv = self._delayed(ue, uv)
            u1[0] = ud
            u1[1] = de
            u1[2] = dv
            u1[3] = ne
            self._step1.call()
            remaining -= 1
        self._last_cmd = (ud, ue, uv, ne)
        self.n_steps_done += n_steps
        self._y_valid = False
        if not (math.isfinite(self._x[0]) and np.all(np.isfinite(self._x))):
            bad = self._x.copy()
            self._x[:] = x_prev
            raise SolverError(f"plant state became non-finite at t = {self.t:.4f} s: {bad.tolist()} "
                              f"(commands {self._last_cmd}); the state was restored")
        return self._x

    def step_sequence(self, commands: np.ndarray) -> np.ndarray:
        """Advance one step per row of ``commands`` (shape ``(k, 4)``, :data:`INPUT_NAMES` order).

        Returns the states after each step, shape ``(k, 8)``.
        """
        commands = np.asarray(commands, dtype=float)
        if commands.ndim != 2 or commands.shape[1] != NU:
            raise DimensionError(f"commands: expected shape (k, 4) {INPUT_NAMES}, got {commands.shape}")
        out = np.empty((commands.shape[0], NX))
        for i, c in enumerate(commands):
            out[i] = self.step(c[0], c[1], c[2], c[3])
        return out

    # ------------------------------------------------------------------ outputs
    def _eval_outputs(self) -> None:
        if not self._y_valid:
            ud, ue, uv, ne = self._last_cmd
            u1 = self._u1
            u1[0] = ud
            u1[3] = ne
            # delayed commands that act now = the oldest entries of the delay lines
            u1[1] = self._line_egr[self._pos_egr] if self._line_egr else ue
            u1[2] = self._line_vgt[self._pos_vgt] if self._line_vgt else uv
            self._out.call()
            self._y_valid = True

    def output(self, name: str) -> float:
        """One output (see :data:`lmpc.engine.model.OUTPUT_NAMES`) at the current time."""
        idx = OUTPUT_INDEX.get(name)
        if idx is None:
            raise ConfigurationError(f"output name: expected one of {OUTPUT_NAMES}, got {name!r}")
        self._eval_outputs()
        return float(self._y[idx])

    def output_vector(self) -> np.ndarray:
        """All outputs at the current time as a vector in :data:`OUTPUT_NAMES` order (a copy)."""
        self._eval_outputs()
        return self._y.copy()

    def outputs(self) -> dict[str, float]:
        """All outputs at the current time (state ``x(t)`` and the inputs acting at ``t``).

        ``u_egr``/``u_vgt`` are the saturated commands last given to :meth:`step` and
        ``u_egr_delayed``/``u_vgt_delayed`` the delayed commands that reach the actuators now.
        """
        self._eval_outputs()
        out = dict(zip(OUTPUT_NAMES, self._y.tolist()))
        out["u_egr_delayed"] = out["u_egr"]
        out["u_vgt_delayed"] = out["u_vgt"]
        out["u_egr"] = self._last_cmd[1]
        out["u_vgt"] = self._last_cmd[2]
        out["t"] = self.t
        return out

    def derivative(self) -> np.ndarray:
        """``dx/dt`` at the current state and acting inputs (a copy)."""
        self._eval_outputs()
        return self._xdot.copy()


# ===================================================================================================
# simulate
# ===================================================================================================
def batch_outputs(x: np.ndarray, u: np.ndarray, params: EngineParams = DEFAULT_PARAMS) -> dict[str, np.ndarray]:
    """Return outputs of many points at once with the vectorised NumPy model (``x`` (N,8), ``u`` (N,4))."""
    _, out = engine_rhs(np.asarray(x, float), np.asarray(u, float), params)
    n = np.asarray(x).shape[0]
    return {k: np.broadcast_to(np.asarray(v, dtype=float), (n,)).copy() for k, v in out.items()}


def _zoh_commands(t: np.ndarray, values, n: int, dt: float) -> np.ndarray:
    """Commands at plant steps 0..n-1 from ZOH samples ``values`` at times ``t``."""
    tp = np.arange(n) * dt + t[0]
    idx = np.searchsorted(t, tp + 1e-9 * dt, side="right") - 1
    idx = np.clip(idx, 0, len(t) - 1)
    return np.asarray(values, dtype=float)[idx]


def simulate(t: Sequence[float] | np.ndarray, u_delta, u_egr, u_vgt, n_e, *,
             params: EngineParams | None = None, dt: float = 0.005, x0: np.ndarray | None = None,
             steady_start: bool = True, every: int = 1, codegen: bool | None = None) -> SimulationResult:
    """Simulate the plant from ``t[0]`` to ``t[-1]`` with zero-order-held commands.

    Parameters
    ----------
    t : (M,) increasing times [s] of the command samples; command ``i`` acts on ``[t_i, t_{i+1})``.
    u_delta, u_egr, u_vgt, n_e : scalars or (M,) arrays of commands (units of :data:`INPUT_NAMES`).
    params, dt : model parameters and RK4 step.
    x0 : initial state; default: the steady state of the first commands (``steady_start``) or the
        recommended start of spec section 2.1.
    every : keep every ``every``-th plant step in the result.

    Returns
    -------
    SimulationResult
        At the plant times ``t[0] + k dt`` (k = 0, every, 2 every, ...): ``signals`` = the outputs
        (:data:`OUTPUT_NAMES` plus ``u_egr_delayed``/``u_vgt_delayed``; ``u_egr``/``u_vgt`` are the saturated
        commands before the delays), ``x`` (n, 8) the states (:data:`STATE_NAMES`), ``u`` (n, 4) the commands
        applied from each time on (saturated, before the delays; :data:`INPUT_NAMES`), ``config`` the
        integrator, step, delays and wall time.
    """
    t = np.asarray(t, dtype=float)
    if t.ndim != 1 or t.size < 2 or not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0):
        raise ConfigurationError("t: expected a finite, strictly increasing 1-D time grid with >= 2 samples")
    M = t.size
    cols = []
    for name, v in zip(INPUT_NAMES, (u_delta, u_egr, u_vgt, n_e)):
        a = np.broadcast_to(np.asarray(v, dtype=float), (M,)) if np.ndim(v) == 0 else np.asarray(v, float)
        if a.shape != (M,):
            raise DimensionError(f"{name}: expected a scalar or shape ({M},), got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ConfigurationError(f"{name}: expected finite values (row {int(np.argmin(np.isfinite(a)))} is not)")
        cols.append(a)
    plant = EnginePlant(params, dt=dt, codegen=codegen)
    n = int(math.floor((t[-1] - t[0]) / dt + 1e-9))
    cmds = np.stack([_zoh_commands(t, c, n, dt) for c in cols], axis=1) if n > 0 else np.zeros((0, 4))
    u_first = tuple(c[0] for c in cols)
    plant.reset(x0, u0=u_first, steady=steady_start and x0 is None)
    t0w = time.perf_counter()
    X = np.empty((n + 1, NX))
    X[0] = plant.x
    for i in range(n):
        X[i + 1] = plant.step(*cmds[i])
    wall = time.perf_counter() - t0w
    # inputs acting at each sample: saturated commands, delayed for the actuators
    sat = np.column_stack([np.clip(cmds[:, j], *INPUT_LIMITS[j]) for j in range(NU)]) if n else cmds
    sat_full = np.vstack([sat, sat[-1:]]) if n else np.array([saturate_inputs(*u_first)])
    acting = sat_full.copy()
    u0s = saturate_inputs(*u_first)
    for j, d in ((1, plant.delay_steps[0]), (2, plant.delay_steps[1])):
        if d > 0:
            acting[:, j] = np.concatenate([np.full(d, u0s[j]), sat_full[:-d, j]])[: n + 1] \
                if n + 1 > d else np.full(n + 1, u0s[j])
    keep = slice(None, None, max(1, int(every)))
    y = batch_outputs(X[keep], acting[keep], plant.params)
    y["u_egr_delayed"], y["u_vgt_delayed"] = y["u_egr"], y["u_vgt"]
    y["u_egr"], y["u_vgt"] = sat_full[keep, 1].copy(), sat_full[keep, 2].copy()
    tt = t[0] + np.arange(n + 1)[keep] * dt
    return SimulationResult(t=tt, signals=y, x=X[keep], u=sat_full[keep], config={
        "integrator": "rk4", "dt_s": dt, "delay_s": plant.delay_s, "wall_s": wall,
        "compiled": plant.compiled, "state_names": list(STATE_NAMES), "input_names": list(INPUT_NAMES)})

