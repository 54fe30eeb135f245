"""Measurement validation in the loop (issue 15): range/rate/NaN/stuck per channel, hold then maps, events."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest

from lmpc.errors import ConfigurationError
from lmpc.sim.validation import ChannelSpec, DropChannel, HoldThenMaps, MeasurementValidator

X0 = np.array([1.6e5, 1.8e5, 0.2, 0.1, 6000.0, 40.0, 40.0, 50.0])


def _sup(policy=None):
    return MeasurementValidator("supervisor", policy=policy)


def test_valid_samples_pass_unchanged_and_make_no_event():
    v = MeasurementValidator("airpath")
    for k in range(50):
        x = X0 * (1 + 0.001 * np.sin(k))
        out, mode, ev = v.check(x, 0.02 * k, 1200.0 + k, 100.0)
        assert mode == "ok" and ev == [] and np.array_equal(out, x)


@pytest.mark.parametrize("bad, kind", [(np.nan, "nonfinite"), (np.inf, "nonfinite"), (-5.0, "range"),
                                       (5000.0, "range"), (1500.0, "rate")])
def test_each_check_names_channel_and_kind_and_holds_the_last_valid(bad, kind):
    v = _sup()
    v.check({"nox_ppm": 600.0, "soot_pct": 2.0}, 0.0)
    out, mode, ev = v.check({"nox_ppm": bad, "soot_pct": 2.1}, 0.1)
    assert mode == "hold" and len(ev) == 1
    assert ev[0]["channel"] == "nox_ppm" and ev[0]["kind"] == kind and ev[0]["action"] == "hold"
    assert out[0] == 600.0 and out[1] == 2.1


def test_hold_is_bounded_then_maps_then_recovers():
    v = _sup(HoldThenMaps(hold_s=0.3))
    v.check({"nox_ppm": 600.0, "soot_pct": 2.0}, 0.0)
    modes = [v.check({"nox_ppm": np.nan, "soot_pct": 2.0}, 0.1 * k)[1] for k in range(1, 7)]
    assert modes == ["hold", "hold", "hold", "hold", "maps", "maps"]      # invalid for 0.0-0.3 s: held
    out, mode, ev = v.check({"nox_ppm": 620.0, "soot_pct": 2.0}, 0.7)
    assert mode == "ok" and ev == [] and out[0] == 620.0


def test_no_valid_value_yet_falls_back_to_the_maps_at_once():
    out, mode, ev = _sup().check({"nox_ppm": np.nan, "soot_pct": 2.0}, 0.0)
    assert mode == "maps" and ev[0]["action"] == "maps"


def test_stuck_only_when_the_operating_point_moves():
    v = _sup()
    # constant reading at a constant operating point: fine (steady state)
    for k in range(20):
        assert v.check({"nox_ppm": 600.0, "soot_pct": 2.0}, 0.1 * k, 1200.0, 100.0)[1] == "ok"
    # the same frozen reading while the speed ramps: stuck after 0.5 s
    kinds = []
    for k in range(20, 30):
        _, mode, ev = v.check({"nox_ppm": 600.0, "soot_pct": 2.0 + 0.01 * k}, 0.1 * k, 1200.0 + 20.0 * (k - 19), 100.0)
        kinds += [(e["channel"], e["kind"]) for e in ev]
    assert kinds and set(kinds) == {("nox_ppm", "stuck")}


def test_drop_policy_for_an_estimator():
    v = _sup(DropChannel())
    v.check({"nox_ppm": 600.0, "soot_pct": 2.0}, 0.0)
    out, mode, ev = v.check({"nox_ppm": np.nan, "soot_pct": 2.0}, 0.1)
    assert mode == "drop" and np.isnan(out[0]) and ev[0]["action"] == "drop"


def test_bad_configuration_is_a_clear_error():
    with pytest.raises(ConfigurationError, match="lo < hi"):
        ChannelSpec("p", 1.0, 0.0)
    with pytest.raises(ConfigurationError, match="layer"):
        MeasurementValidator("egr")
    with pytest.raises(ConfigurationError, match="hold_s"):
        HoldThenMaps(-1.0)
    with pytest.raises(ConfigurationError, match="8 channels"):
        MeasurementValidator("airpath").check(np.zeros(3), 0.0)


# ------------------------------------------------------------------------------------------ in the loop
@pytest.fixture(scope="module")
def cycle():
    from lmpc.cycles import case_study

    return case_study()


def _faults(kind):
    def f(layer, t, m):
        if layer != "airpath":
            return m
        m = dict(m)
        x = np.array(m["x"], dtype=float)
        if kind == "nan" and abs(t - 9.0) < 1e-9:
            x[0] = np.nan
        elif kind == "x2" and 9.0 <= t < 11.0:
            x = 2.0 * x
        m["x"] = x
        return m
    return f


def test_one_nan_state_sample_no_longer_ends_the_run(cycle):
    """Before: ConfigurationError 'measurement['x'] must be finite' and the run was lost."""
    from lmpc.sim.loop import run_closed_loop

    r = run_closed_loop(cycle, progress=False, t_start=8.0, duration=2.0, measurement_faults=_faults("nan"))
    ev = [e for e in r.events if e.get("event") == "measurement"]
    assert [(e["t"], e["channel"], e["kind"], e["action"]) for e in ev] == [(9.0, "p_im", "nonfinite", "hold")]
    assert np.all(np.isfinite(r.signals["u_egr_cmd"])) and r.t[-1] == pytest.approx(10.0)


def test_states_doubled_for_two_seconds_are_detected_and_the_maps_take_over(cycle):
    """Before: all states x2 passed silently (every status optimal, no event)."""
    from lmpc.sim.loop import run_closed_loop

    r = run_closed_loop(cycle, progress=False, t_start=8.0, duration=4.0, measurement_faults=_faults("x2"))
    ev = [e for e in r.events if e.get("event") == "measurement"]
    # from the onset; the return to the true values is a jump too, flagged until the rate allowance covers it
    assert ev and min(e["t"] for e in ev) == pytest.approx(9.0) and max(e["t"] for e in ev) < 11.5
    fb = Counter(r.layers["airpath"]["fallback"].tolist())
    assert fb["maps:measurement"] > 50                     # ~1.5 s of the 2-s fault on the maps
    t_ap = np.asarray(r.layers["airpath"]["t"])
    on_maps = t_ap[np.asarray(r.layers["airpath"]["fallback"]) == "maps:measurement"]
    assert on_maps.min() >= 9.0 + 0.5 - 1e-9 and on_maps.max() < 11.0   # after the hold time, until repaired
    # ASSUMED limits: the doubled intake O2 fraction (0.2 -> 0.4 > ambient 0.2315) is what keeps it detected
    assert {e["channel"] for e in ev if e["kind"] == "range"} >= {"X_Oim"}
    assert any("valid again" in e.get("event", "") for e in r.events)
    assert np.all(np.isfinite(r.signals["u_egr_cmd"]))


def test_no_fault_no_event_on_a_transient(cycle):
    from lmpc.sim.loop import run_closed_loop

    r = run_closed_loop(cycle, progress=False, t_start=8.0, duration=4.0)
    assert r.events == []


def test_a_spike_at_the_first_sample_is_caught(cycle):
    """The validators start from the initial steady point, so the first sample has a reference too."""
    from lmpc.sim.loop import run_closed_loop

    def spike(layer, t, m):
        if layer == "airpath" and abs(t - 8.02) < 1e-9:
            m = dict(m)
            x = np.array(m["x"], dtype=float)
            x[2] -= 0.07                     # X_Oim, still inside its range
            m["x"] = x
        return m

    r = run_closed_loop(cycle, progress=False, t_start=8.0, duration=0.5, measurement_faults=spike)
    ev = [(round(e["t"], 3), e["channel"], e["kind"]) for e in r.events if e.get("event") == "measurement"]
    assert ev == [(8.02, "X_Oim", "rate")]
