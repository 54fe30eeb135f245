"""The emission-model pipeline: tiny end-to-end run, CLI (--data FILE, report), shipped models."""

from __future__ import annotations

import json

import numpy as np
import pytest

from lmpc.studies.models_report import ACCURACY_KEYS, compute_report


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    from lmpc.studies.pipeline import PipelineConfig, run_pipeline

    out = tmp_path_factory.mktemp("pipe")
    return run_pipeline(PipelineConfig.tiny(seed=1), out / "models", data_dir=out / "data")


def test_tiny_pipeline_produces_loadable_artifacts(tiny_run):
    from lmpc.nn.artifact import load_fnn, load_rnn

    out = tiny_run.out
    fnn = load_fnn(out / "fnn")
    rnn = load_rnn(out / "rnn")
    assert fnn.sizes[0] == 10 and fnn.sizes[-1] == 2
    assert rnn.sizes == (6, 15, 5, 2) and rnn.dt == pytest.approx(0.1)
    for name in ("fnn/fnn.onnx", "rnn/rnn.onnx", "report.json", "pipeline.json", "heldout/fnn_test.parquet",
                 "heldout/rnn_whtc.parquet", "figures/soot_histogram.png", "figures/fnn_grid.png",
                 "figures/fnn_prediction.png", "figures/rnn_grid.png", "figures/rnn_validation.png"):
        assert (out / name).is_file(), name
    rep = json.loads((out / "report.json").read_text())
    for k in (*ACCURACY_KEYS, "rnn_jacobian_us"):
        assert k in rep and np.isfinite(rep[k]), k
    assert rep["data"]["merge"]["steady_rows"] == 30
    # the report recomputed from the artifacts equals the one written by the pipeline
    again = compute_report(out, jacobian=False)
    for k in ACCURACY_KEYS:
        assert again[k] == pytest.approx(rep[k], rel=1e-9, abs=1e-12)
    # the RNN was trained on the FNN-headed plant: the WHTC validation trace exists in the data folder
    from lmpc.data.generate import load_traces

    traces = load_traces(tiny_run.paths["data"] + "/rnn_traces.parquet")
    assert str(traces[0]["trace"].iloc[0]) == "whtc"
    # the default RNN data are actuator-excited; the RNN is also validated on the un-excited (map-driven) WHTC tail
    assert rep["rnn_training"]["data_mode"] == "actuator_excited" and "egr_offset_pct" in traces[0].columns
    md = rep["rnn_validation_map_driven_whtc"]
    assert set(md) == {"rnn_vs_fnn_nox_ppm_map_driven_whtc", "rnn_vs_fnn_soot_pct_map_driven_whtc"}
    assert all(np.isfinite(v) and v >= 0 for v in md.values())


def test_pipeline_record_paths_are_relative_inside_the_output(tmp_path):
    from lmpc.studies.pipeline import record_path

    assert record_path(tmp_path / "m" / "data", tmp_path / "m") == "data"
    assert record_path(tmp_path / "m" / "a" / "b.parquet", tmp_path / "m") == "a/b.parquet"
    assert record_path(tmp_path / "elsewhere", tmp_path / "m") == str(tmp_path / "elsewhere")


def _user_file(tmp_path):
    from lmpc.training.synthetic import synthetic_dyno

    df = synthetic_dyno(n_transient=300, n_steady=40, seed=5)
    p = tmp_path / "my_dyno.csv"
    df.to_csv(p, index=False)
    return p


def test_cli_trains_fnn_on_user_file_deterministically(tmp_path):
    from lmpc.cli import main
    from lmpc.nn.artifact import read_manifest

    p = _user_file(tmp_path)
    hashes = []
    for run in ("a", "b"):
        rc = main(["models", "train", "--stage", "fnn", "--data", str(p), "--out", str(tmp_path / run),
                   "--tiny", "--no-progress", "--seed", "7"])
        assert rc == 0
        man = read_manifest(tmp_path / run / "fnn")
        assert man["training"]["data_source"] == str(p) and man["seed"] == 7
        hashes.append(man["weights"]["sha256"])
        assert not (tmp_path / run / "data").exists()          # nothing generated
    assert hashes[0] == hashes[1]
    rc = main(["models", "train", "--stage", "fnn", "--data", str(p), "--out", str(tmp_path / "c"),
               "--tiny", "--no-progress", "--seed", "8"])
    assert rc == 0 and read_manifest(tmp_path / "c" / "fnn")["weights"]["sha256"] != hashes[0]


def test_cli_rejects_a_bad_user_file(tmp_path, capsys):
    from lmpc.cli import main

    p = tmp_path / "bad.csv"
    p.write_text("time_s,kind\n0,steady\n")
    assert main(["models", "train", "--stage", "fnn", "--data", str(p), "--out", str(tmp_path / "o"),
                 "--tiny", "--no-progress"]) == 2
    assert "missing column" in capsys.readouterr().err


