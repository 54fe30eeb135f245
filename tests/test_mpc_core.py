"""LinearizedMPC's generic pieces the engine controllers are built on: the backend wrapper, non-finite primals
as failures, the applied input set from outside, the cold start, the SQP iterate and its slack read-out."""

from __future__ import annotations

import numpy as np
import pytest
from problems import double_integrator, solve_reference, tanh_network_ocp

from lmpc.errors import ConfigurationError, DimensionError
from lmpc.linearize import linearize
from lmpc.mpc import LinearizedMPC
from lmpc.qp.transcription import SparseTranscription
from lmpc.status import SolveStatus


class _Wrap:
    """A backend wrapper that counts the solves and may change the returned primal."""

    def __init__(self, inner, edit=None):
        self.inner, self.edit, self.calls = inner, edit, 0

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def solve(self):
        self.calls += 1
        sol = self.inner.solve()
        if self.edit is not None and sol.x is not None:
            sol.x = self.edit(sol.x.copy())
        return sol


def _tanh(variant="rti", **kw):
    ocp, params = tanh_network_ocp(6)
    mpc = LinearizedMPC(ocp, variant=variant, **kw)
    mpc.reset(params["x_prev"], params["u_prev"])
    refs = {"yref": params["yref"], "uref": params["uref"], "d": params["d"]}
    meas = {"x": params["x0"], "d": params["d"][:1]}
    return ocp, params, mpc, refs, meas


def test_wrap_solver_sees_every_qp():
    ocp, params = double_integrator(8, umax=0.5)
    mpc = LinearizedMPC(ocp)
    mpc.reset(u_prev=[0.0])
    holder = {}
    mpc.wrap_solver(lambda s: holder.setdefault("w", _Wrap(s)))
    for _ in range(4):
        st = mpc.step(params["x0"], {"ref": params["ref"]})
    assert holder["w"].calls == 4 and st.status is SolveStatus.OPTIMAL
    _, _, sqp, refs, meas = _tanh("sqp", solver="clarabel", sqp_max_iter=5)
    sqp.wrap_solver(lambda s: holder.setdefault("s", _Wrap(s)))
    st = sqp.step(meas, refs)
    assert holder["s"].calls == st.info["sqp_qps"] >= 2


@pytest.mark.parametrize("block", ["slack:soft_x1", "epi:l1_u"])
def test_non_finite_primal_in_any_block_is_a_failure(block):
    """A backend answer with a NaN in a slack or an epigraph variable (not in x or u) is not applied."""
    ocp, params, mpc, refs, meas = _tanh("rti", solver="osqp")
    good = mpc.step(meas, refs)
    assert good.fallback is None
    sl = mpc.qp_layout().variables[block].slice

    def poison(z):
        z[sl.start] = np.nan
        return z

    mpc.wrap_solver(lambda s: _Wrap(s, poison))
    st = mpc.step(meas, refs)
    assert st.status is SolveStatus.NUMERICAL_ERROR and st.fallback == "shift"
    np.testing.assert_allclose(st.u, good.plan["u"][1])
    assert np.all(np.isfinite(st.u))


def test_set_applied_input_is_the_next_previous_input():
    ocp, params = double_integrator(8, umax=2.0, rate=0.5)
    refs = {"ref": params["ref"]}
    mpc = LinearizedMPC(ocp, fallback="hold")
    mpc.reset(u_prev=[0.0])
    mpc.step(params["x0"], refs)
    mpc.set_applied_input([0.3])
    mpc.step(params["x0"], refs)
    assert mpc.last_params["u_prev"].tolist() == [0.3]       # the rate penalty saw the input set from outside
    mpc.set_applied_input([-0.7])
    mpc.force_failure(1)
    st = mpc.step(params["x0"], refs)
    assert st.fallback == "hold" and st.u.tolist() == [-0.7]
    with pytest.raises(DimensionError, match="u must have shape"):
        mpc.set_applied_input([0.1, 0.2])
    with pytest.raises(ConfigurationError, match="finite"):
        mpc.set_applied_input([np.nan])
    with pytest.raises(ConfigurationError, match="cold_start"):
        LinearizedMPC(ocp, cold_start="zeros")


