r"""One linearized MPC for any :class:`~lmpc.ocp.OCP`: :class:`LinearizedMPC`, and the shared controller core.

Every sample ``k`` the controller

1. reads the measurement :math:`\hat x_k` (and the measured disturbance), the references (the values of the
   OCP's :class:`~lmpc.ocp.Param` objects) and the last applied input :math:`u_{k-1}`;
2. builds the **expansion trajectory**: the previous plan shifted by one step with its first state replaced
   by the measurement (:func:`lmpc.linearize.shift`), or, without a plan, :math:`u_{k-1}` held (clipped to
   the input bounds) and rolled out through the model;
3. **linearizes** the model along it (:func:`lmpc.linearize.linearize`; the variant decides where);
4. writes the QP **in place** (:class:`~lmpc.qp.transcription.SparseTranscription` with its fixed pattern,
   or the dense :class:`~lmpc.qp.condensed.CondensedTranscription`), hands the new values to the backend
   (``setup`` once, ``update`` afterwards; the backend warm-starts from its previous solution);
5. solves, reads the solution back as trajectories and applies the first move.

Variants
--------
``lti``
    the model linearized once per step at :math:`(\hat x_k, u_{k-1}, d_k)`, the same :math:`(A, B, E)` on
    every stage; one QP.
``rti`` (default)
    real-time iteration: linearized along the shifted plan; one QP per step.
``sqp``
    QPs iterated from the shifted plan; each QP step is accepted with a backtracking line search on the
    exact nonlinear cost of the rolled-out input sequence (:meth:`lmpc.ocp.OCP.evaluate` of the rollout,
    dynamics satisfied, minimal slacks) and the iteration stops when the step is below ``sqp_tol``
    (normalised by the input nominal values) or after ``sqp_max_iter`` QPs.  Each QP is warm-started from
    the current iterate.

**Time grid.**  An OCP with ``stage_steps`` (move blocking / a non-uniform grid, :class:`~lmpc.ocp.OCP`)
is linearized stage by stage (the step Jacobians chained), its plan shifted with
:func:`lmpc.linearize.shift_grid` and rolled out with each stage's input held over its model steps.

**Frozen-Jacobian updates.**  With ``jacobian_every=n > 1`` the Jacobians :math:`A, B, E, C` are recomputed
only every ``n`` steps; in between only the values :math:`F_k = f(\bar x_k, \bar u_k, d_k)` and the outputs
are evaluated along the new expansion trajectory and the transcription is told ``same_jacobians=True``: it
rewrites only ``q``, ``l``, ``u`` and leaves ``P`` and ``A`` bit-identical, so a backend like OSQP keeps its
KKT factorization.

**Failures are data.**  A non-optimal status (``inaccurate`` is accepted unless ``accept_inaccurate=False``),
a non-finite solution, a non-finite measurement or an exception a solver may raise (the rule of
:func:`lmpc.errors.is_solver_failure`) is recorded in the :class:`~lmpc.status.ControlStep` and the declared
fallback applies (``shift``: the next move of the last good plan; ``hold``: the last input; ``raise``:
:class:`~lmpc.errors.SolverError`).  Configuration and shape errors (bad references, infeasible bounds) and
programming errors propagate.  The applied input is always finite and inside the input bounds.

**Recovery from a failure streak.**  After ``restart_after`` consecutive steps whose solve failed with status
``numerical_error`` or ``infeasible`` (default 5; an iteration or time limit neither counts nor ends the
streak; forced failures and non-finite measurements do not count: they leave the solver's memory
untouched) the controller cold-starts: it forgets the plan (the next expansion is the cold start, ``cold_start``), the
Jacobians and, in :class:`LinearizedMPC`, the backend's workspace (a new ``setup`` at the next QP: a fresh
factorization, ADMM step size and iterate).  It does so again after every further ``restart_after`` failures;
each restart is counted in :attr:`RecedingHorizon.restarts` and marked ``info["restart"]`` on its step.
``restart_after=None`` never restarts.  A run without such a streak is unchanged bit for bit.

Measurements and references
---------------------------
``measurement`` is the state vector ``(nx,)`` or a mapping with ``"x"`` (the state) and, for a model with
disturbances, ``"d"`` (the current disturbance, held over the horizon unless the references preview it).
``references`` maps every :class:`~lmpc.ocp.Param` name of the OCP to its value and may hold ``"d"``, a
disturbance preview ``(N, nd)``.  The reserved runtime values ``x0``, ``u_prev``, ``x_prev``, ``d_prev``
are kept by the controller.
"""

from __future__ import annotations

import copy
import dataclasses
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .errors import ConfigurationError, DimensionError, SolverError, is_solver_failure
from .linearize import LTVTrajectory, affine_term, grid_key, linearize, shift_grid
from .models import BufferedFunction
from .ocp import OCP, OCPSolution, Param, resolve_value
from .status import ControlStep, SolveStatus, check_fallback

__all__ = ["LinearizedMPC", "ClosedLoop", "simulate", "VARIANTS", "TRANSCRIPTIONS"]

VARIANTS = ("lti", "rti", "sqp")
TRANSCRIPTIONS = ("sparse", "condensed")
COLD_STARTS = ("rollout", "hold")
_FORMS = ("positional", "velocity")
_RESERVED_REFS = ("x0", "u_prev", "x_prev", "d_prev")
_USABLE = (SolveStatus.OPTIMAL, SolveStatus.INACCURATE)
#: the failed statuses a cold restart answers (poisoned data or workspace); an iteration or time limit
#: (a hard QP, the anytime fallback under a budget) neither counts nor ends a streak
_RESTART_ON = (SolveStatus.NUMERICAL_ERROR, SolveStatus.INFEASIBLE)


def _finite(a: np.ndarray) -> bool:
    """Return whether every entry of a float array is finite (a finite sum proves it, ~1 us; else element-wise)."""
    t = float(np.add.reduce(a, axis=None))
    return (t - t == 0.0) or bool(np.isfinite(a).all())


def _with_form(ocp: OCP, form: str | None) -> OCP:
    """``ocp`` itself, or a shallow copy with another dynamics form (terms and bounds shared)."""
    if form is None or form == ocp.form:
        return ocp
    if form not in _FORMS:
        raise ConfigurationError(f"form must be one of {_FORMS} or None, got {form!r}")
    if form == "velocity" and not bool(getattr(ocp, "uniform", True)):
        raise ConfigurationError("form='velocity' needs stages of one model step; this OCP has stage_steps "
                                 f"{list(ocp.stage_steps)} (use the positional form)")
    other = copy.copy(ocp)
    other.form = form
    return other


