r"""Shared training machinery: seeding, the (momentum, learning-rate) grid search, figures, data hashes.

The paper's optimiser is batch SGD with momentum,

.. math::

    \theta_{k+1} = \theta_k - \lambda d_k,\qquad d_k = \nabla_\theta \mathcal L(\mathcal D_k|\theta_k) + \rho\,d_{k-1},
    \qquad d_0 = \nabla_\theta \mathcal L(\mathcal D_0|\theta_0),

which is exactly ``torch.optim.SGD(lr=λ, momentum=ρ, dampening=0, nesterov=False)``.  The
hyperparameter search trains, for every grid point :math:`(\rho, \lambda)`, the same seeded initial network
for one epoch (same batch order) and records the validation MSE (:func:`grid_search`).
"""

from __future__ import annotations

import contextlib
import hashlib
import math
import os
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..errors import ConfigurationError

__all__ = ["seeded", "GridSearchResult", "grid_search", "make_optimizer", "frame_sha256", "plot_grid",
           "iterate_batches"]


@contextlib.contextmanager
def seeded(seed: int, threads: int | None = 1) -> Iterator[torch.Generator]:
    """Seed torch and NumPy, force deterministic algorithms and ``threads`` intra-op threads for the block.

    Yields a ``torch.Generator`` seeded with ``seed`` for batch shuffling.  The previous thread count and
    determinism flag are restored afterwards.
    """
    prev_threads = torch.get_num_threads()
    prev_det = torch.are_deterministic_algorithms_enabled()
    try:
        if threads:
            torch.set_num_threads(int(threads))
        torch.use_deterministic_algorithms(True)
        torch.manual_seed(seed)
        np.random.seed(seed % (2**32))
        gen = torch.Generator().manual_seed(seed)
        yield gen
    finally:
        torch.set_num_threads(prev_threads)
        torch.use_deterministic_algorithms(prev_det)


def iterate_batches(n: int, batch_size: int, gen: torch.Generator, shuffle: bool = True) -> list[torch.Tensor]:
    """Disjoint index batches covering ``range(n)`` (the last one may be smaller)."""
    idx = torch.randperm(n, generator=gen) if shuffle else torch.arange(n)
    return list(torch.split(idx, batch_size))


def make_optimizer(params, name: str, lr: float, momentum: float) -> torch.optim.Optimizer:
    """``"sgd"`` (the paper: SGD with momentum, no dampening) or ``"adam"`` (``momentum`` = beta1)."""
    if name == "sgd":
        return torch.optim.SGD(params, lr=lr, momentum=momentum)
    if name == "adam":
        return torch.optim.Adam(params, lr=lr, betas=(momentum, 0.999))
    raise ConfigurationError(f"optimizer={name!r}: expected 'sgd' or 'adam'")


@dataclass
class GridSearchResult:
    """Validation loss on the (momentum, learning rate) grid.

    Attributes
    ----------
    momenta, lrs : ndarray
        Grid axes (ρ and λ).
    val_loss : ndarray, shape (len(lrs), len(momenta))
        Validation MSE after one epoch (``inf`` where training diverged).
    best_momentum, best_lr : float
        The selected setting: the grid minimum.
    best_lrs : list of float
        The three learning rates with the smallest loss over all momenta (the paper's panel (b)).
    """

    momenta: np.ndarray
    lrs: np.ndarray
    val_loss: np.ndarray
    best_momentum: float
    best_lr: float
    best_lrs: list[float] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        """Return the grid search as JSON-ready data (non-finite losses as ``None``)."""
        return {"momenta": self.momenta.tolist(), "lrs": self.lrs.tolist(),
                "val_loss": [[(v if math.isfinite(v) else None) for v in row] for row in self.val_loss.tolist()],
                "best_momentum": self.best_momentum, "best_lr": self.best_lr, "best_lrs": self.best_lrs}


def grid_search(momenta: Sequence[float], lrs: Sequence[float],
                run_point: Callable[[float, float], float], progress: bool = False,
                desc: str = "grid") -> GridSearchResult:
    """Evaluate ``run_point(momentum, lr) -> validation loss`` on the grid and select the minimum.

    ``run_point`` must itself start from the same seeded initialisation at every call.
    """
    mom = np.asarray(momenta, dtype=float)
    lr_grid = np.asarray(lrs, dtype=float)
    if mom.size == 0 or lr_grid.size == 0:
        raise ConfigurationError(f"grid: expected non-empty momenta and lrs, got {mom.size} and {lr_grid.size}")
    loss = np.full((lr_grid.size, mom.size), np.inf)
    points = [(i, j) for i in range(lr_grid.size) for j in range(mom.size)]
    from tqdm.auto import tqdm

    for i, j in tqdm(points, desc=desc, disable=not progress, leave=False):
        v = float(run_point(float(mom[j]), float(lr_grid[i])))
        loss[i, j] = v if math.isfinite(v) else np.inf
    if not np.isfinite(loss).any():
        raise ConfigurationError("grid search: training diverged at every (momentum, lr) grid point; "
                                 "lower the learning rates")
    i, j = np.unravel_index(int(np.argmin(loss)), loss.shape)
    per_lr = loss.min(axis=1)
    order = np.argsort(per_lr, kind="stable")
    best_lrs = [float(lr_grid[k]) for k in order[:3] if np.isfinite(per_lr[k])]
    return GridSearchResult(mom, lr_grid, loss, float(mom[j]), float(lr_grid[i]), best_lrs)


