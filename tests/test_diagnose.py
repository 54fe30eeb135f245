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