def test_cold_start_hold_is_the_qp_along_the_held_point():
    """``cold_start="hold"``: the first QP is the one of the linearization at (x0, u_prev) held over the
    horizon -- checked against the transcription of that linearization solved by an independent backend."""
    opts = {"tol": 1e-10}
    ocp, params, mpc, refs, meas = _tanh("rti", solver="clarabel", solver_options=opts, cold_start="hold")
    mpc.step(meas, refs)
    N = ocp.N
    D = params["d"].reshape(N, 1)
    X = np.broadcast_to(params["x0"], (N + 1, ocp.nx))
    U = np.broadcast_to(np.clip(params["u_prev"], -1.0, 1.0), (N, ocp.nu))
    lin = linearize(ocp.model, X, U, D, outputs=True)
    tr = SparseTranscription(ocp, scaling=False)
    qp = tr.update(lin, {"x0": params["x0"], "u_prev": params["u_prev"], "d": D, "yref": params["yref"],
                         "uref": params["uref"]})
    want = tr.solution(solve_reference(qp))
    np.testing.assert_allclose(mpc.plan["u"], want.u, atol=1e-6)
    np.testing.assert_allclose(mpc.plan["x"], want.x, atol=1e-6)
    # the default cold start linearizes along the rollout instead: another first QP
    _, _, roll, _, _ = _tanh("rti", solver="clarabel", solver_options=opts)
    roll.step(meas, refs)
    assert np.max(np.abs(roll.plan["u"] - want.u)) > 1e-4


def test_sqp_returns_a_rollout_with_its_minimal_slacks():
    ocp, params, mpc, refs, meas = _tanh("sqp", solver="clarabel", solver_options={"tol": 1e-9}, sqp_max_iter=30,
                                         sqp_tol=1e-9)
    st = mpc.step(meas, refs)
    assert st.fallback is None and st.info["sqp_qps"] >= 2
    X, U = mpc.plan["x"], mpc.plan["u"]
    D = params["d"]
    x = params["x0"].copy()
    for k in range(ocp.N):                          # the plan is the model's rollout of its inputs
        x = ocp.model.step(x, U[k], D[k:k + 1].reshape(-1))
        np.testing.assert_allclose(X[k + 1], x, atol=1e-12)
    term = {t.name: t for t in ocp.terms}
    steps = term["soft_x1"].expr.steps
    np.testing.assert_allclose(mpc.solution.slacks["soft_x1"].ravel(), np.maximum(0.0, X[steps, 1] - 0.3),
                               atol=1e-12)
    steps = term["l1_u"].expr.steps
    np.testing.assert_allclose(mpc.solution.epigraph["l1_u"].ravel(),
                               np.abs(U[np.minimum(steps, ocp.N - 1), 0] - params["uref"]), atol=1e-12)
    assert st.info["sqp_cost"] == pytest.approx(ocp.evaluate(X, U, mpc.last_params)["cost"], rel=1e-12)


def test_sqp_keeps_the_start_when_no_qp_step_lowers_the_cost():
    """At rest on the reference (the start is the optimum) a QP direction that raises the cost everywhere
    is refused by the line search: the plan is the starting rollout, recorded as such."""
    ocp, params = double_integrator(8, umax=2.0)
    mpc = LinearizedMPC(ocp, variant="sqp", solver="clarabel")
    mpc.reset(u_prev=[0.0])
    ub = mpc.qp_layout().variables["u"].slice

    def push(z):
        z[ub] += 0.5
        return z

    mpc.wrap_solver(lambda s: _Wrap(s, push))
    st = mpc.step([1.0, 0.0], {"ref": [1.0, 0.0]})
    assert st.info["sqp_line_search"] == "rejected" and st.info["sqp_qps"] == 1
    assert st.fallback is None and st.status is SolveStatus.OPTIMAL
    np.testing.assert_allclose(mpc.plan["u"], 0.0, atol=1e-15)
    np.testing.assert_allclose(mpc.plan["x"], np.tile([1.0, 0.0], (ocp.N + 1, 1)), atol=1e-15)
