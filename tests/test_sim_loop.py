"""The multi-rate closed loop, its result object and the supervisor interface."""

from __future__ import annotations

import numpy as np
import pytest

from lmpc.control.base import ControlStep
from lmpc.control.baseline import MapFeedforward, MapSupervisor, PIAirpath
from lmpc.cycles import load_cycle
from lmpc.sim import SimulationResult, run_closed_loop


@pytest.fixture(scope="module")
def cycle():
    return load_cycle("case-study")


def test_map_supervisor_interface():
    sup = MapSupervisor()
    st = sup.step({}, {"n_e": 1200.0, "w_inj_trg": 100.0})
    p, chi = sup.maps.setpoints(1200.0, 100.0)
    np.testing.assert_allclose(st.u, [p, chi, 100.0])
    assert st.info["p_im_trg_kpa"] == pytest.approx(p)


def test_loop_with_map_feedforward_rates_and_logging(cycle, tmp_path):
    res = run_closed_loop(cycle, MapFeedforward(), t_start=4.0, duration=2.0, progress=False)
    assert res.t[0] == pytest.approx(4.0) and res.t[-1] == pytest.approx(6.0)
    assert np.allclose(np.diff(res.t), 0.02)
    for name in ("p_im_kpa", "chi_egr", "p_im_ref_kpa", "chi_ref", "p_im_trg_kpa", "u_egr_cmd", "w_inj_cmd",
                 "nox_ppm", "soot_pct"):
        assert name in res and np.all(np.isfinite(res[name])), name
    assert len(res.layers["airpath"]["t"]) == 100          # every 20 ms after t0
    assert len(res.layers["supervisor"]["t"]) == 21         # 0.1 s
    assert np.all(res["w_inj_cmd"] <= res["w_inj_limit"] + 1e-9)
    df = res.to_pandas()
    assert df.index.name == "t" and "nox_ppm" in df
    res.save(tmp_path / "run")
    back = SimulationResult.load(tmp_path / "run")
    np.testing.assert_allclose(back["p_im_kpa"], res["p_im_kpa"])
    assert back.config["cycle_hash"] == res.config["cycle_hash"]
    assert set(back.layers) == {"airpath", "supervisor"}


class _NaNController:
    N = 1

    def reset(self, measurement, references, **kw):
        self.k = 0

    def step(self, measurement, references):
        self.k += 1
        u = np.array([np.nan, 50.0]) if self.k % 5 == 0 else np.array([50.0, 40.0])
        return ControlStep(u=u, status="optimal", timings={"total": 0.0})


def test_nonfinite_output_never_reaches_plant(cycle):
    res = run_closed_loop(cycle, _NaNController(), duration=0.5, progress=False, emissions=None)
    assert np.all(np.isfinite(res["u_egr_cmd"]))
    assert len(res.events) >= 4 and res.events[0]["layer"] == "airpath"
    assert any("nonfinite" in f for f in res.layers["airpath"]["fallback"])


def test_pi_baseline_runs(cycle):
    res = run_closed_loop(cycle, PIAirpath(), t_start=4.0, duration=1.0, progress=False)
    assert np.all(np.isfinite(res["u_vgt_cmd"]))
    assert np.all((res["u_egr_cmd"] >= 0) & (res["u_egr_cmd"] <= 80))


def test_airpath_mpc_closed_loop_tip_in(cycle):
    from lmpc.control.airpath import AirpathMPC

    res = run_closed_loop(cycle, AirpathMPC(), t_start=4.0, duration=6.0, progress=False)
    st = res.layer_stats("airpath")
    assert st["fallbacks"] == 0 and set(st["statuses"]) <= {"optimal", "inaccurate"}
    e = np.abs(res["p_im_kpa"] - res["p_im_ref_kpa"])
    assert e[-1] < 3.0                                           # 5 s after the tip-in
    assert np.abs(res["chi_egr"] - res["chi_ref"])[-1] < 5e-3
    for k in ("linearize_ms", "update_ms", "solve_ms", "total_ms", "ff_status", "fb_status"):
        assert k in res.layers["airpath"]


