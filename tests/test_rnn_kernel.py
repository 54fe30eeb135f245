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


def _composed_lag_jacobians(m, lm, X, U, D):
    """InputLagModel's composition of the network's jacobians() (the path without the fused kernel)."""
    from lmpc.models import as_batch

    X, U = as_batch(X, lm.nx, None, "X"), as_batch(U, lm.nu, X.shape[0], "U")
    xb, ue = lm._split(X, U)
    Fb, Ab, Bb, Eb = m.jacobians(xb, ue, D)
    N, nb = X.shape[0], m.nx
    lag = X[:, nb:]
    F = np.concatenate([Fb, lag + lm.a * (U[:, lm.lag_index] - lag)], axis=1)
    A, B, E = np.zeros((N, lm.nx, lm.nx)), np.zeros((N, lm.nx, lm.nu)), np.zeros((N, lm.nx, lm.nd))
    A[:, :nb], B[:, :nb] = lm._chain(Ab, Bb)
    A[:, nb:, nb:] = lm._A_ll
    B[:, nb:] = lm._B_l
    E[:, :nb] = Eb
    return F, A, B, E


@pytest.mark.skipif(not CAN_COMPILE, reason="no C compiler or LMPC_CODEGEN=0")
@pytest.mark.parametrize("lags", [{0: 2.0, 1: 0.1}, {2: 0.3, 0: 1.0}, {1: 0.5}, {0: 0.2, 1: 0.3, 2: 0.0}])
def test_lagged_jacobians_bit_identical_to_the_composition(lags):
    from lmpc.models import InputLagModel

    m = random_rnn(12)
    lm = InputLagModel(m, lags, dt=0.1)
    rng = np.random.default_rng(3)
    for N in (1, 10):
        X0, U, D = points(m, N, seed=int(rng.integers(1 << 30)))
        X = np.column_stack([X0, U[:, lm.lag_index] * rng.uniform(0.8, 1.2, (N, len(lags)))])
        fused = lm.jacobians(X, U, D)
        ref = _composed_lag_jacobians(m, lm, X, U, D)
        for a, b in zip(fused, ref):           # the same values: copies and the same lag arithmetic
            assert a.shape == b.shape and np.array_equal(a, b)
        # fresh arrays: a second call does not overwrite the first one's results
        keep = [a.copy() for a in fused]
        lm.jacobians(X * 1.01, U, D)
        assert all(np.array_equal(a, b) for a, b in zip(fused, keep))


def test_lagged_jacobians_without_kernel_and_bad_lags(monkeypatch):
    from lmpc.models import InputLagModel

    m = random_rnn(13)
    m.codegen = False
    lm = InputLagModel(m, {0: 1.0}, dt=0.1)
    X0, U, D = points(m, 4)
    X = np.column_stack([X0, U[:, :1]])
    assert m.lagged_jacobians(X, U, D, lm.lag_index, lm.a) is None      # no kernel: the caller composes
    for a, b in zip(lm.jacobians(X, U, D), _composed_lag_jacobians(m, lm, X, U, D)):
        assert np.array_equal(a, b)
    if CAN_COMPILE:
        k = random_rnn(14)
        with pytest.raises(DimensionError, match="lag_index"):
            k.lagged_jacobians(X, U, D, np.array([0, 0]), np.array([0.5, 0.5]))
        with pytest.raises(DimensionError, match="X: expected shape"):
            k.lagged_jacobians(X[:, :2], U, D, lm.lag_index, lm.a)