def frame_sha256(df, columns: Sequence[str]) -> str:
    """sha256 of the given columns of a table (float64 bytes of numeric columns, UTF-8 of text columns)."""
    h = hashlib.sha256()
    h.update(str(len(df)).encode())
    for c in columns:
        h.update(c.encode())
        s = df[c]
        if s.dtype.kind in "fiub":
            h.update(np.ascontiguousarray(s.to_numpy(dtype="<f8")).tobytes())
        else:
            h.update("\x00".join(map(str, s.tolist())).encode())
    return h.hexdigest()


def pyplot():
    """Return ``matplotlib.pyplot`` (imported on first use; the Agg backend unless ``MPLBACKEND`` is set)."""
    import matplotlib

    if os.environ.get("MPLBACKEND") is None:
        matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_grid(grid: GridSearchResult, path: str | os.PathLike, title: str = "") -> Path:
    """Plot the paper's Fig. "hyperparameter tuning" to ``path`` (written atomically); return the path.

    (a) heat map of the validation loss over (ρ, λ), (b) validation loss versus ρ for the three best
    learning rates.
    """
    from ..io import atomic_path

    plt = pyplot()
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 4))
    L = np.where(np.isfinite(grid.val_loss), grid.val_loss, np.nan)
    im = ax1.imshow(np.log10(L), origin="lower", aspect="auto", cmap="viridis")
    ax1.set_xticks(range(grid.momenta.size), [f"{m:g}" for m in grid.momenta], rotation=45)
    ax1.set_yticks(range(grid.lrs.size), [f"{v:.2g}" for v in grid.lrs])
    ax1.set_xlabel("momentum ρ")
    ax1.set_ylabel("learning rate λ")
    ax1.set_title("(a) log10 validation loss")
    fig.colorbar(im, ax=ax1)
    for lr in grid.best_lrs:
        i = int(np.flatnonzero(grid.lrs == lr)[0])
        ax2.plot(grid.momenta, L[i], marker="o", label=f"λ = {lr:.3g}")
    ax2.set_xlabel("momentum ρ")
    ax2.set_ylabel("validation loss (MSE)")
    ax2.set_yscale("log")
    ax2.set_title("(b) loss vs ρ, best three λ")
    ax2.legend()
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=120, format=path.suffix.lstrip(".") or "png")
    plt.close(fig)
    return path


def save_artifact(model, directory: Path, grid: GridSearchResult | None, kind: str, figures: bool) -> Path:
    """Save a trained network with its grid search; return the manifest path.

    The network goes through :func:`lmpc.nn.artifact.save_model`, the grid search to ``grid.json`` and,
    with ``figures``, ``<kind>_grid.png``.
    """
    from ..io import write_json_atomic
    from ..nn.artifact import save_model

    path = save_model(model, directory)
    if grid is not None:
        write_json_atomic(directory / "grid.json", grid.to_dict())
        if figures:
            plot_grid(grid, directory / f"{kind}_grid.png", title=f"{kind.upper()} hyperparameter search")
    return path


def search_and_train(config, fresh_net, epoch, val_loss, name: str):
    """Run the paper's training procedure, shared by the FNN and the RNN.

    With ``config.grid``: one epoch per (momentum, learning rate) grid point from a fresh network, the
    setting with the lowest validation loss is kept; then ``config.epochs`` epochs with step decay
    (``lr_gamma`` every ``lr_step_epochs``), the validation loss every ``eval_every`` epochs, a progress bar.
    ``epoch(net, opt, generator) -> train loss`` and ``val_loss(net) -> float`` define the data.
    Returns ``(net, grid, momentum, lr, history)``.
    """
    from tqdm.auto import tqdm

    grid = None
    if config.grid:
        def run_point(momentum: float, lr: float) -> float:
            net = fresh_net()
            opt = make_optimizer(net.parameters(), config.optimizer, lr, momentum)
            epoch(net, opt, torch.Generator().manual_seed(config.seed))
            return val_loss(net)

        grid = grid_search(config.grid_momenta, config.grid_lrs, run_point, progress=config.progress,
                           desc=f"{name} grid")
        momentum, lr = grid.best_momentum, grid.best_lr
    else:
        momentum, lr = config.momentum, config.lr
    net = fresh_net()
    opt = make_optimizer(net.parameters(), config.optimizer, lr, momentum)
    sched = torch.optim.lr_scheduler.StepLR(opt, step_size=config.lr_step_epochs, gamma=config.lr_gamma)
    gen = torch.Generator().manual_seed(config.seed + 1)
    history: dict[str, list[float]] = {"epoch": [], "train_loss": [], "val_loss": []}
    bar = tqdm(range(config.epochs), desc=f"{name} train", disable=not config.progress)
    for ep in bar:
        tl = epoch(net, opt, gen)
        sched.step()
        if (ep + 1) % config.eval_every == 0 or ep + 1 == config.epochs:
            vl = val_loss(net)
            history["epoch"].append(ep + 1)
            history["train_loss"].append(tl)
            history["val_loss"].append(vl)
            bar.set_postfix(train=f"{tl:.3g}", val=f"{vl:.3g}")
    bar.close()
    return net, grid, momentum, lr, history
