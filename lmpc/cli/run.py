"""``lmpc run``: one scenario over one cycle (``lmpc run --cycle whtc --scenario B --variant rti --solver osqp``)."""

from __future__ import annotations

import json


def register(sub) -> None:
    p = sub.add_parser("run", help="run one scenario over one cycle and print its metrics")
    p.add_argument("--cycle", default="whtc", help="whtc, case-study, ftp or a CSV path")
    p.add_argument("--scenario", default="B", help="A, B, C, D, baseline or a TOML file")
    p.add_argument("--variant", default=None, choices=["lti", "rti", "sqp", "ipopt"])
    p.add_argument("--solver", default=None, help="QP backend (default: the scenario's, osqp)")
    p.add_argument("--plant", default="hierarchical", choices=["hierarchical", "surrogate"])
    p.add_argument("--emissions", default="fnn", choices=["fnn", "em1"], help="plant emission head (default fnn)")
    p.add_argument("--sensors", action="store_true", help="EMPC measures NOx/soot through sensor dynamics")
    p.add_argument("--preview", action="store_true", help="preview N_e and w_trg from the cycle")
    p.add_argument("--soot-limit", type=float, default=None, help="override the scenario's soot limit [%%]")
    p.add_argument("--t-end", type=float, default=None, help="end of the excerpt [s] (default: the whole cycle)")
    p.add_argument("--t-start", type=float, default=0.0, help="start of the excerpt [s] (with --t-end)")
    p.add_argument("--out", default=None, help="save the run (Parquet tables + JSON manifests) into this folder")
    p.add_argument("--realtime", action="store_true",
                   help="pace the run to the wall clock on 2 cores (EMPC in its own process; see 'lmpc realtime')")
    p.add_argument("--speedup", type=float, default=1.0, help="with --realtime: simulated seconds per wall second")
    p.set_defaults(func=_run)


def _run(args) -> int:
    if args.realtime:
        return _run_realtime(args)
    from ..cycles import load_cycle
    from ..sim.scenarios import load_scenario
    from ..studies.reproduce import _excerpt, default_rnn, hierarchical_runner, rnn_surrogate_runner, run_case

    cyc = load_cycle(args.cycle)
    if args.t_end is not None:
        cyc = _excerpt(cyc, args.t_start, args.t_end)
    sc = load_scenario(args.scenario)
    model = None if sc.is_baseline and args.plant != "surrogate" else default_rnn()
    runner = rnn_surrogate_runner(model) if args.plant == "surrogate" else \
        hierarchical_runner(emission_head=args.emissions, sensors=args.sensors)
    over = {k: v for k, v in (("variant", args.variant), ("solver", args.solver)) if v is not None}
    if args.preview:
        over["preview"] = True
    run = run_case(cyc, sc, model=model, runner=runner, soot_limit_pct=args.soot_limit, progress=True,
                   **({} if sc.is_baseline else over))
    print(json.dumps({"cycle": cyc.name, "scenario": sc.name, "metrics": run.metrics.to_dict(),
                      "stats": {k: v.to_dict() for k, v in run.stats.items()}, "wall_s": run.wall_s}, indent=2))
    if args.out:
        print(f"saved: {run.save(args.out)}")
    return 0


def _run_realtime(args) -> int:
    """``lmpc run --realtime``: the same case through :func:`lmpc.sim.realtime.run_realtime`."""
    import argparse

    from ..errors import ConfigurationError
    from . import realtime

    if args.plant != "hierarchical" or args.sensors or args.preview or args.soot_limit is not None:
        raise ConfigurationError("--realtime runs the hierarchical plant with the scenario's settings; "
                                 "drop --plant surrogate, --sensors, --preview and --soot-limit")
    duration = None if args.t_end is None else args.t_end - args.t_start
    rt_args = argparse.Namespace(
        cycle=args.cycle, scenario=args.scenario, variant=args.variant or "rti", solver=args.solver or "osqp",
        airpath_variant="qp", emissions=args.emissions, speedup=args.speedup,
        t_start=args.t_start if args.t_end is not None else None, duration=duration, budget_fraction=None,
        cores="0,1", priority=None, search=False, max_speedup=64.0, out=args.out, no_progress=False)
    return realtime._run(rt_args)
