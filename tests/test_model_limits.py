"""The limits of the model goals (lmpc.studies.model_limits): known answers on synthetic tables and grids, the
generated data's noise floor on a tiny set, errors."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from lmpc.data.generate import NoiseModel
from lmpc.data.schema import FNN_INPUTS
from lmpc.engine.emissions import EM1
from lmpc.errors import ConfigurationError
from lmpc.studies.model_limits import (
    fnn_noise_floor,
    nn_distance,
    rich_band_coverage,
    rnn_sign_informative,
    sign_agreement_split,
)
from lmpc.training.fnn import FNNSplit


class LinearFNN:
    """predict(V) = [V @ a, V @ b]: the 'truth' of the synthetic table below, so its error against it is 0."""

    a = np.linspace(0.1, 1.0, len(FNN_INPUTS))
    b = np.linspace(0.01, 0.02, len(FNN_INPUTS))

    def predict(self, V):
        V = np.asarray(V, dtype=float)
        return np.column_stack([V @ self.a, V @ self.b])


def _table(n=40, seed=0):
    rng = np.random.default_rng(seed)
    V = rng.uniform(1.0, 2.0, (n, len(FNN_INPUTS)))
    df = pd.DataFrame(V, columns=list(FNN_INPUTS))
    df.insert(0, "time_s", np.arange(n, dtype=float))
    df.insert(1, "kind", ["transient"] * (n // 2) + ["steady"] * (n - n // 2))
    f = LinearFNN().predict(V)
    df["nox_ppm_true"], df["soot_pct_true"] = f[:, 0], f[:, 1]
    # recorded = truth + a known offset: +-3 ppm NOx, +-0.05 % soot (alternating signs)
    sgn = np.where(np.arange(n) % 2 == 0, 1.0, -1.0)
    df["nox_ppm"], df["soot_pct"] = f[:, 0] + 3.0 * sgn, f[:, 1] + 0.05 * sgn
    df["lambda_o"] = np.linspace(1.0, 3.0, n)
    idx = np.arange(n)
    test = np.r_[idx[15:20], idx[35:40]]
    split = FNNSplit(train=np.r_[idx[:12], idx[20:32]], val=np.r_[idx[12:15], idx[32:35]], test=test)
    return df, split


def test_noise_floor_known_answer_and_truth_error():
    df, split = _table()
    r = fnn_noise_floor(LinearFNN(), {"data": df, "split": split}, heldout=df.iloc[split.test])
    for kind in ("transient", "steady"):
        nox, soot = r["by_kind"][kind]["nox_ppm"], r["by_kind"][kind]["soot_pct"]
        assert nox["noise_floor_mae"] == pytest.approx(3.0) and soot["noise_floor_mae"] == pytest.approx(0.05)
        assert nox["fnn_mae_vs_truth"] == pytest.approx(0.0, abs=1e-9)       # the model is the truth
        assert nox["fnn_mae"] == pytest.approx(3.0)                          # so it is scored at the floor
        assert nox["floor_below_paper"] is True                              # 3 ppm < the paper's MAE
        assert r["rows"][kind] == 5
        cov = r["coverage"][kind]
        assert cov["fnn_mae_val"]["nox_ppm"] == pytest.approx(3.0)
        assert cov["nn_distance_median"]["test"] > 0
    assert r["heldout_max_abs_diff"] == 0.0
    shifted = df.iloc[split.test].copy()
    shifted["nox_ppm"] += 1.0
    assert fnn_noise_floor(LinearFNN(), {"data": df, "split": split}, heldout=shifted,
                           coverage=False)["heldout_max_abs_diff"] == pytest.approx(1.0)
    with pytest.raises(ConfigurationError, match="nox_ppm_true"):
        fnn_noise_floor(LinearFNN(), {"data": df.drop(columns=["nox_ppm_true"]), "split": split})


def test_noise_floor_on_generated_data_without_and_with_noise():
    """A tiny generated set: steady points without noise are the truth; the transient floor is the alignment's."""
    from lmpc.data.generate import DynoConfig, SteadyConfig, TransientConfig
    from lmpc.studies.model_limits import training_data
    from lmpc.training.fnn import FNNTrainConfig

    fc = FNNTrainConfig(test_fraction=0.3, val_fraction=0.2)
    small = DynoConfig.tiny(steady=SteadyConfig(n_points=12, smoke_candidates=1), transient=TransientConfig(duration_s=20.0))
    data = training_data(small, fc, clean=True)
    r = fnn_noise_floor(LinearFNN(), data)
    for kind in ("transient", "steady"):
        for o in ("nox_ppm", "soot_pct"):
            row = r["by_kind"][kind][o]
            assert row["noise_floor_mae"] > 0.0
            assert row["fnn_input_noise_mae"] > 0.0                   # noisy and clean inputs differ
            assert np.isfinite(row["fnn_mae_vs_truth_clean_inputs"])
    # the same states without noise: the steady targets are the truth; the transient ones keep the alignment's
    # residual, smaller than with noise, and the aligned channel beats the raw analyser
    assert r["by_kind"]["steady"]["nox_ppm"]["alignment_residual_mae"] == 0.0
    tr = r["by_kind"]["transient"]["nox_ppm"]
    assert 0.0 < tr["alignment_residual_mae"] < tr["noise_floor_mae"] < tr["raw_analyser_mae"]
    assert r["rows"]["transient"] == round(0.3 * 201)


