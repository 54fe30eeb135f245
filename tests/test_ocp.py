"""The OCP description: construction, validation errors, parameter resolution, numeric evaluation."""

from __future__ import annotations

import numpy as np
import pytest
from problems import double_integrator, double_integrator_model, double_integrator_unconstrained_solution

from lmpc.errors import ConfigurationError, DimensionError
from lmpc.models import LinearModel
from lmpc.ocp import OCP, Affine, Param, resolve_value


@pytest.fixture
def ocp():
    return OCP(double_integrator_model(), 5, 0.1)


def test_default_steps(ocp):
    t_u = ocp.add_tracking("u", 1.0)
    t_x = ocp.add_tracking("x", [1.0, 1.0])
    t_term = ocp.add_tracking("x", 1.0, index=0, steps="terminal")
    assert list(t_u.expr.steps) == [0, 1, 2, 3, 4]
    assert list(t_x.expr.steps) == [1, 2, 3, 4, 5]
    assert list(t_term.expr.steps) == [5]


@pytest.mark.parametrize("kwargs, exc, words", [
    ({"N": 0}, ConfigurationError, "N must be"),
    ({"N": 2.5}, ConfigurationError, "N must be"),
    ({"dt": -1.0}, ConfigurationError, "dt must be"),
    ({"form": "incremental"}, ConfigurationError, "form must be"),
])
def test_bad_construction(kwargs, exc, words):
    args = {"N": 5, "dt": 0.1, **kwargs}
    form = args.pop("form", "positional")
    with pytest.raises(exc, match=words):
        OCP(double_integrator_model(), args["N"], args["dt"], form=form)


def test_model_must_follow_protocol():
    with pytest.raises(ConfigurationError, match="DiscreteModel protocol"):
        OCP(object(), 5, 0.1)


def test_weights_are_validated(ocp):
    with pytest.raises(ConfigurationError, match=">= 0"):
        ocp.add_tracking("x", [1.0, -1.0])
    with pytest.raises(ConfigurationError, match="positive semidefinite"):
        ocp.add_tracking("x", np.array([[1.0, 2.0], [2.0, 1.0]]))
    with pytest.raises(ConfigurationError, match="symmetric"):
        ocp.add_tracking("x", np.array([[1.0, 2.0], [0.0, 1.0]]))
    with pytest.raises(DimensionError, match=r"\(2,\)"):
        ocp.add_tracking("x", [1.0, 1.0, 1.0])
    with pytest.raises(ConfigurationError, match=">= 0"):
        ocp.add_l1(Affine(u=[1.0]), weight=-1.0)
    with pytest.raises(ConfigurationError, match="rate penalty R must be finite and >= 0"):
        ocp.set_rate_penalty(-1.0)


def test_infeasible_bounds_are_rejected(ocp):
    with pytest.raises(ConfigurationError, match="infeasible bounds at step 0"):
        ocp.set_input_bounds(1.0, -1.0)
    with pytest.raises(ConfigurationError, match="lower 2.0 > upper 1.0"):
        ocp.add_bound(Affine(x=[1.0, 0.0]), lower=2.0, upper=1.0)
    lo = np.full((5, 1), -1.0)
    lo[3] = 5.0
    with pytest.raises(ConfigurationError, match="step 3"):
        ocp.set_input_bounds(lo, 1.0)


def test_soft_bound_needs_a_penalty(ocp):
    with pytest.raises(ConfigurationError, match="penalty > 0"):
        ocp.add_soft_bound(Affine(x=[0.0, 1.0]), upper=1.0)
    with pytest.raises(ConfigurationError, match=">= 0"):
        ocp.add_soft_bound(Affine(x=[0.0, 1.0]), upper=1.0, linear=-1.0)


