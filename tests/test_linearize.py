"""Models and linearization: batched Jacobians against finite differences, the two LTV forms,
and the offset-free property of the velocity form on a mismatched plant."""

from __future__ import annotations

import numpy as np
import pytest
from problems import solve_reference, tanh_network_model, tanh_network_numpy, tanh_network_weights

from lmpc.errors import DimensionError
from lmpc.linearize import fd_jacobians, linearize, shift
from lmpc.models import DiscreteModel, LinearModel
from lmpc.ocp import OCP
from lmpc.qp.transcription import SparseTranscription

RNG = np.random.default_rng(3)


@pytest.fixture(scope="module")
def tanh_model():
    return tanh_network_model()


def _traj(N=7):
    return RNG.normal(size=(N + 1, 2)) * 0.5, RNG.normal(size=(N, 1)) * 0.5, RNG.normal(size=(N, 1))


def test_models_follow_protocol(tanh_model):
    assert isinstance(tanh_model, DiscreteModel)
    assert isinstance(LinearModel(np.eye(2), np.ones((2, 1))), DiscreteModel)


def test_casadi_model_matches_numpy(tanh_model):
    f, h = tanh_network_numpy(tanh_network_weights())
    X, U, D = _traj()
    for k in range(3):
        np.testing.assert_allclose(tanh_model.step(X[k], U[k], D[k]), f(X[k], U[k], D[k]), atol=1e-12)
        np.testing.assert_allclose(tanh_model.output(X[k], U[k], D[k]), h(X[k], U[k], D[k]), atol=1e-12)
    F = tanh_model.jacobians(X[:-1], U, D)[0]
    np.testing.assert_allclose(F, np.array([f(X[k], U[k], D[k]) for k in range(7)]), atol=1e-12)


@pytest.mark.parametrize("jit", [False, True])
def test_jacobians_against_finite_differences(jit):
    model = tanh_network_model()
    model.jit = jit
    X, U, D = _traj()
    F, A, B, E = model.jacobians(X[:-1], U, D)
    Jx, Ju, Jd = fd_jacobians(model.step, X[:-1], U, D)
    np.testing.assert_allclose(A, Jx, atol=1e-8)
    np.testing.assert_allclose(B, Ju, atol=1e-8)
    np.testing.assert_allclose(E, Jd, atol=1e-8)
    Y, Cx, Cu, Cd = model.output_jacobians(X[:-1], U, D)
    Hx, Hu, Hd = fd_jacobians(model.output, X[:-1], U, D)
    np.testing.assert_allclose(Cx, Hx, atol=1e-8)
    np.testing.assert_allclose(Cu, Hu, atol=1e-8)
    np.testing.assert_allclose(Cd, Hd, atol=1e-8)


def test_jacobian_sparsity(tanh_model):
    sp = tanh_model.jacobian_sparsity()
    assert sp["Cx"].tolist() == [[True, True], [False, True]]
    assert sp["Cu"].tolist() == [[True], [False]]
    assert not sp["Cd"].any()


def test_linearize_data_and_first_order_accuracy(tanh_model):
    X, U, D = _traj()
    lin = linearize(tanh_model, X, U, D)
    assert lin.A.shape == (7, 2, 2) and lin.B.shape == (7, 2, 1) and lin.E.shape == (7, 2, 1)
    assert lin.Y.shape == (8, 2) and lin.Cx.shape == (8, 2, 2)
    # positional form reproduces f at the expansion point and is first-order accurate nearby
    for k in range(7):
        np.testing.assert_allclose(lin.A[k] @ X[k] + lin.B[k] @ U[k] + lin.c[k], lin.F[k], atol=1e-12)
        dx, du = 1e-4 * RNG.normal(size=2), 1e-4 * RNG.normal(size=1)
        exact = tanh_model.step(X[k] + dx, U[k] + du, D[k])
        approx = lin.A[k] @ (X[k] + dx) + lin.B[k] @ (U[k] + du) + lin.c[k]
        assert np.abs(exact - approx).max() < 1e-6
    # terminal output uses the last input and disturbance held
    np.testing.assert_allclose(lin.Y[7], tanh_model.output(X[7], U[6], D[6]), atol=1e-12)


