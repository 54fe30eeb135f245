"""The economic MPC: the paper's cost term by term, bounds, the soft soot limit, variants, fallbacks."""

from __future__ import annotations

import numpy as np
import pytest

from lmpc.control.empc import EconomicMPC, EMPCConfig, build_empc_ocp, paper_cost
from lmpc.errors import ConfigurationError, DimensionError, SolverError
from lmpc.nn import RNN


def toy_steady_state(v: np.ndarray) -> np.ndarray:
    """Engine-like static maps: NOx falls with EGR and rises with fuel; soot falls with boost, rises with fuel."""
    p, chi, ne, w = v.T
    nox = 700.0 * np.exp(-5.0 * (chi - 0.2)) * (0.4 + w / 170.0) * (1.0 + 0.001 * (p - 200.0))
    soot = 1.2 * np.exp(-0.015 * (p - w - 100.0)) * (1.0 + 2.0 * (chi - 0.2)) * (0.7 + ne / 4000.0)
    return np.column_stack([nox, soot])


def toy_rnn(seed: int = 0) -> RNN:
    """A seeded RNN of the paper's shape (6-15-5-2, tanh) fitted (random features + least squares on the
    output layer) to the first-order system ``x+ = x + 0.4 (x_ss(u) - x)`` of :func:`toy_steady_state`."""
    rng = np.random.default_rng(seed)
    xo, xs = np.array([800.0, 2.5]), np.array([1000.0, 3.0])
    vo, vs = np.array([200.0, 0.2, 1400.0, 125.0]), np.array([100.0, 0.2, 800.0, 125.0])
    M = 6000
    X = np.column_stack([rng.uniform(100, 1600, M), rng.uniform(0.1, 5.0, M)])
    V = np.column_stack([rng.uniform(100, 300, M), rng.uniform(0.0, 0.4, M), rng.uniform(600, 2200, M),
                         rng.uniform(0, 250, M)])
    Y = X + 0.4 * (toy_steady_state(V) - X)
    W1 = rng.normal(0, 0.6, (15, 6))
    b1 = rng.normal(0, 0.3, 15)
    W2 = rng.normal(0, 0.6, (5, 15))
    b2 = rng.normal(0, 0.3, 5)
    S0 = np.column_stack([(X - xo) / xs, (V - vo) / vs])
    H = np.tanh(np.tanh(S0 @ W1.T + b1) @ W2.T + b2)
    T = np.arctanh(np.clip((Y - xo) / xs, -0.95, 0.95))
    Hb = np.column_stack([H, np.ones(M)])
    sol = np.linalg.lstsq(Hb, T, rcond=None)[0]
    return RNN([W1, W2, sol[:5].T], [b1, b2, sol[5]], x_offset=xo, x_scale=xs, v_offset=vo, v_scale=vs)


class FlatMaps:
    """Calibration-map stand-in: p_im_trg = 100 + w, chi_trg = 0.2."""

    def setpoints(self, n_e, w_inj):
        w = np.asarray(w_inj, dtype=float)
        return 100.0 + w, 0.2 + 0.0 * w


MEAS = {"nox_ppm": 600.0, "soot_pct": 2.0, "N_e": 1400.0, "w_inj_trg": 100.0}


def empc(variant="rti", **kw):
    return EconomicMPC(toy_rnn(), FlatMaps(), variant=variant, **kw)


def settle(c, n=15, meas=MEAS):
    s = None
    for _ in range(n):
        s = c.step(meas)
    return s


