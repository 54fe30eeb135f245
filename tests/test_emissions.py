"""EM-1 truth emissions (plant spec section 7.2) and sensor dynamics."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

import lmpc.engine.emissions as em
from lmpc.engine.emissions import (
    EM1,
    EM1Coefficients,
    SensorChannel,
    SensorDynamics,
    fsn_from_mgm3,
    mgm3_from_fsn,
    mgm3_from_opacity,
    nox_ppm_from_gps,
    opacity_from_mgm3,
    soot_mgm3_from_gps,
)
from lmpc.errors import ConfigurationError
from lmpc.signals import names

AFS, XOC, T_IM = 14.57, 0.2314, 300.6185731707316


def w_f(n, u):
    """Fuel flow [kg/s] of 6 cylinders, 4-stroke."""
    return 1e-6 / 120.0 * u * n * 6


def xoim_steady(x_egr, lam):
    """Steady-state intake O2 fraction from the EGR fraction and lambda_O (mass balances of the plant)."""
    X = XOC
    for _ in range(200):
        r = X / (lam * AFS * XOC)  # W_f / W_ei
        x_oem = X * (1 - 1 / lam) / (1 + r)
        X = (1 - x_egr) * XOC + x_egr * x_oem
    return X


def point(n, u, lam, X, **extra):
    """Plant signals at a steady state given speed, fuel, lambda_O and X_Oim (W_ei from lambda_O)."""
    wf = w_f(n, u)
    w_ei = lam * AFS * XOC * wf / X
    return dict(W_f=wf, W_eo=w_ei + wf, u_delta=u, n_e=n, X_Oim=X, lambda_O=lam, T_im=T_IM, **extra)


BASE = point(1500.0, 110.0, 2.43, 0.2314)


# ------------------------------------------------------------------------------------------------
# labels and interface


def test_labelled_as_assumption():
    assert "ASSUMED" in em.ASSUMPTION
    assert "ASSUMED" in em.__doc__
    assert EM1().assumption == em.ASSUMPTION


def test_interface_outputs():
    head = EM1()
    assert head.name == "EM-1"
    assert names(head.outputs) == ("nox_ppm", "nox_gps", "ei_nox_gkg", "soot_pct", "soot_mgm3", "soot_gps",
                                   "ei_soot_gkg")
    out = head(BASE)
    assert set(out) == set(names(head.outputs))
    assert "soot_fsn" in names(EM1(fsn=True).outputs)


def test_light_import():
    code = ("import sys, lmpc.engine.emissions\n"
            "print(','.join(m for m in ('torch','casadi','matplotlib','osqp','clarabel','scipy.signal') "
            "if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""


def test_missing_input_is_configuration_error():
    bad = dict(BASE)
    del bad["X_Oim"]
    with pytest.raises(ConfigurationError, match="X_Oim"):
        EM1()(bad)


def test_bad_coefficients_rejected():
    with pytest.raises(ConfigurationError, match="sigma_m"):
        EM1Coefficients(sigma_m=-1.0)
    with pytest.raises(ConfigurationError):
        EM1(coeffs={"ei_n0": 40})


def test_vectorised_matches_scalar():
    n = np.array([800.0, 1200.0, 1500.0, 2000.0])
    u = np.array([100.0, 150.0, 110.0, 200.0])
    lam = np.array([1.78, 1.89, 2.09, 1.90])
    X = np.array([0.2190, 0.2314, 0.2251, 0.2195])
    vec = EM1()(point(n, u, lam, X))
    for i in range(4):
        sc = EM1()(point(n[i], u[i], lam[i], X[i]))
        for k in vec:
            assert vec[k].shape == (4,)
            assert vec[k][i] == pytest.approx(float(sc[k]), rel=1e-12)


# ------------------------------------------------------------------------------------------------
# the example table of spec section 7.2 (inputs from the table and the section 5.3 steady states)

# n, u, x_egr, lambda_O, X_Oim (None: derive from x_egr, lambda_O), EI_NOx, ppm, EI_soot, C, FSN
TABLE = [
    (1500, 110, 0.000, 2.43, 0.2314, 37.6, 644, 0.028, 0.99, 0.08),
    (1500, 110, 0.054, 2.09, 0.2251, 27.4, 529, 0.068, 2.73, 0.21),
    (1500, 110, 0.148, 2.39, None, 16.8, 272, 0.030, 1.01, 0.08),
    (1500, 110, 0.259, 2.27, 0.1997, 7.7, 122, 0.041, 1.34, 0.11),
    (1200, 150, 0.000, 1.89, 0.2314, 40.0, 875, 0.128, 5.79, 0.41),
    (1200, 150, 0.341, 1.49, None, 1.9, 40, 0.486, 20.7, 1.11),
    (1200, 250, 0.000, 1.66, 0.2314, 44.3, 1100, 0.276, 14.2, 0.84),
    (800, 100, 0.090, 1.78, 0.2190, 19.8, 435, 0.184, 8.39, 0.56),
    (2000, 200, 0.091, 1.90, 0.2195, 23.4, 484, 0.123, 5.26, 0.37),
    (600, 30, 0.000, 5.72, 0.2314, 29.0, 214, 0.010, 0.15, 0.01),
]


@pytest.mark.parametrize("row", TABLE, ids=[f"{r[0]}rpm-{r[1]}mg-x{r[2]}" for r in TABLE])
def test_example_table(row):
    n, u, x, lam, X, ei, ppm, eis, c, fsn = row
    X = xoim_steady(x, lam) if X is None else X
    out = EM1(fsn=True)(point(float(n), float(u), lam, X))
    # the table is rounded to 2-3 significant digits; lambda_O and X_Oim inputs to 2-4 digits
    assert out["ei_nox_gkg"] == pytest.approx(ei, rel=0.035)
    assert out["nox_ppm"] == pytest.approx(ppm, rel=0.01)
    assert out["ei_soot_gkg"] == pytest.approx(eis, rel=0.02)
    assert out["soot_mgm3"] == pytest.approx(c, rel=0.025)
    assert np.isclose(out["soot_fsn"], fsn, rtol=0.02, atol=0.006)


def test_anchor_point_exact_and_brake_specific():
    """1500 rpm / 110 mg / 0 % EGR: EI 37.6 g/kg, 644 ppm, 9.06 g/kWh with M_e = 784.8 N*m (section 5.3)."""
    sig = dict(BASE, W_eo=0.2921 + w_f(1500, 110), M_e=784.8)
    out = EM1(brake_specific=True)(sig)
    assert out["ei_nox_gkg"] == pytest.approx(40.0 * (110 / 150) ** 0.2 * np.exp(0.008 * (T_IM - 300.6)), rel=1e-12)
    assert out["ei_nox_gkg"] == pytest.approx(37.6, abs=0.05)
    assert out["nox_ppm"] == pytest.approx(644, abs=1.0)
    assert out["nox_gkwh"] == pytest.approx(9.06, abs=0.01)
    assert out["soot_gkwh"] == pytest.approx(0.0067, abs=0.0001)
    assert out["nox_gps"] == pytest.approx(out["ei_nox_gkg"] * w_f(1500, 110), rel=1e-12)


def test_soot_anchors_of_section_7_2():
    c = EM1Coefficients()
    head = EM1(c)
    for lam, ei in ((1.42, 0.6), (1.2, 1.3)):
        out = head(point(1500.0, 110.0, lam, 0.2314))
        assert out["ei_soot_gkg"] == pytest.approx(ei, rel=0.05)


def test_opacity_framing():
    """sigma_m choice: open-loop points at lambda_O 1.1-1.3 exceed 20 %, calibrated transients read a few %."""
    head = EM1()
    for lam in (1.1, 1.2, 1.3):
        assert head(point(1500.0, 110.0, lam, 0.2314))["soot_pct"] > 20.0
    for lam in (1.7, 1.8, 2.0):
        assert 0.5 < head(point(1500.0, 110.0, lam, 0.2314))["soot_pct"] < 6.0


# ------------------------------------------------------------------------------------------------
# trend tests of section 7.2


def _d(fn, x0, h):
    return (fn(x0 + h) - fn(x0 - h)) / (2 * h)


@pytest.mark.parametrize("n,u,lam", [(1500.0, 110.0, 2.2), (1200.0, 150.0, 1.7), (800.0, 100.0, 1.8)])
def test_trends(n, u, lam):
    head = EM1()
    p0 = float(em.rail_pressure_map(n, u))
    th0 = float(em.soi_map(n, u))
    base = point(n, u, lam, 0.22)

    # more EGR = lower intake O2 = less NOx (at the same lambda_O)
    nox_x = lambda X: float(head({**base, "X_Oim": X})["nox_ppm"])  # noqa: E731
    assert _d(nox_x, 0.22, 1e-4) > 0
    nox_vs_egr = [float(head(point(n, u, lam, xoim_steady(x, lam)))["nox_gps"]) for x in (0.0, 0.1, 0.2, 0.3)]
    assert np.all(np.diff(nox_vs_egr) < 0)
    # soot falls with lambda_O
    soot = [float(head(point(n, u, la, 0.22))["soot_pct"]) for la in (1.2, 1.5, 2.0, 3.0)]
    assert np.all(np.diff(soot) < 0)
    # SOI advance (more negative SOI) raises NOx, retarding raises soot
    nox_soi = lambda th: float(head({**base, "soi_deg": th})["nox_ppm"])  # noqa: E731
    assert _d(nox_soi, th0, 0.5) < 0  # d NOx / d SOI < 0  <=>  d NOx / d advance > 0
    soot_soi = lambda th: float(head({**base, "soi_deg": th})["soot_mgm3"])  # noqa: E731
    assert _d(soot_soi, th0, 0.5) > 0
    # rail pressure: less soot, more NOx
    soot_p = lambda p: float(head({**base, "p_rail_bar": p})["soot_mgm3"])  # noqa: E731
    nox_p = lambda p: float(head({**base, "p_rail_bar": p})["nox_ppm"])  # noqa: E731
    assert _d(soot_p, p0, 20.0) < 0
    assert _d(nox_p, p0, 20.0) > 0
    # intake temperature raises NOx
    nox_t = lambda T: float(head({**base, "T_im": T})["nox_ppm"])  # noqa: E731
    assert _d(nox_t, T_IM, 1.0) > 0


def test_nominal_maps_when_fuelpath_absent():
    n, u = 1200.0, 150.0
    base = point(n, u, 1.9, 0.22)
    with_maps = dict(base, p_rail_bar=em.rail_pressure_map(n, u), soi_deg=em.soi_map(n, u))
    a, b = EM1()(base), EM1()(with_maps)
    for k in a:
        assert a[k] == pytest.approx(b[k], rel=1e-14)
    # factors: +1 deg advance -> +5 % NOx; +10 % rail pressure -> soot * 1.1^-1.2
    adv = EM1()(dict(with_maps, soi_deg=em.soi_map(n, u) - 1.0))
    assert adv["ei_nox_gkg"] / a["ei_nox_gkg"] == pytest.approx(np.exp(0.05), rel=1e-12)
    hp = EM1()(dict(with_maps, p_rail_bar=1.1 * em.rail_pressure_map(n, u)))
    assert hp["ei_soot_gkg"] / a["ei_soot_gkg"] == pytest.approx(1.1 ** -1.2, rel=1e-12)


def test_envelope_ranges_brake_specific():
    """NOx 0.3-12 g/kWh and soot 0.002-0.3 g/kWh at the section 5.3 steady states with lambda_O >= 1.2."""
    # n, u, x_egr, lambda_O, X_Oim, M_e, W_c + W_egr
    pts = [(1500, 110, 0.054, 2.09, 0.2251, 793.3, 0.2584), (1500, 110, 0.259, 2.27, 0.1997, 769.6, 0.3164),
           (1200, 200, 0.022, 1.75, 0.2283, 1651.1, 0.3095), (1800, 150, 0.086, 2.11, 0.2213, 1062.0, 0.4348),
           (1000, 60, 0.138, 2.75, 0.2181, 436.7, 0.1273), (1200, 250, 0.0, 1.66, 0.2314, 2104.8, 0.3620)]
    head = EM1(brake_specific=True)
    for n, u, _x, lam, X, m_e, w_ei in pts:
        wf = w_f(n, u)
        out = head(dict(W_f=wf, W_eo=w_ei + wf, u_delta=u, n_e=n, X_Oim=X, lambda_O=lam, T_im=T_IM, M_e=m_e))
        assert 0.3 <= out["nox_gkwh"] <= 12
        assert 0.002 <= out["soot_gkwh"] <= 0.3


# ------------------------------------------------------------------------------------------------
# unit conversions


def test_unit_conversions():
    # 1 g/s of NO2 in 1 kg/s of exhaust: (1/46.0055) / (1000/28.7) * 1e6 ppm
    assert nox_ppm_from_gps(1.0, 1.0) == pytest.approx(1e6 * 28.7 / 46.0055 / 1000)
    # 1 mg/s soot in 1.293 kg/s of exhaust = 1 m^3/s at normal conditions -> 1 mg/m^3
    assert soot_mgm3_from_gps(1e-3, 1.293) == pytest.approx(1.0)
    # Beer-Lambert: C = 1 g/m^3, sigma 10 m^2/g, L 0.43 m
    assert opacity_from_mgm3(1000.0, 10.0, 0.43) == pytest.approx(100 * (1 - np.exp(-4.3)))
    c = np.array([0.0, 0.5, 5.0, 50.0, 300.0])
    assert np.allclose(mgm3_from_opacity(opacity_from_mgm3(c)), c, rtol=1e-10, atol=1e-12)
    # FSN correlation and its inverse (FSN up to 8)
    f = np.linspace(0.0, 8.0, 33)
    assert np.allclose(fsn_from_mgm3(mgm3_from_fsn(f)), f, rtol=1e-10, atol=1e-12)
    assert mgm3_from_fsn(1.0) == pytest.approx(4.95 / 0.405 * np.exp(0.38))
    assert em.brake_specific(1.0, 1000.0, 30 / np.pi * 1000) == pytest.approx(3.6e6 / 1e6)
    assert np.isnan(em.brake_specific(1.0, -100.0, 1000.0))


def test_consistency_of_outputs():
    out = EM1()(point(np.linspace(600, 2000, 8), np.linspace(30, 220, 8), np.linspace(1.2, 4.0, 8), 0.22))
    sig = point(np.linspace(600, 2000, 8), np.linspace(30, 220, 8), np.linspace(1.2, 4.0, 8), 0.22)
    assert np.allclose(out["nox_gps"], out["ei_nox_gkg"] * sig["W_f"])
    assert np.allclose(out["soot_gps"], out["ei_soot_gkg"] * sig["W_f"])
    assert np.allclose(out["nox_ppm"], nox_ppm_from_gps(out["nox_gps"], sig["W_eo"]))
    assert np.all((out["soot_pct"] >= 0) & (out["soot_pct"] < 100))


# ------------------------------------------------------------------------------------------------
# sensor dynamics


def test_default_sensor_channels():
    s = SensorDynamics()
    assert s.channels["nox_ppm"] == SensorChannel(0.2, 0.7)
    assert s.channels["soot_pct"] == SensorChannel(0.2, 0.15)
    assert "nox_ppm_meas" in s.outputs and "soot_pct_meas" in s.outputs


@pytest.mark.parametrize("delay,tau", [(0.2, 0.7), (0.2, 0.15), (0.0, 0.5), (0.3, 0.0)])
def test_step_response_delay_then_63_percent(delay, tau):
    dt = 1e-3
    t = np.arange(0.0, delay + 10 * max(tau, 0.1), dt)
    u = (t >= dt).astype(float)  # step between t=0 and t=dt (input linear in between)
    s = SensorDynamics({"x": SensorChannel(delay, tau)})
    y = s.apply(t, {"x": u})["x_meas"]
    assert np.all(y[t <= delay] == 0.0)
    t_step = delay + dt / 2  # the delayed input crosses 0.5 half a step after the delay
    if tau > 0:
        assert np.interp(t_step + tau, t, y) == pytest.approx(1 - np.exp(-1), abs=2e-3)
        assert np.interp(t_step + 3 * tau, t, y) == pytest.approx(1 - np.exp(-3), abs=2e-3)
    else:
        assert np.interp(delay + 2 * dt, t, y) == pytest.approx(1.0)
    assert y[-1] == pytest.approx(1.0, abs=1e-3)


def test_streaming_equals_batch():
    rng = np.random.default_rng(0)
    dt = 0.005
    t = np.arange(0, 3.0, dt)
    vals = {"nox_ppm": 500 + 100 * np.sin(3 * t) + rng.normal(0, 5, t.size),
            "nox_gps": 0.2 + 0.01 * rng.normal(size=t.size),
            "soot_pct": np.abs(rng.normal(2, 1, t.size)),
            "soot_mgm3": np.abs(rng.normal(3, 1, t.size)),
            "soot_gps": np.abs(rng.normal(1e-3, 1e-4, t.size))}
    batch = SensorDynamics().apply(t, vals)
    s = SensorDynamics()
    first = s.reset({k: v[0] for k, v in vals.items()})
    stream = {k: [first[k]] for k in first}
    for i in range(1, t.size):
        m = s.step({k: v[i] for k, v in vals.items()}, dt)
        for k in m:
            stream[k].append(m[k])
    for k in batch:
        assert np.allclose(np.asarray(stream[k], float), batch[k], rtol=1e-12, atol=1e-12), k


def test_streaming_equals_batch_nonuniform_grid_and_delay_not_multiple():
    rng = np.random.default_rng(1)
    t = np.cumsum(rng.uniform(0.003, 0.03, 200))
    u = rng.normal(size=200)
    ch = {"x": SensorChannel(0.137, 0.4)}
    batch = SensorDynamics(ch).apply(t, {"x": u})["x_meas"]
    s = SensorDynamics(ch)
    out = [s.reset({"x": u[0]}, t0=t[0])["x_meas"]]
    for i in range(1, t.size):
        out.append(s.step({"x": u[i]}, t[i] - t[i - 1])["x_meas"])
    assert np.allclose(np.asarray(out, float), batch, rtol=1e-12, atol=1e-12)


def test_sensor_errors():
    s = SensorDynamics()
    with pytest.raises(ConfigurationError, match="before reset"):
        s.step({"nox_ppm": 1.0}, 0.01)
    with pytest.raises(ConfigurationError):
        SensorChannel(-0.1, 0.5)
    with pytest.raises(ConfigurationError, match="missing"):
        SensorDynamics().apply([0.0, 1.0], {"nox_ppm": np.zeros(2)})


def test_measure_gives_true_and_measured():
    t = np.arange(0, 2.0, 0.01)
    truth = EM1()(point(1500.0, 110.0, np.linspace(2.4, 1.4, t.size), 0.22))
    both = em.measure(t, truth)
    assert "soot_pct" in both and "soot_pct_meas" in both
    assert both["soot_pct_meas"][-1] < both["soot_pct"][-1]  # the sensor lags a rising signal
