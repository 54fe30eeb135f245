r"""Training of the FNN emission model as in the paper (§II-A).

Pipeline (:func:`train_fnn`):

1. **Merge rule** -- steady-state rows with soot above ``soot_max_steady`` (paper: 20 %) are dropped;
   all transient rows are kept.
2. **Split** (seeded, :func:`split_fnn`) -- held-out *test* rows per kind: for transient data the last
   ``test_fraction`` of every transient segment (``transient_split="tail"``, default: a contiguous,
   unseen stretch of driving, as the paper's prediction figure shows) or a random subset
   (``"random"``); for steady data a random subset.  A random ``val_fraction`` of the remaining rows is the
   validation set used by the grid search and for monitoring.
3. **Normalisation** from the training rows: inputs standardised, :math:`z = (v - \mu)/\sigma`; outputs
   scaled by their standard deviation without offset, :math:`y_n = y/\sigma_y`, so that the ReLU on the
   output layer means non-negative emissions.  The loss is the MSE of the normalised outputs
   :math:`\frac{1}{|\mathcal D|}\sum_i \|f(z_i) - y_{n,i}\|^2 / 2` (mean over the two outputs; with raw ppm
   the loss would ignore soot).
4. **Grid search** over :math:`(\rho, \lambda)`: one epoch per grid point from the same seeded
   initialisation and batch order, validation MSE per point; selection = grid minimum; figure
   :func:`lmpc.training.common.plot_grid`.
5. **Training** with the selected setting: batch SGD with momentum, step decay :math:`\gamma = 0.5` every
   100 epochs, 1000 epochs, batch 40, MSE loss, tqdm progress bar.
6. **Accuracy**: mean absolute errors on the held-out transient and steady-state rows (physical units).

Everything is in :class:`FNNTrainConfig`; ``FNNTrainConfig.tiny()`` runs in about a second for CI.
"""

from __future__ import annotations

import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..data.schema import FNN_INPUTS, FNN_OUTPUTS, load_dyno, segments, validate_dyno
from ..errors import ConfigurationError, DataError
from ..nn.fnn import FNN
from .common import (
    GridSearchResult,
    frame_sha256,
    iterate_batches,
    save_artifact,
    search_and_train,
    seeded,
)
from .torch_nets import TorchFNN

__all__ = ["FNNTrainConfig", "FNNSplit", "FNNTrainResult", "split_fnn", "train_fnn", "fnn_metrics",
           "plot_fnn_predictions"]


@dataclass
class FNNTrainConfig:
    """Configuration of :func:`train_fnn` (defaults = the paper's procedure)."""

    hidden: tuple[int, ...] = (64, 64, 32)
    output_relu: bool = True
    soot_max_steady: float | None = 20.0
    test_fraction: float = 0.15
    val_fraction: float = 0.15
    transient_split: str = "tail"          # "tail" | "random"
    grid_momenta: tuple[float, ...] = (0.0, 0.3, 0.5, 0.7, 0.8, 0.9, 0.95, 0.99)
    grid_lrs: tuple[float, ...] = (1e-3, 3e-3, 1e-2, 3e-2, 1e-1, 3e-1)
    grid: bool = True                      # False: use momentum / lr below
    momentum: float = 0.9
    lr: float = 1e-2
    optimizer: str = "sgd"
    epochs: int = 1000
    batch_size: int = 40
    lr_step_epochs: int = 100
    lr_gamma: float = 0.5
    eval_every: int = 10
    seed: int = 0
    threads: int | None = 1
    progress: bool = True

    @classmethod
    def tiny(cls, **kw) -> FNNTrainConfig:
        """Return a configuration for tests and CI (2x2 grid, a few epochs, no progress bar)."""
        base: dict[str, Any] = dict(hidden=(16, 16, 8), grid_momenta=(0.5, 0.9), grid_lrs=(1e-2, 3e-2), epochs=20,
                    lr_step_epochs=10, eval_every=5, progress=False)
        base.update(kw)
        return cls(**base)

    def validate(self) -> None:
        """Check the configuration; raise :class:`~lmpc.errors.ConfigurationError` naming the bad field."""
        if self.transient_split not in ("tail", "random"):
            raise ConfigurationError(f"transient_split={self.transient_split!r}: expected 'tail' or 'random'")
        for name in ("test_fraction", "val_fraction"):
            v = getattr(self, name)
            if not 0.0 <= v < 1.0:
                raise ConfigurationError(f"{name}={v}: expected a fraction in [0, 1)")
        if self.test_fraction + self.val_fraction >= 1.0:
            raise ConfigurationError(f"test_fraction + val_fraction = {self.test_fraction + self.val_fraction}: "
                                     "expected < 1")
        for name in ("epochs", "batch_size", "lr_step_epochs", "eval_every"):
            if int(getattr(self, name)) < 1:
                raise ConfigurationError(f"{name}={getattr(self, name)}: expected a positive integer")


