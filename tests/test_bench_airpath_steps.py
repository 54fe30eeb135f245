"""``lmpc bench airpath-steps`` (lmpc.studies.airpath_steps): reachable step targets, the metrics, the JSON keys."""

from __future__ import annotations

import json

import numpy as np
import pytest

from lmpc.studies import airpath_steps as B


def test_step_targets_are_steady_states_of_the_plant():
    dropped = []
    cases = B.step_cases([(1200.0, 100.0)], kinds=("p_im", "chi"), directions=(1, -1), dropped=dropped)
    assert [(c["kind"], c["direction"]) for c in cases] == [("p_im", "up"), ("p_im", "down"), ("chi", "up"),
                                                           ("chi", "down")] and dropped == []
    # at 800 rpm / 62.5 mg the turbo has no authority: no steady state 6 % (or 3 %, 1.5 %) above p_im with chi
    # held has its actuators inside the box; the step is dropped and listed
    far: list = []
    assert B.step_cases([(800.0, 62.5)], kinds=("p_im",), directions=(1,), dropped=far) == []
    assert [(d["kind"], d["direction"]) for d in far] == [("p_im", "up")]
    for c in cases:
        if c["kind"] == "p_im":       # the other output is held
            assert c["chi1"] == pytest.approx(c["chi0"], abs=1e-6) and abs(c["p1"] - c["p0"]) > 2.0
        else:
            assert c["p1"] == pytest.approx(c["p0"], abs=1e-3) and abs(c["chi1"] - c["chi0"]) > 0.005
        assert 0.0 < c["u1"][0] < 80.0 and 20.0 < c["u1"][1] < 100.0
        ol = B.run_case(c, None, T=8.0)        # the open-loop actuator step ends at the target
        assert ol["steady_error_pim_kpa"] < 0.3 and ol["steady_error_chi"] < 1e-3
        assert 0.5 < ol["settle_pim_s"] < 8.0 or c["kind"] == "chi"


def test_settling_and_overshoot_metrics():
    t = B.DT * np.arange(1, 101)
    y = np.where(t < 0.5, 0.0, 1.0)
    assert B.settle_time(t, y, 1.0, 0.1) == pytest.approx(0.5, abs=1e-9)
    assert B.settle_time(t, np.ones(100), 1.0, 0.1) == 0.0


