"""``lmpc airpath run``: the airpath MPC in the closed loop over a trace (thin wrapper over the library)."""

from __future__ import annotations

import json


def register(sub) -> None:
    """Add ``lmpc airpath run`` (the airpath MPC in the closed loop) to the subparsers ``sub``."""
    p = sub.add_parser("airpath", help="airpath MPC (feed-forward + feedback rate-based) in the closed loop")
    ps = p.add_subparsers(dest="airpath_command", metavar="ACTION")
    r = ps.add_parser("run", help="the airpath MPC tracking the calibration-map set-points over a cycle")
    r.add_argument("--cycle", default="case-study", help="case-study, whtc, ftp, seeded-SEED or a CSV path")
    r.add_argument("--solver", default="osqp", help="QP backend (osqp, clarabel, qpsolvers:daqp, ...) or ipopt")
    r.add_argument("--condensed", action="store_true", help="solve the condensed QP")
    r.add_argument("--horizon", type=int, default=10, help="horizon N (20 ms steps)")
    r.add_argument("--delays", choices=("states", "none"), default="states", help="actuator delays as model states")
    r.add_argument("--t-start", type=float, default=None, metavar="S", help="start of the excerpt [s] (default: cycle start)")
    r.add_argument("--duration", type=float, default=None, metavar="S", help="length of the excerpt [s] (default: to the end)")
    r.add_argument("--plot", default=None, help="write the tracking figure to this file (.png)")
    r.add_argument("--out", default=None, help="save the run (Parquet + manifest) in this folder")
    r.add_argument("--json", action="store_true", help="print only the JSON summary on stdout")
    r.add_argument("--no-progress", action="store_true", help="no progress bar")
    r.set_defaults(func=_run)
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])


def _run(args) -> int:
    from ..control.airpath import AirpathMPC
    from ..cycles import load_cycle
    from ..sim import run_closed_loop
    from ..sim.metrics import tracking_metrics

    cyc = load_cycle(args.cycle)
    if args.solver == "ipopt":
        ctrl = AirpathMPC(N=args.horizon, variant="ipopt", delays=args.delays)
    else:
        ctrl = AirpathMPC(N=args.horizon, solver=args.solver, condensed=args.condensed, delays=args.delays)
    res = run_closed_loop(cyc, ctrl, t_start=args.t_start, duration=args.duration, progress=not args.no_progress)
    summary = {"cycle": cyc.name, "solver": args.solver, **tracking_metrics(res), "airpath": res.layer_stats("airpath"),
               "realtime_factor": res.config["realtime_factor"], "events": len(res.events)}
    if args.plot:
        from ..studies.plots import plot_airpath_tracking

        plot_airpath_tracking(res, args.plot, title=f"airpath MPC ({args.solver}) on {cyc.name}")
        summary["plot"] = args.plot
    if args.out:
        res.save(args.out)
        summary["out"] = args.out
    if args.json:
        print(json.dumps(summary, indent=1, default=float))
    else:
        for k, v in summary.items():
            if isinstance(v, dict):
                v = ", ".join(f"{a}={b:.4g}" if isinstance(b, float) else f"{a}={b}" for a, b in v.items())
            print(f"{k}: {v:.6g}" if isinstance(v, float) else f"{k}: {v}")
    return 0