def _grid(em1, fnn):
    em1, fnn = np.asarray(em1, dtype=float), np.asarray(fnn, dtype=float)
    flat = np.full(em1.shape, 1.0)
    return {"tol_nox_ppm": 1.0, "tol_soot_pct": 0.02,
            "grid": [{"em1_nox_ppm": em1.tolist(), "fnn_nox_ppm": fnn.tolist(),
                      "em1_soot_pct": flat.tolist(), "fnn_soot_pct": flat.tolist()}]}


def test_sign_split_known_answer():
    # EGR moves (axis 0): +100 and +101 ppm (agree); VGT moves: +1 (not counted, tol 1), +2 ppm at 200 ppm
    # (counted; resolution 2 * sqrt(2.5^2 + 2.515^2) = 7.09 ppm > 2) where the FNN falls: a miss below resolution
    em1 = [[100.0, 101.0], [200.0, 202.0]]
    fnn = [[100.0, 101.0], [200.0, 199.0]]
    r = sign_agreement_split(_grid(em1, fnn))
    assert r["all"] == {"n": 3, "agree": 2, "fraction": pytest.approx(2 / 3)}
    assert r["informative"]["n"] == 2 and r["informative"]["fraction"] == 1.0
    assert r["below_resolution"] == {"n": 1, "agree": 0, "fraction": 0.0}
    assert r["disagreements"] == 1 and r["disagreements_below_resolution"] == 1
    assert r["by_move"]["vgt_nox"]["median_abs_em1_change_disagreeing"] == pytest.approx(2.0)
    assert r["by_move"]["egr_soot"]["all"]["n"] == 0                 # a flat response counts nothing
    assert "informative_disagreements_below_model_mae" not in r
    m = sign_agreement_split(_grid(em1, [[100.0, 101.0], [99.0, 202.0]]), model_mae={"nox_ppm": 150.0})
    assert m["informative"] == {"n": 2, "agree": 1, "fraction": 0.5}   # the +100 ppm EGR move is missed,
    assert m["informative_disagreements_below_model_mae"] == 1         # and it is below a 150-ppm model error
    assert sign_agreement_split(_grid(em1, [[100.0, 101.0], [99.0, 202.0]]),
                                model_mae={"nox_ppm": 50.0})["informative_disagreements_below_model_mae"] == 0
    # without noise every counted move is resolved
    q = sign_agreement_split(_grid(em1, fnn), noise=NoiseModel(enabled=False))
    assert q["informative"]["n"] == 3 and q["below_resolution"]["n"] == 0
    # a tighter k (0.2) makes the 2-ppm move informative
    assert sign_agreement_split(_grid(em1, fnn), k=0.2)["informative"] == {"n": 3, "agree": 2,
                                                                           "fraction": pytest.approx(2 / 3)}
    with pytest.raises(ConfigurationError, match="details=True"):
        sign_agreement_split({"fraction": 0.5})
    with pytest.raises(ConfigurationError, match="k must be"):
        sign_agreement_split(_grid(em1, fnn), k=-1.0)


def test_sign_split_on_the_real_grid_counts_the_same_moves():
    from lmpc.studies.diagnostics import fnn_sign_agreement

    class Scaled:
        def __init__(self):
            self.em1 = EM1()

        def __call__(self, s):
            e = self.em1(s)
            return {"nox_ppm": 0.5 * e["nox_ppm"], "soot_pct": -e["soot_pct"]}     # NOx right, soot inverted

    g = fnn_sign_agreement(Scaled(), points=((1200.0, 100.0),), egr_offsets=(-10.0, 0.0), vgt_offsets=(0.0, 10.0),
                           details=True)
    r = sign_agreement_split(g)
    assert r["all"]["n"] == g["n"] and r["all"]["agree"] == round(g["fraction"] * g["n"])
    assert r["informative"]["n"] + r["below_resolution"]["n"] == g["n"]
    for key in ("egr_nox", "vgt_nox"):
        assert r["by_move"][key]["all"]["fraction"] in (1.0, pytest.approx(float("nan"), nan_ok=True))
    for key in ("egr_soot", "vgt_soot"):
        assert r["by_move"][key]["all"]["agree"] == 0


