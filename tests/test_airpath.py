"""Behaviour tests of the airpath MPC (feed-forward + feedback rate-based) on the engine plant."""

from __future__ import annotations

import numpy as np
import pytest

from lmpc.control.airpath_model import build_airpath_model, delay_schedule
from lmpc.engine.plant import EnginePlant
from lmpc.engine.steady import steady_state
from lmpc.errors import SolverError

N_E, W = 1200.0, 100.0
U0 = (72.3, 28.9)          # near the calibration maps at 1200 rpm / 100 mg


def _plant():
    pl = EnginePlant()
    pl.reset(u0=(W, U0[0], U0[1], N_E), steady=True)
    return pl


def _run(ctrl, refs, steps, pl=None):
    pl = pl or _plant()
    ctrl.reset({"x": pl.x}, refs, u0=U0)
    rows = []
    for _ in range(steps):
        st = ctrl.step({"x": pl.x}, refs)
        pl.step(W, st.u[0], st.u[1], N_E, n_steps=4)
        o = pl.outputs()
        rows.append((o["p_im_kpa"], o["chi_egr"], st.u[0], st.u[1], st))
    return rows


@pytest.fixture(scope="module")
def mpc_factory():
    from lmpc.control.airpath import AirpathMPC

    def make(**kw):
        return AirpathMPC(**kw)

    return make


def test_delay_schedule_matches_plant_timing():
    De, w = delay_schedule(0.065, 0.02, 4)
    assert De == 4 and w == [{-4: 1.0}, {-3: 1.0}, {-3: 1.0}, {-3: 1.0}]
    Dv, wv = delay_schedule(0.04, 0.02, 1)
    assert Dv == 2 and wv == [{-2: 1.0}]
    De1, w1 = delay_schedule(0.065, 0.02, 1)          # one sub-step: a 5/15 ms blend
    assert De1 == 4 and w1[0] == pytest.approx({-4: 0.25, -3: 0.75})
    assert delay_schedule(0.0, 0.02, 1) == (0, [{0: 1.0}])


def test_exact_model_reproduces_plant():
    """4 sub-steps of 5 ms, 8 fixed-point iterations and delay states: the plant's own discretization."""
    am = build_airpath_model(n_sub=4, n_fixed_point=8, jit=False)
    pl = _plant()
    x = am.augment(pl.x, [U0[0]] * 4, [U0[1]] * 2)
    d = np.array([N_E, W])
    for c in [(60.0, 30.0)] * 4 + [(50.0, 35.0)] * 5 + [(70.0, 25.0)] * 6:
        x = am.model.step(x, np.array(c), d)
        xp = pl.step(W, c[0], c[1], N_E, n_steps=4)
        np.testing.assert_allclose(x[:8], xp, rtol=1e-9, atol=1e-9)


def test_steady_target_solves_reachable_setpoint():
    am = build_airpath_model(jit=False)
    ss = steady_state(N_E, W, 40.0, 25.0)
    s0 = np.concatenate([ss.x[:5], U0])
    s, res, _ = am.steady_target(s0, N_E, W, ss.outputs["p_im"] * 1e-3, ss.outputs["x_egr"],
                                 np.array([0.0, 20.0]), np.array([80.0, 100.0]), max_iter=30)
    assert res < 1e-3
    np.testing.assert_allclose(s[5:], [40.0, 25.0], atol=0.5)      # 2 fixed-point iterations: small error


def test_step_inside_reachable_set_tracked_offset_free(mpc_factory):
    """A set-point step to a steady state of spec 5.5's reachable set; EGR and VGT both must move (the
    VGT -> air gain changes sign in this region) and the EGR valve -> p_im response is NMP."""
    ss = steady_state(N_E, W, 40.0, 25.0)
    refs = {"p_im_ref": ss.outputs["p_im"] * 1e-3, "chi_ref": ss.outputs["x_egr"], "n_e": N_E, "w_inj": W}
    ctrl = mpc_factory()
    rows = _run(ctrl, refs, 400)                                   # 8 s
    p, chi = np.array([r[0] for r in rows]), np.array([r[1] for r in rows])
    assert abs(p[-1] - refs["p_im_ref"]) < 0.5                     # kPa
    assert abs(chi[-1] - refs["chi_ref"]) < 2e-3
    assert all(r[4].status in ("optimal", "inaccurate") for r in rows)
    assert all(r[4].fallback is None for r in rows)
    # bounds and rate limits of the applied command
    U = np.array([[r[2], r[3]] for r in rows])
    assert np.all(U[:, 0] >= -1e-9) and np.all(U[:, 0] <= 80 + 1e-9)
    assert np.all(U[:, 1] >= 20 - 1e-9) and np.all(U[:, 1] <= 100 + 1e-9)
    dU = np.abs(np.diff(np.vstack([U0, U]), axis=0))
    assert np.all(dU <= 10.0 + 1e-6)
    st = rows[-1][4]
    for key in ("linearize", "update", "solve", "total", "target"):
        assert key in st.timings
    assert {"ff_status", "fb_status", "ff_iterations", "fb_iterations", "u_ff", "u_fb"} <= set(st.info)
    np.testing.assert_allclose(st.info["u_ff"] + st.info["u_fb"], st.u, atol=1e-9)


