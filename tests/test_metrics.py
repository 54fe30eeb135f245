"""Closed-loop metrics against hand-computed values on synthetic traces."""

from __future__ import annotations

import numpy as np
import pytest

from lmpc.errors import ConfigurationError
from lmpc.sim.metrics import (
    compute_metrics,
    layer_stats,
    metrics_from_frame,
    nox_gps_from_ppm,
    relative_change,
)


def test_nox_conversion_matches_the_plant_spec():
    from lmpc.engine.emissions import nox_ppm_from_gps

    g = nox_gps_from_ppm(500.0, 0.2)
    # 500 ppm of 0.2 kg/s exhaust: 0.2e3/28.7 mol/s * 500e-6 * 46.0055 g/mol
    assert g == pytest.approx(0.2e3 / 28.7 * 500e-6 * 46.0055)
    assert nox_ppm_from_gps(g, 0.2) == pytest.approx(500.0)


def test_metrics_hand_computed():
    t = np.arange(0.0, 10.01, 1.0)                  # 11 samples, 10 s
    nox = np.full(11, 400.0)
    nox[5] = 1000.0
    soot = np.array([1.0, 1.0, 3.0, 3.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0])
    W = np.full(11, 0.1)
    m = compute_metrics(t, nox, soot, W_eo_kgps=W, w_inj_mg=np.full(11, 100.0), n_e_rpm=np.full(11, 1200.0),
                        soot_limit_pct=2.0)
    g400 = 0.1e3 / 28.7 * 400e-6 * 46.0055
    g1000 = 0.1e3 / 28.7 * 1000e-6 * 46.0055
    # trapezoid: 10 s at 400 ppm plus the triangle of the 1000 ppm spike (width 2 s, height 600 ppm)
    assert m.cum_nox_g == pytest.approx(10 * g400 + (g1000 - g400))
    assert m.peak_nox_ppm == 1000.0
    assert m.peak_soot_pct == 3.0
    # trapezoid mean: (integral of ones over 10 s) + extra area 2*1 (two samples at 3 -> 1 + 2 + 1 halves)
    assert m.avg_soot_pct == pytest.approx((10.0 + 0.5 * 2 + 2 + 0.5 * 2) / 10.0)
    # soot above 2 % for the samples at t=2 and t=3 (hold weights 1 s each) of 11 s of weights
    assert m.soot_above_limit_pct == pytest.approx(100 * 2 / 11)
    # fuel: 100 mg/stroke * 1200 rpm * 6 cyl / 120 = 6000 mg/s = 6 g/s for 10 s
    assert m.fuel_g == pytest.approx(60.0)


def test_relative_change_and_frame():
    t = np.linspace(0, 5, 51)
    base = {"time_s": t, "nox_ppm": np.full(51, 500.0), "soot_pct": np.full(51, 2.0), "W_eo": np.full(51, 0.1),
            "W_f": np.full(51, 0.004)}
    run = dict(base, nox_ppm=np.full(51, 450.0), soot_pct=np.full(51, 2.2), W_f=np.full(51, 0.00396))
    mb, mr = metrics_from_frame(base, 2.1), metrics_from_frame(run, 2.1)
    ch = relative_change(mr, mb)
    assert ch["cum_nox_g"] == pytest.approx(-10.0)
    assert ch["peak_nox_ppm"] == pytest.approx(-10.0)
    assert ch["avg_soot_pct"] == pytest.approx(10.0)
    assert ch["fuel_g"] == pytest.approx(-1.0)
    assert ch["soot_above_limit_pct"] == pytest.approx(100.0)     # a share, not a change
    assert mb.soot_above_limit_pct == 0.0


def test_metric_errors():
    with pytest.raises(ConfigurationError, match="exhaust flow"):
        compute_metrics([0, 1], [1, 1], [1, 1], fuel_gps=[1, 1])
    with pytest.raises(ConfigurationError, match="increasing"):
        compute_metrics([0, 0], [1, 1], [1, 1], nox_gps=[1, 1], fuel_gps=[1, 1])
    with pytest.raises(ConfigurationError, match="no column"):
        metrics_from_frame({"time_s": [0, 1]})


def test_layer_stats():
    s = layer_stats(np.array([1e-4, 2e-4, 3e-4, 1e-3]), ["optimal", "optimal", "max_iterations", "optimal"],
                    [None, None, "shift", None], iterations=[10, 20, 30, 40], phases_s={"solve": [1e-4, 1e-4]})
    assert s.steps == 4
    assert s.step_ms_p50 == pytest.approx(0.25)
    assert s.step_ms_max == pytest.approx(1.0)
    assert s.statuses == {"optimal": 3, "max_iterations": 1}
    assert s.fallbacks == {"shift": 1}
    assert s.iterations_mean == 25.0
    assert s.phases_ms_p50["solve"] == pytest.approx(0.1)


def test_settling_time_known_answer():
    from lmpc.sim.metrics import settling_time

    t = np.round(np.arange(0.0, 10.0, 0.1), 10)
    r = np.where(t >= 2.0, 1.0, 0.0)
    y = np.where(t >= 3.0, 1.0, 0.0)             # leaves the band at the step, back in it 1 s later
    assert settling_time(t, y, r, band=0.05) == pytest.approx(0.9 + 0.1)
    assert settling_time(t, r, r, band=0.05) == 0.0
    # a segment shorter than min_len does not count
    assert settling_time(t, y, r, band=0.05, min_len=9.0) == 0.0


def test_tracking_metrics_known_answer():
    from lmpc.sim.metrics import tracking_metrics

    class Res(dict):
        t = np.arange(0.0, 4.0, 0.5)

    n = Res.t.size
    res = Res(p_im_kpa=np.full(n, 102.0), p_im_ref_kpa=np.full(n, 100.0), chi_egr=np.full(n, 0.2),
              chi_ref=np.full(n, 0.2), u_egr_cmd=np.array([0, 1, 0, 1, 0, 1, 0, 1.0]) * 10,
              u_vgt_cmd=np.linspace(50, 57, n))
    m = tracking_metrics(res)
    assert m["rmse_pim_kpa"] == pytest.approx(2.0) and m["max_abs_err_pim_kpa"] == pytest.approx(2.0)
    assert m["rmse_chi_egr"] == 0.0 and m["settle_pim_s"] == 0.0
    assert m["travel_egr_pct"] == pytest.approx(70.0) and m["travel_vgt_pct"] == pytest.approx(7.0)