@pytest.mark.slow
@pytest.mark.parametrize("variant", ["qp", "ipopt"])
def test_whole_case_study_and_whtc_excerpt(variant):
    from lmpc.control.airpath import AirpathMPC
    from lmpc.sim.metrics import tracking_metrics

    for name, start, dur in (("case-study", None, None), ("whtc", 100.0, 200.0)):
        cyc = load_cycle(name)
        res = run_closed_loop(cyc, AirpathMPC(variant=variant), t_start=start, duration=dur, progress=False)
        m = tracking_metrics(res)
        assert np.isfinite(m["rmse_pim_kpa"]) and m["rmse_pim_kpa"] < 20.0
        assert res.layer_stats("airpath")["fallbacks"] < 0.01 * len(res.layers["airpath"]["t"])


# ---------------------------------------------------------------- one vocabulary, one measurement
def test_loop_signals_are_the_vocabulary_with_units(cycle, tmp_path):
    import json

    from lmpc import signals
    from lmpc.engine.emissions import NOX_SENSOR, OPACIMETER, SensorDynamics

    sens = SensorDynamics({"nox_ppm": NOX_SENSOR, "soot_pct": OPACIMETER})
    res = run_closed_loop(cycle, MapFeedforward(), t_start=4.0, duration=0.5, sensors=sens, progress=False)
    signals.check(res.signals, where="closed-loop run")           # every logged name is in the vocabulary
    assert {"w_inj_mg", "w_inj_trg_mg", "w_inj_ref_mg", "w_inj_limit_mg", "nox_ppm_meas", "soot_pct_meas"} \
        <= set(res.signals)
    assert not any(k.endswith("_meas_meas") for k in res.signals)
    assert res.units["w_inj_mg"] == "mg/stroke" and res.units["p_im_kpa"] == "kPa" and res.units["W_c"] == "kg/s"
    np.testing.assert_array_equal(res["w_inj_cmd"], res["w_inj_mg"])     # an older spelling still reads
    assert "w_inj_cmd" in res and "w_inj_cmd" in res.signals and res.signals.get("w_inj_limit") is not None
    assert list(res.signals) == list(res.to_pandas().columns) and "w_inj_cmd" not in res.to_pandas().columns
    res.save(tmp_path / "run")
    assert json.loads((tmp_path / "run" / "manifest.json").read_text())["units"]["nox_ppm_meas"] == "ppm"


