"""Per-step weights of cost terms and soft bounds (``step_weights``): one term equals the same cost written one term per step,
in the sparse QP, in IPOPT and in the OCP's own evaluation; errors name the term; the peers' export splits it."""

from __future__ import annotations

import numpy as np
import pytest
from test_transcription import rich_linear_ocp

from lmpc.errors import ConfigurationError, DimensionError
from lmpc.linearize import linearize
from lmpc.nmpc import NMPC
from lmpc.ocp import OCP, Affine, Param
from lmpc.qp.backends import make_solver
from lmpc.qp.problem import SolveStatus
from lmpc.qp.transcription import SparseTranscription

N = 6
SIGMA_Y = np.array([1.0, 2.0, 0.5, 3.0, 1.0, 4.0])        # steps 1..N of the output tracking
SIGMA_U = np.array([0.5, 1.0, 2.0, 1.0, 0.0, 3.0])        # steps 0..N-1 of the input effort
SIGMA_L1 = np.array([2.0, 1.0, 1.0, 0.5, 3.0, 1.0])       # steps 0..N-1 of the input 1-norm
SIGMA_SOFT = np.array([1.0, 4.0, 0.5, 2.0, 1.0, 0.25])    # steps 1..N of the soft state bound


def _weighted(form: str, split: bool):
    """The rich test OCP with its tracking, effort and 1-norm terms weighted per step (one term, or one per step)."""
    ocp, params = rich_linear_ocp(form, N)
    base = {t.name: t for t in ocp.terms}
    ocp.terms = [t for t in ocp.terms if t.name not in ("track", "effort", "l1u", "soft")]
    new = []
    specs = (("track", "y", 4.0, SIGMA_Y, np.arange(1, N + 1)), ("effort", "u", [0.1, 0.2], SIGMA_U, np.arange(N)))
    for name, on, W, sig, steps in specs:
        ref = Param("yref") if on == "y" else 0.0
        if split:
            new += [ocp.add_tracking(on, np.asarray(W) * s, reference=ref, steps=[k], name=f"{name}{k}")
                    for k, s in zip(steps, sig)]
        else:
            new.append(ocp.add_tracking(on, W, reference=ref, step_weights=sig, name=name))
    ex = Affine(u=[[0.0, 1.0]], const=Param("u2ref", -1.0))
    if split:
        new += [ocp.add_l1(ex, 0.3 * s, steps=[k], name=f"l1u{k}") for k, s in zip(range(N), SIGMA_L1)]
    else:
        new.append(ocp.add_l1(ex, 0.3, steps="stage", step_weights=SIGMA_L1, name="l1u"))
    sx = Affine(x=[0.0, 1.0])
    if split:
        new += [ocp.add_soft_bound(sx, upper=Param("xlim"), lower=-2.0, linear=2.0 * s, quadratic=5.0 * s, steps=[k],
                                   name=f"soft{k}") for k, s in zip(range(1, N + 1), SIGMA_SOFT)]
    else:
        new.append(ocp.add_soft_bound(sx, upper=Param("xlim"), lower=-2.0, linear=2.0, quadratic=5.0,
                                      step_weights=SIGMA_SOFT, name="soft"))
    # the weighted terms first, as in the split version (same variable order: the epigraph columns by step)
    ocp.terms = new + [t for t in ocp.terms if t not in new]
    assert base["track"].step_weights is None
    return ocp, params


def _qp(ocp, params):
    tr = SparseTranscription(ocp)
    lin = linearize(ocp.model, np.zeros((N + 1, 2)), np.zeros((N, 2)), ocp.runtime(params)["D"])
    return tr, tr.update(lin, params)


@pytest.mark.parametrize("form", ["positional", "velocity"])
def test_one_weighted_term_equals_one_term_per_step(form):
    (ocp1, p), (ocp2, _) = _weighted(form, False), _weighted(form, True)
    tr1, qp1 = _qp(ocp1, p)
    tr2, qp2 = _qp(ocp2, p)
    # same variables in the same order: the Hessian and the linear cost are the same numbers
    np.testing.assert_allclose(qp1.P.toarray(), qp2.P.toarray(), rtol=1e-14, atol=1e-14)
    np.testing.assert_allclose(qp1.q, qp2.q, rtol=1e-14, atol=1e-14)
    sols = []
    for tr, qp in ((tr1, qp1), (tr2, qp2)):
        s = make_solver("clarabel", tol="high")
        s.setup(qp)
        sol = tr.solution(s.solve())
        assert sol.status is SolveStatus.OPTIMAL
        sols.append(sol)
    np.testing.assert_allclose(sols[0].x, sols[1].x, atol=1e-7)
    np.testing.assert_allclose(sols[0].u, sols[1].u, atol=1e-7)
    slack = np.concatenate([sols[1].slacks[f"soft{k}"] for k in range(1, N + 1)])
    np.testing.assert_allclose(sols[0].slacks["soft"], slack, atol=1e-7)
    assert slack.max() > 1e-3          # the soft bound is active (its weights matter)
    c1, c2 = ocp1.evaluate(sols[0].x, sols[0].u, p)["cost"], ocp2.evaluate(sols[1].x, sols[1].u, p)["cost"]
    assert c1 == pytest.approx(c2, rel=1e-9)
    # the weights matter: all-ones step weights give another plan
    ocp3, _ = rich_linear_ocp(form, N)
    tr3, qp3 = _qp(ocp3, p)
    s = make_solver("clarabel", tol="high")
    s.setup(qp3)
    assert np.abs(tr3.solution(s.solve()).u - sols[0].u).max() > 1e-3