def test_unreachable_setpoint_saturates_gracefully(mpc_factory):
    refs = {"p_im_ref": 320.0, "chi_ref": 0.45, "n_e": N_E, "w_inj": W}
    ctrl = mpc_factory()
    pl = _plant()
    rows = _run(ctrl, refs, 150, pl)
    U = np.array([[r[2], r[3]] for r in rows])
    assert np.all(np.isfinite(U))
    last = rows[-1][4]
    assert last.info["target_status"] == "unreachable" and last.info["target_residual"] > 1e-2
    assert all(r[4].status in ("optimal", "inaccurate") for r in rows)
    assert np.all(U[:, 0] <= 80 + 1e-9) and np.all(U[:, 1] >= 20 - 1e-9)     # bounded, never beyond
    # no windup: back to a reachable set-point, tracking recovers within a few seconds
    ss = steady_state(N_E, W, 60.0, 27.0)
    refs2 = {"p_im_ref": ss.outputs["p_im"] * 1e-3, "chi_ref": ss.outputs["x_egr"], "n_e": N_E, "w_inj": W}
    rows2 = []
    for _ in range(300):
        st = ctrl.step({"x": pl.x}, refs2)
        pl.step(W, st.u[0], st.u[1], N_E, n_steps=4)
        rows2.append(pl.outputs())
    assert abs(rows2[-1]["p_im_kpa"] - refs2["p_im_ref"]) < 1.0
    assert abs(rows2[-1]["chi_egr"] - refs2["chi_ref"]) < 3e-3
    assert st.info["target_status"] == "reachable"


def test_forced_solver_failure_applies_fallback(mpc_factory, monkeypatch):
    from lmpc.qp.problem import QPSolution, SolveStatus

    refs = {"p_im_ref": 155.0, "chi_ref": 0.2, "n_e": N_E, "w_inj": W}
    ctrl = mpc_factory(fallback="shift")
    _run(ctrl, refs, 5)
    plan_ff = ctrl.ff_mpc.plan["u"].copy()
    failed = QPSolution(status=SolveStatus.MAX_ITERATIONS, x=None, y=None, iterations=1)
    monkeypatch.setattr(ctrl.ff_mpc.backend, "solve", lambda: failed)
    monkeypatch.setattr(ctrl.fb_mpc.backend, "solve", lambda: failed)
    pl = _plant()
    st = ctrl.step({"x": pl.x}, refs)
    assert st.status == "max_iterations"
    assert st.fallback == "ff:shift;fb:shift"
    np.testing.assert_allclose(st.info["u_ff"], np.clip(plan_ff[1], [0, 20], [80, 100]))
    np.testing.assert_allclose(st.plan["u_ff"][:-2], np.clip(plan_ff[1:-1], [0, 20], [80, 100]))   # shifted
    assert np.all(np.isfinite(st.u))
    # a second failure moves on along the same plan
    st = ctrl.step({"x": pl.x}, refs)
    assert st.fallback == "ff:shift;fb:shift" and ctrl.ff_mpc.plan_age == 2
    np.testing.assert_allclose(st.info["u_ff"], np.clip(plan_ff[2], [0, 20], [80, 100]))
    hold = mpc_factory(fallback="hold")
    _run(hold, refs, 3)
    monkeypatch.setattr(hold.ff_mpc.backend, "solve", lambda: failed)
    monkeypatch.setattr(hold.fb_mpc.backend, "solve", lambda: failed)
    u_last = hold.u_prev.copy()
    st = hold.step({"x": pl.x}, refs)
    assert st.fallback == "ff:hold;fb:hold"
    np.testing.assert_allclose(st.u, u_last, atol=1e-9)
    strict = mpc_factory(fallback="raise")
    _run(strict, refs, 2)
    monkeypatch.setattr(strict.ff_mpc.backend, "solve", lambda: failed)
    with pytest.raises(SolverError):
        strict.step({"x": pl.x}, refs)


def test_backend_exception_is_a_recorded_failure_but_a_bug_propagates(mpc_factory, monkeypatch):
    """A solver that raises (RuntimeError, as CasADi/solver bindings do) is a failure like a bad status:
    recorded, fallback applied, finite command. A programming error (TypeError) is not swallowed."""
    refs = {"p_im_ref": 155.0, "chi_ref": 0.2, "n_e": N_E, "w_inj": W}
    ctrl = mpc_factory(fallback="shift")
    _run(ctrl, refs, 3)
    pl = _plant()

    def boom():
        raise RuntimeError("backend crashed")

    monkeypatch.setattr(ctrl.fb_mpc.backend, "solve", boom)
    st = ctrl.step({"x": pl.x}, refs)
    assert st.info["fb_status"] == "numerical_error" and "backend crashed" in st.info["fb_exception"]
    assert st.fallback == "fb:shift" and np.all(np.isfinite(st.u))

    def bug():
        raise TypeError("solve() got an unexpected keyword argument")

    monkeypatch.setattr(ctrl.ff_mpc.backend, "solve", bug)
    with pytest.raises(TypeError):
        ctrl.step({"x": pl.x}, refs)


def test_qp_and_ipopt_agree_on_short_step(mpc_factory):
    ss = steady_state(N_E, W, 60.0, 27.0)
    refs = {"p_im_ref": ss.outputs["p_im"] * 1e-3, "chi_ref": ss.outputs["x_egr"], "n_e": N_E, "w_inj": W}
    qp = _run(mpc_factory(solver="clarabel", solver_options={"tol": "mid"}), refs, 25)
    ip = _run(mpc_factory(variant="ipopt"), refs, 25)
    Uq = np.array([[r[2], r[3]] for r in qp])
    Ui = np.array([[r[2], r[3]] for r in ip])
    assert np.max(np.abs(Uq - Ui)) < 1.5          # % of actuator travel, RTI vs converged NLP
    pq, pi = np.array([r[0] for r in qp]), np.array([r[0] for r in ip])
    assert np.max(np.abs(pq - pi)) < 0.3          # kPa
    assert all(r[4].info["ff_status"] in ("optimal", "inaccurate") for r in ip)


