r"""Training of the control-oriented RNN (paper §II-B).

Data: several time series (one DataFrame per trace, or one table with a ``segment`` column) in the dyno
schema with ``require="rnn"`` (``time_s``, ``nox_ppm``, ``soot_pct``, ``p_im_kpa``, ``chi_egr``,
``speed_rpm``, ``w_inj_mg``), sampled at ``dt`` (0.1 s).

* **Split** 70/15/15 in time order, per trace: the first 70 % of every trace trains, the next 15 %
  validates, the last 15 % tests (so the test set of the WHTC trace is its last 15 %, as in the paper).
* **Windows**: from every start index ``i`` of a part with ``i + H`` inside the part,
  ``x_0 = x_i`` (the measured state), inputs ``v_i .. v_{i+H-1}``, targets ``x_{i+1} .. x_{i+H}``.
* **Loss** -- the MSE over the whole prediction horizon of the multi-step rollout
  (:func:`multistep_loss`), in normalised state units :math:`\xi = (x - c_x)/r_x`:

  .. math::

      \mathcal L = \frac{1}{M H n_x}\sum_{m=1}^{M}\sum_{j=1}^{H}\big\|\hat\xi^{(m)}_j - \xi^{(m)}_j\big\|^2,
      \qquad \hat\xi^{(m)}_{j} = s_3(\hat\xi^{(m)}_{j-1}, \nu^{(m)}_{j-1}),\ \hat\xi^{(m)}_0 = \xi^{(m)}_0.

* **Hyperparameters** by the same (ρ, λ) grid procedure as the FNN (one epoch per point), then training
  with step decay.  The default optimiser is the paper's SGD with momentum; ``optimizer="adam"`` is offered
  for budgets in which SGD does not converge (``momentum`` is then Adam's :math:`\beta_1`).
"""

from __future__ import annotations

import os
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..data.schema import RNN_INPUTS, RNN_STATES, load_dyno, segments, validate_dyno
from ..errors import ConfigurationError, DataError
from ..nn.rnn import RNN
from .common import (
    GridSearchResult,
    frame_sha256,
    iterate_batches,
    save_artifact,
    search_and_train,
    seeded,
)
from .torch_nets import TorchRNN

__all__ = ["RNNTrainConfig", "RNNWindows", "RNNTrainResult", "as_traces", "split_traces", "make_windows",
           "multistep_loss", "rollout", "train_rnn", "rnn_metrics", "STATE_MARGIN"]

#: the training state range maps to [-STATE_MARGIN, STATE_MARGIN] inside tanh's (-1, 1)
STATE_MARGIN = 0.8


@dataclass
class RNNTrainConfig:
    """Configuration of :func:`train_rnn` (defaults: the paper's architecture and procedure)."""

    hidden: tuple[int, ...] = (15, 5)
    horizon: int = 10
    dt: float = 0.1
    fractions: tuple[float, float, float] = (0.70, 0.15, 0.15)
    grid_momenta: tuple[float, ...] = (0.0, 0.5, 0.7, 0.8, 0.9, 0.95, 0.99)
    grid_lrs: tuple[float, ...] = (3e-3, 1e-2, 3e-2, 1e-1, 3e-1)
    grid: bool = True
    momentum: float = 0.9
    lr: float = 0.1
    optimizer: str = "sgd"                 # "sgd" (paper) | "adam"
    epochs: int = 300
    batch_size: int = 40
    lr_step_epochs: int = 100
    lr_gamma: float = 0.5
    eval_every: int = 5
    state_margin: float = STATE_MARGIN
    seed: int = 0
    threads: int | None = 1
    progress: bool = True

    @classmethod
    def tiny(cls, **kw) -> RNNTrainConfig:
        """Return a configuration for tests and CI (2x2 grid, 5 epochs, horizon 5, no progress bar); ``kw`` overrides."""
        base: dict[str, Any] = dict(grid_momenta=(0.5, 0.9), grid_lrs=(3e-2, 1e-1), epochs=5, lr_step_epochs=3, eval_every=1,
                    horizon=5, progress=False)
        base.update(kw)
        return cls(**base)

    def validate(self) -> None:
        """Check the configuration; raise :class:`~lmpc.errors.ConfigurationError` naming the bad field."""
        if len(self.fractions) != 3 or abs(sum(self.fractions) - 1.0) > 1e-9 or min(self.fractions) < 0:
            raise ConfigurationError(f"fractions={self.fractions}: expected three non-negative fractions summing to 1")
        if int(self.horizon) < 1:
            raise ConfigurationError(f"horizon={self.horizon}: expected >= 1")
        if not 0 < self.state_margin < 1:
            raise ConfigurationError(f"state_margin={self.state_margin}: expected in (0, 1)")
        if self.optimizer not in ("sgd", "adam"):
            raise ConfigurationError(f"optimizer={self.optimizer!r}: expected 'sgd' or 'adam'")