class RecedingHorizon:
    """The controller core shared by :class:`LinearizedMPC` and :class:`lmpc.nmpc.NMPC`.

    Measurement and reference handling, the plan, the expansion trajectory, the fallback and the
    :class:`ControlStep`.

    Subclasses implement ``_solve(params, timings) -> (status, iterations, X, U, solution, info)``: one solve
    for the runtime parameters of this step, adding seconds to ``timings`` per phase.
    """

    ocp: OCP
    fallback: str
    accept_inaccurate: bool = True
    label: str = "mpc"
    _certified: Any = None      # the input plan of the last solve that is known finite (a checked QP primal)
    cold_start: str = "rollout"
    restart_after: int | None = None    # cold-start after this many consecutive failed solves (None: never)

    def _init_core(self, fallback: str) -> None:
        self.fallback = check_fallback(fallback)
        if self.cold_start not in COLD_STARTS:
            raise ConfigurationError(f"cold_start must be one of {COLD_STARTS}, got {self.cold_start!r}")
        ra = self.restart_after
        if ra is not None and (isinstance(ra, bool) or not isinstance(ra, (int, np.integer)) or ra < 1):
            raise ConfigurationError(f"restart_after must be an integer >= 1 or None, got {ra!r}")
        self.restart_after = None if ra is None else int(ra)
        self.restarts = 0
        self._fail_next = 0
        self._last_params: dict[str, Any] | None = None
        self._zeros_d = np.zeros((self.ocp.N, self.ocp.nd))
        self._uniform = bool(getattr(self.ocp, "uniform", True))     # the OCP is fixed for the controller
        self._grid = () if self._uniform else grid_key(self.ocp.stage_steps)     # (for shift_grid's cache)
        self.reset()

    # ------------------------------------------------------------------ state
    def reset(self, x0: Any = None, u_prev: Any = None) -> None:
        """Forget the plan.

        ``u_prev`` is the input applied before the first step (default: the first step needs it only when the
        OCP does, then it raises), ``x0`` the previous state of the velocity form.
        """
        ocp = self.ocp
        self._plan_X: np.ndarray | None = None
        self._plan_U: np.ndarray | None = None
        self._plan_age = 0
        self._solution: OCPSolution | None = None
        self._u_prev = None if u_prev is None else _vector(u_prev, ocp.nu, "u_prev")
        self._x_prev = None if x0 is None else _vector(x0, ocp.nx, "x0")
        self._d_prev: np.ndarray | None = None
        self._failed_solves = 0
        self.k = 0

    def force_failure(self, n: int = 1) -> None:
        """Make the next ``n`` steps report a numerical error without solving (tests of the fallback)."""
        self._fail_next = int(n)

    def set_applied_input(self, u: Any) -> None:
        """Record that ``u`` (not the move :meth:`step` returned) reached the plant.

        The next step takes it as :math:`u_{k-1}` (the rate penalty and rate bounds, the velocity-form bias,
        the ``hold`` fallback).  For a caller that changes the move after the controller, e.g. a projection
        onto a reachable set or an actuator saturation.  ``u`` must be finite, shape ``(nu,)``.
        """
        self._u_prev = _vector(u, self.ocp.nu, "u")

    @property
    def last_params(self) -> dict[str, Any] | None:
        """The OCP parameter values of the last step (references, ``x0``, ``u_prev``, ``d``...); ``None`` before it."""
        return self._last_params

    @property
    def plan_age(self) -> int:
        """Steps the applied input has moved along :attr:`plan` since it was solved.

        0: solved at the last step; ``n`` after ``n`` ``shift`` fallbacks.
        """
        return self._plan_age

    def resync(self, *, plan: Any = None, u_prev: Any = None, x_prev: Any = None, d_prev: Any = None) -> None:
        """Overwrite the controller's memory without a :meth:`reset` (an outer layer re-synchronising it).

        ``plan`` = ``(X (N+1, nx), U (N, nu))`` becomes the plan the next step's expansion trajectory is
        shifted from (age 0); ``u_prev``, ``x_prev``, ``d_prev`` replace the remembered previous input, state
        (velocity form) and disturbance.  Values left ``None`` are kept.  The next step recomputes the
        Jacobians (:class:`LinearizedMPC`) or starts the NLP from the plan (:class:`~lmpc.nmpc.NMPC`).
        """
        ocp = self.ocp
        if plan is not None:
            X, U = (np.array(a, dtype=float) for a in plan)
            if X.shape != (ocp.N + 1, ocp.nx) or U.shape != (ocp.N, ocp.nu):
                raise DimensionError(f"plan must be (X ({ocp.N + 1}, {ocp.nx}), U ({ocp.N}, {ocp.nu})), got "
                                     f"({X.shape}, {U.shape})")
            self._plan_X, self._plan_U, self._plan_age = X, U, 0
        if u_prev is not None:
            self._u_prev = _vector(u_prev, ocp.nu, "u_prev")
        if x_prev is not None:
            self._x_prev = _vector(x_prev, ocp.nx, "x_prev")
        if d_prev is not None:
            self._d_prev = _vector(d_prev, ocp.nd, "d_prev")
        self._restart_solver()

    def _restart_solver(self) -> None:
        """Forget what the solver carries from step to step (subclasses: Jacobians, NLP warm start)."""

    @property
    def failed_solves(self) -> int:
        """Failed solves (numerical error, infeasible) since the last usable solve or restart (module docstring)."""
        return self._failed_solves

    def _cold_restart(self) -> None:
        """Recover from a failure streak: forget the plan, the Jacobians (or NLP warm start) and the workspace."""
        self._plan_X = self._plan_U = None
        self._plan_age = 0
        self._restart_solver()
        self._discard_workspace()
        self._failed_solves = 0
        self.restarts += 1

    def _discard_workspace(self) -> None:
        """Make the next solve build a new solver workspace (subclasses with a persistent one)."""

    @property
    def plan(self) -> dict[str, np.ndarray] | None:
        """The last usable plan ``{"x": (N+1, nx), "u": (N, nu)}`` (``None`` before the first good solve)."""
        if self._plan_U is None or self._plan_X is None:
            return None
        return {"x": self._plan_X, "u": self._plan_U}

    @property
    def solution(self) -> OCPSolution | None:
        """The :class:`~lmpc.ocp.OCPSolution` of the last usable solve (slacks, epigraph, objective)."""
        return self._solution

    # ------------------------------------------------------------------ inputs
    def _measure(self, measurement: Any) -> tuple[np.ndarray, np.ndarray | None]:
        nx, nd = self.ocp.nx, self.ocp.nd
        if type(measurement) is np.ndarray and measurement.shape == (nx,) and measurement.dtype == float:
            return measurement, None                      # the hot path: the state vector itself
        d = None
        if isinstance(measurement, Mapping):
            if "x" not in measurement:
                raise ConfigurationError(f"measurement must hold 'x' (the state, shape ({nx},)); got keys "
                                         f"{sorted(measurement)}")
            x = measurement["x"]
            if nd and "d" in measurement:
                d = np.asarray(measurement["d"], dtype=float).reshape(-1)
                if d.shape != (nd,):
                    raise DimensionError(f"measurement['d'] must have shape ({nd},), got {np.shape(measurement['d'])}")
        else:
            x = measurement
        x = np.asarray(x, dtype=float).reshape(-1)
        if x.shape != (nx,):
            raise DimensionError(f"the measured state must have shape ({nx},), got {x.shape}")
        return x, d

    def _params(self, x0: np.ndarray, d_meas: np.ndarray | None, refs: Mapping[str, Any]) -> dict[str, Any]:
        ocp = self.ocp
        if not refs.keys().isdisjoint(_RESERVED_REFS):
            bad = [k for k in _RESERVED_REFS if k in refs]
            raise ConfigurationError(f"references must not hold the reserved runtime values {bad}: the "
                                     "controller keeps x0, u_prev, x_prev and d_prev itself")
        names = getattr(self, "_param_names", None)
        if names is None:
            names = self._param_names = frozenset(ocp.parameter_names)
        missing = sorted(names - set(refs)) if not names <= refs.keys() else ()
        if missing:
            raise ConfigurationError(f"references miss the OCP parameter(s) {missing} "
                                     f"(needed: {sorted(names)})")
        params = dict(refs)
        params["x0"] = x0
        if ocp.nd:
            if "d" in refs:
                D = refs["d"]
                if not (isinstance(D, np.ndarray) and D.shape == self._zeros_d.shape and D.dtype == float):
                    D = ocp.runtime({"x0": x0, "u_prev": np.zeros(ocp.nu), "x_prev": x0, "d": D})["D"]
                if d_meas is not None:
                    D = np.array(D)
                    D[0] = d_meas
                elif D.flags.c_contiguous:        # a float (N, nd) preview as it is (the EMPC's hot path)
                    params["d"] = D
                    D = None
            elif d_meas is not None:
                D = np.broadcast_to(d_meas, (ocp.N, ocp.nd))
            else:
                raise ConfigurationError(f"the model has {ocp.nd} disturbance(s): pass measurement "
                                         "{'x': ..., 'd': ...} or references['d'] (a preview)")
            if D is not None:
                params["d"] = np.ascontiguousarray(D, dtype=float)
        else:
            params["d"] = self._zeros_d
        if self._u_prev is None:
            if ocp.needs_u_prev:
                raise ConfigurationError(f"{self.label}: the OCP needs the previous input (rate penalty, rate "
                                         "bounds or velocity form); call reset(x0, u_prev) first")
            lo, hi = self._input_bounds(params)
            self._u_prev = np.clip(np.zeros(ocp.nu), lo[0], hi[0])
        params["u_prev"] = self._u_prev
        if ocp.form == "velocity":
            params["x_prev"] = x0 if self._x_prev is None else self._x_prev
            params["d_prev"] = params["d"][0] if self._d_prev is None else self._d_prev
        return params

    def _input_bounds(self, params: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray]:
        """Return the input bounds ``(N, nu)`` of this step (resolved once per ``params``: constants once per run)."""
        cached = getattr(self, "_bounds_cache", None)
        if cached is not None and cached[0] is params:
            return cached[1]
        ocp = self.ocp
        const = getattr(self, "_const_bounds", None)
        if const is not None:
            out = const
        else:
            out = (self._bound(ocp.input_lower, params, "input lower bound"),
                   self._bound(ocp.input_upper, params, "input upper bound"))
            if not (isinstance(ocp.input_lower, Param) or isinstance(ocp.input_upper, Param)):
                self._const_bounds = out
        self._bounds_cache = (params, out)
        return out

    def _bound(self, spec: Any, params: Mapping[str, Any], what: str) -> np.ndarray:
        """Return one input bound as ``(N, nu)``.

        A Param given as an ``(N, nu)`` array is taken as it is (the hot path), anything else goes through :func:`lmpc.ocp.resolve_value` (shape checks, broadcasting).
        """
        ocp, N = self.ocp, self.ocp.N
        if isinstance(spec, Param) and spec.name in params:
            a = params[spec.name]
            if isinstance(a, np.ndarray) and a.dtype == float:
                if a.shape == (ocp.nu,) and not np.isnan(a).any():        # held over the horizon
                    a = np.broadcast_to(a, (N, ocp.nu))
                if a.shape == (N, ocp.nu):
                    return a if spec.scale == 1.0 else a * spec.scale
        return resolve_value(spec, ocp.nu, N, params, what)[:N]

    def rollout(self, U: np.ndarray, params: Mapping[str, Any]) -> np.ndarray:
        r"""Return the states ``(N+1, nx)`` of the nonlinear model under ``U`` from ``params["x0"]``.

        Velocity form: with the bias :math:`\hat x_0 - f(x_{-1}, u_{-1}, d_{-1})`.
        """
        ocp, N = self.ocp, self.ocp.N
        model, D = ocp.model, params["d"]
        bias = 0.0
        if ocp.form == "velocity":
            dp = params["d_prev"] if ocp.nd else None
            bias = params["x0"] - model.step(params["x_prev"], params["u_prev"], dp)
        m = None if self._uniform else ocp.stage_steps
        X = np.empty((N + 1, ocp.nx))
        X[0] = params["x0"]
        for k in range(N):
            x = X[k]
            for _ in range(1 if m is None else int(m[k])):     # a stage of m_k model steps, input held
                x = model.step(x, U[k], D[k] if ocp.nd else None)
            X[k + 1] = x + bias
        return X

    def _expansion(self, params: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = self._input_bounds(params)
        PX, PU = self._plan_X, self._plan_U                 # set together (None before the first good solve)
        if PU is None or PX is None:
            U = np.clip(np.broadcast_to(params["u_prev"], (self.ocp.N, self.ocp.nu)), lo, hi)
            if self.cold_start == "hold":
                return np.broadcast_to(params["x0"], (self.ocp.N + 1, self.ocp.nx)).copy(), U
            return self.rollout(U, params), U
        s = self._plan_age + 1   # shifted by one step, or by age + 1 after fallbacks (an older plan)
        if self._uniform:        # lmpc.linearize.shift (last stage repeated) as two takes
            ix, iu = self._shift_index(s)
            X = PX.take(ix, axis=0)
            X[0] = params["x0"]
            U = PU.take(iu, axis=0)
        else:
            X, U = shift_grid(PX, PU, self._grid, params["x0"], steps=s)
        np.minimum(np.maximum(U, lo, out=U), hi, out=U)      # np.clip, without its Python-level overhead
        return X, U

    # ------------------------------------------------------------------ the step
    def step(self, measurement: Any, references: Mapping[str, Any] | None = None) -> ControlStep:
        """One sample: measure, solve, return the first move (module docstring of :mod:`lmpc.mpc`)."""
        t0 = time.perf_counter()
        m0 = BufferedFunction.seconds
        refs = references or {}
        x0, d_meas = self._measure(measurement)
        timings = {"prepare": 0.0, "linearize": 0.0, "update": 0.0, "solve": 0.0}
        finite = _finite(x0)
        params = self._params(np.where(np.isfinite(x0), x0, 0.0) if not finite else x0, d_meas, refs)
        self._last_params = params
        timings["prepare"] = time.perf_counter() - t0
        status, iters, X, U, sol = SolveStatus.NOT_SOLVED, 0, None, None, None
        info: dict[str, Any] = {}
        solved = False
        if not finite:
            status, info = SolveStatus.NUMERICAL_ERROR, {"error": "non-finite measurement"}
        elif self._fail_next > 0:
            self._fail_next -= 1
            status, info = SolveStatus.NUMERICAL_ERROR, {"error": "forced failure"}
        else:
            solved = True
            try:
                status, iters, X, U, sol, info = self._solve(params, timings)
            except Exception as exc:
                if not is_solver_failure(exc) or self.fallback == "raise":
                    raise
                status, info = SolveStatus.NUMERICAL_ERROR, {"exception": repr(exc)}
        usable = (U is not None and X is not None and (status is SolveStatus.OPTIMAL or (
            status is SolveStatus.INACCURATE and self.accept_inaccurate))
            and (U is self._certified or (_finite(U) and _finite(X))))
        lo, hi = self._input_bounds(params)
        fb = None
        plan: dict[str, np.ndarray] = {}
        if usable and U is not None and X is not None:          # (usable implies both)
            plan = {"x": X, "u": U}
            # first-order solvers meet the bounds to their tolerance only: the applied move is clipped
            u = np.minimum(np.maximum(U[0], lo[0]), hi[0])
            self._plan_X, self._plan_U, self._plan_age = X, U, 0
            self._solution = sol
            self._failed_solves = 0
        else:
            if self.fallback == "raise":
                raise SolverError(f"{self.label} failed at step {self.k} with status {str(status)!r}")
            if status in _USABLE:         # a usable status with a non-finite or refused solution
                status = SolveStatus.NUMERICAL_ERROR if status is SolveStatus.OPTIMAL else status
            fb = self.fallback
            if fb == "shift" and self._plan_U is not None:
                self._plan_age = min(self._plan_age + 1, self.ocp.N - 1 if self._uniform
                                     else int(self.ocp.horizon_steps) - 1)
                u = self._plan_U[self._plan_stage(self._plan_age)].copy()
            elif self._u_prev is not None:
                u = self._u_prev.copy()
            else:
                raise SolverError(f"{self.label} failed at step {self.k} with status {str(status)!r} and has no "
                                  "previous input to hold (reset with u_prev)")
            u = np.clip(u, lo[0], hi[0])
            if solved and status in _RESTART_ON:
                self._failed_solves += 1
                if self.restart_after is not None and self._failed_solves >= self.restart_after:
                    self._cold_restart()          # the next step starts cold (plan, Jacobians, workspace)
                    info = {**info, "restart": self.restarts}
        if finite:                 # a bad sample is not the previous state of the velocity form
            self._x_prev = params["x0"]
        if self.ocp.nd:
            self._d_prev = np.array(params["d"][0])
        self._u_prev = u
        self.k += 1
        timings["model"] = BufferedFunction.seconds - m0
        timings["total"] = time.perf_counter() - t0
        return ControlStep(u=u, status=status, fallback=fb, iterations=int(iters), timings=timings, plan=plan,
                           info=info)

    def _shift_index(self, s: int) -> tuple[np.ndarray, np.ndarray]:
        """Row indices of a uniform plan shifted by ``s`` steps (last stage repeated), cached per ``s``."""
        cache = self.__dict__.setdefault("_shift_cache", {})
        idx = cache.get(s)
        if idx is None:
            N = self.ocp.N
            idx = cache[s] = (np.minimum(np.arange(N + 1) + s, N), np.minimum(np.arange(N) + s, N - 1))
        return idx

    def _plan_stage(self, steps: int) -> int:
        """Return the stage of the plan that covers model step ``steps`` (the stage itself on a uniform grid)."""
        if self._uniform:
            return min(steps, self.ocp.N - 1)
        t = np.cumsum(self.ocp.stage_steps)
        return min(int(np.searchsorted(t, steps, side="right")), self.ocp.N - 1)

    def _solve(self, params, timings):  # pragma: no cover - abstract
        raise NotImplementedError


def _vector(v: Any, n: int, name: str) -> np.ndarray:
    if type(v) is np.ndarray and v.shape == (n,) and v.dtype == float and _finite(v):
        return v
    a = np.asarray(v, dtype=float).reshape(-1)
    if a.shape != (n,):
        raise DimensionError(f"{name} must have shape ({n},), got {np.shape(v)}")
    if not _finite(a):
        raise ConfigurationError(f"{name} must be finite, got {a.tolist()}")
    return a


def refine_options(refine_tol: str | float | None, refine_slack: float) -> tuple[float | None, float]:
    """Return the checked ``(refine_tol, refine_slack)`` of :class:`LinearizedMPC` (the tolerance resolved)."""
    from .qp.problem import tolerance

    if not (np.isfinite(refine_slack) and refine_slack >= 0):
        raise ConfigurationError(f"refine_slack must be finite and >= 0, got {refine_slack!r}")
    return (None if refine_tol is None else tolerance(refine_tol)), float(refine_slack)


class LinearizedMPC(RecedingHorizon):
    """Linearized MPC of any :class:`~lmpc.ocp.OCP` with any QP backend (formulation in the module docstring).

    Parameters
    ----------
    ocp : OCP
    variant : {"lti", "rti", "sqp"}
    solver : str
        QP backend name (:func:`lmpc.qp.backends.make_solver`: ``osqp``, ``clarabel``, ``qpsolvers:daqp``...).
    form : {"positional", "velocity"}, optional
        Dynamics form; default the OCP's own (another form transcribes a shallow copy of the OCP).
    transcription : {"sparse", "condensed"}
        The sparse multiple-shooting QP with its fixed pattern, or the dense QP in the inputs (states
        eliminated), for active-set and dense solvers.
    solver_options : dict, optional
        Options of the backend (default ``tol=1e-4``, ``max_iter=1000``, OSQP without polishing).
    fallback : {"shift", "hold", "raise"}
    jacobian_every : int
        Recompute the Jacobians every this many steps (frozen-Jacobian updates in between); 1 = every step.
    jacobian_tol : float, optional
        Also recompute them when an input of the expansion trajectory moved more than this (in input units)
        from the one of the last Jacobian evaluation (a transient); ``None`` (default): the period only.
    linearizer : callable, optional
        A model linearization of the caller's own, called as ``linearizer(X, U, params, refresh)`` with the
        expansion trajectory ``X`` (N+1, nx), ``U`` (N, nu), the step's parameter values and whether the
        Jacobian policy (``jacobian_every``, ``jacobian_tol``) asks for new Jacobians; it returns
        ``(lin, same)``: the :class:`~lmpc.linearize.LTVTrajectory` of the QP and whether its ``A, B, E, C*``
        are bit-identical to those of the previous QP (then only ``q``, ``l``, ``u`` are rewritten).  The
        ``lti`` variant does not take one.
    sqp_max_iter, sqp_tol : int, float
        SQP stopping rule (``variant="sqp"`` only).
    accept_inaccurate : bool
        Apply a solution of status ``inaccurate`` (recorded as such) instead of falling back.
    scaling : bool
        Solve the QP in normalised units (the model's signal nominal values).
    cold_start : {"rollout", "hold"}
        The expansion trajectory of a step without a plan (the first one, after :meth:`reset`): the held
        input :math:`u_{k-1}` (clipped to the bounds) rolled out through the model, or the measured state
        held over the horizon (no model evaluations; the input held as well).
    refine_tol : {"low", "mid", "high"}, float or None
        Accuracy on demand (default None: off): when a soft-bound slack of the solution exceeds
        ``refine_slack``, the QP is solved again from the backend's last iterate at this tolerance
        (:meth:`lmpc.qp.backends.QPSolver.refine`; OSQP; other backends raise a ConfigurationError).  A
        stiff soft-bound penalty is where a loose first-order solution trades the bound for the rest of the
        cost; the refined solution is applied when optimal, and the step is marked ``info["refined"]``.
    refine_slack : float
        The slack (in the units of its term) above which a solution is refined (default 0).
    restart_after : int or None
        Cold-start after this many consecutive ``numerical_error``/``infeasible`` solves (default 5): forget the
        plan and the Jacobians
        and build a new backend workspace at the next QP (module docstring, "Recovery from a failure streak");
        ``None``: never.

    Examples
    --------
    >>> mpc = LinearizedMPC(ocp, variant="rti", solver="osqp")           # doctest: +SKIP
    >>> mpc.reset(u_prev=u0)                                             # doctest: +SKIP
    >>> step = mpc.step(x_measured, {"x_ref": x_ref})                    # doctest: +SKIP
    >>> step.u, step.status, step.timings["solve"], mpc.plan["x"]        # doctest: +SKIP
    """

    def __init__(self, ocp: OCP, *, variant: str = "rti", solver: str = "osqp", form: str | None = None,
                 transcription: str = "sparse", solver_options: Mapping[str, Any] | None = None,
                 fallback: str = "shift", jacobian_every: int = 1, sqp_max_iter: int = 10,
                 sqp_tol: float = 1e-6, accept_inaccurate: bool = True, scaling: bool = True,
                 cold_start: str = "rollout", jacobian_tol: float | None = None,
                 linearizer: Any = None, refine_tol: str | float | None = None, refine_slack: float = 0.0,
                 restart_after: int | None = 5) -> None:
        if not isinstance(ocp, OCP):
            raise ConfigurationError(f"ocp must be an OCP, got {type(ocp).__name__}")
        if variant not in VARIANTS:
            raise ConfigurationError(f"variant must be one of {VARIANTS}, got {variant!r}")
        if transcription not in TRANSCRIPTIONS:
            raise ConfigurationError(f"transcription must be one of {TRANSCRIPTIONS}, got {transcription!r}")
        if not (isinstance(jacobian_every, int) and jacobian_every >= 1):
            raise ConfigurationError(f"jacobian_every must be an integer >= 1, got {jacobian_every!r}")
        if jacobian_tol is not None and not (float(jacobian_tol) >= 0.0):
            raise ConfigurationError(f"jacobian_tol must be >= 0 or None, got {jacobian_tol!r}")
        if linearizer is not None and (not callable(linearizer) or variant == "lti"):
            raise ConfigurationError("linearizer must be a callable (X, U, params, refresh) -> (lin, same) "
                                     f"and the variant 'rti' or 'sqp'; got {linearizer!r} with {variant!r}")
        if not (isinstance(sqp_max_iter, int) and sqp_max_iter >= 1):
            raise ConfigurationError(f"sqp_max_iter must be an integer >= 1, got {sqp_max_iter!r}")
        if not (np.isfinite(sqp_tol) and sqp_tol > 0):
            raise ConfigurationError(f"sqp_tol must be finite and > 0, got {sqp_tol!r}")
        from .qp.backends import make_solver
        from .qp.condensed import CondensedTranscription
        from .qp.transcription import SparseTranscription

        self.ocp = _with_form(ocp, form)
        self.variant = variant
        self.solver_name = solver
        self.transcription = transcription
        self.jacobian_every = jacobian_every
        self.jacobian_tol = None if jacobian_tol is None or jacobian_tol == np.inf else float(jacobian_tol)
        self._linearizer = linearizer
        self.refine_tol, self.refine_slack = refine_options(refine_tol, refine_slack)
        self._last_lin: tuple[int, LTVTrajectory] | None = None
        self.sqp_max_iter, self.sqp_tol = sqp_max_iter, float(sqp_tol)
        self.accept_inaccurate = bool(accept_inaccurate)
        self.cold_start = cold_start
        self.restart_after = restart_after
        self._new_workspace = False
        self.label = f"LinearizedMPC({variant}/{solver}/{transcription})"
        if transcription == "sparse":
            self._tr: Any = SparseTranscription(self.ocp, scaling=scaling)
            self._sparse = self._tr
        else:
            self._tr = CondensedTranscription(self.ocp, scaling=scaling)
            self._sparse = self._tr.sparse
        opts: dict[str, Any] = {"tol": 1e-4, "max_iter": 1000}
        if solver == "osqp":
            opts["polish"] = False
        opts.update(dict(solver_options or {}))
        self.solver_options = opts
        self._solver = make_solver(solver, **opts)
        if self.refine_tol is not None and not self._solver.supports_refine:
            raise ConfigurationError(f"refine_tol needs a backend that refines from its last iterate (osqp); "
                                     f"{solver!r} already solves to its own tolerance every time")
        self._uses_y = self._sparse.uses_y
        self._yidx = np.minimum(np.arange(self.ocp.N + 1), self.ocp.N - 1)     # the input index of each output
        self._unom = np.array([s.nominal for s in self.ocp.model.input_specs])
        self._jac: tuple[np.ndarray, ...] | None = None
        self._jac_age = 0
        N1, (nx, nu, nd) = self.ocp.N + 1, (self.ocp.nx, self.ocp.nu, self.ocp.nd)
        self._noY = np.zeros((N1, 0))
        self._noCx, self._noCu, self._noCd = np.zeros((N1, 0, nx)), np.zeros((N1, 0, nu)), np.zeros((N1, 0, nd))
        self._guess = True
        self._init_core(fallback)

    # ------------------------------------------------------------------ introspection
    def qp_layout(self):
        """Return the :class:`~lmpc.qp.layout.QPLayout` of the sparse QP (names and shapes of its blocks)."""
        return self._sparse.layout

    @property
    def qp(self):
        """The QP of the last step (the sparse one, or the condensed one with ``transcription="condensed"``)."""
        return self._tr.qp

    @property
    def backend(self):
        """The QP backend object (:class:`~lmpc.qp.backends.QPSolver`)."""
        return self._solver

    def wrap_solver(self, wrap: Any) -> None:
        """Replace the QP backend by ``wrap(backend)``, e.g. a recorder of the QPs or a condensing adapter.

        The result must offer the backend's interface (``is_setup``, ``setup``, ``update``, ``solve``,
        ``warm_start``); it sees every QP from the next step on (the sparse QP, or the condensed one with
        ``transcription="condensed"``).
        """
        self._solver = wrap(self._solver)

    def reset(self, x0: Any = None, u_prev: Any = None) -> None:
        """Forget the plan and the solver's warm start; ``x0``/``u_prev`` as in :meth:`RecedingHorizon.reset`."""
        super().reset(x0, u_prev)
        self._restart_solver()

    def _discard_workspace(self) -> None:
        self._new_workspace = True

    def _restart_solver(self) -> None:
        self._jac = None
        self._jac_age = 0
        self._jac_U: np.ndarray | None = None
        self._last_lin = None

    @property
    def last_linearization(self) -> LTVTrajectory | None:
        """The LTV data of the last step's (first) QP.

        ``None`` when that step did not linearize (a forced failure, a non-finite measurement) or before the
        first step.
        """
        last = self._last_lin
        return last[1] if last is not None and last[0] == self.k - 1 else None

    def __repr__(self) -> str:
        return (f"LinearizedMPC(ocp={self.ocp.name!r}, variant={self.variant!r}, solver={self.solver_name!r}, "
                f"form={self.ocp.form!r}, transcription={self.transcription!r}, N={self.ocp.N})")

    # ------------------------------------------------------------------ linearization
    def _values(self, X: np.ndarray, U: np.ndarray, D: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Return ``F`` (N, nx) and, when outputs are used, ``Y`` (N+1, ny) along ``(X, U, D)``.

        No Jacobians (the model's ``step_values``/``output_values`` when it has them).
        """
        ocp = self.ocp
        model, N, nd = ocp.model, U.shape[0], ocp.nd
        Dm = D if nd else None
        fv = getattr(model, "step_values", None)
        if N == ocp.N and not self._uniform:
            F = ocp.stage_values(X[:N], U, D)
        else:
            # np.array copies: a model's value functions may return views of a reused buffer
            F = np.array(fv(X[:N], U, Dm) if fv is not None else model.jacobians(X[:N], U, Dm)[0], dtype=float)
        if not self._uses_y:
            return F, self._noY
        idx = self._yidx if N == ocp.N else np.minimum(np.arange(N + 1), N - 1)
        ov = getattr(model, "output_values", None)
        Di = D[idx] if nd else None
        Y = np.array(ov(X, U[idx], Di) if ov is not None else model.output_jacobians(X, U[idx], Di)[0],
                     dtype=float)
        return F, Y

    def _linearize(self, X: np.ndarray, U: np.ndarray, params: Mapping[str, Any], *,
                   fresh: bool = False) -> tuple[LTVTrajectory, bool]:
        """Return the LTV data of this step and whether its Jacobians are those of the previous QP.

        ``fresh`` (the later SQP iterates of a step) always recomputes them and does not count as a step.
        """
        ocp, N = self.ocp, self.ocp.N
        D = params["d"]
        frozen = not fresh and not self._jacobians_due(U)
        if self._linearizer is not None:
            lin, same = self._linearizer(X, U, params, not frozen)
            self._jac = (lin.A, lin.B, lin.E, lin.Cx, lin.Cu, lin.Cd)
            return lin, bool(same)
        if self.variant == "lti":
            # one linearization at the measured point (x0, u_prev, d_0), broadcast over the horizon
            x0, u0 = params["x0"], params["u_prev"]
            X = np.broadcast_to(x0, (N + 1, ocp.nx))
            U = np.broadcast_to(u0, (N, ocp.nu))
            D1 = D[:1]
            if not self._uniform:    # stages of several steps: the chained linearization along the held point
                Dh = np.broadcast_to(D1, D.shape)
                if frozen:
                    F, Y = self._values(X, U, Dh)
                else:
                    lin = linearize(ocp.model, X, U, Dh if ocp.nd else None, outputs=self._uses_y,
                                    stage_steps=ocp.stage_steps)
                    self._jac = (lin.A, lin.B, lin.E, lin.Cx, lin.Cu, lin.Cd)
                    F, Y = lin.F, lin.Y
                jacs = self._jac
                if jacs is None:          # set above on every path that reaches here
                    raise RuntimeError("LinearizedMPC: no Jacobians to expand around")
                A, B, E, Cx, Cu, Cd = jacs
                return LTVTrajectory(X=X, U=U, D=D, F=F, A=A, B=B, E=E, c=affine_term(F, A, B, X, U), Y=Y, Cx=Cx,
                                     Cu=Cu, Cd=Cd), frozen
            if frozen:
                F1, Y1 = self._values(X[:2], U[:1], D1)
            else:
                one = linearize(ocp.model, X[:2], U[:1], D1 if ocp.nd else None, outputs=self._uses_y)
                F1, Y1 = one.F, one.Y
                self._jac = tuple(np.broadcast_to(M[:1], (n,) + M.shape[1:]) for M, n in
                                  ((one.A, N), (one.B, N), (one.E, N), (one.Cx, N + 1), (one.Cu, N + 1),
                                   (one.Cd, N + 1)))
            F = np.broadcast_to(F1[0], (N, ocp.nx))
            Y = np.broadcast_to(Y1[0], (N + 1, Y1.shape[1])) if self._uses_y else self._noY
        elif frozen:
            F, Y = self._values(X, U, D)
        else:
            jac = None
            if self._uniform and not self._uses_y:
                # the hot path (as the EMPC's): the model's batched Jacobians, no output data
                jac = ocp.model.jacobians(X[:N], U, D if ocp.nd else None)
            if jac is None or len(jac) < 4:          # outputs, stages, or E by finite differences
                lin = linearize(ocp.model, X, U, D if ocp.nd else None, outputs=self._uses_y,
                                stage_steps=None if self._uniform else ocp.stage_steps)
                self._jac = (lin.A, lin.B, lin.E, lin.Cx, lin.Cu, lin.Cd)
                return lin, False
            F, A, B, E = jac
            Y = self._noY
            self._jac = (A, B, E, self._noCx, self._noCu, self._noCd)
        jacs = self._jac
        if jacs is None:          # set above on every path that reaches here
            raise RuntimeError("LinearizedMPC: no Jacobians to expand around")
        A, B, E, Cx, Cu, Cd = jacs
        return LTVTrajectory(X=X, U=U, D=D, F=F, A=A, B=B, E=E, c=affine_term(F, A, B, X, U), Y=Y, Cx=Cx, Cu=Cu,
                             Cd=Cd), frozen

    def _jacobians_due(self, U: np.ndarray) -> bool:
        """Return the Jacobian policy of one step (counts the step).

        Due when there are none yet, ``jacobian_every`` steps since the last evaluation, or an expansion input more than ``jacobian_tol`` from the one of the last evaluation.
        """
        due = (self._jac is None or self._jac_age >= self.jacobian_every
               or (self.jacobian_tol is not None and self._jac_U is not None
                   and float(np.max(np.abs(U - self._jac_U))) > self.jacobian_tol))
        if due:
            self._jac_age = 1
            if self.jacobian_tol is not None:
                self._jac_U = np.array(U)
        else:
            self._jac_age += 1
        return due

    # ------------------------------------------------------------------ QP
    def _qp(self, lin: LTVTrajectory, params, same: bool, timings, guess=None):
        t0 = time.perf_counter()
        qp = self._tr.update(lin, params, same_jacobians=same)
        s = self._solver
        if not s.is_setup or self._new_workspace:
            self._new_workspace = False
            s.setup(qp)          # the first QP, or a cold restart after a failure streak: a new workspace
        else:
            try:
                s.update(qp)
            except ConfigurationError:
                if self.transcription != "condensed":
                    raise
                s.setup(qp)          # the dense pattern changed (an entry became an exact zero): rebuild
        if guess is not None:
            z = self._sparse.primal_guess(*guess)
            s.warm_start(self._tr.condensed.reduce(z) if self.transcription == "condensed" else z)
        t1 = time.perf_counter()
        qsol = s.solve()
        t2 = time.perf_counter()
        timings["update"] += t1 - t0
        timings["solve"] += t2 - t1
        if qsol.x is None:
            return qsol, None
        if not _finite(qsol.x):
            # a non-finite primal anywhere (a slack, an epigraph variable too) is a failure, whatever the status
            return dataclasses.replace(qsol, status=SolveStatus.NUMERICAL_ERROR, x=None, y=None), None
        sol = self._tr.solution(qsol)
        if self.refine_tol is not None and any(v.size and float(v.max()) > self.refine_slack
                                               for v in sol.slacks.values()):
            refine = getattr(s, "refine", None)           # (a wrapped backend may not offer it)
            q2 = refine(self.refine_tol) if refine is not None else None
            timings["solve"] += time.perf_counter() - t2
            if q2 is not None and q2.status is SolveStatus.OPTIMAL and q2.x is not None and _finite(q2.x):
                q2.iterations += qsol.iterations
                q2.extras["refined"] = True
                qsol, sol = q2, self._tr.solution(q2)
        return qsol, sol

    def _solve(self, params, timings):
        t0 = time.perf_counter()
        Xe, Ue = self._expansion(params)
        if self.variant == "sqp":
            # the SQP iterates are rollouts (dynamics satisfied): the first QP is linearized along the
            # rollout of the shifted inputs, the point the line search starts from
            Xe = self.rollout(Ue, params)
        lin, same = self._linearize(Xe, Ue, params)
        self._last_lin = (self.k, lin)
        timings["linearize"] += time.perf_counter() - t0
        if self.variant != "sqp":
            qsol, sol = self._qp(lin, params, same, timings)
            if sol is None:
                return qsol.status, qsol.iterations, None, None, None, {}
            self._certified = sol.u          # views of a fresh primal that _qp checked finite: no copies
            return sol.status, sol.iterations, sol.x, sol.u, sol, {"refined": True} if "refined" in qsol.extras else {}
        return self._sqp(params, Xe, Ue, lin, same, timings)

    def _sqp(self, params, Xe, Ue, lin, same, timings):
        """SQP from the rollout ``(Xe, Ue)`` with a backtracking line search on the exact cost (module docstring).

        Returns the last accepted iterate (a rollout) with an :class:`~lmpc.ocp.OCPSolution` of it (its
        minimal slacks and epigraph values); when the first QP step is not accepted, the starting rollout.
        """
        t0 = time.perf_counter()
        J = self.ocp.evaluate(Xe, Ue, params)["cost"]
        timings["linearize"] += time.perf_counter() - t0
        total, n_qp, status, step_norm = 0, 0, SolveStatus.NOT_SOLVED, np.inf
        info: dict[str, Any] = {}
        for i in range(self.sqp_max_iter):
            if i:
                t0 = time.perf_counter()
                lin, same = self._linearize(Xe, Ue, params, fresh=True)
                timings["linearize"] += time.perf_counter() - t0
            qsol, sol = self._qp(lin, params, same, timings, guess=(Xe, Ue) if self._guess else None)
            n_qp += 1
            total += qsol.iterations
            if sol is None or not (sol.status is SolveStatus.OPTIMAL or (
                    sol.status is SolveStatus.INACCURATE and self.accept_inaccurate)):
                if n_qp == 1:
                    return qsol.status, total, None, None, None, {"sqp_qps": n_qp}
                status = SolveStatus.INACCURATE          # the last accepted iterate is applied
                break
            status = sol.status
            t0 = time.perf_counter()
            dU = sol.u - Ue
            a, accepted = 1.0, False
            while a >= 1.0 / 64:
                Ut = Ue + a * dU
                Xt = self.rollout(Ut, params)
                Jt = self.ocp.evaluate(Xt, Ut, params)["cost"]
                if Jt <= J + 1e-9 * max(1.0, abs(J)):
                    accepted = True
                    break
                a *= 0.5
            timings["linearize"] += time.perf_counter() - t0
            if not accepted:
                # no step along the QP direction lowers the nonlinear cost: the current iterate stays
                info["sqp_line_search"] = "rejected"
                break
            step_norm = float(np.max(np.abs(a * dU) / self._unom))
            Ue, Xe, J = Ut, Xt, Jt
            if step_norm < self.sqp_tol:
                break
        info.update({"sqp_qps": n_qp, "sqp_step": step_norm, "sqp_cost": J})
        return status, total, Xe, Ue, self._iterate_solution(Xe, Ue, params, status, total, J), info

    def _iterate_solution(self, X, U, params, status, iterations, cost) -> OCPSolution:
        """Return an :class:`~lmpc.ocp.OCPSolution` of the trajectory ``(X, U)``: the minimal slacks and epigraph values."""
        ocp = self.ocp
        values = ocp.resolve(params)
        Y = ocp.outputs(X, U, params["d"])
        out = OCPSolution(status=status, x=X, u=U, objective=float(cost), iterations=int(iterations),
                          backend=self.solver_name)
        for t in ocp.terms:
            if t.kind in ("soft", "l1"):
                e = ocp.expression_values(t, X, U, Y, values)
                if t.kind == "l1":
                    out.epigraph[t.name] = np.abs(e)
                else:
                    v = values["terms"][t.name]
                    out.slacks[t.name] = np.maximum(0.0, np.maximum(v["lower"] - e, e - v["upper"]))
        return out


# ====================================================================== a closed loop on a model plant
@dataclass
class ClosedLoop:
    """A closed-loop run of a controller on a model plant (:func:`simulate`).

    ``t`` (n+1,) times in the OCP's time unit (``k * ocp.dt``), ``x`` (n+1, nx) plant states, ``u`` (n, nu)
    applied inputs, ``status`` (n,) solver statuses, ``fallbacks`` (n,) applied fallbacks (``None`` = solution
    used), ``iterations`` (n,), ``timings[phase]`` (n,) seconds per step and phase.
    """

    t: np.ndarray
    x: np.ndarray
    u: np.ndarray
    status: list[str]
    fallbacks: list[str | None]
    iterations: np.ndarray
    timings: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def n_failures(self) -> int:
        """Steps whose solution was not applied (a fallback ran)."""
        return sum(f is not None for f in self.fallbacks)

    def step_time_ms(self, q: float = 50.0, phase: str = "total") -> float:
        """Return a percentile of the per-step time of ``phase`` in milliseconds."""
        return float(np.percentile(self.timings[phase], q) * 1e3)


def simulate(controller: Any, plant: Any, x0: Any, steps: int, *, references: Any = None, u_prev: Any = None,
             disturbances: Any = None, dt: float | None = None) -> ClosedLoop:
    """Run ``controller`` (:class:`LinearizedMPC`, :class:`lmpc.nmpc.NMPC`) in closed loop with ``plant``.

    ``plant`` is a model with ``step(x, u, d)`` (any :class:`~lmpc.models.DiscreteModel`; it may differ from
    the controller's model).  ``references`` is a mapping (held) or a callable ``k -> mapping``;
    ``disturbances`` an ``(steps, nd)`` array of measured disturbances (the controller sees row ``k``).
    Deterministic: the same inputs give the same run.
    """
    if not (isinstance(steps, int) and steps >= 1):
        raise ConfigurationError(f"steps must be an integer >= 1, got {steps!r}")
    ocp = controller.ocp
    x = _vector(x0, ocp.nx, "x0")
    Dist = None
    if ocp.nd:
        if disturbances is None:
            raise ConfigurationError(f"the model has {ocp.nd} disturbance(s): pass disturbances (steps, nd)")
        Dist = np.asarray(disturbances, dtype=float).reshape(steps, ocp.nd) if np.size(disturbances) == \
            steps * ocp.nd else None
        if Dist is None:
            raise DimensionError(f"disturbances must have shape ({steps}, {ocp.nd}), got {np.shape(disturbances)}")
    controller.reset(x, u_prev)
    X = np.empty((steps + 1, ocp.nx))
    U = np.empty((steps, ocp.nu))
    X[0] = x
    status: list[str] = []
    fbs: list[str | None] = []
    iters = np.zeros(steps, dtype=int)
    tim: dict[str, np.ndarray] = {}
    for k in range(steps):
        refs = references(k) if callable(references) else (references or {})
        meas = x if Dist is None else {"x": x, "d": Dist[k]}
        st = controller.step(meas, refs)
        U[k] = st.u
        status.append(str(st.status))
        fbs.append(st.fallback)
        iters[k] = st.iterations
        for ph, v in st.timings.items():
            tim.setdefault(ph, np.zeros(steps))[k] = v
        x = np.asarray(plant.step(x, st.u, None if Dist is None else Dist[k]), dtype=float)
        X[k + 1] = x
    h = float(ocp.dt if dt is None else dt)
    return ClosedLoop(t=np.arange(steps + 1) * h, x=X, u=U, status=status, fallbacks=fbs, iterations=iters,
                      timings=tim)
