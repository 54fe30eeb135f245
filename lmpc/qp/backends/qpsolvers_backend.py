r"""Any solver installed behind qpsolvers, as backend ``qpsolvers:<name>``.

qpsolvers takes the program as

.. math::

    \min_z \tfrac12 z^\top P z + q^\top z \quad\text{s.t.}\quad G z \le h,\ A_{eq} z = b,\
    lb \le z \le ub .

Each solve converts the lmpc program with :class:`~lmpc.qp.backends.base.RowSplit`: equality rows go to
:math:`A_{eq} z = b`, each finite side of the other rows to :math:`G z \le h` (``[A_up; -A_lo]``).  With
``use_box=True`` (default) a non-equality row whose stored pattern has a single entry
:math:`c\,z_j` with :math:`c \ne 0` becomes the bound :math:`l_i/c \le z_j \le u_i/c` (sides swapped
for :math:`c < 0`); only the first such row of each variable, the others stay in ``G``.  ``P`` is passed
as the full symmetric matrix, sparse (CSC) for solvers in ``qpsolvers.sparse_solvers`` and dense
otherwise (option ``sparse``).  The qpsolvers multipliers satisfy
:math:`P z + q + G^\top w + A_{eq}^\top \nu + w_{box} = 0`, so the lmpc dual is
:math:`y_{eq} = \nu`, :math:`y = w_{up} - w_{lo}` on the other rows and :math:`y_i = w_{box,j}/c` on
a box row.

There is no persistent solver memory here: ``update`` only records the new values and every solve
calls the solver from scratch (as qpsolvers does).  Warm start passes the previous primal solution as
``initvals`` to solvers that use it (``warm_start_solvers``).

Statuses: ``Solution.found`` gives OPTIMAL; otherwise the solver's own status in ``extras`` (OSQP,
Clarabel, PIQP, ProxQP, SCS, HiGHS) is mapped by name — infeasible/unbounded → INFEASIBLE, iteration
limit → MAX_ITERATIONS, time limit → TIME_LIMIT, inaccurate/almost solved → INACCURATE — and anything
else (including solvers that report no status, like DAQP and quadprog) → NUMERICAL_ERROR with
``extras["reason"]``.  A solver exception on the problem (e.g. quadprog on a semidefinite ``P``) is
also NUMERICAL_ERROR.
"""

from __future__ import annotations

import time
import warnings
from typing import Any, ClassVar

import numpy as np
import scipy.sparse as sp

from ...errors import ConfigurationError
from ..problem import QPSolution, QuadraticProgram, SolveStatus
from .base import QPSolver, RowSplit, import_solver, install_hint, mapped_options

#: qpsolvers solvers whose package lmpc's [solvers] extra installs -> that pip distribution
_EXTRA_SOLVERS = {"daqp": "daqp", "piqp": "piqp", "proxqp": "proxsuite", "highs": "highspy", "quadprog": "quadprog"}

_HIGHS_BANNER_DONE = False


def _silence_highs_banner() -> None:
    """Absorb the banner HiGHS writes from C to file descriptor 1 when the process creates its first ``Highs``.

    The banner comes before qpsolvers can pass ``output_flag=False``/``log_to_console=False``; absorbing it
    keeps stdout clean (e.g. for JSON).  Done once per process, with fd 1 pointed at the null
    device for the duration of that one construction.
    """
    global _HIGHS_BANNER_DONE
    if _HIGHS_BANNER_DONE:
        return
    _HIGHS_BANNER_DONE = True
    try:
        import highspy
    except ImportError:   # pragma: no cover - qpsolvers reports the missing solver
        return
    import os
    import sys

    try:
        sys.stdout.flush()
        saved = os.dup(1)
    except (OSError, ValueError):   # pragma: no cover - no usable fd 1
        return
    try:
        null = os.open(os.devnull, os.O_WRONLY)
        try:
            os.dup2(null, 1)
            h = highspy.Highs()
            h.setOptionValue("output_flag", False)
        finally:
            os.dup2(saved, 1)
            os.close(null)
    finally:
        os.close(saved)

