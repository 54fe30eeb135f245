"""Benchmark: RNN forward + batched analytic Jacobians over an EMPC horizon; prints one JSON object.

Measures ``RNN.jacobians(X, U, D)`` (values and df/dx, df/du, df/dd for all N stages in one call) on one
core, plus the equality with the torch forward (if torch is installed) and with central finite
differences.  Keys: ``rnn_jacobian_us`` (p50), ``rnn_jacobian_us_p99``, ``rnn_step_us`` (p50 of one
``step``), ``torch_max_abs_error``, ``fd_max_rel_error``, ``N``, ``repeats``, ``model``, machine, versions.

Usage: ``python bench/rnn.py [--model DIR] [--N 10] [--repeats 20000] [--seed 0]`` or ``lmpc bench rnn``.
Without ``--model`` the shipped ``lmpc/resources/models/rnn`` is used if it exists, else a seeded random network of the
paper's shape (6-15-5-2) with plausible scaling.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np


def random_rnn(seed: int = 0):
    """A seeded random RNN of the paper's shape with realistic signal scaling."""
    from ..nn.rnn import RNN

    rng = np.random.default_rng(seed)
    sizes = (6, 15, 5, 2)
    Ws = [rng.normal(0, 1 / np.sqrt(a), (b, a)) for a, b in zip(sizes[:-1], sizes[1:])]
    bs = [rng.normal(0, 0.1, b) for b in sizes[1:]]
    return RNN(Ws, bs, x_offset=[400.0, 3.0], x_scale=[500.0, 4.0], v_offset=[200.0, 0.2, 1250.0, 120.0],
               v_scale=[100.0, 0.2, 750.0, 120.0])


def _points(model, N: int, seed: int):
    rng = np.random.default_rng(seed + 1)
    X = model.x_offset + model.x_scale * rng.uniform(-0.8, 0.8, (N, model.nx))
    V = model.v_offset + model.v_scale * rng.uniform(-1, 1, (N, model.nv))
    U, D = model.split_inputs(V)
    return X, np.ascontiguousarray(U), np.ascontiguousarray(D)


def fd_error(model, X, U, D, rel_step: float = 1e-6) -> float:
    """Max relative error of the analytic Jacobians against central differences."""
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


def torch_error(model, X, U, D) -> float | None:
    try:
        import torch
    except ImportError:
        return None
    from ..training.torch_nets import TorchRNN

    net = TorchRNN.from_runtime(model)
    V = model.merge_inputs(U, D)
    with torch.no_grad():
        ref = net.forward_physical(torch.as_tensor(X), torch.as_tensor(V)).numpy()
    return float(np.abs(ref - model.step(X, U, D)).max())


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="bench/rnn.py", description=__doc__.split("\n")[0])
    p.add_argument("--model", default=None, help="artifact folder (default: lmpc/resources/models/rnn if present)")
    p.add_argument("--N", type=int, default=10, help="horizon length (stages per call)")
    p.add_argument("--repeats", type=int, default=20000)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)

    from ..io import machine_info, package_versions
    from ..nn.artifact import load_rnn

    model_name = f"random(seed={args.seed})"
    path = args.model
    if path is None:
        try:
            from ..paths import models_dir

            cand = models_dir() / "rnn"
            if (cand / "manifest.json").is_file():
                path = str(cand)
        except Exception:
            path = None
    model = load_rnn(path) if path else random_rnn(args.seed)
    if path:
        model_name = str(path)
    X, U, D = _points(model, args.N, args.seed)
    for _ in range(min(2000, args.repeats)):
        model.jacobians(X, U, D)
    jac = np.empty(args.repeats)
    clock = time.perf_counter
    for i in range(args.repeats):
        t = clock()
        model.jacobians(X, U, D)
        jac[i] = clock() - t
    x0, u0, d0 = X[0], U[0], D[0]
    stp = np.empty(min(args.repeats, 5000))
    for i in range(stp.size):
        t = clock()
        model.step(x0, u0, d0)
        stp[i] = clock() - t
    out = {
        "benchmark": "rnn",
        "model": model_name,
        "N": args.N,
        "repeats": args.repeats,
        "rnn_jacobian_us": float(np.percentile(jac, 50) * 1e6),
        "rnn_jacobian_us_p99": float(np.percentile(jac, 99) * 1e6),
        "rnn_jacobian_us_per_stage": float(np.percentile(jac, 50) * 1e6 / args.N),
        "rnn_step_us": float(np.percentile(stp, 50) * 1e6),
        "torch_max_abs_error": torch_error(model, X, U, D),
        "fd_max_rel_error": fd_error(model, X, U, D),
        "threads_env": {k: os.environ.get(k) for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")},
        "machine": machine_info(),
        "versions": package_versions(),
    }
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
