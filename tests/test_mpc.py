"""LinearizedMPC and the NMPC controller interface: known answers, agreement with IPOPT, frozen Jacobians,
failures as data, input errors."""

from __future__ import annotations

import numpy as np
import pytest
from problems import double_integrator, double_integrator_unconstrained_solution, tanh_network_ocp

from lmpc.errors import ConfigurationError, DimensionError, SolverError
from lmpc.mpc import LinearizedMPC, simulate
from lmpc.qp.backends import register_solver
from lmpc.qp.backends.osqp_backend import OSQPSolver
from lmpc.status import ControlStep, SolveStatus

TIGHT = {"tol": 1e-9, "max_iter": 20000}


@pytest.mark.parametrize("variant", ["lti", "rti", "sqp"])
@pytest.mark.parametrize("transcription", ["sparse", "condensed"])
def test_linear_model_known_answer(variant, transcription):
    """On a linear model every variant solves the exact problem: the plan is the hand-condensed optimum."""
    ocp, params = double_integrator(10)
    mpc = LinearizedMPC(ocp, variant=variant, transcription=transcription, solver="clarabel",
                        solver_options={"tol": 1e-9})
    mpc.reset(u_prev=[0.0])
    st = mpc.step(params["x0"], {"ref": params["ref"]})
    X, U = double_integrator_unconstrained_solution()
    assert isinstance(st, ControlStep)
    assert st.status is SolveStatus.OPTIMAL and st.fallback is None
    np.testing.assert_allclose(mpc.plan["u"], U, atol=1e-6)
    np.testing.assert_allclose(mpc.plan["x"], X, atol=1e-6)
    np.testing.assert_allclose(st.u, U[0], atol=1e-6)
    assert set(st.timings) >= {"linearize", "update", "solve", "total"}
    assert st.timings["total"] >= st.timings["solve"] > 0


@pytest.mark.parametrize("solver", ["osqp", "clarabel", "qpsolvers:daqp"])
def test_backends_agree_and_match_ipopt_on_a_nonlinear_ocp(solver):
    """SQP iterated to convergence on the tanh network (outputs, l1, soft bound, disturbance) reaches the
    IPOPT optimum of the same OCP."""
    from lmpc.nmpc import NMPC

    ocp, params = tanh_network_ocp(6)
    refs = {"yref": params["yref"], "uref": params["uref"], "d": params["d"]}
    opts = TIGHT if solver == "osqp" else {"tol": 1e-9}
    sqp = LinearizedMPC(ocp, variant="sqp", solver=solver, solver_options=opts, sqp_max_iter=30, sqp_tol=1e-9)
    nm = NMPC(ocp, tol=1e-10)
    for c in (sqp, nm):
        c.reset(params["x_prev"], params["u_prev"])
    a = sqp.step({"x": params["x0"], "d": params["d"][:1]}, refs)
    b = nm.step({"x": params["x0"], "d": params["d"][:1]}, refs)
    assert b.status is SolveStatus.OPTIMAL
    assert a.status in (SolveStatus.OPTIMAL, SolveStatus.INACCURATE) and a.fallback is None
    np.testing.assert_allclose(sqp.plan["u"], nm.plan["u"], atol=2e-4)
    assert a.info["sqp_qps"] > 1
    # the RTI answer is one QP: close to, but not at, the nonlinear optimum
    rti = LinearizedMPC(ocp, variant="rti", solver=solver, solver_options=opts)
    rti.reset(params["x_prev"], params["u_prev"])
    rti.step({"x": params["x0"], "d": params["d"][:1]}, refs)
    assert 1e-6 < np.max(np.abs(rti.plan["u"] - nm.plan["u"])) < 0.5


def test_qp_layout_is_shared_with_nmpc():
    from lmpc.nmpc import NMPC

    ocp, _ = tanh_network_ocp(6)
    a, b = LinearizedMPC(ocp).qp_layout(), NMPC(ocp).qp_layout()
    assert list(a.variables) == list(b.variables) == ["x", "u", "epi:l1_u", "slack:soft_x1"]
    assert [v.shape for v in a.variables.values()] == [v.shape for v in b.variables.values()]