# ---------------------------------------------------------------------------------------------- formulation
@pytest.mark.parametrize("limit", [None, 1.5])
@pytest.mark.parametrize("form", ["positional", "velocity"])
def test_ocp_cost_is_the_papers_term_by_term(limit, form):
    cfg = EMPCConfig(alpha=0.01, beta=40.0, gamma=0.7, eta=0.003, zeta=30.0, R=(0.02, 5.0, 0.1),
                     soot_limit=limit, form=form, airpath_lag_s=None)
    model = toy_rnn()
    ocp = build_empc_ocp(model, cfg)
    names = {t.name: t.kind for t in ocp.terms}
    assert names["p_im_tracking"] == "quadratic" and names["chi_tracking"] == "quadratic"
    assert names["fuel"] == "l1" and names["nox"] == "l1"
    assert ("soot" in names) == (limit is not None)
    rng = np.random.default_rng(3)
    N = cfg.N
    X = np.column_stack([rng.uniform(100, 900, N + 1), rng.uniform(0.5, 3.0, N + 1)])
    U = np.column_stack([rng.uniform(120, 250, N), rng.uniform(0.05, 0.35, N), rng.uniform(90, 100, N)])
    p_trg, chi_trg, w_trg = rng.uniform(150, 220, N), rng.uniform(0.1, 0.3, N), np.full(N, 100.0)
    u_prev = np.array([180.0, 0.2, 95.0])
    params = {"x0": X[0], "u_prev": u_prev, "d": np.full((N, 1), 1400.0), "p_trg": p_trg, "chi_trg": chi_trg,
              "w_trg": w_trg, "u_lo": np.tile([0.0, 0.0, 0.0], (N, 1)), "u_hi": np.tile([1e3, 1.0, 1e3], (N, 1)),
              "x_prev": X[0], "d_prev": np.array([1400.0])}
    if limit is not None:
        params["soot_lim"] = limit
    got = ocp.evaluate(X, U, params)["cost"]
    want = paper_cost(X, U, u_prev, p_trg, chi_trg, w_trg, cfg)
    assert got == pytest.approx(want, rel=1e-12)
    # and each single term: switch all weights but one off
    for only in ("alpha", "beta", "gamma", "eta", "zeta", "R"):
        zero = {k: 0.0 for k in ("alpha", "beta", "gamma", "eta")}
        zero["R"] = (0.0, 0.0, 0.0)
        zero["zeta"] = cfg.zeta if only == "zeta" else 1e-9
        one = cfg.replace(**{**zero, only: getattr(cfg, only)})
        if only == "zeta" and limit is None:
            continue
        o = build_empc_ocp(model, one)
        assert o.evaluate(X, U, params)["cost"] == pytest.approx(paper_cost(X, U, u_prev, p_trg, chi_trg, w_trg, one),
                                                                 rel=1e-10, abs=1e-9)


def test_config_validation():
    with pytest.raises(ConfigurationError, match="variant"):
        EMPCConfig(variant="fast")
    with pytest.raises(ConfigurationError, match="eta"):
        EMPCConfig(eta=-1.0)
    with pytest.raises(ConfigurationError, match="unknown EMPC option"):
        EMPCConfig().replace(etta=1.0)
    with pytest.raises(DimensionError):
        build_empc_ocp(toy_rnn().with_inputs(["p_im_kpa", "chi_egr", "w_inj_mg", "speed_rpm"]), EMPCConfig())


# ---------------------------------------------------------------------------------------------- behaviour
@pytest.mark.parametrize("variant", ["lti", "rti", "sqp", "ipopt"])
def test_bounds_respected_and_finite(variant):
    c = empc(variant, eta=0.05, p_im_band_kpa=(20.0, 25.0), chi_band=(0.05, 0.08))
    for w in (100.0, 60.0, 0.0, 150.0):
        s = settle(c, 4, {**MEAS, "w_inj_trg": w})
        assert np.all(np.isfinite(s.u)) and s.fallback is None, s.status
        p_trg, chi_trg = 100.0 + w, 0.2
        tol = 1e-3
        assert p_trg - 20 - tol <= s.u[0] <= min(350.0, p_trg + 25) + tol
        assert chi_trg - 0.05 - tol <= s.u[1] <= chi_trg + 0.08 + tol
        assert 0.9 * w - tol * max(w, 1) <= s.u[2] <= w + tol * max(w, 1)
        U = s.plan["u"]
        assert np.all(U[:, 2] <= w + 1e-2) and np.all(U[:, 2] >= 0.9 * w - 1e-2)


def test_soft_soot_limit_active_only_when_needed():
    # a loose limit: no slack
    c = empc("ipopt", eta=0.001, soot_limit=50.0)
    s = settle(c, 3)
    assert np.max(s.plan["soot_slack"]) < 1e-5
    # predicted soot of the unconstrained plan, then a limit below it
    free = settle(empc("rti", eta=0.001), 10)
    peak = float(free.plan["x"][1:, 1].max())
    for variant in ("rti", "ipopt"):
        c = empc(variant, eta=0.001, soot_limit=peak - 0.3, zeta=5.0)
        s = settle(c, 10)
        X, eps = s.plan["x"], s.plan["soot_slack"]
        assert np.all(X[1:, 1] <= peak - 0.3 + eps + 1e-3)
        assert np.all(eps >= -1e-4)
        # the slack is positive only where the soot would otherwise be above the limit
        above = X[1:, 1] > peak - 0.3 + 1e-3
        assert np.all(eps[~above] < 1e-3)
        # the limit lowers the predicted soot against the free plan
        assert X[1:, 1].max() < peak


