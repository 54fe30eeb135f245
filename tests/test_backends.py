"""QP backends: known answers, agreement, the update path, warm start, statuses and errors.

Every installed backend is run through the ``backend`` fixture with per-solver tolerances; the
problems here are small and have known primal and dual solutions (duals in the OSQP convention,
``P z + q + A' y = 0`` with ``y > 0`` on an active upper bound).
"""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import scipy.sparse as sp

from lmpc.errors import ConfigurationError, DimensionError, SolverNotFound
from lmpc.qp.backends import QPSolver, available_solvers, make_solver, register_solver
from lmpc.qp.problem import QuadraticProgram, SolveStatus

INF = np.inf
INSTALLED = available_solvers()

# first-order (ADMM / splitting) solvers reach a looser accuracy than interior-point / active-set ones
_ATOL = {"osqp": 1e-5, "qpsolvers:osqp": 1e-5, "qpsolvers:scs": 1e-4}
_OPTIONS = {"osqp": {"max_iter": 20000}, "qpsolvers:osqp": {"max_iter": 20000},
            "qpsolvers:scs": {"tol": 1e-7, "max_iter": 20000}}
# solvers that need a positive definite P (fail on LPs and semidefinite P)
_NEEDS_PD = {"qpsolvers:quadprog"}
# solvers whose qpsolvers wrapper reports no status: an infeasible QP is only "not solved"
_NO_STATUS = {"qpsolvers:quadprog", "qpsolvers:daqp", "qpsolvers:highs"}


@pytest.fixture(params=INSTALLED)
def backend(request):
    """(name, factory, atol): a fresh solver of every installed backend at its accuracy."""
    name = request.param

    def factory(**kw):
        opts = {"tol": "high", **_OPTIONS.get(name, {}), **kw}
        return make_solver(name, **opts)

    return name, factory, _ATOL.get(name, 1e-6)


# --------------------------------------------------------------------------------------------------
# known-answer problems
def box_qp() -> tuple[QuadraticProgram, np.ndarray, np.ndarray]:
    """min 0.5|z|^2 - c'z s.t. -1 <= z <= 1: z = clip(c), y = c - z."""
    c = np.array([2.0, -3.0, 0.5])
    qp = QuadraticProgram(sp.eye(3, format="csc"), -c, sp.eye(3, format="csc"), -np.ones(3), np.ones(3))
    z = np.clip(c, -1, 1)
    return qp, z, c - z


def equality_qp() -> tuple[QuadraticProgram, np.ndarray, np.ndarray]:
    """min 0.5(z1^2 + 2 z2^2) s.t. z1 + z2 = 1, plus a free row: z = (2/3, 1/3), y = (-2/3, 0)."""
    P = sp.diags([1.0, 2.0], format="csc")
    A = sp.csc_matrix(np.array([[1.0, 1.0], [1.0, -1.0]]))
    qp = QuadraticProgram(P, np.zeros(2), A, np.array([1.0, -INF]), np.array([1.0, INF]))
    return qp, np.array([2 / 3, 1 / 3]), np.array([-2 / 3, 0.0])


def lp_epigraph() -> tuple[QuadraticProgram, np.ndarray, np.ndarray]:
    """min t s.t. t >= |z - 2|, 0 <= z <= 1 (variables (z, t), P = 0): z = 1, t = 1.

    Rows: t - z >= -2, t + z >= 2, 0 <= z <= 1.  KKT: y = (0, -1, 1).
    """
    P = sp.csc_matrix((2, 2))
    A = sp.csc_matrix(np.array([[-1.0, 1.0], [1.0, 1.0], [1.0, 0.0]]))
    qp = QuadraticProgram(P, np.array([0.0, 1.0]), A, np.array([-2.0, 2.0, 0.0]), np.array([INF, INF, 1.0]))
    return qp, np.array([1.0, 1.0]), np.array([0.0, -1.0, 1.0])


