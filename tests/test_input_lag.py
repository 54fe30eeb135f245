"""The input-lag composite model (lmpc.models.InputLagModel) and the EMPC's airpath-aware prediction."""

import numpy as np
import pytest

from lmpc.errors import ConfigurationError
from lmpc.models import InputLagModel, LinearModel


def base_linear():
    # x+ = 0.9 x + [0.5, -0.2, 0.1] u + 0.3 d
    return LinearModel(A=[[0.9]], B=[[0.5, -0.2, 0.1]], E=[[0.3]])


def test_lag_states_follow_first_order_responses_and_feed_the_base_model():
    m = InputLagModel(base_linear(), {0: 1.0, 2: 0.0}, dt=0.1)
    a = 1 - np.exp(-0.1)
    assert m.nx == 3 and np.allclose(m.a, [a, 1.0])
    x = np.array([2.0, 4.0, 7.0])           # base state, lag of u0, lag of u2
    u = np.array([10.0, 1.0, 3.0])
    xn = m.step(x, u, [0.5])
    # the base model sees the lag states (4, 7) in place of u0, u2 and the command u1 directly
    assert xn[0] == pytest.approx(0.9 * 2 + 0.5 * 4 - 0.2 * 1 + 0.1 * 7 + 0.3 * 0.5)
    assert xn[1] == pytest.approx(4 + a * (10 - 4))
    assert xn[2] == pytest.approx(3.0)      # tau = 0: the command passes in one step
    # held command: the lag converges to it geometrically
    x = np.array([0.0, 0.0, 0.0])
    for _ in range(30):
        x = m.step(x, u, [0.0])
    assert x[1] == pytest.approx(10 * (1 - (1 - a) ** 30))


def test_jacobians_match_finite_differences_and_casadi():
    pytest.importorskip("casadi")
    from lmpc.sim.compose import default_rnn

    m = InputLagModel(default_rnn(), {"p_im_kpa": 2.0, "chi_egr": 0.1})
    assert [s.name for s in m.state_specs] == ["nox_ppm", "soot_pct", "p_im_kpa", "chi_egr"]
    rng = np.random.default_rng(0)
    X = np.column_stack([rng.uniform(50, 400, 4), rng.uniform(0, 30, 4), rng.uniform(110, 250, 4), rng.uniform(0, .3, 4)])
    U = np.column_stack([rng.uniform(110, 250, 4), rng.uniform(0, .3, 4), rng.uniform(20, 150, 4)])
    D = rng.uniform(800, 1600, (4, 1))
    F, A, B, E = m.jacobians(X, U, D)
    f, _ = m.to_casadi()
    h = 1e-6
    for k in range(4):
        assert np.allclose(F[k], m.step(X[k], U[k], D[k]))
        assert np.allclose(np.asarray(f(X[k], U[k], D[k])).ravel(), F[k], rtol=1e-10, atol=1e-9)
        Af = np.column_stack([(m.step(X[k] + h * e, U[k], D[k]) - m.step(X[k] - h * e, U[k], D[k])) / (2 * h)
                              for e in np.eye(4)])
        Bf = np.column_stack([(m.step(X[k], U[k] + h * e, D[k]) - m.step(X[k], U[k] - h * e, D[k])) / (2 * h)
                              for e in np.eye(3)])
        hd = h * abs(D[k, 0])                                         # the speed is ~1e3: a relative step
        Ef = (m.step(X[k], U[k], D[k] + hd) - m.step(X[k], U[k], D[k] - hd)) / (2 * hd)
        assert np.allclose(Af, A[k], rtol=1e-5, atol=1e-6 * np.abs(A[k]).max())
        assert np.allclose(Bf, B[k], rtol=1e-5, atol=1e-6 * np.abs(B[k]).max())
        assert np.allclose(Ef, E[k][:, 0], rtol=1e-5, atol=1e-9)
    # the set-point of a lagged input acts on the emissions only through the lag state
    assert np.all(B[:, :2, :2] == 0) and np.all(B[:, 2:, 2] == 0)


@pytest.mark.parametrize("lags, match", [({"boost": 1.0}, "not an input"), ({0: -1.0}, ">= 0"), ({}, "distinct")])
def test_bad_lags_are_named(lags, match):
    with pytest.raises(ConfigurationError, match=match):
        InputLagModel(base_linear(), lags, dt=0.1)
    with pytest.raises(ConfigurationError, match="dt"):
        InputLagModel(base_linear(), {0: 1.0})


