"""Sparse and condensed transcription: known answers, fixed pattern, update == fresh, sparse == condensed,
QP of a linear model == IPOPT, successive linearization converging to IPOPT, layout read-back."""

from __future__ import annotations

import numpy as np
import pytest
from problems import (
    box_qp,
    double_integrator,
    double_integrator_unconstrained_solution,
    solve_reference,
    tanh_network_ocp,
)

from lmpc.errors import ConfigurationError
from lmpc.linearize import linearize, shift
from lmpc.models import LinearModel
from lmpc.nmpc import NMPC
from lmpc.ocp import OCP, Affine, Param
from lmpc.qp.backends import available_solvers, make_solver
from lmpc.qp.condensed import CondensedTranscription, condense
from lmpc.qp.problem import SolveStatus
from lmpc.qp.transcription import SparseTranscription

RNG = np.random.default_rng(11)


def rich_linear_ocp(form: str = "positional", N: int = 6):
    """A linear model with every kind of term: output tracking, l1, soft and hard bounds, rates."""
    A = np.array([[0.95, 0.1], [-0.05, 0.9]])
    B = np.array([[0.0, 0.1], [0.3, 0.05]])
    E = np.array([[0.05], [0.02]])
    C = np.array([[1.0, 0.5]])
    model = LinearModel(A, B, E=E, c=[0.02, -0.01], C=C, D=np.array([[0.1, 0.0]]))
    ocp = OCP(model, N, 0.1, form=form)
    ocp.add_tracking("y", 4.0, reference=Param("yref"), name="track")
    ocp.add_tracking("u", [0.1, 0.2], name="effort")
    ocp.add_l1(Affine(u=[[0.0, 1.0]], const=Param("u2ref", -1.0)), weight=0.3, name="l1u")
    ocp.add_l1(Affine(x=[1.0, 0.0]), weight=0.05, name="l1x")
    ocp.add_soft_bound(Affine(x=[0.0, 1.0]), upper=Param("xlim"), lower=-2.0, linear=2.0, quadratic=5.0,
                       name="soft")
    ocp.add_bound(Affine(y=[1.0], u=[0.0, 0.5]), lower=-3.0, upper=3.0, name="hard")
    ocp.set_input_bounds(Param("ulo"), 1.5)
    ocp.set_rate_bounds(-0.4, 0.4)
    ocp.set_rate_penalty([0.05, 0.02])
    params = {"x0": np.array([0.3, -0.2]), "x_prev": np.array([0.25, -0.25]), "u_prev": np.array([0.1, 0.0]),
              "d": np.linspace(0.0, 1.0, N)[:, None], "d_prev": np.array([0.0]),
              "yref": np.linspace(0.8, 1.2, N + 1), "u2ref": 0.4, "xlim": 0.15,
              "ulo": np.tile([-1.0, -0.5], (N, 1))}
    return ocp, params


def _solve(qp, name="clarabel", **kw):
    s = make_solver(name, tol="high", **kw)
    s.setup(qp)
    return s.solve()


# ------------------------------------------------------------------------------------------ known answers
def test_shared_box_qp_known_answer():
    qp, z, y, obj = box_qp()
    sol = solve_reference(qp)
    np.testing.assert_allclose(sol.x, z, atol=1e-7)
    np.testing.assert_allclose(sol.y, y, atol=1e-6)
    assert sol.objective == pytest.approx(obj, abs=1e-7)


@pytest.mark.parametrize("scaling", [True, False])
def test_double_integrator_known_answer(scaling):
    ocp, params = double_integrator(10)
    tr = SparseTranscription(ocp, scaling=scaling)
    qp = tr.update(linearize(ocp.model, np.zeros((11, 2)), np.zeros((10, 1))), params)
    plan = tr.solution(solve_reference(qp))
    X, U = double_integrator_unconstrained_solution()
    np.testing.assert_allclose(plan.x, X, atol=1e-7)
    np.testing.assert_allclose(plan.u, U, atol=1e-7)
    assert plan.status is SolveStatus.OPTIMAL


def test_layout_names_every_block():
    ocp, params = rich_linear_ocp()
    tr = SparseTranscription(ocp, trust_region={"u": 0.5, "x": 1.0})
    L = tr.layout
    assert list(L.variables) == ["x", "u", "epi:l1u", "epi:l1x", "slack:soft"]
    assert {"x0", "dynamics", "u_bounds", "du_bounds", "l1_pos:l1u", "l1_neg:l1u", "soft_lo:soft",
            "soft_hi:soft", "slack:soft", "bound:hard", "tr_u", "tr_x"} <= set(L.rows)
    assert L.n == tr.qp.n and L.m == tr.qp.m
    assert sum(b.size for b in L.rows.values()) == L.m
    assert "dynamics" in L.describe()
    with pytest.raises(ConfigurationError, match="no variable block"):
        L.var("w", np.zeros(L.n))