def infeasible_qp() -> QuadraticProgram:
    """z <= 0 and z >= 1."""
    A = sp.csc_matrix(np.array([[1.0], [1.0]]))
    return QuadraticProgram(sp.eye(1, format="csc"), np.zeros(1), A, np.array([-INF, 1.0]), np.array([0.0, INF]))


def random_qp(n: int = 12, m: int = 18, seed: int = 0, density: float = 0.3) -> QuadraticProgram:
    """A strictly convex QP with a fixed pattern holding explicit zeros, equality and two-sided rows."""
    rng = np.random.default_rng(seed)
    M = sp.random(n, n, density=density, random_state=seed, format="csc")
    P = sp.triu(M @ M.T + sp.eye(n), format="csc")
    A = sp.random(m, n, density=density, random_state=seed + 1, format="csc") + sp.eye(m, n, format="csc")
    A = sp.csc_matrix(A)
    # explicit zeros in the pattern (P kept diagonally dominant, hence positive definite)
    col = np.repeat(np.arange(n), np.diff(P.indptr))
    off = np.flatnonzero(P.indices != col)
    P.data[off[::3]] = 0.0
    _make_diagonally_dominant(P)
    A.data[1::4] = 0.0
    z0 = rng.standard_normal(n)
    Az = A @ z0
    l = Az - rng.uniform(0.1, 1.0, m)
    u = Az + rng.uniform(0.1, 1.0, m)
    l[:2] = u[:2] = Az[:2]             # two equality rows
    l[2], u[3] = -INF, INF              # one-sided rows
    q = rng.standard_normal(n) * 3
    return QuadraticProgram(P, q, A, l, u)


def _make_diagonally_dominant(P: sp.csc_matrix) -> None:
    """Set the diagonal of the upper-triangular P to 1 + the absolute row sums of the full matrix."""
    n = P.shape[0]
    col = np.repeat(np.arange(n), np.diff(P.indptr))
    diag = P.indices == col
    full = P.copy()
    full.data[diag] = 0.0
    full = abs(full) + abs(full).T
    P.data[diag] = 1.0 + np.asarray(full.sum(axis=1)).ravel()[col[diag]]


def reference(qp: QuadraticProgram) -> np.ndarray:
    s = make_solver("clarabel", tol="high")
    s.setup(qp)
    sol = s.solve()
    assert sol.status is SolveStatus.OPTIMAL
    return sol.x


def kkt_residual(qp: QuadraticProgram, x: np.ndarray, y: np.ndarray) -> float:
    return float(np.max(np.abs(qp.P_full() @ x + qp.q + qp.A.T @ y)))


# --------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("problem", [box_qp, equality_qp, lp_epigraph])
def test_known_answers(backend, problem):
    name, factory, atol = backend
    if problem is lp_epigraph and name in _NEEDS_PD:
        pytest.skip(f"{name} needs a positive definite P")
    qp, x_star, y_star = problem()
    solver = factory()
    solver.setup(qp)
    sol = solver.solve()
    assert sol.status is SolveStatus.OPTIMAL, sol.extras
    assert sol.ok and sol.backend == solver.name
    np.testing.assert_allclose(sol.x, x_star, atol=10 * atol)
    np.testing.assert_allclose(sol.objective, qp.objective(x_star), atol=10 * atol)
    assert sol.y is not None
    np.testing.assert_allclose(sol.y, y_star, atol=100 * atol)
    assert sol.solve_time > 0 and sol.setup_time >= 0


def test_infeasible_gives_status_and_no_solution(backend):
    name, factory, _ = backend
    solver = factory()
    solver.setup(infeasible_qp())
    sol = solver.solve()
    expected = {SolveStatus.INFEASIBLE}
    if name in _NO_STATUS:
        expected.add(SolveStatus.NUMERICAL_ERROR)
    assert sol.status in expected, (sol.status, sol.extras)
    assert sol.x is None and sol.y is None and not sol.ok and np.isnan(sol.objective)