@dataclass
class RNNWindows:
    """Multi-step training windows in physical units: ``X0 (M, nx)``, ``V (M, H, nv)``, ``Y (M, H, nx)``."""

    X0: np.ndarray
    V: np.ndarray
    Y: np.ndarray

    def __len__(self) -> int:
        return self.X0.shape[0]


@dataclass
class RNNTrainResult:
    """What :func:`train_rnn` returns."""

    model: RNN
    net: TorchRNN
    traces: list
    parts: list[dict[str, tuple[int, int]]]    # per trace: part -> (start row, end row)
    grid: GridSearchResult | None
    history: dict[str, list[float]]
    metrics: dict[str, float]
    config: RNNTrainConfig
    train_time_s: float = 0.0
    extras: dict[str, Any] = field(default_factory=dict)

    def save(self, directory: str | os.PathLike, figures: bool = True) -> Path:
        """Save the trained RNN with its grid search in ``directory`` (see :func:`save_artifact`); return the manifest path."""
        return save_artifact(self.model, Path(directory), self.grid, "rnn", figures)


def as_traces(data, dt: float = 0.1) -> list:
    """Validate time series: a DataFrame (split by ``segment``), a file, or a sequence of DataFrames/files.

    Checks the schema (``require="rnn"``) and a uniform sample time ``dt`` (relative tolerance 1e-3);
    DataError names the trace, the row and the column.
    """
    import pandas as pd

    items = list(data) if isinstance(data, (list, tuple)) else [data]
    traces = []
    for j, item in enumerate(items):
        if isinstance(item, (str, os.PathLike)):
            df = load_dyno(item, require="rnn")
            src = str(item)
        elif isinstance(item, pd.DataFrame):
            src = f"trace {j}"
            df = validate_dyno(item, source=src, require="rnn")
        else:
            raise DataError(f"trace {j}: expected a DataFrame or a file path, got {type(item).__name__}")
        seg = segments(df) if "segment" in df.columns else np.zeros(len(df), dtype=int)
        for s in np.unique(seg):
            part = df[seg == s].reset_index(drop=True)
            t = part["time_s"].to_numpy()
            if len(t) > 1:
                d = np.diff(t)
                bad = np.flatnonzero(np.abs(d - dt) > 1e-3 * dt)
                if bad.size:
                    i = int(bad[0]) + 1
                    raise DataError(f"{src} (segment {s}): row {i}, column 'time_s': expected a sample time of "
                                    f"{dt:g} s, got {d[i - 1]:g} s")
            traces.append(part)
    return traces


def split_traces(traces: Sequence, fractions=(0.7, 0.15, 0.15)) -> list[dict[str, tuple[int, int]]]:
    """Per trace, row ranges ``[start, end)`` of the train / val / test parts in time order."""
    out = []
    for tr in traces:
        n = len(tr)
        a = int(round(fractions[0] * n))
        b = int(round((fractions[0] + fractions[1]) * n))
        out.append({"train": (0, a), "val": (a, b), "test": (b, n)})
    return out


