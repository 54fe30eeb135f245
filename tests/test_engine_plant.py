"""The RK4 plant: delays, saturation, errors, agreement with the stiff reference."""

import numpy as np
import pytest

from lmpc.engine.plant import EnginePlant, simulate
from lmpc.engine.reference import simulate_reference
from lmpc.engine.steady import steady_state
from lmpc.errors import ConfigurationError, DimensionError


@pytest.fixture(scope="module")
def ss():
    return steady_state(1500, 110, 80, 75)


def test_steady_start_stays_put(ss):
    plant = EnginePlant()
    plant.reset(ss.x, u0=(110, 80, 75, 1500))
    x = plant.step(110, 80, 75, 1500, n_steps=200).copy()
    np.testing.assert_allclose(x, ss.x, rtol=1e-9)
    assert plant.t == pytest.approx(1.0)
    assert plant.outputs()["W_c"] == pytest.approx(ss["W_c"], rel=1e-9)


def test_transport_delays_and_chunking(ss):
    plant = EnginePlant()
    assert plant.delay_steps == (13, 8)
    plant.reset(ss.x, u0=(110, 80, 75, 1500))
    # the VGT actuator state must not move during the first 8 steps after a command change
    traj = [plant.step(110, 80, 50, 1500)[7] for _ in range(10)]
    assert all(v == pytest.approx(75.0, abs=1e-12) for v in traj[:8]) and traj[8] < 75.0
    # n_steps in one call = the same number of single calls
    a, b = EnginePlant(), EnginePlant()
    for p in (a, b):
        p.reset(ss.x, u0=(110, 80, 75, 1500))
    a.step(120, 60, 50, 1400, n_steps=229)
    for _ in range(229):
        b.step(120, 60, 50, 1400)
    np.testing.assert_allclose(a.x, b.x, rtol=1e-12)
    # dt that does not divide the delays: rounded to whole steps
    p3 = EnginePlant(dt=0.003)
    assert p3.delay_steps == (22, 13) and p3.delay_s[0] == pytest.approx(0.066)


def test_input_errors_and_saturation(ss):
    plant = EnginePlant()
    plant.reset(ss.x, u0=(110, 80, 75, 1500))
    with pytest.raises(ConfigurationError, match="u_egr"):
        plant.step(110, float("nan"), 75, 1500)
    with pytest.raises(ConfigurationError, match="n_steps"):
        plant.step(110, 80, 75, 1500, n_steps=0)
    with pytest.raises(DimensionError):
        plant.reset(np.zeros(5))
    with pytest.raises(ConfigurationError, match="dt"):
        EnginePlant(dt=0.0)
    plant.step(500, 150, 0, 9000)
    out = plant.outputs()
    assert (out["u_delta"], out["u_egr"], out["u_vgt"], out["n_e"]) == (250, 100, 20, 2000)


def test_default_initialisation_is_spec_2_1():
    plant = EnginePlant()
    x = plant.reset(u0=(100, 30, 50, 1200))
    assert x[2] == x[3] == 0.2314 and tuple(x[5:]) == (30, 30, 50)


def test_rk4_matches_stiff_reference_on_a_step():
    t = np.array([0.0, 0.5, 2.5])
    kw = dict(u_delta=[100, 150, 150], u_egr=30, u_vgt=[50, 40, 40], n_e=1200)
    r = simulate(t, **kw)
    ref = simulate_reference(t, t_out=r.t[::20], **kw)
    for name in ("p_im", "p_em", "W_c", "lambda_O", "M_e", "omega_t"):
        a, b = r[name][::20], ref[name]
        assert np.max(np.abs(a - b)) <= 1e-5 * np.max(np.abs(b)), name
    assert np.max(np.abs(r["x_egr"][::20] - ref["x_egr"])) < 1e-5
    df = r.to_pandas()
    assert "W_c" in df and len(df) == len(r.t)


def test_reference_and_plant_agree_without_actuators():
    from lmpc.engine.params import EngineParams

    p = EngineParams(actuator_dynamics=False)
    t = np.array([0.0, 0.3, 1.0])
    r = simulate(t, 110, [80, 60, 60], 75, 1500, params=p)
    ref = simulate_reference(t, 110, [80, 60, 60], 75, 1500, params=p, t_out=r.t[::10])
    np.testing.assert_allclose(r["p_im"][::10], ref["p_im"], rtol=1e-6)


def test_plant_simulation_returns_the_one_result_type_with_units(tmp_path):
    import lmpc
    from lmpc.engine.model import INPUT_NAMES, STATE_NAMES

    t = np.array([0.0, 0.2])
    r = simulate(t, 110, 40, 60, 1500)
    assert type(r) is lmpc.SimulationResult
    assert r.x.shape == (len(r.t), 8) and r.u.shape == (len(r.t), 4)
    assert r.config["state_names"] == list(STATE_NAMES) and r.config["input_names"] == list(INPUT_NAMES)
    np.testing.assert_array_equal(r["u_egr1"], r.x[:, 5])                   # a state that is not an output
    assert r.units["p_im"] == "Pa" and r.units["u_delta"] == "mg/stroke" and r.units["M_e"] == "N*m"
    back = lmpc.SimulationResult.load(r.save(tmp_path / "plant"))
    np.testing.assert_array_equal(back.x, r.x)
    np.testing.assert_array_equal(back.u, r.u)
    np.testing.assert_array_equal(back["u_egr1"], r["u_egr1"])