def test_all_backends_agree_on_random_qp(backend):
    name, factory, atol = backend
    qp = random_qp(seed=3)
    x_ref = reference(qp)
    solver = factory()
    solver.setup(qp)
    sol = solver.solve()
    assert sol.status is SolveStatus.OPTIMAL, sol.extras
    np.testing.assert_allclose(sol.x, x_ref, atol=20 * atol)
    assert qp.max_violation(sol.x) < 20 * atol
    if sol.y is not None:
        assert kkt_residual(qp, sol.x, sol.y) < 100 * atol


def _perturb(qp: QuadraticProgram, seed: int) -> QuadraticProgram:
    """New values on the same pattern (explicit zeros may become nonzero and vice versa)."""
    rng = np.random.default_rng(seed)
    new = qp.copy()
    new.P.data[:] = 0.5 * rng.standard_normal(qp.P.nnz)
    _make_diagonally_dominant(new.P)
    new.A.data[:] = qp.A.data + 0.3 * rng.standard_normal(qp.A.nnz)
    new.A.data[::7] = 0.0
    new.q[:] = qp.q + rng.standard_normal(qp.n)
    z0 = rng.standard_normal(qp.n) * 0.1
    Az = new.A @ z0
    finite_l, finite_u = np.isfinite(qp.l), np.isfinite(qp.u)
    eq = finite_l & finite_u & (qp.l == qp.u)
    new.l[finite_l] = (Az - rng.uniform(0.2, 1.0, qp.m))[finite_l]
    new.u[finite_u] = (Az + rng.uniform(0.2, 1.0, qp.m))[finite_u]
    new.l[eq] = new.u[eq] = Az[eq]
    return new


def test_updated_solve_equals_fresh_solve(backend):
    name, factory, atol = backend
    qp = random_qp(seed=5)
    solver = factory()
    solver.setup(qp)
    assert solver.solve().status is SolveStatus.OPTIMAL
    for seed in (11, 12):
        new = _perturb(qp, seed)
        solver.update(new)
        upd = solver.solve()
        fresh_solver = factory()
        fresh_solver.setup(new)
        fresh = fresh_solver.solve()
        assert upd.status is SolveStatus.OPTIMAL and fresh.status is SolveStatus.OPTIMAL
        np.testing.assert_allclose(upd.x, fresh.x, atol=20 * atol)
        np.testing.assert_allclose(upd.x, reference(new), atol=20 * atol)


def test_in_place_update_of_the_setup_program(backend):
    """The transcription writes into the arrays given to setup and calls update() without argument."""
    name, factory, atol = backend
    qp, _, _ = box_qp()
    P0, A0 = qp.P.data, qp.A.data
    solver = factory()
    solver.setup(qp)
    solver.solve()
    for step in range(3):                     # repeated in-place writes must all reach the solver
        qp.q[:] = [-0.5, 0.25, -4.0 + step]
        qp.P.data[:] = 2.0 + step
        qp.A.data[:] = 1.0 + step             # -1 <= (1 + step) z <= 1
        solver.update()
        sol = solver.solve()
        np.testing.assert_allclose(sol.x, np.clip(-qp.q / (2.0 + step), -1 / (1 + step), 1 / (1 + step)),
                                   atol=10 * atol)
    assert qp.P.data is P0 and qp.A.data is A0    # the backend never rebinds the caller's arrays


def test_pattern_change_is_rejected(backend):
    _, factory, _ = backend
    qp = random_qp(seed=1)
    solver = factory()
    solver.setup(qp)
    other = qp.copy()
    other.A = sp.csc_matrix(other.A.toarray())   # explicit zeros dropped: another pattern
    with pytest.raises(ConfigurationError, match="pattern of A"):
        solver.update(other)
    grown = qp.copy()
    grown.P = sp.triu(grown.P + sp.eye(qp.n) + sp.eye(qp.n, k=qp.n - 1), format="csc")   # one entry more
    with pytest.raises(ConfigurationError, match="pattern of P"):
        solver.update(grown)
    bad = qp.copy()
    bad.q = np.zeros(qp.n + 1)
    with pytest.raises(DimensionError):
        solver.update(bad)


