"""Issue 15: faults survived and nothing lost -- one failure rule inside the loop, non-finite QP data never
reaches a solver, a fallback is never logged ``optimal``."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from lmpc.errors import ConfigurationError, SolverError, is_solver_failure
from lmpc.qp.backends import make_solver
from lmpc.qp.problem import QPSolution, QuadraticProgram, SolveStatus

from test_empc import MEAS, empc, settle


class PlainSolverException(Exception):
    """Stand-in for a solver's own exception class (osqp.OSQPException derives from Exception only)."""


def _box_qp(shift=0.0):
    P = sp.csc_matrix(np.diag([2.0, 2.0]))
    A = sp.csc_matrix(np.eye(2))
    return QuadraticProgram(P=sp.triu(P, format="csc"), q=np.array([-2.0, -4.0]) + shift, A=A,
                            l=np.array([-1.0, -1.0]), u=np.array([1.0, 1.0]))


# ------------------------------------------------------------------------------------------ the rule
def test_the_rule_classifies_solver_failures_and_programming_errors():
    import osqp

    for exc in (RuntimeError("ipopt"), ArithmeticError(), ZeroDivisionError(), FloatingPointError(),
                np.linalg.LinAlgError(), ValueError("x"), SolverError("s"), PlainSolverException(),
                osqp.OSQPException(4) if hasattr(osqp, "OSQPException") else PlainSolverException()):
        assert is_solver_failure(exc), exc
    for exc in (TypeError(), KeyError("k"), AttributeError(), NameError(), ConfigurationError("c"),
                KeyboardInterrupt(), SystemExit()):
        assert not is_solver_failure(exc), exc


# ------------------------------------------------------------------------------------------ QP backends
@pytest.mark.parametrize("name", ["osqp", "clarabel", "qpsolvers:daqp"])
def test_nan_data_never_reaches_the_solver_not_even_at_setup(name, monkeypatch):
    solver = make_solver(name)
    calls = []
    orig = type(solver)._setup

    def spy(self, qp):
        calls.append(np.isfinite(qp.q).all() and np.isfinite(qp.P.data).all())
        return orig(self, qp)

    monkeypatch.setattr(type(solver), "_setup", spy)
    bad = _box_qp()
    bad.q[0] = np.nan
    solver.setup(bad)                    # before the fix: OSQPException: 4 (OSQP), numerical_error (others)
    assert calls == []                   # the solver never saw the NaN
    sol = solver.solve()
    assert sol.status is SolveStatus.NUMERICAL_ERROR and "NaN in q" in sol.extras["reason"] and sol.x is None
    solver.update(_box_qp())             # clean data: the workspace is built now and solves
    sol = solver.solve()
    assert calls == [True] and sol.status is SolveStatus.OPTIMAL
    np.testing.assert_allclose(sol.x, [1.0, 1.0], atol=2e-3)


@pytest.mark.parametrize("exc", [PlainSolverException("OSQPException: 4"), RuntimeError("boom"),
                                 ArithmeticError("overflow")])
def test_solver_exception_in_solve_is_a_status_and_the_workspace_recovers(exc, monkeypatch):
    solver = make_solver("osqp")
    solver.setup(_box_qp())
    assert solver.solve().status is SolveStatus.OPTIMAL
    orig = type(solver)._solve

    def raising(self):
        raise exc

    monkeypatch.setattr(type(solver), "_solve", raising)
    solver.update(_box_qp(0.5))
    sol = solver.solve()
    assert sol.status is SolveStatus.NUMERICAL_ERROR and repr(exc) in sol.extras["reason"] and sol.x is None
    monkeypatch.setattr(type(solver), "_solve", orig)
    solver.update(_box_qp())
    sol = solver.solve()
    assert sol.status is SolveStatus.OPTIMAL


def test_programming_error_in_a_backend_propagates(monkeypatch):
    solver = make_solver("osqp")
    solver.setup(_box_qp())

    def bug(self):
        raise TypeError("unexpected keyword")

    monkeypatch.setattr(type(solver), "_solve", bug)
    with pytest.raises(TypeError):
        solver.solve()


