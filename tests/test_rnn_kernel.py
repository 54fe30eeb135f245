"""The compiled RNN Jacobian kernel against the NumPy kernel, its fall-backs and its buffers."""

import os
import pickle
import shutil

import numpy as np
import pytest

from lmpc.errors import DimensionError
from lmpc.nn import RNN
from lmpc.nn import rnn as rnn_mod
from lmpc.nn.checks import fd_error, random_rnn

pytest.importorskip("casadi")
CAN_COMPILE = shutil.which(os.environ.get("CC", "gcc")) is not None and os.environ.get("LMPC_CODEGEN", "1") != "0"


def points(m, N, seed=2):
    rng = np.random.default_rng(seed)
    X = m.x_offset + m.x_scale * rng.uniform(-0.8, 0.8, (N, m.nx))
    U, D = m.split_inputs(m.v_offset + m.v_scale * rng.uniform(-1, 1, (N, m.nv)))
    return X, U, D


def assert_same(a, b):
    for x, y in zip(a, b):
        assert x.shape == y.shape
        np.testing.assert_allclose(x, y, rtol=1e-12, atol=1e-12 * max(1.0, float(np.abs(y).max(initial=0.0))))


@pytest.mark.skipif(not CAN_COMPILE, reason="no C compiler or LMPC_CODEGEN=0")
@pytest.mark.parametrize("N", [1, 10, 23])
def test_compiled_equals_numpy(N):
    m = random_rnn(7)
    assert m.jacobian_kernel == "compiled"
    X, U, D = points(m, N)
    assert_same(m.jacobians(X, U, D), m.jacobians_numpy(X, U, D))
    # one disturbance vector for all stages
    assert_same(m.jacobians(X, U, D[0]), m.jacobians_numpy(X, U, D[0]))
    assert fd_error(m, X, U, D) < 1e-6


@pytest.mark.skipif(not CAN_COMPILE, reason="no C compiler or LMPC_CODEGEN=0")
def test_compiled_other_architectures_and_partitions():
    rng = np.random.default_rng(1)
    sizes = (6, 8, 7, 4, 2)
    Ws = [rng.normal(0, 0.6, (b, a)) for a, b in zip(sizes[:-1], sizes[1:])]
    bs = [rng.normal(0, 0.1, b) for b in sizes[1:]]
    deep = RNN(Ws, bs, [300, 2], [300, 2], [200, 0.2, 1200, 100], [100, 0.2, 700, 100])
    X, U, D = points(deep, 10)
    assert deep.jacobian_kernel == "compiled"
    assert_same(deep.jacobians(X, U, D), deep.jacobians_numpy(X, U, D))
    # all inputs as controls (nd = 0) and a permuted partition: the folded first layer follows it
    for m in (deep.with_inputs(deep.input_names), deep.with_inputs(("w_inj_mg", "speed_rpm"), ("chi_egr", "p_im_kpa"))):
        Xm, Um, Dm = points(m, 10)
        assert_same(m.jacobians(Xm, Um, Dm if m.nd else None), m.jacobians_numpy(Xm, Um, Dm if m.nd else None))
        assert fd_error(m, Xm, Um, Dm) < 1e-6


@pytest.mark.skipif(not CAN_COMPILE, reason="no C compiler or LMPC_CODEGEN=0")
def test_results_do_not_alias_the_kernel_buffers():
    m = random_rnn(8)
    X, U, D = points(m, 10)
    F, A, B, E = m.jacobians(X, U, D)
    keep = [a.copy() for a in (F, A, B, E)]
    m.jacobians(X + 1.0, U * 1.1, D)
    assert_same((F, A, B, E), keep)
    assert not np.shares_memory(F, m._kernels[10].F) and not np.shares_memory(A, m._kernels[10].J)


def test_numpy_kernel_when_codegen_is_off(monkeypatch):
    monkeypatch.setattr(rnn_mod, "_COMPILED", {})
    monkeypatch.setenv("LMPC_CODEGEN", "0")
    m = random_rnn(9)
    assert m.jacobian_kernel == "numpy"
    X, U, D = points(m, 10)
    assert_same(m.jacobians(X, U, D), m.jacobians_numpy(X, U, D))
    m.codegen = True
    m._kernels.clear()
    with pytest.raises(RuntimeError, match="codegen=True"):
        m.jacobians(X, U, D)


def test_codegen_false_and_pickle():
    m = random_rnn(10)
    X, U, D = points(m, 10)
    ref = m.jacobians_numpy(X, U, D)
    m.jacobians(X, U, D)                                   # builds the kernel (if it can)
    m2 = pickle.loads(pickle.dumps(m))                     # CasADi buffers are not pickled
    assert m2._kernels == {}
    assert_same(m2.jacobians(X, U, D), ref)
    m3 = random_rnn(10)
    m3.codegen = False
    assert m3.jacobian_kernel == "numpy"
    assert m3.with_inputs(m3.controls, m3.disturbances).codegen is False
    assert_same(m3.jacobians(X, U, D), ref)


def test_bad_shapes_name_the_argument():
    m = random_rnn(11)
    X, U, D = points(m, 5)
    with pytest.raises(DimensionError, match="U: expected shape"):
        m.jacobians(X, U[:, :2], D)
    with pytest.raises(DimensionError, match="D: expected shape"):
        m.jacobians(X, U, None)
    with pytest.raises(DimensionError, match="D: expected shape"):
        m.jacobians(X, U, np.zeros((4, 1)))
    with pytest.raises(DimensionError, match="X: expected shape"):
        m.jacobians(X[:, :1], U, D)