def test_cli_models_train_sets_the_amount_of_generated_data(tmp_path, capsys):
    import pandas as pd

    from lmpc.cli import main

    out = tmp_path / "m"
    assert main(["models", "train", "--stage", "data", "--tiny", "--steady-points", "14", "--transient-s", "25",
                 "--out", str(out), "--no-progress"]) == 0
    steady = pd.read_parquet(out / "data" / "steady.parquet")
    transient = pd.read_parquet(out / "data" / "transient.parquet")
    assert len(steady) == 14 and len(transient) == 251            # 25 s at 0.1 s, both ends
    for bad, what in ((["--steady-points", "0"], "--steady-points: expected a positive integer, got 0"),
                      (["--transient-s", "-1"], "--transient-s: expected a positive length in seconds, got -1.0"),
                      (["--transient-s", "60", "--data", "my.csv"], "with --data the FNN trains on your file"),
                      (["--transient-airpath", "mpc", "--data", "my.csv"], "with --data the FNN trains on your file")):
        assert main(["models", "train", "--stage", "data", "--tiny", *bad, "--out", str(out), "--no-progress"]) == 2
        assert what in capsys.readouterr().err
    # the recording's airpath controller reaches the generator and the record
    mpc = tmp_path / "mpc"
    assert main(["models", "train", "--stage", "data", "--tiny", "--transient-s", "4", "--transient-airpath", "mpc",
                 "--out", str(mpc), "--no-progress"]) == 0
    rec = json.loads((mpc / "pipeline.json").read_text())["config"]["dyno"]["transient"]
    assert rec["airpath"] == "mpc" and rec["duration_s"] == 4.0
    assert not pd.read_parquet(mpc / "data" / "transient.parquet")["vgt_pos_pct"].equals(
        pd.read_parquet(out / "data" / "transient.parquet")["vgt_pos_pct"].iloc[:41])


def test_cli_data_generate_tiny(tmp_path, capsys):
    from lmpc.cli import main

    assert main(["data", "generate", "--tiny", "--out", str(tmp_path / "d"), "--seed", "2", "--json",
                 "--no-figure"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["rows"]["steady"] == 30 and summary["rows"]["transient"] == 601
    man = json.loads((tmp_path / "d" / "manifest.json").read_text())
    assert man["generated"] is True and any("ASSUMED" in a for a in man["assumptions"])
    assert man["seed"] == 2 and "steady.parquet" in man["files"]


def _shipped():
    from lmpc.paths import models_dir

    d = models_dir()
    if not (d / "report.json").is_file() or not (d / "rnn" / "manifest.json").is_file():
        pytest.skip("no shipped lmpc/resources/models/report.json")
    return d


def test_report_of_shipped_models_reproduces_report_json():
    d = _shipped()
    stored = json.loads((d / "report.json").read_text())
    rep = compute_report(d, jacobian=False)
    for k in ACCURACY_KEYS:
        assert rep[k] == pytest.approx(stored[k], rel=1e-9, abs=1e-12), k


def test_cli_models_report_json(capsys):
    from lmpc.cli import main

    d = _shipped()
    assert main(["models", "report", "--json", "--models", str(d), "--repeats", "200"]) == 0
    rep = json.loads(capsys.readouterr().out)
    for k in (*ACCURACY_KEYS, "rnn_jacobian_us"):
        assert k in rep


def test_shipped_models_load_without_torch():
    import subprocess
    import sys

    d = _shipped()
    code = ("import sys; sys.modules['torch'] = None\n"
            "from lmpc.nn.artifact import load_fnn, load_rnn\n"
            f"f = load_fnn(r'{d / 'fnn'}'); r = load_rnn(r'{d / 'rnn'}')\n"
            "from lmpc.studies.models_report import compute_report\n"
            f"rep = compute_report(r'{d}', jacobian=False); print(rep['rnn_vs_fnn_nox_ppm'])\n")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr


def test_pipeline_rnn_stage_closed_loop_mode_is_recorded(tmp_path):
    from lmpc.data.generate import RNNDataConfig, load_traces
    from lmpc.nn.artifact import read_manifest
    from lmpc.studies.pipeline import PipelineConfig, run_pipeline

    cfg = PipelineConfig.tiny(seed=2, rnn_data=RNNDataConfig.tiny(max_duration_s=40.0, extra_duration_s=30.0),
                              rnn_data_mode="closed_loop", figures=False)
    assert cfg.seeded().rnn_data.mode == "closed_loop"
    assert PipelineConfig.tiny().seeded().rnn_data.mode == RNNDataConfig().mode      # None keeps rnn_data.mode
    res = run_pipeline(cfg, tmp_path / "models", stages="rnn", data_dir=tmp_path / "data")
    man = read_manifest(tmp_path / "models" / "rnn")
    assert man["training"]["data_mode"] == "closed_loop"
    assert man["training"]["rnn_data"]["excitation"]["dp_im_kpa"] == 30.0
    traces = load_traces(tmp_path / "data" / "rnn_traces.parquet")
    assert "p_im_ref_kpa" in traces[0].columns and len(traces) == 2
    pipe = json.loads((tmp_path / "models" / "pipeline.json").read_text())
    assert pipe["config"]["rnn_data_mode"] == "closed_loop" and pipe["config"]["rnn_data"]["mode"] == "closed_loop"
    assert res.rnn_result is not None
