"""``lmpc cycle show NAME [--plot FILE.png] [--json]``: summary (and plot) of a drive cycle."""

from __future__ import annotations

import json
import math
from pathlib import Path


def register(sub) -> None:
    """Add ``lmpc cycle show`` (summary or plot of a drive cycle) to the subparsers ``sub``."""
    p = sub.add_parser("cycle", help="drive cycles: show a summary or plot of WHTC, FTP, case-study or a CSV")
    csub = p.add_subparsers(dest="cycle_command", metavar="SUBCOMMAND")
    show = csub.add_parser("show", help="print the summary of a cycle (and optionally plot it)")
    show.add_argument("name", help="'whtc', 'ftp', 'case-study' or a CSV path (time_s, speed_rpm, "
                                   "torque_nm|torque_pct|fuel_mg)")
    show.add_argument("--plot", metavar="FILE.png", help="write a plot of speed, torque and fuel over time")
    show.add_argument("--json", action="store_true", help="print the summary as JSON")
    show.add_argument("--ftp-file", metavar="PATH", help="the FTP table (40 CFR 86 App. I (f)(2) layout); "
                                                         "default $LMPC_HOME/cycles/ftp_hd.csv")
    show.add_argument("--dt", type=float, metavar="S", help="resample to this step first [s]")
    show.set_defaults(func=_show)
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])


def _show(args) -> int:
    from ..cycles import load_cycle
    from ..errors import ConfigurationError

    if args.dt is not None and not (math.isfinite(args.dt) and args.dt > 0):
        raise ConfigurationError(f"--dt: expected a resampling step > 0 seconds, got {args.dt:g}")
    cycle = load_cycle(args.name, ftp_path=args.ftp_file)
    if args.dt is not None:
        if args.dt > cycle.duration:
            raise ConfigurationError(f"--dt: expected a step no longer than the cycle ({cycle.duration:g} s), "
                                     f"got {args.dt:g}")
        cycle = cycle.resample(args.dt)
    summary = cycle.summary()
    if args.plot:
        summary["plot"] = str(plot_cycle(cycle, args.plot))
    if args.json:
        print(json.dumps(summary, indent=2, default=str))
    else:
        import pandas as pd

        vals = [f"{v:.6g}" if isinstance(v, float) and math.isfinite(v) else str(v) for v in summary.values()]
        print(pd.DataFrame({"field": list(summary), "value": vals}).to_markdown(index=False))
    return 0


def plot_cycle(cycle, path) -> Path:
    """Plot speed, torque and fuel of ``cycle`` over time into ``path`` (matplotlib, Agg backend)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..io import atomic_path

    fig, axes = plt.subplots(3, 1, sharex=True, figsize=(10, 7))
    axes[0].plot(cycle.time, cycle.n_e, lw=0.8)
    axes[0].set_ylabel("speed [rpm]")
    if cycle.torque is not None:
        axes[1].plot(cycle.time, cycle.torque, lw=0.8)
        if cycle.motoring.any():
            axes[1].plot(cycle.time[cycle.motoring], cycle.torque[cycle.motoring], ".", ms=2, label="motoring")
            axes[1].legend(loc="upper right")
    else:
        axes[1].text(0.5, 0.5, "torque not available (no envelope)", ha="center", va="center",
                     transform=axes[1].transAxes)
    axes[1].set_ylabel("torque [N m]")
    axes[2].plot(cycle.time, cycle.w_inj_trg, lw=0.8)
    axes[2].set_ylabel("fuel [mg/stroke]")
    axes[2].set_xlabel("time [s]")
    fig.suptitle(f"{cycle.name}: {cycle.duration:.0f} s")
    fig.tight_layout()
    path = Path(path)
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
    return path
