"""Benchmark: RNN forward + batched analytic Jacobians over an EMPC horizon; prints one JSON object.

Measures ``RNN.jacobians(X, U, D)`` (values and df/dx, df/du, df/dd for all N stages in one call) on one
core, plus the equality with the torch forward (if torch is installed) and with central finite
differences.  Keys: ``rnn_jacobian_us`` (p50), ``rnn_jacobian_us_p99``, ``rnn_step_us`` (p50 of one
``step``), ``rnn_jacobian_kernel`` (compiled or numpy), ``rnn_jacobian_numpy_us`` (the NumPy kernel, for
comparison), ``goals`` (``rnn_jacobian_us`` <= 20), ``torch_max_abs_error``, ``fd_max_rel_error``, ``N``,
``repeats``, ``model``, machine, versions; and the EMPC's default prediction model (the RNN behind the airpath
lags): ``empc_prediction_jacobian_us`` (one fused compiled call, :meth:`lmpc.nn.RNN.lagged_jacobians`),
``empc_prediction_jacobian_composed_us`` (the lag model composing the RNN's Jacobians, timed interleaved) and
``empc_prediction_fused_identical`` (both give bit-identical arrays).

Usage: ``python bench/rnn.py [--model DIR] [--N 10] [--repeats 20000] [--seed 0]`` or ``lmpc bench rnn``.
Without ``--model`` the shipped ``lmpc/resources/models/rnn`` is used if it exists, else a seeded random network of the
paper's shape (6-15-5-2) with plausible scaling.
"""

from __future__ import annotations

import argparse
import json
import os
from typing import Any

import numpy as np


def torch_error(model, X, U, D) -> float | None:
    """Return the max abs difference of ``model.step`` from the torch network's forward (None without torch)."""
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


class _Composed:
    """The network without :meth:`lmpc.nn.RNN.lagged_jacobians`: an InputLagModel over it composes ``jacobians``."""

    def __init__(self, model: Any) -> None:
        self._model = model

    def __getattr__(self, name: str) -> Any:
        if name == "lagged_jacobians":
            raise AttributeError(name)
        return getattr(self._model, name)


def prediction_timing(model: Any, X: np.ndarray, U: np.ndarray, D: np.ndarray, repeats: int) -> dict[str, Any]:
    """Time the Jacobians of the EMPC's default prediction model (the RNN behind the airpath lags).

    :func:`lmpc.control.empc.prediction_model` with the default :class:`~lmpc.control.empc.EMPCConfig`
    (``airpath_lag_s``): ``empc_prediction_jacobian_us`` (p50, the fused kernel
    :meth:`lmpc.nn.RNN.lagged_jacobians` when the network has it) and ``empc_prediction_jacobian_composed_us``
    (p50, :class:`lmpc.models.InputLagModel` composing the network's ``jacobians``), timed interleaved in
    this process, and whether both give bit-identical arrays.  Empty for a network without the EMPC's
    inputs.
    """
    import time

    from ..control.empc import EMPCConfig, prediction_model
    from ..models import InputLagModel

    try:
        fused = prediction_model(model, EMPCConfig())
    except Exception:  # noqa: BLE001 - a network without the EMPC's inputs: nothing to time
        return {}
    if not isinstance(fused, InputLagModel):
        return {}
    composed = InputLagModel(_Composed(model), dict(zip(fused.lag_index.tolist(), fused.tau.tolist())), dt=fused.dt)
    rng = np.random.default_rng(1)
    lag = U[:, fused.lag_index] * rng.uniform(0.9, 1.1, (U.shape[0], fused.lag_index.size))
    Xl = np.column_stack([X, lag])
    same = all(np.array_equal(a, b) for a, b in zip(fused.jacobians(Xl, U, D), composed.jacobians(Xl, U, D)))
    tf, tc = np.empty(repeats), np.empty(repeats)
    clock = time.perf_counter
    for i in range(repeats):
        t = clock()
        fused.jacobians(Xl, U, D)
        tf[i] = clock() - t
        t = clock()
        composed.jacobians(Xl, U, D)
        tc[i] = clock() - t
    return {"empc_prediction_model": f"InputLagModel(rnn, lags {dict(zip(fused.lag_index.tolist(), fused.tau.tolist()))})",
            "empc_prediction_jacobian_us": float(np.percentile(tf, 50) * 1e6),
            "empc_prediction_jacobian_composed_us": float(np.percentile(tc, 50) * 1e6),
            "empc_prediction_fused_identical": bool(same)}


def run(model_dir: str | None = None, *, N: int = 10, repeats: int = 20000, seed: int = 0) -> dict[str, Any]:
    """Return the benchmark's JSON object: the Jacobian/step timing of the RNN in ``model_dir`` and its two checks.

    Without ``model_dir`` the shipped ``lmpc/resources/models/rnn`` is used if it exists, else
    :func:`lmpc.nn.checks.random_rnn` (``seed``).
    """
    from ..io import machine_info, package_versions
    from ..nn.artifact import load_rnn
    from ..nn.checks import fd_error, jacobian_timing, random_rnn

    path = model_dir
    if path is None:
        try:
            from ..paths import models_dir

            cand = models_dir() / "rnn"
            if (cand / "manifest.json").is_file():
                path = str(cand)
        except Exception:
            path = None
    model = load_rnn(path) if path else random_rnn(seed)
    timing = jacobian_timing(model, N, repeats, seed)
    X, U, D = timing.pop("X"), timing.pop("U"), timing.pop("D")
    return {
        "benchmark": "rnn",
        "model": str(path) if path else f"random(seed={seed})",
        **timing,
        **prediction_timing(model, X, U, D, min(int(repeats), 10000)),
        "torch_max_abs_error": torch_error(model, X, U, D),
        "fd_max_rel_error": fd_error(model, X, U, D),
        "goals": {"rnn_jacobian_us": {"value": timing["rnn_jacobian_us"], "goal": "<= 20",
                                      "met": timing["rnn_jacobian_us"] <= 20.0}},
        "threads_env": {k: os.environ.get(k) for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")},
        "machine": machine_info(),
        "versions": package_versions(),
    }


def main(argv: list[str] | None = None) -> int:
    """Parse ``argv``, run :func:`run` and print its JSON."""
    p = argparse.ArgumentParser(prog="bench/rnn.py", description=__doc__.split("\n")[0])
    p.add_argument("--model", default=None, help="artifact folder (default: lmpc/resources/models/rnn if present)")
    p.add_argument("--N", type=int, default=10, help="horizon length (stages per call)")
    p.add_argument("--repeats", type=int, default=20000)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    print(json.dumps(run(args.model, N=args.N, repeats=args.repeats, seed=args.seed), indent=2))
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
