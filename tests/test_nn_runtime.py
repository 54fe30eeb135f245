"""Runtime networks: NumPy vs torch, analytic vs finite-difference Jacobians, CasADi vs NumPy, artifacts."""

import json
import subprocess
import sys

import numpy as np
import pytest

from lmpc.errors import ConfigurationError, DimensionError, ModelLoadError
from lmpc.nn import FNN, RNN, load_model, load_rnn, save_model
from lmpc.nn.checks import fd_error, random_rnn


def make_fnn(seed=0, sizes=(10, 64, 64, 32, 2)):
    rng = np.random.default_rng(seed)
    Ws = [rng.normal(0, 1 / np.sqrt(a), (b, a)) for a, b in zip(sizes[:-1], sizes[1:])]
    bs = [rng.normal(0, 0.3, b) for b in sizes[1:]]
    off = rng.uniform(50, 1500, sizes[0])
    return FNN(Ws, bs, off, off / 3, np.zeros(2), [300.0, 2.0])


def fnn_inputs(m, n=50, seed=1):
    return m.in_offset + m.in_scale * np.random.default_rng(seed).normal(size=(n, m.sizes[0]))


def rnn_points(m, N=10, seed=2):
    rng = np.random.default_rng(seed)
    X = m.x_offset + m.x_scale * rng.uniform(-0.8, 0.8, (N, m.nx))
    U, D = m.split_inputs(m.v_offset + m.v_scale * rng.uniform(-1, 1, (N, m.nv)))
    return X, U, D


def test_import_nn_is_light():
    code = "import sys, lmpc, lmpc.nn, lmpc.data, lmpc.training; print([m for m in ('torch','casadi','onnx') if m in sys.modules])"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_fnn_numpy_equals_torch_and_relu_output():
    torch = pytest.importorskip("torch")
    from lmpc.training.torch_nets import TorchFNN

    m = make_fnn()
    V = fnn_inputs(m)
    net = TorchFNN.from_runtime(m)
    with torch.no_grad():
        ref = net.predict(torch.as_tensor(V)).numpy()
    np.testing.assert_allclose(m.predict(V), ref, atol=1e-9, rtol=1e-12)
    assert np.all(m.predict(V) >= 0)                 # ReLU on the output layer, no output offset
    np.testing.assert_allclose(m.predict(V[0]), ref[0], atol=1e-9)
    with pytest.raises(DimensionError):
        m.predict(np.zeros((3, 9)))


def test_fnn_casadi_equals_numpy():
    pytest.importorskip("casadi")
    m = make_fnn()
    f = m.to_casadi()
    V = fnn_inputs(m, 5)
    for v in V:
        np.testing.assert_allclose(np.asarray(f(v)).ravel(), m.predict(v), rtol=1e-12, atol=1e-9)


def test_rnn_numpy_equals_torch():
    torch = pytest.importorskip("torch")
    from lmpc.training.torch_nets import TorchRNN

    m = random_rnn(3)
    X, U, D = rnn_points(m)
    net = TorchRNN.from_runtime(m)
    with torch.no_grad():
        ref = net.forward_physical(torch.as_tensor(X), torch.as_tensor(m.merge_inputs(U, D))).numpy()
    assert np.abs(m.step(X, U, D) - ref).max() < 1e-6
    F = m.jacobians(X, U, D)[0]
    assert np.abs(F - ref).max() < 1e-6
    np.testing.assert_allclose(m.step(X[0], U[0], D[0]), ref[0], atol=1e-9)


def test_rnn_jacobians_match_finite_differences():
    m = random_rnn(4)
    X, U, D = rnn_points(m, N=10)
    F, A, B, E = m.jacobians(X, U, D)
    assert A.shape == (10, 2, 2) and B.shape == (10, 2, 3) and E.shape == (10, 2, 1)
    assert fd_error(m, X, U, D) < 1e-6