# ---------------------------------------------------------------- backends on the same airpath QPs
def _record_airpath_problems(ctrl, refs, steps, every, on_step=None):
    """Run the loop and record (OCP, linearization, parameters) of both sub-controllers every ``every``-th
    step (their public ``last_linearization`` and ``last_params``); ``on_step(ctrl)`` after every step."""
    rec = []
    pl = _plant()
    ctrl.reset({"x": pl.x}, refs, u0=U0)
    for k in range(steps):
        st = ctrl.step({"x": pl.x}, refs)
        if k % every == 0:
            for mpc in (ctrl.ff_mpc, ctrl.fb_mpc):
                rec.append((mpc.ocp, mpc.last_linearization,
                            {n: np.array(v, copy=True) for n, v in mpc.last_params.items()}))
        if on_step is not None:
            on_step(ctrl)
        pl.step(W, st.u[0], st.u[1], N_E, n_steps=4)
    return rec


def test_the_airpath_is_two_linearized_mpcs(mpc_factory):
    """The composition: a positional feed-forward and a velocity-form feedback :class:`lmpc.LinearizedMPC`
    on the airpath's two OCPs (the IPOPT variant: two :class:`lmpc.NMPC`), sharing one Jacobian schedule."""
    from lmpc import NMPC, LinearizedMPC

    ctrl = mpc_factory()
    assert isinstance(ctrl.ff_mpc, LinearizedMPC) and isinstance(ctrl.fb_mpc, LinearizedMPC)
    assert ctrl.ff_mpc.ocp is ctrl.ocp_ff and ctrl.fb_mpc.ocp is ctrl.ocp_fb
    assert ctrl.ocp_ff.form == "positional" and ctrl.ocp_fb.form == "velocity"
    assert ctrl.ff_mpc.jacobian_every == 10 and ctrl.ff_mpc.jacobian_tol == 0.5
    cond = mpc_factory(condensed=True, solver="qpsolvers:daqp")
    assert cond.ff_mpc.transcription == "condensed" and cond.fb_mpc.transcription == "condensed"
    ip = mpc_factory(variant="ipopt")
    assert isinstance(ip.ff_mpc, NMPC) and isinstance(ip.fb_mpc, NMPC)
    # the feedback reuses the feed-forward's Jacobians: A is the same object, E = [E_ff, B_ff]
    ss = steady_state(N_E, W, 60.0, 27.0)
    refs = {"p_im_ref": ss.outputs["p_im"] * 1e-3, "chi_ref": ss.outputs["x_egr"], "n_e": N_E, "w_inj": W}
    _run(ctrl, refs, 3)
    lf, lb = ctrl.ff_mpc.last_linearization, ctrl.fb_mpc.last_linearization
    assert lb.A is lf.A
    np.testing.assert_array_equal(lb.E, np.concatenate([lf.E, lf.B], axis=2))


def test_frozen_jacobian_updates_equal_full_updates(mpc_factory):
    """With frozen Jacobians the sub-controllers rewrite only q, l, u (the backend receives no matrix); every
    such QP equals the full update of a fresh transcription of the same linearization, and the shortcut is
    taken."""
    from lmpc.qp.transcription import SparseTranscription

    ss = steady_state(N_E, W, 60.0, 27.0)
    refs = {"p_im_ref": ss.outputs["p_im"] * 1e-3 + 8.0, "chi_ref": ss.outputs["x_egr"], "n_e": N_E, "w_inj": W}
    checked = {"airpath_ff": 0, "airpath_fb": 0}
    mismatches = []

    def check(ctrl):
        for mpc in (ctrl.ff_mpc, ctrl.fb_mpc):
            if mpc.backend.last_update_matrices:          # P or A sent: a full update
                continue
            full = SparseTranscription(mpc.ocp, scaling=True).update(mpc.last_linearization, mpc.last_params)
            for f in ("q", "l", "u", "P", "A"):
                a, b = getattr(mpc.qp, f), getattr(full, f)
                a, b = (a, b) if f in "qlu" else (a.toarray(), b.toarray())
                if not np.allclose(a, b, rtol=1e-12, atol=1e-9):
                    mismatches.append((mpc.ocp.name, f, float(np.max(np.abs(a - b)))))
            checked[mpc.ocp.name] += 1

    _record_airpath_problems(mpc_factory(), refs, 60, 1000, on_step=check)
    assert not mismatches, mismatches[:5]
    assert min(checked.values()) >= 10, checked


