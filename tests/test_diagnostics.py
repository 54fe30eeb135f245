"""Model diagnostics (lmpc.studies.diagnostics) on small inputs: known answers with EM-1 as its own model and
with a head of the opposite response, errors."""

from __future__ import annotations

import numpy as np
import pytest

from lmpc.engine.emissions import EM1
from lmpc.errors import ConfigurationError
from lmpc.studies.diagnostics import (
    closed_loop_trace,
    finite_difference_signs,
    fnn_fuel_sign_agreement_rich,
    fnn_sign_agreement,
    fnn_soot_by_lambda,
    nox_egr_sensitivity,
)


class Inverted:
    """A head with EM-1's interface whose responses have the opposite sign (a deliberately wrong model)."""

    def __init__(self):
        self.em1 = EM1()

    def __call__(self, signals):
        e = self.em1(signals)
        return {"nox_ppm": 5000.0 - e["nox_ppm"], "soot_pct": 100.0 - e["soot_pct"]}


class Scaled:
    def __init__(self, k):
        self.em1, self.k = EM1(), k

    def __call__(self, signals):
        e = self.em1(signals)
        return {"nox_ppm": e["nox_ppm"], "soot_pct": self.k * e["soot_pct"]}


def test_finite_difference_signs_known_answer():
    r = finite_difference_signs(np.array([1.0, -2.0, 0.001, 3.0]), np.array([0.5, 1.0, -5.0, 2.0]), tol=0.01)
    assert r == {"n": 3, "agree": 2, "fraction": pytest.approx(2 / 3), "skipped": 1}
    assert np.isnan(finite_difference_signs(np.zeros(3), np.ones(3), 0.1)["fraction"])
    with pytest.raises(ConfigurationError):
        finite_difference_signs(np.ones(2), np.ones(3), 0.0)


def test_fnn_sign_agreement_truth_against_itself_and_inverted():
    kw = dict(points=((1200.0, 100.0),), egr_offsets=(-20.0, 0.0), vgt_offsets=(0.0, 20.0))
    same = fnn_sign_agreement(EM1(), **kw, details=True)
    assert same["fraction"] == 1.0 and same["pass"] and same["n"] > 0 and same["nonconverged"] == 0
    assert same["egr"]["n"] + same["vgt"]["n"] == same["n"] and same["nox"]["n"] + same["soot"]["n"] == same["n"]
    g = same["grid"][0]
    assert np.asarray(g["em1_nox_ppm"]).shape == (2, 2) and g["egr"][1] == pytest.approx(g["egr_map"])
    # EM-1: more EGR -> less NOx (intake O2 falls) at this point
    assert g["em1_nox_ppm"][1][0] < g["em1_nox_ppm"][0][0]
    inv = fnn_sign_agreement(Inverted(), **kw)
    assert inv["fraction"] == 0.0 and not inv["pass"] and inv["n"] == same["n"]
    with pytest.raises(ConfigurationError):
        fnn_sign_agreement(EM1(), points=((1200.0, 100.0),), egr_offsets=(0.0,))


@pytest.fixture(scope="module")
def rich_states():
    """Steady states from lean (lambda 2.7) to rich (0.93) at 800 rpm: fuel raised at EGR 90 %, VGT open."""
    from lmpc.engine.steady import steady_state

    xs, sig = [], {}
    prev = None
    for w in (60.0, 120.0, 170.0, 200.0, 230.0):
        ss = steady_state(800.0, w, 90.0, 100.0, x0=prev)
        prev = ss.x
        xs.append(ss.x)
        for k, v in ss.outputs.items():
            sig.setdefault(k, []).append(float(v))
    return np.asarray(xs), {k: np.asarray(v) for k, v in sig.items()}


def test_nox_egr_sensitivity_em1_cuts_nox_with_egr_and_a_scaled_head_has_the_same_slope():
    """EM-1's NOx falls with chi at every load point (known physics); a head scaled by 3 has the same d ln NOx / d chi."""
    pts = ((1200.0, 150.0), (1000.0, 200.0))
    r = nox_egr_sensitivity(EM1(), points=pts)
    assert r["n"] == 2
    for row in r["points"]:
        assert row["chi_shut"] < row["chi"] and row["nox_shut_ppm"] > row["nox_ppm"]
        assert row["dlnnox_dchi"] == pytest.approx(
            (np.log(row["nox_ppm"]) - np.log(row["nox_shut_ppm"])) / (row["chi"] - row["chi_shut"]))
    assert -20.0 < r["min"] <= r["median"] <= r["max"] < 0.0

    class Tripled:
        def __call__(self, signals):
            e = EM1()(signals)
            return {"nox_ppm": 3.0 * e["nox_ppm"], "soot_pct": e["soot_pct"]}

    assert nox_egr_sensitivity(Tripled(), points=pts)["median"] == pytest.approx(r["median"], rel=1e-9)
    with pytest.raises(ConfigurationError, match="egr_step"):
        nox_egr_sensitivity(EM1(), egr_step=0.0)


