"""The fast closed-loop path: what is skipped or taken from a precomputed map must not change results.

* a constant Hessian is written once and never sent to OSQP again (only ``Ax`` with ``q, l, u``); the
  solution equals the one obtained when ``Px`` is sent every step;
* the Hessian of output-tracking terms (re-linearized every step) is the same whether it is written by
  the single-term shortcut or by the general accumulation over several terms;
* read-back trajectories are views of the solution's own physical vector (no aliasing between steps);
* HiGHS (through qpsolvers) leaves stdout clean; the benchmark JSON carries the goal figures.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from problems import tanh_network_model, tanh_network_ocp

from lmpc.linearize import linearize, shift
from lmpc.ocp import OCP, Param
from lmpc.qp.backends import available_solvers, make_solver
from lmpc.qp.problem import SolveStatus
from lmpc.qp.transcription import SparseTranscription

RNG = np.random.default_rng(3)


def _constant_hessian_ocp(N: int = 6) -> tuple[OCP, dict]:
    """tanh network, costs on x and u only: the Hessian does not depend on the linearization."""
    model = tanh_network_model()
    ocp = OCP(model, N, 0.1, form="velocity", name="const_hess")
    ocp.add_tracking("x", [1.0, 0.5], reference=Param("xref"), name="track_x")
    ocp.add_tracking("u", 0.1, name="effort")
    ocp.set_input_bounds(-1.0, 1.0)
    ocp.set_rate_penalty(0.05)
    params = {"x0": np.array([0.1, -0.2]), "x_prev": np.array([0.1, -0.2]), "u_prev": np.zeros(1),
              "d": np.linspace(0.0, 0.5, N), "d_prev": 0.0, "xref": np.array([0.2, 0.1])}
    return ocp, params


def _lin_sequence(ocp, params, steps=6):
    N = ocp.N
    D = ocp.runtime(params)["D"]
    for _ in range(steps):
        X = RNG.normal(size=(N + 1, ocp.nx)) * 0.3
        U = RNG.normal(size=(N, ocp.nu)) * 0.3
        yield linearize(ocp.model, X, U, D), dict(params, x0=RNG.normal(size=ocp.nx) * 0.2)


@pytest.mark.skipif("osqp" not in available_solvers(), reason="osqp not installed")
def test_constant_hessian_is_not_resent_and_gives_the_same_solution():
    ocp, params = _constant_hessian_ocp()
    tr = SparseTranscription(ocp)
    assert not tr._H_dynamic
    skip = make_solver("osqp", tol="high", max_iter=50000)
    send = make_solver("osqp", tol="high", max_iter=50000)
    P0 = None
    for k, (lin, p) in enumerate(_lin_sequence(ocp, params)):
        qp = tr.update(lin, p)
        if k == 0:
            P0 = qp.P.data.copy()
            skip.setup(qp)
            send.setup(qp)
        else:
            np.testing.assert_array_equal(qp.P.data, P0)      # written once, unchanged since
            skip.update(qp)
            send._Px[:] = np.nan                              # force the backend to send Px as well
            send.update(qp)
            assert skip.last_update_matrices == ["Ax"]
            assert send.last_update_matrices == ["Px", "Ax"]
        a, b = skip.solve(), send.solve()
        assert a.status is SolveStatus.OPTIMAL and b.status is SolveStatus.OPTIMAL
        np.testing.assert_allclose(a.x, b.x, atol=1e-7)
        np.testing.assert_allclose(a.y, b.y, atol=1e-6)
        ref = make_solver("clarabel", tol="high") if "clarabel" in available_solvers() else None
        if ref is not None:
            ref.setup(qp)
            np.testing.assert_allclose(a.x, ref.solve().x, atol=1e-5)


@pytest.mark.skipif("osqp" not in available_solvers(), reason="osqp not installed")
def test_unchanged_values_send_no_matrix():
    ocp, params = tanh_network_ocp(5)
    tr = SparseTranscription(ocp)
    lin = next(_lin_sequence(ocp, params, 1))[0]
    s = make_solver("osqp", tol="mid")
    s.setup(tr.update(lin, params))
    first = s.solve()
    s.update(tr.update(lin, params))
    assert s.last_update_matrices == []
    again = s.solve()
    np.testing.assert_allclose(again.x, first.x, atol=1e-4)


def _two_term_ocp(split: bool, N: int = 5):
    """Output tracking with weight W as one term, or as two terms of weight W/2 (the general path)."""
    ocp, params = tanh_network_ocp(N)
    ocp2 = OCP(ocp.model, N, 0.1, form="positional", name="two_terms")
    W = np.array([1.0, 0.5])
    if split:
        ocp2.add_tracking("y", W / 2, reference=Param("yref"), name="track_a")
        ocp2.add_tracking("y", W / 2, reference=Param("yref"), name="track_b")
    else:
        ocp2.add_tracking("y", W, reference=Param("yref"), name="track")
    ocp2.set_input_bounds(-1.0, 1.0)
    ocp2.set_rate_penalty(0.05)
    return ocp2, params


def test_dynamic_hessian_general_path_equals_single_term_path():
    one, params = _two_term_ocp(False)
    two, _ = _two_term_ocp(True)
    t1, t2 = SparseTranscription(one), SparseTranscription(two)
    for lin, p in _lin_sequence(one, params, 3):
        q1, q2 = t1.update(lin, p), t2.update(lin, p)
        assert t1._H_dynamic and t2._H_dynamic and t1._H_direct and not t2._H_direct
        np.testing.assert_allclose(q1.P.data, q2.P.data, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(q1.q, q2.q, rtol=1e-12, atol=1e-12)
        np.testing.assert_array_equal(q1.A.data, q2.A.data)
        np.testing.assert_array_equal(q1.l, q2.l)
        np.testing.assert_array_equal(q1.u, q2.u)


def test_single_dynamic_term_shortcut_matches_fresh_and_explicit_hessian():
    ocp, params = tanh_network_ocp(4)
    tr = SparseTranscription(ocp, scaling=False)
    for lin, p in _lin_sequence(ocp, params, 2):
        qp = tr.update(lin, p)
        assert tr._H_dynamic and tr._H_direct
        # the Hessian of sum_k |G_k z_k + g_k|_W^2 over x_k, u_min(k,N-1), written explicitly
        n, N, nx, nu = qp.n, ocp.N, ocp.nx, ocp.nu
        H = np.zeros((n, n))
        t = next(t for t in ocp.terms if t.name == "track_y")
        for k in t.expr.steps:
            Gx = t.expr.Gx + t.expr.Gy @ lin.Cx[k]
            Gu = t.expr.Gu + t.expr.Gy @ lin.Cu[k]
            cols = np.r_[k * nx + np.arange(nx), (N + 1) * nx + min(k, N - 1) * nu + np.arange(nu)]
            G = np.hstack([Gx, Gu])
            H[np.ix_(cols, cols)] += 2.0 * G.T @ t.weight @ G
        R = 2.0 * np.atleast_2d(ocp.R)
        for k in range(N):
            i = (N + 1) * nx + k * nu + np.arange(nu)
            H[np.ix_(i, i)] += R if k == N - 1 else 2 * R
            if k + 1 < N:
                H[np.ix_(i, i + nu)] -= R
                H[np.ix_(i + nu, i)] -= R
        for name in tr.layout.variables:
            if name.startswith("slack:"):
                sl = tr.layout.variables[name].slice
                soft = next(tt for tt in ocp.terms if tt.name == name[6:])
                H[sl, sl] += np.diag(np.full(sl.stop - sl.start, 2.0 * float(np.ravel(soft.quadratic)[0])))
        np.testing.assert_allclose(qp.P_full().toarray(), H, rtol=1e-10, atol=1e-12)
        fresh = tr.fresh().update(lin, p)
        np.testing.assert_array_equal(qp.P.data, fresh.P.data)


def test_readback_views_do_not_alias_between_steps():
    ocp, params = tanh_network_ocp(4)
    tr = SparseTranscription(ocp)
    z1 = RNG.normal(size=tr.layout.n)
    z2 = RNG.normal(size=tr.layout.n)
    s1, s2 = tr.solution(z1), tr.solution(z2)
    zp1 = z1 * tr.Dz
    np.testing.assert_array_equal(s1.x, zp1[tr.layout.variables["x"].slice].reshape(ocp.N + 1, ocp.nx))
    np.testing.assert_array_equal(s1.u, zp1[tr.layout.variables["u"].slice].reshape(ocp.N, ocp.nu))
    assert not np.shares_memory(s1.x, s2.x) and not np.shares_memory(s1.x, z1)
    assert set(s1.slacks) == {"soft_x1"} and set(s1.epigraph) == {"l1_u"}
    Xs, Us = shift(s1.x, s1.u)
    assert Xs.shape == s1.x.shape and Us.shape == s1.u.shape
    with pytest.raises(Exception):
        tr.solution(np.zeros(tr.layout.n + 1))


@pytest.mark.skipif("qpsolvers:highs" not in available_solvers(), reason="HiGHS not installed")
def test_highs_keeps_stdout_clean(capfd):
    from problems import box_qp

    qp = box_qp()[0] if isinstance(box_qp(), tuple) else box_qp()
    s = make_solver("qpsolvers:highs", tol="mid")
    s.setup(qp)
    assert s.solve().status is SolveStatus.OPTIMAL
    out = capfd.readouterr().out
    assert "HiGHS" not in out and out == ""


@pytest.mark.skipif("osqp" not in available_solvers(), reason="osqp not installed")
def test_bench_reports_phases_and_goals(capsys):
    from lmpc.bench import qp as bench_qp

    assert bench_qp.main(["--problems", "empc", "--backends", "osqp@low", "--steps", "4", "--ipopt-steps", "1",
                          "--no-jit", "--cpu", "-1"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["goal_total_us_p50"] == 100 and data["goal_update_us_p50"] == 30
    assert isinstance(data["meets_goals"], bool)
    rec = next(r for r in data["results"] if "error" not in r and r["warm_start"])
    for key in ("linearize", "transcription", "backend_update", "solve", "readback", "total"):
        assert rec[f"{key}_us_p50"] > 0 and rec[f"{key}_us_p99"] >= rec[f"{key}_us_p50"]
    parts = rec["linearize_us_p50"] + rec["transcription_us_p50"] + rec["backend_update_us_p50"] + rec["solve_us_p50"]
    assert rec["total_us_p50"] <= 2 * parts
    s = data["summary"]
    assert s["meets_goals"] == (s["total_us_p50"] <= 100 and s["update_us_p50"] <= 30)
