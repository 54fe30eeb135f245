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


# ------------------------------------------------------------------ recovery from a failure streak
class _Poisoned:
    """A backend wrapper whose workspace is poisoned: from solve number ``fail_from`` on (1-based) every solve
    reports ``numerical_error`` until ``setup`` builds a new workspace (``fail_for`` solves only, if given)."""

    def __init__(self, inner, fail_from, fail_for=None, sticky=False, status=SolveStatus.NUMERICAL_ERROR):
        self.inner, self.fail_from, self.fail_for, self.sticky = inner, fail_from, fail_for, sticky
        self.status = status
        self.calls = self.setups = self.failed = 0
        self.poisoned = False

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def setup(self, qp):
        self.setups += 1
        self.poisoned = self.poisoned and self.sticky
        self.inner.setup(qp)

    def solve(self):
        from lmpc.qp.problem import QPSolution

        self.calls += 1
        if self.calls == self.fail_from:
            self.poisoned = True
        if self.poisoned and (self.fail_for is None or self.failed < self.fail_for):
            self.failed += 1
            return QPSolution(status=self.status, extras={"reason": "poisoned (test)"})
        return self.inner.solve()


def _di_mpc(**kw):
    ocp, params = double_integrator(8, umax=0.5)
    mpc = LinearizedMPC(ocp, **kw)
    mpc.reset(u_prev=[0.0])
    return ocp, params, mpc


def _walk(x, u, dt=0.1):
    return np.array([x[0] + dt * x[1] + 0.5 * dt * dt * u[0], x[1] + dt * u[0]])


def test_restart_after_a_failure_streak_recovers_a_poisoned_workspace():
    """The backend fails from the 3rd solve on until a new setup: restart_after=3 cold-starts after 3 failures."""
    _, params, mpc = _di_mpc(restart_after=3)
    holder = {}
    mpc.wrap_solver(lambda s: holder.setdefault("w", _Poisoned(s, fail_from=3)))
    x, statuses, infos = params["x0"], [], []
    for _ in range(6):
        st = mpc.step(x, {"ref": params["ref"]})
        statuses.append(str(st.status))
        infos.append(st.info)
        if len(statuses) == 5:
            u_prev5, x5 = mpc._u_prev.copy(), x.copy()
        x = _walk(x, st.u)
    assert statuses == ["optimal", "optimal", "numerical_error", "numerical_error", "numerical_error", "optimal"]
    assert [i.get("restart") for i in infos] == [None, None, None, None, 1, None]
    assert mpc.restarts == 1 and mpc.failed_solves == 0 and holder["w"].setups == 2
    # the step after the restart is the step of a fresh controller (cold start, new workspace) at that point
    _, _, fresh = _di_mpc()
    fresh.reset(u_prev=u_prev5)
    st_f = fresh.step(_walk(x5, u_prev5), {"ref": params["ref"]})
    np.testing.assert_allclose(mpc.plan["u"], st_f.plan["u"], rtol=0, atol=1e-12)


def test_without_restart_a_poisoned_workspace_never_recovers():
    _, params, mpc = _di_mpc(restart_after=None)
    mpc.wrap_solver(lambda s: _Poisoned(s, fail_from=3))
    statuses = [str(mpc.step(params["x0"], {"ref": params["ref"]}).status) for _ in range(12)]
    assert statuses == ["optimal"] * 2 + ["numerical_error"] * 10
    assert mpc.restarts == 0 and mpc.failed_solves == 10


def test_restart_repeats_every_restart_after_failures():
    _, params, mpc = _di_mpc(restart_after=2)
    holder = {}
    mpc.wrap_solver(lambda s: holder.setdefault("w", _Poisoned(s, fail_from=2, sticky=True)))
    st = [mpc.step(params["x0"], {"ref": params["ref"]}) for _ in range(7)]     # a new setup does not help
    assert [str(s.status) for s in st] == ["optimal"] + ["numerical_error"] * 6
    assert [s.info.get("restart") for s in st] == [None, None, 1, None, 2, None, 3]
    assert mpc.restarts == 3 and holder["w"].setups == 3     # the first QP and the QPs after restarts 1, 2
    assert all(s.fallback == "shift" for s in st[1:]) and all(np.isfinite(s.u).all() for s in st)