@dataclass
class FNNSplit:
    """Row indices (into the merged table) of the training, validation and test sets."""

    train: np.ndarray
    val: np.ndarray
    test: np.ndarray


@dataclass
class FNNTrainResult:
    """What :func:`train_fnn` returns."""

    model: FNN
    net: TorchFNN
    data: Any                               # the merged, validated table (pandas.DataFrame)
    split: FNNSplit
    grid: GridSearchResult | None
    history: dict[str, list[float]]
    metrics: dict[str, float]
    config: FNNTrainConfig
    train_time_s: float = 0.0
    extras: dict[str, Any] = field(default_factory=dict)

    def save(self, directory: str | os.PathLike, figures: bool = True) -> Path:
        """Save the model artifact (and the grid / prediction figures) to ``directory``."""
        directory = Path(directory)
        path = save_artifact(self.model, directory, self.grid, "fnn", figures)
        if figures:
            plot_fnn_predictions(self, directory / "fnn_prediction.png")
        return path


def split_fnn(df, config: FNNTrainConfig) -> FNNSplit:
    """Seeded train / validation / test split of a validated table (see the module docstring)."""
    config.validate()
    rng = np.random.default_rng(config.seed)
    kinds = df["kind"].to_numpy()
    seg = segments(df)
    test: list[np.ndarray] = []
    rest: list[np.ndarray] = []
    for kind in ("transient", "steady"):
        rows = np.flatnonzero(kinds == kind)
        if rows.size == 0:
            continue
        if kind == "transient" and config.transient_split == "tail":
            for s in np.unique(seg[rows]):
                r = rows[seg[rows] == s]
                r = r[np.argsort(df["time_s"].to_numpy()[r], kind="stable")]
                k = int(round(config.test_fraction * r.size))
                test.append(r[r.size - k:])
                rest.append(r[:r.size - k])
        else:
            r = rng.permutation(rows)
            k = int(round(config.test_fraction * r.size))
            test.append(np.sort(r[:k]))
            rest.append(np.sort(r[k:]))
    rest_all = np.concatenate(rest) if rest else np.empty(0, dtype=int)
    perm = rng.permutation(rest_all)
    n_val = int(round(config.val_fraction / (1.0 - config.test_fraction) * perm.size)) if perm.size else 0
    val, train = np.sort(perm[:n_val]), np.sort(perm[n_val:])
    if train.size == 0:
        raise DataError(f"FNN data: no training rows left after the split ({len(df)} rows)")
    return FNNSplit(train=train, val=val, test=np.sort(np.concatenate(test)) if test else np.empty(0, dtype=int))


def _mse(net: TorchFNN, Z: torch.Tensor, Y: torch.Tensor) -> float:
    if Z.shape[0] == 0:
        return float("nan")
    with torch.no_grad():
        return float(torch.mean((net(Z) - Y) ** 2))


