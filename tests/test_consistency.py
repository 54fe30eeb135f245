"""Issue 15: inconsistent settings and bad values are refused at build time with a clear message."""

from __future__ import annotations

import json
import shutil
import warnings

import numpy as np
import pytest

from lmpc.errors import ConfigurationError, DataError, ModelLoadError
from lmpc.nn.artifact import arrays_sha256, default_model_dir, load_fnn, load_rnn


def _copy_model(tmp_path, name):
    d = tmp_path / name
    shutil.copytree(default_model_dir(name), d)
    return d


def _rewrite(d, change_arrays=None, change_manifest=None):
    """Change arrays and/or the manifest of a model copy and re-sign it (a consistent-looking artifact)."""
    man = json.loads((d / "manifest.json").read_text())
    wfile = d / man["weights"]["file"]
    with np.load(wfile) as z:
        arrays = {k: np.array(z[k]) for k in z.files}
    if change_arrays:
        change_arrays(arrays)
        np.savez(wfile, **arrays)
        man["weights"]["sha256"] = arrays_sha256(arrays)
        for k in man.get("normalization", {}):
            man["normalization"][k] = arrays[k].tolist()
    if change_manifest:
        change_manifest(man)
    (d / "manifest.json").write_text(json.dumps(man, allow_nan=True))


def test_nan_fnn_weights_are_refused_naming_the_array(tmp_path):
    d = _copy_model(tmp_path, "fnn")
    _rewrite(d, change_arrays=lambda a: a["W2"].__setitem__((0, 0), np.nan))
    with pytest.raises(ModelLoadError, match=r"array 'W2' holds 1 non-finite"):
        load_fnn(d)


def test_zero_fnn_scale_is_refused(tmp_path):
    d = _copy_model(tmp_path, "fnn")
    _rewrite(d, change_arrays=lambda a: a["in_scale"].__setitem__(0, 0.0))
    with pytest.raises(ModelLoadError, match=r"'in_scale'.*zero scale"):
        load_fnn(d)


def test_rnn_manifest_with_another_sample_time_is_refused(tmp_path):
    d = _copy_model(tmp_path, "rnn")
    _rewrite(d, change_manifest=lambda m: m.__setitem__("sample_time_s", 0.05))
    with pytest.raises(ModelLoadError, match=r"sample_time_s' = 0.05 s differs .*'training.config.dt' = 0.1"):
        load_rnn(d)
    assert load_rnn(default_model_dir("rnn")).dt == 0.1


def test_empc_dt_must_match_the_models_sample_time():
    from lmpc.control.empc import EconomicMPC
    from test_empc import FlatMaps, toy_rnn

    with pytest.raises(ConfigurationError, match=r"EMPC dt = 0.05 s differs from the model's sample time 0.1 s"):
        EconomicMPC(toy_rnn(), FlatMaps(), dt=0.05)


def test_horizon_against_the_real_time_budget_warns_with_the_estimate():
    from lmpc.control.empc import EMPCConfig, warn_horizon_budget

    with pytest.warns(RuntimeWarning, match=r"N = 100000 \(rti\): estimated 1.6e\+03 ms per step"):
        est = warn_horizon_budget(EMPCConfig(N=100000))
    assert est == pytest.approx(1.6)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert warn_horizon_budget(EMPCConfig(N=10)) < 0.05


def test_ipopt_options_are_checked():
    from lmpc.control.empc import EMPCConfig

    with pytest.raises(ConfigurationError, match=r"unknown ipopt_options \['bogus'\]"):
        EMPCConfig(variant="ipopt", ipopt_options={"bogus": 1})


def test_unknown_ipopt_option_is_a_configuration_error_not_a_runtime_error():
    from lmpc.control.empc import build_empc_ocp, EMPCConfig
    from lmpc.nmpc import NMPC
    from test_empc import toy_rnn

    ocp = build_empc_ocp(toy_rnn(), EMPCConfig(N=3))
    with pytest.raises(ConfigurationError, match=r"No such IPOPT option: bogus_opt"):
        NMPC(ocp, options={"bogus_opt": 1})