def test_a_short_failure_burst_does_not_restart_and_changes_nothing_after_it():
    """k = 2 failures then success with restart_after = 5: no restart, no new setup; the run equals the same
    run with restart_after=None bit for bit, and a run without failures is identical for every setting."""
    runs = {}
    for ra in (5, None):
        for fail in (True, False):
            _, params, mpc = _di_mpc(restart_after=ra)
            holder: dict = {}
            if fail:
                mpc.wrap_solver(lambda s, h=holder: h.setdefault("w", _Poisoned(s, fail_from=3, fail_for=2)))
            x, us, sts = params["x0"], [], []
            for _ in range(10):
                st = mpc.step(x, {"ref": params["ref"]})
                us.append(st.u.copy())
                sts.append(str(st.status))
                x = _walk(x, st.u)
            runs[ra, fail] = (np.array(us), sts)
            assert mpc.restarts == 0
            if fail:
                assert holder["w"].setups == 1
    assert runs[5, True][1] == ["optimal"] * 2 + ["numerical_error"] * 2 + ["optimal"] * 6
    assert np.array_equal(runs[5, True][0], runs[None, True][0])
    assert np.array_equal(runs[5, False][0], runs[None, False][0])
    assert runs[5, False][1] == ["optimal"] * 10


@pytest.mark.parametrize("status", [SolveStatus.MAX_ITERATIONS, SolveStatus.TIME_LIMIT])
def test_iteration_and_time_limits_do_not_count_towards_a_restart(status):
    """A hard QP or a solver budget (the anytime fallback) keeps its plan: no restart, the shift fallback ages."""
    _, params, mpc = _di_mpc(restart_after=2)
    holder = {}
    mpc.wrap_solver(lambda s: holder.setdefault("w", _Poisoned(s, fail_from=2, status=status)))
    st = [mpc.step(params["x0"], {"ref": params["ref"]}) for _ in range(6)]
    assert [s.status for s in st] == [SolveStatus.OPTIMAL] + [status] * 5
    assert mpc.restarts == 0 and mpc.failed_solves == 0 and mpc.plan_age == 5 and holder["w"].setups == 1


def test_infeasible_counts_and_a_limit_does_not_end_the_streak():
    _, params, mpc = _di_mpc(restart_after=3)
    seq = iter([None, SolveStatus.INFEASIBLE, SolveStatus.MAX_ITERATIONS, SolveStatus.NUMERICAL_ERROR,
                SolveStatus.INFEASIBLE, None])

    class _Seq(_Poisoned):
        def solve(self):
            from lmpc.qp.problem import QPSolution

            s = next(seq)
            return self.inner.solve() if s is None else QPSolution(status=s)

    mpc.wrap_solver(lambda s: _Seq(s, fail_from=0))
    st = [mpc.step(params["x0"], {"ref": params["ref"]}) for _ in range(6)]
    assert [s.info.get("restart") for s in st] == [None, None, None, None, 1, None]
    assert str(st[-1].status) == "optimal" and mpc.restarts == 1


def test_forced_failures_do_not_count_towards_a_restart():
    _, params, mpc = _di_mpc(restart_after=2)
    mpc.step(params["x0"], {"ref": params["ref"]})
    mpc.force_failure(4)
    for age in range(1, 5):
        st = mpc.step(params["x0"], {"ref": params["ref"]})
        assert st.fallback == "shift" and mpc.plan_age == age
    assert mpc.restarts == 0 and mpc.failed_solves == 0


@pytest.mark.parametrize("bad", [0, -1, 2.5, True, "3"])
def test_restart_after_must_be_a_positive_integer_or_none(bad):
    ocp, _ = double_integrator(8)
    with pytest.raises(ConfigurationError, match="restart_after must be an integer >= 1 or None"):
        LinearizedMPC(ocp, restart_after=bad)