def make_windows(traces: Sequence, parts: Sequence[dict[str, tuple[int, int]]] | None, part: str,
                 horizon: int) -> RNNWindows:
    """All windows of length ``horizon`` that lie inside ``part`` of every trace (physical units)."""
    X0, V, Y = [], [], []
    for j, tr in enumerate(traces):
        x = tr[list(RNN_STATES)].to_numpy(dtype=float)
        v = tr[list(RNN_INPUTS)].to_numpy(dtype=float)
        a, b = (0, len(tr)) if parts is None else parts[j][part]
        m = b - a - horizon                      # starts i = a .. b - H - 1 (target x_{i+H} at row < b)
        if m <= 0:
            continue
        starts = a + np.arange(m)
        k = np.arange(horizon)
        X0.append(x[starts])
        V.append(v[starts[:, None] + k[None, :]])
        Y.append(x[starts[:, None] + k[None, :] + 1])
    if not X0:
        return RNNWindows(np.empty((0, len(RNN_STATES))), np.empty((0, horizon, len(RNN_INPUTS))),
                          np.empty((0, horizon, len(RNN_STATES))))
    return RNNWindows(np.concatenate(X0), np.concatenate(V), np.concatenate(Y))


def rollout(net: TorchRNN, xi0: torch.Tensor, nu: torch.Tensor) -> torch.Tensor:
    """Normalised multi-step rollout: ``xi0 (M, nx)``, ``nu (M, H, nv)`` -> predictions ``(M, H, nx)``."""
    preds = []
    xi = xi0
    for j in range(nu.shape[1]):
        xi = net(xi, nu[:, j])
        preds.append(xi)
    return torch.stack(preds, dim=1)


def multistep_loss(net: TorchRNN, xi0: torch.Tensor, nu: torch.Tensor, xi_target: torch.Tensor) -> torch.Tensor:
    """MSE over the whole horizon of the rollout from the measured initial state (normalised units)."""
    return torch.mean((rollout(net, xi0, nu) - xi_target) ** 2)


def _tensors(w: RNNWindows, xo, xs, vo, vs):
    return (torch.as_tensor((w.X0 - xo) / xs), torch.as_tensor((w.V - vo) / vs), torch.as_tensor((w.Y - xo) / xs))


def rnn_metrics(model: RNN, traces: Sequence, parts, horizon: int, part: str = "test") -> dict[str, float]:
    """Accuracy on ``part``: one-step and H-step (rollout) MAE, and the free-run MAE over each test stretch."""
    w = make_windows(traces, parts, part, horizon)
    out: dict[str, float] = {}
    if len(w):
        M, H = w.V.shape[:2]
        X = w.X0.copy()
        err = np.zeros((M, H, model.nx))
        for j in range(H):
            X = model.forward(X, w.V[:, j])
            err[:, j] = np.abs(X - w.Y[:, j])
        out["rnn_mae_1step_nox_ppm"] = float(err[:, 0, 0].mean())
        out["rnn_mae_1step_soot_pct"] = float(err[:, 0, 1].mean())
        out["rnn_mae_horizon_nox_ppm"] = float(err[:, :, 0].mean())
        out["rnn_mae_horizon_soot_pct"] = float(err[:, :, 1].mean())
    errs = []
    for j, tr in enumerate(traces):
        a, b = parts[j][part]
        if b - a < 2:
            continue
        x = tr[list(RNN_STATES)].to_numpy(dtype=float)[a:b]
        v = tr[list(RNN_INPUTS)].to_numpy(dtype=float)[a:b]
        xs = np.empty_like(x)
        xs[0] = x[0]
        for k in range(len(x) - 1):
            xs[k + 1] = model.forward(xs[k:k + 1], v[k:k + 1])[0]
        errs.append(np.abs(xs[1:] - x[1:]))
    if errs:
        e = np.concatenate(errs)
        out["rnn_mae_freerun_nox_ppm"] = float(e[:, 0].mean())
        out["rnn_mae_freerun_soot_pct"] = float(e[:, 1].mean())
    return out