def test_higher_eta_lowers_predicted_nox():
    totals = []
    for eta in (0.0, 0.005, 0.05):
        s = settle(empc("sqp", eta=eta), 6)
        totals.append(float(s.plan["x"][1:, 0].sum()))
    assert totals[0] > totals[1] > totals[2]


def _model_loop(c, n, x0=(600.0, 2.0)):
    """Closed loop on the RNN itself (no mismatch): the measurement follows the prediction."""
    m = toy_rnn()
    x = np.array(x0)
    out = []
    for _ in range(n):
        s = c.step({**MEAS, "nox_ppm": x[0], "soot_pct": x[1]})
        out.append(s.u.copy())
        x = m.step(x, s.u, [MEAS["N_e"]])
    return np.array(out)


def test_rti_agrees_with_ipopt_on_a_step():
    """On a consistent closed loop (plant = prediction model) RTI tracks the IPOPT solution step by step."""
    ua = _model_loop(empc("rti", eta=0.003), 20)
    ub = _model_loop(empc("ipopt", eta=0.003), 20)
    span = np.array([80.0, 0.3, 10.0])
    assert np.all(np.abs(ua[3:] - ub[3:]) / span < 0.02), np.abs(ua - ub).max(axis=0)


def test_sqp_converges_to_ipopt():
    a, b = empc("sqp", eta=0.02, sqp_max_iter=30, sqp_tol=1e-6), empc("ipopt", eta=0.02)
    sa, sb = a.step(MEAS), b.step(MEAS)
    assert sa.info["sqp_qps"] >= 2
    span = np.array([80.0, 0.3, 10.0])
    assert np.all(np.abs(sa.plan["u"] - sb.plan["u"]) / span < 5e-3)
    assert a.nonlinear_cost(sa.plan["u"])[0] == pytest.approx(a.nonlinear_cost(sb.plan["u"])[0], rel=1e-3)


@pytest.mark.parametrize("solver", ["osqp", "clarabel"])
def test_any_backend(solver):
    s = settle(empc("rti", solver=solver, eta=0.01), 5)
    assert s.status == "optimal" and np.all(np.isfinite(s.u))


def test_velocity_form_runs_and_is_offset_aware():
    s = settle(empc("rti", form="velocity", eta=0.01), 5)
    assert s.fallback is None and np.all(np.isfinite(s.u))


# ---------------------------------------------------------------------------------------------- fallbacks
def test_fallback_shift_hold_raise():
    c = empc("rti", eta=0.01, fallback="shift")
    s0 = settle(c, 5)
    c.force_failure(1)
    s1 = c.step(MEAS)
    assert s1.fallback == "shift" and s1.status == "numerical_error"
    assert np.allclose(s1.u, s0.plan["u"][1])
    h = empc("rti", eta=0.01, fallback="hold")
    s0 = settle(h, 5)
    h.force_failure(1)
    s1 = h.step(MEAS)
    assert s1.fallback == "hold" and np.allclose(s1.u, s0.u)
    r = empc("rti", fallback="raise")
    r.force_failure(1)
    with pytest.raises(SolverError):
        r.step(MEAS)


def test_nan_measurement_never_reaches_the_output():
    c = empc("rti", eta=0.01)
    settle(c, 3)
    s = c.step({**MEAS, "nox_ppm": float("nan")})
    assert s.fallback == "shift" and np.all(np.isfinite(s.u))
    # first step failing: the map targets are held
    c = empc("rti", eta=0.01)
    c.force_failure(1)
    s = c.step(MEAS)
    assert np.allclose(s.u, [200.0, 0.2, 100.0])


def test_preview_uses_the_cycle():
    c = empc("rti", eta=0.01, preview=True)
    prev = {"n_e": np.full(10, 1400.0), "w_inj_trg": np.linspace(100, 50, 10)}
    s = c.step(MEAS, {"preview": prev})
    assert np.all(s.plan["u"][:, 2] <= prev["w_inj_trg"] + 1e-2)
    assert s.plan["u"][-1, 2] < 60.0


def test_same_seed_same_result():
    a = settle(empc("rti", eta=0.01), 5).u
    b = settle(empc("rti", eta=0.01), 5).u
    assert np.array_equal(a, b)


