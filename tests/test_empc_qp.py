"""The EMPC built on LinearizedMPC solves the QP it should: every step's plan equals an independent solve of
the paper OCP linearized along the shifted plan (lmpc.linearize + a fresh transcription + a reference
backend), the applied move is its clipped first input (projected onto the reachable set when asked), and
the projected move is the next step's previous input.  Any prediction-model size (the RNN alone, nx = 2, or
behind the airpath lags, nx = 4)."""

from __future__ import annotations

import numpy as np
import pytest
from problems import solve_reference
from test_empc import MEAS, FlatMaps, toy_rnn

from lmpc.control.empc import EMPC_MAX_ITER, EconomicMPC
from lmpc.linearize import linearize, shift
from lmpc.qp.transcription import SparseTranscription

SPAN = np.array([100.0, 0.2, 100.0])          # input nominal magnitudes (p_im kPa, chi, w_inj mg)


def _measure(x, w=100.0):
    m = {**MEAS, "nox_ppm": x[0], "soot_pct": x[1], "w_inj_trg": w}
    if x.size == 4:
        m.update({"p_im_kpa": x[2], "chi_egr": x[3]})
    return m


def _reference_qp(emp, prev, params):
    """The step's QP written and solved without the controller: expansion = the previous plan shifted (the
    measured state held on the first step), inputs clipped to the step's bounds."""
    ocp = emp.ocp
    N, x0 = ocp.N, params["x0"]
    lo, hi = params["u_lo"], params["u_hi"]
    if prev is None:
        X = np.tile(x0, (N + 1, 1))
        U = np.tile(params["u_prev"], (N, 1))
    else:
        X, U = shift(prev["x"], prev["u"], x0)
    U = np.clip(U, lo, hi)
    lin = linearize(ocp.model, X, U, params["d"], outputs=False)
    tr = SparseTranscription(ocp, scaling=True)
    return tr.solution(solve_reference(tr.update(lin, params)))


@pytest.mark.parametrize("lag", [None, (2.0, 0.1)])
@pytest.mark.parametrize("soot_limit", [None, 2.2])
def test_every_rti_step_is_the_independent_qp(lag, soot_limit):
    emp = EconomicMPC(toy_rnn(), FlatMaps(), variant="rti", solver="clarabel", solver_options={"tol": 1e-10},
                      eta=0.01, soot_limit=soot_limit, airpath_lag_s=lag, reachable_set=False)
    model = emp.model
    assert model.nx == (2 if lag is None else 4)
    x = np.array([600.0, 2.0, 180.0, 0.22][:model.nx])
    for k, w in enumerate((100.0, 100.0, 80.0, 80.0, 120.0, 120.0)):
        prev = None if emp.plan is None else {key: v.copy() for key, v in emp.plan.items()}
        s = emp.step(_measure(x, w))
        assert s.status == "optimal" and s.fallback is None
        params = {key: (v.copy() if isinstance(v, np.ndarray) else v) for key, v in emp.ocp_params.items()}
        want = _reference_qp(emp, prev, params)
        np.testing.assert_allclose(s.plan["u"] / SPAN, want.u / SPAN, atol=1e-6, err_msg=f"step {k}")
        np.testing.assert_allclose(s.plan["x"], want.x, rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(s.u, np.clip(want.u[0], params["u_lo"][0], params["u_hi"][0]), rtol=1e-7,
                                   atol=1e-7)
        if soot_limit is not None:
            np.testing.assert_allclose(s.plan["soot_slack"], want.slacks["soot"].ravel(), atol=1e-6)
        x = model.step(x, s.u, [MEAS["N_e"]])


class _Shrink:
    """A reachable set stand-in (ASSUMED): p_im at most 190 kPa, chi at most 0.21."""

    def project(self, n_e, w, p, c):
        return min(p, 190.0), min(c, 0.21)


def test_projected_move_is_the_next_previous_input():
    emp = EconomicMPC(toy_rnn(), FlatMaps(), variant="rti", eta=0.01, reachable_set=False)
    emp._reach = _Shrink()
    s0 = emp.step(MEAS)
    assert s0.u[0] <= 190.0 and s0.u[1] <= 0.21 and s0.info["reachable_projected"]
    emp.step(MEAS)
    np.testing.assert_array_equal(emp.ocp_params["u_prev"], s0.u)      # the rate penalty saw the projection
    h = EconomicMPC(toy_rnn(), FlatMaps(), variant="rti", eta=0.01, reachable_set=False, fallback="hold")
    h._reach = _Shrink()
    a = h.step(MEAS)
    h.force_failure(1)
    b = h.step(MEAS)
    assert b.fallback == "hold"
    np.testing.assert_array_equal(b.u, a.u)                              # held: the projected input


@pytest.mark.parametrize("lag", [None, (2.0, 0.1)])
def test_sqp_plan_is_a_rollout_of_the_prediction_model(lag):
    emp = EconomicMPC(toy_rnn(), FlatMaps(), variant="sqp", eta=0.01, soot_limit=2.2, airpath_lag_s=lag,
                      reachable_set=False)
    x = np.array([600.0, 2.0, 180.0, 0.22][:emp.model.nx])
    s = emp.step(_measure(x))
    X, U = s.plan["x"], s.plan["u"]
    for k in range(emp.N):
        x = emp.model.step(x, U[k], [MEAS["N_e"]])
        np.testing.assert_allclose(X[k + 1], x, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(s.plan["soot_slack"], np.maximum(0.0, X[1:, 1] - 2.2), atol=1e-12)
    J, Xn = emp.nonlinear_cost(U)
    np.testing.assert_allclose(Xn, X, rtol=1e-12)
    assert J == pytest.approx(s.info["sqp_cost"], rel=1e-12)


def test_iteration_limit_default_and_override():
    """The EMPC's backend runs to EMPC_MAX_ITER unless the options say otherwise; a stop at the limit is
    recorded and the declared fallback applied (a finite move, never the unconverged iterate)."""
    emp = EconomicMPC(toy_rnn(), FlatMaps(), eta=0.01, soot_limit=2.2, reachable_set=False)
    assert EMPC_MAX_ITER == 5000 and emp.controller._solver.max_iter == EMPC_MAX_ITER
    assert emp.step(MEAS).status == "optimal"
    tight = EconomicMPC(toy_rnn(), FlatMaps(), eta=0.01, soot_limit=2.2, reachable_set=False,
                        solver_options={"max_iter": 1})
    assert tight.controller._solver.max_iter == 1 and tight.controller.solver_options["tol"] == 1e-4
    s = tight.step(MEAS)
    assert s.status == "max_iterations" and s.fallback is not None and np.all(np.isfinite(s.u))
