"""Drive cycles: WHTC and FTP denormalisation, case study, user CSV, resampling, CLI."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

import lmpc.cycles as cy
from lmpc.cycles import DriveCycle, load_cycle
from lmpc.errors import ConfigurationError, DataError

DATA = Path(__file__).parent / "data"
FTP_FIXTURE = DATA / "ftp_layout_fixture.txt"  # made-up numbers in the 40 CFR 86 App. I (f)(2) layout


class FakeEnvelope:
    """A simple analytic stand-in for the engine envelope (shape of the spec section 5.7 curve)."""

    n_idle = 500.0
    n_lo = 749.0
    n_pref = 1225.0
    n_hi = 1922.0
    n_95h = 1980.0
    n_max = 2000.0
    _n = [500, 600, 725, 800, 1000, 1200, 1500, 1800, 2000]
    _m = [1636, 2074, 2156, 2152, 2130, 2100, 2041, 1956, 1881]

    def max_torque(self, n_e):
        return np.interp(n_e, self._n, self._m)

    def motoring_torque(self, n_e):
        return -(60.0 + 0.08 * (np.asarray(n_e, float) - 500.0))

    def fuel_for_torque(self, n_e, torque):
        return np.clip(6.0 + 0.004 * (np.asarray(n_e, float) - 500.0) + np.asarray(torque, float) / 8.2, 0, 250)


ENV = FakeEnvelope()
SPAN = (0.45 * 749 + 0.45 * 1225 + 0.1 * 1922 - 500) * 2.0327


def test_fake_envelope_satisfies_protocol():
    assert isinstance(ENV, cy.Envelope)


# ------------------------------------------------------------------------------------------------
# WHTC


@pytest.fixture(scope="module")
def whtc():
    return cy.load_whtc(ENV)


def test_whtc_loaded_with_provenance(whtc):
    assert len(whtc) == 1801 and whtc.time[0] == 0.0 and whtc.time[-1] == 1800.0
    assert whtc.duration == 1800.0
    assert int(whtc.motoring.sum()) == 401
    p = whtc.provenance
    assert p["sha256_matches_provenance"] is True
    assert p["prepended_t0_idle"] is True
    assert "GTR No. 4" in p["source"]
    assert p["speed_clipped_samples"] == 0


def test_whtc_denormalisation_known_rows(whtc):
    def at(t):
        return int(np.flatnonzero(whtc.time == t)[0])

    assert whtc.n_e[at(0)] == 500.0 and whtc.torque[at(0)] == 0.0
    # t=476: 68.8 % speed, 100 % torque
    n476 = 0.688 * SPAN + 500
    assert whtc.n_e[at(476)] == pytest.approx(n476, rel=1e-12)
    assert whtc.torque[at(476)] == pytest.approx(ENV.max_torque(n476), rel=1e-12)
    # t=28: 57.9 % speed, motoring -> mapped motoring torque, no fuel
    n28 = 0.579 * SPAN + 500
    assert whtc.motoring[at(28)]
    assert whtc.torque[at(28)] == pytest.approx(ENV.motoring_torque(n28))
    assert whtc.w_inj_trg[at(28)] == 0.0
    # t=8: 15.8 % / 30.9 %
    n8 = 0.158 * SPAN + 500
    assert whtc.torque[at(8)] == pytest.approx(0.309 * ENV.max_torque(n8))
    assert whtc.w_inj_trg[at(8)] == pytest.approx(ENV.fuel_for_torque(n8, 0.309 * ENV.max_torque(n8)))
    # 100 % speed: 1680 rpm, inside the plant range
    assert whtc.n_e.max() == pytest.approx(SPAN + 500) and whtc.n_e.max() == pytest.approx(1679.98, abs=0.01)
    # mean normalized speed 37.0809 % over t=1..1800 (PROVENANCE section 1.3)
    assert np.mean((whtc.n_e[1:] - 500) / SPAN * 100) == pytest.approx(37.0809, abs=1e-3)


def test_whtc_motoring_rules():
    a = cy.load_whtc(ENV, motoring_rule="minus40")
    c = cy.load_whtc(ENV, motoring_rule="idle-nhi", prepend_t0=False)
    m = a.motoring
    assert np.allclose(a.torque[m], -0.4 * ENV.max_torque(a.n_e[m]))
    # the fake motoring curve is linear in speed, so rule (c) equals rule (b) inside [n_idle, n_hi]
    assert np.allclose(c.torque[c.motoring], ENV.motoring_torque(c.n_e[c.motoring]))
    assert len(c) == 1800 and c.time[0] == 1.0
    with pytest.raises(ConfigurationError, match="motoring_rule"):
        cy.load_whtc(ENV, motoring_rule="nope")


def test_whtc_speed_is_clipped_to_plant_range():
    class Wide(FakeEnvelope):
        n_lo, n_pref, n_hi = 1200.0, 1800.0, 2600.0  # a reference-speed span past 2000 rpm

    cyc = cy.denormalize_whtc([0, 1, 2], [0, 50, 100], [0, 0, 0], [0, 0, 0], Wide())
    assert cyc.n_e.max() == 2000.0 and cyc.provenance["speed_clipped_samples"] == 1


def test_bad_whtc_file(tmp_path):
    p = tmp_path / "whtc.csv"
    p.write_text("t_s,speed_pct,torque_pct,motoring\n1,0,0,0\n2,10,,0\n")
    with pytest.raises(DataError, match=r"whtc.csv: row 2 \(line 3\), column 'torque_pct': empty"):
        cy.read_whtc_table(p)


# ------------------------------------------------------------------------------------------------
# FTP


def test_ftp_test_speed_rules():
    assert cy.ftp_test_speed(ENV) == pytest.approx(2000.0)
    n98 = cy.ftp_test_speed(ENV, "98pct")
    assert 1900.0 < n98 < 2000.0

    class Peaked(FakeEnvelope):
        _m = [1000, 1500, 1800, 1800, 1800, 1800, 1600, 1000, 500]  # power peaks inside the range

    n_t = cy.ftp_test_speed(Peaked())
    n = np.linspace(500, 2000, 3001)
    P = Peaked().max_torque(n) * n
    s = (n / n[np.argmax(P)]) ** 2 + (P / P.max()) ** 2
    assert n_t == pytest.approx(n[np.argmax(s)], abs=0.5)
    assert n_t < 2000.0
    with pytest.raises(ConfigurationError, match="ntest_rule"):
        cy.ftp_test_speed(ENV, "bogus")


def test_ftp_fixture_import_and_denormalisation():
    tab = cy.read_ftp_table(FTP_FIXTURE)
    assert tab.t.tolist() == list(range(1, 11))
    assert tab.motoring.tolist() == [False] * 5 + [True, True] + [False] * 3
    cyc = load_cycle(FTP_FIXTURE, ENV)
    assert cyc.name == "ftp" and len(cyc) == 11 and cyc.time[0] == 0.0
    f_ntest = 2000.0
    assert cyc.provenance["f_ntest_rpm"] == pytest.approx(f_ntest)
    i = 5  # t = 5: 62 %, 100 %
    n5 = 0.62 * (f_ntest - 500) + 500
    assert cyc.n_e[i] == pytest.approx(n5)
    assert cyc.torque[i] == pytest.approx(ENV.max_torque(n5))
    i = 6  # motoring
    assert cyc.motoring[i] and cyc.torque[i] == pytest.approx(ENV.motoring_torque(0.75 * 1500 + 500))
    assert cyc.w_inj_trg[i] == 0.0
    assert cyc.n_e[8] == pytest.approx(2000.0) and cyc.torque[8] == pytest.approx(0.3 * ENV.max_torque(2000.0))
    given = cy.load_ftp(FTP_FIXTURE, ENV, n_test=1800.0)
    assert given.n_e[5] == pytest.approx(0.62 * 1300 + 500)


def test_ftp_csv_separators(tmp_path):
    p = tmp_path / "ftp.csv"
    p.write_text("time,speed,torque\n1, 0, 0\n2;10;M\n3,20.5,40\n")
    tab = cy.read_ftp_table(p)
    assert tab.speed_pct.tolist() == [0, 10, 20.5] and tab.motoring.tolist() == [False, True, False]


@pytest.mark.parametrize("body,match", [
    ("1 0 0\n2 10 x\n", r"row 2 \(line 2\), column 'torque_pct': 'x' is not a number"),
    ("1 0 0\n1 10 5\n", r"row 2 \(line 2\), column 'time_s'.*strictly increasing"),
    ("1 0 0\n2 150 5\n", r"row 2 \(line 2\), column 'speed_pct'.*out of range"),
    ("1 0 0\n2 10\n", r"row 2 \(line 2\), column 'torque_pct': expected 3 values"),
    ("1 0 0\n2 nan 5\n", r"row 2 \(line 2\), column 'speed_pct'.*not finite"),
])
def test_ftp_bad_input(tmp_path, body, match):
    p = tmp_path / "bad_ftp.txt"
    p.write_text(body)
    with pytest.raises(DataError, match="bad_ftp.txt: " + match):
        cy.read_ftp_table(p)


def test_ftp_missing_says_how_to_supply(tmp_path, monkeypatch):
    (tmp_path / "cycles").mkdir()
    monkeypatch.setenv("LMPC_HOME", str(tmp_path))
    with pytest.raises(ConfigurationError) as e:
        load_cycle("ftp", ENV)
    msg = str(e.value)
    for needle in ("40 CFR part 86, Appendix I, paragraph (f)(2)", "ecfr.gov", "'M' for motoring",
                   str(tmp_path / "cycles" / "ftp_hd.csv"), "ftp_path=", "--ftp-file"):
        assert needle in msg


# ------------------------------------------------------------------------------------------------
# case study


def test_case_study_trace():
    cyc = cy.case_study(ENV)
    assert cyc.name == "case-study" and cyc.duration == 50.0 and cyc.dt == pytest.approx(0.1)

    def at(t):
        return int(round(t / 0.1))

    assert cyc.n_e[at(2)] == 1200 and cyc.w_inj_trg[at(2)] == 100
    assert cyc.w_inj_trg[at(10)] == 150 and cyc.n_e[at(10)] == 1200  # tip-in
    assert cyc.w_inj_trg[at(20)] == 100  # tip-out
    assert cyc.n_e[at(30)] == pytest.approx(1350) and cyc.w_inj_trg[at(30)] == 100  # speed ramp
    assert cyc.n_e[at(45)] == 1500
    assert np.allclose(ENV.fuel_for_torque(cyc.n_e, cyc.torque), cyc.w_inj_trg, atol=1e-8)
    assert not cyc.motoring.any()


def test_case_study_without_envelope_has_no_torque():
    cyc = cy.case_study(None, use_default_envelope=False)
    assert cyc.torque is None
    s = cyc.summary()
    assert s["torque_mean_nm"] is None and s["speed_max_rpm"] == 1500.0


def test_default_envelope_missing_is_clear(monkeypatch):
    monkeypatch.setitem(sys.modules, "lmpc.engine.envelope", None)
    with pytest.raises(cy.EnvelopeNotAvailable, match="envelope not available"):
        cy.load_whtc()
    assert cy.case_study().torque is None  # the case study does not need an envelope


# ------------------------------------------------------------------------------------------------
# DriveCycle: resample, preview, summary, export


def test_resample_rates(whtc):
    r = whtc.resample(0.1)
    assert len(r) == 18001 and r.time[-1] == pytest.approx(1800.0)
    on_source = np.round(r.time, 6) % 1 == 0
    assert np.allclose(r.n_e[on_source], whtc.n_e)
    assert np.array_equal(r.motoring[on_source], whtc.motoring)
    # linear in between, previous-sample hold for the flag
    k = int(np.flatnonzero(np.isclose(r.time, 27.5))[0])
    assert r.n_e[k] == pytest.approx(0.5 * (whtc.n_e[27] + whtc.n_e[28]))
    assert r.motoring[k] == whtc.motoring[27]
    assert "resampled" in r.provenance
    cs = cy.case_study(ENV)
    for dt in (0.02, 0.005):
        rr = cs.resample(dt)
        assert rr.dt == pytest.approx(dt) and rr.time[-1] == pytest.approx(50.0)
        assert np.allclose(rr.w_inj_trg, np.interp(rr.time, cs.time, cs.w_inj_trg))
    with pytest.raises(ConfigurationError):
        cs.resample(0.0)


def test_preview_holds_past_end():
    cyc = DriveCycle([0, 1, 2, 3], [500, 600, 700, 800], [0, 10, 20, 30], [0, 0, 0, 1], [1, 2, 3, 4])
    p = cyc.preview(1, 3)
    assert p.n_e.tolist() == [600, 700, 800] and p.time.tolist() == [1, 2, 3]
    p = cyc.preview(2, 5)
    assert p.n_e.tolist() == [700, 800, 800, 800, 800]
    assert p.time.tolist() == [2, 3, 4, 5, 6]
    assert p.motoring.tolist() == [False, True, True, True, True]
    assert cyc.preview(10, 2).w_inj_trg.tolist() == [4, 4]
    with pytest.raises(ConfigurationError):
        cyc.preview(-1, 3)
    with pytest.raises(ConfigurationError):
        cyc.preview(0, 0)


def test_summary_known_answers():
    t = np.linspace(0, 10, 11)
    cyc = DriveCycle(t, np.full(11, 1200.0), np.full(11, 1000.0), np.r_[np.zeros(5), np.ones(6)], np.full(11, 100.0))
    s = cyc.summary()
    assert s["duration_s"] == 10.0 and s["speed_mean_rpm"] == 1200.0 and s["torque_mean_nm"] == 1000.0
    assert s["work_positive_kwh"] == pytest.approx(1000 * 1200 * np.pi / 30 * 10 / 3.6e6)
    assert s["work_negative_kwh"] == 0.0
    assert s["fuel_total_g"] == pytest.approx(0.1 * 1200 / 120 * 6 * 10)
    assert s["motoring_share"] == pytest.approx(0.5)  # samples 5..9 hold over 5 s of 10
    json.dumps(s)


def test_drive_cycle_validation():
    with pytest.raises(ConfigurationError, match="strictly increasing"):
        DriveCycle([0, 1, 1], [500] * 3, None, [0] * 3, [0] * 3)
    with pytest.raises(ConfigurationError, match="not finite"):
        DriveCycle([0, 1, 2], [500, np.nan, 500], None, [0] * 3, [0] * 3)
    with pytest.raises(ValueError, match="shape"):
        DriveCycle([0, 1, 2], [500] * 2, None, [0] * 3, [0] * 3)


def test_to_pandas_and_csv_round_trip(tmp_path, whtc):
    df = whtc.to_pandas()
    assert list(df.columns) == ["time_s", "speed_rpm", "torque_nm", "motoring", "fuel_mg"]
    p = whtc.to_csv(tmp_path / "whtc_rpm.csv")
    back = load_cycle(p, ENV)
    assert np.allclose(back.time, whtc.time) and np.allclose(back.n_e, whtc.n_e)
    assert np.allclose(back.torque, whtc.torque) and np.array_equal(back.motoring, whtc.motoring)
    assert np.allclose(back.w_inj_trg, whtc.w_inj_trg)


# ------------------------------------------------------------------------------------------------
# user CSV


def _write(tmp_path, text, name="trace.csv"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_user_csv_torque_and_fuel(tmp_path):
    p = _write(tmp_path, "time_s,speed_rpm,torque_nm\n0,1200,500\n0.5,1300,800\n1.0,1400,-50\n")
    c = load_cycle(p, ENV)
    assert c.name == "trace" and c.torque.tolist() == [500, 800, -50]
    assert np.allclose(c.w_inj_trg, ENV.fuel_for_torque(c.n_e, c.torque))
    p = _write(tmp_path, "time_s,speed_rpm,torque_pct\n0,1200,50\n1,1500,100\n", "pct.csv")
    c = load_cycle(p, ENV)
    assert np.allclose(c.torque, [0.5 * ENV.max_torque(1200), ENV.max_torque(1500)])
    p = _write(tmp_path, "# comment\ntime_s,speed_rpm,fuel_mg,motoring\n0,1200,100,0\n1,1300,,1\n", "fuel.csv")
    c = load_cycle(p, ENV)
    assert c.w_inj_trg.tolist() == [100, 0] and c.motoring.tolist() == [False, True]
    assert c.torque[0] == pytest.approx((100 - 6 - 0.004 * 700) * 8.2, rel=1e-6)
    assert c.torque[1] == pytest.approx(ENV.motoring_torque(1300))


@pytest.mark.parametrize("text,row,col", [
    ("time_s,torque_nm\n0,1\n1,2\n", 0, "speed_rpm"),
    ("time_s,speed_rpm\n0,1000\n1,1000\n", 0, "torque_nm"),
    ("time_s,speed_rpm,torque_nm\n0,1000,1\n0,1000,2\n", 2, "time_s"),
    ("time_s,speed_rpm,torque_nm\n0,1000,1\n1,nan,2\n", 2, "speed_rpm"),
    ("time_s,speed_rpm,torque_nm\n0,1000,1\n1,2500,2\n", 2, "speed_rpm"),
    ("time_s,speed_rpm,torque_pct\n0,1000,1\n1,1000,120\n2,1000,3\n", 2, "torque_pct"),
    ("time_s,speed_rpm,torque_nm\n0,1000,1\n1,1000,\n", 2, "torque_nm"),
    ("time_s,speed_rpm,torque_nm\n0,1000,1\n1,1000,9000\n", 2, "torque_nm"),
    ("time_s,speed_rpm,torque_nm\n0,1000,1\n1,1000,2500\n", 2, "torque_nm"),  # above full load
    ("time_s,speed_rpm,fuel_mg\n0,1000,1\n1,1000,300\n", 2, "fuel_mg"),
    ("time_s,speed_rpm,fuel_mg,motoring\n0,1000,1,0\n1,1000,3,2\n", 2, "motoring"),
])
def test_user_csv_bad_input_names_file_row_column(tmp_path, text, row, col):
    p = _write(tmp_path, text, "user_bad.csv")
    with pytest.raises(DataError) as e:
        load_cycle(p, ENV)
    msg = str(e.value)
    assert "user_bad.csv" in msg and f"row {row}" in msg and f"'{col}'" in msg, msg


def test_unknown_cycle_name():
    with pytest.raises(ConfigurationError, match="unknown cycle"):
        load_cycle("no-such-cycle", ENV)


# ------------------------------------------------------------------------------------------------
# CLI


def test_cli_cycle_show_json_and_plot(tmp_path, capsys):
    from lmpc.cli import main

    png = tmp_path / "cs.png"
    assert main(["cycle", "show", "case-study", "--json", "--plot", str(png)]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["name"] == "case-study" and out["duration_s"] == 50.0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_cli_cycle_show_ftp_missing(tmp_path, monkeypatch, capsys):
    from lmpc.cli import main

    (tmp_path / "cycles").mkdir()
    monkeypatch.setenv("LMPC_HOME", str(tmp_path))
    assert main(["cycle", "show", "ftp"]) == 2
    assert "--ftp-file" in capsys.readouterr().err


def test_import_is_light():
    import subprocess

    code = ("import sys, lmpc.cycles\nprint(','.join(m for m in ('pandas','matplotlib','casadi','torch','scipy')"
            " if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""


def test_excerpt_is_the_window_shifted_to_zero():
    c = load_cycle("whtc")
    e = c.excerpt(100.0, 120.0)
    m = (c.time >= 100.0) & (c.time <= 120.0)
    np.testing.assert_array_equal(e.time, c.time[m] - c.time[m][0])
    np.testing.assert_array_equal(e.n_e, c.n_e[m])
    np.testing.assert_array_equal(e.w_inj_trg, c.w_inj_trg[m])
    np.testing.assert_array_equal(e.motoring, c.motoring[m])
    assert e.time[0] == 0.0 and e.duration == pytest.approx(20.0, abs=c.dt)
    assert e.name == c.name and e.provenance["excerpt_s"] == [100.0, 120.0]
    with pytest.raises(ConfigurationError, match="t0 <= t1"):
        c.excerpt(5.0, 1.0)
    with pytest.raises(ConfigurationError, match="holds 0 sample"):
        c.excerpt(c.time[-1] + 10.0, c.time[-1] + 20.0)
