"""``lmpc diagnose``: errors named, the table, and (slow) the quick run end to end."""

import json

import pytest

from lmpc.cli import main
from lmpc.errors import ConfigurationError
from lmpc.studies.diagnose import diagnose, format_diagnosis


def test_models_folder_without_manifests_is_named(tmp_path):
    with pytest.raises(ConfigurationError, match=r"fnn/manifest.json"):
        diagnose(models=tmp_path, quick=True)


def test_cli_bad_models_folder_is_one_line_exit_2(tmp_path, capsys):
    assert main(["diagnose", "--quick", "--models", str(tmp_path), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "--models" in err and "Traceback" not in err


def test_format_counts_passes_and_flags_failures():
    res = {"quick": False, "checks": [
        {"check": "a", "value": 0.4, "goal": "<= 0.5", "pass": True, "detail": ""},
        {"check": "b", "value": float("nan"), "goal": ">= 0.9", "pass": False, "detail": "no samples"}]}
    text = format_diagnosis(res)
    assert "1 of 2 checks pass" in text
    assert "| b | nan | >= 0.9 | NO |" in text and "(no samples)" in text


@pytest.mark.slow
def test_quick_diagnosis_has_the_issue_keys(tmp_path):
    out = tmp_path / "d.json"
    rc = main(["diagnose", "--quick", "--json", "--no-progress", "--out", str(out)])
    res = json.loads(out.read_text())
    assert rc == (0 if res["pass"] else 1)
    for key in ("fnn_sign_agreement", "rnn_sign_agreement", "settle_ratio_pim_median", "fnn_soot_ratio_by_lambda",
                "fnn_fuel_sign_agreement_rich"):
        assert key in res
    assert 0.0 <= res["fnn_sign_agreement"] <= 1.0
    assert len(res["checks"]) == 10
    # the measured limits (lmpc.studies.model_limits) next to the checks
    for key in ("fnn_noise_floor_mae", "fnn_mae_vs_truth", "fnn_sign_agreement_informative",
                "rnn_sign_agreement_informative", "fnn_rich_band_coverage"):
        assert key in res
    assert all(v >= 0 for v in res["fnn_noise_floor_mae"].values())
    assert set(res["fnn_noise_floor_mae"]) == set(res["fnn_mae_vs_truth"])
    si = res["fnn_sign_informative"]
    assert si["informative"]["n"] + si["below_resolution"]["n"] == res["fnn_grid"]["n"]
    assert len(res["rnn_sign_informative"]["entries"]) == 2 * res["rnn"]["n_pairs"]


def test_format_lists_the_measured_limits():
    res = {"quick": False, "checks": [{"check": "a", "value": 0.4, "goal": "<= 0.5", "pass": True, "detail": ""}],
           "fnn_noise_floor_mae": {"nox_ppm_transient": 4.47}, "fnn_mae_vs_truth": {"nox_ppm_transient": 22.1},
           "fnn_sign_informative": {"informative": {"n": 274, "agree": 245, "fraction": 0.894},
                                    "below_resolution": {"n": 93, "agree": 55, "fraction": 0.591}},
           "fnn_rich_band_coverage": {"lambda_max": 1.2, "training_rows": 449, "training_share": 0.0499,
                                      "steady_points_dropped": 74, "closed_loop_samples": 1500,
                                      "nn_distance_rich": 1.5, "nn_distance_lean": 0.2},
           "rnn_sign_informative": {"pairs_informative": {"n": 6, "agree": 5, "fraction": 5 / 6},
                                    "informative_odd": {"n": 16, "agree": 16, "fraction": 1.0},
                                    "failing": [{"lever": "p_im +30", "excerpt": [600.0, 100.0], "output": "soot_pct",
                                                 "plant_change": 0.05, "above_floor": 0.5}]}}
    text = format_diagnosis(res)
    assert "Limits measured (not goals):" in text
    assert "nox_ppm_transient 4.47 / 22.1" in text
    assert "0.894 (274 moves)" in text and "449 training rows" in text and "74 steady points" in text
    assert "5 of 6" in text and "(+/- alike): 16 of 16" in text and "p_im +30 @ 600 s soot_pct (plant 0.05, 0.5 x floor)" in text
    assert "Limits" not in format_diagnosis({"quick": True, "checks": res["checks"]})
