r"""cvxpy backend: a parameterized (DPP) problem compiled once, re-solved with new parameter values.

The program is written once, at setup, with cvxpy Parameters for every value that changes:

.. math::

    \min_z \tfrac12 z^\top \bar P z + \bar q^\top z \quad\text{s.t.}\quad
    S_{eq} w = \bar b_{eq},\quad S_{up} w \le \bar u_{up},\quad S_{lo} w \ge \bar l_{lo},\qquad
    w = \bar a \circ (C z),

where :math:`\bar a` is a Parameter holding ``A.data`` (the nonzeros on the fixed pattern, explicit
zeros included), :math:`C` the constant 0/1 matrix that picks the column of each nonzero and
:math:`S` the constant 0/1 matrices that sum the nonzeros into the rows of each block of
:class:`~lmpc.qp.backends.base.RowSplit` (so :math:`S w = A z`).  :math:`\bar a \circ (C z)` is a
parameter times a parameter-free affine expression, hence DPP.

The quadratic term is ``cp.quad_form(z, P_param, assume_PSD=True)`` with a dense symmetric Parameter
``P_param``; cvxpy accepts it as DPP (``quad_form_dpp_scope``, cvxpy >= 1.8) for solvers with a
quadratic objective, so a new ``P`` is a parameter update too (``p_mode == "parameter"``).  With an
older cvxpy, ``P`` is a constant of the compiled problem and the problem is rebuilt when ``P.data``
changes (``p_mode == "rebuild"``).  A change in the classification of the rows by their finite bounds
also rebuilds (``rebuilds`` counts rebuilds).

Solves use ``warm_start=True`` (cvxpy passes the previous solution to solvers that take one) unless
the backend's ``warm_start`` flag is off.  The solver underneath is ``solver`` (default CLARABEL, else
OSQP); tolerances are passed by that solver's option names where known (OSQP, CLARABEL, SCS, PIQP,
PROXQP).  Statuses: optimal → OPTIMAL, optimal_inaccurate → INACCURATE, infeasible/unbounded (and
their inaccurate variants) → INFEASIBLE, user_limit → TIME_LIMIT if a time limit was set and reached,
else MAX_ITERATIONS; a cvxpy ``SolverError`` → NUMERICAL_ERROR.  cvxpy duals (nonnegative for
inequalities) are mapped to :math:`y = \nu_{up} - \nu_{lo}`, :math:`y_{eq} = \nu_{eq}`.
"""

from __future__ import annotations

import time
import warnings
from typing import Any, ClassVar

import numpy as np
import scipy.sparse as sp

from ...errors import ConfigurationError
from ..problem import QPSolution, QuadraticProgram, SolveStatus
from .base import QPSolver, RowSplit, import_solver, mapped_options

_CVX_OPTION_NAMES: dict[str, dict[str, tuple[str, ...]]] = {
    "OSQP": {"tol": ("eps_abs", "eps_rel"), "max_iter": ("max_iter",), "time_limit": ("time_limit",)},
    "CLARABEL": {"tol": ("tol_gap_abs", "tol_gap_rel", "tol_feas"), "max_iter": ("max_iter",),
                 "time_limit": ("time_limit",)},
    "SCS": {"tol": ("eps_abs", "eps_rel"), "max_iter": ("max_iters",), "time_limit": ("time_limit_secs",)},
    "PIQP": {"tol": ("eps_abs", "eps_rel"), "max_iter": ("max_iter",)},
    "PROXQP": {"tol": ("eps_abs", "eps_rel"), "max_iter": ("max_iter",)},
}

_STATUS = {
    "optimal": SolveStatus.OPTIMAL,
    "optimal_inaccurate": SolveStatus.INACCURATE,
    "infeasible": SolveStatus.INFEASIBLE,
    "infeasible_inaccurate": SolveStatus.INFEASIBLE,
    "unbounded": SolveStatus.INFEASIBLE,
    "unbounded_inaccurate": SolveStatus.INFEASIBLE,
    "infeasible_or_unbounded": SolveStatus.INFEASIBLE,
    "solver_error": SolveStatus.NUMERICAL_ERROR,
}


