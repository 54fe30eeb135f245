"""Non-uniform time grid / move blocking of the OCP (``stage_steps``): equivalence with the blocked uniform
problem, composite linearization, QP transcriptions against IPOPT, the grid shift, validation."""

from __future__ import annotations

import numpy as np
import pytest
from problems import double_integrator_model, tanh_network_model, tanh_network_numpy, tanh_network_weights

from lmpc.errors import ConfigurationError, DimensionError
from lmpc.linearize import linearize, shift, shift_grid
from lmpc.nmpc import NMPC
from lmpc.ocp import OCP, Affine, Param
from lmpc.qp.backends import make_solver
from lmpc.qp.condensed import CondensedTranscription
from lmpc.qp.transcription import SparseTranscription

M = np.array([1, 2, 3, 4])          # 4 stages over 10 model steps


def _solve(qp):
    s = make_solver("clarabel", tol="high")
    s.setup(qp)
    sol = s.solve()
    assert sol.ok, sol.status
    return sol


def _di_ocps(umax=0.8, rate=2.0):
    """The blocked double-integrator OCP and the uniform one over sum(M) steps with the inputs blocked by zero
    rate bounds inside each block and every cost kept at the block boundaries only."""
    model = double_integrator_model(0.1)
    starts = np.concatenate([[0], np.cumsum(M)[:-1]])
    bounds = np.cumsum(M)
    blk = OCP(model, M.size, 0.1, stage_steps=M)
    fine = OCP(model, int(M.sum()), 0.1)
    blk.add_tracking("x", [1.0, 0.1], reference=Param("ref"), name="track")
    fine.add_tracking("x", [1.0, 0.1], reference=Param("ref"), steps=bounds, name="track")
    blk.add_tracking("u", 0.01, name="effort")
    fine.add_tracking("u", 0.01, steps=starts, name="effort")
    for o in (blk, fine):
        o.set_rate_penalty(0.05)
        o.set_input_bounds(-umax, umax)
    blk.set_rate_bounds(-rate, rate)
    lim = np.zeros((fine.N, 1))
    lim[starts] = rate
    fine.set_rate_bounds(-lim, lim)
    params = {"x0": np.array([0.0, 0.0]), "ref": np.array([1.0, 0.0]), "u_prev": np.array([0.5])}
    return blk, fine, params, starts, bounds


def test_blocked_ocp_equals_uniform_ocp_with_blocked_inputs():
    blk, fine, params, starts, bounds = _di_ocps()
    assert blk.horizon_steps == fine.N == 10
    np.testing.assert_allclose(blk.stage_times, [0.0, 0.1, 0.3, 0.6, 1.0])
    sols = []
    for o in (blk, fine):
        lin = linearize(o.model, np.zeros((o.N + 1, 2)), np.zeros((o.N, 1)), stage_steps=o.stage_steps)
        tr = SparseTranscription(o)
        sols.append(tr.solution(_solve(tr.update(lin, params))))
    b, f = sols
    np.testing.assert_allclose(b.u[:, 0], f.u[starts, 0], atol=1e-7)
    np.testing.assert_allclose(f.u[:, 0], np.repeat(b.u[:, 0], M), atol=1e-7)      # blocked inside
    np.testing.assert_allclose(b.x[1:], f.x[bounds], atol=1e-7)
    assert b.objective == pytest.approx(f.objective, abs=1e-7)
    assert np.max(np.abs(b.u)) == pytest.approx(0.8, abs=1e-6)                     # a bound is active
    ev = blk.evaluate(b.x, b.u, params)
    assert ev["dynamics_residual"] < 1e-9 and ev["max_violation"] < 1e-7
    # and the blocked problem is not the uniform 4-step one
    uni = OCP(blk.model, 4, 0.1)
    assert not np.allclose(linearize(uni.model, np.zeros((5, 2)), np.zeros((4, 1))).A,
                           linearize(blk.model, np.zeros((5, 2)), np.zeros((4, 1)), stage_steps=M).A)