def test_a_run_saved_in_format_1_loads_with_the_vocabulary_names(tmp_path):
    import json

    from lmpc.errors import ModelLoadError

    t = np.arange(4) * 0.02
    old = SimulationResult(t=t, signals={"w_inj_cmd": np.full(4, 50.0), "p_im_ref_kpa": np.full(4, 150.0),
                                         "w_inj_sup": np.full(4, 52.0), "u_egr_cmd": np.ones(4)})
    d = old.save(tmp_path / "old")
    m = json.loads((d / "manifest.json").read_text())
    m.update(format="lmpc.sim.SimulationResult", format_version=1)
    m.pop("units")
    (d / "manifest.json").write_text(json.dumps(m))
    back = SimulationResult.load(d)
    assert set(back.signals) == {"w_inj_mg", "p_im_ref_kpa", "w_inj_ref_mg", "u_egr_cmd"}
    np.testing.assert_array_equal(back["w_inj_mg"], 50.0)
    assert back.units["w_inj_ref_mg"] == "mg/stroke"
    m["format_version"] = 99
    (d / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(ModelLoadError, match="format_version 99"):
        SimulationResult.load(d)
    m["format_version"] = 1
    (d / "manifest.json").write_text(json.dumps(m))
    (d / "signals.parquet").unlink()
    with pytest.raises(ModelLoadError, match="signals.parquet: listed in the manifest but missing"):
        SimulationResult.load(d)


def test_supervisor_measurement_is_built_in_one_function():
    from lmpc.sim.loop import supervisor_measurement

    plant = {"p_im_kpa": 150.0, "x": np.zeros(8)}
    m = supervisor_measurement(plant, 1400.0, 80.0, {"nox_ppm": np.float64(300.0), "soot_pct": 2.0})
    assert m == {"p_im_kpa": 150.0, "x": plant["x"], "N_e": 1400.0, "w_inj_trg": 80.0, "nox_ppm": 300.0,
                 "soot_pct": 2.0}
    assert m is not plant and "N_e" not in plant
    rd = {"nox_ppm_meas": 250.0}
    m = supervisor_measurement(plant, 1400.0, 80.0, {"nox_ppm": 300.0, "soot_pct": 2.0}, rd)
    assert m["nox_ppm"] == 300.0 and m["nox_ppm_meas"] == 250.0           # head values, readings beside
    m = supervisor_measurement(plant, 1400.0, 80.0, {"nox_ppm": 300.0, "soot_pct": 2.0}, rd,
                               emissions_from="sensors")
    assert m["nox_ppm"] == 250.0 and m["soot_pct"] == 2.0                  # soot has no reading yet: head


class _Recorder(MapSupervisor):
    def __init__(self):
        super().__init__()
        self.seen = []

    def step(self, measurement, references=None):
        self.seen.append(dict(measurement))
        return super().step(measurement, references)


def test_supervisor_reads_the_sensors_when_asked(cycle):
    from lmpc.engine.emissions import NOX_SENSOR, OPACIMETER, SensorDynamics
    from lmpc.errors import ConfigurationError

    whtc = load_cycle("whtc")                 # transient at 100 s: the sensors' lag shows

    def run(mode):
        sup = _Recorder()
        sens = SensorDynamics({"nox_ppm": NOX_SENSOR, "soot_pct": OPACIMETER})
        res = run_closed_loop(whtc, MapFeedforward(), supervisor=sup, sensors=sens, supervisor_emissions=mode,
                              t_start=100.0, duration=1.0, progress=False)
        return sup.seen, res

    head, res = run("head")
    meas, _ = run("sensors")
    # the k-th supervisor step (t = 4 + 0.1 k) sees the readings logged at the previous instant (t - 20 ms)
    i = int(np.argmin(np.abs(res.t - (100.0 + 0.5 - 0.02))))
    assert meas[5]["nox_ppm"] == pytest.approx(res["nox_ppm_meas"][i])
    assert head[5]["nox_ppm"] == pytest.approx(res["nox_ppm"][i + 1])      # the head at the release instant
    assert head[5]["nox_ppm_meas"] == meas[5]["nox_ppm_meas"] == meas[5]["nox_ppm"]
    assert max(abs(m["nox_ppm"] - h["nox_ppm"]) for m, h in zip(meas, head)) > 1.0    # the sensor lags
    with pytest.raises(ConfigurationError, match="supervisor_emissions='sensors' needs sensors"):
        run_closed_loop(cycle, MapFeedforward(), supervisor_emissions="sensors", duration=0.1, progress=False)
    with pytest.raises(ConfigurationError, match="'head' or 'sensors'"):
        run_closed_loop(cycle, MapFeedforward(), supervisor_emissions="sensor", duration=0.1, progress=False)


def test_a_closed_loop_of_any_model_becomes_the_one_result_type(tmp_path):
    from lmpc.errors import DimensionError
    from lmpc.mpc import ClosedLoop

    run = ClosedLoop(t=np.arange(4) * 0.5, x=np.arange(8.0).reshape(4, 2), u=np.ones((3, 1)),
                     status=["optimal", "optimal", "time_limit"], fallbacks=[None, None, "shift"],
                     iterations=np.array([3, 2, 9]), timings={"total": np.array([1e-3, 2e-3, 3e-3])})
    r = SimulationResult.from_closed_loop(run, state_names=["c", "T"], input_names=["Tc"],
                                          units={"c": "mol/l", "T": "K", "Tc": "K"})
    np.testing.assert_array_equal(r["T"], [1.0, 3.0, 5.0, 7.0])
    assert np.isnan(r["Tc"][-1]) and r.units == {"c": "mol/l", "T": "K", "Tc": "K"}
    st = r.layer_stats("controller")
    assert st["statuses"] == {"optimal": 2, "time_limit": 1} and st["fallbacks"] == 1
    assert st["total_ms_p50"] == pytest.approx(2.0)
    back = SimulationResult.load(r.save(tmp_path / "cl"))
    np.testing.assert_array_equal(back.x, run.x) and np.testing.assert_array_equal(back["c"], r["c"])
    assert back.units["T"] == "K"
    with pytest.raises(DimensionError, match="expected 2 and 1 names"):
        SimulationResult.from_closed_loop(run, state_names=["c"])
    with pytest.raises(DimensionError, match="used twice"):
        SimulationResult.from_closed_loop(run, state_names=["c", "c"])