def test_every_backend_solves_the_recorded_airpath_qps_alike(mpc_factory):
    """The same recorded feed-forward and feedback QPs (a set-point step), sparse and condensed, solved by
    every installed backend at tol "mid" (with the airpath's backend defaults): the first moves agree with a tight reference to far below the
    actuator resolution, so backends differ in the closed loop only by their tolerance."""
    from lmpc.control.airpath import default_solver_options
    from lmpc.qp.backends import available_solvers, make_solver
    from lmpc.qp.condensed import CondensedTranscription
    from lmpc.qp.transcription import SparseTranscription

    ss = steady_state(N_E, W, 60.0, 27.0)
    refs = {"p_im_ref": ss.outputs["p_im"] * 1e-3, "chi_ref": ss.outputs["x_egr"], "n_e": N_E, "w_inj": W}
    rec = _record_airpath_problems(mpc_factory(), refs, 40, 8)
    assert len(rec) == 10
    names = [s for s in ("osqp", "clarabel", "qpsolvers:daqp", "qpsolvers:proxqp", "qpsolvers:piqp",
                         "qpsolvers:quadprog") if s in available_solvers()]
    for ocp, lin, params in rec:
        sparse = SparseTranscription(ocp, scaling=True)
        qp = sparse.update(lin, params)
        ref = make_solver("clarabel", tol=1e-10)
        ref.setup(qp)
        u_ref = sparse.solution(ref.solve()).u
        cond = CondensedTranscription(ocp, scaling=True)
        cqp = cond.update(lin, params)
        for name in names:
            for tr, prob in (("sparse", qp), ("condensed", cqp)):
                if name == "qpsolvers:quadprog" and tr == "sparse":
                    continue                 # needs a positive definite Hessian (the states have none)
                opts = default_solver_options(name)
                opts.update(tol="mid", warm_start=False)
                if name == "osqp":
                    opts.update(max_iter=20000, polish=True)
                s = make_solver(name, **opts)
                s.setup(prob)
                sol = s.solve()
                assert sol.status.value == "optimal", (name, tr, ocp.name, sol.status)
                u = (sparse if tr == "sparse" else cond).solution(sol).u
                np.testing.assert_allclose(u, u_ref, atol=0.02, err_msg=f"{name} {tr} {ocp.name}")


def test_exact_backends_give_the_osqp_closed_loop(mpc_factory):
    """An active-set solver that solves every QP exactly (DAQP) and OSQP at its closed-loop tolerance hold
    the same steady operating point: no slow drift of the feedback correction (it was the truncated
    cylinder-temperature fixed point of the prediction model, see docs/airpath.md)."""
    from lmpc.qp.backends import available_solvers

    if "qpsolvers:daqp" not in available_solvers():
        pytest.skip("daqp not installed")
    refs = {"p_im_ref": 153.7, "chi_ref": 0.209, "n_e": N_E, "w_inj": W}
    out = {}
    for name in ("osqp", "qpsolvers:daqp"):
        rows = _run(mpc_factory(solver=name), refs, 300)
        out[name] = np.array([[r[2], r[3]] for r in rows])
        fb = np.array([r[4].info["u_fb"] for r in rows])
        assert np.max(np.abs(fb[-50:] - fb[-1])) < 0.05          # the correction has settled
    np.testing.assert_allclose(out["osqp"][-1], out["qpsolvers:daqp"][-1], atol=0.2)


# ---------------------------------------------------------------- whole traces (slow: -m slow)
@pytest.mark.slow
@pytest.mark.parametrize("variant", ["qp", "ipopt"])
def test_tracking_over_case_study_and_whtc_excerpt(variant):
    """The whole case study and a 200 s WHTC excerpt in the closed loop (map set-points): finite,
    admissible commands, no fallback, IPOPT nearly always optimal, and tracking RMSE of the QP variant
    bounded (the QP's per-excerpt values are in docs/airpath.md)."""
    from lmpc.control.airpath import AirpathMPC
    from lmpc.cycles import load_cycle
    from lmpc.sim import run_closed_loop
    from lmpc.sim.metrics import tracking_metrics

    for trace, start, dur in (("case-study", None, None), ("whtc", 100.0, 200.0)):
        ctrl = AirpathMPC(variant=variant)
        res = run_closed_loop(load_cycle(trace), ctrl, t_start=start, duration=dur, progress=False)
        st = res.layer_stats("airpath")
        m = tracking_metrics(res)
        U = np.column_stack([res["u_egr_cmd"], res["u_vgt_cmd"]])
        assert np.all(np.isfinite(U))
        assert np.all(U[:, 0] >= -1e-9) and np.all(U[:, 0] <= 80 + 1e-9)
        assert np.all(U[:, 1] >= 20 - 1e-9) and np.all(U[:, 1] <= 100 + 1e-9)
        assert st["fallbacks"] == 0, (trace, st["fallbacks"])
        usable = sum(v for k, v in st["statuses"].items() if k in ("optimal", "inaccurate"))
        assert usable >= 0.99 * st["steps"], (trace, st["statuses"])
        assert np.isfinite(m["rmse_pim_kpa"]) and np.isfinite(m["rmse_chi_egr"])
        if trace == "case-study":
            assert m["rmse_pim_kpa"] < 8.0 and m["rmse_chi_egr"] < 0.006, m