def test_stage_linearization_composes_the_model_and_chains_the_jacobians():
    model = tanh_network_model()
    f, _ = tanh_network_numpy(tanh_network_weights())
    rng = np.random.default_rng(3)
    X = rng.normal(scale=0.3, size=(M.size + 1, 2))
    U = rng.normal(scale=0.5, size=(M.size, 1))
    D = rng.normal(scale=0.5, size=(M.size, 1))
    lin = linearize(model, X, U, D, stage_steps=M)

    def comp(k, x, u, d):
        for _ in range(M[k]):
            x = f(x, u, d)
        return x

    eps = 1e-6
    for k in range(M.size):
        np.testing.assert_allclose(lin.F[k], comp(k, X[k], U[k], D[k]), atol=1e-12)
        for j in range(2):
            e = np.eye(2)[j] * eps
            fd = (comp(k, X[k] + e, U[k], D[k]) - comp(k, X[k] - e, U[k], D[k])) / (2 * eps)
            np.testing.assert_allclose(lin.A[k][:, j], fd, atol=1e-7)
        fd_u = (comp(k, X[k], U[k] + eps, D[k]) - comp(k, X[k], U[k] - eps, D[k])) / (2 * eps)
        fd_d = (comp(k, X[k], U[k], D[k] + eps) - comp(k, X[k], U[k], D[k] - eps)) / (2 * eps)
        np.testing.assert_allclose(lin.B[k][:, 0], fd_u, atol=1e-7)
        np.testing.assert_allclose(lin.E[k][:, 0], fd_d, atol=1e-7)
    np.testing.assert_allclose(lin.c, lin.F - np.einsum("kij,kj->ki", lin.A, X[:-1]) - np.einsum("kij,kj->ki", lin.B, U))


def _tanh_grid_ocp():
    model = tanh_network_model()
    ocp = OCP(model, M.size, 0.1, stage_steps=M, name="tiny_tanh_grid")
    ocp.add_tracking("y", [1.0, 0.5], reference=Param("yref"), name="track_y")
    ocp.add_l1(Affine(u=[1.0], const=Param("uref", -1.0)), weight=0.1, name="l1_u")
    ocp.add_soft_bound(Affine(x=[0.0, 1.0]), upper=0.3, linear=5.0, quadratic=10.0, name="soft_x1")
    ocp.set_input_bounds(-1.0, 1.0)
    ocp.set_rate_penalty(0.05)
    params = {"x0": np.array([0.1, -0.2]), "u_prev": np.zeros(1), "d": np.linspace(0.0, 0.5, M.size),
              "yref": np.array([0.5, 0.4]), "uref": 0.3}
    return ocp, params


def test_successive_linearization_on_a_grid_converges_to_ipopt_and_condensed_agrees():
    ocp, params = _tanh_grid_ocp()
    tr = SparseTranscription(ocp)
    D = ocp.runtime(params)["D"]
    X, U = np.tile(params["x0"], (ocp.N + 1, 1)), np.zeros((ocp.N, 1))
    for _ in range(60):
        lin = linearize(ocp.model, X, U, D, stage_steps=ocp.stage_steps)
        plan = tr.solution(_solve(tr.update(lin, params)))
        step = max(np.abs(plan.x - X).max(), np.abs(plan.u - U).max())
        X, U = plan.x, plan.u
        if step < 1e-10:
            break
    nl = NMPC(ocp, tol=1e-10).solve(params)
    np.testing.assert_allclose(U, nl.u, atol=1e-6)
    np.testing.assert_allclose(X, nl.x, atol=1e-6)
    assert ocp.evaluate(nl.x, nl.u, params)["dynamics_residual"] < 1e-8
    # the condensed QP of the same linearization has the same solution
    ct = CondensedTranscription(ocp)
    cp = ct.solution(_solve(ct.update(lin, params)))
    np.testing.assert_allclose(cp.u, plan.u, atol=1e-6)
    np.testing.assert_allclose(cp.x, plan.x, atol=1e-6)


