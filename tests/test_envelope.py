"""Engine envelope (lmpc.engine.envelope): limiters, full-load and motoring torque, torque <-> fuel, speeds."""

from __future__ import annotations

import numpy as np
import pytest

from lmpc.engine import envelope as envm
from lmpc.errors import ConfigurationError, ModelLoadError


@pytest.fixture(scope="module")
def env():
    return envm.default_envelope()


def test_protocol_and_cache(env):
    from lmpc.cycles import Envelope

    assert isinstance(env, Envelope)
    assert envm.default_envelope() is env
    assert env.n_max == 2000.0


def test_full_load_fuel_limit_values():
    n = np.array([400.0, 500.0, 1500.0, 1750.0, 2000.0, 2500.0])
    assert np.allclose(envm.full_load_fuel_limit(n), [250, 250, 250, 232.5, 215, 215])


def test_smoke_limiter_hand_computation():
    # W_ei = 0.3 kg/s, X_Oim = 0.21, n_e = 1500 rpm, lambda_min = 1.25, n_cyl 6, AFs 14.57, X_Oc 0.2314
    hand = 120 * 0.3 * 0.21 / (1e-6 * 1500 * 6 * 1.25 * 14.57 * 0.2314)
    assert envm.smoke_limit_fuel(0.3, 0.21, 1500.0, 1.25) == pytest.approx(hand, rel=1e-12)
    assert hand == pytest.approx(199.32, abs=0.01)
    # the limiter is lambda_O >= lambda_min solved for the fuel: at that fuel lambda_O = lambda_min
    W_f = 1e-6 / 120 * hand * 1500 * 6
    lam = 0.3 * 0.21 / (W_f * 14.57 * 0.2314)
    assert lam == pytest.approx(1.25, rel=1e-12)
    # vectorised, and the dynamic limit is min(full-load limit, smoke limit) clipped to [1, 250]
    lim = envm.fuel_limit(np.array([1000.0, 1900.0]), W_ei=np.array([0.1, 0.6]), X_Oim=np.array([0.2, 0.23]))
    s = envm.smoke_limit_fuel(np.array([0.1, 0.6]), np.array([0.2, 0.23]), np.array([1000.0, 1900.0]))
    assert np.allclose(lim, np.clip(np.minimum(s, envm.full_load_fuel_limit([1000.0, 1900.0])), 1, 250))
    with pytest.raises(ConfigurationError):
        envm.fuel_limit(1000.0, W_ei=0.1)
    with pytest.raises(ConfigurationError):
        envm.smoke_limit_fuel(0.1, 0.2, 1000.0, lambda_min=0.0)


def test_smoke_limit_from_state_matches_plant():
    from lmpc.engine.steady import steady_state

    ss = steady_state(1500.0, 110.0, 80.0, 75.0)
    w_ei = envm.cylinder_inflow(ss.x[0], 1500.0)
    assert w_ei == pytest.approx(ss.outputs["W_ei"], rel=1e-9)
    u = envm.smoke_limit_from_state(ss.x, 1500.0, lambda_min=ss.outputs["lambda_O"])
    assert u == pytest.approx(110.0, rel=1e-9)  # at lambda_min = current lambda_O the limit is the fuel


@pytest.mark.parametrize("n", [800.0, 1300.0, 1900.0])
def test_full_load_against_steady_state(env, n):
    from lmpc.engine.calibration import default_maps
    from lmpc.engine.steady import steady_state

    u = env.full_load_fuel(n)
    assert u <= envm.full_load_fuel_limit(n) + 1e-9
    ue, uv = default_maps().actuators(n, u)
    ss = steady_state(n, u, float(ue), float(uv))
    assert env.max_torque(n) == pytest.approx(ss.outputs["M_e"], abs=2.0)
    assert ss.outputs["lambda_O"] >= env.lambda_smoke - 1e-3
    # off the 25 rpm table grid too (linear interpolation in speed)
    n2 = n + 12.5
    u2 = env.full_load_fuel(n2)
    ue, uv = default_maps().actuators(n2, u2)
    ss2 = steady_state(n2, u2, float(ue), float(uv))
    assert env.max_torque(n2) == pytest.approx(ss2.outputs["M_e"], rel=0.01)


