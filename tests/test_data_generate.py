"""Generated dyno data: determinism, sizes, schema validity, the merge rule, the high-fidelity plant."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from lmpc.data.generate import (
    DynoConfig,
    NoiseModel,
    SteadyConfig,
    TransientConfig,
    generate_steady,
    generate_transient,
    transient_schedule,
)
from lmpc.data.merge import merge_dyno
from lmpc.data.schema import FNN_INPUTS, load_dyno, save_dyno, validate_dyno


@pytest.fixture(scope="module")
def calib():
    from lmpc.data.generate import default_calibration

    return default_calibration()


@pytest.fixture(scope="module")
def steady(calib):
    return generate_steady(SteadyConfig(n_points=14, smoke_candidates=3), seed=3, maps=calib[0], envelope=calib[1])


@pytest.fixture(scope="module")
def transient(calib):
    return generate_transient(TransientConfig(duration_s=20.0), seed=3, maps=calib[0], envelope=calib[1])


def test_steady_is_deterministic_and_seed_dependent(calib, steady):
    again = generate_steady(SteadyConfig(n_points=14, smoke_candidates=3), seed=3, maps=calib[0], envelope=calib[1])
    pd.testing.assert_frame_equal(steady, again)
    other = generate_steady(SteadyConfig(n_points=14, smoke_candidates=3), seed=4, maps=calib[0], envelope=calib[1])
    assert not np.allclose(steady["speed_rpm"].to_numpy(), other["speed_rpm"].to_numpy())


def test_transient_is_deterministic(calib, transient):
    again = generate_transient(TransientConfig(duration_s=20.0), seed=3, maps=calib[0], envelope=calib[1])
    pd.testing.assert_frame_equal(transient, again)


def test_sizes_default_and_tiny(calib, steady, transient):
    assert SteadyConfig().n_points == 3000
    assert TransientConfig().duration_s == 3600.0 and TransientConfig().dt_log == 0.1
    t, n, w, _ = transient_schedule(1200.0, 0.1, 0, calib[1])
    assert t.size == 12001 and np.all((n >= 600) & (n <= 1900)) and np.all((w >= 1) & (w <= 250))
    assert len(steady) == 14
    assert len(transient) == 201                      # 20 s at 10 Hz, both ends included
    tiny = DynoConfig.tiny()
    assert tiny.steady.n_points < 1000 and tiny.transient.duration_s < 1200


def test_generated_frames_follow_the_schema(steady, transient, tmp_path):
    for df in (steady, transient):
        validate_dyno(df, require="all")
    assert set(steady["kind"]) == {"steady"} and set(transient["kind"]) == {"transient"}
    assert np.allclose(np.diff(transient["time_s"]), 0.1)
    assert set(steady["group"]) <= {"calibrated", "sweep", "smoke"}
    for ext in ("parquet", "csv"):
        p = save_dyno(transient, tmp_path / f"tr.{ext}")
        back = load_dyno(p, require="all")
        assert np.allclose(back[list(FNN_INPUTS)].to_numpy(), transient[list(FNN_INPUTS)].to_numpy(), rtol=1e-8)


def test_steady_mapping_spans_high_soot(steady):
    # open-loop settings reach low lambda and high soot, unlike the calibrated points
    assert steady["lambda_o"].min() < 1.4
    assert steady["soot_pct"].max() > steady.loc[steady.group == "calibrated", "soot_pct"].max()
    perturbed = (steady["dp_rail_bar"] != 0) | (steady["dsoi_deg"] != 0)
    assert perturbed.any() and (~perturbed).any()


def test_transient_has_sensor_lag_and_noise(calib, transient):
    assert not np.allclose(transient["nox_ppm_true"], transient["nox_ppm"])
    clean = generate_transient(TransientConfig(duration_s=20.0), seed=3, maps=calib[0], envelope=calib[1],
                               noise=NoiseModel(enabled=False))
    true, meas = clean["nox_ppm_true"].to_numpy(), clean["nox_ppm_analyser"].to_numpy()
    assert not np.allclose(true, meas)                                  # sensor lag
    assert np.abs(np.diff(meas)).sum() <= np.abs(np.diff(true)).sum()  # a lag smooths
    # the raw analyser signal best matches the truth delayed by a few tenths of a second
    errs = [np.abs(meas[d:] - true[:true.size - d]).mean() for d in range(0, 15)]
    assert 1 <= int(np.argmin(errs)) <= 12
    # the aligned channel (the training target) is much closer to the engine-out truth, with no delay left
    aligned = clean["nox_ppm"].to_numpy()
    errs_al = [np.abs(aligned[d:] - true[:true.size - d]).mean() for d in range(0, 15)]
    assert int(np.argmin(errs_al)) == 0 and errs_al[0] < 0.5 * min(errs)
    raw = generate_transient(TransientConfig(duration_s=20.0, align_emissions=False), seed=3, maps=calib[0],
                             envelope=calib[1], noise=NoiseModel(enabled=False))
    np.testing.assert_allclose(raw["nox_ppm"].to_numpy(), meas)          # alignment off: the analyser signal
    assert "nox_ppm_analyser" not in raw.columns


def test_transient_default_has_no_smoke_limiter(calib):
    # the baseline of the closed loop runs without the smoke limiter; the dyno recording uses the same controller
    assert TransientConfig().smoke_limiter is False
    from lmpc.sim.loop import run_closed_loop
    import inspect

    assert inspect.signature(run_closed_loop).parameters["smoke_limiter"].default is False


def test_steady_sweep_moves_the_actuators_at_each_operating_point(calib):
    cfg = SteadyConfig(n_points=40, fractions=(0.0, 1.0, 0.0), sweep_per_point=10, smoke_candidates=2)
    df = generate_steady(cfg, seed=5, maps=calib[0], envelope=calib[1], noise=NoiseModel(enabled=False))
    assert (df["group"] == "sweep").all() and len(df) == 40
    # 4 operating points, 10 EGR/VGT settings each (a point is one speed and one fuel)
    ops = df.groupby([df["speed_rpm"].round(6), df["u_delta_mg"].round(6)])
    assert ops.ngroups == 4 and set(ops.size()) == {10}
    for _, g in ops:
        assert g["egr_pos_pct"].max() - g["egr_pos_pct"].min() > 20.0
        assert g["vgt_pos_pct"].max() - g["vgt_pos_pct"].min() > 20.0
        assert g["egr_pos_pct"].between(*cfg.egr_range).all() and g["vgt_pos_pct"].between(*cfg.vgt_range).all()
    from lmpc.errors import ConfigurationError

    with pytest.raises(ConfigurationError, match="sweep_per_point"):
        SteadyConfig(sweep_per_point=0).validate()
    with pytest.raises(ConfigurationError, match="sweep_near_egr_pct"):
        SteadyConfig(sweep_near_egr_pct=(10.0, -10.0)).validate()


def test_noise_off_gives_clean_steady_values(calib):
    df = generate_steady(SteadyConfig(n_points=4, smoke_candidates=2), seed=1, maps=calib[0], envelope=calib[1],
                         noise=NoiseModel(enabled=False))
    assert np.allclose(df["nox_ppm"], df["nox_ppm_true"]) and np.allclose(df["soot_pct"], df["soot_pct_true"])


def _table(kind, soot):
    n = len(soot)
    return pd.DataFrame({"time_s": np.arange(n, dtype=float), "kind": kind, "soot_pct": soot,
                         "nox_ppm": np.full(n, 100.0)})


def test_merge_rule():
    ss = _table("steady", [5.0, 25.0, 19.9, 20.0, 50.0])
    tr = _table("transient", [1.0, 30.0, 2.0])
    merged, info = merge_dyno(ss, tr)
    assert info.steady_kept == 3 and info.steady_dropped == 2 and info.transient_rows == 3
    assert (merged["kind"] == "transient").sum() == 3          # every transient row kept, even 30 %
    assert merged.loc[merged.kind == "steady", "soot_pct"].max() <= 20.0
    _, info10 = merge_dyno(ss, tr, soot_max_steady=10.0)
    assert info10.steady_kept == 1
    _, info_all = merge_dyno(ss, tr, soot_max_steady=None)
    assert info_all.steady_kept == 5


def test_soot_histogram(tmp_path, steady, transient):
    from lmpc.data.merge import plot_soot_histogram

    p = plot_soot_histogram(steady, transient, tmp_path / "h.png")
    assert p.is_file() and p.stat().st_size > 1000


# --------------------------------------------------------------------------------- high-fidelity plant
def _random_fnn(seed=0):
    from lmpc.nn import FNN

    rng = np.random.default_rng(seed)
    sizes = (10, 8, 6, 2)
    Ws = [rng.normal(0, 0.5, (b, a)) for a, b in zip(sizes[:-1], sizes[1:])]
    bs = [rng.normal(0, 0.1, b) + 0.5 for b in sizes[1:]]
    off = np.array([1400, -6, 120, 1000, 1300, 180, 220, 900, 40, 50], float)
    sc = np.array([400, 3, 60, 600, 400, 60, 80, 400, 30, 30], float)
    return FNN(Ws, bs, off, sc, np.zeros(2), np.array([300.0, 3.0]))


def test_hifi_fnn_head_equals_fnn_predict():
    from lmpc.engine.fuelpath import rail_pressure_map, soi_map
    from lmpc.engine.hifi import FNN_INPUT_NAMES, HighFidelityPlant, fnn_input_matrix

    assert FNN_INPUT_NAMES == tuple(FNN_INPUTS)
    fnn = _random_fnn()
    hp = HighFidelityPlant(emission_head=fnn)
    hp.reset(u0=(120.0, 40.0, 50.0, 1400.0), steady=True)
    rows, em = [], []
    for k in range(5):
        hp.step(120.0 + 10 * k, 40.0, 50.0 - 3 * k, 1400.0, n_steps=20)
        o = hp.outputs()
        v = np.array([rail_pressure_map(o["n_e"], o["u_delta"]), soi_map(o["n_e"], o["u_delta"]), o["u_delta"],
                      o["M_e"], o["n_e"], o["p_im"] / 1e3, o["p_em"] / 1e3, o["W_c"] * 3600.0,
                      o["u_egr_act"], o["u_vgt_act"]], dtype=float)
        np.testing.assert_allclose(hp.fnn_inputs(), v, rtol=1e-12)
        e = hp.emissions()
        ref = fnn.predict(v)
        assert e["nox_ppm"] == pytest.approx(ref[0], rel=1e-12, abs=1e-12)
        assert e["soot_pct"] == pytest.approx(ref[1], rel=1e-12, abs=1e-12)
        rows.append(hp.output_vector())
        em.append(ref)
    batch = hp.emissions_batch(np.array(rows))
    np.testing.assert_allclose(np.column_stack([batch["nox_ppm"], batch["soot_pct"]]), np.array(em), rtol=1e-12)
    np.testing.assert_allclose(fnn.predict(fnn_input_matrix({k: np.array([r]) for k, r in o.items()})), [em[-1]])


def test_hifi_em1_head_is_default_and_selectable():
    from lmpc.engine.emissions import EM1
    from lmpc.engine.hifi import HighFidelityPlant, evaluate_head

    hp = HighFidelityPlant()
    assert isinstance(hp.head, EM1)
    hp2 = HighFidelityPlant(emission_head="em1")
    hp.reset(u0=(110.0, 30.0, 60.0, 1500.0), steady=True)
    hp2.reset(u0=(110.0, 30.0, 60.0, 1500.0), steady=True)
    e = hp.emissions()
    assert e == hp2.emissions() and e["nox_ppm"] > 0 and e["soot_pct"] > 0
    ref = evaluate_head(EM1(), {k: np.array([v]) for k, v in hp.outputs().items()})
    assert e["nox_ppm"] == pytest.approx(float(ref["nox_ppm"][0]))
    from lmpc.errors import ConfigurationError

    with pytest.raises(ConfigurationError):
        HighFidelityPlant(emission_head="gt-power")


# --------------------------------------------------------------------------------- closed-loop RNN traces
_CL_KW = dict(cycles=("whtc",), max_duration_s=30.0, n_extra=1, extra_duration_s=30.0, mode="closed_loop")


@pytest.fixture(scope="module")
def fnn_head():
    return _random_fnn(2)


@pytest.fixture(scope="module")
def cl_traces(calib, fnn_head):
    from lmpc.data.generate import RNNDataConfig, generate_rnn_traces

    return generate_rnn_traces(fnn_head, RNNDataConfig(seed=5, **_CL_KW), maps=calib[0], envelope=calib[1])


def test_excitation_schedule_is_bounded_seeded_and_piecewise_constant():
    from lmpc.data.generate import ExcitationConfig, excitation_schedule

    cfg = ExcitationConfig()
    a = excitation_schedule(300.0, 0.1, 3, cfg)
    assert a["t"].size == 3001
    assert np.all(np.abs(a["dp_im_kpa"]) <= cfg.dp_im_kpa) and np.all(np.abs(a["dchi"]) <= cfg.dchi)
    assert np.all((a["fuel_factor"] >= cfg.fuel_factor[0]) & (a["fuel_factor"] <= cfg.fuel_factor[1]))
    for k in ("dp_im_kpa", "dchi", "fuel_factor"):
        v = a[k]
        n_seg = 1 + int(np.sum(np.diff(v) != 0))
        assert 300.0 / cfg.hold_s[1] <= n_seg <= 300.0 / cfg.hold_s[0] + 1, k     # held 0.5-4 s
        zero = 1.0 if k == "fuel_factor" else 0.0
        assert 0.05 < np.mean(v == zero) < 0.6, k                                 # a share without excitation
        assert np.mean(v != zero) > 0.4, k
    b = excitation_schedule(300.0, 0.1, 3, cfg)
    c = excitation_schedule(300.0, 0.1, 4, cfg)
    assert all(np.array_equal(a[k], b[k]) for k in a)
    assert not np.array_equal(a["dp_im_kpa"], c["dp_im_kpa"])
    # the three levers are independent sequences (not one shared segmentation)
    assert not np.array_equal(np.diff(a["dp_im_kpa"]) != 0, np.diff(a["dchi"]) != 0)


def test_closed_loop_traces_follow_the_rnn_schema(calib, cl_traces):
    from lmpc.data.generate import simulate_map_driven
    from lmpc.data.schema import RNN_INPUTS, RNN_STATES
    from lmpc.engine.hifi import HighFidelityPlant

    assert [str(tr["trace"].iloc[0]) for tr in cl_traces] == ["whtc", "extra0"]
    t = np.arange(0.0, 5.01, 0.1)
    md = simulate_map_driven(HighFidelityPlant(_random_fnn(2)), t, np.full(t.size, 1200.0), np.full(t.size, 60.0),
                             calib[0], envelope=calib[1])
    for seg, tr in enumerate(cl_traces):
        validate_dyno(tr, require="rnn")
        assert len(tr) == 301 and np.allclose(np.diff(tr["time_s"]), 0.1)
        assert set(md.columns) <= set(tr.columns)                     # the map-driven schema, plus extras
        assert (tr["segment"] == seg).all() and set(tr["kind"]) == {"transient"}
        assert np.all(np.isfinite(tr[[*RNN_STATES, *RNN_INPUTS, *FNN_INPUTS]].to_numpy(dtype=float)))
        # the RNN inputs are the measured plant signals, not the set-points
        assert not np.allclose(tr["p_im_kpa"], tr["p_im_ref_kpa"])
        assert not np.allclose(tr["chi_egr"], tr["chi_ref"])


def test_closed_loop_excitation_is_present_bounded_and_moves_the_airpath(calib, fnn_head, cl_traces):
    from lmpc.data.generate import ExcitationConfig, excitation_schedule, simulate_closed_loop
    from lmpc.engine.hifi import HighFidelityPlant

    cfg = ExcitationConfig()
    for tr in cl_traces:
        dp = tr["p_im_ref_kpa"] - tr["p_im_trg_kpa"]
        dc = tr["chi_ref"] - tr["chi_egr_trg"]
        assert np.mean(np.abs(dp) > 1.0) > 0.3 and np.mean(np.abs(dc) > 0.01) > 0.3      # excitation present
        assert np.all(np.abs(dp) <= cfg.dp_im_kpa + 1e-9) and np.all(np.abs(dc) <= cfg.dchi + 1e-9)
        assert np.all((tr["chi_ref"] >= 0.0) & (tr["chi_ref"] <= 0.6))
        ff = tr["fuel_factor"].to_numpy()
        assert np.all((ff >= 0.9) & (ff <= 1.0)) and np.mean(ff < 0.999) > 0.3
        assert np.all(tr["w_inj_mg"] <= np.maximum(tr["w_inj_trg_mg"], 1.0) + 1e-9)
    # one lever at a time against the same schedule without excitation: the measured chi_egr / p_im follow
    # the set-point offsets (chi closely; p_im weakly -- the airpath MPC weights chi tracking, its VGT moves
    # p_im little at a held chi)
    t = np.arange(0.0, 40.01, 0.1)
    n = np.full(t.size, 1400.0)
    w = np.full(t.size, 120.0)
    exc = excitation_schedule(40.0, 0.1, 1, cfg)
    zero, one = np.zeros(t.size), np.ones(t.size)
    only_p = dict(exc, dchi=zero, fuel_factor=one)
    only_chi = dict(exc, dp_im_kpa=zero, fuel_factor=one)
    a_p, a_c, b = (simulate_closed_loop(HighFidelityPlant(fnn_head), t, n, w, calib[0], excitation=e,
                                        envelope=calib[1]) for e in (only_p, only_chi, None))
    assert np.allclose(b["p_im_ref_kpa"], b["p_im_trg_kpa"]) and np.allclose(b["chi_ref"], b["chi_egr_trg"])
    dchi_meas = (a_c["chi_egr"] - b["chi_egr"]).to_numpy()
    dp_meas = (a_p["p_im_kpa"] - b["p_im_kpa"]).to_numpy()
    assert np.corrcoef(dchi_meas, (a_c["chi_ref"] - b["chi_ref"]).to_numpy())[0, 1] > 0.8
    assert np.corrcoef(dp_meas, (a_p["p_im_ref_kpa"] - b["p_im_ref_kpa"]).to_numpy())[0, 1] > 0.3
    assert np.std(dchi_meas) > 0.02 and np.std(dp_meas) > 0.1


def test_closed_loop_traces_are_seeded(calib, fnn_head, cl_traces):
    from lmpc.data.generate import RNNDataConfig, generate_rnn_traces

    kw = dict(_CL_KW, max_duration_s=10.0, n_extra=0)
    same = generate_rnn_traces(fnn_head, RNNDataConfig(seed=5, **kw), maps=calib[0], envelope=calib[1])
    pd.testing.assert_frame_equal(same[0], cl_traces[0].iloc[:101].reset_index(drop=True))
    other = generate_rnn_traces(fnn_head, RNNDataConfig(seed=6, **kw), maps=calib[0], envelope=calib[1])
    assert not np.allclose(other[0]["chi_egr"], same[0]["chi_egr"])
    assert not np.allclose(other[0]["p_im_ref_kpa"], same[0]["p_im_ref_kpa"])


def test_rnn_data_config_modes():
    from lmpc.data.generate import RNNDataConfig
    from lmpc.errors import ConfigurationError

    assert RNNDataConfig().mode == "actuator_excited"
    assert RNNDataConfig.closed_loop().mode == "closed_loop"
    assert RNNDataConfig(excitation={"dchi": 0.05}).excitation.dchi == 0.05          # from a JSON dict
    with pytest.raises(ConfigurationError):
        RNNDataConfig(mode="open").validate()


def test_actuator_excited_traces_decouple_pim_chi_from_speed_and_fuel(calib, fnn_head):
    from lmpc.data.generate import (
        ActuatorExcitationConfig,
        RNNDataConfig,
        actuator_excitation_schedule,
        generate_rnn_traces,
        simulate_map_driven,
    )
    from lmpc.engine.hifi import HighFidelityPlant
    from lmpc.errors import ConfigurationError

    cfg = ActuatorExcitationConfig()
    s = actuator_excitation_schedule(60.0, 0.02, 1, cfg)
    assert s["degr_pct"].size == 3001
    assert s["degr_pct"].min() >= cfg.degr_pct[0] and s["degr_pct"].max() <= cfg.degr_pct[1]
    assert s["dvgt_pct"].min() >= cfg.dvgt_pct[0] and s["dvgt_pct"].max() <= cfg.dvgt_pct[1]
    assert np.all((s["fuel_factor"] >= cfg.fuel_factor[0]) & (s["fuel_factor"] <= 1.0))
    short = actuator_excitation_schedule(20.0, 0.02, 1, cfg)
    np.testing.assert_array_equal(short["dvgt_pct"], s["dvgt_pct"][:short["dvgt_pct"].size])   # a prefix
    assert not np.array_equal(actuator_excitation_schedule(60.0, 0.02, 2, cfg)["degr_pct"], s["degr_pct"])
    # constant speed and fuel target: with the excitation, p_im and chi move; without it they settle
    t = np.arange(0.0, 60.01, 0.1)
    n, w = np.full(t.size, 1400.0), np.full(t.size, 120.0)
    ex = simulate_map_driven(HighFidelityPlant(fnn_head), t, n, w, calib[0], envelope=calib[1], actuator_excitation=s)
    md = simulate_map_driven(HighFidelityPlant(fnn_head), t, n, w, calib[0], envelope=calib[1])
    assert md["p_im_kpa"].iloc[50:].std() < 0.5 and md["chi_egr"].iloc[50:].std() < 0.005
    assert ex["p_im_kpa"].std() > 5.0 and ex["chi_egr"].std() > 0.03
    assert {"egr_offset_pct", "vgt_offset_pct", "fuel_factor"} <= set(ex.columns)
    # the commands are the maps at the injected fuel plus the logged offsets
    e_map, v_map = calib[0].actuators(ex["speed_rpm"].to_numpy(), ex["w_inj_mg"].to_numpy())
    np.testing.assert_allclose(ex["u_egr_cmd"], np.clip(e_map + ex["egr_offset_pct"], 0, 100), atol=1e-9)
    np.testing.assert_allclose(ex["u_vgt_cmd"], np.clip(v_map + ex["vgt_offset_pct"], 20, 100), atol=1e-9)
    with pytest.raises(ConfigurationError, match="fewer samples"):
        simulate_map_driven(HighFidelityPlant(fnn_head), t, n, w, calib[0], actuator_excitation=short)
    with pytest.raises(ConfigurationError, match="degr_pct"):
        ActuatorExcitationConfig(degr_pct=(5.0, -5.0)).validate()
    kw = dict(cycles=("whtc",), max_duration_s=20.0, n_extra=0, seed=3)
    a = generate_rnn_traces(fnn_head, RNNDataConfig(**kw), maps=calib[0], envelope=calib[1])
    b = generate_rnn_traces(fnn_head, RNNDataConfig(**kw), maps=calib[0], envelope=calib[1])
    pd.testing.assert_frame_equal(a[0], b[0])
    assert a[0]["egr_offset_pct"].abs().max() > 0


def test_rnn_trace_emissions_are_clipped_to_the_physical_range(calib, tmp_path):
    # an FNN head that extrapolates above 100 % opacity: the logged trace reads at most 100 % and saves (schema)
    from lmpc.data.generate import save_traces, simulate_map_driven
    from lmpc.engine.hifi import HighFidelityPlant
    from lmpc.nn import FNN

    big = _random_fnn(2)
    loud = FNN(big.weights, big.biases, big.in_offset, big.in_scale, np.zeros(2), np.array([1e5, 1e4]))
    t = np.arange(0.0, 2.01, 0.1)
    tr = simulate_map_driven(HighFidelityPlant(loud), t, np.full(t.size, 1200.0), np.full(t.size, 80.0), calib[0])
    assert tr["soot_pct"].max() == 100.0 and tr["nox_ppm"].max() == 5000.0
    assert save_traces([tr], tmp_path / "tr.parquet").is_file()


def test_transient_with_the_airpath_mpc(calib, transient):
    """``airpath="mpc"``: the closed loops' airpath MPC records the same schedule and tracks the map chi closer."""
    mpc = generate_transient(TransientConfig(duration_s=20.0, airpath="mpc"), seed=3, maps=calib[0],
                             envelope=calib[1])
    assert len(mpc) == len(transient) and np.all(np.isfinite(mpc[["egr_pos_pct", "vgt_pos_pct", "nox_ppm"]]))
    np.testing.assert_array_equal(mpc["speed_rpm"], transient["speed_rpm"])      # the schedule is the controller's
    np.testing.assert_array_equal(mpc["chi_egr_trg"], transient["chi_egr_trg"])   # input: no smoke limiter
    err = {k: float(np.mean(np.abs(d["chi_egr"] - d["chi_egr_trg"]))) for k, d in (("pi", transient), ("mpc", mpc))}
    assert err["mpc"] < 0.7 * err["pi"], err
    assert float(np.max(np.abs(mpc["vgt_pos_pct"] - transient["vgt_pos_pct"]))) > 1.0
    from lmpc.errors import ConfigurationError

    for bad, msg in (({"airpath": "lqr"}, "TransientConfig.airpath"),
                     ({"airpath": "mpc", "dt_ctrl": 0.01}, "TransientConfig.dt_ctrl")):
        with pytest.raises(ConfigurationError, match=msg):
            TransientConfig(**bad).validate()