def test_rnn_deeper_network_jacobians():
    rng = np.random.default_rng(0)
    sizes = (6, 8, 7, 4, 2)
    Ws = [rng.normal(0, 0.6, (b, a)) for a, b in zip(sizes[:-1], sizes[1:])]
    bs = [rng.normal(0, 0.1, b) for b in sizes[1:]]
    m = RNN(Ws, bs, [300, 2], [300, 2], [200, 0.2, 1200, 100], [100, 0.2, 700, 100])
    X, U, D = rnn_points(m)
    assert fd_error(m, X, U, D) < 1e-6


def test_rnn_partition_of_inputs():
    m = random_rnn(5)
    assert m.controls == ("p_im_kpa", "chi_egr", "w_inj_mg") and m.disturbances == ("speed_rpm",)
    assert (m.nx, m.nu, m.nd, m.ny) == (2, 3, 1, 2)
    X, U, D = rnn_points(m)
    V = m.merge_inputs(U, D)
    full = m.with_inputs(m.input_names)             # all four inputs as controls
    assert full.nd == 0
    F1, A1, B1, _ = m.jacobians(X, U, D)
    F2, A2, B2, E2 = full.jacobians(X, V)
    np.testing.assert_allclose(F1, F2, atol=1e-12)
    np.testing.assert_allclose(A1, A2, atol=1e-12)
    np.testing.assert_allclose(B1, B2[:, :, [0, 1, 3]], atol=1e-12)
    assert E2.shape == (10, 2, 0)
    with pytest.raises(ConfigurationError, match="partition"):
        m.with_inputs(("p_im_kpa",), ("speed_rpm",))
    with pytest.raises(DimensionError):
        m.jacobians(X, U[:, :2], D)


def test_rnn_conforms_to_discrete_model_protocol():
    models = pytest.importorskip("lmpc.models")
    m = random_rnn(0)
    assert isinstance(m, models.DiscreteModel)
    assert [s.name for s in m.input_specs] == ["p_im_kpa", "chi_egr", "w_inj_mg"]
    assert [s.name for s in m.disturbance_specs] == ["speed_rpm"]