def _epoch(net, opt, Z, Y, batch_size, gen) -> float:
    total, n = 0.0, 0
    for idx in iterate_batches(Z.shape[0], batch_size, gen):
        opt.zero_grad(set_to_none=True)
        loss = torch.mean((net(Z[idx]) - Y[idx]) ** 2)
        loss.backward()
        opt.step()
        total += float(loss.detach()) * idx.numel()
        n += idx.numel()
    return total / max(n, 1)


def fnn_metrics(model: FNN, df, split: FNNSplit) -> dict[str, float]:
    """Mean absolute errors [ppm, %] on the held-out transient and steady rows (and on all test rows)."""
    out: dict[str, float] = {}
    kinds = df["kind"].to_numpy()
    for name, rows in (("test", split.test), ("val", split.val), ("train", split.train)):
        for kind in ("transient", "steady"):
            r = rows[kinds[rows] == kind]
            if r.size == 0:
                continue
            pred = model.predict(df[list(FNN_INPUTS)].to_numpy()[r])
            meas = df[list(FNN_OUTPUTS)].to_numpy()[r]
            mae = np.mean(np.abs(pred - meas), axis=0)
            prefix = "fnn_mae" if name == "test" else f"fnn_{name}_mae"
            out[f"{prefix}_nox_ppm_{kind}"] = float(mae[0])
            out[f"{prefix}_soot_pct_{kind}"] = float(mae[1])
            if name == "test":
                out[f"fnn_test_rows_{kind}"] = int(r.size)
    return out


def _checked_split(split: FNNSplit, n: int) -> FNNSplit:
    """Return ``split`` as integer arrays after checking its indices against a table of ``n`` rows."""
    out = {}
    for name in ("train", "val", "test"):
        a = np.asarray(getattr(split, name))
        if a.ndim != 1 or (a.size and (a.dtype.kind not in "iu" or a.min() < 0 or a.max() >= n)):
            raise ConfigurationError(f"train_fnn: split.{name} must be a 1-D array of row indices in [0, {n}), "
                                     f"got shape {a.shape} dtype {a.dtype}")
        out[name] = a.astype(int)
    if out["train"].size == 0:
        raise ConfigurationError("train_fnn: split.train is empty")
    return FNNSplit(**out)


