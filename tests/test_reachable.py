"""The stored reachable set of the airpath set-points: coverage of fresh steady states, projection, errors."""

from __future__ import annotations

import numpy as np
import pytest

from lmpc.engine.reachable import ReachableSet, describe, load_reachable_set
from lmpc.engine.steady import steady_state
from lmpc.errors import ConfigurationError, ModelLoadError, SolverError


@pytest.fixture(scope="module")
def rs():
    return load_reachable_set()


def test_fresh_steady_states_between_the_grid_points_are_inside(rs):
    """Steady states of the plant at off-grid operating points and actuator positions off the sampling grid
    lie in the (margin-free) polygon; a point far outside the actuator box's image does not."""
    rng = np.random.default_rng(5)
    loose = ReachableSet(rs.data, margin=0.0)
    inside, n = 0, 0
    for _ in range(40):
        ne, w = rng.uniform(700, 1900), rng.uniform(20, 200)
        e, v = rng.uniform(5, 75), rng.uniform(25, 95)
        try:
            s = steady_state(ne, w, e, v)
        except SolverError:
            continue
        n += 1
        inside += loose.contains(ne, w, s.outputs["p_im_kpa"], s.outputs["chi_egr"], tol=1e-6)
    assert n >= 30 and inside / n >= 0.9
    assert not loose.contains(1200.0, 100.0, 600.0, 0.2)
    box = describe(rs, 1200.0, 100.0)
    assert 80.0 < box["p_im_kpa"][0] < box["p_im_kpa"][1] < 400.0 and 0.0 <= box["chi"][1] < 0.8


def test_projection_is_the_nearest_point_and_idempotent(rs):
    from scipy.optimize import minimize

    ne, w = 1300.0, 120.0
    h, Nd, sc = rs.support(ne, w), rs.directions, rs.scale
    for p, c in [(500.0, 0.1), (90.0, 0.6), (200.0, -0.2), (150.0, 0.05)]:
        pp, cc = rs.project(ne, w, p, c)
        assert rs.contains(ne, w, pp, cc, tol=1e-7)
        assert rs.project(ne, w, pp, cc) == pytest.approx((pp, cc))
        z = np.array([p, c]) / sc
        ref = minimize(lambda q: np.sum((q - z) ** 2), x0=np.array([pp, cc]) / sc, method="SLSQP",
                       constraints=[{"type": "ineq", "fun": lambda q: h - Nd @ q}], options={"ftol": 1e-12})
        np.testing.assert_allclose(np.array([pp, cc]) / sc, ref.x, atol=1e-5)
    # a reachable point is returned unchanged
    s = steady_state(ne, w, 40.0, 60.0)
    q = (s.outputs["p_im_kpa"], s.outputs["chi_egr"])
    if rs.contains(ne, w, *q):
        assert rs.project(ne, w, *q) == q


def test_errors(rs, tmp_path):
    with pytest.raises(ConfigurationError, match="p_im_kpa must be finite"):
        rs.project(1200.0, 100.0, float("nan"), 0.1)
    with pytest.raises(ModelLoadError, match="not found"):
        load_reachable_set(str(tmp_path / "missing.npz"))
    bad = dict(rs.data, h=rs.data["h"][:, :, :3])
    with pytest.raises(ModelLoadError, match="expected finite values of shape"):
        ReachableSet(bad)
    with pytest.raises(ConfigurationError, match="margin"):
        ReachableSet(rs.data, margin=-1.0)
