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
              "steady_error_pim_kpa_max", "steady_error_chi_max", "step_ms_p50", "cases", "goals"):
        assert k in out
    assert len(out["cases"]) + len(out["dropped_steps"]) == 12
    assert len(out["cases"]) >= 10 and {c["kind"] for c in out["cases"]} == {"p_im", "chi", "joint"}
    assert all(np.isfinite(out[k]) for k in B.GOALS)
    assert set(out["goals"]) == set(B.GOALS) and all(isinstance(g["met"], bool) for g in out["goals"].values())
    assert out["fallbacks"] == 0


def test_bench_rejects_a_short_horizon_time():
    from lmpc.bench.airpath_steps import run
    from lmpc.errors import ConfigurationError

    with pytest.raises(ConfigurationError, match="--T must be > 1 s"):
        run(quick=True, T=0.5)