def test_frozen_jacobians_keep_matrices_and_match_on_a_linear_model():
    ocp, params = double_integrator(8, umax=0.5, rate=0.1)
    refs = {"ref": params["ref"]}
    runs = {}
    for every in (1, 3):
        mpc = LinearizedMPC(ocp, jacobian_every=every, solver_options=TIGHT)
        r = simulate(mpc, ocp.model, [0.0, 0.0], 12, references=refs, u_prev=[0.0])
        runs[every] = r
    np.testing.assert_allclose(runs[3].u, runs[1].u, atol=1e-6)
    # nonlinear model: P and A are left bit-identical on the frozen steps, rewritten on the others
    ocp, params = tanh_network_ocp(6)
    refs = {"yref": params["yref"], "uref": params["uref"], "d": params["d"]}
    mpc = LinearizedMPC(ocp, jacobian_every=3)
    mpc.reset(params["x_prev"], params["u_prev"])
    x = params["x0"]
    A_data = []
    for _ in range(4):
        mpc.step({"x": x, "d": params["d"][:1]}, refs)
        A_data.append(mpc.qp.A.data.copy())
        x = ocp.model.step(x, mpc.plan["u"][0], params["d"][:1])
    assert np.array_equal(A_data[0], A_data[1]) and np.array_equal(A_data[1], A_data[2])
    assert not np.array_equal(A_data[2], A_data[3])


def test_fallbacks_shift_hold_raise():
    ocp, params = double_integrator(10, umax=2.0)
    refs = {"ref": params["ref"]}
    mpc = LinearizedMPC(ocp, fallback="shift")
    mpc.reset(u_prev=[0.0])
    first = mpc.step(params["x0"], refs)
    plan_u = mpc.plan["u"].copy()
    mpc.force_failure(2)
    s1 = mpc.step(params["x0"], refs)
    s2 = mpc.step(params["x0"], refs)
    assert s1.status is SolveStatus.NUMERICAL_ERROR and s1.fallback == "shift"
    np.testing.assert_allclose(s1.u, plan_u[1])
    np.testing.assert_allclose(s2.u, plan_u[2])
    assert first.fallback is None
    hold = LinearizedMPC(ocp, fallback="hold")
    hold.reset(u_prev=[0.25])
    hold.force_failure(1)
    st = hold.step(params["x0"], refs)
    assert st.fallback == "hold" and st.u.tolist() == [0.25]
    strict = LinearizedMPC(ocp, fallback="raise")
    strict.reset(u_prev=[0.0])
    strict.force_failure(1)
    with pytest.raises(SolverError):
        strict.step(params["x0"], refs)


def test_non_finite_measurement_is_a_recorded_failure():
    ocp, params = double_integrator(10, umax=2.0)
    mpc = LinearizedMPC(ocp)
    mpc.reset(u_prev=[0.1])
    st = mpc.step([np.nan, 0.0], {"ref": params["ref"]})
    assert st.status is SolveStatus.NUMERICAL_ERROR and st.fallback == "shift"
    assert np.all(np.isfinite(st.u)) and st.u.tolist() == [0.1]


class _Exploding(OSQPSolver):
    """An OSQP backend whose solve raises (a solver-side exception, or a programming error)."""

    name = "exploding"
    error: type[BaseException] = RuntimeError

    def _solve(self):
        raise self.error("boom")


def test_solver_exception_becomes_failure_but_programming_errors_propagate():
    ocp, params = double_integrator(10, umax=2.0)
    register_solver("test-exploding", _Exploding, overwrite=True)
    mpc = LinearizedMPC(ocp, solver="test-exploding")
    mpc.reset(u_prev=[0.0])
    st = mpc.step(params["x0"], {"ref": params["ref"]})
    assert st.fallback == "shift" and st.status is not SolveStatus.OPTIMAL
    assert np.all(np.isfinite(st.u))

    class _Bug(_Exploding):
        error = TypeError

    register_solver("test-bug", _Bug, overwrite=True)
    mpc = LinearizedMPC(ocp, solver="test-bug")
    mpc.reset(u_prev=[0.0])
    with pytest.raises(TypeError):
        mpc.step(params["x0"], {"ref": params["ref"]})