def test_max_iterations_gives_no_garbage():
    for name, opts in [("osqp", {"max_iter": 3}), ("clarabel", {"max_iter": 2}),
                       ("qpsolvers:piqp", {"max_iter": 2}), ("qpsolvers:proxqp", {"max_iter": 2}),
                       ("cvxpy", {"max_iter": 2})]:
        if name not in INSTALLED:
            continue
        solver = make_solver(name, tol="high", **opts)
        solver.setup(random_qp(seed=2))
        sol = solver.solve()
        assert sol.status is SolveStatus.MAX_ITERATIONS, (name, sol.status, sol.extras)
        assert sol.x is None and sol.y is None, name


def test_bad_data_never_reaches_the_solver(backend):
    _, factory, _ = backend
    qp, _, _ = box_qp()
    solver = factory()
    solver.setup(qp)
    qp.q[0] = np.nan
    solver.update()
    sol = solver.solve()
    assert sol.status is SolveStatus.NUMERICAL_ERROR and sol.x is None and "NaN" in sol.extras["reason"]
    qp.q[0] = 0.0
    qp.l[1], qp.u[1] = 1.0, 0.0
    solver.update()
    sol = solver.solve()
    assert sol.status is SolveStatus.INFEASIBLE and sol.x is None
    qp.l[1], qp.u[1] = -1.0, 1.0
    solver.update()
    assert solver.solve().status is SolveStatus.OPTIMAL


# --------------------------------------------------------------------------------------------------
# OSQP specifics
def _sequence(n_steps: int = 8):
    """A slowly drifting sequence of QPs on one pattern (a closed loop in miniature)."""
    qp = random_qp(n=30, m=45, seed=7)
    rng = np.random.default_rng(8)
    q0 = qp.q.copy()
    for k in range(n_steps):
        qp.q[:] = q0 + 0.02 * k * rng.standard_normal(qp.n)
        yield qp


def test_osqp_warm_start_reduces_iterations():
    iters = {}
    for warm in (True, False):
        solver = make_solver("osqp", tol="mid", warm_start=warm)
        total = 0
        for k, qp in enumerate(_sequence()):
            solver.load(qp)
            sol = solver.solve()
            assert sol.status is SolveStatus.OPTIMAL
            total += sol.iterations if k else 0
        iters[warm] = total
    assert iters[True] < 0.7 * iters[False], iters


def test_osqp_explicit_warm_start_from_the_solution():
    qp = random_qp(n=30, m=45, seed=7)
    cold = make_solver("osqp", tol="mid", warm_start=False)
    cold.setup(qp)
    first = cold.solve()
    again = cold.solve()
    assert again.iterations >= first.iterations * 0.5    # cold: starts over from zero
    cold.warm_start(x=first.x, y=first.y)
    hot = cold.solve()
    assert hot.status is SolveStatus.OPTIMAL and hot.iterations < again.iterations
    with pytest.raises(DimensionError):
        cold.warm_start(x=np.zeros(3))


def test_osqp_skips_unchanged_matrices():
    qp = random_qp(seed=4)
    solver = make_solver("osqp")
    solver.setup(qp)
    qp.q[:] += 1.0
    solver.update()
    assert solver.last_update_matrices == []
    qp.A.data[:] *= 1.01
    solver.update()
    assert solver.last_update_matrices == ["Ax"]