def test_quick_bench_through_the_cli(capsys):
    from lmpc.cli import main

    rc = main(["bench", "airpath-steps", "--", "--quick", "--T", "2", "--cpu", "-1"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    for k in ("settle_ratio_pim_median", "settle_ratio_pim_max", "settle_chi_s_max", "overshoot_pct_max",
              "steady_error_pim_kpa_max", "steady_error_chi_max", "step_ms_p50", "cases", "goals",
              "settle_ratio_pim_bound_median", "settle_ratio_pim_bound_max", "settle_ratio_pim_mpc_over_bound_median"):
        assert k in out
    assert len(out["cases"]) + len(out["dropped_steps"]) == 12
    assert len(out["cases"]) >= 10 and {c["kind"] for c in out["cases"]} == {"p_im", "chi", "joint"}
    assert all(np.isfinite(out[k]) for k in B.GOALS)
    assert set(out["goals"]) == set(B.GOALS) and all(isinstance(g["met"], bool) for g in out["goals"].values())
    assert out["fallbacks"] == 0
    # the step's phases (medians over the steps), the rest of the step outside them as "other"
    ph = out["step_phase_ms_p50"]
    assert set(ph) == set(B.PHASES) | {"other", "model", "compiled"} and all(v >= 0 for v in ph.values())
    assert 0 < ph["solve"] < out["step_ms_p50"] and ph["update"] > 0
    # the compiled model evaluations happen inside the target and linearize phases
    assert 0 < ph["model"] < ph["linearize"] + ph["target"] and ph["compiled"] > ph["solve"]
    # top level: the closed loops' default (fast_tracking); the paper's composition and the 1-s one beside it
    assert out["config"]["structure"] == "state_feedback"
    assert out["paper"]["config"]["structure"] == "composition" and out["paper"]["config"]["ff_stage_steps"] == [1] * 10
    assert out["long_horizon"]["config"]["ff_stage_steps"] == [1, 1, 1, 2, 2, 3, 4, 6, 8, 10, 12]
    assert {"mpc", "mpc_paper", "mpc_long_horizon", "open_loop"} <= set(out["cases"][0])


def test_controller_factory_presets():
    assert B.controller_factory({"preset": "fast"})().structure == "state_feedback"
    assert B.controller_factory({"preset": "fast", "weights": {"q_pim": 0.1}})().weights.s_u.tolist() == [1e-3, 1e-3]
    with pytest.raises(B.ConfigurationError, match="preset must be one of"):
        B.controller_factory({"preset": "slow"})


def test_bench_rejects_a_short_horizon_time():
    from lmpc.bench.airpath_steps import run
    from lmpc.errors import ConfigurationError

    with pytest.raises(ConfigurationError, match="--T must be > 1 s"):
        run(quick=True, T=0.5)


def test_overshoot_is_in_percent_of_steps_above_the_band_floor():
    P = np.r_[np.zeros(5), np.full(5, 10.5)]            # p_im step 0 -> 10 kPa, 0.5 kPa past the target
    C = np.r_[np.zeros(5), np.full(5, -0.004)]          # chi step 0 -> -0.001 (below the 0.005 floor), 0.003 past
    case = {"kind": "joint", "p0": 0.0, "p1": 10.0, "chi0": 0.0, "chi1": -0.001}
    m = B.overshoot(case, P, C)
    assert m["overshoot_pim_kpa"] == pytest.approx(0.5) and m["overshoot_chi"] == pytest.approx(0.003)
    assert m["overshoot_pct"] == pytest.approx(5.0)     # the chi step is below its floor: not in % of it
    m = B.overshoot({**case, "kind": "chi"}, P, C)      # chi only, below the floor: undefined
    assert np.isnan(m["overshoot_pct"]) and m["overshoot_pim_kpa"] == 0.0
    m = B.overshoot({**case, "chi1": -0.01}, P, np.r_[np.zeros(5), np.full(5, -0.012)])
    assert m["overshoot_pct"] == pytest.approx(20.0)    # chi 0.002 past a 0.01 step


def test_settling_bound_is_achieved_on_the_plant_and_beats_the_open_loop_step():
    T = 4.5
    (case,) = B.step_cases([(1100.0, 125.0)], kinds=("p_im",), directions=(1,))
    b = B.settling_bound(case, T=T)
    # the model rollout is the plant (1e-9): the searched and the re-run settling agree
    assert b["settle_pim_s"] == pytest.approx(b["settle_pim_model_s"], abs=1e-9)
    # the sequence is admissible: rebuilt from the result, within the box and the rate limit
    M = int(round(T / B.DT))
    k, kb = int(round(b["switch_s"] / B.DT)), int(round(b["brake_s"] / B.DT))
    cmd = np.tile(case["u1"], (M, 1))
    cmd[:k] = b["corner"]
    if b["brake"] is not None:
        cmd[k:k + kb] = b["brake"]
    U = B._rate_limited(cmd, np.asarray(case["u0"]), B.BOUND_RATE)
    assert np.all(U >= B.BOUND_U_LO - 1e-12) and np.all(U <= B.BOUND_U_HI + 1e-12)
    assert np.all(np.abs(np.diff(np.vstack([case["u0"], U]), axis=0)) <= B.BOUND_RATE + 1e-12)
    again = B.run_case(case, None, T=T, inputs=U)
    assert again["settle_pim_s"] == pytest.approx(b["settle_pim_s"], abs=1e-12)
    # no slower than the (rate-limited) open-loop step, which is in the searched family; here far faster
    ol = B.run_case(case, None, T=T, inputs=B._rate_limited(np.tile(case["u1"], (M, 1)), np.asarray(case["u0"]),
                                                          B.BOUND_RATE))
    assert b["settle_pim_s"] <= ol["settle_pim_s"]
    assert 0.2 < b["settle_pim_s"] < 0.5 * ol["settle_pim_s"]
    # holding chi in its band too is slower, but still achieved
    assert b["settle_pim_s"] <= b["settle_both_s"] <= T + B.DT
    s = B.bound_summary([case], [b], [ol])
    assert s["settle_ratio_pim_bound_median"] == pytest.approx(b["settle_pim_s"] / ol["settle_pim_s"])


def test_bench_options_adds_a_third_controller_and_rejects_bad_options():
    from lmpc.bench.airpath_steps import main, run
    from lmpc.errors import ConfigurationError

    opts = {"ff_terminal_state": 10.0, "fb_terminal_state": 10.0, "setpoint_integral": 0.1}
    out = run(quick=True, T=1.1, cpu=-1, options=opts, long=False, bound=False)
    assert "long_horizon" not in out and "settle_ratio_pim_bound_median" not in out
    o = out["options"]
    assert o["options"] == opts and o["config"]["ff_terminal_state"] == 10.0 and o["config"]["setpoint_integral"] == 0.1
    assert set(o["goals"]) == set(B.GOALS) and o["n_cases"] == len(out["cases"]) and o["fallbacks"] == 0
    assert all("mpc_options" in c and "mpc_long_horizon" not in c for c in out["cases"])
    # a different controller: the per-case metrics differ from the default's somewhere
    assert any(c["mpc_options"]["settle_pim_s"] != c["mpc"]["settle_pim_s"] or
               c["mpc_options"]["steady_error_pim_kpa"] != c["mpc"]["steady_error_pim_kpa"] for c in out["cases"])
    with pytest.raises(ConfigurationError, match="--options"):
        run(quick=True, T=1.5, cpu=-1, options={"no_such_option": 1})
    with pytest.raises(ConfigurationError, match="--options"):
        run(quick=True, T=1.5, cpu=-1, options=[1, 2])
    with pytest.raises(ConfigurationError, match="setpoint_integral"):
        run(quick=True, T=1.5, cpu=-1, options={"setpoint_integral": -1})
    with pytest.raises(ConfigurationError, match="--options must be a JSON object"):
        main(["--options", "{not json"])


def test_a_case_not_settled_within_T_runs_again_longer():
    """A cut-off response is not scored as settled: unsettled cases run over EXTEND_FACTOR * T, settled ones do not."""
    from lmpc.control.airpath import make_airpath

    joint = B.step_cases([(800.0, 125.0)], kinds=("joint",), directions=(-1,))
    chi = B.step_cases([(1200.0, 100.0)], kinds=("chi",), directions=(1,))
    cases = joint + chi
    T = 2.0
    ol = [B.run_case(c, None, T=T) for c in cases]
    assert B._unsettled(ol[0]) and not B._unsettled(ol[1])       # the turbo at 800 rpm takes seconds
    rows = B.run_steps(cases, make_airpath, T, ol)
    T_ext = B.EXTEND_FACTOR * T
    assert rows[0]["mpc"]["T_s"] == T_ext and rows[0]["open_loop"]["T_s"] == T_ext and ol[0]["T_s"] == T_ext
    assert rows[1]["mpc"]["T_s"] == T and ol[1]["T_s"] == T
    assert len(rows[0]["mpc"]["_wall"]) == round(T_ext / B.DT)
    # the longer open-loop run settles where the short one was cut off, and starts as the short one did
    assert ol[0]["settle_pim_s"] < T_ext - B.STEADY_WINDOW_S and ol[0]["settle_pim_s"] > T - B.STEADY_WINDOW_S