#: Per-solver names of the tolerance, iteration-limit and time-limit options (qpsolvers kwargs).
SOLVER_OPTION_NAMES: dict[str, dict[str, tuple[str, ...]]] = {
    "osqp": {"tol": ("eps_abs", "eps_rel"), "max_iter": ("max_iter",), "time_limit": ("time_limit",)},
    "clarabel": {"tol": ("tol_gap_abs", "tol_gap_rel", "tol_feas"), "max_iter": ("max_iter",),
                 "time_limit": ("time_limit",)},
    "piqp": {"tol": ("eps_abs", "eps_rel"), "max_iter": ("max_iter",)},
    "proxqp": {"tol": ("eps_abs", "eps_rel"), "max_iter": ("max_iter",)},
    "scs": {"tol": ("eps_abs", "eps_rel"), "max_iter": ("max_iters",), "time_limit": ("time_limit_secs",)},
    "highs": {"tol": ("primal_feasibility_tolerance", "dual_feasibility_tolerance"),
              "max_iter": ("qp_iteration_limit",), "time_limit": ("time_limit",)},
    "daqp": {"tol": ("primal_tol",), "max_iter": ("iter_limit",), "time_limit": ("time_limit",)},
    "quadprog": {},
}

#: Solvers whose qpsolvers wrapper uses ``initvals`` (others warn and ignore it).
WARM_START_SOLVERS = frozenset({"osqp", "proxqp", "scs", "daqp"})


def _status_from_extras(extras: Any) -> tuple[SolveStatus, str]:
    """Best effort: map the solver status found in qpsolvers ``extras`` by its name."""
    texts = []
    if isinstance(extras, dict):
        for key in ("status", "status_val"):
            if key in extras:
                texts.append(str(extras[key]))
        info = extras.get("info")
        if info is not None:
            for attr in ("status", "status_val"):
                if hasattr(info, attr):
                    texts.append(str(getattr(info, attr)))
    text = " ".join(texts)
    low = text.lower().replace("_", "")
    if not text:
        return SolveStatus.NUMERICAL_ERROR, "solver reported no solution and no status"
    if "infeas" in low or "unbounded" in low:
        return SolveStatus.INFEASIBLE, text
    if "maxiter" in low or "iterationlimit" in low or "maxiterations" in low:
        return SolveStatus.MAX_ITERATIONS, text
    if "time" in low:
        return SolveStatus.TIME_LIMIT, text
    if "inaccurate" in low or "almost" in low:
        return SolveStatus.INACCURATE, text
    return SolveStatus.NUMERICAL_ERROR, text


def _iterations(extras: Any) -> int:
    if not isinstance(extras, dict):
        return -1
    for key in ("iterations", "iter"):
        if key in extras:
            v = extras[key]
            return int(v[0] if np.ndim(v) else v)
    info = extras.get("info")
    for attr in ("iter", "iterations"):
        if info is not None and hasattr(info, attr):
            return int(getattr(info, attr))
    return -1