def test_ipopt_and_evaluation_use_the_step_weights():
    ocp, p = _weighted("positional", False)
    tr, qp = _qp(ocp, p)
    s = make_solver("clarabel", tol="high")
    s.setup(qp)
    sol = tr.solution(s.solve())
    nl = NMPC(ocp, tol=1e-10).solve(p)
    assert nl.status is SolveStatus.OPTIMAL
    np.testing.assert_allclose(sol.u, nl.u, atol=1e-6)
    assert ocp.evaluate(nl.x, nl.u, p)["cost"] == pytest.approx(nl.objective, abs=1e-6)
    # the evaluation of one step-weighted term by hand
    t = next(t for t in ocp.terms if t.name == "effort")
    e = nl.u @ np.eye(2)
    manual = float(sum(SIGMA_U[k] * e[k] @ np.diag([0.1, 0.2]) @ e[k] for k in range(N)))
    np.testing.assert_allclose(np.einsum("ki,kij,kj->", e, t.step_weight(), e), manual, rtol=1e-12)


def test_step_weights_by_absolute_step_and_errors():
    ocp = OCP(rich_linear_ocp()[0].model, N, 0.1)
    full = np.arange(N + 1, dtype=float)          # one value per step 0..N: read at the term's steps 1..N
    t = ocp.add_tracking("x", 1.0, step_weights=full, name="a")
    np.testing.assert_array_equal(t.step_weights, full[1:])
    assert t.step_weight().shape == (N, 2, 2)
    with pytest.raises(DimensionError, match=r"step_weights of term 'b'.*one value per step of the term \(6\)"):
        ocp.add_tracking("x", 1.0, step_weights=[1.0, 2.0], name="b")
    with pytest.raises(ConfigurationError, match=r"step_weights of term 'c' must be finite and >= 0"):
        ocp.add_l1(Affine(u=[[1.0, 0.0]]), step_weights=[1.0, -1.0, 1, 1, 1, 1], name="c")
    with pytest.raises(ConfigurationError, match="finite"):
        ocp.add_quadratic(Affine(u=[[1.0, 0.0]]), 1.0, step_weights=[np.nan] * N, name="d")
    with pytest.raises(ConfigurationError, match=r"step_weights of soft bound 'e' must be > 0.*steps="):
        ocp.add_soft_bound(Affine(x=[1.0, 0.0]), upper=1.0, linear=1.0, step_weights=[1, 1, 0, 1, 1, 1], name="e")


def test_peers_export_splits_a_step_weighted_term(tmp_path):
    """The peer drivers read one weight per term: a step-weighted term goes out as one term per distinct weight."""
    import json

    from lmpc.bench import peers as bp
    from lmpc.models import LinearModel

    model = LinearModel(np.array([[0.9]]), np.array([[0.1]]), C=np.array([[1.0]]))
    ocp = OCP(model, 4, 0.1)
    ocp.add_tracking("y", 2.0, reference=Param("r"), step_weights=[1.0, 3.0, 1.0, 3.0], name="track")
    ocp.add_soft_bound(Affine(x=[1.0]), upper=0.3, linear=1.0, quadratic=10.0, step_weights=[2.0, 2.0, 2.0, 1.0],
                       name="soft")
    ocp.set_input_bounds(-1.0, 1.0)
    samples = [{"x0": np.array([0.5]), "u_prev": np.array([0.0]), "r": np.linspace(0.0, 0.4, 5)}]
    spec = bp.export_problem(ocp, samples, tmp_path / "p.npz", name="toy")
    terms = {t["name"]: t for t in spec["terms"]}
    assert terms["track#0"]["steps"] == [1, 3] and terms["track#1"]["steps"] == [2, 4]
    np.testing.assert_allclose(terms["track#0"]["weight"], [[2.0]])
    np.testing.assert_allclose(terms["track#1"]["weight"], [[6.0]])
    assert terms["soft#0"]["steps"] == [4] and terms["soft#1"]["steps"] == [1, 2, 3]
    assert terms["soft#1"]["linear"] == [2.0] and terms["soft#1"]["quadratic"] == [20.0]
    z = np.load(tmp_path / "p.npz")
    np.testing.assert_allclose(z["soft#1.upper"][0], np.full((3, 1), 0.3))
    np.testing.assert_allclose(z["track#1.const"][0], -np.array([[0.2], [0.4]]))
    assert json.loads(str(z["spec"]))["terms"][0]["name"] == "track#0"
