r"""The paper's merge rule for the FNN training set, and the soot histogram figure (paper §II-A).

The steady-state mapping set spans open-loop actuator settings with soot far above what the calibrated
engine produces; the transient set was recorded in closed loop with fuel limiting.  The paper trains the
FNN on all transient points plus the steady-state points with soot at most 20 %:

.. math::

    \mathcal D = \mathcal D_{tr} \cup \{ i \in \mathcal D_{ss} : \mathrm{soot}_i \le \mathrm{soot}_{max} \},
    \qquad \mathrm{soot}_{max} = 20\ \%.

:func:`merge_dyno` applies it (``soot_max_steady`` configurable, ``None`` keeps everything);
:func:`plot_soot_histogram` draws Fig. "soot histogram": the soot distribution of both sets with a
log-normal fit (maximum likelihood, location 0).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ConfigurationError, DataError

__all__ = ["MergeInfo", "merge_dyno", "plot_soot_histogram", "lognormal_fit", "SOOT_MAX_STEADY"]

#: the paper's cut-off for steady-state points [% opacity]
SOOT_MAX_STEADY = 20.0


@dataclass(frozen=True)
class MergeInfo:
    """What the merge rule did: rows kept and dropped per kind, and the threshold."""

    soot_max_steady: float | None
    steady_rows: int
    steady_kept: int
    transient_rows: int

    @property
    def steady_dropped(self) -> int:
        """Number of steady-state rows dropped by the soot threshold."""
        return self.steady_rows - self.steady_kept

    def to_dict(self) -> dict[str, Any]:
        """Return the merge statistics as JSON-ready data."""
        return {"soot_max_steady_pct": self.soot_max_steady, "steady_rows": self.steady_rows,
                "steady_kept": self.steady_kept, "steady_dropped": self.steady_dropped,
                "transient_rows": self.transient_rows}


def merge_dyno(steady, transient, soot_max_steady: float | None = SOOT_MAX_STEADY):
    """Merge a steady-state and a transient dyno table with the paper's rule.

    Parameters
    ----------
    steady, transient : pandas.DataFrame or None
        Tables in the dyno schema (``kind`` = steady / transient).  Either may be ``None``.
    soot_max_steady : float or None
        Steady rows with ``soot_pct > soot_max_steady`` are dropped (paper: 20 %); ``None`` keeps all.

    Returns
    -------
    (pandas.DataFrame, MergeInfo)
        The merged table -- transient rows first, then the kept steady rows, each with its ``segment``
        (steady rows ``segment = 0``, transient rows keep theirs or get ``1``) -- and the counts.
    """
    import pandas as pd

    if soot_max_steady is not None and not (np.isfinite(soot_max_steady) and soot_max_steady > 0):
        raise ConfigurationError(f"soot_max_steady: expected a positive number of % or None, got {soot_max_steady!r}")
    parts = []
    n_ss = n_keep = n_tr = 0
    if transient is not None and len(transient):
        tr = transient.copy()
        if not (tr["kind"].astype(str).str.lower() == "transient").all():
            raise DataError("merge_dyno: the transient table has rows whose kind is not 'transient'")
        if "segment" not in tr.columns:
            tr["segment"] = 1
        n_tr = len(tr)
        parts.append(tr)
    if steady is not None and len(steady):
        ss = steady.copy()
        if not (ss["kind"].astype(str).str.lower() == "steady").all():
            raise DataError("merge_dyno: the steady table has rows whose kind is not 'steady'")
        n_ss = len(ss)
        if soot_max_steady is not None:
            ss = ss[ss["soot_pct"].to_numpy(dtype=float) <= soot_max_steady]
        n_keep = len(ss)
        if "segment" not in ss.columns:
            ss["segment"] = 0
        parts.append(ss)
    if not parts:
        raise DataError("merge_dyno: both tables are empty")
    merged = pd.concat(parts, ignore_index=True, sort=False)
    return merged, MergeInfo(soot_max_steady, n_ss, n_keep, n_tr)


def lognormal_fit(x) -> tuple[float, float]:
    """Maximum-likelihood log-normal fit (location 0) of positive samples: ``(mu, sigma)`` of ``log x``."""
    x = np.asarray(x, dtype=float)
    x = x[np.isfinite(x) & (x > 0)]
    if x.size < 2:
        return float("nan"), float("nan")
    lx = np.log(x)
    return float(lx.mean()), float(lx.std())


def plot_soot_histogram(steady, transient, path: str | os.PathLike,
                        soot_max_steady: float | None = SOOT_MAX_STEADY, dpi: int = 90) -> Path:
    """Plot the paper's Fig. "soot histogram" (PNG, written atomically).

    Soot of (a) the steady-state and (b) the transient set, with a log-normal distribution fit and the
    merge threshold.
    """
    import matplotlib

    if os.environ.get("MPLBACKEND") is None:
        matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..io import atomic_path

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.4))
    for ax, (label, df) in zip(axes, (("(a) steady-state", steady), ("(b) transient", transient))):
        if df is None or len(df) == 0:
            ax.set_visible(False)
            continue
        s = df["soot_pct"].to_numpy(dtype=float)
        bins = np.linspace(0.0, max(float(np.max(s)), 1e-3) * 1.02, 40)
        ax.hist(s, bins=bins, density=True, color="0.7", edgecolor="0.3", lw=0.5, label=f"data (n={s.size})")
        mu, sig = lognormal_fit(s)
        if np.isfinite(mu) and sig > 0:
            xs = np.linspace(max(bins[1] * 0.05, 1e-4), bins[-1], 300)
            pdf = np.exp(-(np.log(xs) - mu) ** 2 / (2 * sig ** 2)) / (xs * sig * np.sqrt(2 * np.pi))
            ax.plot(xs, pdf, "b-", lw=1.2, label=f"log-normal fit (median {np.exp(mu):.2g} %)")
        if label.startswith("(a)") and soot_max_steady is not None and soot_max_steady < bins[-1]:
            ax.axvline(soot_max_steady, color="r", ls="--", lw=1, label=f"cut-off {soot_max_steady:g} %")
        ax.set_xlabel("soot [% opacity]")
        ax.set_ylabel("density")
        ax.set_title(label)
        ax.legend(fontsize=7)
    fig.tight_layout()
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=dpi, format=path.suffix.lstrip(".") or "png")
    plt.close(fig)
    return path