class QpsolversSolver(QPSolver):
    """One qpsolvers solver (see the module docstring).

    Parameters
    ----------
    solver : str
        A name in ``qpsolvers.available_solvers`` (``daqp``, ``piqp``, ``proxqp``, ``highs``, ...).

    Backend options
    ---------------
    use_box : bool, default True
        Pass single-variable rows as variable bounds ``lb``/``ub``.
    sparse : bool, optional
        Sparse matrices (default: if the solver is in ``qpsolvers.sparse_solvers``).
    solver_options : dict, optional
        Extra keyword arguments for the solver, by the solver's own names.

    ``iterations`` is -1 when the solver does not report it.
    """

    name: ClassVar[str] = "qpsolvers"
    options: ClassVar[dict[str, Any]] = {"use_box": True, "sparse": None, "solver_options": None}
    supports_warm_start: ClassVar[bool] = True

    def __init__(self, solver: str, **kwargs: Any) -> None:
        self.solver = str(solver)
        self.name = f"qpsolvers:{self.solver}"  # type: ignore[misc]
        names = SOLVER_OPTION_NAMES.get(self.solver, {})
        self.supports_time_limit = "time_limit" in names  # type: ignore[misc]
        self.supports_warm_start = self.solver in WARM_START_SOLVERS  # type: ignore[misc]
        super().__init__(**kwargs)
        qpsolvers = import_solver("qpsolvers", "solvers", self.name)
        if self.solver not in qpsolvers.available_solvers:
            from ...errors import SolverNotFound

            raise SolverNotFound(
                f"qpsolvers solver {self.solver!r} is not installed (available: "
                f"{sorted(qpsolvers.available_solvers)}); install it with: "
                + install_hint(f'"qpsolvers[{self.solver}]"' if self.solver not in _EXTRA_SOLVERS else
                               _EXTRA_SOLVERS[self.solver], "solvers" if self.solver in _EXTRA_SOLVERS else None))
        self._qpsolvers = qpsolvers
        sparse = self.opts["sparse"]
        self.use_sparse = (self.solver in qpsolvers.sparse_solvers) if sparse is None else bool(sparse)
        if self.use_sparse and self.solver not in qpsolvers.sparse_solvers:
            raise ConfigurationError(f"qpsolvers solver {self.solver!r} does not take sparse matrices")
        if not self.use_sparse and self.solver not in qpsolvers.dense_solvers:
            raise ConfigurationError(f"qpsolvers solver {self.solver!r} does not take dense matrices")
        self._kwargs = self._solver_kwargs()
        self._x_prev: np.ndarray | None = None

    def _solver_kwargs(self) -> dict[str, Any]:
        kw = mapped_options(SOLVER_OPTION_NAMES.get(self.solver, {}), self.tol, self.max_iter, self.time_limit)
        if self.solver == "osqp":
            kw.setdefault("polishing", False)
        if self.solver == "proxqp":     # without it ProxQP stops on residuals with a duality gap >> tol
            kw.update(check_duality_gap=True, eps_duality_gap_abs=self.tol, eps_duality_gap_rel=self.tol)
        if self.solver == "highs" and not self.verbose:
            kw["output_flag"] = False
            kw["log_to_console"] = False
        kw.update(self.opts["solver_options"] or {})
        return kw

    def _setup(self, qp: QuadraticProgram) -> None:
        if self.solver == "highs" and not self.verbose:
            _silence_highs_banner()
        self._split = RowSplit(qp.l, qp.u)
        # rows that may become variable bounds: non-equality rows with one stored entry
        counts = np.diff(qp.A.tocsr().indptr)
        self._single = np.flatnonzero(counts == 1)
        self._x_prev = None

    def _update(self, qp: QuadraticProgram) -> None:
        if not self._split.same_as(qp.l, qp.u):
            self._split = RowSplit(qp.l, qp.u)

    def _convert(self, qp: QuadraticProgram):
        split = self._split
        m, n = qp.m, qp.n
        A = qp.A.tocsr()
        box_rows = np.zeros(0, dtype=np.int64)
        box_cols = box_coef = np.zeros(0)
        lb = ub = None
        if self.opts["use_box"] and self._single.size:
            rows = self._single
            rows = rows[~np.isin(rows, split.eq)]
            cols = A.indices[A.indptr[rows]]
            coef = A.data[A.indptr[rows]]
            keep = coef != 0
            rows, cols, coef = rows[keep], cols[keep], coef[keep]
            cols, first = np.unique(cols, return_index=True)
            box_rows, box_cols, box_coef = rows[first], cols, coef[first]
            if box_rows.size:
                lo = qp.l[box_rows] / box_coef
                hi = qp.u[box_rows] / box_coef
                neg = box_coef < 0
                lo[neg], hi[neg] = hi[neg], lo[neg].copy()
                lb = np.full(n, -np.inf)
                ub = np.full(n, np.inf)
                lb[box_cols] = np.where(np.abs(lo) < 1e20, lo, -np.inf)
                ub[box_cols] = np.where(np.abs(hi) < 1e20, hi, np.inf)
        in_box = np.zeros(m, dtype=bool)
        in_box[box_rows] = True
        up = split.up[~in_box[split.up]]
        lo_rows = split.lo[~in_box[split.lo]]
        G = sp.vstack([A[up], -A[lo_rows]], format="csc") if up.size + lo_rows.size else None
        h = np.concatenate([qp.u[up], -qp.l[lo_rows]]) if G is not None else None
        Aeq = A[split.eq].tocsc() if split.eq.size else None
        b = qp.u[split.eq] if split.eq.size else None
        P = qp.P_full()
        if not self.use_sparse:
            P = P.toarray()
            G = None if G is None else G.toarray()
            Aeq = None if Aeq is None else Aeq.toarray()
        problem = self._qpsolvers.Problem(P, qp.q, G, h, Aeq, b, lb, ub)
        return problem, (up, lo_rows, box_rows, box_cols, box_coef)

    def _duals(self, sol, rows, m: int) -> np.ndarray | None:
        up, lo_rows, box_rows, box_cols, box_coef = rows
        y = np.zeros(m)
        try:
            if self._split.eq.size:
                y[self._split.eq] = sol.y
            nu = up.size
            if nu + lo_rows.size:
                z = np.asarray(sol.z, dtype=float)
                y[up] += z[:nu]
                y[lo_rows] -= z[nu:]
            if box_rows.size:
                y[box_rows] = np.asarray(sol.z_box, dtype=float)[box_cols] / box_coef
        except (TypeError, ValueError, IndexError):
            return None
        return y

    def _solve(self) -> QPSolution:
        qp = self._qp
        if qp is None:                       # solve() checks this first
            raise ConfigurationError(f"QP backend {self.name!r}: call setup(qp) before solve()")
        t0 = time.perf_counter()
        problem, rows = self._convert(qp)
        convert_time = time.perf_counter() - t0
        initvals = None
        if self.supports_warm_start:
            if self._x0 is not None:
                initvals = self._x0
            elif self.warm_start_enabled and self._x_prev is not None:
                initvals = self._x_prev
        extras: dict[str, Any] = {"convert_time": convert_time, "solver": self.solver}
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                sol = self._qpsolvers.solve_problem(problem, self.solver, initvals=initvals,
                                                    verbose=self.verbose, **self._kwargs)
        except Exception as exc:  # solver-side failure on this problem: data, not an exception
            self._x_prev = None
            extras["reason"] = f"{type(exc).__name__}: {exc}"
            return QPSolution(status=SolveStatus.NUMERICAL_ERROR, extras=extras)
        extras["raw"] = sol.extras
        if sol.found:
            status = SolveStatus.OPTIMAL
        else:
            status, extras["reason"] = _status_from_extras(sol.extras)
        x = y = None
        if status in (SolveStatus.OPTIMAL, SolveStatus.INACCURATE) and sol.x is not None:
            x = np.asarray(sol.x, dtype=float)
            y = self._duals(sol, rows, qp.m)
            self._x_prev = x.copy()
        else:
            self._x_prev = None
        extras["qpsolvers_solve_time"] = sol.solve_time
        extras["qpsolvers_build_time"] = sol.build_time
        objective = qp.objective(x) if x is not None else float("nan")
        return QPSolution(status=status, x=x, y=y, objective=objective, iterations=_iterations(sol.extras),
                          extras=extras)