def test_fnn_soot_by_lambda_ratios(rich_states):
    _, sig = rich_states
    lam = sig["lambda_O"]
    assert lam.min() < 1.5 < lam.max()
    r = fnn_soot_by_lambda(EM1(), sig)
    judged = [b for b in r["bands"] if "pass" in b]
    assert judged and all(b["ratio"] == pytest.approx(1.0) for b in judged) and r["pass"]
    assert sum(b["n"] for b in r["bands"]) == r["fuelled_samples"] == lam.size
    hi = fnn_soot_by_lambda(Scaled(1.1), sig)
    assert all(v == pytest.approx(1.1) for v in hi["ratio_by_band"].values()) and hi["pass"]
    assert not fnn_soot_by_lambda(Scaled(1.1), sig, tolerance=0.05)["pass"]
    assert hi["worst_ratio_error"] == pytest.approx(0.1)
    with pytest.raises(ConfigurationError, match="fuelled"):
        fnn_soot_by_lambda(EM1(), sig, min_fuel_mg=1e6)


def test_fnn_fuel_sign_agreement_rich(rich_states):
    x, sig = rich_states
    r = fnn_fuel_sign_agreement_rich(EM1(), x, sig, lambda_max=10.0)
    assert r["rich_samples"] == x.shape[0] and r["fraction"] == 1.0 and r["pass"]
    assert r["em1_mean_change_pct"] < 0                      # cutting fuel at the same air lowers EM-1 soot
    inv = fnn_fuel_sign_agreement_rich(Inverted(), x, sig, lambda_max=10.0)
    assert inv["fraction"] == 0.0 and not inv["pass"]
    rich = fnn_fuel_sign_agreement_rich(EM1(), x, sig, lambda_max=1.5)
    assert 0 < rich["rich_samples"] < x.shape[0]
    none = fnn_fuel_sign_agreement_rich(EM1(), x, sig, lambda_max=0.1)
    assert none["rich_samples"] == 0 and not none["pass"]
    with pytest.raises(ConfigurationError, match="rel_step"):
        fnn_fuel_sign_agreement_rich(EM1(), x, sig, rel_step=1.5)
    with pytest.raises(ConfigurationError, match="x must be"):
        fnn_fuel_sign_agreement_rich(EM1(), x[:2], sig)


def test_closed_loop_trace_states_reproduce_the_outputs():
    from lmpc.engine.plant import batch_outputs

    tr = closed_loop_trace("whtc", t_start=600.0, duration=1.0, log_dt=0.1)
    s = tr["signals"]
    assert tr["x"].shape == (11, 8) and s["lambda_O"].shape == (11,)
    u = np.column_stack([s[k] for k in ("u_delta", "u_egr", "u_vgt", "n_e")])
    y = batch_outputs(tr["x"], u)
    for k in ("lambda_O", "W_f", "M_e", "p_im", "W_c"):
        np.testing.assert_allclose(y[k], s[k], rtol=1e-9)
    assert tr["config"]["smoke_limiter"] is False and tr["config"]["supervisor"] == "MapSupervisor"


class _StubRNN:
    """x+ = [2 * fuel, 0.1 * fuel + 0.01 * (p_im - 150)]: NOx and soot rise with fuel, soot with p_im."""

    state_names = ("nox_ppm", "soot_pct")

    def forward(self, X, V):
        V = np.asarray(V, dtype=float)
        return np.column_stack([2.0 * V[:, 3], 0.1 * V[:, 3] + 0.01 * (V[:, 0] - 150.0)])


class _ZeroFNN:
    def predict(self, V):
        return np.zeros((np.asarray(V).shape[0], 2))


def _run_frame(fuel, p_ref, soot, nox, n=30):
    from lmpc.data.schema import FNN_INPUTS
    import pandas as pd

    df = pd.DataFrame({c: np.ones(n) for c in FNN_INPUTS})
    df["time_s"] = 0.1 * np.arange(n)
    df["p_im_ref_kpa"], df["p_im_kpa"] = p_ref, 150.0
    df["chi_ref"], df["chi_egr"] = 0.2, 0.2
    df["speed_rpm"], df["w_inj_mg"] = 1200.0, fuel
    df["soot_pct"], df["nox_ppm"] = soot, nox
    return df