# ------------------------------------------------------------------------------------------ the EMPC
class _Raising:
    """A backend wrapper that raises ``exc`` on the next ``n`` solves."""

    def __init__(self, inner, exc, n=1):
        self.inner, self.exc, self.n = inner, exc, n

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def solve(self):
        if self.n > 0:
            self.n -= 1
            raise self.exc
        return self.inner.solve()


@pytest.mark.parametrize("exc", [RuntimeError("casadi"), ArithmeticError("x"), PlainSolverException("4")])
def test_empc_solver_exception_is_a_recorded_fallback(exc):
    """Before the fix RuntimeError / ArithmeticError / a plain solver Exception ended the run."""
    c = empc("rti", eta=0.01, fallback="shift")
    s0 = settle(c, 4)
    c.wrap_solver(lambda inner: _Raising(inner, exc))
    s1 = c.step(MEAS)
    assert s1.status == "numerical_error" and s1.fallback == "shift" and repr(exc) in s1.info["error"]
    assert np.allclose(s1.u, s0.plan["u"][1])
    assert c.step(MEAS).status == "optimal"           # the next step solves again


def test_empc_programming_error_propagates():
    c = empc("rti", eta=0.01)
    settle(c, 2)
    c.wrap_solver(lambda inner: _Raising(inner, KeyError("bug")))
    with pytest.raises(KeyError):
        c.step(MEAS)


def test_empc_ipopt_exception_is_a_recorded_fallback(monkeypatch):
    c = empc("ipopt", eta=0.01, fallback="hold")
    s0 = settle(c, 2)

    def boom(*a, **k):
        raise RuntimeError("Error in Function::call for 'nmpc' [IpoptInterface] at .../casadi/core/function.cpp")

    monkeypatch.setattr(c.controller, "solve", boom)
    s1 = c.step(MEAS)
    assert s1.status == "numerical_error" and s1.fallback == "hold" and np.allclose(s1.u, s0.u)


def test_empc_fallback_is_never_logged_optimal():
    """A backend (wrapper) that says 'optimal' but hands back NaN: the fallback is applied and the status is
    the truth, not 'optimal' (before the fix: fallback='shift' with status='optimal')."""

    class NaNOptimal:
        def __init__(self, inner):
            self.inner = inner

        def __getattr__(self, name):
            return getattr(self.inner, name)

        def solve(self):
            sol = self.inner.solve()
            return QPSolution(status=SolveStatus.OPTIMAL, x=np.full_like(sol.x, np.nan), iterations=1)

    c = empc("rti", eta=0.01)
    settle(c, 3)
    c.wrap_solver(NaNOptimal)
    s = c.step(MEAS)
    assert s.fallback == "shift" and s.status == "numerical_error" and np.all(np.isfinite(s.u))


# ------------------------------------------------------------------------------------------ the airpath
def test_airpath_plain_solver_exception_and_nan_solution_are_recorded_failures(monkeypatch):
    """osqp.OSQPException is a plain Exception (caught by neither layer before the fix); a sub-problem whose
    solution is non-finite is recorded with a failure status, never 'optimal'."""
    from lmpc.control.airpath import AirpathMPC
    from test_airpath import N_E, W, _plant, _run

    refs = {"p_im_ref": 155.0, "chi_ref": 0.2, "n_e": N_E, "w_inj": W}
    ctrl = AirpathMPC(fallback="shift")
    _run(ctrl, refs, 3)
    pl = _plant()

    def boom():
        raise PlainSolverException("OSQPException: 4")

    monkeypatch.setattr(ctrl.fb_mpc.backend, "solve", boom)
    st = ctrl.step({"x": pl.x}, refs)
    assert st.info["fb_status"] == "numerical_error" and "OSQPException" in st.info["fb_exception"]
    assert st.fallback == "fb:shift" and st.status == "numerical_error" and np.all(np.isfinite(st.u))
    monkeypatch.undo()

    from lmpc.qp.problem import QPSolution, SolveStatus

    # the feed-forward backend reports "optimal" with a NaN primal
    nan_optimal = QPSolution(status=SolveStatus.OPTIMAL, x=np.full(ctrl.ff_mpc.qp.n, np.nan), y=None, iterations=1)
    monkeypatch.setattr(ctrl.ff_mpc.backend, "solve", lambda: nan_optimal)
    st = ctrl.step({"x": pl.x}, refs)
    assert st.info["ff_status"] == "numerical_error" and st.status == "numerical_error"
    assert "ff:shift" in st.fallback and np.all(np.isfinite(st.u))