def train_fnn(data, config: FNNTrainConfig | None = None, *, split: FNNSplit | None = None) -> FNNTrainResult:
    """Train the FNN on a dyno table (DataFrame) or file (CSV / Parquet) in the dyno schema.

    Same ``config.seed`` and data give the same weights (deterministic torch algorithms, seeded
    initialisation and batch order, ``config.threads`` intra-op threads).

    ``split`` (row indices into ``data``) replaces the seeded split of :func:`split_fnn`, so that a study can
    hold the validation and test rows fixed while it changes the training rows
    (:func:`lmpc.studies.model_limits.fnn_learning_curve`); steady rows above ``config.soot_max_steady`` are
    dropped from it as from the table.
    """
    config = config or FNNTrainConfig()
    config.validate()
    t0 = time.perf_counter()
    if isinstance(data, (str, os.PathLike)):
        df = load_dyno(data, require="fnn")
    else:
        df = validate_dyno(data, source="train_fnn(data)", require="fnn")
    if split is not None:
        split = _checked_split(split, len(df))
    if config.soot_max_steady is not None:
        keep = (~((df["kind"] == "steady") & (df["soot_pct"] > config.soot_max_steady))).to_numpy()
        df = df[keep].reset_index(drop=True)
        if split is not None:
            new = np.cumsum(keep) - 1          # old row -> new row (for the rows kept)
            split = FNNSplit(**{k: new[a[keep[a]]] for k, a in
                                (("train", split.train), ("val", split.val), ("test", split.test))})
    if split is None:
        split = split_fnn(df, config)
    V = df[list(FNN_INPUTS)].to_numpy(dtype=float)
    Yp = df[list(FNN_OUTPUTS)].to_numpy(dtype=float)
    mu = V[split.train].mean(axis=0)
    sd = V[split.train].std(axis=0)
    sd = np.where(sd > 1e-9 * np.maximum(1.0, np.abs(mu)), sd, 1.0)
    ysd = Yp[split.train].std(axis=0)
    ysd = np.where(ysd > 1e-12, ysd, 1.0)
    y_off = np.zeros(2)
    sizes = (len(FNN_INPUTS), *config.hidden, len(FNN_OUTPUTS))

    Z = torch.as_tensor((V - mu) / sd)
    Yn = torch.as_tensor((Yp - y_off) / ysd)
    Zt, Yt = Z[split.train], Yn[split.train]
    Zv, Yv = Z[split.val], Yn[split.val]
    if Zv.shape[0] == 0:
        Zv, Yv = Zt, Yt                     # no validation rows: monitor the training loss

    def fresh_net() -> TorchFNN:
        torch.manual_seed(config.seed)
        return TorchFNN(sizes, mu, sd, y_off, ysd, output_relu=config.output_relu)

    with seeded(config.seed, config.threads):
        net, grid, momentum, lr, history = search_and_train(
            config, fresh_net, lambda net, opt, gen: _epoch(net, opt, Zt, Yt, config.batch_size, gen),
            lambda net: _mse(net, Zv, Yv), "FNN")

    train_time = time.perf_counter() - t0
    model = net.to_runtime()
    metrics = fnn_metrics(model, df, split)
    metrics["fnn_final_val_mse"] = history["val_loss"][-1]
    cfg = asdict(config)
    cfg.update(chosen_momentum=momentum, chosen_lr=lr)
    model.info = {
        "seed": config.seed,
        "training_data_sha256": frame_sha256(df, ("time_s", "kind", *FNN_INPUTS, *FNN_OUTPUTS)),
        "metrics": metrics,
        "training": {"config": cfg, "rows": {"train": int(split.train.size), "val": int(split.val.size),
                                             "test": int(split.test.size)},
                     "train_time_s": train_time,
                     "grid": grid.to_dict() if grid is not None else None},
    }
    return FNNTrainResult(model=model, net=net, data=df, split=split, grid=grid, history=history,
                          metrics=metrics, config=config, train_time_s=train_time)


def plot_fnn_predictions(result: FNNTrainResult, path: str | os.PathLike) -> Path:
    """Plot the paper's Fig. "NN prediction" to ``path`` (written atomically); return the path.

    Predicted vs measured NOx and soot on the held-out transient (lines over time) and steady-state
    (markers over the point index) rows.
    """
    from ..io import atomic_path
    from .common import pyplot

    plt = pyplot()
    df, split, model = result.data, result.split, result.model
    kinds = df["kind"].to_numpy()
    fig, axes = plt.subplots(2, 2, figsize=(11, 6))
    for col, kind in enumerate(("transient", "steady")):
        r = split.test[kinds[split.test] == kind]
        if r.size == 0:
            for row in range(2):
                axes[row, col].set_visible(False)
            continue
        pred = model.predict(df[list(FNN_INPUTS)].to_numpy()[r])
        meas = df[list(FNN_OUTPUTS)].to_numpy()[r]
        x = df["time_s"].to_numpy()[r] if kind == "transient" else np.arange(r.size)
        for row, (name, unit) in enumerate((("NOx", "ppm"), ("soot", "%"))):
            ax = axes[row, col]
            if kind == "transient":
                ax.plot(x, meas[:, row], "r-", lw=1.0, label="measured")
                ax.plot(x, pred[:, row], "b--", lw=1.0, label="FNN")
                ax.set_xlabel("time [s]")
            else:
                ax.plot(x, meas[:, row], "ro", mfc="none", label="measured")
                ax.plot(x, pred[:, row], "bx", label="FNN")
                ax.set_xlabel("test point")
            mae = float(np.mean(np.abs(pred[:, row] - meas[:, row])))
            ax.set_title(f"{kind}: {name} (MAE {mae:.3g} {unit})")
            ax.set_ylabel(f"{name} [{unit}]")
            ax.legend(fontsize=8)
    fig.tight_layout()
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=120, format=path.suffix.lstrip(".") or "png")
    plt.close(fig)
    return path
