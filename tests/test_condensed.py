"""The one condenser (lmpc.qp.condensed.CondensedQP) and the backend wrappers of lmpc.qp.wrappers.

Known answers: the dense data against the formulas of the module docstring evaluated independently (dense
NumPy, a general solve); invariants: objectives and model rows of the expanded vector, a fixed pattern across
updates, a new pattern rebuilt; the condensing backend wrapper gives the sparse solution.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
from test_transcription import _random_lin, _solve, rich_linear_ocp

from lmpc.errors import ConfigurationError
from lmpc.qp.condensed import EQ_ROWS, CondensedQP, condense
from lmpc.qp.problem import QuadraticProgram
from lmpc.qp.transcription import SparseTranscription
from lmpc.qp.wrappers import CondensingSolver, QPRecorder


def _sparse_qp(form: str, scaling: bool):
    ocp, params = rich_linear_ocp(form)
    tr = SparseTranscription(ocp, scaling=scaling)
    lin, _ = _random_lin(ocp)
    return tr, tr.update(lin, params), lin, params


def _reference(qp: QuadraticProgram):
    """The condensing formulas on dense matrices (general solve), independently of the implementation."""
    L = qp.layout
    n = qp.n
    ix = np.arange(L.variables["x"].start, L.variables["x"].stop)
    iw = np.setdiff1d(np.arange(n), ix)
    eq = np.concatenate([np.arange(L.rows[r].start, L.rows[r].stop) for r in EQ_ROWS])
    rest = np.setdiff1d(np.arange(qp.m), eq)
    A = qp.A.toarray()
    P = qp.P_full().toarray()
    T = -np.linalg.solve(A[np.ix_(eq, ix)], A[np.ix_(eq, iw)])
    t = np.linalg.solve(A[np.ix_(eq, ix)], qp.l[eq])
    M = np.zeros((n, iw.size))
    M[ix], M[iw, np.arange(iw.size)] = T, 1.0
    m0 = np.zeros(n)
    m0[ix] = t
    G = A[rest] @ M
    return {"H": M.T @ P @ M, "h": M.T @ (P @ m0 + qp.q), "G": G, "l": qp.l[rest] - A[rest] @ m0,
            "u": qp.u[rest] - A[rest] @ m0, "constant": 0.5 * m0 @ P @ m0 + qp.q @ m0}


@pytest.mark.parametrize("form", ["positional", "velocity"])
@pytest.mark.parametrize("scaling", [False, True])
def test_condensed_data_equal_the_formulas(form, scaling):
    _, qp, _, _ = _sparse_qp(form, scaling)
    c = condense(qp)
    ref = _reference(qp)
    for k in ("H", "h", "G", "l", "u"):
        np.testing.assert_allclose(getattr(c, k), ref[k], rtol=1e-10, atol=1e-10, err_msg=k)
    assert c.constant == pytest.approx(ref["constant"], rel=1e-10, abs=1e-10)
    # the dense QP object carries the same data: full upper triangle of H, every entry of G
    np.testing.assert_allclose(c.qp.P_full().toarray(), c.H, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(c.qp.A.toarray(), c.G, rtol=1e-12, atol=1e-14)
    nw = c.H.shape[0]
    assert c.qp.P.nnz == nw * (nw + 1) // 2 and c.qp.A.nnz == c.G.size


@pytest.mark.parametrize("form", ["positional", "velocity"])
def test_expanded_vector_keeps_the_model_rows_and_the_objective(form):
    _, qp, _, _ = _sparse_qp(form, True)
    c = CondensedQP(qp, qp.layout)
    w = np.random.default_rng(3).normal(size=c.H.shape[0])
    z = c.expand(w)
    np.testing.assert_allclose((qp.A @ z)[c.eq_rows], qp.l[c.eq_rows], atol=1e-10)
    assert qp.objective(z) == pytest.approx(c.qp.objective(w) + c.constant, rel=1e-10, abs=1e-10)
    np.testing.assert_array_equal(c.reduce(z), w)


def test_update_keeps_the_dense_pattern_and_equals_a_fresh_condenser():
    tr, qp, lin, params = _sparse_qp("velocity", True)
    c = CondensedQP(qp, tr.layout)
    dense, P_ind, A_ind = c.qp, c.qp.P.indices.copy(), c.qp.A.indices.copy()
    lin2, _ = _random_lin(tr.ocp, scale=0.6)
    qp2 = tr.update(lin2, {**params, "x0": np.array([-0.1, 0.4])})
    out = c.update(qp2)
    assert out is dense
    np.testing.assert_array_equal(out.P.indices, P_ind)
    np.testing.assert_array_equal(out.A.indices, A_ind)
    fresh = CondensedQP(qp2.copy(), tr.layout)
    for k in ("H", "h", "G", "l", "u"):
        np.testing.assert_allclose(getattr(c, k), getattr(fresh, k), rtol=1e-12, atol=1e-12)


def test_a_new_sparse_pattern_rebuilds_the_maps():
    tr, qp, _, _ = _sparse_qp("positional", False)
    c = CondensedQP(qp, tr.layout)
    other = qp.copy()
    rows = np.setdiff1d(np.arange(qp.m), c.eq_rows)
    A = other.A.tolil()
    A[rows[0], :] = 0.0                     # a constraint row emptied: fewer stored entries
    other.A = sp.csc_matrix(A)
    other.A.eliminate_zeros()
    assert other.A.nnz < qp.A.nnz
    c.update(other)
    ref = _reference(other)
    np.testing.assert_allclose(c.G, ref["G"], rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(c.H, ref["H"], rtol=1e-10, atol=1e-10)


def test_condensing_needs_equality_model_rows():
    _, qp, _, _ = _sparse_qp("positional", False)
    c = condense(qp)
    bad = qp.copy()
    bad.u[c.eq_rows[0]] += 1.0
    with pytest.raises(ConfigurationError, match="equality model rows"):
        c.update(bad)


@pytest.mark.parametrize("form", ["positional", "velocity"])
def test_condensing_solver_returns_the_sparse_solution(form):
    from lmpc.qp.backends import make_solver

    tr, qp, lin, params = _sparse_qp(form, True)
    ref = _solve(qp)
    s = CondensingSolver(make_solver("clarabel", tol="high"), tr.layout)
    s.setup(qp)
    sol = s.solve()
    np.testing.assert_allclose(sol.x, ref.x, atol=1e-6)
    assert sol.objective == pytest.approx(ref.objective, abs=1e-6) and sol.y is None
    assert s.condensed_qp.n == qp.n - tr.layout.variables["x"].size
    with pytest.raises(ConfigurationError, match="sparse QP"):
        s.update()
    assert s.refine(1e-9) is None                     # an interior-point backend: nothing to refine
    o = CondensingSolver(make_solver("osqp", tol=1e-2), tr.layout)
    o.setup(qp)
    o.solve()
    r = o.refine(1e-9)                                # refined, and expanded to the sparse variables
    np.testing.assert_allclose(r.x, ref.x, atol=1e-5)


def test_qp_recorder_keeps_every_kth_qp():
    from lmpc.qp.backends import make_solver

    _, qp, _, _ = _sparse_qp("positional", False)
    r = QPRecorder(make_solver("osqp", tol="high"), every=2)
    r.setup(qp)
    for _ in range(5):
        r.update(qp)
        r.solve()
    assert [rec["index"] for rec in r.records] == [0, 2, 4]
    assert r.records[0]["qp"] is not qp and r.records[0]["status"] == "optimal"
    with pytest.raises(ConfigurationError, match="every"):
        QPRecorder(make_solver("osqp"), every=0)