def test_rnn_sign_informative_known_answer():
    def pair(lever, d_soot, r_soot, d_nox, r_nox):
        return {"excerpt": [600.0, 100.0], "lever": lever,
                "soot_pct": {"plant_change": d_soot, "rnn_change": r_soot, "agree": np.sign(d_soot) == np.sign(r_soot)},
                "nox_ppm": {"plant_change": d_nox, "rnn_change": r_nox, "agree": np.sign(d_nox) == np.sign(r_nox)},
                "agree": bool(np.sign(d_soot) == np.sign(r_soot) and np.sign(d_nox) == np.sign(r_nox))}

    res = {"pairs": [pair("fuel 0.9", -1.0, -0.5, -20.0, -10.0),     # both informative, agree
                     pair("p_im +30", 0.05, -0.3, 2.0, -5.0),        # both below the floor, disagree
                     pair("chi +0.1", -0.5, 0.6, 30.0, 12.0)]}       # soot informative and wrong
    r = rnn_sign_informative(res, {"soot_pct": 0.1, "nox_ppm": 4.0}, model_error={"nox_ppm": 20.0})
    assert r["n_pairs"] == 3 and len(r["entries"]) == 6
    assert r["informative"] == {"n": 4, "agree": 3, "fraction": 0.75}
    assert r["pairs_informative"] == {"n": 2, "agree": 1, "fraction": 0.5}
    assert [(e["lever"], e["output"]) for e in r["failing"]] == [("p_im +30", "soot_pct"), ("p_im +30", "nox_ppm"),
                                                                 ("chi +0.1", "soot_pct")]
    assert r["failing"][0]["above_floor"] == pytest.approx(0.5) and not r["failing"][0]["informative"]
    assert r["entries"][1]["above_model_error"] == pytest.approx(1.0)
    assert all(e["even_response"] is None for e in r["entries"])          # no +/- couples here
    assert r["failing_below_floor"] == 2 and r["failing_even_response"] == 0
    assert r["informative_odd"] == r["informative"]
    # a +/- couple whose plant soot falls for both directions: an even response
    even = {"pairs": [pair("p_im +30", -1.0, -0.5, 20.0, 10.0), pair("p_im -30", -0.6, 0.7, -25.0, -9.0)]}
    q = rnn_sign_informative(even, {"soot_pct": 0.1, "nox_ppm": 4.0})
    flags = {(e["lever"], e["output"]): e["even_response"] for e in q["entries"]}
    assert flags == {("p_im +30", "soot_pct"): True, ("p_im -30", "soot_pct"): True,
                     ("p_im +30", "nox_ppm"): False, ("p_im -30", "nox_ppm"): False}
    assert q["failing_even_response"] == 1 and q["informative_odd"] == {"n": 2, "agree": 2, "fraction": 1.0}
    with pytest.raises(ConfigurationError, match="positive value"):
        rnn_sign_informative(res, {"soot_pct": 0.1})
    with pytest.raises(ConfigurationError, match="pairs"):
        rnn_sign_informative({}, {"soot_pct": 0.1, "nox_ppm": 4.0})


def test_nn_distance():
    ref = np.array([[0.0, 0.0], [3.0, 4.0]])
    np.testing.assert_allclose(nn_distance(ref, np.array([[0.0, 1.0], [3.0, 4.0]])), [1.0, 0.0])
    np.testing.assert_allclose(nn_distance(ref, ref, exclude_self=True), [5.0, 5.0])
    with pytest.raises(ConfigurationError, match="same columns"):
        nn_distance(ref, np.zeros((2, 3)))


@pytest.fixture(scope="module")
def states():
    """Steady states from lean to rich at 800 rpm (fuel raised at EGR 90 %, VGT open), as plant signals."""
    from lmpc.engine.steady import steady_state

    sig: dict = {}
    prev = None
    for w in (60.0, 120.0, 170.0, 200.0, 230.0):
        ss = steady_state(800.0, w, 90.0, 100.0, x0=prev)
        prev = ss.x
        for k, v in ss.outputs.items():
            sig.setdefault(k, []).append(float(v))
    return {k: np.asarray(v) for k, v in sig.items()}


