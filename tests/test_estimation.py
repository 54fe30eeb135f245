"""State estimation (lmpc.estimation): production sensors, EKF, MHE (QP and IPOPT), innovation test, loop."""

from __future__ import annotations

import numpy as np
import pytest

from lmpc.errors import ConfigurationError
from lmpc.estimation import (EstimatorBlock, ExtendedKalmanFilter, InnovationMonitor, MovingHorizonEstimator,
                             ProductionSensors, SensorFault)

SCALE = np.array([1e3, 1e3, 0.01, 0.01, 100.0, 1.0, 1.0, 1.0])   # kPa, kPa, 0.01, 0.01, 100 rad/s, %
WRONG = np.array([1.1, 1.1, 0.8, 0.8, 1.1, 1.0, 1.0, 1.0])


def _open_loop(est, T=150, seed=0, sensors=None, wrong=True, plant=None):
    """Plant under random steps of the commands every second; returns the scaled errors (T, 8)."""
    from lmpc.engine.plant import EnginePlant

    plant = plant or EnginePlant()
    plant.reset(u0=(100.0, 40.0, 60.0, 1500.0), steady=True)
    sens = sensors or ProductionSensors(seed=seed, nox=False)
    sens.reset(plant.outputs())
    est.reset(plant.x * (WRONG if wrong else 1.0), (40.0, 60.0))
    rng = np.random.default_rng(seed)
    ue, uv, w, ne = 40.0, 60.0, 100.0, 1500.0
    err = []
    for k in range(T):
        if k % 50 == 0:
            ue, uv, w, ne = rng.uniform(10, 70), rng.uniform(30, 90), rng.uniform(40, 180), rng.uniform(1000, 2000)
        plant.step(w, ue, uv, ne, n_steps=4)
        r = sens.step(plant.outputs())
        est.predict((ue, uv), (ne, w))
        x = est.correct(np.array([r[c] for c in est.channels]))
        err.append((x - plant.x) / SCALE)
    return np.array(err)


@pytest.fixture(scope="module")
def ekf():
    return ExtendedKalmanFilter()


# ---------------------------------------------------------------------------------------------- sensors
def test_sensors_seeded_and_assumed_values():
    truth = {"p_im": 1.5e5, "p_em": 1.8e5, "W_c": 0.2, "u_egr_act": 30.0, "u_vgt_act": 60.0, "n_t": 8e4,
             "nox_ppm": 300.0}
    a, b, c = ProductionSensors(seed=3), ProductionSensors(seed=3), ProductionSensors(seed=4)
    ra, rb, rc = a.reset(truth), b.reset(truth), c.reset(truth)
    assert ra == rb and ra != rc
    assert set(ra) == {"p_im_kpa", "p_em_kpa", "maf_kgph", "egr_pos_pct", "vgt_pos_pct", "nox_ppm"}
    clean = ProductionSensors(noise=False, offsets=False).reset(truth)
    assert clean["p_im_kpa"] == pytest.approx(150.0) and clean["maf_kgph"] == pytest.approx(720.0)
    assert ProductionSensors(turbo_speed=True, noise=False, offsets=False).reset(truth)["n_t_krpm"] == pytest.approx(80.0)


def test_sensor_lag_and_delay():
    s = ProductionSensors(["p_em_kpa", "nox_ppm"], noise=False, offsets=False)
    s.reset({"p_em": 1e5, "nox_ppm": 100.0})
    out = [s.step({"p_em": 2e5, "nox_ppm": 200.0}) for _ in range(60)]
    # p_em: tau 10 ms, no delay -> close to the new value after 20 ms; NOx: 0.2 s delay = 10 samples, tau 0.7 s
    assert 150.0 < out[0]["p_em_kpa"] < 200.0 and out[4]["p_em_kpa"] == pytest.approx(200.0, abs=0.1)
    assert all(o["nox_ppm"] == pytest.approx(100.0) for o in out[:9])
    k63 = 10 + int(0.7 / 0.02)          # one time constant after the delay
    assert out[k63 - 1]["nox_ppm"] == pytest.approx(100.0 + 100.0 * (1 - np.exp(-1)), abs=3.0)


