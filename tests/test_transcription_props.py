"""Property-based tests (hypothesis) over random well-posed small OCPs on linear models.

For every generated problem the transcribed QP, solved by a high-accuracy backend, satisfies its
constraints, the model equations and the input bounds in physical units, and the sparse and the
condensed transcriptions give the same solution.
"""

from __future__ import annotations

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from problems import solve_reference

from lmpc.linearize import linearize
from lmpc.models import LinearModel
from lmpc.ocp import OCP, Affine
from lmpc.qp.condensed import CondensedTranscription
from lmpc.qp.transcription import SparseTranscription


@st.composite
def ocps(draw):
    seed = draw(st.integers(0, 2 ** 31 - 1))
    nx = draw(st.integers(1, 3))
    nu = draw(st.integers(1, 2))
    N = draw(st.integers(1, 6))
    form = draw(st.sampled_from(["positional", "velocity"]))
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(nx, nx))
    A *= 0.95 / max(1e-9, np.abs(np.linalg.eigvals(A)).max())
    B = rng.normal(size=(nx, nu))
    model = LinearModel(A, B, c=rng.normal(size=nx) * 0.1)
    ocp = OCP(model, N, 0.1, form=form)
    ocp.add_tracking("x", rng.uniform(0.1, 2.0, nx), reference=rng.normal(size=nx))
    ocp.add_tracking("u", rng.uniform(0.01, 0.5, nu))
    umax = rng.uniform(0.2, 2.0, nu)
    ocp.set_input_bounds(-umax, umax)
    if draw(st.booleans()):
        ocp.set_rate_penalty(rng.uniform(0.0, 0.5, nu))
    if draw(st.booleans()):
        ocp.set_rate_bounds(-umax, umax)
    if draw(st.booleans()):
        ocp.add_l1(Affine(x=rng.normal(size=nx), const=rng.normal()), weight=rng.uniform(0.0, 1.0))
    if draw(st.booleans()):
        ocp.add_soft_bound(Affine(x=rng.normal(size=nx)), upper=rng.uniform(0.0, 0.5), linear=rng.uniform(0.1, 5),
                           quadratic=rng.uniform(0.0, 5))
    x0 = rng.normal(size=nx)
    params = {"x0": x0, "x_prev": x0 + 0.1 * rng.normal(size=nx), "u_prev": np.zeros(nu)}
    return ocp, params


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(ocps())
def test_qp_solution_is_feasible_and_sparse_equals_condensed(problem):
    ocp, params = problem
    N, nx, nu = ocp.N, ocp.nx, ocp.nu
    lin = linearize(ocp.model, np.zeros((N + 1, nx)), np.zeros((N, nu)))
    tr = SparseTranscription(ocp)
    qp = tr.update(lin, params)
    sol = solve_reference(qp)
    assert qp.max_violation(sol.x) < 1e-6
    plan = tr.solution(sol)
    # model equations in physical units, positional or velocity form (exact for a linear model)
    ev = ocp.evaluate(plan.x, plan.u, params)
    assert ev["dynamics_residual"] < 1e-6 * max(1.0, np.abs(plan.x).max())
    assert ev["max_violation"] < 1e-6
    for name, s in plan.slacks.items():
        assert s.min() > -1e-7, name
    ct = CondensedTranscription(ocp)
    dense = ct.solution(solve_reference(ct.update(lin, params)))
    scale = max(1.0, np.abs(plan.u).max())
    np.testing.assert_allclose(dense.u, plan.u, atol=1e-5 * scale)
    np.testing.assert_allclose(dense.x, plan.x, atol=1e-5 * max(1.0, np.abs(plan.x).max()))
