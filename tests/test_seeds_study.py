"""``lmpc study seeds``: the seeds table from hand-made numbers, the models override, a tiny end-to-end run."""

from __future__ import annotations

import copy
import json
import os
from pathlib import Path

import pytest

from lmpc.errors import ConfigurationError
from lmpc.studies import seeds as S


def _m(nox, peak, share, fuel):
    return {"metrics": {"cum_nox_g": nox, "peak_nox_ppm": 500.0, "avg_soot_pct": 3.0, "peak_soot_pct": peak,
                        "soot_above_limit_pct": share, "fuel_g": fuel, "duration_s": 10.0, "soot_limit_pct": 10.0}}


def _tables():
    runs = {
        "case-study/baseline": _m(100.0, 20.0, 5.0, 50.0),
        "case-study/A": _m(98.0, 19.0, 4.0, 50.1),
        "case-study/B": _m(94.0, 19.5, 4.0, 49.9),
        "case-study/C": _m(97.0, 25.0, 6.0, 50.0),      # C raises soot on the case study: not required there
        "case-study/D": _m(93.0, 21.0, 5.0, 50.0),
        "whtc/baseline": _m(200.0, 50.0, 5.0, 100.0),
        "whtc/A": _m(196.0, 48.0, 4.5, 100.5),
        "whtc/B": _m(176.0, 47.0, 4.0, 99.5),
        "whtc/C": _m(198.0, 45.0, 4.6, 100.2),           # peak cut, R not cut
        "whtc/D": _m(180.0, 46.0, 3.0, 101.5),           # peak and R cut, fuel +1.5 %
    }
    return {"soot_limit_pct": 10.0, "variant": "rti", "solver": "osqp", "quick": False, "runs": runs}


def test_seed_row_numbers_and_directions_from_a_hand_made_table():
    row = S.seed_row(_tables(), label="x")
    assert row["cycles"] == ["case-study", "whtc"]
    for c in ("case-study", "whtc"):
        assert row["nox_change_pct"][c]["baseline"] == 0.0 and row["fuel_change_pct"][c]["baseline"] == 0.0
    w = row["nox_change_pct"]["whtc"]
    assert [w[s] for s in "ABCD"] == pytest.approx([-2.0, -12.0, -1.0, -10.0])
    assert row["fuel_change_pct"]["whtc"]["D"] == pytest.approx(1.5)
    assert row["peak_soot_pct"]["whtc"] == {"baseline": 50.0, "A": 48.0, "B": 47.0, "C": 45.0, "D": 46.0}
    assert row["soot_above_limit_pct"]["whtc"]["C"] == 4.6
    d = row["directions"]["whtc"]
    assert d == {"C_cuts_peak_soot_vs_A": True, "C_cuts_R_vs_A": False, "D_cuts_peak_soot_vs_B": True,
                 "D_cuts_R_vs_B": True, "B_cuts_nox_more_than_A": True, "fuel_within_1pct": False}
    cs = row["directions"]["case-study"]
    assert cs["C_cuts_peak_soot_vs_A"] is False and cs["B_cuts_nox_more_than_A"] is True and cs["fuel_within_1pct"]
    assert row["directions_hold"] is False
    assert row["goals"] == {"B_nox_le_minus_10pct": True}
    # C's R below A's and D's fuel inside the band: every required direction holds (case-study soot is not one)
    t = _tables()
    t["runs"]["whtc/C"] = _m(198.0, 45.0, 4.4, 100.2)
    t["runs"]["whtc/D"] = _m(180.0, 46.0, 3.0, 100.9)
    ok = S.seed_row(t, label="y")
    assert all(ok["directions"]["whtc"].values()) and ok["directions_hold"] is True
    # equal peaks are not a cut; B above A on the case study breaks the direction
    t2 = copy.deepcopy(t)
    t2["runs"]["whtc/C"]["metrics"]["peak_soot_pct"] = 48.0
    t2["runs"]["case-study/B"]["metrics"]["cum_nox_g"] = 99.0
    r2 = S.seed_row(t2, label="z")
    assert r2["directions"]["whtc"]["C_cuts_peak_soot_vs_A"] is False
    assert r2["directions"]["case-study"]["B_cuts_nox_more_than_A"] is False and r2["directions_hold"] is False
    # summary across the rows
    s = S.summarize([row, ok, r2])
    assert s["labels"] == ["x", "y", "z"] and s["directions_hold_all"] is False
    assert s["directions"]["whtc"]["C_cuts_R_vs_A"] == {"holds_for": ["y", "z"], "all": False}
    assert s["directions"]["whtc"]["D_cuts_R_vs_B"]["all"] is True
    assert s["B_nox_le_minus_10pct_all"] is True
    text = S.format_seeds({"rows": [row, ok], "summary": S.summarize([row, ok])})
    assert "| x | 10.00 | whtc | -2.00/-12.00/-1.00/-10.00 | 1.50 |" in text