def test_rnn_casadi_equals_numpy():
    ca = pytest.importorskip("casadi")
    m = random_rnn(6)
    f, h = m.to_casadi()
    X, U, D = rnn_points(m, N=4)
    F, A, B, E = m.jacobians(X, U, D)
    x, u, d = ca.SX.sym("x", 2), ca.SX.sym("u", 3), ca.SX.sym("d", 1)
    jac = ca.Function("j", [x, u, d], [ca.jacobian(f(x, u, d), ca.vertcat(x, u, d))])
    for k in range(4):
        np.testing.assert_allclose(np.asarray(f(X[k], U[k], D[k])).ravel(), F[k], rtol=1e-12, atol=1e-9)
        Jk = np.asarray(jac(X[k], U[k], D[k]))
        np.testing.assert_allclose(Jk, np.concatenate([A[k], B[k], E[k]], axis=1), rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(np.asarray(h(X[k], U[k], D[k])).ravel(), X[k])


def test_rollout_matches_steps():
    m = random_rnn(7)
    X, U, D = rnn_points(m, N=6)
    traj = m.rollout(X[0], U, D)
    x = X[0]
    for k in range(6):
        x = m.step(x, U[k], D[k])
        np.testing.assert_allclose(traj[k + 1], x, atol=1e-12)


@pytest.mark.parametrize("kind", ["fnn", "rnn"])
def test_artifact_round_trip(tmp_path, kind):
    m = make_fnn() if kind == "fnn" else random_rnn(1)
    save_model(m, tmp_path / kind, seed=3, training_data_sha256="ab" * 32, metrics={"mae": 1.5})
    back = load_model(tmp_path / kind)
    assert type(back) is type(m)
    for k, a in m.arrays().items():
        np.testing.assert_array_equal(back.arrays()[k], a)
    man = json.loads((tmp_path / kind / "manifest.json").read_text())
    assert man["seed"] == 3 and man["metrics"] == {"mae": 1.5} and man["kind"] == kind
    assert man["inputs"][0]["unit"] and "versions" in man
    if kind == "rnn":
        X, U, D = rnn_points(m)
        np.testing.assert_array_equal(back.step(X, U, D), m.step(X, U, D))
        assert back.controls == m.controls and back.dt == 0.1


def _tamper_weights(d, fn):
    with np.load(d / "weights.npz") as z:
        arrays = {k: z[k] for k in z.files}
    fn(arrays)
    np.savez(d / "weights.npz", **arrays)


def test_artifact_tamper_detection(tmp_path):
    m = random_rnn(2)
    d = tmp_path / "rnn"
    save_model(m, d)
    manifest = (d / "manifest.json").read_text()

    def reset():
        save_model(m, d)

    _tamper_weights(d, lambda a: a["W2"].__setitem__((0, 0), a["W2"][0, 0] + 1e-9))
    with pytest.raises(ModelLoadError, match=r"weights\.npz.*'weights\.sha256'"):
        load_model(d)
    reset()
    _tamper_weights(d, lambda a: a.pop("b3"))
    with pytest.raises(ModelLoadError, match=r"'b3'.*missing"):
        load_model(d)
    reset()
    _tamper_weights(d, lambda a: a.__setitem__("W1", np.zeros((16, 6))))
    with pytest.raises(ModelLoadError, match=r"'W1'.*shape \[16, 6\].*\[15, 6\]"):
        load_model(d)
    reset()
    man = json.loads(manifest)
    man["normalization"]["x_scale"][0] *= 2
    (d / "manifest.json").write_text(json.dumps(man))
    with pytest.raises(ModelLoadError, match=r"manifest\.json.*'normalization\.x_scale'"):
        load_model(d)
    reset()
    man = json.loads(manifest)
    man["architecture"]["sizes"] = [6, 15, 5, 3]
    (d / "manifest.json").write_text(json.dumps(man))
    with pytest.raises(ModelLoadError, match=r"'architecture\.sizes'"):
        load_model(d)
    (d / "manifest.json").unlink()
    with pytest.raises(ModelLoadError, match="no manifest"):
        load_model(d)
    save_model(make_fnn(), tmp_path / "fnn")
    with pytest.raises(ModelLoadError, match="expected 'rnn'"):
        load_rnn(tmp_path / "fnn")


def test_artifact_loads_without_torch(tmp_path):
    save_model(random_rnn(0), tmp_path / "rnn")
    code = (
        "import sys; sys.modules['torch'] = None\n"
        "from lmpc.nn import load_rnn\n"
        f"m = load_rnn({str(tmp_path / 'rnn')!r}); print(m.nx, 'torch' in sys.modules and sys.modules['torch'] is not None)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["2", "False"]


def test_bench_prints_json(capsys):
    from lmpc.bench.rnn import main

    assert main(["--repeats", "200"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["rnn_jacobian_us"] > 0 and out["fd_max_rel_error"] < 1e-6
    if out["torch_max_abs_error"] is not None:
        assert out["torch_max_abs_error"] < 1e-6
    # the EMPC's default prediction model (the RNN behind the airpath lags): fused and composed agree bit for bit
    if "empc_prediction_jacobian_us" in out:
        assert out["empc_prediction_fused_identical"] is True
        assert out["empc_prediction_jacobian_us"] > 0 and out["empc_prediction_jacobian_composed_us"] > 0


def test_jacobian_timing_keys_and_bad_arguments():
    from lmpc.nn.checks import jacobian_timing

    out = jacobian_timing(random_rnn(0), N=3, repeats=5)
    assert out["X"].shape == (3, 2) and out["N"] == 3 and out["repeats"] == 5
    assert 0 < out["rnn_jacobian_us"] <= out["rnn_jacobian_us_p99"]
    assert out["rnn_jacobian_us_per_stage"] == pytest.approx(out["rnn_jacobian_us"] / 3)
    with pytest.raises(ValueError, match="repeats"):
        jacobian_timing(random_rnn(0), N=3, repeats=0)