def test_velocity_form_is_offset_free_under_mismatch():
    """The plant has a 20 % lower input gain and a constant drag (ASSUMED mismatch): the positional form
    settles with an offset, the velocity one does not."""
    from problems import double_integrator_model

    from lmpc.models import LinearModel
    from lmpc.ocp import OCP, Param

    m = double_integrator_model()
    ocp = OCP(m, 10, 0.1)        # no cost on u itself: a steady input is free
    ocp.add_tracking("x", [1.0, 0.1], reference=Param("ref"))
    ocp.set_rate_penalty(0.05)
    ocp.set_input_bounds(-5.0, 5.0)
    plant = LinearModel(m.A, 0.8 * m.B, c=[0.0, -0.02])
    end = {}
    for form in ("positional", "velocity"):
        mpc = LinearizedMPC(ocp, form=form, solver="clarabel", solver_options={"tol": 1e-9})
        r = simulate(mpc, plant, [0.0, 0.0], 150, references={"ref": [1.0, 0.0]}, u_prev=[0.0])
        end[form] = r.x[-1, 0]
    # (the drag enters the velocity once per step, so the plant's steady velocity is -0.01 m/s and its
    # tracking weight leaves a position error of ~6e-4 m)
    assert abs(end["velocity"] - 1.0) < 2e-3
    assert abs(end["positional"] - 1.0) > 2e-2


def test_input_errors_are_clear():
    ocp, params = double_integrator(5, rate=0.1)
    with pytest.raises(ConfigurationError, match="variant"):
        LinearizedMPC(ocp, variant="nope")
    with pytest.raises(ConfigurationError, match="transcription"):
        LinearizedMPC(ocp, transcription="dense")
    with pytest.raises(ConfigurationError, match="jacobian_every"):
        LinearizedMPC(ocp, jacobian_every=0)
    mpc = LinearizedMPC(ocp)
    with pytest.raises(ConfigurationError, match="reset"):
        mpc.step(params["x0"], {"ref": params["ref"]})          # needs u_prev (rate penalty)
    mpc.reset(u_prev=[0.0])
    with pytest.raises(ConfigurationError, match="'ref'"):
        mpc.step(params["x0"], {})
    with pytest.raises(ConfigurationError, match="reserved"):
        mpc.step(params["x0"], {"ref": params["ref"], "u_prev": [0.0]})
    with pytest.raises(DimensionError, match="shape"):
        mpc.step([0.0, 0.0, 0.0], {"ref": params["ref"]})


def test_cstr_example_closed_loop():
    """The non-engine example: RTI on three backends agree, SQP reaches the IPOPT closed loop, the velocity
    form removes the offset caused by the ASSUMED 10 % error in the plant's k0."""
    from lmpc.examples.cstr import cstr_model, cstr_ocp, reference_schedule, steady_state
    from lmpc.nmpc import NMPC

    dt, n = 0.05, 50
    model, plant = cstr_model(dt=dt), cstr_model(dt=dt, k0_scale=1.1)
    ocp = cstr_ocp(model, dt=dt)
    x0, tc0 = steady_state(0.5)
    Tf = np.full((n, 1), 350.0)

    def run(ctl):
        return simulate(ctl, plant, x0, n, references=lambda k: reference_schedule(k, dt), u_prev=[tc0],
                        disturbances=Tf)

    runs = {name: run(c) for name, c in {
        "osqp": LinearizedMPC(ocp, solver="osqp"),
        "clarabel": LinearizedMPC(ocp, solver="clarabel"),
        "daqp": LinearizedMPC(ocp, solver="qpsolvers:daqp", transcription="condensed"),
        "sqp": LinearizedMPC(ocp, variant="sqp", solver="clarabel"),
        "velocity": LinearizedMPC(ocp, form="velocity", solver="clarabel"),
        "ipopt": NMPC(ocp, tol=1e-8),
    }.items()}
    for r in runs.values():
        assert r.n_failures == 0
    for name in ("osqp", "daqp"):           # [mol/L, K]: the backends' tolerances
        assert np.all(np.abs(runs[name].x - runs["clarabel"].x).max(axis=0) < [2e-3, 0.2]), name
    np.testing.assert_allclose(runs["sqp"].u, runs["ipopt"].u, atol=0.1)        # K
    # at the end of the 0.35 mol/L phase (t = 2.5 min)
    c_pos, c_vel = runs["clarabel"].x[-1, 0], runs["velocity"].x[-1, 0]
    assert abs(c_vel - 0.35) < 0.01 < abs(c_pos - 0.35)
    assert runs["ipopt"].x[:, 1].max() < 372.0          # the soft runaway guard at 370 K holds (within 2 K)