def _training_from(sig, rows):
    from lmpc.engine.hifi import evaluate_head, fnn_input_matrix

    V = fnn_input_matrix(sig)[rows]
    df = pd.DataFrame(V, columns=list(FNN_INPUTS))
    df["kind"] = "transient"
    df["soot_pct"] = np.clip(evaluate_head(EM1(), sig)["soot_pct"][rows], 0, None)
    df["lambda_o"] = sig["lambda_O"][rows]
    idx = np.arange(len(rows))
    return {"data": df, "split": FNNSplit(train=idx, val=idx[:0], test=idx[:0])}


def test_rich_band_coverage_counts_and_distances(states):
    lam = states["lambda_O"]
    rich = np.flatnonzero(lam < 1.2)
    assert 0 < rich.size < lam.size
    full = rich_band_coverage(_training_from(states, np.arange(lam.size)), signals=states)
    assert full["training"]["rows"] == rich.size and full["training"]["by_kind"]["transient"] == rich.size
    cl = full["closed_loop"]
    assert cl["rich_samples"] == rich.size and cl["share"] == pytest.approx(rich.size / lam.size)
    assert cl["nn_distance_median"]["rich"] == 0.0 and cl["nn_distance_median"]["rich_to_rich_training"] == 0.0
    assert set(cl["nearest_rich_training_offset"]) == set(FNN_INPUTS)
    assert max(cl["nearest_rich_training_offset"].values()) == 0.0
    assert cl["em1_soot_mean"] == pytest.approx(float(np.mean(np.clip(EM1()(states)["soot_pct"], 0, None)[rich])))
    withf = rich_band_coverage(_training_from(states, np.arange(lam.size)), signals=states, fnn=EM1())
    assert withf["closed_loop"]["fnn_em1_ratio_by_distance"]["all"]["ratio"] == pytest.approx(1.0)   # EM-1 as model
    lean_only = rich_band_coverage(_training_from(states, np.flatnonzero(lam >= 1.2)), signals=states)
    assert lean_only["training"]["rows"] == 0
    assert lean_only["closed_loop"]["nn_distance_median"]["rich"] > 0.0
    assert np.isnan(lean_only["closed_loop"]["nn_distance_median"]["rich_to_rich_training"])
    with pytest.raises(ConfigurationError, match="lambda_max"):
        rich_band_coverage(_training_from(states, np.arange(lam.size)), lambda_max=0.0)


def test_rich_band_coverage_merge_rule_and_fit():
    df, split = _table()
    steady = pd.DataFrame({"lambda_o": [1.1, 1.15, 1.5, 1.0], "soot_pct": [30.0, 10.0, 50.0, 25.0]})
    r = rich_band_coverage({"data": df, "split": split, "steady": steady, "soot_max_steady": 20.0}, fnn=LinearFNN())
    assert r["steady_set"] == {"rich_points": 3, "dropped_by_merge_rule": 2, "kept": 1, "soot_max_steady": 20.0,
                               "soot_mean_rich": pytest.approx(65.0 / 3)}
    n_rich = int(np.sum(df["lambda_o"].to_numpy()[split.train] < 1.2))
    assert r["training"]["rows"] == n_rich > 0
    assert r["fnn_fit"]["soot_mae"] == pytest.approx(0.05)


def _tiny_sets():
    from lmpc.data.generate import DynoConfig, SteadyConfig, TransientConfig
    from lmpc.training.fnn import FNNTrainConfig

    dyno = DynoConfig.tiny(steady=SteadyConfig(n_points=12, smoke_candidates=1), transient=TransientConfig(duration_s=20.0))
    fc = FNNTrainConfig.tiny(test_fraction=0.3, val_fraction=0.2, grid=False, momentum=0.9, lr=0.01, epochs=12,
                             lr_step_epochs=4)
    return dyno, fc