def test_p_im_floor_near_idle():
    """The adjusted p_im is not lowered below min(p_trg, p_im_floor_kpa) (unreachable near idle)."""
    c = empc("rti", eta=0.05, p_im_floor_kpa=110.0)
    s = settle(c, 4, {**MEAS, "w_inj_trg": 2.0})          # FlatMaps: p_trg = 102 kPa < floor
    assert s.u[0] >= 102.0 - 1e-3
    c = empc("rti", eta=0.05, p_im_floor_kpa=110.0)
    s = settle(c, 4, {**MEAS, "w_inj_trg": 100.0})        # p_trg = 200 kPa: the floor (110) does not bind
    assert s.info["p_im_trg_kpa"] == 200.0 and s.u[0] >= 110.0 - 1e-3


def test_targets_by_reference_skip_the_maps():
    class NoMaps:
        def setpoints(self, n_e, w):
            raise AssertionError("maps evaluated although the references carry the targets")

    c = EconomicMPC(toy_rnn(), NoMaps(), variant="rti")
    refs = {"p_im_trg": 190.0, "chi_trg": 0.21}
    c.reset(MEAS, refs)
    s = c.step(MEAS, refs)
    assert s.info["p_im_trg_kpa"] == 190.0 and s.info["chi_trg"] == 0.21 and np.all(np.isfinite(s.u))


def test_shipped_rnn_soot_limit_is_met_at_a_whtc_tip_in():
    """The paper's prediction model (set-points into the RNN, ``airpath_lag_s=None``).  At a WHTC tip-in state (t = 1341.6 s of scenario A with the earlier models) the shipped RNN (identified on
    actuator-excited data, docs/models.md) predicts 9.5 % soot on the map targets -- below the WHTC limit 11.86 %,
    so the limit is set to 5 % here.  C meets it in the prediction with (almost) no slack, the plan respects
    lim + slack, the first fuel move stays within [0.9 w_trg, w_trg], and the same input plan through the nonlinear
    RNN stays near the limit (RTI linearisation error) and far below A's peak."""
    from lmpc.engine.calibration import default_maps
    from lmpc.sim.scenarios import load_scenario
    from lmpc.studies.reproduce import default_rnn

    model, maps = default_rnn(), default_maps()
    meas = {"nox_ppm": 112.4, "soot_pct": 4.74, "N_e": 859.7, "w_inj_trg": 181.13}
    refs = {"p_im_trg": 188.46, "chi_trg": 0.1539}
    lim = 5.0
    steps, ctl = {}, {}
    for name in ("A", "C"):
        c = EconomicMPC(model, maps, load_scenario(name).with_soot_limit(lim).empc_config(airpath_lag_s=None))
        c.reset(meas, refs)
        steps[name], ctl[name] = c.step(meas, refs), c
        assert steps[name].status == "optimal"
    a, s = steps["A"], steps["C"]
    assert a.plan["x"][1:, 1].max() > lim + 3.0                       # without the limit: a predicted peak
    X, eps = s.plan["x"], s.plan["soot_slack"]
    assert np.all(X[1:, 1] <= lim + eps + 1e-2)                        # the plan respects lim + slack
    assert eps.max() < 0.05                                            # met with the inputs, not the slack
    assert 0.9 * meas["w_inj_trg"] - 1e-6 <= s.u[2] < a.u[2] - 1.0     # fuel trimmed, not below the floor
    # the same input plan through the nonlinear RNN: the soot stays near the limit (RTI linearisation error)
    _, Xn = ctl["C"].nonlinear_cost(s.plan["u"])
    assert np.all(Xn[1:, 1] <= lim + eps + 1.5)                        # here up to +0.7 % soot
    assert Xn[1:, 1].max() < a.plan["x"][1:, 1].max() - 3.0


def test_wrap_solver_sees_every_qp_and_ipopt_has_none():
    """The public hook the studies use: a wrapper around the backend receives every QP of the loop."""
    c = empc("rti", eta=0.01)
    assert c.qp_layout is not None and c.qp_layout.n > 0
    calls = []

    class Counting:
        def __init__(self, inner):
            self.inner = inner

        def __getattr__(self, name):
            return getattr(self.inner, name)

        def solve(self):
            calls.append(1)
            return self.inner.solve()

    c.wrap_solver(Counting)
    s = settle(c, 4)
    assert len(calls) == 4 and s.status == "optimal"
    ip = empc("ipopt", eta=0.01)
    assert ip.qp_layout is None
    with pytest.raises(ConfigurationError, match="no QP backend"):
        ip.wrap_solver(Counting)