def test_seed_row_zero_baseline_and_missing_runs():
    t = _tables()
    t["runs"]["whtc/baseline"]["metrics"]["cum_nox_g"] = 0.0
    t["runs"]["whtc/A"]["metrics"]["fuel_g"] = float("nan")
    row = S.seed_row(t, label="x")
    assert row["nox_change_pct"]["whtc"]["B"] is None and row["goals"]["B_nox_le_minus_10pct"] is None
    assert row["directions"]["whtc"]["B_cuts_nox_more_than_A"] is False
    assert row["fuel_change_pct"]["whtc"]["A"] is None and row["directions"]["whtc"]["fuel_within_1pct"] is False
    json.dumps(row, allow_nan=False)                     # no NaN reaches the JSON
    del t["runs"]["whtc/C"]
    with pytest.raises(ConfigurationError, match="whtc/C"):
        S.seed_row(t, label="x", where="my/tables.json")
    t = _tables()
    del t["runs"]["whtc/B"]["metrics"]["fuel_g"]
    with pytest.raises(ConfigurationError, match="'fuel_g' missing"):
        S.seed_row(t, label="x")
    with pytest.raises(ConfigurationError, match="'runs'"):
        S.seed_row({"soot_limit_pct": 1.0}, label="x")


def test_collect_from_finished_folders(tmp_path):
    for name in ("a", "b"):
        (tmp_path / name).mkdir()
        (tmp_path / name / "tables.json").write_text(json.dumps(_tables()))
    (tmp_path / "b" / "seed.json").write_text(json.dumps({"label": "seed-7", "models": "m7"}))
    res = S.collect([tmp_path / "a", tmp_path / "b"], tmp_path / "out")
    assert [r["label"] for r in res["rows"]] == ["a", "seed-7"] and res["rows"][1]["models"] == "m7"
    assert json.loads((tmp_path / "out" / "seeds.json").read_text())["summary"]["n"] == 2
    assert [r["label"] for r in S.collect([tmp_path / "a", tmp_path / "b"], labels=["s0", "s1"])["rows"]] == ["s0", "s1"]
    with pytest.raises(ConfigurationError, match="unique"):
        S.collect([tmp_path / "a", tmp_path / "a"])
    with pytest.raises(ConfigurationError, match="no tables.json"):
        S.collect([tmp_path])
    with pytest.raises(ConfigurationError, match="expected 2 labels"):
        S.collect([tmp_path / "a", tmp_path / "b"], labels=["x"])


def _fake_set(root: Path, seed: int) -> Path:
    for name in ("fnn", "rnn"):
        (root / name).mkdir(parents=True)
        (root / name / "manifest.json").write_text(json.dumps({"kind": name, "seed": seed}))
    (root / "pipeline.json").write_text(json.dumps({"config": {"seed": seed}}))
    return root


def test_models_home_points_lmpc_home_at_the_set_and_restores_it(tmp_path, monkeypatch):
    from lmpc.nn.artifact import default_model_dir

    user = tmp_path / "home"
    (user / "cycles").mkdir(parents=True)
    monkeypatch.setenv("LMPC_HOME", str(user))
    m = _fake_set(tmp_path / "s3", 3)
    with S.models_home(m) as src:
        assert src == m.resolve()
        assert default_model_dir("fnn").resolve() == (m / "fnn").resolve()
        assert (Path(os.environ["LMPC_HOME"]) / "cycles").resolve() == (user / "cycles").resolve()
    assert os.environ["LMPC_HOME"] == str(user)
    with pytest.raises(ConfigurationError, match="no rnn/manifest.json"):
        (tmp_path / "bad" / "fnn").mkdir(parents=True)
        (tmp_path / "bad" / "fnn" / "manifest.json").write_text("{}")
        with S.models_home(tmp_path / "bad"):
            pass