# ------------------------------------------------------------------------------------------ lmpc bench faults
def test_bench_faults_on_a_short_excerpt(capsys):
    """Every run completes, no non-finite plant input, every injected solver fault and every NaN/spike sensor
    fault recorded (a 4-s WHTC excerpt, 50 % fault rate, both layers)."""
    import json

    from lmpc.bench.faults import main

    assert main(["--cases", "whtc", "--excerpt", "4", "--rates", "50", "--groups", "solver,sensor", "--cpu", "-1"]) == 0
    out = json.loads(capsys.readouterr().out)
    for key in ("cases", "runs_completed", "runs_total", "nonfinite_plant_inputs", "fallbacks_recorded",
                "faults_injected", "events_recorded", "cum_nox_change_pct"):
        assert key in out
    assert out["runs_completed"] == out["runs_total"] == 3
    assert out["nonfinite_plant_inputs"] == 0
    runs = out["cases"]["whtc"]["runs"]
    assert runs["none"]["faults_injected"] == 0 and runs["none"]["events_recorded"] == 0
    solver = runs["solver@50%"]
    assert solver["faults_injected"] > 100 and solver["faults_recorded"] == solver["faults_injected"]
    assert solver["fallbacks_recorded"] >= 0.5 * solver["faults_injected"]
    kinds = runs["sensor@50%"]["by_kind"]
    for k, v in kinds.items():
        if not k.endswith("stuck"):
            assert v["recorded"] == v["injected"] > 0, k
    assert out["goals"]["every_run_completes"] and out["goals"]["zero_nonfinite_plant_inputs"]


def test_bench_faults_bad_arguments_are_clear_errors():
    from lmpc.bench.faults import main

    with pytest.raises(ConfigurationError, match="--rates"):
        main(["--rates", "abc"])
    with pytest.raises(ConfigurationError, match="--groups"):
        main(["--groups", "solver,bogus"])


# ------------------------------------------------------------------------------------------ the fault models
def test_gain_fault_doubles_the_airpath_states_in_its_window_only():
    from lmpc.sim.faults import GainFault

    g = GainFault(1.0)
    x = np.arange(8.0)
    assert np.array_equal(g("airpath", 0.99, {"x": x})["x"], x)
    assert np.array_equal(g("airpath", 1.0, {"x": x})["x"], 2 * x)
    assert np.array_equal(g("airpath", 3.99, {"x": x})["x"], 2 * x)
    assert np.array_equal(g("airpath", 4.0, {"x": x})["x"], x)
    assert g("supervisor", 2.0, {"nox_ppm": 1.0}) == {"nox_ppm": 1.0}


def test_faulty_backend_injects_at_rate_one_and_passes_through_at_rate_zero():
    from lmpc.qp.backends import make_solver
    from lmpc.sim.faults import FAIL_STATUSES, SolverFaults, register_faulty_backends, solver_fault_plan

    qp = QuadraticProgram(sp.csc_matrix(np.eye(2)), np.array([-1.0, -1.0]), sp.csc_matrix(np.eye(2)),
                          np.zeros(2), np.full(2, 10.0))
    register_faulty_backends()
    with solver_fault_plan(SolverFaults(0.0, seed=1)):
        s = make_solver("bench-faults:airpath")
    s.setup(qp)
    assert s.solve().status.value == "optimal"
    plan = SolverFaults(1.0, seed=3)
    with solver_fault_plan(plan):
        s = make_solver("bench-faults:supervisor")
    s.setup(qp)
    kinds = []
    for _ in range(12):
        try:
            sol = s.solve()
        except Exception:  # noqa: BLE001 - RuntimeError, ArithmeticError or osqp.OSQPException
            kinds.append("exception")
            continue
        kinds.append("nonfinite" if sol.status.value == "optimal" else "status")
        assert sol.status in FAIL_STATUSES or not np.all(np.isfinite(sol.x))
    assert [k for _, _, _, k in plan.log()] == kinds and len(set(kinds)) == 3