def test_sensor_faults():
    truth = {"p_im": 1.5e5}
    s = ProductionSensors(["p_im_kpa"], seed=1, faults=[SensorFault("p_im_kpa", "stuck", 0.1, 0.3),
                                                        SensorFault("p_im_kpa", "dropout", 0.5, 0.6)])
    s.reset(truth)
    r = [s.step(truth)["p_im_kpa"] for _ in range(40)]
    stuck = r[4:14]                   # t = 0.1 .. 0.28
    assert len(set(stuck)) == 1 and len(set(r[:4])) == 4
    assert all(v == 0.0 for v in r[24:29]) and r[30] > 100
    with pytest.raises(ConfigurationError, match="kind"):
        SensorFault("p_im_kpa", "melted", 0.0)
    with pytest.raises(ConfigurationError, match="not a channel"):
        ProductionSensors(["p_im_kpa"], faults=[SensorFault("maf_kgph", "stuck", 0.0)])


# ---------------------------------------------------------------------------------------------- EKF
def test_ekf_converges_from_a_wrong_state_within_one_second(ekf):
    err = _open_loop(ekf, T=150)
    first = np.abs(err[0])
    after = np.abs(err[50:]).max(axis=0)           # after 1 s
    assert first[1] > 5 and first[2] > 2           # it started 15 kPa / 0.04 off
    assert after[0] < 2.5 and after[1] < 4.0       # kPa
    assert after[2] < 0.6 and after[3] < 0.6       # O2 fractions within 0.006
    assert np.all(np.isfinite(ekf.P)) and np.allclose(ekf.P, ekf.P.T)


def test_ekf_exact_with_ideal_sensors(ekf):
    """No noise, offset or lag: the model is the plant's, so the estimate stays on the state."""
    from dataclasses import replace

    from lmpc.estimation import PRODUCTION_SENSORS

    ideal = [replace(c, tau_s=0.0) for c in PRODUCTION_SENSORS if c.name in ekf.channels]
    err = _open_loop(ekf, T=100, sensors=ProductionSensors(ideal, noise=False, offsets=False), wrong=False)
    assert np.abs(err).max(axis=0)[:5] == pytest.approx(0.0, abs=0.05)


def test_ekf_masked_update_keeps_the_prediction(ekf):
    from lmpc.engine.plant import EnginePlant

    plant = EnginePlant()
    plant.reset(u0=(100.0, 40.0, 60.0, 1500.0), steady=True)
    ekf.reset(plant.x * WRONG, (40.0, 60.0))
    ekf.predict((40.0, 60.0), (1500.0, 100.0))
    x_pred = ekf.x8_pred.copy()
    x = ekf.correct(np.full(len(ekf.channels), 123.0), np.zeros(len(ekf.channels)))
    assert np.allclose(x, np.clip(x_pred, *__import__("lmpc.estimation.ekf", fromlist=["x"]).state_box()))
    # a non-finite reading is masked by itself
    ekf.predict((40.0, 60.0), (1500.0, 100.0))
    x = ekf.correct(np.full(len(ekf.channels), np.nan))
    assert np.all(np.isfinite(x))


def test_ekf_bad_options():
    with pytest.raises(ConfigurationError, match="q_std"):
        ExtendedKalmanFilter(q_std=[1.0, 2.0])
    with pytest.raises(ConfigurationError, match="unknown channel"):
        ExtendedKalmanFilter(r_std={"lambda": (1.0, 0.0)})
    with pytest.raises(ConfigurationError, match="disturbances"):
        ExtendedKalmanFilter(disturbances=("p_xx",))


# ---------------------------------------------------------------------------------------------- MHE
def test_mhe_qp_matches_ipopt_on_the_same_window(ekf):
    """The QP (OSQP) and IPOPT solve the same OCP: after the same history their estimates agree closely."""
    qp = MovingHorizonEstimator(8, solver="osqp", solver_options={"tol": "high"}, ekf=ExtendedKalmanFilter(model=ekf.model))
    nl = MovingHorizonEstimator(8, solver="ipopt", ekf=ExtendedKalmanFilter(model=ekf.model))
    e_qp = _open_loop(qp, T=40)
    e_nl = _open_loop(nl, T=40)
    assert qp.last_status == "optimal" and nl.last_status.lower().startswith(("solve", "optimal"))
    assert np.abs(e_qp[-10:] - e_nl[-10:]).max() < 0.3     # within 0.3 kPa, 0.003 O2
    assert np.abs(e_qp[-10:]).max(axis=0)[:2].max() < 4.0


def test_mhe_bad_options():
    with pytest.raises(ConfigurationError, match="window"):
        MovingHorizonEstimator(1)
    with pytest.raises(ConfigurationError, match="linearization"):
        MovingHorizonEstimator(5, linearization="never")


