"""``lmpc realtime``: the closed loop paced to the wall clock on 2 cores (:mod:`lmpc.sim.realtime`).

``lmpc realtime --cycle whtc --scenario B --variant rti --solver osqp --speedup 1 [--duration S] [--search]``
prints the per-task deadline misses, latency and jitter, CPU use per process (and, with ``--search``, the
largest speed-up without a deadline miss on the excerpt); ``--json`` prints only the JSON object.
"""

from __future__ import annotations

import json
import logging

log = logging.getLogger("lmpc.cli")


def register(sub) -> None:
    """Add ``lmpc realtime`` (one scenario paced to the wall clock) to the subparsers ``sub``."""
    p = sub.add_parser("realtime", help="run one scenario in real time (EMPC on its own core) and report deadlines")
    p.add_argument("case", nargs="?", default=None, metavar="CASE",
                   help="case file (TOML, lmpc.case) or a shipped case; the options below override it")
    p.add_argument("--cycle", default=None, help="whtc, case-study, ftp or a CSV path (default: whtc)")
    p.add_argument("--scenario", default=None, help="A, B, C, D, baseline or a TOML file (default: B)")
    p.add_argument("--variant", default=None, choices=["lti", "rti", "sqp", "ipopt"], help="EMPC variant (default: rti)")
    p.add_argument("--solver", default=None, help="QP backend of the EMPC and of the airpath MPC (default: osqp)")
    p.add_argument("--airpath-variant", default=None, choices=["qp", "ipopt"], help="airpath MPC variant (default: qp)")
    p.add_argument("--emissions", default=None, choices=["fnn", "em1"],
                   help="emission head of the plant: the shipped FNN, as lmpc run, or EM-1 (default: fnn)")
    p.add_argument("--speedup", type=float, default=1.0, help="simulated seconds per wall second (1 = real time)")
    p.add_argument("--t-start", type=float, default=None, help="start of the excerpt [s] (default: cycle start)")
    p.add_argument("--duration", type=float, default=None, help="length of the excerpt [s] (default: whole cycle)")
    p.add_argument("--budget-fraction", type=float, default=None,
                   help="solver time limit as a share of the deadline (default 0.5)")
    p.add_argument("--cores", default="0,1", help="CPUs 'MAIN,SUPERVISOR' (or 'none' for no pinning)")
    p.add_argument("--priority", type=int, default=None, help="SCHED_FIFO priority of both processes (needs root)")
    p.add_argument("--search", action="store_true",
                   help="search the largest speed-up without a deadline miss on the excerpt (default 20 s)")
    p.add_argument("--max-speedup", type=float, default=64.0, help="upper end of the --search")
    p.add_argument("--out", default=None, metavar="DIR", help="save the run (Parquet + manifest.json) into this folder")
    p.add_argument("--json", action="store_true", help="print only the JSON object on stdout")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_run)


def _cores(text: str):
    from ..errors import ConfigurationError

    if text.strip().lower() == "none":
        return None
    try:
        a, b = (int(v) for v in text.split(","))
    except ValueError:
        raise ConfigurationError(f"--cores must be 'MAIN,SUPERVISOR' (two CPU numbers) or 'none', got {text!r}") from None
    return (a, b)


def _resolve(args) -> None:
    """Fill in the options not given: from the case file (``CASE``), else from the case defaults (lmpc.case)."""
    from ..case import load_case, parse_case

    name = getattr(args, "case", None)
    case = load_case(name) if name else parse_case({})
    case = case.with_overrides({"cycle.name": args.cycle, "cycle.t_start": args.t_start,
                                "cycle.duration": args.duration, "supervisor.scenario": args.scenario,
                                "supervisor.variant": args.variant, "supervisor.solver": args.solver,
                                "airpath.variant": args.airpath_variant, "plant.emissions": args.emissions,
                                "output.out": args.out},
                               where=f"{name}, with the command-line options" if name else "command line")
    args.cycle, args.t_start, args.duration = case.cycle.name, case.cycle.t_start, case.cycle.duration
    args.scenario, args.out = case.supervisor.scenario, case.output.out
    args.variant, args.solver = case.supervisor.variant or "rti", case.supervisor.solver or "osqp"
    args.airpath_variant, args.emissions = case.airpath.variant, case.plant.emissions


def _run(args) -> int:
    from ..cycles import load_cycle

    _resolve(args)
    from ..sim.realtime import (
        DEFAULT_BUDGET_FRACTION,
        build_controllers,
        make_emission_head,
        max_speedup_no_miss,
        run_realtime,
    )

    cyc = load_cycle(args.cycle)
    frac = DEFAULT_BUDGET_FRACTION if args.budget_fraction is None else args.budget_fraction
    cores = _cores(args.cores)

    def make(s: float):
        return build_controllers(args.scenario, variant=args.variant, solver=args.solver,
                                 airpath_variant=args.airpath_variant, airpath_solver=args.solver, speedup=s,
                                 budget_fraction=frac)

    opts = {"cores": cores, "budget_fraction": frac, "priority": args.priority,
            "emissions": make_emission_head(args.emissions)}
    if args.search:
        dur = args.duration if args.duration is not None else 20.0
        out = max_speedup_no_miss(make, cyc, t_start=args.t_start, duration=dur, start=args.speedup,
                                  max_speedup=args.max_speedup, **opts)
        out.update({"cycle": cyc.name, "scenario": args.scenario, "variant": args.variant, "solver": args.solver})
        _emit(out, args)
        return 0
    ap, sup = make(args.speedup)
    res = run_realtime(cyc, ap, sup, speedup=args.speedup, t_start=args.t_start, duration=args.duration,
                       progress=not args.no_progress, **opts)
    rt = res.realtime
    if rt is None:
        raise RuntimeError("run_realtime returned no real-time report")
    report = ({"cycle": cyc.name, "scenario": args.scenario, "variant": args.variant, "solver": args.solver,
                      "speedup": args.speedup, "no_miss": rt["no_miss"], "tasks": res.timing_table(),
                      "cpu": rt["cpu"], "time_limits": rt["time_limits"], "wall_s": rt["wall_s"],
                      "sim_s": rt["sim_s"], "priority": rt["priority"], "load_avg": rt["load_avg"],
                      "emissions": res.config.get("emissions")})
    if args.out:
        report["out"] = str(res.save(args.out))
        log.info("saved: %s", report["out"])
    _emit(report, args)
    return 0


def _emit(report: dict, args) -> None:
    """``--json``: the object alone; else a short table of the tasks and the other figures."""
    if getattr(args, "json", False):
        print(json.dumps(report, indent=2, default=float))
        return
    import pandas as pd

    for k, v in report.items():
        if k != "tasks" and not isinstance(v, dict | list):
            print(f"{k}: {v}")
    if report.get("tasks"):
        print(pd.DataFrame(report["tasks"]).to_markdown(index=False, floatfmt=".4g"))