def test_osqp_time_limit_status():
    n = 1500
    rng = np.random.default_rng(0)
    M = sp.random(n, n, density=0.01, random_state=0, format="csc")
    P = sp.triu(M @ M.T + 1e-2 * sp.eye(n), format="csc")
    A = sp.vstack([sp.random(n, n, density=0.01, random_state=1), sp.eye(n)], format="csc")
    qp = QuadraticProgram(P, rng.standard_normal(n), A, -np.ones(2 * n) * 0.1, np.ones(2 * n) * 0.1)
    solver = make_solver("osqp", tol="high", time_limit=1e-5, max_iter=100000)
    solver.setup(qp)
    sol = solver.solve()
    assert sol.status is SolveStatus.TIME_LIMIT, sol.extras
    assert sol.x is None and sol.y is None


@pytest.mark.parametrize("status_val, expected", [
    (1, SolveStatus.OPTIMAL), (2, SolveStatus.INACCURATE), (3, SolveStatus.INFEASIBLE),
    (4, SolveStatus.INFEASIBLE), (5, SolveStatus.INFEASIBLE), (6, SolveStatus.INFEASIBLE),
    (7, SolveStatus.MAX_ITERATIONS), (8, SolveStatus.TIME_LIMIT), (9, SolveStatus.NUMERICAL_ERROR),
    (10, SolveStatus.NOT_SOLVED), (11, SolveStatus.NOT_SOLVED), (99, SolveStatus.NUMERICAL_ERROR),
])
def test_osqp_status_map(status_val, expected):
    from lmpc.qp.backends.osqp_backend import osqp_status

    assert osqp_status(status_val) is expected


def test_osqp_status_map_matches_installed_osqp():
    osqp = pytest.importorskip("osqp")
    from lmpc.qp.backends.osqp_backend import osqp_status

    assert osqp_status(osqp.SolverStatus.OSQP_SOLVED_INACCURATE) is SolveStatus.INACCURATE
    assert osqp_status(osqp.SolverStatus.OSQP_TIME_LIMIT_REACHED) is SolveStatus.TIME_LIMIT
    assert osqp_status(osqp.SolverStatus.OSQP_NON_CVX) is SolveStatus.NUMERICAL_ERROR


def test_inaccurate_is_flagged_not_optimal():
    """An inaccurate result keeps x but is never reported as OPTIMAL (sol.ok is False)."""

    class Fake(QPSolver):
        name = "fake"

        def _setup(self, qp):
            pass

        def _update(self, qp):
            pass

        def _solve(self):
            from lmpc.qp.problem import QPSolution

            return QPSolution(SolveStatus.INACCURATE, x=np.ones(self._qp.n), y=np.zeros(self._qp.m))

    qp, _, _ = box_qp()
    s = Fake()
    s.setup(qp)
    sol = s.solve()
    assert sol.status is SolveStatus.INACCURATE and sol.x is not None and not sol.ok


def test_nan_in_returned_x_is_numerical_error():
    class Fake(QPSolver):
        name = "fake"

        def _setup(self, qp):
            pass

        def _update(self, qp):
            pass

        def _solve(self):
            from lmpc.qp.problem import QPSolution

            return QPSolution(SolveStatus.OPTIMAL, x=np.array([np.nan, 0.0, 0.0]), y=np.zeros(3))

    qp, _, _ = box_qp()
    s = Fake()
    s.setup(qp)
    sol = s.solve()
    assert sol.status is SolveStatus.NUMERICAL_ERROR and sol.x is None and sol.y is None


# --------------------------------------------------------------------------------------------------
# Clarabel specifics
def test_clarabel_uses_data_updates_with_presolve_off():
    solver = make_solver("clarabel")
    solver.setup(random_qp())
    assert solver.update_mode == "update"
    rebuild = make_solver("clarabel", update_mode="rebuild")
    rebuild.setup(random_qp())
    assert rebuild.update_mode == "rebuild"
    with pytest.raises(ConfigurationError, match="update_mode"):
        make_solver("clarabel", update_mode="sometimes")