def test_shift_grid():
    X = np.arange(5.0)[:, None] * np.array([[1.0, 10.0]])      # X[k] = k * (1, 10) at t = 0, 1, 3, 6, 10
    U = np.arange(4.0)[:, None]
    # uniform grid: the plain shift
    for a, b in zip(shift_grid(X, U, np.ones(4, int)), shift(X, U)):
        np.testing.assert_array_equal(a, b)
    Xs, Us = shift_grid(X, U, M, x0=np.array([-1.0, -1.0]))
    # new boundaries at t = 1, 2, 4, 7, 10 (the end held)
    np.testing.assert_allclose(Xs[1:, 0], [1.5, 2 + 1 / 3, 3.25, 4.0])
    np.testing.assert_array_equal(Xs[0], [-1.0, -1.0])
    np.testing.assert_array_equal(Us[:, 0], [1.0, 1.0, 2.0, 3.0])      # stages containing t = 1, 2, 4, 7


def test_stage_steps_are_validated():
    model = double_integrator_model()
    with pytest.raises(DimensionError, match="stage_steps must be a sequence of N = 3"):
        OCP(model, 3, 0.1, stage_steps=[1, 2])
    with pytest.raises(ConfigurationError, match=">= 1"):
        OCP(model, 3, 0.1, stage_steps=[1, 0, 2])
    with pytest.raises(ConfigurationError, match="integers"):
        OCP(model, 3, 0.1, stage_steps=[1, 1.5, 2])
    with pytest.raises(ConfigurationError, match="positional"):
        OCP(model, 3, 0.1, form="velocity", stage_steps=[1, 2, 2])
    assert OCP(model, 3, 0.1, form="velocity", stage_steps=[1, 1, 1]).uniform
    assert not OCP(model, 3, 0.1, stage_steps=[1, 1, 2]).uniform


def test_composite_jacobians_fill_in_the_sparse_pattern():
    """A chain x0 <- x1 <- x2 <- u has a bidiagonal A and B on x2 only; over a 3-step stage u reaches x0.  The
    fixed QP pattern must hold the composite's fill-in (else entries are silently dropped)."""
    import casadi as ca

    from lmpc.models import CasadiModel
    from lmpc.qp.transcription import stage_sparsity

    x, u = ca.SX.sym("x", 3), ca.SX.sym("u", 1)
    f = ca.vertcat(x[0] + 0.1 * x[1], x[1] + 0.1 * x[2], 0.9 * x[2] + 0.1 * u[0])
    model = CasadiModel(x, u, f, name="chain3")
    mask = stage_sparsity({k: np.asarray(v, bool) for k, v in model.jacobian_sparsity().items()}, 3)
    assert mask["A"][0, 2] and mask["B"][:, 0].all() and not mask["A"][2, 0]
    m = np.array([3, 3])
    blk = OCP(model, 2, 0.1, stage_steps=m)
    fine = OCP(model, 6, 0.1)
    blk.add_tracking("x", [1.0, 0.0, 0.0], reference=Param("r"), name="t")
    fine.add_tracking("x", [1.0, 0.0, 0.0], reference=Param("r"), steps=[3, 6], name="t")
    for o in (blk, fine):
        o.add_tracking("u", 1e-3, steps=[0] if o is blk else [0], name="e")
        o.set_rate_penalty(1e-3)
    lim = np.zeros((6, 1))
    lim[[0, 3]] = 1e3
    fine.set_rate_bounds(-lim, lim)
    params = {"x0": np.zeros(3), "u_prev": np.zeros(1), "r": np.array([1.0, 0.0, 0.0])}
    sols = []
    for o in (blk, fine):
        lin = linearize(o.model, np.zeros((o.N + 1, 3)), np.zeros((o.N, 1)), stage_steps=o.stage_steps)
        tr = SparseTranscription(o)
        sols.append(tr.solution(_solve(tr.update(lin, params))))
    b, f_ = sols
    np.testing.assert_allclose(b.x[1:], f_.x[[3, 6]], atol=1e-7)
    np.testing.assert_allclose(b.u[:, 0], f_.u[[0, 3], 0], atol=1e-6)
    assert abs(b.u[0, 0]) > 1.0                      # the input acts on x0 through the fill-in
