"""Checks and timings of the network runtime: a seeded random RNN, finite-difference Jacobian error, step timing.

Used by ``lmpc bench rnn``, ``lmpc models report`` (the Jacobian time of the shipped RNN) and the tests.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np


def random_rnn(seed: int = 0):
    """Return a seeded random RNN of the paper's shape (6-15-5-2) with realistic signal scaling (ASSUMED weights)."""
    from .rnn import RNN

    rng = np.random.default_rng(seed)
    sizes = (6, 15, 5, 2)
    Ws = [rng.normal(0, 1 / np.sqrt(a), (b, a)) for a, b in zip(sizes[:-1], sizes[1:])]
    bs = [rng.normal(0, 0.1, b) for b in sizes[1:]]
    return RNN(Ws, bs, x_offset=[400.0, 3.0], x_scale=[500.0, 4.0], v_offset=[200.0, 0.2, 1250.0, 120.0],
               v_scale=[100.0, 0.2, 750.0, 120.0])


def sample_points(model, N: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return ``N`` seeded stages ``(X, U, D)`` inside the model's scaling range (states ±80 %, inputs ±100 %)."""
    rng = np.random.default_rng(seed + 1)
    X = model.x_offset + model.x_scale * rng.uniform(-0.8, 0.8, (N, model.nx))
    V = model.v_offset + model.v_scale * rng.uniform(-1, 1, (N, model.nv))
    U, D = model.split_inputs(V)
    return X, np.ascontiguousarray(U), np.ascontiguousarray(D)


def fd_error(model, X, U, D, rel_step: float = 1e-6) -> float:
    """Return the max relative error of the analytic Jacobians against central differences."""
    F, A, B, E = model.jacobians(X, U, D)
    J = np.concatenate([A, B, E], axis=2)
    Z = np.concatenate([X, U, D], axis=1)
    nx, nu = model.nx, model.nu
    err = 0.0
    for k in range(Z.shape[1]):
        h = rel_step * max(1.0, float(np.abs(Z[:, k]).max()))
        Zp, Zm = Z.copy(), Z.copy()
        Zp[:, k] += h
        Zm[:, k] -= h
        fp = model.step(Zp[:, :nx], Zp[:, nx:nx + nu], Zp[:, nx + nu:])
        fm = model.step(Zm[:, :nx], Zm[:, nx:nx + nu], Zm[:, nx + nu:])
        fd = (fp - fm) / (2 * h)
        scale = max(1e-12, float(np.abs(J[:, :, k]).max()))
        err = max(err, float(np.abs(fd - J[:, :, k]).max()) / max(1.0, scale))
    return err


def jacobian_timing(model, N: int = 10, repeats: int = 20000, seed: int = 0) -> dict[str, Any]:
    """Time ``model.jacobians`` over ``N`` seeded stages and one ``model.step`` in this process.

    Returns ``rnn_jacobian_us`` (p50), ``rnn_jacobian_us_p99``, ``rnn_jacobian_us_per_stage``, ``rnn_step_us``
    (p50 of one step, ``min(repeats, 5000)`` calls), ``rnn_jacobian_kernel`` (``"compiled"`` or ``"numpy"``, see
    :class:`lmpc.nn.RNN`), ``rnn_jacobian_numpy_us`` (p50 of the NumPy kernel, ``None`` for models without one),
    ``N``, ``repeats``, and the points ``X``, ``U``, ``D``.

    Raises
    ------
    ValueError
        If ``N`` or ``repeats`` is below 1.
    """
    if int(N) < 1 or int(repeats) < 1:
        raise ValueError(f"jacobian_timing: N and repeats must be >= 1, got N={N}, repeats={repeats}")
    X, U, D = sample_points(model, int(N), seed)
    for _ in range(min(2000, repeats)):
        model.jacobians(X, U, D)
    jac = np.empty(int(repeats))
    clock = time.perf_counter
    for i in range(jac.size):
        t = clock()
        model.jacobians(X, U, D)
        jac[i] = clock() - t
    # the NumPy kernel the compiled one replaces (RNN.jacobians_numpy), for comparison
    numpy_us = None
    if hasattr(model, "jacobians_numpy"):
        jn = np.empty(min(int(repeats), 5000))
        for i in range(jn.size):
            t = clock()
            model.jacobians_numpy(X, U, D)
            jn[i] = clock() - t
        numpy_us = float(np.percentile(jn, 50) * 1e6)
    x0, u0, d0 = X[0], U[0], D[0]
    stp = np.empty(min(int(repeats), 5000))
    for i in range(stp.size):
        t = clock()
        model.step(x0, u0, d0)
        stp[i] = clock() - t
    return {"N": int(N), "repeats": int(repeats),
            "rnn_jacobian_us": float(np.percentile(jac, 50) * 1e6),
            "rnn_jacobian_us_p99": float(np.percentile(jac, 99) * 1e6),
            "rnn_jacobian_us_per_stage": float(np.percentile(jac, 50) * 1e6 / N),
            "rnn_step_us": float(np.percentile(stp, 50) * 1e6),
            "rnn_jacobian_kernel": getattr(model, "jacobian_kernel", "numpy"),
            "rnn_jacobian_numpy_us": numpy_us,
            "X": X, "U": U, "D": D}