# ---------------------------------------------------------------- multi-rate linearization (speed)
def test_relinearize_every_freezes_the_qp_matrices_between_relinearizations(mpc_factory):
    """With ``relinearize_every=k`` the Jacobians are evaluated every k steps only: in between both QPs
    keep bit-identical ``P``/``A`` (OSQP receives only q, l, u: no refactorization) while the affine terms
    come from the nonlinear model along the shifted plan; the closed loop tracks like the every-step RTI."""
    from lmpc.control.airpath import AirpathWeights
    from lmpc.errors import ConfigurationError

    with pytest.raises(ConfigurationError):
        mpc_factory(relinearize_every=0)
    ss = steady_state(N_E, W, 40.0, 25.0)
    refs = {"p_im_ref": ss.outputs["p_im"] * 1e-3, "chi_ref": ss.outputs["x_egr"], "n_e": N_E, "w_inj": W}
    k = 4
    # the uniform 0.2-s grid (the grid's own frozen-Jacobian test is below)
    uniform = {"ff_stage_steps": None, "weights": AirpathWeights.previous(), "fb_reference": "ff_prediction"}
    ctrl = mpc_factory(relinearize_every=k, relinearize_tol=np.inf, **uniform)   # the period only (no trigger)
    assert ctrl.config()["relinearize_every"] == k
    pl = _plant()
    ctrl.reset({"x": pl.x}, refs, u0=U0)
    sent = []
    rows = []
    for _ in range(3 * k + 1):
        st = ctrl.step({"x": pl.x}, refs)
        sent.append((list(ctrl.ff_mpc.backend.last_update_matrices),
                     list(ctrl.fb_mpc.backend.last_update_matrices)))
        lin = ctrl.ff_mpc.last_linearization
        F = ctrl.ff_model.model.jacobians(lin.X[:-1], lin.U, np.tile([N_E, W], (ctrl.N, 1)))[0]
        np.testing.assert_allclose(lin.F, F, rtol=1e-12)                  # values always fresh
        pl.step(W, st.u[0], st.u[1], N_E, n_steps=4)
        rows.append(st)
    for i, (ff_m, fb_m) in enumerate(sent[1:], start=1):
        if i % k:
            assert ff_m == [] and fb_m == [], (i, ff_m, fb_m)
    assert any(m for m, _ in sent[1:])                                    # and refreshed at i % k == 0
    # the defaults (every 10 steps, or when the plan moved > 0.5 %) track like the classical RTI
    # (Jacobians every step) on the 8 s set-point step; every 10 steps without the trigger doubled the
    # EGR-rate RMSE of this transient
    out = {}
    for kk, kw in ((1, {"relinearize_every": 1}), (10, {})):
        r = _run(mpc_factory(**kw, **uniform), refs, 400)
        out[kk] = np.array([[x[0], x[1]] for x in r])
    assert abs(out[10][-1, 0] - out[1][-1, 0]) < 0.2 and abs(out[10][-1, 1] - out[1][-1, 1]) < 5e-4
    ref = np.array([refs["p_im_ref"], refs["chi_ref"]])
    e1 = np.sqrt(np.mean((out[1] - ref) ** 2, axis=0))
    e10 = np.sqrt(np.mean((out[10] - ref) ** 2, axis=0))
    np.testing.assert_allclose(e10, e1, rtol=0.05)


@pytest.mark.parametrize("preset", ["default", "stabilized"])
def test_whtc_window_keeps_egr_loop_after_unreachable_target(preset):
    """Regression (WHTC 505-530 s, baseline loop): a full-load set-point left the warm-started steady-state
    target stuck in a far basin (residual ~10 even at idle), the feed-forward pulled the VGT open and the
    EGR rate collapsed (chi < half its set-point for 3 s, RMSE 0.071).  The target now retries from the
    measured operating point.  The opt-in ``stabilized()`` keeps the loop too (measured: 0 s, RMSE 0.0143
    against the default's 0.0120)."""
    from lmpc.control.airpath import AirpathMPC
    from lmpc.control.baseline import MapSupervisor
    from lmpc.cycles import load_cycle
    from lmpc.sim.loop import run_closed_loop
    from lmpc.studies.reproduce import run_table

    ctrl = AirpathMPC(variant="qp", solver="osqp") if preset == "default" else AirpathMPC.stabilized()
    res = run_closed_loop(load_cycle("whtc"), ctrl, supervisor=MapSupervisor(),
                          emissions=None, t_start=505.0, duration=25.0, progress=False)
    d = run_table(res)
    below = float(((d.chi_egr < 0.5 * d.chi_ref) & (d.chi_ref > 0.02)).sum()) * 0.02
    rmse = float(np.sqrt(np.mean((d.chi_egr - d.chi_ref) ** 2)))
    assert below < 0.5 and rmse < 0.03, (below, rmse)
    assert set(d.airpath_status.unique()) <= {"optimal", "inaccurate"}


# ---------------------------------------------------------------------------------------------- long horizon
def test_long_horizon_grid_setup_and_validation(mpc_factory):
    from lmpc.control.airpath import LONG_FF_STAGE_STEPS, AirpathMPC
    from lmpc.errors import ConfigurationError

    assert mpc_factory().ocp_ff.uniform and mpc_factory().N_ff == 10          # the default: 0.2 s
    ctrl = AirpathMPC.long_horizon()
    assert ctrl.ocp_ff.stage_steps.tolist() == list(LONG_FF_STAGE_STEPS)
    assert ctrl.ocp_ff.horizon_steps * ctrl.dt == pytest.approx(1.0)          # a 1-s horizon, 11 stages
    assert ctrl.ocp_fb.N == 10 and ctrl.ocp_fb.uniform
    assert ctrl.config()["ff_stage_steps"] == list(LONG_FF_STAGE_STEPS)
    # the stage of the FF plan covering each 20-ms step of the feedback horizon
    assert ctrl._stage_of.tolist() == [0, 1, 2, 3, 3, 4, 4, 5, 5, 5, 6]
    for bad in ([1, 0, 2], [[1, 2]], [1.5, 2]):
        with pytest.raises(ConfigurationError, match="ff_stage_steps"):
            mpc_factory(ff_stage_steps=bad)


