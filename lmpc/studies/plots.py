"""Shared plotting helpers (matplotlib imported lazily, Agg backend when no display is set)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

__all__ = ["pyplot", "plot_airpath_tracking", "save_figure"]


def pyplot():
    """``matplotlib.pyplot`` with the Agg backend unless a backend is already chosen."""
    import matplotlib

    if matplotlib.get_backend().lower() not in ("agg",) and "inline" not in matplotlib.get_backend():
        try:
            matplotlib.use("Agg")
        except Exception:  # pragma: no cover - a backend is already active
            pass
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig, path: str | Path, dpi: int = 120) -> Path:
    """Save ``fig`` atomically (PNG/PDF/SVG by suffix) and close it."""
    from ..io import write_atomic

    path = Path(path)
    write_atomic(path, lambda p: fig.savefig(p, dpi=dpi, bbox_inches="tight", format=path.suffix.lstrip(".") or "png"))
    pyplot().close(fig)
    return path


def plot_airpath_tracking(result: Any, path: str | Path | None = None, *, title: str | None = None):
    """Plot the tracking figure of a closed-loop run; return the figure (saved to ``path`` when given).

    p_im and chi_egr (actual, set-point, map target), EGR and VGT commands (total, feed-forward part), fuel.
    """
    plt = pyplot()
    t = result.t
    fig, ax = plt.subplots(4, 1, figsize=(9, 9), sharex=True)
    ax[0].plot(t, result["p_im_kpa"], label="p_im actual")
    ax[0].plot(t, result["p_im_ref_kpa"], "--", label="set-point")
    ax[0].set_ylabel("p_im [kPa]")
    ax[1].plot(t, result["chi_egr"], label="chi_egr actual")
    ax[1].plot(t, result["chi_ref"], "--", label="set-point")
    ax[1].set_ylabel("chi_egr [-]")
    ax[2].plot(t, result["u_egr_cmd"], label="EGR command")
    ax[2].plot(t, result["u_vgt_cmd"], label="VGT command")
    if "u_egr_ff" in result:
        ax[2].plot(t, result["u_egr_ff"], ":", label="EGR feed-forward")
        ax[2].plot(t, result["u_vgt_ff"], ":", label="VGT feed-forward")
    ax[2].set_ylabel("actuator [%]")
    ax[3].plot(t, result["w_inj_mg"], label="fuel injected")
    ax[3].plot(t, result["n_e"] / 10.0, label="N_e / 10 [rpm]")
    ax[3].set_ylabel("w_inj [mg] / speed")
    ax[3].set_xlabel("t [s]")
    for a in ax:
        a.grid(True, alpha=0.3)
        a.legend(loc="best", fontsize=8)
    if title:
        ax[0].set_title(title)
    fig.tight_layout()
    if path is not None:
        save_figure(fig, path)
    return fig