# ------------------------------------------------------------------------------------------ pattern and update
def _random_lin(ocp, scale=0.3):
    N = ocp.N
    X = RNG.normal(size=(N + 1, ocp.nx)) * scale
    U = RNG.normal(size=(N, ocp.nu)) * scale
    D = ocp.runtime({"x0": np.zeros(ocp.nx), "u_prev": np.zeros(ocp.nu), "x_prev": np.zeros(ocp.nx),
                     "d": RNG.normal(size=(N, ocp.nd)) if ocp.nd else None})["D"] if ocp.nd else None
    return linearize(ocp.model, X, U, D), D


@pytest.mark.parametrize("form", ["positional", "velocity"])
def test_update_keeps_pattern_and_equals_fresh(form):
    ocp, params = tanh_network_ocp(5, form=form)
    tr = SparseTranscription(ocp, trust_region={"u": 0.3})
    qp = tr.qp
    P_ind, A_ind = qp.P.indices.copy(), qp.A.indices.copy()
    P_ptr, A_ptr = qp.P.indptr.copy(), qp.A.indptr.copy()
    P_data_id, A_data_id = id(qp.P.data), id(qp.A.data)
    for _ in range(4):
        lin, _ = _random_lin(ocp)
        p = dict(params, x0=RNG.normal(size=2) * 0.2, yref=RNG.normal(size=2) * 0.3, uref=RNG.normal())
        out = tr.update(lin, p)
    assert out is qp
    assert id(qp.P.data) == P_data_id and id(qp.A.data) == A_data_id
    np.testing.assert_array_equal(qp.P.indices, P_ind)
    np.testing.assert_array_equal(qp.A.indices, A_ind)
    np.testing.assert_array_equal(qp.P.indptr, P_ptr)
    np.testing.assert_array_equal(qp.A.indptr, A_ptr)
    fresh = tr.fresh()
    qp2 = fresh.update(lin, p)
    for a, b in ((qp.P.data, qp2.P.data), (qp.A.data, qp2.A.data), (qp.q, qp2.q), (qp.l, qp2.l), (qp.u, qp2.u)):
        np.testing.assert_array_equal(a, b)
    # the updated QP solved by a warm-started OSQP workspace equals a fresh solve
    if "osqp" in available_solvers():
        s = make_solver("osqp", tol="high", max_iter=20000)
        s.setup(tr.update(_random_lin(ocp)[0], params))
        s.solve()
        s.update(tr.update(lin, p))
        warm = s.solve()
        cold = _solve(qp2)
        np.testing.assert_allclose(warm.x, cold.x, atol=1e-5)


def test_explicit_zeros_are_kept():
    model = LinearModel(np.array([[1.0, 0.0], [0.0, 1.0]]), np.array([[0.0], [1.0]]))
    ocp = OCP(model, 4, 0.1)
    ocp.add_tracking("x", 1.0)
    tr = SparseTranscription(ocp)
    qp = tr.update(linearize(model, np.zeros((5, 2)), np.zeros((4, 1))), {"x0": np.zeros(2)})
    # dense A_k, B_k blocks (the model gives no sparsity): the zeros of A and B stay in the pattern
    assert qp.A.nnz == 2 + 4 * (2 + 4 + 2) + 4
    assert np.sum(qp.A.data == 0) >= 4 * 3


def test_parameter_errors_in_update():
    ocp, params = rich_linear_ocp()
    tr = SparseTranscription(ocp)
    lin, _ = _random_lin(ocp)
    with pytest.raises(ConfigurationError, match="'yref'"):
        tr.update(lin, {k: v for k, v in params.items() if k != "yref"})
    bad = dict(params, ulo=np.full((6, 2), 2.0))
    with pytest.raises(ConfigurationError, match="input bounds infeasible"):
        tr.update(lin, bad)
    with pytest.raises(ConfigurationError, match="x0"):
        tr.update(lin, {})


# ------------------------------------------------------------------------------------------ equivalences
@pytest.mark.parametrize("form", ["positional", "velocity"])
def test_sparse_equals_condensed(form):
    ocp, params = rich_linear_ocp(form)
    lin, _ = _random_lin(ocp)
    tr = SparseTranscription(ocp)
    ct = CondensedTranscription(ocp)
    sparse = tr.solution(_solve(tr.update(lin, params)))
    cqp = ct.update(lin, params)
    assert cqp.n == tr.qp.n - (ocp.N + 1) * ocp.nx
    csol = _solve(cqp)
    dense = ct.solution(csol)
    np.testing.assert_allclose(dense.x, sparse.x, atol=1e-6)
    np.testing.assert_allclose(dense.u, sparse.u, atol=1e-6)
    assert dense.objective == pytest.approx(sparse.objective, abs=1e-6)
    # a dense active-set solver on the condensed QP, when installed
    if "qpsolvers:daqp" in available_solvers():
        dsol = _solve(cqp, "qpsolvers:daqp")
        np.testing.assert_allclose(ct.solution(dsol).u, sparse.u, atol=1e-6)


def test_condense_of_plain_qp_needs_layout():
    qp, *_ = box_qp()
    with pytest.raises(ConfigurationError, match="layout"):
        condense(qp)