def test_airpath_aware_empc_cuts_fuel_at_a_tip_in_that_the_papers_model_misses():
    """A WHTC tip-in of the baseline-like scenario A (t = 260 s of a full run with earlier models): the plant's p_im
    lags its set-point (112 against 205 kPa), lambda < 1, the plant soot is 36 %.  The limit is 20 %: the shipped
    RNN's airpath-aware prediction of A's plan stays at 25-43 % there.  Fed the
    set-points, the RNN predicts soot far below the limit and C acts like A; with the airpath lags started from
    the measured p_im/chi it predicts the peak, and C trims the fuel to its bound 0.95 w_trg and lowers the EGR-rate
    set-point while A does not."""
    from lmpc.control.empc import EconomicMPC
    from lmpc.engine.calibration import default_maps
    from lmpc.sim.compose import default_rnn
    from lmpc.sim.scenarios import load_scenario

    model, maps = default_rnn(), default_maps()
    meas = {"nox_ppm": 626.8, "soot_pct": 36.22, "N_e": 1103.7, "w_inj_trg": 188.3, "p_im_kpa": 112.0,
            "chi_egr": 0.2291}
    refs = {"p_im_trg": 204.86, "chi_trg": 0.1733}
    lim = 20.0

    def settle(name, **kw):
        c = EconomicMPC(model, maps, load_scenario(name).with_soot_limit(lim).empc_config(**kw))
        c.reset(meas, refs)
        for _ in range(3):
            s = c.step(meas, refs)
        assert s.status in ("optimal", "inaccurate")
        return c, s

    _, paper_c = settle("C", airpath_lag_s=None)
    assert paper_c.plan["x"][1:, 1].max() < lim                      # the paper's model sees no peak
    ca, a = settle("A")
    cc, c = settle("C")
    assert ca.model.nx == 4 and a.plan["x"].shape == (11, 4)
    assert a.plan["x"][1:, 1].min() > lim                            # A's plan: soot above the limit throughout
    f_min = cc.config.fuel_min_fraction                              # C's fuel bound: 0.95 w_trg
    assert f_min == 0.95 and c.u[2] <= (f_min + 0.01) * meas["w_inj_trg"] and c.u[2] >= f_min * meas["w_inj_trg"] - 1e-6
    assert c.u[1] < a.u[1] - 0.05                                    # less EGR: more oxygen
    _, Xn = cc.nonlinear_cost(c.plan["u"])                           # the plan through the nonlinear model
    _, Xa = ca.nonlinear_cost(a.plan["u"])
    assert Xn[2:, 1].mean() < Xa[2:, 1].mean() - 5.0


def test_airpath_lag_study_finds_the_lags_of_a_known_loop():
    """Signals made by a known lagged loop (tau 2.0 s / 0.2 s): the study's best row is that pair, with zero
    error, and the paper's set-point model is worse."""
    from lmpc.sim.compose import default_rnn
    from lmpc.studies.diagnostics import airpath_lag_study

    rnn = default_rnn()
    true = InputLagModel(rnn, {0: 2.0, 1: 0.2})
    rng = np.random.default_rng(5)
    T = 300
    ref = np.column_stack([np.repeat(rng.uniform(120, 240, T // 20), 20), np.repeat(rng.uniform(0.05, 0.3, T // 20), 20),
                           np.repeat(rng.uniform(40, 160, T // 20), 20)])
    ne = np.full(T, 1200.0)
    x = np.array([200.0, 3.0, 150.0, 0.15])
    X = [x]
    for k in range(T - 1):
        x = true.step(x, ref[k], [ne[k]])
        X.append(x)
    X = np.asarray(X)
    sig = {"nox_ppm": X[:, 0], "soot_pct": X[:, 1], "p_im_kpa": X[:, 2], "chi_egr": X[:, 3], "n_e": ne,
           "p_im_ref_kpa": ref[:, 0], "chi_ref": ref[:, 1], "w_inj_cmd": ref[:, 2]}
    rows = airpath_lag_study(rnn, sig, log_dt=0.1, taus_p_im=(1.0, 2.0, 5.0), taus_chi=(0.05, 0.2, 1.0))
    best = min(rows[1:], key=lambda r: r["soot_mae_pct"] + r["nox_mae_ppm"] / 100)
    assert (best["tau_p_im"], best["tau_chi"]) == (2.0, 0.2)
    assert best["soot_mae_pct"] < 1e-9 and best["nox_mae_ppm"] < 1e-7
    assert rows[0]["tau_p_im"] is None and rows[0]["soot_mae_pct"] > 0.05
    with pytest.raises(ConfigurationError, match="lack"):
        airpath_lag_study(rnn, {"nox_ppm": X[:, 0]}, log_dt=0.1)


def test_scenario_file_can_choose_the_papers_prediction_model(tmp_path):
    """``airpath_lag_s = []`` in an [empc] table is the paper's model (TOML has no null); the default is lagged."""
    from lmpc.control.empc import EMPCConfig
    from lmpc.sim.scenarios import load_scenario

    src = (load_scenario("C").path).read_text()
    p = tmp_path / "C_paper.toml"
    p.write_text(src.replace("[empc]\n", "[empc]\nairpath_lag_s = []\n"))
    assert load_scenario(p).empc_config().airpath_lag_s is None
    assert load_scenario("C").empc_config().airpath_lag_s == (2.0, 0.1)
    with pytest.raises(ConfigurationError, match="airpath_lag_s"):
        EMPCConfig(airpath_lag_s=(1.0,))
