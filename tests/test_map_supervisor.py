"""The one baseline supervisor ("w/o EMPC"): the calibration maps at the operating point, read from the
references (the loop) or from the measurement (callers that pass the EMPC's measurement only)."""

from __future__ import annotations

import numpy as np
import pytest

from lmpc.control.baseline import MapSupervisor
from lmpc.errors import ConfigurationError


@pytest.fixture(scope="module")
def sup():
    return MapSupervisor()


def test_references_and_measurement_give_the_maps(sup):
    p, chi = sup.maps.setpoints(1500.0, 120.0)
    by_ref = sup.step({}, {"n_e": 1500.0, "w_inj_trg": 120.0})
    by_meas = sup.step({"N_e": 1500.0, "w_inj_trg": 120.0}, {})
    by_alias = sup.step({"speed_rpm": 1500.0, "w_trg": 120.0})
    for s in (by_ref, by_meas, by_alias):
        np.testing.assert_array_equal(s.u, [float(p), float(chi), 120.0])
        assert s.info == {"p_im_trg_kpa": float(p), "chi_trg": float(chi), "w_inj_trg": 120.0}
        assert s.status == "none"


def test_references_win_over_the_measurement(sup):
    s = sup.step({"N_e": 800.0, "w_inj_trg": 20.0}, {"n_e": 1500.0, "w_inj_trg": 120.0})
    np.testing.assert_array_equal(s.u[:2], np.array(sup.maps.setpoints(1500.0, 120.0), dtype=float))


def test_preview_references_use_the_first_sample(sup):
    s = sup.step({}, {"n_e": np.array([1300.0, 1900.0]), "w_inj_trg": np.array([90.0, 200.0])})
    np.testing.assert_array_equal(s.u, [*map(float, sup.maps.setpoints(1300.0, 90.0)), 90.0])


def test_motoring_passes_zero_fuel_and_reads_the_maps_at_their_lowest_fuel(sup):
    s = sup.step({}, {"n_e": 1000.0, "w_inj_trg": 0.0})
    assert s.u[2] == 0.0
    np.testing.assert_array_equal(s.u[:2], np.array(sup.maps.setpoints(1000.0, 1.0), dtype=float))
    assert sup.step({}, {"n_e": 1000.0, "w_inj_trg": -3.0}).u[2] == 0.0


def test_missing_or_bad_operating_point_is_a_clear_error(sup):
    with pytest.raises(ConfigurationError, match=r"references\['n_e'\] or one of measurement\['N_e'"):
        sup.step({"w_inj_trg": 50.0}, {})
    with pytest.raises(ConfigurationError, match=r"measurement\['N_e'\] must be a finite number"):
        sup.step({"N_e": float("nan"), "w_inj_trg": 50.0}, {})
    with pytest.raises(ConfigurationError, match=r"references\['w_inj_trg'\] must be a finite number"):
        sup.step({}, {"n_e": 1200.0, "w_inj_trg": np.array([])})


def test_the_baseline_scenario_composes_the_map_supervisor():
    from lmpc.sim.compose import make_supervisor
    from lmpc.sim.scenarios import load_scenario

    maps = MapSupervisor().maps
    s = make_supervisor(load_scenario("baseline"), None, maps)
    assert type(s) is MapSupervisor and s.maps is maps
    s.reset()                                    # stateless; the loop and the surrogate runner call it
    assert s.config()["controller"] == "MapSupervisor"


def test_surrogate_runner_logs_the_map_targets_of_the_baseline():
    """The RNN surrogate runner passes the measurement only; the map targets land in ``p_im_trg_kpa``."""
    from test_empc import toy_rnn

    from lmpc.cycles import DriveCycle
    from lmpc.studies.reproduce import rnn_surrogate_runner

    t = np.arange(0.0, 1.0 + 1e-9, 0.1)
    cyc = DriveCycle(time=t, n_e=np.full(t.size, 1400.0), torque=None, motoring=np.zeros(t.size, bool),
                     w_inj_trg=np.where(t < 0.5, 80.0, 140.0), name="tiny")
    sup = MapSupervisor()
    run = rnn_surrogate_runner(toy_rnn())(cyc, sup, name="baseline")
    p = [float(sup.maps.setpoints(1400.0, w)[0]) for w in cyc.w_inj_trg]
    np.testing.assert_array_equal(run.table["p_im_trg_kpa"].to_numpy(), p)
    np.testing.assert_array_equal(run.table["p_im_ref_kpa"].to_numpy(), p)       # the set-point applied