@pytest.mark.parametrize("opts", [{}, {"presolve": True}, {"update_mode": "rebuild"}])
def test_clarabel_update_modes_agree(opts):
    qp = random_qp(seed=9)
    solver = make_solver("clarabel", tol="high", **opts)
    solver.setup(qp)
    solver.solve()
    new = _perturb(qp, 21)
    solver.update(new)
    np.testing.assert_allclose(solver.solve().x, reference(new), atol=1e-7)


def test_clarabel_row_classification_change_rebuilds():
    qp, _, _ = box_qp()
    solver = make_solver("clarabel", tol="high")
    solver.setup(qp)
    qp.u[0] = INF                     # upper bound of z0 dropped: z0 = 2 now
    qp.l[2] = qp.u[2] = 0.25          # interval becomes an equality
    solver.update()
    sol = solver.solve()
    assert solver.rebuilds == 1
    np.testing.assert_allclose(sol.x, [2.0, -1.0, 0.25], atol=1e-7)
    np.testing.assert_allclose(sol.y, [0.0, -2.0, 0.25], atol=1e-6)


def test_clarabel_status_map():
    from lmpc.qp.backends.clarabel_backend import clarabel_status

    clarabel = pytest.importorskip("clarabel")
    assert clarabel_status(clarabel.SolverStatus.Solved) is SolveStatus.OPTIMAL
    assert clarabel_status(clarabel.SolverStatus.AlmostSolved) is SolveStatus.INACCURATE
    assert clarabel_status(clarabel.SolverStatus.MaxTime) is SolveStatus.TIME_LIMIT
    assert clarabel_status(clarabel.SolverStatus.InsufficientProgress) is SolveStatus.NUMERICAL_ERROR
    assert clarabel_status(clarabel.SolverStatus.AlmostPrimalInfeasible) is SolveStatus.INFEASIBLE


# --------------------------------------------------------------------------------------------------
# cvxpy and qpsolvers specifics
@pytest.mark.skipif("cvxpy" not in INSTALLED, reason="cvxpy not installed")
def test_cvxpy_parameter_update_does_not_rebuild():
    qp = random_qp(seed=6)
    solver = make_solver("cvxpy", tol="high")
    solver.setup(qp)
    solver.solve()
    new = _perturb(qp, 31)
    solver.update(new)
    sol = solver.solve()
    assert solver.p_mode == "parameter" and solver.rebuilds == 0
    np.testing.assert_allclose(sol.x, reference(new), atol=1e-6)


@pytest.mark.skipif("cvxpy" not in INSTALLED, reason="cvxpy not installed")
def test_cvxpy_named_solver():
    qp, x_star, _ = box_qp()
    solver = make_solver("cvxpy:OSQP", tol="high", max_iter=20000)
    assert solver.name == "cvxpy:OSQP"
    solver.setup(qp)
    np.testing.assert_allclose(solver.solve().x, x_star, atol=1e-5)


@pytest.mark.skipif("qpsolvers:proxqp" not in INSTALLED, reason="proxqp not installed")
def test_qpsolvers_box_rows_and_general_rows_give_the_same_duals():
    qp, x_star, y_star = box_qp()
    for use_box in (True, False):
        solver = make_solver("qpsolvers:proxqp", tol="high", use_box=use_box)
        solver.setup(qp)
        sol = solver.solve()
        np.testing.assert_allclose(sol.y, y_star, atol=1e-6)
    # a negative coefficient on a single-variable row: -1 <= -z <= 1
    qp.A.data[:] = -1.0
    solver.update()
    sol = solver.solve()
    np.testing.assert_allclose(sol.x, x_star, atol=1e-6)
    np.testing.assert_allclose(sol.y, -y_star, atol=1e-6)