def test_a_huge_cycle_is_refused_before_allocating(tmp_path):
    from lmpc.cycles import load_cycle
    from lmpc.sim.loop import check_run_memory, run_closed_loop

    p = tmp_path / "long.csv"
    p.write_text("time_s,speed_rpm,fuel_mg\n0,1200,100\n1e9,1200,100\n")
    cyc = load_cycle(p)
    with pytest.raises(ConfigurationError, match=r"1e\+09 s .* GiB of memory"):
        run_closed_loop(cyc, progress=False)
    assert check_run_memory(1800.0, available=64 * 2**30) < 2**30      # the WHTC: well below 1 GiB
    with pytest.raises(ConfigurationError, match="GiB"):
        check_run_memory(1800.0, available=2**20)


def test_csv_with_time_column_t_is_reported_as_missing_time_s(tmp_path):
    from lmpc.cycles import load_cycle

    p = tmp_path / "t.csv"
    p.write_text("t,speed_rpm,fuel_mg\n0,1200,100\n10,1200,100\n")
    with pytest.raises(DataError, match=r"column 'time_s': missing column; header is \['t', 'speed_rpm'"):
        load_cycle(p)


@pytest.mark.parametrize("content", [b'[scenario]\nname = "caf\xe9"\n', bytes(range(256))])
def test_binary_or_latin1_scenario_is_a_clear_error(tmp_path, content):
    from lmpc.sim.scenarios import load_scenario

    p = tmp_path / "s.toml"
    p.write_bytes(content)
    with pytest.raises(ConfigurationError, match=r"not a UTF-8 text file"):
        load_scenario(str(p))


# ------------------------------------------------------------------------------------------ the CLI
def _cli(capsys, *argv):
    from lmpc.cli import main

    rc = main(list(argv))
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


@pytest.mark.parametrize("argv, needle", [
    (("plant", "steady", "--speed", "0", "--fuel", "100", "--egr", "10", "--vgt", "50"), "--speed: expected 500-2000"),
    (("plant", "steady", "--speed", "1200", "--fuel", "100", "--egr", "150", "--vgt", "50"), "--egr: expected 0-100"),
    (("cycle", "show", "case-study", "--dt", "0"), "--dt: expected a resampling step > 0"),
])
def test_bad_cli_values_one_line_exit_2(capsys, argv, needle):
    rc, out, err = _cli(capsys, *argv)
    assert rc == 2 and needle in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err


def test_ctrl_c_is_one_line_and_exit_130(capsys, monkeypatch):
    import lmpc.cli.cycle as cyc

    def interrupted(args):
        raise KeyboardInterrupt

    monkeypatch.setattr(cyc, "_show", interrupted)
    rc, out, err = _cli(capsys, "cycle", "show", "case-study")
    assert rc == 130 and "interrupted" in err and len(err.strip().splitlines()) == 1


def test_models_report_with_nan_fnn_weights_exits_2_naming_the_array(tmp_path, capsys, monkeypatch):
    """Before: `lmpc models report` printed nan and exited 0."""
    home = tmp_path / "home"
    (home / "models").mkdir(parents=True)
    d = shutil.copytree(default_model_dir("fnn"), home / "models" / "fnn")
    _rewrite(d, change_arrays=lambda a: a["W1"].__setitem__((0, 0), np.nan))
    monkeypatch.setenv("LMPC_HOME", str(home))
    rc, out, err = _cli(capsys, "models", "report")
    assert rc == 2 and "array 'W1' holds 1 non-finite" in err and "Traceback" not in err


def test_scenario_with_text_weights_names_the_key(tmp_path):
    from lmpc.sim.scenarios import load_scenario

    p = tmp_path / "r.toml"
    p.write_text('[scenario]\nname = "X"\ncontroller = "empc"\n[empc]\nR = ["a", "b", "c"]\n')
    with pytest.raises(ConfigurationError, match=r"empc\.R"):
        load_scenario(str(p)).empc_config()
