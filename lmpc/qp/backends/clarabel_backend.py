r"""Clarabel backend: the native interior-point conic API, with data updates when allowed.

Clarabel solves :math:`\min \tfrac12 z^\top P z + q^\top z` s.t. :math:`G z + s = h,\ s \in K`.  The rows
:math:`l \le A z \le u` are split once, at setup, by :class:`~lmpc.qp.backends.base.RowSplit`:

.. math::

    \begin{bmatrix} A_{eq} \\ A_{up} \\ -A_{lo} \end{bmatrix} z + s =
    \begin{bmatrix} u_{eq} \\ u_{up} \\ -l_{lo} \end{bmatrix}, \qquad
    s \in \{0\}^{m_{eq}} \times \mathbb{R}_+^{m_{up} + m_{lo}},

(equality rows in a ``ZeroConeT``, each finite side of a two-sided row in a ``NonnegativeConeT`` row,
rows with no finite bound dropped).  ``G.data`` is a fixed signed gather of ``A.data`` (an index map
built at setup), so a value update of ``A`` is one fancy-indexing operation.  With multipliers
:math:`w \in K^*`, the lmpc dual is :math:`y_{eq} = w_{eq}`, :math:`y = w_{up} - w_{lo}` on the other rows.

Updates: with ``presolve_enable``, ``chordal_decomposition_enable`` and ``input_sparse_dropzeros`` off,
Clarabel accepts new values of ``P``, ``q``, ``A`` and ``b`` on the same pattern
(``DefaultSolver.update``); this backend then uses ``update_mode == "update"``, as reported by the
solver's ``is_data_update_allowed()`` after setup.  (With ``presolve=True`` Clarabel 0.11 still allows
updates when its presolve removed nothing — which is always the case here, since rows with infinite
bounds are dropped before Clarabel sees them.)  With ``update_mode="rebuild"``, when Clarabel does not
allow updates, or if it refuses one, the solver is rebuilt from the stored structure on each update.  If new bounds change the classification of a row
(an equality becomes an interval, a bound becomes infinite) the split is rebuilt and the solver too;
``rebuilds`` counts those.

Tolerances: ``tol_gap_abs = tol_gap_rel = tol_feas = tol`` (the "reduced" tolerances that define
``AlmostSolved`` are kept at least as loose as ``tol``).  Clarabel has no warm start.  Statuses:
Solved → OPTIMAL; AlmostSolved → INACCURATE; (Almost)PrimalInfeasible, (Almost)DualInfeasible →
INFEASIBLE; MaxIterations → MAX_ITERATIONS; MaxTime → TIME_LIMIT; NumericalError, InsufficientProgress
→ NUMERICAL_ERROR; Unsolved, CallbackTerminated → NOT_SOLVED.
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np
import scipy.sparse as sp

from ...errors import ConfigurationError
from ..problem import QPSolution, QuadraticProgram, SolveStatus
from .base import QPSolver, RowSplit, import_solver

_STATUS_BY_NAME = {
    "Solved": SolveStatus.OPTIMAL,
    "AlmostSolved": SolveStatus.INACCURATE,
    "PrimalInfeasible": SolveStatus.INFEASIBLE,
    "DualInfeasible": SolveStatus.INFEASIBLE,
    "AlmostPrimalInfeasible": SolveStatus.INFEASIBLE,
    "AlmostDualInfeasible": SolveStatus.INFEASIBLE,
    "MaxIterations": SolveStatus.MAX_ITERATIONS,
    "MaxTime": SolveStatus.TIME_LIMIT,
    "NumericalError": SolveStatus.NUMERICAL_ERROR,
    "InsufficientProgress": SolveStatus.NUMERICAL_ERROR,
    "Unsolved": SolveStatus.NOT_SOLVED,
    "CallbackTerminated": SolveStatus.NOT_SOLVED,
}


def clarabel_status(status: Any) -> SolveStatus:
    """Map a ``clarabel.SolverStatus`` (or its name) to :class:`SolveStatus`."""
    return _STATUS_BY_NAME.get(str(status).split(".")[-1], SolveStatus.NUMERICAL_ERROR)


def stacked_gather(A: sp.csc_matrix, split: RowSplit) -> tuple[sp.csc_matrix, np.ndarray, np.ndarray]:
    """Pattern of ``G = [A_eq; A_up; -A_lo]`` and the map ``G.data = sign * A.data[src]``.

    Explicit zeros of ``A`` are kept (the gather works on positions, not values).
    """
    code = sp.csc_matrix((np.arange(1, A.nnz + 1, dtype=float), A.indices, A.indptr), shape=A.shape)
    code = code.tocsr()
    G = sp.vstack([code[split.eq], code[split.up], -code[split.lo]], format="csc")
    G.sort_indices()
    src = np.abs(G.data).astype(np.int64) - 1
    sign = np.sign(G.data)
    G = sp.csc_matrix((sign * A.data[src], G.indices, G.indptr), shape=G.shape)
    return G, src, sign


class ClarabelSolver(QPSolver):
    """Clarabel through its native API (see the module docstring).

    Backend options
    ---------------
    update_mode : {"auto", "update", "rebuild"}, default "auto"
        ``auto`` uses data updates whenever Clarabel allows them.  The mode in use is the attribute
        ``update_mode`` after setup.
    presolve : bool, default False
        Clarabel's presolve; turning it on forbids data updates (every update is a rebuild).
    settings : dict, optional
        Any other ``clarabel.DefaultSettings`` field by name.
    """

    name: ClassVar[str] = "clarabel"
    options: ClassVar[dict[str, Any]] = {"update_mode": "auto", "presolve": False, "settings": None}
    supports_time_limit: ClassVar[bool] = True
    supports_warm_start: ClassVar[bool] = False

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        if self.opts["update_mode"] not in ("auto", "update", "rebuild"):
            raise ConfigurationError(
                f"update_mode must be 'auto', 'update' or 'rebuild', got {self.opts['update_mode']!r}")
        self.update_mode: str | None = None
        self.rebuilds = 0

    def _make_settings(self, clarabel):
        st = clarabel.DefaultSettings()
        st.verbose = self.verbose
        st.presolve_enable = bool(self.opts["presolve"])
        st.chordal_decomposition_enable = False
        st.input_sparse_dropzeros = False
        st.tol_gap_abs = st.tol_gap_rel = st.tol_feas = self.tol
        st.reduced_tol_gap_abs = max(st.reduced_tol_gap_abs, self.tol)
        st.reduced_tol_gap_rel = max(st.reduced_tol_gap_rel, self.tol)
        st.reduced_tol_feas = max(st.reduced_tol_feas, self.tol)
        if self.max_iter is not None:
            st.max_iter = self.max_iter
        if self.time_limit is not None:
            st.time_limit = self.time_limit
        for key, value in (self.opts["settings"] or {}).items():
            if not hasattr(st, key):
                raise ConfigurationError(f"QP backend 'clarabel': unknown Clarabel setting {key!r}")
            setattr(st, key, value)
        return st

    def _build(self, qp: QuadraticProgram) -> None:
        clarabel = self._clarabel
        self._split = RowSplit(qp.l, qp.u)
        self._G, self._src, self._sign = stacked_gather(qp.A, self._split)
        neq, nup, nlo = self._split.sizes
        cones = []
        if neq:
            cones.append(clarabel.ZeroConeT(neq))
        if nup + nlo:
            cones.append(clarabel.NonnegativeConeT(nup + nlo))
        self._cones = cones
        self._new_solver(qp)

    def _new_solver(self, qp: QuadraticProgram) -> None:
        self._G.data[:] = self._sign * qp.A.data[self._src]
        P = sp.csc_matrix((qp.P.data.copy(), qp.P.indices, qp.P.indptr), shape=qp.P.shape)
        self._solver = self._clarabel.DefaultSolver(P, qp.q, self._G, self._split.rhs(qp.l, qp.u),
                                                    self._cones, self._settings)

    def _setup(self, qp: QuadraticProgram) -> None:
        self._clarabel = import_solver("clarabel", None, self.name)
        self._settings = self._make_settings(self._clarabel)
        self._build(qp)
        allowed = bool(self._solver.is_data_update_allowed())
        mode = self.opts["update_mode"]
        if mode == "update" and not allowed:
            raise ConfigurationError("QP backend 'clarabel': data updates are not allowed with these settings")
        self.update_mode = "update" if (mode != "rebuild" and allowed) else "rebuild"

    def _update(self, qp: QuadraticProgram) -> None:
        if not self._split.same_as(qp.l, qp.u):
            self.rebuilds += 1
            self._build(qp)
        elif self.update_mode == "update":
            self._G.data[:] = self._sign * qp.A.data[self._src]
            try:
                self._solver.update(P=qp.P.data.copy(), q=qp.q, A=self._G.data,
                                    b=self._split.rhs(qp.l, qp.u))
            except Exception:   # Clarabel refused the update (e.g. presolve reduced the problem)
                self.update_mode = "rebuild"
                self.rebuilds += 1
                self._new_solver(qp)
        else:
            self._new_solver(qp)

    def _solve(self) -> QPSolution:
        qp = self._qp
        if qp is None:                       # solve() checks this first
            raise ConfigurationError(f"QP backend {self.name!r}: call setup(qp) before solve()")
        r = self._solver.solve()
        status = clarabel_status(r.status)
        x = y = None
        if status in (SolveStatus.OPTIMAL, SolveStatus.INACCURATE):
            x = np.asarray(r.x, dtype=float)
            w = np.asarray(r.z, dtype=float)
            neq, nup, _ = self._split.sizes
            y = self._split.duals_to_rows(w[:neq], w[neq:neq + nup], w[neq + nup:], qp.m)
        return QPSolution(
            status=status, x=x, y=y, objective=float(r.obj_val), iterations=int(r.iterations),
            extras={"status": str(r.status), "r_prim": float(r.r_prim), "r_dual": float(r.r_dual),
                    "clarabel_solve_time": float(r.solve_time), "update_mode": self.update_mode,
                    "rebuilds": self.rebuilds},
        )
