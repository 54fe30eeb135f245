"""Accuracy report of the emission models (paper §II), recomputed from model artifacts.

A models folder (the shipped ``lmpc/resources/models/`` or the output of :func:`lmpc.studies.pipeline.run_pipeline`)
holds ``fnn/`` and ``rnn/`` artifacts and two compact held-out sets written by the pipeline:

* ``heldout/fnn_test.parquet`` -- the FNN test rows (the last 15 % of the transient recording and a
  random 15 % of the kept steady-state points): the 10 inputs, the measured NOx/soot and ``kind``;
* ``heldout/rnn_whtc.parquet`` -- the high-fidelity co-simulation over the last 15 % of the WHTC: the
  plant's 10 FNN inputs and the RNN inputs (actual p_im, chi_egr, N_e, w_inj) per 0.1 s sample.

:func:`compute_report` recomputes from the artifacts alone (NumPy, no torch): the FNN mean absolute
errors per kind, the RNN-vs-FNN average errors of the free-running RNN against the FNN over the WHTC
tail (paper Fig. "LPV validation"), and the RNN Jacobian time of :mod:`lmpc.bench.rnn`.

Keys (units in the names): ``fnn_mae_nox_ppm_transient``, ``fnn_mae_nox_ppm_steady``,
``fnn_mae_soot_pct_transient``, ``fnn_mae_soot_pct_steady``, ``rnn_vs_fnn_nox_ppm``,
``rnn_vs_fnn_soot_pct``, ``rnn_jacobian_us`` (p50 over a 10-step horizon), plus ``paper`` (the
paper's figures) and ``rows`` (held-out sizes).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ModelLoadError

__all__ = ["PAPER", "ACCURACY_KEYS", "compute_report", "validate_rnn", "plot_rnn_validation", "fnn_heldout_mae",
           "rnn_jacobian_us", "FNN_HELDOUT", "RNN_HELDOUT"]

#: the paper's figures (Zhang et al., ACC 2024, §II)
PAPER: dict[str, float] = {
    "fnn_mae_nox_ppm_transient": 14.67, "fnn_mae_nox_ppm_steady": 25.39,
    "fnn_mae_soot_pct_transient": 0.21, "fnn_mae_soot_pct_steady": 0.72,
    "rnn_vs_fnn_nox_ppm": 43.3, "rnn_vs_fnn_soot_pct": 1.21,
}
ACCURACY_KEYS: tuple[str, ...] = tuple(PAPER)
FNN_HELDOUT = "heldout/fnn_test.parquet"
RNN_HELDOUT = "heldout/rnn_whtc.parquet"


def fnn_heldout_mae(fnn, df) -> dict[str, Any]:
    """MAE [ppm, %] of ``fnn`` on the rows of ``df`` per ``kind`` (keys ``fnn_mae_{nox_ppm,soot_pct}_{kind}``)."""
    from ..data.schema import FNN_INPUTS, FNN_OUTPUTS

    out: dict[str, Any] = {}
    kinds = df["kind"].astype(str).to_numpy()
    for kind in ("transient", "steady"):
        r = kinds == kind
        if not r.any():
            continue
        pred = fnn.predict(df.loc[r, list(FNN_INPUTS)].to_numpy(dtype=float))
        mae = np.mean(np.abs(pred - df.loc[r, list(FNN_OUTPUTS)].to_numpy(dtype=float)), axis=0)
        out[f"fnn_mae_nox_ppm_{kind}"] = float(mae[0])
        out[f"fnn_mae_soot_pct_{kind}"] = float(mae[1])
        out[f"fnn_test_rows_{kind}"] = int(r.sum())
    return out


def validate_rnn(rnn, fnn, trace) -> dict[str, Any]:
    """Paper validation: the FNN and the free-running RNN on the same co-simulated trace.

    ``trace`` holds the plant's 10 FNN inputs and the RNN inputs per sample.  The FNN gives the
    reference emissions at every sample; the RNN starts from the FNN value at the first sample and runs
    ``x_{k+1} = f(x_k, v_k)`` with the actual ``v_k = [p_im, chi_egr, N_e, w_inj]``.

    Returns
    -------
    dict
        ``rnn_vs_fnn_nox_ppm``, ``rnn_vs_fnn_soot_pct`` (mean absolute difference over samples 1..T-1),
        ``time_s``, ``fnn`` (T, 2) and ``rnn`` (T, 2) arrays.
    """
    from ..data.schema import FNN_INPUTS, RNN_INPUTS

    ref = np.clip(fnn.predict(trace[list(FNN_INPUTS)].to_numpy(dtype=float)), 0.0, None)
    V = trace[list(RNN_INPUTS)].to_numpy(dtype=float)
    X = np.empty_like(ref)
    X[0] = ref[0]
    for k in range(len(X) - 1):
        X[k + 1] = rnn.forward(X[k:k + 1], V[k:k + 1])[0]
    err = np.abs(X[1:] - ref[1:]).mean(axis=0)
    return {"rnn_vs_fnn_nox_ppm": float(err[0]), "rnn_vs_fnn_soot_pct": float(err[1]),
            "time_s": trace["time_s"].to_numpy(dtype=float), "fnn": ref, "rnn": X}


def plot_rnn_validation(val: dict[str, Any], path: str | os.PathLike, dpi: int = 90) -> Path:
    """Paper Fig. "LPV validation": RNN vs FNN (NOx, soot) over the last 15 % of the WHTC."""
    import matplotlib

    if os.environ.get("MPLBACKEND") is None:
        matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..io import atomic_path

    fig, axes = plt.subplots(2, 1, figsize=(9, 5), sharex=True)
    t = val["time_s"]
    for j, (ax, name, unit, key) in enumerate(zip(axes, ("NOx", "soot"), ("ppm", "%"),
                                                  ("rnn_vs_fnn_nox_ppm", "rnn_vs_fnn_soot_pct"))):
        ax.plot(t, val["fnn"][:, j], "r-", lw=1.0, label="FNN (high fidelity)")
        ax.plot(t, val["rnn"][:, j], "b--", lw=1.0, label="RNN (free run)")
        ax.set_ylabel(f"{name} [{unit}]")
        ax.set_title(f"({'ab'[j]}) {name}: mean |RNN - FNN| = {val[key]:.3g} {unit}", fontsize=9)
        ax.legend(fontsize=7)
    axes[-1].set_xlabel("WHTC time [s]")
    fig.tight_layout()
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=dpi, format=path.suffix.lstrip(".") or "png")
    plt.close(fig)
    return path


def rnn_jacobian_us(rnn_dir: str | os.PathLike, repeats: int = 3000) -> float:
    """p50 time [us] of forward + Jacobians over N = 10 (:func:`lmpc.nn.checks.jacobian_timing`, this process)."""
    from ..nn.artifact import load_rnn
    from ..nn.checks import jacobian_timing

    return float(jacobian_timing(load_rnn(rnn_dir), N=10, repeats=int(repeats))["rnn_jacobian_us"])


def compute_report(models_dir: str | os.PathLike | None = None, *, jacobian: bool = True,
                   repeats: int = 3000) -> dict[str, Any]:
    """Recompute the accuracy figures from the artifacts in ``models_dir`` (default: shipped ``lmpc/resources/models/``).

    Raises :class:`ModelLoadError` when an artifact or a held-out file is missing.
    """
    import pandas as pd

    from ..nn.artifact import load_fnn, load_rnn

    if models_dir is None:
        from ..paths import models_dir as _md

        models_dir = _md()
    d = Path(models_dir)
    fnn = load_fnn(d / "fnn")
    report: dict[str, Any] = {"models_dir": str(d)}
    p = d / FNN_HELDOUT
    if not p.is_file():
        raise ModelLoadError(f"{p}: held-out FNN test set not found (written by 'lmpc models train')")
    report.update(fnn_heldout_mae(fnn, pd.read_parquet(p)))
    rnn_dir = d / "rnn"
    if (rnn_dir / "manifest.json").is_file():
        rnn = load_rnn(rnn_dir)
        p = d / RNN_HELDOUT
        if not p.is_file():
            raise ModelLoadError(f"{p}: held-out WHTC validation trace not found (written by 'lmpc models train')")
        val = validate_rnn(rnn, fnn, pd.read_parquet(p))
        report["rnn_vs_fnn_nox_ppm"] = val["rnn_vs_fnn_nox_ppm"]
        report["rnn_vs_fnn_soot_pct"] = val["rnn_vs_fnn_soot_pct"]
        report["rnn_validation_samples"] = int(len(val["time_s"]))
        report["rnn_jacobian_us"] = rnn_jacobian_us(rnn_dir, repeats) if jacobian else None
    report["paper"] = dict(PAPER)
    return report