@pytest.mark.parametrize("variant", ["lti", "rti", "sqp"])
def test_stage_steps_equal_the_composed_model(variant):
    """Stages of 2 model steps (input held) on a linear model are the model x+ = A^2 x + (AB + B) u."""
    from problems import double_integrator_model

    from lmpc.models import LinearModel
    from lmpc.ocp import OCP, Param

    m = double_integrator_model()
    m2 = LinearModel(m.A @ m.A, m.A @ m.B + m.B, state_specs=m.state_specs, input_specs=m.input_specs)
    plans = []
    for model, steps in ((m, [2] * 6), (m2, None)):
        ocp = OCP(model, 6, 0.1, stage_steps=steps) if steps else OCP(model, 6, 0.2)
        ocp.add_tracking("x", [1.0, 0.1], reference=Param("ref"))
        ocp.set_rate_penalty(0.05)
        ocp.set_input_bounds(-1.0, 1.0)
        mpc = LinearizedMPC(ocp, variant=variant, solver="clarabel", solver_options={"tol": 1e-9})
        mpc.reset(u_prev=[0.0])
        mpc.step([0.0, 0.0], {"ref": [1.0, 0.0]})
        mpc.step([0.01, 0.1], {"ref": [1.0, 0.0]})          # a second step: the shifted plan as expansion
        plans.append(mpc.plan)
    np.testing.assert_allclose(plans[0]["u"], plans[1]["u"], atol=1e-6)
    np.testing.assert_allclose(plans[0]["x"], plans[1]["x"], atol=1e-6)


def test_linearized_mpc_on_the_empc_ocp_matches_economic_mpc():
    """A bare LinearizedMPC on the EMPC's OCP with the EMPC's parameters gives the EMPC's moves after the cold
    start (the EMPC's controller starts from the measured state held, the bare one from the rollout)."""
    from lmpc.bench.mpc import empc_ocp

    r = empc_ocp(samples=30)
    assert r["fallbacks"] == {"empc": 0, "linearized_mpc": 0}
    assert r["first_move_max_diff_nominal_after_10"] < 1e-3
    assert r["first_move_max_diff_nominal"] > r["first_move_max_diff_nominal_after_10"]


def test_nmpc_step_failure_is_a_recorded_fallback():
    from lmpc.nmpc import NMPC

    ocp, params = tanh_network_ocp(6)
    refs = {"yref": params["yref"], "uref": params["uref"], "d": params["d"]}
    nm = NMPC(ocp, tol=1e-10)
    nm.reset(params["x_prev"], params["u_prev"])
    ok = nm.step({"x": params["x0"], "d": params["d"][:1]}, refs)
    assert ok.status is SolveStatus.OPTIMAL and ok.fallback is None
    plan_u = nm.plan["u"].copy()
    bad = NMPC(ocp, max_iter=1)
    bad.reset(params["x_prev"], params["u_prev"])
    st = bad.step({"x": params["x0"], "d": params["d"][:1]}, refs)
    assert st.status is SolveStatus.MAX_ITERATIONS and st.fallback == "shift"
    assert st.u.tolist() == params["u_prev"].tolist()          # no plan yet: the last input is held
    nm.force_failure(1)
    st = nm.step({"x": params["x0"], "d": params["d"][:1]}, refs)
    assert st.fallback == "shift"
    np.testing.assert_allclose(st.u, plan_u[1])


