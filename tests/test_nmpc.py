"""The IPOPT reference: statuses, limits, warm start, and agreement with the QP on the shared problems."""

from __future__ import annotations

import numpy as np
import pytest
from problems import double_integrator, double_integrator_unconstrained_solution, tanh_network_ocp

from lmpc.errors import ConfigurationError
from lmpc.nmpc import NMPC, ipopt_status
from lmpc.qp.problem import SolveStatus


def test_status_map():
    assert ipopt_status("Solve_Succeeded") is SolveStatus.OPTIMAL
    assert ipopt_status("Solved_To_Acceptable_Level") is SolveStatus.INACCURATE
    assert ipopt_status("Infeasible_Problem_Detected") is SolveStatus.INFEASIBLE
    assert ipopt_status("Maximum_Iterations_Exceeded") is SolveStatus.MAX_ITERATIONS
    assert ipopt_status("Maximum_WallTime_Exceeded") is SolveStatus.TIME_LIMIT
    assert ipopt_status("something new") is SolveStatus.NUMERICAL_ERROR


def test_known_answer():
    ocp, params = double_integrator(10)
    sol = NMPC(ocp).solve(params)
    X, U = double_integrator_unconstrained_solution()
    assert sol.ok
    np.testing.assert_allclose(sol.x, X, atol=1e-7)
    np.testing.assert_allclose(sol.u, U, atol=1e-7)
    assert sol.objective == pytest.approx(ocp.evaluate(X, U, params)["cost"], rel=1e-9)


@pytest.mark.parametrize("limit", [{"max_iter": 1}, {"max_wall_time": 1e-7}, {"max_cpu_time": 1e-7}])
def test_limits_give_a_status_and_no_trajectory(limit):
    ocp, params = tanh_network_ocp(6)
    sol = NMPC(ocp, **limit).solve(params)
    expected = SolveStatus.MAX_ITERATIONS if "max_iter" in limit else SolveStatus.TIME_LIMIT
    assert sol.status is expected
    assert sol.x is None and not sol.ok


def test_infeasible_is_reported():
    ocp, params = double_integrator(5)
    from lmpc.ocp import Affine

    ocp.set_input_bounds(-0.01, 0.01)
    ocp.add_bound(Affine(x=[1.0, 0.0]), lower=0.5, steps=[1])
    sol = NMPC(ocp, max_iter=200).solve(params)
    assert sol.status in (SolveStatus.INFEASIBLE, SolveStatus.NUMERICAL_ERROR)
    assert sol.x is None


def test_warm_start_with_duals_needs_fewer_iterations():
    ocp, params = tanh_network_ocp(6)
    cold = NMPC(ocp, warm_start=False).solve(params)
    nm = NMPC(ocp, warm_start_dual=True)
    first = nm.solve(params)
    again = nm.solve(params)
    assert first.ok and again.ok
    assert again.iterations < cold.iterations
    np.testing.assert_allclose(again.u, cold.u, atol=1e-6)
    nm.reset()
    assert nm.solve(params).ok


def test_guess_forms_and_errors():
    ocp, params = tanh_network_ocp(6)
    nm = NMPC(ocp)
    sol = nm.solve(params)
    assert nm.solve(params, guess=sol).ok
    assert nm.solve(params, guess=(sol.x, sol.u)).ok
    assert sol.epigraph["l1_u"].shape == (6, 1) and sol.slacks["soft_x1"].shape == (6, 1)
    with pytest.raises(ConfigurationError, match="tol"):
        NMPC(ocp, tol=0.0)
    with pytest.raises(ConfigurationError, match="OCP"):
        NMPC("not an ocp")
