"""Training: seeded determinism, the multi-step loss, the grid search, a tiny FNN fit, ONNX export."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from lmpc.errors import DataError  # noqa: E402
from lmpc.training.fnn import FNNTrainConfig, split_fnn, train_fnn  # noqa: E402
from lmpc.training.rnn import (  # noqa: E402
    RNNTrainConfig,
    as_traces,
    make_windows,
    multistep_loss,
    split_traces,
    train_rnn,
)
from lmpc.training.synthetic import synthetic_dyno, synthetic_rnn_traces  # noqa: E402
from lmpc.training.torch_nets import TorchRNN  # noqa: E402


@pytest.fixture(scope="module")
def dyno():
    return synthetic_dyno(n_transient=800, n_steady=60, seed=0)


@pytest.fixture(scope="module")
def traces():
    return synthetic_rnn_traces(n_traces=2, n_samples=300, seed=0)


def test_fnn_training_reduces_validation_loss(dyno):
    cfg = FNNTrainConfig.tiny(epochs=30, eval_every=1, grid=False, momentum=0.9, lr=0.02)
    r = train_fnn(dyno, cfg)
    v = r.history["val_loss"]
    assert v[-1] < 0.5 * v[0]
    # the MAE is small compared with the spread of the data
    assert r.metrics["fnn_mae_nox_ppm_transient"] < 0.5 * dyno["nox_ppm"].std()
    assert r.metrics["fnn_mae_soot_pct_steady"] < dyno["soot_pct"].std()
    assert {"fnn_mae_nox_ppm_steady", "fnn_mae_soot_pct_transient"} <= set(r.metrics)


def test_fnn_seeded_determinism_and_grid(dyno, tmp_path):
    cfg = FNNTrainConfig.tiny(epochs=3)
    a, b = train_fnn(dyno, cfg), train_fnn(dyno, cfg)
    for k, w in a.model.arrays().items():
        np.testing.assert_array_equal(w, b.model.arrays()[k])
    np.testing.assert_array_equal(a.grid.val_loss, b.grid.val_loss)
    assert a.grid.val_loss.shape == (2, 2)
    assert a.grid.val_loss[np.unravel_index(np.argmin(a.grid.val_loss), (2, 2))] == a.grid.val_loss.min()
    assert (a.grid.best_momentum, a.grid.best_lr) in [(m, l) for m in cfg.grid_momenta for l in cfg.grid_lrs]
    c = train_fnn(dyno, FNNTrainConfig.tiny(epochs=3, seed=1))
    assert not np.array_equal(c.model.weights[0], a.model.weights[0])
    path = a.save(tmp_path / "fnn")
    assert path.is_file() and (tmp_path / "fnn" / "fnn_grid.png").is_file()
    assert (tmp_path / "fnn" / "fnn_prediction.png").is_file()
    from lmpc.nn import load_fnn

    m = load_fnn(tmp_path / "fnn")
    assert m.info["training_data_sha256"] == a.model.info["training_data_sha256"]
    assert m.info["metrics"]["fnn_mae_nox_ppm_transient"] == a.metrics["fnn_mae_nox_ppm_transient"]


def test_fnn_split_rules(dyno):
    cfg = FNNTrainConfig(seed=3)
    s = split_fnn(dyno, cfg)
    allrows = np.concatenate([s.train, s.val, s.test])
    assert np.array_equal(np.sort(allrows), np.arange(len(dyno)))
    trans = np.flatnonzero(dyno["kind"].to_numpy() == "transient")
    k = int(round(0.15 * trans.size))
    assert set(trans[-k:]) <= set(s.test)        # "tail": the last 15 % of the transient run
    s2 = split_fnn(dyno, cfg)
    assert np.array_equal(s.val, s2.val)


def test_fnn_merge_rule_drops_high_soot_steady_points(dyno):
    df = dyno.copy()
    i = int(np.flatnonzero(df["kind"] == "steady")[0])
    df.loc[i, "soot_pct"] = 35.0
    r = train_fnn(df, FNNTrainConfig.tiny(epochs=1, grid=False))
    assert len(r.data) == len(df) - 1
    r = train_fnn(df, FNNTrainConfig.tiny(epochs=1, grid=False, soot_max_steady=None))
    assert len(r.data) == len(df)


def test_windows_and_split(traces):
    parts = split_traces(traces, (0.7, 0.15, 0.15))
    assert parts[0] == {"train": (0, 210), "val": (210, 255), "test": (255, 300)}
    w = make_windows(traces[:1], parts[:1], "val", 4)
    assert len(w) == 45 - 4
    x = traces[0][["nox_ppm", "soot_pct"]].to_numpy()
    v = traces[0][["p_im_kpa", "chi_egr", "speed_rpm", "w_inj_mg"]].to_numpy()
    np.testing.assert_array_equal(w.X0[0], x[210])
    np.testing.assert_array_equal(w.V[0], v[210:214])
    np.testing.assert_array_equal(w.Y[-1], x[251:255])  # last start 250, targets 251..254


def test_multistep_loss_against_hand_rollout():
    torch.manual_seed(0)
    net = TorchRNN((6, 15, 5, 2), [0, 0], [1, 1], [0, 0, 0, 0], [1, 1, 1, 1])
    g = torch.Generator().manual_seed(1)
    xi0 = torch.randn(3, 2, generator=g, dtype=torch.float64)
    nu = torch.randn(3, 4, 4, generator=g, dtype=torch.float64)
    target = torch.randn(3, 4, 2, generator=g, dtype=torch.float64)
    W = [lay.weight.detach().numpy() for lay in net.layers]
    b = [lay.bias.detach().numpy() for lay in net.layers]
    total = 0.0
    for m in range(3):
        x = xi0[m].numpy()
        for j in range(4):
            s = np.concatenate([x, nu[m, j].numpy()])
            for Wi, bi in zip(W, b):
                s = np.tanh(Wi @ s + bi)
            x = s
            total += np.sum((x - target[m, j].numpy()) ** 2)
    expected = total / (3 * 4 * 2)
    assert float(multistep_loss(net, xi0, nu, target).detach()) == pytest.approx(expected, rel=1e-12)


def test_rnn_training_is_seeded_and_learns(traces):
    cfg = RNNTrainConfig.tiny(epochs=4)
    a, b = train_rnn(traces, cfg), train_rnn(traces, cfg)
    for k, w in a.model.arrays().items():
        np.testing.assert_array_equal(w, b.model.arrays()[k])
    assert a.model.sizes == (6, 15, 5, 2) and a.model.dt == 0.1
    assert a.history["val_loss"][-1] < a.grid.val_loss.max()
    assert {"rnn_mae_horizon_nox_ppm", "rnn_mae_freerun_soot_pct"} <= set(a.metrics)
    # the physical training range maps inside tanh's range
    x = np.concatenate([t[["nox_ppm", "soot_pct"]].to_numpy()[:210] for t in traces])
    xi = (x - a.model.x_offset) / a.model.x_scale
    assert np.abs(xi).max() <= 0.8 + 1e-12


def test_rnn_adam_option(traces):
    r = train_rnn(traces, RNNTrainConfig.tiny(epochs=2, grid=False, optimizer="adam", lr=1e-2))
    assert np.isfinite(r.history["val_loss"][-1])


def test_rnn_rejects_wrong_sample_time(traces):
    tr = traces[0].copy()
    tr["time_s"] = tr["time_s"] * 2
    with pytest.raises(DataError, match=r"trace 0.*row 1.*'time_s'.*0\.1 s"):
        as_traces([tr])


def test_onnx_export_both(tmp_path, dyno, traces):
    pytest.importorskip("onnx")
    pytest.importorskip("onnxruntime")
    from lmpc.training.onnx_export import evaluate_onnx, export_onnx, verify_onnx

    f = train_fnn(dyno, FNNTrainConfig.tiny(epochs=1, grid=False)).model
    r = train_rnn(traces, RNNTrainConfig.tiny(epochs=1, grid=False)).model
    for m, name in ((f, "fnn.onnx"), (r, "rnn.onnx")):
        p = export_onnx(m, tmp_path / name)
        rep = verify_onnx(p, m)
        assert rep["checker"] and rep["engine"] == "onnxruntime" and rep["max_abs_error"] < 1e-9
    x = r.x_offset[None, :]
    v = r.v_offset[None, :]
    np.testing.assert_allclose(evaluate_onnx(tmp_path / "rnn.onnx", {"x": x, "v": v})[0], r.forward(x, v))