def test_train_fnn_keeps_a_given_split_and_checks_it():
    from dataclasses import replace

    from lmpc.studies.model_limits import training_data
    from lmpc.training.fnn import train_fnn

    dyno, fc = _tiny_sets()
    data = training_data(dyno, fc)
    df, sp = data["data"], data["split"]
    own = train_fnn(df, fc)
    given = train_fnn(df, fc, split=sp)           # the seeded split itself: the same training, bit for bit
    assert given.metrics == own.metrics
    # a split without its last training row trains another network on the same test rows
    fewer = train_fnn(df, fc, split=replace(sp, train=sp.train[:-1]))
    assert fewer.split.train.size == sp.train.size - 1 and np.array_equal(fewer.split.test, sp.test)
    assert fewer.metrics["fnn_mae_nox_ppm_transient"] != own.metrics["fnn_mae_nox_ppm_transient"]
    # rows above the steady soot limit leave the table and the split alike
    high = df.copy()
    j = int(sp.train[df["kind"].to_numpy()[sp.train] == "steady"][0])
    high.loc[j, "soot_pct"] = 50.0
    cut = train_fnn(high, fc, split=sp)
    assert len(cut.data) == len(df) - 1 and cut.split.train.size == sp.train.size - 1
    assert np.array_equal(cut.data.iloc[cut.split.test]["time_s"].to_numpy(), df.iloc[sp.test]["time_s"].to_numpy())
    with pytest.raises(ConfigurationError, match=r"split\.val must be a 1-D array of row indices in \[0, "):
        train_fnn(df, fc, split=replace(sp, val=np.array([len(df)])))
    with pytest.raises(ConfigurationError, match=r"split\.train is empty"):
        train_fnn(df, fc, split=replace(sp, train=np.array([], dtype=int)))


def test_fnn_learning_curve_adds_data_and_keeps_the_test_rows():
    from dataclasses import replace

    from lmpc.studies.model_limits import fnn_learning_curve, training_data
    from lmpc.training.fnn import train_fnn

    dyno, fc = _tiny_sets()
    data = training_data(dyno, fc)
    r = fnn_learning_curve((1, 2), data=data, dyno=dyno, fnn_config=fc, sign=False, progress=False)
    p0, p1, p2 = r["points"]
    assert [p["extra_seeds"] for p in r["points"]] == [[], [1], [1, 2]]
    assert p0["train_rows"] == data["split"].train.size < p1["train_rows"] < p2["train_rows"]
    # the same gradient samples at every point: epochs scale with 1 / training rows
    for p in (p1, p2):
        assert p["epochs"] == round(fc.epochs * p0["train_rows"] / p["train_rows"])
    # one input scale for all points: more training rows can only bring the test rows closer
    for kind in ("transient", "steady"):
        assert p2["coverage"][kind] <= p1["coverage"][kind] <= p0["coverage"][kind]
    # point 0 is the base data's own training with these hyper-parameters
    own = train_fnn(data["data"], replace(fc, grid=False))
    assert p0["mae"]["fnn_mae_nox_ppm_transient"] == own.metrics["fnn_mae_nox_ppm_transient"]
    assert (r["momentum"], r["lr"]) == (0.9, 0.01) and r["paper"]["fnn_mae_nox_ppm_transient"] == 14.67
    with pytest.raises(ConfigurationError, match="extra_seeds must be distinct and differ from the base data's seed 0"):
        fnn_learning_curve((0,), data=data, dyno=dyno, fnn_config=fc, sign=False, progress=False)


def test_fnn_learning_curve_takes_the_hyper_parameters_of_an_fnn():
    from lmpc.studies.model_limits import fnn_learning_curve, training_data

    dyno, fc = _tiny_sets()
    data = training_data(dyno, fc)

    class Chosen:
        info = {"training": {"config": {"chosen_momentum": 0.7, "chosen_lr": 0.03}}}

    r = fnn_learning_curve((), data=data, dyno=dyno, fnn_config=fc, fnn=Chosen(), sign=False, progress=False)
    assert (r["momentum"], r["lr"]) == (0.7, 0.03) and len(r["points"]) == 1
    Chosen.info = {}
    with pytest.raises(ConfigurationError, match="chosen_momentum"):
        fnn_learning_curve((), data=data, dyno=dyno, fnn_config=fc, fnn=Chosen(), sign=False, progress=False)


def test_study_fnn_data_cli_writes_its_json_and_figure(tmp_path, capsys):
    import json

    from lmpc.cli import main

    out = tmp_path / "lc"
    assert main(["study", "fnn-data", "--tiny", "--extra-seeds", "1", "--no-sign", "--no-progress", "--json",
                 "--out", str(out)]) == 0
    res = json.loads(capsys.readouterr().out)
    assert json.loads((out / "fnn_data.json").read_text())["points"] == res["points"]
    assert (out / "fnn_data.png").stat().st_size > 0
    a, b = res["points"]
    assert a["train_rows"] < b["train_rows"] and "sign_agreement" not in a
    assert all(np.isfinite(v) for p in res["points"] for v in p["mae"].values())
    assert main(["study", "fnn-data", "--models", str(tmp_path / "none"), "--out", str(out)]) == 2
    assert "none: no fnn/manifest.json there" in capsys.readouterr().err