def train_rnn(data, config: RNNTrainConfig | None = None) -> RNNTrainResult:
    """Train the RNN on time series (see :func:`as_traces` for the accepted forms)."""
    config = config or RNNTrainConfig()
    config.validate()
    t0 = time.perf_counter()
    traces = as_traces(data, config.dt)
    parts = split_traces(traces, config.fractions)
    H = int(config.horizon)
    wt = make_windows(traces, parts, "train", H)
    wv = make_windows(traces, parts, "val", H)
    if len(wt) == 0:
        raise DataError(f"RNN data: no training window of horizon {H} fits into the first "
                        f"{config.fractions[0]:.0%} of any trace (lengths {[len(t) for t in traces]})")
    xs_tr = np.concatenate([t[list(RNN_STATES)].to_numpy(dtype=float)[p["train"][0]:p["train"][1]]
                            for t, p in zip(traces, parts)])
    vs_tr = np.concatenate([t[list(RNN_INPUTS)].to_numpy(dtype=float)[p["train"][0]:p["train"][1]]
                            for t, p in zip(traces, parts)])
    xmin, xmax = xs_tr.min(axis=0), xs_tr.max(axis=0)
    vmin, vmax = vs_tr.min(axis=0), vs_tr.max(axis=0)
    x_off = 0.5 * (xmax + xmin)
    x_scale = np.maximum(0.5 * (xmax - xmin), 1e-6 * np.maximum(1.0, np.abs(x_off))) / config.state_margin
    v_off = 0.5 * (vmax + vmin)
    v_scale = np.maximum(0.5 * (vmax - vmin), 1e-6 * np.maximum(1.0, np.abs(v_off)))
    Xt, Vt, Yt = _tensors(wt, x_off, x_scale, v_off, v_scale)
    if len(wv):
        Xv, Vv, Yv = _tensors(wv, x_off, x_scale, v_off, v_scale)
    else:
        Xv, Vv, Yv = Xt, Vt, Yt
    sizes = (len(RNN_STATES) + len(RNN_INPUTS), *config.hidden, len(RNN_STATES))

    def fresh_net() -> TorchRNN:
        torch.manual_seed(config.seed)
        return TorchRNN(sizes, x_off, x_scale, v_off, v_scale)

    def epoch(net, opt, gen) -> float:
        total, n = 0.0, 0
        for idx in iterate_batches(Xt.shape[0], config.batch_size, gen):
            opt.zero_grad(set_to_none=True)
            loss = multistep_loss(net, Xt[idx], Vt[idx], Yt[idx])
            loss.backward()
            opt.step()
            total += float(loss.detach()) * idx.numel()
            n += idx.numel()
        return total / max(n, 1)

    def val_loss(net) -> float:
        with torch.no_grad():
            return float(multistep_loss(net, Xv, Vv, Yv))

    with seeded(config.seed, config.threads):
        net, grid, momentum, lr, history = search_and_train(config, fresh_net, epoch, val_loss, "RNN")
    train_time = time.perf_counter() - t0
    model = net.to_runtime(dt=config.dt)
    metrics = rnn_metrics(model, traces, parts, H, "test")
    metrics["rnn_final_val_loss"] = history["val_loss"][-1]
    cfg = asdict(config)
    cfg.update(chosen_momentum=momentum, chosen_lr=lr)
    import hashlib

    h = hashlib.sha256()
    for tr in traces:
        h.update(frame_sha256(tr, ("time_s", *RNN_STATES, *RNN_INPUTS)).encode())
    model.info = {
        "seed": config.seed,
        "training_data_sha256": h.hexdigest(),
        "metrics": metrics,
        "training": {"config": cfg, "windows": {"train": len(wt), "val": len(wv)}, "traces": len(traces),
                     "train_time_s": train_time, "grid": grid.to_dict() if grid is not None else None},
    }
    return RNNTrainResult(model=model, net=net, traces=traces, parts=parts, grid=grid, history=history,
                          metrics=metrics, config=config, train_time_s=train_time)