@pytest.mark.parametrize("form", ["positional", "velocity"])
def test_linear_model_qp_equals_ipopt(form):
    ocp, params = rich_linear_ocp(form)
    tr = SparseTranscription(ocp)
    rt = ocp.runtime(params)
    lin = linearize(ocp.model, np.zeros((ocp.N + 1, 2)), np.zeros((ocp.N, 2)), rt["D"])
    qp_plan = tr.solution(_solve(tr.update(lin, params)))
    nl = NMPC(ocp, tol=1e-10).solve(params)
    assert nl.status is SolveStatus.OPTIMAL
    np.testing.assert_allclose(qp_plan.x, nl.x, atol=1e-6)
    np.testing.assert_allclose(qp_plan.u, nl.u, atol=1e-6)
    np.testing.assert_allclose(qp_plan.slacks["soft"], nl.slacks["soft"], atol=1e-6)
    # the soft bound is active somewhere (the test exercises the slack)
    assert qp_plan.slacks["soft"].max() > 1e-3
    ev_qp, ev_nl = ocp.evaluate(qp_plan.x, qp_plan.u, params), ocp.evaluate(nl.x, nl.u, params)
    assert ev_qp["cost"] == pytest.approx(ev_nl["cost"], abs=1e-6)
    assert ev_qp["cost"] == pytest.approx(nl.objective, abs=1e-6)
    assert ev_qp["max_violation"] < 1e-7 and ev_qp["dynamics_residual"] < 1e-7


def test_successive_linearization_converges_to_ipopt():
    ocp, params = tanh_network_ocp(6, "positional")
    params = dict(params, yref=np.array([0.5, 0.4]))
    tr = SparseTranscription(ocp)
    D = ocp.runtime(params)["D"]
    X, U = np.tile(params["x0"], (7, 1)), np.zeros((6, 1))
    for _ in range(40):
        plan = tr.solution(_solve(tr.update(linearize(ocp.model, X, U, D), params)))
        step = max(np.abs(plan.x - X).max(), np.abs(plan.u - U).max())
        X, U = plan.x, plan.u
        if step < 1e-10:
            break
    nl = NMPC(ocp, tol=1e-10).solve(params)
    np.testing.assert_allclose(U, nl.u, atol=1e-6)
    np.testing.assert_allclose(X, nl.x, atol=1e-6)


def test_trust_region_bounds_the_step():
    ocp, params = double_integrator(10)
    tr = SparseTranscription(ocp, trust_region={"u": 0.05})
    U0 = np.zeros((10, 1))
    plan = tr.solution(solve_reference(tr.update(linearize(ocp.model, np.zeros((11, 2)), U0), params)))
    assert np.abs(plan.u - U0).max() <= 0.05 + 1e-7
    assert np.abs(plan.u - U0).max() > 0.04           # active: the unconstrained step is larger
    tr.trust_radius["u"][:] = 10.0
    plan = tr.solution(solve_reference(tr.update(linearize(ocp.model, np.zeros((11, 2)), U0), params)))
    np.testing.assert_allclose(plan.u, double_integrator_unconstrained_solution()[1], atol=1e-7)
    with pytest.raises(ConfigurationError, match="trust_region"):
        SparseTranscription(ocp, trust_region={"z": 1.0})


def test_failed_solve_gives_no_trajectories():
    ocp, params = double_integrator(5, umax=0.1)
    tr = SparseTranscription(ocp)
    qp = tr.update(linearize(ocp.model, np.zeros((6, 2)), np.zeros((5, 1))), params)
    s = make_solver("osqp", tol="mid", max_iter=1)
    s.setup(qp)
    plan = tr.solution(s.solve())
    assert plan.status is not SolveStatus.OPTIMAL
    assert plan.x is None and plan.u is None and not plan.ok


def test_closed_loop_shift_and_warm_start():
    """A short closed loop on the tanh model through OSQP: every step optimal and feasible."""
    if "osqp" not in available_solvers():
        pytest.skip("osqp not installed")
    ocp, params = tanh_network_ocp(6, "velocity")
    tr = SparseTranscription(ocp)
    solver = make_solver("osqp", tol="mid", max_iter=4000)
    x, x_prev, u_prev = params["x0"].copy(), params["x0"].copy(), np.zeros(1)
    X, U = np.tile(x, (7, 1)), np.zeros((6, 1))
    for k in range(15):
        p = dict(params, x0=x, x_prev=x_prev, u_prev=u_prev)
        Xs, Us = shift(X, U, x)
        qp = tr.update(linearize(ocp.model, Xs, Us, ocp.runtime(p)["D"]), p)
        if k == 0:
            solver.setup(qp)
        else:
            solver.update(qp)
            solver.warm_start(x=tr.primal_guess(Xs, Us))
        sol = solver.solve()
        assert sol.ok, sol.status
        assert qp.max_violation(sol.x) < 1e-3
        plan = tr.solution(sol)
        X, U = plan.x, plan.u
        assert np.all(np.abs(U) <= 1.0 + 1e-3)
        x_prev, u_prev = x, U[0]
        x = ocp.model.step(x, U[0], p["d"][0])
