"""Parameters and model equations: known values, backend equivalence, AD Jacobians, fixed point."""

import math

import numpy as np
import pytest

from lmpc.engine.model import OUTPUT_NAMES, build_rhs_function, build_rk4_function, engine_rhs
from lmpc.engine.params import PARAMETER_FIELDS, EngineParams, parameter_vector_length, unflatten
from lmpc.errors import ConfigurationError

P = EngineParams()
X0 = np.array([149592.0, 153648.0, 0.2251, 0.1138, 6260.0, 80.0, 80.0, 75.0])
U0 = np.array([110.0, 80.0, 75.0, 1500.0])


def test_parameter_table_complete_and_validated():
    assert len(PARAMETER_FIELDS) == 69
    assert P.vector().shape == (parameter_vector_length(),)
    assert math.isclose(P.gamma_a, P.c_pa / P.c_va, rel_tol=1e-15)
    assert P.replace(T_amb=290.0).T_amb == 290.0 and P.T_amb != 290.0
    with pytest.raises(ConfigurationError, match="unknown"):
        P.replace(no_such=1.0)
    with pytest.raises(ConfigurationError, match="V_im"):
        P.replace(V_im=-1.0)
    with pytest.raises(ConfigurationError, match="c_egr"):
        P.replace(c_egr=(1.0, 2.0))
    with pytest.raises(ConfigurationError, match="n_fixed_point"):
        P.replace(n_fixed_point=0)
    d = unflatten(P.vector(), P)
    assert d["Q_c"] == P.Q_c and d["c_mVec"] == P.c_mVec


def test_derived_constants_of_the_spec():
    # eta_ig = 0.43362 and 8.882 N*m gross per mg/cycle (spec 3.4.3); f_vgt values (3.6); f_egr peak (3.5)
    eta_ig = P.eta_igch * (1 - P.r_c ** (1 - P.gamma_c))
    assert eta_ig == pytest.approx(0.43362, abs=1e-5)
    assert eta_ig * 1e-6 * P.n_cyl * P.q_HV / (4 * math.pi) == pytest.approx(8.882, abs=1e-3)
    c1, c2, c3 = P.c_fricVec
    for n, m in [(500, 51), (1000, 91), (1500, 180), (2000, 318)]:
        nr = n / 1000
        assert P.V_d * 1e5 * (c1 * nr ** 2 + c2 * nr + c3) / (4 * math.pi) == pytest.approx(m, abs=0.6)
    x = np.tile(X0, (3, 1))
    x[:, 7] = [20.0, 50.0, 100.0]
    _, out = engine_rhs(x, np.tile(U0, (3, 1)), P)
    f_vgt = out["W_t"] * np.sqrt(out["T_em"] * P.R_e) / (
        P.A_vgtmax * x[:, 1] * np.sqrt(1 - np.minimum(P.p_amb / x[:, 1], 0.9999) ** P.K_t))
    np.testing.assert_allclose(f_vgt, [0.4766, 0.8765, 1.1538], atol=1e-4)
    assert -P.c_egr[1] / (2 * P.c_egr[0]) == pytest.approx(80.06, abs=0.01)


def test_numpy_batch_equals_pointwise_and_casadi():
    rng = np.random.default_rng(1)
    X = X0 * (1 + 0.05 * rng.standard_normal((6, 8)))
    U = U0 * (1 + 0.05 * rng.standard_normal((6, 4)))
    xd, out = engine_rhs(X, U, P)
    F = build_rhs_function(P)
    Fp = build_rhs_function(P, parametric=True)
    for i in range(6):
        xdi, outi = engine_rhs(X[i], U[i], P)
        np.testing.assert_allclose(xd[i], xdi, rtol=1e-14)
        c_xd, c_y = (np.array(v).ravel() for v in F(X[i], U[i]))
        np.testing.assert_allclose(c_xd, xdi, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(c_y, [outi[n] for n in OUTPUT_NAMES], rtol=1e-10, atol=1e-12)
        p_xd, _ = (np.array(v).ravel() for v in Fp(X[i], U[i], P.vector()))
        np.testing.assert_allclose(p_xd, c_xd, rtol=1e-12)


def test_cylinder_fixed_point_converged():
    _, o8 = engine_rhs(X0, U0, P)
    _, o50 = engine_rhs(X0, U0, P.replace(n_fixed_point=50))
    for k in ("T_e", "x_r", "T_1", "T_em"):
        assert o8[k] == pytest.approx(o50[k], rel=1e-9)
    _, oth = engine_rhs(X0, U0, P.replace(thesis_cylinder_temperature=True))
    assert oth["T_e"] < o50["T_e"]  # the single iteration lowers T_e by about 0.3 % (spec 3.4.4)
    assert (o50["T_e"] - oth["T_e"]) / o50["T_e"] == pytest.approx(0.003, abs=0.0015)


def test_guards():
    # p_im >= p_em: no reverse EGR flow; x_egr capped at 0.9; saturated inputs
    x = X0.copy()
    x[1] = x[0] * 0.99
    _, out = engine_rhs(x, U0, P)
    assert out["W_egr"] == 0.0
    _, out = engine_rhs(X0, np.array([400.0, 150.0, 5.0, 3000.0]), P)
    assert (out["u_delta"], out["u_egr"], out["u_vgt"], out["n_e"]) == (250.0, 100.0, 20.0, 2000.0)
    assert 0.2 <= out["eta_c"] and 0.2 <= out["eta_tm"] <= 1.0 and out["T_e"] <= 1500.0


def test_ad_jacobian_matches_finite_differences():
    import casadi as ca

    F = build_rk4_function(P, n_sub=4)
    x = ca.SX.sym("x", 8)
    u = ca.SX.sym("u", 4)
    J = ca.Function("J", [x, u], [ca.jacobian(F(x, u, 0.02), x), ca.jacobian(F(x, u, 0.02), u)])
    Jx, Ju = (np.array(m) for m in J(X0, U0))
    scale = np.array([1e5, 1e5, 0.1, 0.1, 1e4, 100, 100, 100])
    for j in range(8):
        e = np.zeros(8)
        e[j] = 1e-6 * scale[j]
        fd = (np.array(F(X0 + e, U0, 0.02)).ravel() - np.array(F(X0 - e, U0, 0.02)).ravel()) / (2 * e[j])
        np.testing.assert_allclose(Jx[:, j], fd, rtol=1e-4, atol=1e-6 * np.abs(Jx).max())
    assert np.all(np.isfinite(Ju))
    # finite Jacobians also where guards are active (Pi_c = 1, no EGR)
    x_low = X0.copy()
    x_low[0] = 0.99 * P.p_amb
    assert np.all(np.isfinite(np.array(J(x_low, np.array([5.0, 0.0, 100.0, 600.0]))[0])))