def test_grid_linearization_is_the_rollout_with_chained_stage_jacobians(mpc_factory):
    """The FF expansion trajectory is the nonlinear 20-ms rollout of the shifted plan (stage values exact); the
    stage Jacobians A^m, sum A^j B equal the exact chained ones at a steady state (where the stage start's
    Jacobian holds through the stage)."""
    from lmpc.linearize import linearize

    ctrl = mpc_factory(ff_stage_steps="long")
    am = ctrl.ff_model
    pl = _plant()
    x = am.augment(pl.x, [U0[0]] * 4, [U0[1]] * 2)
    rng = np.random.default_rng(2)
    Nf = ctrl.N_ff
    U = np.array(U0) + rng.uniform(-3, 3, size=(Nf, 2))
    D = np.tile([N_E, W], (Nf, 1))
    X = np.tile(x, (Nf + 1, 1))
    lin = ctrl._linearize_grid(X, U, D, True)
    ref = ctrl.ocp_ff.stage_values(lin.X[:-1], U, D)
    np.testing.assert_allclose(lin.F, ref, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(lin.X[1:], lin.F, rtol=0, atol=0)              # a consistent expansion
    # at a steady state (held inputs) the first-step Jacobians held through the stage are the exact chain
    Uss = np.tile(U0, (Nf, 1))
    Xss = np.tile(x, (Nf + 1, 1))
    l1 = ctrl._linearize_grid(Xss, Uss, D, True)
    ex = linearize(am.model, l1.X, Uss, D, stage_steps=ctrl.ff_steps)
    for k in range(3):      # the first stages start from (nearly) the same state
        np.testing.assert_allclose(l1.B[k], ex.B[k], rtol=1e-6, atol=1e-6 * np.abs(ex.B[k]).max())
    # frozen step: same Jacobian objects, fresh values
    l2 = ctrl._linearize_grid(X, U + 0.1, D, False)
    assert l2.A is l1.A and not np.allclose(l2.F, l1.F)


def test_long_horizon_settles_p_im_faster_than_the_open_loop_step(mpc_factory):
    """The issue's case: VGT +10 % at 1200 rpm / 100 mg (a steady state of the plant, so reachable): with the
    1-s FF horizon p_im enters and stays in its 10 % band before the open-loop actuator step does (measured
    3.1 s against 4.1 s), where the 0.2-s default is slower than the open loop (5.6 s), without steady-state
    error."""
    from lmpc.control.airpath import AirpathMPC
    from lmpc.studies.airpath_steps import run_case

    u0 = [72.22814964065203, 29.02840484792005]
    s0 = steady_state(N_E, W, *u0)
    s1 = steady_state(N_E, W, u0[0], u0[1] + 10.0)
    case = {"n_e": N_E, "w_inj": W, "kind": "joint", "u0": u0, "u1": [u0[0], u0[1] + 10.0],
            "p0": s0.outputs["p_im_kpa"], "chi0": s0.outputs["chi_egr"], "p1": s1.outputs["p_im_kpa"],
            "chi1": s1.outputs["chi_egr"]}
    ol = run_case(case, None, T=6.0)
    mp = run_case(case, AirpathMPC.long_horizon(), T=6.0)
    old = run_case(case, mpc_factory(), T=6.0)
    assert mp["settle_pim_s"] < 0.85 * ol["settle_pim_s"] and ol["settle_pim_s"] < old["settle_pim_s"]
    assert mp["steady_error_pim_kpa"] < 0.5 and mp["steady_error_chi"] < 1e-3
    assert mp["fallbacks"] == 0


# ------------------------------------------------------------------ opt-in stabilization and offset-free tracking
def _case_1400_joint_up():
    """The bench's case that diverges with the default (1400 rpm / 187.5 mg, joint step up)."""
    from lmpc.studies.airpath_steps import step_cases

    (case,) = step_cases([(1400.0, 187.5)], kinds=("joint",), directions=(1,))
    return case


def test_terminal_state_and_integral_options_validation_and_config(mpc_factory):
    from lmpc.errors import ConfigurationError

    for nm in ("ff_terminal_state", "fb_terminal_state", "setpoint_integral"):
        for bad in (-1.0, float("nan"), float("inf"), "10", True, None):
            with pytest.raises(ConfigurationError, match=nm):
                mpc_factory(**{nm: bad})
    c = mpc_factory()
    assert c.config()["ff_terminal_state"] == 0.0 and c.config()["setpoint_integral"] == 0.0
    assert "terminal_state" not in [t.name for t in c.ocp_ff.terms + c.ocp_fb.terms]     # default unchanged
    s = mpc_factory(ff_terminal_state=10.0, fb_terminal_state=5.0, setpoint_integral=0.1)
    assert s.config()["fb_terminal_state"] == 5.0
    assert "terminal_state" in [t.name for t in s.ocp_ff.terms] and "terminal_state" in [t.name for t in s.ocp_fb.terms]
    from lmpc.control.airpath import STABILIZED, AirpathMPC

    cfg = AirpathMPC.stabilized(setpoint_integral=0.2).config()
    assert cfg["ff_terminal_state"] == STABILIZED["ff_terminal_state"] > 0 and cfg["setpoint_integral"] == 0.2


def test_default_diverges_and_fb_terminal_state_stabilizes_it(mpc_factory):
    """1400 rpm / 187.5 mg, joint step up: the default's feedback (0.2-s velocity-form MPC) destabilizes the
    turbo's slow mode (p_im runs to ~400 kPa for a 265-kPa target); with the feedback's terminal cost on the
    FF's predicted state (fb_terminal_state) the loop stays within the step's range."""
    from lmpc.studies.airpath_steps import run_case

    case = _case_1400_joint_up()
    old = run_case(case, mpc_factory(), T=10.0)
    new = run_case(case, mpc_factory(fb_terminal_state=10.0), T=10.0)
    assert old["steady_error_pim_kpa"] > 30.0                     # the divergence (measured ~70 kPa at 10 s)
    assert new["steady_error_pim_kpa"] < 2.0 and new["steady_error_chi"] < 2e-3 and new["fallbacks"] == 0


def test_setpoint_integral_removes_the_steady_offset(mpc_factory):
    """1100 rpm / 62.5 mg, p_im step down: with both terminal costs the loop is stable but stops 1.3 kPa short of
    the target at 6 s (the 0.2-s FF's own stationary point); the set-point integral (conditional, frozen while
    the target of the shifted set-points is unreachable) removes the offset; a reset forgets the integral."""
    from lmpc.control.airpath import _INTEGRAL_LIMIT
    from lmpc.studies.airpath_steps import run_case, step_cases

    (case,) = step_cases([(1100.0, 62.5)], kinds=("p_im",), directions=(-1,))
    without = run_case(case, mpc_factory(ff_terminal_state=10.0, fb_terminal_state=10.0), T=6.0)
    ctrl = mpc_factory(ff_terminal_state=10.0, fb_terminal_state=10.0, setpoint_integral=0.3)
    r = run_case(case, ctrl, T=6.0)
    assert without["steady_error_pim_kpa"] > 1.0                     # measured 1.30 kPa
    assert r["steady_error_pim_kpa"] < 0.3 and r["steady_error_chi"] < 1e-3 and r["fallbacks"] == 0
    assert np.all(np.abs(ctrl._sp_int) <= _INTEGRAL_LIMIT) and np.any(ctrl._sp_int != 0.0)
    ctrl.reset({"x": _plant().x}, {"p_im_ref": 100.0, "chi_ref": 0.1, "n_e": N_E, "w_inj": W})
    assert np.all(ctrl._sp_int == 0.0)


# ---------------------------------------------------------------------------------------------- one MPC on the measured state
def test_fast_tracking_structure_and_validation(mpc_factory):
    from lmpc.control.airpath import FAST_TRACKING, LONG_FF_STAGE_STEPS, AirpathMPC
    from lmpc.errors import ConfigurationError

    ctrl = AirpathMPC.fast_tracking()
    assert ctrl.structure == "state_feedback" and ctrl.fb_mpc is None            # one QP per step
    assert ctrl.ocp_ff.stage_steps.tolist() == list(LONG_FF_STAGE_STEPS)
    terms = {t.name: t for t in ctrl.ocp_ff.terms}
    assert terms["chi_band"].kind == "soft" and terms["l1_pim"].kind == "l1"
    # the tracking and the 1-norm weighted by the length of the stage each boundary ends (one term each)
    for nm in ("track", "l1_pim"):
        assert terms[nm].expr.steps.tolist() == list(range(1, len(LONG_FF_STAGE_STEPS) + 1))
        assert terms[nm].step_weights.tolist() == list(LONG_FF_STAGE_STEPS)
    cfg = ctrl.config()
    assert {k: cfg[k] for k in FAST_TRACKING if k != "ff_stage_steps"} == {k: v for k, v in FAST_TRACKING.items()
                                                                          if k != "ff_stage_steps"}
    assert cfg["weights"]["s_u"] == [1e-3, 1e-3]
    assert "chi_band" not in {t.name for t in mpc_factory().ocp_ff.terms}           # the default: the paper's
    with pytest.raises(ConfigurationError, match="structure"):
        mpc_factory(structure="single")
    for nm, bad in (("chi_band", -0.01), ("chi_band", float("nan")), ("l1_pim", -1.0), ("l1_pim", True)):
        with pytest.raises(ConfigurationError, match=nm):
            mpc_factory(**{nm: bad})


def test_state_feedback_applies_the_first_move_planned_from_the_measured_state(mpc_factory):
    """No internal model: the plan starts at the measurement (its first state is the augmented plant state),
    the applied command is the FF's first move, and no feedback correction exists."""
    ctrl = mpc_factory(structure="state_feedback")
    pl = _plant()
    refs = {"p_im_ref": 150.0, "chi_ref": 0.15, "n_e": N_E, "w_inj": W}
    rows = _run(ctrl, refs, 5, pl)
    st = rows[-1][4]
    np.testing.assert_array_equal(st.u, st.info["u_ff"])
    np.testing.assert_array_equal(st.info["u_fb"], 0.0)
    xm = pl.x.copy()
    xm[0] += 2000.0                  # a measured p_im 2 kPa off the plant's (below the composition's re-sync)
    x = ctrl.ff_model.augment(xm, ctrl._hist_e, ctrl._hist_v)
    assert abs(ctrl.step({"x": xm}, refs).plan["x_ff"][0][0] - x[0]) < 50.0          # OSQP's tolerance on x_0 = x
    comp = mpc_factory()            # the composition plans from its internal model, which ignores the measurement
    _run(comp, refs, 5, _plant())
    assert abs(comp.step({"x": xm}, refs).plan["x_ff"][0][0] - x[0]) > 1500.0


def test_fast_tracking_settles_p_im_at_half_the_open_loop_time_with_chi_in_its_band(mpc_factory):
    """1400 rpm / 125 mg, p_im step up (6 %) to a steady state of the plant: fast_tracking settles p_im in well under
    half the open-loop actuator step's time (measured 0.96 s against 3.34 s) with chi within its band (0.004)
    of the set-point throughout; without the band and the 1-norm (chi held by its quadratic weight alone) p_im
    settles slower (1.10 s) and chi leaves its band for 1.28 s."""
    from lmpc.control.airpath import AirpathMPC
    from lmpc.studies.airpath_steps import run_case, step_cases

    (case,) = step_cases([(1400.0, 125.0)], kinds=("p_im",), directions=(1,))
    ol = run_case(case, None, T=4.0)
    fast = run_case(case, AirpathMPC.fast_tracking(), T=4.0)
    no_band = run_case(case, AirpathMPC.fast_tracking(chi_band=0.0, l1_pim=0.0), T=4.0)
    assert fast["settle_pim_s"] < 0.5 * ol["settle_pim_s"], (fast["settle_pim_s"], ol["settle_pim_s"])
    assert fast["settle_chi_s"] <= 0.1 and fast["overshoot_pim_kpa"] < 0.1 * abs(case["p1"] - case["p0"])
    assert fast["steady_error_pim_kpa"] < 0.5 and fast["fallbacks"] == 0
    assert fast["settle_pim_s"] < no_band["settle_pim_s"], (fast["settle_pim_s"], no_band["settle_pim_s"])
    assert no_band["settle_chi_s"] > 0.5, no_band["settle_chi_s"]


def test_make_airpath_presets_and_errors():
    from lmpc.control.airpath import AIRPATH_PRESETS, make_airpath
    from lmpc.errors import ConfigurationError

    assert AIRPATH_PRESETS[0] == "fast"
    assert make_airpath().structure == "state_feedback" and make_airpath().chi_band == 0.004
    paper = make_airpath("paper")
    assert paper.structure == "composition" and paper.N_ff == 10 and paper.fb_mpc is not None
    assert make_airpath("stabilized").fb_terminal_state == 10.0 and make_airpath("long").N_ff == 11
    assert make_airpath("fast", chi_band=0.0).chi_band == 0.0                 # keywords override the preset
    with pytest.raises(ConfigurationError, match="airpath preset must be one of"):
        make_airpath("slow")


def test_lmpc_airpath_preset_sets_the_closed_loops_default(monkeypatch):
    from lmpc.case import parse_case
    from lmpc.control.airpath import default_airpath_preset, make_airpath
    from lmpc.errors import ConfigurationError

    monkeypatch.delenv("LMPC_AIRPATH_PRESET", raising=False)
    assert default_airpath_preset() == "fast"
    monkeypatch.setenv("LMPC_AIRPATH_PRESET", "paper")
    assert make_airpath().structure == "composition" and make_airpath("fast").structure == "state_feedback"
    opts = parse_case({"airpath": {"weights": {"q_pim": 0.1}}}).airpath.options(0.02)
    assert opts["preset"] == "paper" and opts["weights"].s_u.tolist() == [1e-2, 1e-2]
    assert parse_case({"airpath": {"preset": "fast"}}).airpath.options(0.02)["preset"] == "fast"   # explicit wins
    monkeypatch.setenv("LMPC_AIRPATH_PRESET", "slow")
    with pytest.raises(ConfigurationError, match="LMPC_AIRPATH_PRESET must be one of"):
        make_airpath()


def test_refinement_on_demand_holds_chi_through_a_whtc_tip_in():
    """WHTC 1425-1440 s (baseline loop, a tip-in to 250 mg at 880-1170 rpm with p_im up to 50 kPa below its
    set-point): at OSQP's loose tolerance fast_tracking closes the EGR valve and chi stays below half its
    set-point for 3.0 s at load; with ``refine_tol="mid"`` (the FF QP re-solved at 1e-6 while the chi band is
    violated) it holds chi, as the exact solution does (0.14 s; Clarabel 0.34 s)."""
    from lmpc.control.airpath import make_airpath
    from lmpc.control.baseline import MapSupervisor
    from lmpc.cycles import load_cycle
    from lmpc.errors import ConfigurationError
    from lmpc.sim.loop import run_closed_loop
    from lmpc.studies.reproduce import run_table

    below = {}
    for tol in (None, "mid"):
        ctrl = make_airpath("fast", refine_tol=tol)
        res = run_closed_loop(load_cycle("whtc"), ctrl, supervisor=MapSupervisor(), emissions=None, t_start=1425.0,
                              duration=15.0, progress=False)
        d = run_table(res)
        below[tol] = float(((d.chi_egr < 0.5 * d.chi_ref) & (d.w_inj_mg > 50)).sum()) * 0.02
        assert set(d.airpath_status.unique()) <= {"optimal", "inaccurate"}
    assert below[None] > 2.0 and below["mid"] < 0.5, below
    assert ctrl.config()["refine_tol"] == 1e-6 and ctrl.ff_mpc.refine_tol == 1e-6
    with pytest.raises(ConfigurationError, match="refine_slack"):
        make_airpath("fast", refine_tol="mid", refine_slack=-1.0)
    with pytest.raises(ConfigurationError, match="refine_tol needs a backend"):
        make_airpath("fast", refine_tol="mid", solver="clarabel")