def test_shapes_are_validated(ocp):
    with pytest.raises(DimensionError, match="x coefficients"):
        ocp.add_l1(Affine(x=[1.0, 0.0, 0.0]))
    with pytest.raises(DimensionError, match="const"):
        ocp.add_l1(Affine(u=[1.0], const=np.zeros((3, 1))))
    with pytest.raises(ConfigurationError, match="at least one of"):
        ocp.add_l1(Affine())
    with pytest.raises(ConfigurationError, match="steps"):
        ocp.add_tracking("u", 1.0, steps=[0, 9])
    with pytest.raises(ConfigurationError, match="steps"):
        ocp.add_tracking("u", 1.0, steps="sometimes")
    with pytest.raises(ConfigurationError, match="'on'"):
        ocp.add_tracking("z", 1.0)
    with pytest.raises(ConfigurationError, match="out of range"):
        ocp.add_tracking("x", 1.0, index=[3])
    with pytest.raises(ConfigurationError, match="finite"):
        ocp.add_bound(Affine(x=[np.nan, 0.0]), upper=1.0)


def test_duplicate_names_and_reserved_params(ocp):
    ocp.add_tracking("u", 1.0, name="a")
    with pytest.raises(ConfigurationError, match="already exists"):
        ocp.add_tracking("u", 1.0, name="a")
    with pytest.raises(ConfigurationError, match="reserved"):
        Param("x0")


def test_resolve_parameters(ocp):
    ocp.add_tracking("x", 1.0, index=0, reference=Param("r"), name="t")
    ocp.set_input_bounds(Param("lo"), 1.0)
    assert ocp.parameter_names == {"r", "lo"}
    with pytest.raises(ConfigurationError, match="'lo'"):
        ocp.resolve({"x0": np.zeros(2), "r": 1.0})
    vals = ocp.resolve({"r": np.arange(5.0), "lo": -np.ones((5, 1))})
    # (N,) values for m=1: step N holds the last value; the tracking const is -r
    np.testing.assert_allclose(vals["terms"]["t"]["const"][:, 0], -np.array([1.0, 2.0, 3.0, 4.0, 4.0]))
    with pytest.raises(ConfigurationError, match="input bounds: infeasible at step 2"):
        lo = -np.ones((5, 1))
        lo[2] = 3.0
        ocp.resolve({"r": 0.0, "lo": lo})


def test_resolve_value_shapes():
    assert resolve_value(1.0, 2, 3, None, "v").shape == (4, 2)
    np.testing.assert_array_equal(resolve_value(np.arange(3.0), 1, 3, None, "v")[:, 0], [0, 1, 2, 2])
    with pytest.raises(DimensionError, match="v must be"):
        resolve_value(np.zeros((2, 2)), 2, 3, None, "v")


def test_runtime_parameters():
    model = LinearModel(np.eye(2), np.ones((2, 1)), E=np.ones((2, 1)))
    ocp = OCP(model, 4, 0.1, form="velocity")
    with pytest.raises(ConfigurationError, match="x0"):
        ocp.runtime({})
    with pytest.raises(ConfigurationError, match="u_prev"):
        ocp.runtime({"x0": np.zeros(2)})
    with pytest.raises(ConfigurationError, match="'d'"):
        ocp.runtime({"x0": np.zeros(2), "u_prev": np.zeros(1)})
    with pytest.raises(ConfigurationError, match="x_prev"):
        ocp.runtime({"x0": np.zeros(2), "u_prev": np.zeros(1), "d": 1.0})
    with pytest.raises(DimensionError, match="x0"):
        ocp.runtime({"x0": np.zeros(3), "u_prev": np.zeros(1), "d": 1.0, "x_prev": np.zeros(2)})
    rt = ocp.runtime({"x0": np.zeros(2), "u_prev": np.zeros(1), "d": np.array([1.0]), "x_prev": np.zeros(2)})
    assert rt["D"].shape == (4, 1)


def test_evaluate_known_answer():
    ocp, params = double_integrator(10)
    X, U = double_integrator_unconstrained_solution()
    ev = ocp.evaluate(X, U, params)
    assert ev["dynamics_residual"] < 1e-12
    assert ev["max_violation"] == 0.0
    # a perturbation of the optimum increases the cost (optimality of the known answer)
    U2 = U + 1e-3
    X2 = np.vstack([X[0], np.zeros((10, 2))])
    for k in range(10):
        X2[k + 1] = ocp.model.step(X2[k], U2[k])
    assert ocp.evaluate(X2, U2, params)["cost"] > ev["cost"]