# --------------------------------------------------------------------------------------------------
# registry and errors
def test_registry_lists_installed_and_rejects_unknown_names():
    assert {"osqp", "clarabel"} <= set(INSTALLED)
    import qpsolvers

    assert {f"qpsolvers:{s}" for s in qpsolvers.available_solvers} <= set(INSTALLED)
    with pytest.raises(ConfigurationError, match="known solvers") as info:
        make_solver("gurobi-ish")
    assert "osqp" in str(info.value) and "qpsolvers:<name>" in str(info.value)


@pytest.mark.parametrize("name", ["osqp", "clarabel", "qpsolvers:daqp", "cvxpy"])
def test_unknown_option_is_rejected(name):
    if name not in INSTALLED:
        pytest.skip(f"{name} not installed")
    with pytest.raises(ConfigurationError, match="unknown option.*'foo'"):
        make_solver(name, foo=1)
    with pytest.raises(ConfigurationError, match="tolerance preset"):
        make_solver(name, tol="medium")


def test_time_limit_rejected_where_unsupported():
    if "qpsolvers:quadprog" in INSTALLED:
        with pytest.raises(ConfigurationError, match="no time limit"):
            make_solver("qpsolvers:quadprog", time_limit=0.1)
    with pytest.raises(ConfigurationError, match="time_limit"):
        make_solver("osqp", time_limit=-1.0)


def test_tolerance_presets_reach_the_solver():
    assert make_solver("osqp", tol="low").tol == 1e-3
    assert make_solver("clarabel", tol="high").tol == 1e-9
    assert make_solver("osqp", tol=1e-5).tol == 1e-5


def test_register_user_solver():
    from lmpc.qp.backends import _USER
    from lmpc.qp.backends.osqp_backend import OSQPSolver

    register_solver("my-osqp", lambda **kw: OSQPSolver(**{"polish": True, **kw}))
    try:
        assert "my-osqp" in available_solvers()
        solver = make_solver("my-osqp", tol="mid")
        qp, x_star, _ = box_qp()
        solver.setup(qp)
        np.testing.assert_allclose(solver.solve().x, x_star, atol=1e-6)
        with pytest.raises(ConfigurationError, match="already registered"):
            register_solver("my-osqp", OSQPSolver)
        with pytest.raises(ConfigurationError, match="reserved"):
            register_solver("osqp", OSQPSolver)
    finally:
        _USER.pop("my-osqp", None)


@pytest.mark.parametrize("name, module, extra", [
    ("cvxpy", "cvxpy", "[cvxpy]"), ("qpsolvers:daqp", "qpsolvers", "[solvers]"),
    ("osqp", "osqp", "pip install osqp, a core dependency"), ("clarabel", "clarabel", "pip install clarabel, a core"),
])
def test_missing_solver_names_the_extra(monkeypatch, name, module, extra):
    monkeypatch.setitem(sys.modules, module, None)    # makes `import module` raise ImportError
    with pytest.raises(SolverNotFound, match=extra.replace("[", r"\[").replace("]", r"\]")):
        solver = make_solver(name)
        solver.setup(box_qp()[0])
    assert issubclass(SolverNotFound, ImportError)


def test_missing_qpsolvers_solver():
    with pytest.raises(SolverNotFound, match="not installed"):
        make_solver("qpsolvers:not-a-solver")


def test_solve_before_setup_is_an_error():
    solver = make_solver("osqp")
    with pytest.raises(ConfigurationError, match="setup"):
        solver.solve()
    with pytest.raises(ConfigurationError, match="setup"):
        solver.update(box_qp()[0])


def test_import_of_backends_is_light():
    code = (
        "import sys, lmpc, lmpc.qp, lmpc.qp.backends, lmpc.qp.backends.base\n"
        "from lmpc.qp.backends import make_solver\n"
        "s = make_solver('osqp')\n"      # building a backend object does not import the solver yet
        "heavy = [m for m in ('osqp', 'clarabel', 'qpsolvers', 'cvxpy') if m in sys.modules]\n"
        "print(','.join(heavy))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""