def test_velocity_form_refuses_long_stages():
    from problems import double_integrator_model

    from lmpc.ocp import OCP

    ocp = OCP(double_integrator_model(), 4, 0.1, stage_steps=[1, 1, 2, 2])
    ocp.add_tracking("x", 1.0)
    with pytest.raises(ConfigurationError, match="stage_steps"):
        LinearizedMPC(ocp, form="velocity")


def _soft_double_integrator():
    """The double integrator with a stiff soft bound on the velocity, violated at the start."""
    from lmpc.ocp import Affine

    ocp, params = double_integrator(10, umax=5.0)
    ocp.add_soft_bound(Affine(x=[0.0, 1.0]), -0.5, 0.5, linear=1e3, quadratic=1e6, name="vel_band")
    return ocp, {**params, "x0": np.array([0.0, 1.5])}      # the band cannot hold at step 1 (|u| <= 5)


def test_refinement_on_demand_reaches_the_exact_solution():
    """A loose OSQP solve with an active stiff soft bound is refined to the exact (Clarabel) plan; a high
    threshold leaves it unrefined, and the backend's tolerance is restored afterwards."""
    ocp, params = _soft_double_integrator()
    ref = {"ref": np.array([4.0, 0.0])}
    exact = LinearizedMPC(ocp, solver="clarabel", solver_options={"tol": 1e-9})
    exact.reset(u_prev=[0.0])
    exact.step(params["x0"], ref)
    plans = {}
    for name, kw in (("loose", {}), ("refined", {"refine_tol": 1e-9}), ("above", {"refine_tol": 1e-9, "refine_slack": 10.0})):
        mpc = LinearizedMPC(ocp, solver="osqp", solver_options={"tol": 1e-2, "max_iter": 20000}, **kw)
        mpc.reset(u_prev=[0.0])
        st = mpc.step(params["x0"], ref)
        assert st.status is SolveStatus.OPTIMAL
        assert st.info.get("refined", False) is (name == "refined")
        assert mpc.backend.tol == 1e-2
        plans[name] = mpc.plan["u"]
    err = {k: float(np.max(np.abs(v - exact.plan["u"]))) for k, v in plans.items()}
    assert err["refined"] < 1e-4 < err["loose"]
    assert err["above"] == err["loose"]


def test_refine_options_and_backends_without_refinement():
    from lmpc.qp.backends import make_solver
    from problems import box_qp

    ocp, _ = _soft_double_integrator()
    with pytest.raises(ConfigurationError, match="refine_slack"):
        LinearizedMPC(ocp, refine_tol=1e-6, refine_slack=-1.0)
    with pytest.raises(ConfigurationError, match="tolerance preset"):
        LinearizedMPC(ocp, refine_tol="tight")
    with pytest.raises(ConfigurationError, match="refine_tol needs a backend"):
        LinearizedMPC(ocp, solver="clarabel", refine_tol=1e-6)
    qp = box_qp()[0]
    s = make_solver("clarabel")
    s.setup(qp)
    s.solve()
    assert s.refine(1e-9) is None            # an interior-point backend solves to its tolerance anyway
    o = make_solver("osqp", tol=1e-2)
    assert o.refine(1e-9) is None            # nothing loaded yet
    o.setup(qp)
    o.solve()
    r = o.refine(1e-9)
    assert r is not None and r.status is SolveStatus.OPTIMAL and o.tol == 1e-2
    np.testing.assert_allclose(r.x, box_qp()[1], atol=1e-7)
