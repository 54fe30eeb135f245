r"""OSQP backend: one persistent ADMM workspace, value updates, primal-dual warm start.

OSQP solves the program in exactly the form lmpc stores it,
:math:`\min \tfrac12 z^\top P z + q^\top z` s.t. :math:`l \le A z \le u` with ``P`` upper triangular
CSC, so no conversion is needed: :meth:`OSQPSolver.setup` creates the workspace (and factors the KKT
matrix) once, and :meth:`OSQPSolver.update` passes only values — ``q``, ``l``, ``u`` every time, and
``P.data`` / ``A.data`` only when they changed since the last call (an unchanged ``P`` and ``A`` then
avoid the refactorization).  Infinite bounds are passed as OSQP's :math:`\pm 10^{30}`.

Tolerances: ``eps_abs = eps_rel = tol``.  The dual ``y`` is OSQP's own and already in the lmpc
convention.  Statuses map as follows:

=====================================  =====================
OSQP                                   lmpc ``SolveStatus``
=====================================  =====================
solved                                 OPTIMAL
solved inaccurate                      INACCURATE
primal / dual infeasible (inaccurate)  INFEASIBLE
maximum iterations reached             MAX_ITERATIONS
run time limit reached                 TIME_LIMIT
problem non convex                     NUMERICAL_ERROR
interrupted (SIGINT), unsolved         NOT_SOLVED
=====================================  =====================

Warm start: OSQP starts each solve from the previous primal-dual iterate.  After a solve that did not
end optimal or inaccurate the iterate is reset to zero, so a diverged or infeasible step does not
poison the next one; ``warm_start=False`` resets it before every solve.
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np

from ...errors import ConfigurationError
from ..problem import QPSolution, QuadraticProgram, SolveStatus
from .base import QPSolver, import_solver

_OSQP_INF = 1e30

# OSQP 1.x status_val -> SolveStatus
_STATUS = {
    1: SolveStatus.OPTIMAL,            # OSQP_SOLVED
    2: SolveStatus.INACCURATE,         # OSQP_SOLVED_INACCURATE
    3: SolveStatus.INFEASIBLE,         # OSQP_PRIMAL_INFEASIBLE
    4: SolveStatus.INFEASIBLE,         # OSQP_PRIMAL_INFEASIBLE_INACCURATE
    5: SolveStatus.INFEASIBLE,         # OSQP_DUAL_INFEASIBLE
    6: SolveStatus.INFEASIBLE,         # OSQP_DUAL_INFEASIBLE_INACCURATE
    7: SolveStatus.MAX_ITERATIONS,     # OSQP_MAX_ITER_REACHED
    8: SolveStatus.TIME_LIMIT,         # OSQP_TIME_LIMIT_REACHED
    9: SolveStatus.NUMERICAL_ERROR,    # OSQP_NON_CVX
    10: SolveStatus.NOT_SOLVED,        # OSQP_SIGINT
    11: SolveStatus.NOT_SOLVED,        # OSQP_UNSOLVED
}


def osqp_status(status_val: int) -> SolveStatus:
    """Map an OSQP 1.x ``info.status_val`` to :class:`SolveStatus` (unknown codes: NUMERICAL_ERROR)."""
    return _STATUS.get(int(status_val), SolveStatus.NUMERICAL_ERROR)


class OSQPSolver(QPSolver):
    """OSQP through one persistent workspace (see the module docstring).

    Backend options
    ---------------
    polish : bool, default False
        Solution polishing (an extra active-set refinement; costs a factorization).
    rho, sigma, alpha : float, optional
        ADMM step size, regularization and relaxation (OSQP defaults 0.1, 1e-6, 1.6).
    adaptive_rho : bool, default True
        (OSQP 1.x adapts every ``adaptive_rho_interval`` = 50 iterations; pass it through ``settings``.)
    scaling : int, default 3
        Ruiz equilibration iterations (0 turns scaling off; OSQP's own default is 10).
    check_termination : int, default 10
        Check the stopping criteria every that many iterations (OSQP's own default is 25).
    settings : dict, optional
        Any other OSQP setting by its OSQP name, passed through unchanged.

    Closed-loop defaults
    --------------------
    The defaults are chosen for sequences of warm-started QPs with a fixed pattern, as produced by
    :class:`~lmpc.qp.transcription.SparseTranscription` (measured on the EMPC- and airpath-sized
    problems of ``bench/qp.py``):

    * ``scaling=3``: every update of ``P.data``/``A.data`` re-runs OSQP's equilibration before the KKT
      refactorization; the transcription already works in normalized units, and 3 passes gave the
      same iteration counts as 10 at about half the matrix-update cost (EMPC 35 -> 19 µs, airpath
      130 -> 72 µs).  Use ``scaling=10`` for badly scaled programs of your own.
    * ``check_termination=10``: a warm-started solve often converges in 10-20 iterations; checking
      only every 25 iterations forces at least 25 (EMPC at tol 1e-3: 25 -> 10 iterations).  Each
      check costs about one iteration, so checking every 5 is not better at tight tolerances.
    * ``polish=False`` (polishing costs a factorization), ``warm_starting=True``, ``adaptive_rho``
      with OSQP's interval, and OSQP's duality-gap check (``check_dualgap``) left on: the tolerance
      presets keep their meaning (``eps_abs = eps_rel = tol``).
    * Only the matrices whose values changed are sent to OSQP (each matrix update costs a
      refactorization); with a constant Hessian ``P`` is never sent after setup.
    """

    name: ClassVar[str] = "osqp"
    options: ClassVar[dict[str, Any]] = {
        "polish": False, "rho": None, "sigma": None, "alpha": None, "adaptive_rho": True,
        "scaling": 3, "check_termination": 10, "settings": None,
    }
    supports_time_limit: ClassVar[bool] = True
    supports_warm_start: ClassVar[bool] = True
    supports_refine: ClassVar[bool] = True
    _owns_solution: ClassVar[bool] = True      # OSQP hands out fresh copies of x and y

    def _settings(self) -> dict[str, Any]:
        o = self.opts
        s: dict[str, Any] = {
            "eps_abs": self.tol, "eps_rel": self.tol, "verbose": self.verbose,
            "polishing": bool(o["polish"]), "adaptive_rho": bool(o["adaptive_rho"]),
            "scaling": int(o["scaling"]), "warm_starting": True,
        }
        if self.max_iter is not None:
            s["max_iter"] = self.max_iter
        if self.time_limit is not None:
            s["time_limit"] = self.time_limit
        for key in ("rho", "sigma", "alpha", "check_termination"):
            if o[key] is not None:
                s[key] = o[key]
        s.update(o["settings"] or {})
        return s

    def _setup(self, qp: QuadraticProgram) -> None:
        osqp = import_solver("osqp", None, self.name)
        from ...errors import ConfigurationError

        self._solver = osqp.OSQP()
        try:
            # copies: osqp.OSQP keeps the matrices it was given and rebinds their .data on update(),
            # which must never alias the caller's program
            self._solver.setup(qp.P.copy(), qp.q.copy(), qp.A.copy(), np.clip(qp.l, -_OSQP_INF, _OSQP_INF),
                               np.clip(qp.u, -_OSQP_INF, _OSQP_INF), **self._settings())
        except ValueError as exc:   # unknown OSQP setting passed through `settings`
            raise ConfigurationError(f"QP backend 'osqp': {exc}") from exc
        self._Px = qp.P.data.copy()
        self._Ax = qp.A.data.copy()
        self._lb = np.empty(qp.m)
        self._ub = np.empty(qp.m)
        self._neq_P = np.empty(self._Px.size, dtype=bool)
        self._neq_A = np.empty(self._Ax.size, dtype=bool)
        self._reset_next = False
        self._pending: tuple[bool, bool] | None = None     # (P changed, A changed) of the screened update
        self.last_update_matrices: list[str] = []
        # low-overhead path: the compiled workspace of osqp-python 1.x behind osqp.OSQP (its
        # update_data_vec / update_data_mat / solve / info / solution), skipping the Python wrapper's
        # copies, its derivative cache and the per-solve namespace of every info field
        ext = getattr(self._solver, "_solver", None)
        self._ext = ext if all(hasattr(ext, a) for a in ("update_data_vec", "update_data_mat", "solve",
                                                            "info", "solution")) else None

    def _set_tolerance(self, tol: float) -> None:
        self.tol = tol
        if not self._needs_setup:
            self._solver.update_settings(eps_abs=tol, eps_rel=tol)

    @staticmethod
    def _changed(new: np.ndarray, old: np.ndarray, buf: np.ndarray) -> bool:
        if new.shape != old.shape:   # pragma: no cover - the pattern check runs first
            return True
        np.not_equal(new, old, out=buf)
        return bool(buf.any())

    def _screen_for_update(self, qp: QuadraticProgram):
        """Screen only the matrices that changed since the values last sent to OSQP.

        ``P.data``/``A.data`` are compared once with the values last sent (which passed the screen); the
        result is kept for :meth:`_update`.
        """
        self._pending = None
        if self._needs_setup or getattr(self, "_Px", None) is None:
            return self._screen(qp)
        cP = self._changed(qp.P.data, self._Px, self._neq_P)       # NaN never compares equal: screened
        cA = self._changed(qp.A.data, self._Ax, self._neq_A)
        self._pending = (cP, cA)
        return self._screen(qp, cP, cA)

    def _update(self, qp: QuadraticProgram) -> None:
        # infinite bounds become +-OSQP_INFTY, written into preallocated buffers
        lb, ub = self._lb, self._ub
        np.maximum(qp.l, -_OSQP_INF, out=lb)
        np.minimum(qp.u, _OSQP_INF, out=ub)
        # only the matrices whose values changed are sent: each matrix update re-equilibrates (scaling)
        # and refactors the KKT system, the dominant cost of an update
        pending, self._pending = self._pending, None
        cP, cA = pending if pending is not None else (self._changed(qp.P.data, self._Px, self._neq_P),
                                                      self._changed(qp.A.data, self._Ax, self._neq_A))
        Px = Ax = None
        if cP:
            self._Px[:] = qp.P.data
            Px = self._Px
        if cA:
            self._Ax[:] = qp.A.data
            Ax = self._Ax
        ext = self._ext
        if ext is not None:
            ext.update_data_vec(qp.q, lb, ub)
            if Px is not None or Ax is not None:
                ext.update_data_mat(Px, None, Ax, None)
        else:
            kwargs: dict[str, Any] = {"q": qp.q, "l": lb, "u": ub}
            if Px is not None:
                kwargs["Px"] = Px
            if Ax is not None:
                kwargs["Ax"] = Ax
            self._solver.update(**kwargs)
        self.last_update_matrices = [k for k, v in (("Px", Px), ("Ax", Ax)) if v is not None]

    def _solve(self) -> QPSolution:
        qp = self._qp
        if qp is None:                       # solve() checks this first
            raise ConfigurationError(f"QP backend {self.name!r}: call setup(qp) before solve()")
        if self._x0 is not None or self._y0 is not None:
            if not self.warm_start_enabled or self._reset_next:
                x0 = self._x0 if self._x0 is not None else np.zeros(qp.n)
                y0 = self._y0 if self._y0 is not None else np.zeros(qp.m)
                self._solver.warm_start(x=x0, y=y0)
            else:
                self._solver.warm_start(x=self._x0, y=self._y0)
        elif not self.warm_start_enabled or self._reset_next:
            self._solver.warm_start(x=np.zeros(qp.n), y=np.zeros(qp.m))
        ext = self._ext
        if ext is not None:
            ext.solve()
            info = ext.info
            solution = ext.solution
            x, y = solution.x, solution.y          # fresh arrays (copied out of the workspace)
            status_val = int(info.status_val)
            obj = float("nan") if status_val == 9 else float(info.obj_val)   # OSQP_NON_CVX, as osqp.OSQP
        else:
            res = self._solver.solve(raise_error=False)
            info, x, y = res.info, res.x, res.y
            status_val = int(info.status_val)
            obj = float(info.obj_val)
        status = osqp_status(status_val)
        self._reset_next = status not in (SolveStatus.OPTIMAL, SolveStatus.INACCURATE)
        return QPSolution(
            status=status, x=x, y=y, objective=obj, iterations=int(info.iter),
            extras={
                "status": info.status, "status_val": status_val,
                "status_polish": int(info.status_polish), "prim_res": float(info.prim_res),
                "dual_res": float(info.dual_res), "rho_estimate": float(info.rho_estimate),
                "osqp_solve_time": float(info.solve_time), "osqp_update_time": float(info.update_time),
                "osqp_polish_time": float(info.polish_time),
            },
        )