# ---------------------------------------------------------------------------------------------- faults
def test_innovation_monitor_spike_stuck_dropout_and_readmit():
    rng = np.random.default_rng(0)
    mon = InnovationMonitor(["a", "b"], n_readmit=20)
    events = []
    for k in range(200):
        y = rng.standard_normal(2)
        r = y.copy()
        if k == 30:                 # one spike on a: rejected, not dropped
            r[0] = 50.0
        if 60 <= k < 120:           # b frozen
            y[1] = 0.5
        if 140 <= k < 150:          # a drops out (non-finite)
            y[0] = r[0] = np.nan
        mask, ev = mon.test(y, r)
        events += [(k, e) for e in ev]
        if k == 30:
            assert mask[0] == 0.0 and mask[1] == 1.0
        if k == 100:
            assert mon.dropped[1] and mask[1] == 0.0
    msgs = [e for _, e in events]
    assert "sensor a: sample rejected (|r|=50.0)" in msgs
    assert any(e.startswith("sensor b: dropped (reading frozen)") for e in msgs)
    assert any(e.startswith("sensor a: dropped (non-finite") for e in msgs)
    assert [k for k, e in events if e == "sensor b: re-admitted"][0] >= 120
    assert not mon.dropped.any()     # both back at the end


# ---------------------------------------------------------------------------------------------- loop
@pytest.fixture(scope="module")
def whtc():
    from lmpc.cycles import load_cycle

    return load_cycle("whtc")


def _run(whtc, block, dur=4.0):
    from lmpc.control.airpath import AirpathMPC
    from lmpc.sim.loop import run_closed_loop

    return run_closed_loop(whtc, AirpathMPC(variant="qp", solver="osqp"), emissions="em1", t_start=100.0,
                           duration=dur, estimator=block, progress=False)


def test_loop_with_ekf_reads_the_estimate(whtc):
    res = _run(whtc, EstimatorBlock("ekf", seed=2, x0_error=[0.1, 0.1, -0.2, -0.2, 0.1, 0, 0, 0]))
    tab = res.layers["estimator"]
    assert len(tab["t"]) == 200 and np.all(np.isfinite(tab["total_ms"]))
    err0 = abs(tab["est_X_Oim"][0] - tab["true_X_Oim"][0])        # unmeasured: the O2 fraction
    err_end = np.abs(tab["est_X_Oim"][50:] - tab["true_X_Oim"][50:]).max()
    assert err0 > 0.01 and err_end < 0.005
    assert res.config["estimator"]["sensors"]["seed"] == 2
    assert np.all(np.isfinite(res.signals["p_im_kpa"]))


@pytest.mark.parametrize("kind", ["stuck", "dropout", "spike"])
def test_loop_sensor_fault_detected_and_dropped(whtc, kind):
    fault = SensorFault("maf_kgph", kind, 101.0, 103.0, magnitude=40.0)
    sens = ProductionSensors(seed=0, faults=[fault])
    res = _run(whtc, EstimatorBlock("ekf", sens), dur=4.0)
    ev = [e for e in res.events if e["layer"] == "estimator" and "maf_kgph" in e["event"]]
    assert ev and 101.0 <= ev[0]["t"] <= 101.5
    if kind != "spike":
        assert any("dropped" in e["event"] for e in ev)
    tab = res.layers["estimator"]
    assert np.abs(tab["est_p_im"] - tab["true_p_im"]).max() < 5e3     # the estimate goes on from the rest


def test_estimator_block_errors():
    with pytest.raises(ConfigurationError, match="estimator"):
        EstimatorBlock("kalman")
    with pytest.raises(ConfigurationError, match="lacks"):
        EstimatorBlock("ekf", ProductionSensors(["p_im_kpa"]))


