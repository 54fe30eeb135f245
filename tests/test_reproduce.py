"""`lmpc reproduce` through the real hierarchical loop (engine + FNN, airpath MPC, EMPC) on very short traces;
the RNN-surrogate runner for EMPC-only studies; the loop adapter (measurement, map targets by reference)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from test_empc import FlatMaps, toy_rnn

from lmpc.cycles import DriveCycle
from lmpc.errors import ConfigurationError
from lmpc.sim.loop import supervisor_measurement
from lmpc.studies.reproduce import (
    PAPER,
    _egr_tracking,
    EmissionHead,
    LoopSupervisor,
    comparison,
    hierarchical_runner,
    report_from_runs,
    reproduce,
    rnn_surrogate_runner,
    run_case,
)

#: columns the metrics and the figures need (run_table)
TABLE_COLUMNS = ("time_s", "nox_ppm", "soot_pct", "W_eo", "W_f", "n_e", "p_im_kpa", "p_im_trg_kpa", "p_im_ref_kpa",
                 "chi_egr", "chi_trg", "chi_ref", "w_inj_trg_mg", "w_inj_ref_mg", "w_inj_mg", "u_egr_cmd", "u_vgt_cmd",
                 "supervisor_step_ms", "supervisor_status", "airpath_step_ms", "airpath_status")


def _tiny_cycle(name: str, T: float = 4.0) -> DriveCycle:
    t = np.arange(0.0, T + 1e-9, 0.1)
    w = np.where(t < T / 2, 80.0, 140.0)
    return DriveCycle(time=t, n_e=np.full(t.size, 1400.0), torque=None, motoring=np.zeros(t.size, bool),
                      w_inj_trg=w, name=name)


def test_reproduce_smoke_real_loop(tmp_path):
    """Baseline and A-D through run_closed_loop (FNN plant, airpath QP/OSQP, shipped RNN) on 2 s traces."""
    printed = []
    study = reproduce(tmp_path / "out", cycles=["case-study", "whtc", "ftp"], ftp_path=tmp_path / "missing.csv",
                      case_study_window=(20.0, 22.0), whtc_window=(1250.0, 1252.0), progress=False,
                      print_fn=printed.append, figures=True)
    text = "\n".join(printed)
    for t in ("Table I", "Table II", "Table III", "Table IV"):
        assert t in text
    assert "FTP skipped" in text and "ftp_hd.csv" in text
    out = tmp_path / "out"
    rep = (out / "report.md").read_text()
    assert "Comparison with the paper" in rep and "holds" in rep and "FNN" in rep
    assert "↓ 12.921%" in rep                                   # the paper's numbers beside ours
    assert (out / "case-study_emissions.png").is_file() and (out / "whtc_EMPC-B_inputs.png").is_file()
    assert (out / "whtc_EMPC-B_actuators.png").is_file()
    tab = json.loads((out / "tables.json").read_text())
    assert set(tab["runs"]) == {f"{c}/{s}" for c in ("case-study", "whtc") for s in ("baseline", "A", "B", "C", "D")}
    for f in ("table.parquet", "case.json", "signals.parquet", "layer_supervisor.parquet", "manifest.json"):
        assert (out / "runs" / "whtc_B" / f).is_file()
    assert any("B cuts cumulative NOx more than A" in line for line in comparison(study))
    # rebuilding the report from the saved runs keeps the section the CLI recorded (assumptions, resolved case)
    from lmpc.case import parse_case, record_study

    record_study(out, parse_case({"cycle": {"name": "whtc", "duration": 2.0}}), ["a note"])
    rebuilt = report_from_runs(out, figures=False)
    rep2 = (out / "report.md").read_text()
    assert rebuilt.tables_text == study.tables_text and "Comparison with the paper" in rep2
    assert rep2.count("## Assumptions") == 1 and "- a note" in rep2 and "## Resolved case" in rep2
    assert "ASSUMED" in rep2.split("## Assumptions")[1]
    for (c, s), r in study.runs.items():
        df = r.table
        for col in TABLE_COLUMNS:
            assert col in df.columns, (c, s, col)
        num = df[["nox_ppm", "soot_pct", "p_im_kpa", "p_im_ref_kpa", "chi_ref", "w_inj_mg", "u_egr_cmd", "u_vgt_cmd"]]
        assert np.all(np.isfinite(num.to_numpy()))
        assert np.all(np.isfinite(df["p_im_trg_kpa"])) and np.all(np.isfinite(df["chi_trg"]))
        assert r.stats["airpath"].steps == 100 and r.stats["supervisor"].steps == 21     # 2 s at 20 ms / 0.1 s
        # the airpath's compiled model evaluations are a phase; the EMPC's RNN is no compiled CasADi function,
        # so its all-zero "model" column is left out of the phases instead of reported as taking no time
        assert r.stats["airpath"].phases_ms_p50["model"] > 0
        assert "model" not in r.stats["supervisor"].phases_ms_p50 and "solve" in r.stats["airpath"].phases_ms_p50
        if s != "baseline":
            assert set(r.stats["supervisor"].statuses) <= {"optimal", "inaccurate"}
            assert r.config["empc"]["variant"] == "rti"
        else:   # w/o EMPC: the adjusted set-points are the map targets, the fuel the demand
            assert np.allclose(df["p_im_ref_kpa"], df["p_im_trg_kpa"])
            at_sup = np.isclose((df["time_s"] * 10.0) % 1.0, 0.0, atol=1e-6)     # supervisor instants (held)
            assert np.allclose(df["w_inj_ref_mg"][at_sup], df["w_inj_trg_mg"][at_sup])


class CountingMaps(FlatMaps):
    def __init__(self):
        self.calls = 0

    def setpoints(self, n_e, w_inj):
        self.calls += 1
        return super().setpoints(n_e, w_inj)


class RecordingEMPC:
    """Records what the adapter hands to the EMPC."""

    N = 10

    def __init__(self):
        self.seen = []
        self.config = None

    def reset(self, m, r):
        self.seen.append(("reset", dict(m), dict(r)))

    def step(self, m, r):
        from lmpc.control.base import ControlStep

        self.seen.append(("step", dict(m), dict(r)))
        return ControlStep(u=np.array([r["p_im_trg"], r["chi_trg"], m["w_inj_trg"]]), info={})


def test_egr_tracking_known_answer():
    """Seconds with chi below half its set-point and the EGR shortfall, both at load only (w_inj > 50 mg)."""
    import pandas as pd

    t = np.arange(0.0, 10.0, 0.5)                         # 20 samples of 0.5 s
    ref = np.where(t < 5.0, 0.2, 0.04)                    # a high, then a low chi set-point
    chi = ref.copy()
    chi[2:4] = 0.05                                       # 1 s below half of 0.2: deficit 0.15
    chi[12:14] = 0.01                                     # 1 s below half of 0.04: deficit 0.03
    chi[16:18] = 0.0                                      # idle (not at load): ignored
    w = np.where(t < 8.0, 100.0, 20.0)
    df = pd.DataFrame({"time_s": t, "chi_egr": chi, "chi_ref": ref, "w_inj_mg": w})
    seconds, shortfall = _egr_tracking(df)
    assert seconds == pytest.approx(2.0)
    demand = 0.5 * (10 * 0.2 + 6 * 0.04)                  # the load samples' chi_ref integral
    assert shortfall == pytest.approx(100.0 * 0.5 * (2 * 0.15 + 2 * 0.03) / demand)
    assert _egr_tracking(df.drop(columns="chi_ref")) is None


def test_loop_adapter_passes_measurement_and_map_targets():
    cyc = _tiny_cycle("x", 2.0)
    maps = CountingMaps()
    head = lambda y: {"nox_ppm": y["a"] * 10.0, "soot_pct": y["a"]}          # noqa: E731
    inner = RecordingEMPC()
    sup = LoopSupervisor(inner, head, cyc, maps)
    assert maps.calls == 1                                                   # once, vectorised, for the run

    def meas(a, w):   # the loop's measurement, built by its one function
        return supervisor_measurement({"a": a}, 1400.0, w, head({"a": a}))

    sup.reset(meas(1.0, 80.0), {"n_e": 1400.0, "w_inj_trg": 80.0})
    for k in range(5):
        s = sup.step(meas(2.0 + k, 80.0), {"n_e": 1400.0, "w_inj_trg": float(cyc.w_inj_trg[k])})
    assert maps.calls == 1                                                   # no map evaluation per step
    kind, m, r = inner.seen[-1]
    assert m == {"nox_ppm": 60.0, "soot_pct": 6.0, "N_e": 1400.0, "w_inj_trg": 80.0}
    assert r == {"p_im_trg": 180.0, "chi_trg": pytest.approx(0.2)}
    assert s.info["p_im_trg_kpa"] == 180.0 and s.info["nox_meas_ppm"] == 60.0
    # a reference off the precomputed grid falls back to the maps
    sup.step(meas(1.0, 10.0), {"n_e": 1234.0, "w_inj_trg": 10.0})
    assert maps.calls == 2 and inner.seen[-1][2]["p_im_trg"] == 110.0
    # the adapter does not build a measurement of its own: without the head's outputs it refuses
    with pytest.raises(ConfigurationError, match="no nox_ppm/soot_pct"):
        sup.step({"a": 1.0}, {"n_e": 1400.0, "w_inj_trg": 80.0})


def test_emission_head_evaluates_each_instant_once():
    head = EmissionHead("em1")
    from lmpc.engine.plant import EnginePlant

    pl = EnginePlant()
    pl.reset(u0=(100.0, 40.0, 60.0, 1400.0), steady=True)
    y = pl.outputs()
    a = head(y)
    b = head({**y, "x": pl.x})
    assert a == b and head.evaluations == 1 and a["nox_ppm"] > 0
    pl.step(100.0, 40.0, 60.0, 1400.0)
    head(pl.outputs())
    assert head.evaluations == 2


def test_run_case_metrics_move_with_eta():
    """The surrogate runner (EMPC alone around its RNN) stays available for EMPC-only studies."""
    cyc = _tiny_cycle("case-study", 3.0)
    runner = rnn_surrogate_runner(toy_rnn())
    base = run_case(cyc, "baseline", model=toy_rnn(), maps=FlatMaps(), runner=runner)
    hi = run_case(cyc, "B", model=toy_rnn(), maps=FlatMaps(), runner=runner, eta=0.003)
    assert hi.metrics.cum_nox_g < base.metrics.cum_nox_g
    assert abs(hi.metrics.fuel_g / base.metrics.fuel_g - 1.0) < 0.1
    assert set(PAPER) == {"case-study", "ftp", "whtc"}


@pytest.mark.slow
def test_full_case_study_real_loop():
    """The whole case study, baseline and EMPC-B, through the real loop."""
    from lmpc.cycles import load_cycle

    cyc = load_cycle("case-study")
    runner = hierarchical_runner()
    base = run_case(cyc, "baseline", runner=runner)
    b = run_case(cyc, "B", runner=runner)
    for r in (base, b):
        assert len(r.table) == 2501
        assert np.all(np.isfinite(r.table[["nox_ppm", "soot_pct", "p_im_kpa", "chi_egr"]].to_numpy()))
        assert r.stats["supervisor"].steps == 501
    assert b.stats["supervisor"].fallbacks == {}
    assert b.metrics.cum_nox_g < base.metrics.cum_nox_g            # the high NOx weight cuts NOx on the case study
    assert abs(b.metrics.fuel_g / base.metrics.fuel_g - 1.0) < 0.02


# ------------------------------------------------------------------------------------------ crash consistency
def _study(out, **kw):
    return reproduce(out, model=toy_rnn(), maps=FlatMaps(), plant="surrogate", cycles=["case-study"],
                     case_study_window=(20.0, 22.0), scenarios=("A", "B"), figures=False, progress=False,
                     print_fn=None, calibrate_soot_limit=False, **kw)


def test_interrupted_reproduce_keeps_finished_runs_and_the_old_folder_then_resumes(tmp_path, monkeypatch):
    """Before: Ctrl-C lost every finished run, and a rerun into an existing folder mixed new runs/ with the old
    tables.json/report.md.  Now: runs are saved atomically one by one in a work folder, the old output stays
    intact until the new one replaces it, --resume reruns only what is missing."""
    import lmpc.studies.reproduce as rp

    out = tmp_path / "out"
    out.mkdir()
    (out / "tables.json").write_text('{"old": true}')
    (out / "stale.png").write_text("old figure")
    real = rp.run_case
    calls = []

    def interrupting(*a, **k):
        calls.append(a[1].name)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(*a, **k)

    monkeypatch.setattr(rp, "run_case", interrupting)
    with pytest.raises(KeyboardInterrupt):
        _study(out)
    work = tmp_path / ".out.incomplete"
    assert (out / "tables.json").read_text() == '{"old": true}' and not (out / "runs").exists()   # untouched
    assert (work / "INCOMPLETE.md").is_file()
    assert sorted(p.name for p in (work / "runs").iterdir()) == ["case-study_baseline"]           # no partial run
    assert (work / "runs" / "case-study_baseline" / "case.json").is_file()

    calls.clear()
    monkeypatch.setattr(rp, "run_case", lambda *a, **k: (calls.append(a[1].name), real(*a, **k))[1])
    study = _study(out, resume=True)
    assert calls == ["A", "B"]                                   # the baseline was reused
    assert not work.exists() and not (out / "stale.png").exists() and not (out / "INCOMPLETE.md").exists()
    tab = json.loads((out / "tables.json").read_text())
    assert set(tab["runs"]) == {"case-study/baseline", "case-study/A", "case-study/B"}
    assert study.report_path == out / "report.md" and study.report_path.is_file()
    assert "Resumed an interrupted study" in (out / "report.md").read_text()


def test_resume_reruns_a_damaged_run_and_refuses_other_settings(tmp_path, monkeypatch):
    import lmpc.studies.reproduce as rp

    out = tmp_path / "out"
    real = rp.run_case
    calls = []

    def stop_after_two(*a, **k):
        calls.append(a[1].name)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return real(*a, **k)

    monkeypatch.setattr(rp, "run_case", stop_after_two)
    with pytest.raises(KeyboardInterrupt):
        _study(out)
    work = tmp_path / ".out.incomplete"
    (work / "runs" / "case-study_A" / "table.parquet").write_bytes(b"garbage")     # hash no longer matches
    with pytest.raises(Exception, match="other settings"):
        _study(out, resume=True, variant="lti")
    calls.clear()
    monkeypatch.setattr(rp, "run_case", lambda *a, **k: (calls.append(a[1].name), real(*a, **k))[1])
    _study(out, resume=True)
    assert calls == ["A", "B"]


def test_a_run_table_saved_before_the_vocabulary_loads_with_its_names(tmp_path):
    """--resume reads finished runs: a table of the earlier layout (renamed copies) comes back in the vocabulary."""
    import pandas as pd

    from lmpc.studies.reproduce import CaseRun

    t = np.arange(3) * 0.02
    old = pd.DataFrame({"time_s": t, "nox_ppm": [1.0, 2, 3], "p_im_ref_kpa": 150.0, "p_im_adj_kpa": 150.0,
                        "chi_adj": 0.2, "w_inj_cmd": 50.0, "w_inj_mg": 50.0, "w_inj_adj_mg": 51.0,
                        "w_inj_trg": 52.0, "w_inj_trg_mg": 52.0, "u_egr_cmd": 30.0, "u_egr": 30.0, "u_vgt": 60.0})
    CaseRun(cycle="x", scenario="B", table=old).save(tmp_path / "run")
    df = CaseRun.load(tmp_path / "run").table
    assert sorted(df.columns) == sorted(["time_s", "nox_ppm", "p_im_ref_kpa", "chi_ref", "w_inj_mg", "w_inj_ref_mg",
                                         "w_inj_trg_mg", "u_egr_cmd", "u_vgt_cmd"])
    assert df["w_inj_ref_mg"].iloc[0] == 51.0 and df["u_vgt_cmd"].iloc[0] == 60.0 and df["chi_ref"].iloc[0] == 0.2
    new = CaseRun.load(tmp_path / "run")
    new.save(tmp_path / "run2")                                   # a table in the vocabulary is left as it is
    assert list(CaseRun.load(tmp_path / "run2").table.columns) == list(df.columns)


def test_sensors_option_feeds_the_loops_sensor_readings_to_the_empc():
    """--sensors: one set of sensors in the loop; the EMPC reads their last logged reading (no second model)."""
    from lmpc.cycles import load_cycle

    inner = RecordingEMPC()
    run = hierarchical_runner(emission_head="em1", sensors=True, t_start=100.0, duration=1.0)
    r = run(load_cycle("whtc"), inner, name="B")
    res = r.result
    assert {"nox_ppm_meas", "soot_pct_meas"} <= set(res.signals)
    steps = [m for kind, m, _ in inner.seen if kind == "step"]
    assert len(steps) == 11                                          # t0, then every 0.1 s
    i = int(np.argmin(np.abs(res.t - (100.0 + 0.5 - 0.02))))       # the step at 100.5 s reads the 100.48 s log
    assert steps[5]["nox_ppm"] == pytest.approx(res["nox_ppm_meas"][i])
    assert steps[5]["soot_pct"] == pytest.approx(res["soot_pct_meas"][i])
    assert steps[5]["nox_ppm"] != pytest.approx(res["nox_ppm"][i + 1], abs=1e-6)   # not the head's value
    assert res.config["empc_measurement"] == "sensors"