def test_rnn_sign_agreement_known_answer_from_given_runs():
    from lmpc.studies.diagnostics import rnn_sign_agreement

    levers = (("fuel 0.9", 0.0, 0.0, 0.9), ("p_im +30", 30.0, 0.0, 1.0))
    ex = ((100.0, 3.0),)
    runs = {"100+3:map targets": _run_frame(100.0, 150.0, 5.0, 300.0),
            "100+3:fuel 0.9": _run_frame(90.0, 150.0, 4.0, 280.0),        # plant: both down, RNN: both down
            "100+3:p_im +30": _run_frame(100.0, 180.0, 4.5, 300.0)}       # plant soot down, RNN soot up
    r = rnn_sign_agreement(_StubRNN(), _ZeroFNN(), None, excerpts=ex, levers=levers, runs=runs)
    assert r["n_pairs"] == 2 and r["fraction"] == 0.5 and not r["pass"]
    assert r["by_output"] == {"soot_pct": 0.5, "nox_ppm": 1.0}
    p = {row["lever"]: row for row in r["pairs"]}
    assert p["fuel 0.9"]["agree"] and not p["p_im +30"]["agree"]
    assert p["fuel 0.9"]["soot_pct"]["plant_change"] == pytest.approx(-1.0)
    assert p["fuel 0.9"]["soot_pct"]["rnn_change"] == pytest.approx(-1.0, rel=0.05)
    # fed the measured p_im (unchanged in these runs) the RNN sees no p_im lever: zero change, not the plant's sign
    m = rnn_sign_agreement(_StubRNN(), _ZeroFNN(), None, excerpts=ex, levers=levers, runs=runs, rnn_inputs="measured")
    assert m["by_output"]["soot_pct"] == 0.5
    # through the airpath lags from the measured 150 kPa, the p_im lever reaches the RNN slowly: a positive
    # soot change smaller than the set-point one (tau 0 s gives the set-point answer)
    lag = rnn_sign_agreement(_StubRNN(), _ZeroFNN(), None, excerpts=ex, levers=levers, runs=runs, rnn_inputs="lagged")
    rs = {row["lever"]: row["soot_pct"]["rnn_change"] for row in r["pairs"]}
    ls = {row["lever"]: row["soot_pct"]["rnn_change"] for row in lag["pairs"]}
    assert 0.0 < ls["p_im +30"] < 0.8 * rs["p_im +30"]
    z = rnn_sign_agreement(_StubRNN(), _ZeroFNN(), None, excerpts=ex, levers=levers, runs=runs, rnn_inputs="lagged",
                           lags_s=(0.0, 0.0))
    assert [row["soot_pct"]["rnn_change"] for row in z["pairs"]] == pytest.approx(
        [row["soot_pct"]["rnn_change"] for row in r["pairs"]], rel=0.05)
    with pytest.raises(ConfigurationError, match="no plant run"):
        rnn_sign_agreement(_StubRNN(), _ZeroFNN(), None, excerpts=((5.0, 3.0),), levers=levers, runs=runs)
    with pytest.raises(ConfigurationError, match="rnn_inputs"):
        rnn_sign_agreement(_StubRNN(), _ZeroFNN(), None, excerpts=ex, levers=levers, runs=runs, rnn_inputs="x")


class _MapAirpath:
    """Map feedforward only (a cheap stand-in airpath controller for the test)."""

    created = 0

    def __init__(self):
        from lmpc.engine.calibration import default_maps

        self.maps = default_maps()
        type(self).created += 1

    def reset(self, measurement, references, u0=None):
        return None

    def step(self, measurement, references):
        from lmpc.control.base import ControlStep

        e, v = (float(np.asarray(a).reshape(-1)[0]) for a in self.maps.actuators(references["n_e"], references["w_inj"]))
        return ControlStep(u=np.array([e, v]))


def test_rnn_sign_runs_use_the_given_airpath_and_hold_the_levers():
    from lmpc.studies.diagnostics import rnn_sign_runs

    _MapAirpath.created = 0
    levers = (("fuel 0.9", 0.0, 0.0, 0.9),)
    runs = rnn_sign_runs(_random_fnn(), _MapAirpath, excerpts=((600.0, 2.0),), levers=levers)
    assert set(runs) == {"600+2:map targets", "600+2:fuel 0.9"} and _MapAirpath.created == 2
    ref, cut = runs["600+2:map targets"], runs["600+2:fuel 0.9"]
    np.testing.assert_allclose(cut["fuel_factor"], 0.9)
    fuelled = ref["w_inj_trg_mg"].to_numpy() > 2.0
    assert np.all(cut["w_inj_mg"].to_numpy()[fuelled] < ref["w_inj_mg"].to_numpy()[fuelled])


def _random_fnn(seed=0):
    from lmpc.nn import FNN

    rng = np.random.default_rng(seed)
    sizes = (10, 8, 2)
    Ws = [rng.normal(0, 0.5, (b, a)) for a, b in zip(sizes[:-1], sizes[1:])]
    bs = [rng.normal(0, 0.1, b) + 0.5 for b in sizes[1:]]
    off = np.array([1400, -6, 120, 1000, 1300, 180, 220, 900, 40, 50], float)
    sc = np.array([400, 3, 60, 600, 400, 60, 80, 400, 30, 30], float)
    return FNN(Ws, bs, off, sc, np.zeros(2), np.array([300.0, 3.0]))
