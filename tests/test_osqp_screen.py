"""OSQP's update screens only the matrices that changed since data that passed the screen, and still
never lets NaN/inf reach the solver (in P, A, q, after setup and after a failure)."""

from __future__ import annotations

import numpy as np
import pytest
from problems import box_qp

from lmpc.qp.backends import available_solvers, make_solver
from lmpc.qp.backends.base import QPSolver
from lmpc.qp.problem import SolveStatus

pytestmark = pytest.mark.skipif("osqp" not in available_solvers(), reason="osqp not installed")


def test_unchanged_matrices_are_not_summed_but_changes_are(monkeypatch):
    qp = box_qp()[0]
    s = make_solver("osqp", tol="high")
    s.setup(qp)
    assert s.solve().status is SolveStatus.OPTIMAL
    calls = []
    real = QPSolver._screen

    def spy(qp_, check_P=True, check_A=True):
        calls.append((check_P, check_A))
        return real(qp_, check_P, check_A)

    monkeypatch.setattr(QPSolver, "_screen", staticmethod(spy))
    s.update(qp)                                   # same values: no matrix is screened or sent
    assert calls[-1] == (False, False) and s.last_update_matrices == []
    qp.A.data[0] *= 1.5
    s.update(qp)
    assert calls[-1] == (False, True) and s.last_update_matrices == ["Ax"]
    assert s.solve().status is SolveStatus.OPTIMAL
    for label, arr in (("A.data", qp.A.data), ("P.data", qp.P.data)):
        keep = arr[0]
        arr[0] = np.nan
        s.update(qp)
        sol = s.solve()
        assert sol.status is SolveStatus.NUMERICAL_ERROR and sol.x is None
        assert f"NaN in {label}" in sol.extras["reason"]
        arr[0] = keep
        s.update(qp)
        assert s.solve().status is SolveStatus.OPTIMAL
    qp.P.data[0] = np.inf
    s.update(qp)
    sol = s.solve()
    assert sol.status is SolveStatus.NUMERICAL_ERROR and "inf in P.data" in sol.extras["reason"]


def test_same_solution_as_a_fresh_solver_along_a_sequence():
    qp = box_qp()[0]
    s = make_solver("osqp", tol="high", max_iter=50000)
    s.setup(qp)
    s.solve()
    rng = np.random.default_rng(1)
    P0, A0 = qp.P.data.copy(), qp.A.data.copy()
    for k in range(6):
        if k % 2:
            qp.A.data[:] = A0 * (1.0 + 0.1 * rng.random(A0.size))
        if k % 3 == 0:
            qp.P.data[:] = P0 * (1.0 + 0.1 * rng.random(P0.size))
        qp.q[:] = rng.normal(size=qp.n)
        s.update(qp)
        a = s.solve()
        f = make_solver("osqp", tol="high", max_iter=50000)
        f.setup(qp)
        b = f.solve()
        assert a.status is SolveStatus.OPTIMAL and b.status is SolveStatus.OPTIMAL
        np.testing.assert_allclose(a.x, b.x, atol=1e-6)