def test_run_seeds_hands_each_set_to_reproduce(tmp_path, monkeypatch):
    """run_seeds: each set's FNN/RNN (loaded under its LMPC_HOME) reach reproduce; rows and seeds.json written."""
    import lmpc.sim.compose as compose
    import lmpc.studies.reproduce as R
    from lmpc.nn.artifact import default_model_dir

    seen = []

    class Head:
        def __init__(self, head="fnn"):
            self.src = default_model_dir("fnn").resolve()

    def fake_reproduce(out_dir, **kw):
        seen.append({"out": Path(out_dir), "head": kw["emission_head"].src, "model": kw["model"],
                     "home_models": default_model_dir("rnn").resolve(), "cycles": kw["cycles"],
                     "variant": kw["variant"], "airpath": kw["airpath_options"]})
        Path(out_dir).mkdir(parents=True, exist_ok=True)
        (Path(out_dir) / "tables.json").write_text(json.dumps(_tables()))
        return R.StudyResult(runs={}, soot_limit_pct=10.0, cycles=["case-study", "whtc"])

    monkeypatch.setattr(R, "reproduce", fake_reproduce)
    monkeypatch.setattr(compose, "EmissionHead", Head)
    monkeypatch.setattr(compose, "default_rnn", lambda: default_model_dir("rnn").resolve())
    monkeypatch.delenv("LMPC_HOME", raising=False)
    sets = [_fake_set(tmp_path / "s1", 1), _fake_set(tmp_path / "s2", 2)]
    res = S.run_seeds(sets, tmp_path / "out", variant="lti")
    assert [s["out"].name for s in seen] == ["seed-1", "seed-2"]
    for s, m in zip(seen, sets):
        assert s["head"] == (m / "fnn").resolve() and s["model"] == (m / "rnn").resolve() == s["home_models"]
        assert s["cycles"] == ["case-study", "whtc"] and s["variant"] == "lti" and s["airpath"]["variant"] == "qp"
    assert "LMPC_HOME" not in os.environ
    out = json.loads((tmp_path / "out" / "seeds.json").read_text())
    assert [r["label"] for r in out["rows"]] == ["seed-1", "seed-2"] == res["summary"]["labels"]
    assert out["rows"][0]["directions"] == S.seed_row(_tables(), label="q")["directions"]
    assert json.loads((tmp_path / "out" / "seed-2" / "seed.json").read_text())["models"] == str(sets[1])
    with pytest.raises(ConfigurationError, match="'emission_head' is set by the study"):
        S.run_seeds(sets, tmp_path / "o2", emission_head="em1")
    with pytest.raises(ConfigurationError, match="no fnn/manifest.json"):
        S.run_seeds([tmp_path], tmp_path / "o3")


@pytest.fixture(scope="module")
def tiny_set(tmp_path_factory):
    from lmpc.data.generate import RNNDataConfig
    from lmpc.studies.pipeline import PipelineConfig, run_pipeline

    out = tmp_path_factory.mktemp("seedset")
    cfg = PipelineConfig.tiny(seed=4, rnn_data=RNNDataConfig.tiny(max_duration_s=40.0, extra_duration_s=30.0),
                              figures=False)
    return run_pipeline(cfg, out / "models", data_dir=out / "data").out


def test_tiny_set_end_to_end_through_the_cli(tiny_set, tmp_path):
    """The real loop with a tiny trained set on 2-s excerpts: keys, baseline rows 0 %, limit from this set."""
    from lmpc.cli import main

    out = tmp_path / "seeds"
    rc = main(["study", "seeds", "--models", str(tiny_set), "--out", str(out), "--t-start", "1250", "--duration", "2",
               "--case-study-duration", "2", "--no-progress"])
    assert rc == 0
    res = json.loads((out / "seeds.json").read_text())
    (row,) = res["rows"]
    assert row["label"] == "seed-4" and row["models"] == str(tiny_set)
    tables = json.loads((out / "seed-4" / "tables.json").read_text())
    assert row["soot_limit_pct"] == pytest.approx(tables["soot_limit_pct"])
    for key in ("nox_change_pct", "fuel_change_pct", "peak_soot_pct", "soot_above_limit_pct"):
        assert set(row[key]) == {"case-study", "whtc"}
        assert set(row[key]["whtc"]) == {"baseline", "A", "B", "C", "D"}
    for c in ("case-study", "whtc"):
        assert row["nox_change_pct"][c]["baseline"] == 0.0 and row["fuel_change_pct"][c]["baseline"] == 0.0
        b = tables["runs"][f"{c}/B"]["metrics"]["cum_nox_g"]
        a0 = tables["runs"][f"{c}/baseline"]["metrics"]["cum_nox_g"]
        # a zero baseline (the tiny FNN gives 0 ppm on some excerpts) has no relative change
        assert row["nox_change_pct"][c]["B"] == (pytest.approx(100 * (b - a0) / a0) if a0 else None)
    assert tables["runs"]["whtc/baseline"]["metrics"]["cum_nox_g"] > 0
    assert row["directions"] == S.directions(row)
    from lmpc.io import sha256_file

    assert row["manifest_sha256"]["fnn"] == sha256_file(tiny_set / "fnn" / "manifest.json")
    again = S.collect([out / "seed-4"])
    assert again["rows"][0]["directions"] == row["directions"] and again["rows"][0]["label"] == "seed-4"