class CvxpySolver(QPSolver):
    """A DPP cvxpy problem over the fixed pattern (see the module docstring).

    Backend options
    ---------------
    solver : str, optional
        cvxpy solver name (``"CLARABEL"``, ``"OSQP"``, ...); default CLARABEL if installed, else OSQP.
    solver_options : dict, optional
        Extra keyword arguments for ``Problem.solve``, by the solver's own names.
    """

    name: ClassVar[str] = "cvxpy"
    options: ClassVar[dict[str, Any]] = {"solver": None, "solver_options": None}
    supports_warm_start: ClassVar[bool] = True

    def __init__(self, **kwargs: Any) -> None:
        solver = kwargs.get("solver")
        solver = None if solver is None else str(solver).upper()
        self.supports_time_limit = "time_limit" in _CVX_OPTION_NAMES.get(solver or "CLARABEL", {})  # type: ignore[misc]
        super().__init__(**kwargs)
        cp = import_solver("cvxpy", "cvxpy", self.name)
        installed = cp.installed_solvers()
        if solver is None:
            solver = "CLARABEL" if "CLARABEL" in installed else "OSQP"
        if solver not in installed:
            raise ConfigurationError(f"cvxpy solver {solver!r} is not installed; installed: {installed}")
        self.solver = solver
        self.name = f"cvxpy:{solver}"  # type: ignore[misc]
        self._cp = cp
        from cvxpy.utilities import scopes

        self.p_mode = "parameter" if hasattr(scopes, "quad_form_dpp_scope") else "rebuild"
        self.rebuilds = 0
        self._kwargs = self._solve_kwargs()

    def _solve_kwargs(self) -> dict[str, Any]:
        kw = mapped_options(_CVX_OPTION_NAMES.get(self.solver, {}), self.tol, self.max_iter, self.time_limit)
        kw.update(self.opts["solver_options"] or {})
        return kw

    # ----------------------------------------------------------------------------------------------
    def _build(self, qp: QuadraticProgram) -> None:
        cp = self._cp
        n, m = qp.n, qp.m
        self._split = split = RowSplit(qp.l, qp.u)
        z = cp.Variable(n, name="z")
        A = qp.A
        nnz = A.nnz
        cols = np.repeat(np.arange(n), np.diff(A.indptr))
        C = sp.csr_matrix((np.ones(nnz), (np.arange(nnz), cols)), shape=(nnz, n))
        S = sp.csr_matrix((np.ones(nnz), (A.indices, np.arange(nnz))), shape=(m, nnz))
        self._a = cp.Parameter(nnz, name="A_data")
        self._a.value = A.data.copy()
        w = cp.multiply(self._a, C @ z)
        self._q = cp.Parameter(n, name="q")
        self._q.value = qp.q.copy()
        if self.p_mode == "parameter":
            self._P = cp.Parameter((n, n), name="P")
            self._P.value = qp.P_full().toarray()
            quad = cp.quad_form(z, self._P, assume_PSD=True)
        else:
            self._P = None
            quad = cp.quad_form(z, cp.psd_wrap(qp.P_full()))
        self._Px = qp.P.data.copy()
        cons = []
        self._b_eq = self._b_up = self._b_lo = None
        self._c_eq = self._c_up = self._c_lo = None
        if split.eq.size:
            self._b_eq = cp.Parameter(split.eq.size, name="b_eq", value=qp.u[split.eq])
            self._c_eq = S[split.eq] @ w == self._b_eq
            cons.append(self._c_eq)
        if split.up.size:
            self._b_up = cp.Parameter(split.up.size, name="u_up", value=qp.u[split.up])
            self._c_up = S[split.up] @ w <= self._b_up
            cons.append(self._c_up)
        if split.lo.size:
            self._b_lo = cp.Parameter(split.lo.size, name="l_lo", value=qp.l[split.lo])
            self._c_lo = S[split.lo] @ w >= self._b_lo
            cons.append(self._c_lo)
        self._z = z
        self._prob = cp.Problem(cp.Minimize(0.5 * quad + self._q @ z), cons)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            # compile now (and check DPP) so that the first solve only substitutes values
            self._prob.get_problem_data(solver=self.solver, enforce_dpp=True)

    def _setup(self, qp: QuadraticProgram) -> None:
        self._build(qp)

    def _update(self, qp: QuadraticProgram) -> None:
        p_changed = not np.array_equal(qp.P.data, self._Px)
        if not self._split.same_as(qp.l, qp.u) or (p_changed and self.p_mode == "rebuild"):
            self.rebuilds += 1
            self._build(qp)
            return
        split = self._split
        if p_changed:
            self._P.value = qp.P_full().toarray()
            self._Px[:] = qp.P.data
        self._a.value = qp.A.data.copy()
        self._q.value = qp.q.copy()
        if self._b_eq is not None:
            self._b_eq.value = qp.u[split.eq]
        if self._b_up is not None:
            self._b_up.value = qp.u[split.up]
        if self._b_lo is not None:
            self._b_lo.value = qp.l[split.lo]

    def _solve(self) -> QPSolution:
        cp = self._cp
        qp = self._qp
        if qp is None:                       # solve() checks this first
            raise ConfigurationError(f"QP backend {self.name!r}: call setup(qp) before solve()")
        warm = self.warm_start_enabled
        if self._x0 is not None:
            self._z.value = self._x0
            warm = True
        extras: dict[str, Any] = {"solver": self.solver, "p_mode": self.p_mode, "rebuilds": self.rebuilds}
        t0 = time.perf_counter()
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                self._prob.solve(solver=self.solver, warm_start=warm, verbose=self.verbose, **self._kwargs)
        except cp.error.SolverError as exc:
            extras["reason"] = f"SolverError: {exc}"
            return QPSolution(status=SolveStatus.NUMERICAL_ERROR, extras=extras)
        wall = time.perf_counter() - t0
        raw = str(self._prob.status)
        extras["status"] = raw
        if raw == "user_limit":
            timed_out = self.time_limit is not None and wall >= 0.9 * self.time_limit
            status = SolveStatus.TIME_LIMIT if timed_out else SolveStatus.MAX_ITERATIONS
        else:
            status = _STATUS.get(raw, SolveStatus.NUMERICAL_ERROR)
        x = y = None
        if status in (SolveStatus.OPTIMAL, SolveStatus.INACCURATE):
            x = self._z.value
            y = self._split.duals_to_rows(self._dual(self._c_eq), self._dual(self._c_up),
                                          self._dual(self._c_lo), qp.m)
        stats = self._prob.solver_stats
        iters = stats.num_iters if stats is not None and stats.num_iters is not None else -1
        objective = qp.objective(x) if x is not None else float("nan")
        return QPSolution(status=status, x=x, y=y, objective=objective, iterations=int(iters), extras=extras)

    @staticmethod
    def _dual(c) -> np.ndarray:
        if c is None or c.dual_value is None:
            return np.zeros(0) if c is None else np.full(c.shape, np.nan)
        return np.asarray(c.dual_value, dtype=float).reshape(-1)