def test_linearize_without_terminal_state_and_bad_shapes(tanh_model):
    X, U, D = _traj()
    lin = linearize(tanh_model, X[:-1], U, D, outputs=False)
    np.testing.assert_allclose(lin.X[-1], lin.F[-1])
    assert lin.Y.shape == (8, 0)
    with pytest.raises(DimensionError, match="X must have shape"):
        linearize(tanh_model, X[:3], U, D)


def test_three_output_jacobians_fall_back_to_finite_differences(tanh_model):
    class NoE:
        def __init__(self, m):
            self.m = m
            self.nx, self.nu, self.nd, self.ny = m.nx, m.nu, m.nd, m.ny

        def step(self, x, u, d=None):
            return self.m.step(x, u, d)

        def jacobians(self, X, U, D=None):
            return self.m.jacobians(X, U, D)[:3]

        def output_jacobians(self, X, U, D=None):
            return self.m.output_jacobians(X, U, D)

    X, U, D = _traj()
    np.testing.assert_allclose(linearize(NoE(tanh_model), X, U, D).E, linearize(tanh_model, X, U, D).E, atol=1e-7)


def test_shift_repeats_last_stage():
    X = np.arange(8.0).reshape(4, 2)
    U = np.arange(3.0).reshape(3, 1)
    Xs, Us = shift(X, U, x0=np.array([-1.0, -1.0]))
    np.testing.assert_array_equal(Xs, [[-1, -1], [4, 5], [6, 7], [6, 7]])
    np.testing.assert_array_equal(Us[:, 0], [1, 2, 2])


def test_velocity_prediction_equals_positional_for_linear_model():
    A = np.array([[0.9, 0.1], [0.0, 0.8]])
    B = np.array([[0.0], [0.5]])
    E = np.array([[0.2], [0.1]])
    model = LinearModel(A, B, E=E, c=[0.3, -0.1])
    N = 6
    U = RNG.normal(size=(N, 1))
    D = RNG.normal(size=(N, 1))
    x_prev, u_prev, d_prev = RNG.normal(size=2), RNG.normal(size=1), RNG.normal(size=1)
    x0 = model.step(x_prev, u_prev, d_prev)            # consistent measurements: no model error
    lin = linearize(model, np.zeros((N + 1, 2)), np.zeros((N, 1)), D)
    Xp = lin.predict(x0, U)
    Xv = lin.predict(x0, U, form="velocity", x_prev=x_prev, u_prev=u_prev, d_prev=d_prev)
    np.testing.assert_allclose(Xp, Xv, atol=1e-12)


def _closed_loop(form: str, steps: int = 60) -> float:
    """Track x = 1 with a rate penalty only, on a plant with a different gain and a constant bias."""
    model = LinearModel(np.array([[0.9]]), np.array([[0.5]]))
    plant = LinearModel(np.array([[0.9]]), np.array([[0.6]]), c=[0.2])
    N = 8
    ocp = OCP(model, N, 0.1, form=form)
    ocp.add_tracking("x", 1.0, reference=1.0)
    ocp.set_rate_penalty(0.1)
    ocp.set_input_bounds(-5.0, 5.0)
    tr = SparseTranscription(ocp)
    x, x_prev, u_prev = np.zeros(1), np.zeros(1), np.zeros(1)
    X, U = np.zeros((N + 1, 1)), np.zeros((N, 1))
    for _ in range(steps):
        Xs, Us = shift(X, U, x)
        qp = tr.update(linearize(model, Xs, Us), {"x0": x, "x_prev": x_prev, "u_prev": u_prev})
        plan = tr.solution(solve_reference(qp))
        X, U = plan.x, plan.u
        x_prev, u_prev = x, U[0]
        x = plant.step(x, U[0])
    return float(abs(x[0] - 1.0))


def test_velocity_form_is_offset_free_under_mismatch():
    err_velocity = _closed_loop("velocity")
    err_positional = _closed_loop("positional")
    assert err_velocity < 1e-6
    assert err_positional > 1e-2