def test_motoring_torque(env):
    from lmpc.engine.calibration import default_maps
    from lmpc.engine.steady import steady_state

    n = np.array([500.0, 1000.0, 2000.0])
    m = env.motoring_torque(n)
    assert np.all(m < 0) and np.all(np.diff(m) < 0)
    ue, uv = default_maps().actuators(1000.0, 1.0)
    ss = steady_state(1000.0, 1.0, float(ue), float(uv))
    assert m[1] == pytest.approx(ss.outputs["M_e"], abs=1.0)


def test_fuel_for_torque_monotone_and_inverse(env):
    n = np.linspace(500, 2000, 31)[:, None]
    frac = np.linspace(-0.1, 1.1, 121)[None, :]
    mot, mx = env.motoring_torque(n), env.max_torque(n)
    torque = mot + frac * (mx - mot)
    fuel = env.fuel_for_torque(n, torque)
    assert fuel.shape == torque.shape
    assert np.all(np.diff(fuel, axis=1) >= -1e-9)
    assert np.all(fuel >= 1.0 - 1e-9)
    assert np.all(fuel <= env.full_load_fuel(n) + 1e-9)
    inside = (frac >= 0) & (frac <= 1) & np.ones_like(n, dtype=bool)
    back = env.torque_for_fuel(n, fuel)
    assert np.allclose(back[inside], torque[inside], atol=1e-6)
    # saturations: above full load -> full-load fuel, below motoring -> 1 mg
    assert np.allclose(fuel[:, -1], env.full_load_fuel(n[:, 0]))
    assert np.allclose(fuel[:, 0], 1.0)
    # fuel -> torque -> fuel
    u = np.linspace(1, 200, 50)
    assert np.allclose(env.fuel_for_torque(1200.0, env.torque_for_fuel(1200.0, u)), u, atol=1e-6)


def test_torque_for_fuel_matches_steady_state(env):
    from lmpc.engine.calibration import default_maps
    from lmpc.engine.steady import steady_state

    for n, u in ((1000.0, 60.0), (1500.0, 140.0), (1760.0, 33.0)):
        ue, uv = default_maps().actuators(n, u)
        ss = steady_state(n, u, float(ue), float(uv))
        assert env.torque_for_fuel(n, u) == pytest.approx(ss.outputs["M_e"], abs=3.0)


def test_characteristic_speeds(env):
    sp = env.speeds()
    assert sp["n_idle"] == 500.0
    assert sp["n_idle"] < sp["n_lo"] < sp["n_pref"] < sp["n_95h"] <= sp["n_hi"] <= 2000.0
    # recomputing from the curve gives the stored values
    n = np.arange(500.0, 2000.5, 1.0)
    cs = envm.characteristic_speeds(n, env.max_torque(n))
    for k in envm.SPEED_NAMES:
        assert cs[k] == pytest.approx(sp[k], abs=1.0)
    assert tuple(cs["capped"]) == env.capped


def test_characteristic_speeds_synthetic():
    # constant power 100 kW above 1000 rpm, linear torque ramp below: P = 55 % at 550 rpm
    n = np.arange(0.0, 3001.0, 1.0)
    P = np.where(n < 1000, 100e3 * n / 1000, np.where(n < 2000, 100e3, 100e3 * (1 - (n - 2000) / 1000)))
    M = np.where(n > 0, P * 30 / (np.pi * np.maximum(n, 1)), 0.0)
    cs = envm.characteristic_speeds(n, M, n_idle=0.0, n_cap=3000.0)
    assert cs["n_lo"] == pytest.approx(550.0, abs=1.0)
    assert cs["n_hi"] == pytest.approx(2300.0, abs=1.0)
    assert cs["n_95h"] == pytest.approx(2050.0, abs=1.0)
    assert cs["capped"] == []
    cs2 = envm.characteristic_speeds(n[:1501], M[:1501], n_idle=0.0, n_cap=1500.0)
    assert cs2["n_hi"] == cs2["n_95h"] == 1500.0 and set(cs2["capped"]) == {"n_hi", "n_95h"}


def test_envelope_errors(tmp_path):
    with pytest.raises(ModelLoadError, match="missing"):
        envm.load_envelope(tmp_path)
    with pytest.raises(ModelLoadError):
        envm.EngineEnvelope({"env_n": np.arange(3.0)})


def test_whtc_denormalises_with_default_envelope(env):
    from lmpc.cycles import load_whtc

    cyc = load_whtc()
    fuel = np.asarray(cyc.w_inj_trg)
    n = np.asarray(cyc.n_e)
    assert np.all(np.isfinite(fuel))
    assert np.all(fuel <= env.full_load_fuel(n) + 1e-6)