def test_disturbance_states_remove_the_offset_under_model_error():
    """Plant with a 20 % larger EGR valve and 5 % compressor efficiency error, ideal sensors, steady state:
    the integrating disturbances drive the pressure estimates onto the plant (offset-free)."""
    from dataclasses import replace

    from lmpc.engine.params import DEFAULT_PARAMS
    from lmpc.engine.plant import EnginePlant
    from lmpc.estimation import PRODUCTION_SENSORS

    params = replace(DEFAULT_PARAMS, A_egrmax=DEFAULT_PARAMS.A_egrmax * 1.2, eta_sc=DEFAULT_PARAMS.eta_sc * 1.05)
    errs = {}
    for dist in ((), ("p_im", "p_em")):
        e = ExtendedKalmanFilter(disturbances=dist)
        plant = EnginePlant(params=params)
        plant.reset(u0=(120.0, 40.0, 60.0, 1500.0), steady=True)
        ideal = [replace(c, tau_s=0.0) for c in PRODUCTION_SENSORS if c.name in e.channels]
        s = ProductionSensors(ideal, noise=False, offsets=False)
        s.reset(plant.outputs())
        e.reset(plant.x, (40.0, 60.0))
        for _ in range(150):
            plant.step(120.0, 40.0, 60.0, 1500.0, n_steps=4)
            r = s.step(plant.outputs())
            e.predict((40.0, 60.0), (1500.0, 120.0))
            x = e.correct(np.array([r[c] for c in e.channels]))
        errs[dist] = np.abs(x - plant.x)[:2]
        if dist:
            assert np.all(np.abs(e.delta) > 1e3)          # the model error is absorbed by the disturbances
    assert errs[()][1] > 500.0                              # without: an offset of ~1 kPa on p_em
    assert np.all(errs[("p_im", "p_em")] < 0.1 * errs[()])


def test_case_and_cli_options():
    from lmpc.case import parse_case

    with pytest.raises(ConfigurationError, match="needs an estimator"):
        parse_case({"plant": {"sensors": "production"}})
    c = parse_case({"plant": {"sensors": "production", "estimator": "mhe"}})
    assert c.plant.estimator == "mhe"
    import argparse

    from lmpc.cli.run import add_case_options, case_from_args

    p = argparse.ArgumentParser()
    add_case_options(p)
    case = case_from_args(p.parse_args(["--estimator", "ekf"]))
    assert case.plant.sensors == "production" and case.plant.estimator == "ekf"
    with pytest.raises(SystemExit):
        p.parse_args(["--sensors", "lab"])
    from lmpc.case import reproduce_options

    assert reproduce_options(parse_case({"cycle": {"name": "whtc"}, "plant": {"estimator": "mhe"}}))["estimator"] == "mhe"
    from lmpc.cli import build_parser

    args = build_parser().parse_args(["reproduce", "--quick", "--estimator", "ekf"])
    assert args.estimator == "ekf" and args.sensors is None


def test_bench_estimation_quick(capsys):
    import json

    from lmpc.bench.estimation import main

    main(["--quick", "--duration", "2", "--estimators", "ekf", "--scenario", "baseline", "--cpu", "-1"])
    out = json.loads(capsys.readouterr().out)
    for k in ("estimator", "rmse_states", "tracking_rmse_ratio", "cum_nox_change_pct", "avg_soot_change_pct",
              "step_us_p50", "convergence_s"):
        assert k in out
    assert out["estimator"] == "ekf" and out["steps"] == 100
    assert 0.5 < out["tracking_rmse_ratio"]["p_im"] < 2.0 and out["rmse_states"]["p_im"] < 2e3


def test_mhe_any_backend(ekf):
    """The same MHE QP through another backend of the QP core (Clarabel) gives the OSQP estimate."""
    a = MovingHorizonEstimator(6, solver="osqp", solver_options={"tol": "high"}, ekf=ExtendedKalmanFilter(model=ekf.model))
    b = MovingHorizonEstimator(6, solver="clarabel", ekf=ExtendedKalmanFilter(model=ekf.model))
    ea, eb = _open_loop(a, T=30), _open_loop(b, T=30)
    assert b.last_status == "optimal"
    assert np.abs(ea[-10:] - eb[-10:]).max() < 0.05


def test_convergence_time_known_answer():
    from lmpc.studies.estimation import STATE_BANDS, convergence_time

    t = np.arange(0.0, 2.0, 0.1)
    tab = {"t": t}
    for k in STATE_BANDS:
        tab[f"true_{k}"] = np.full(t.size, 100.0)
        tab[f"est_{k}"] = np.full(t.size, 100.0)
    tab["est_p_im"] = np.where(t < 0.45, 100.0 + 5e3, 100.0)          # outside the 3 kPa band up to t = 0.4
    assert convergence_time(tab) == pytest.approx(0.5 + 0.1)
    tab["est_omega_t"] = np.full(t.size, 104.0)                         # 4 % off: outside 3 % to the end
    assert convergence_time(tab) == float("inf")


def test_bench_estimation_rejects_unknown_estimators():
    from lmpc.bench.estimation import run

    with pytest.raises(ConfigurationError, match="subset of ekf,mhe"):
        run(estimators="ekf,ukf")
