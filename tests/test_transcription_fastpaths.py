"""The structure-dependent shortcuts of ``SparseTranscription.update`` give the QP of the general path.

A model with a sparse state Jacobian and outputs that do not depend on the input takes the shortcuts
(Jacobian entries gathered by flat position, no ``Cu`` products, one dynamic quadratic term written into
a reused Hessian buffer); the same model with its sparsity hidden takes the general path (dense blocks,
``Cu`` products, concatenated expression Jacobians).  Both QPs must be the same matrices (as dense arrays)
and the same vectors, in both prediction forms, and the Hessian shortcut must equal the general
accumulation.
"""

from __future__ import annotations

import numpy as np
import pytest

from lmpc.linearize import linearize
from lmpc.ocp import OCP, Affine, Param
from lmpc.qp.transcription import SparseTranscription

ca = pytest.importorskip("casadi")


def sparse_model():
    from lmpc.models import CasadiModel

    x, u, d = ca.SX.sym("x", 3), ca.SX.sym("u", 2), ca.SX.sym("d", 1)
    f = ca.vertcat(x[0] + 0.1 * ca.tanh(x[1]) + 0.05 * u[0],
                   0.9 * x[1] + 0.1 * ca.sin(x[2]) * u[1] + 0.02 * d[0],
                   0.8 * x[2] + 0.1 * u[0] * u[1])
    h = ca.vertcat(x[0] + x[2] ** 2, ca.tanh(x[1]))          # no u: Cu is structurally zero
    return CasadiModel(x, u, f, d=d, h=h, name="sparse3")


class HiddenSparsity:
    """The same model without ``jacobian_sparsity`` (the transcription then assumes dense blocks)."""

    def __init__(self, model):
        self._m = model

    def __getattr__(self, name):
        if name == "jacobian_sparsity":
            raise AttributeError(name)
        return getattr(self._m, name)


def make_ocp(model, form, N=6):
    ocp = OCP(model, N, 0.1, form=form, name="fast")
    ocp.add_tracking("y", [1.0, 0.5], reference=Param("yref"), name="track_y")        # steps 1..N
    ocp.add_tracking("u", [0.2, 0.1], reference=Param("uref"), name="effort")        # steps 0..N-1
    ocp.add_l1(Affine(y=[0.0, 1.0]), weight=0.3, name="l1_y")
    ocp.add_soft_bound(Affine(y=[1.0, 0.0]), upper=0.4, linear=5.0, quadratic=2.0, name="soft_y")
    ocp.set_input_bounds(-1.0, 1.0)
    ocp.set_rate_penalty(0.05)
    return ocp


def params_for(N, rng):
    return {"x0": rng.normal(size=3) * 0.2, "x_prev": rng.normal(size=3) * 0.2, "u_prev": rng.normal(size=2) * 0.2,
            "d": np.linspace(0.0, 0.5, N), "d_prev": 0.1, "yref": np.array([0.2, 0.1]),
            "uref": np.array([0.1, -0.1])}


def dense(qp):
    return qp.P.toarray(), qp.A.toarray(), qp.q.copy(), qp.l.copy(), qp.u.copy()


@pytest.mark.parametrize("form", ["positional", "velocity"])
def test_shortcuts_give_the_general_path_qp(form):
    rng = np.random.default_rng(5)
    model = sparse_model()
    fast = SparseTranscription(make_ocp(model, form))
    slow = SparseTranscription(make_ocp(HiddenSparsity(model), form))
    gen = SparseTranscription(make_ocp(model, form))           # shortcuts of the pattern, general Hessian sum
    N = fast.N
    assert fast.sparsity["Cu"].sum() == 0 and not fast.sparsity["A"].all()
    assert slow.sparsity["Cu"].all() and slow.sparsity["A"].all()
    assert fast.qp.A.nnz < slow.qp.A.nnz
    for step in range(4):
        X = rng.normal(size=(N + 1, 3)) * 0.3
        U = rng.normal(size=(N, 2)) * 0.3
        lin = linearize(model, X, U, np.linspace(0.0, 0.5, N)[:, None])
        p = params_for(N, rng)
        a = dense(fast.update(lin, p))
        b = dense(slow.update(lin, p))
        if step == 0:
            assert fast._Cu_zero and fast._H_one and not fast._H_direct
            assert not slow._Cu_zero
            gen.update(lin, p)
            gen._H_one = False                                   # from now on the general accumulation
        c = dense(gen.update(lin, p))
        for x, y, z, name in zip(a, b, c, ("P", "A", "q", "l", "u")):
            np.testing.assert_allclose(x, y, rtol=1e-13, atol=1e-13, err_msg=name)
            np.testing.assert_array_equal(x, z, err_msg=name)
        # same_jacobians: vectors only, the same QP as a full update
        d2 = dense(fast.update(lin, dict(p, x0=p["x0"] + 0.01), same_jacobians=True))
        d3 = dense(fast.fresh().update(lin, dict(p, x0=p["x0"] + 0.01)))
        for x, y, name in zip(d2, d3, ("P", "A", "q", "l", "u")):
            np.testing.assert_allclose(x, y, rtol=1e-13, atol=1e-13, err_msg=name)
